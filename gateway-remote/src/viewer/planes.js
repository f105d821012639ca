// The console's two fluoroscopy planes, in a worker on the page's OffscreenCanvases (issue #14):
// the frames are fetched, window/levelled, blended with the roadmap and drawn here, so that the
// page's main thread (its keys, its heartbeat to the remote) never waits behind a 1024² draw.
// Each draw is reported to the page, which acknowledges the frame as painted only at its second
// animation frame after the report, once the frame has been presented (docs/console.md).
const NAMES = ['A', 'B'];
const P = NAMES.map(() => ({ctx: null, img: null, id: null, road: null}));
let frozen = false, args = {op: 0, win: 255, lvl: 128}, LUT = null, lutKey = '';
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
function parse(buf) {
  const d = new DataView(buf);
  return {w: d.getUint16(0, true), h: d.getUint16(2, true), id: Number(d.getBigUint64(4, true)),
    age: d.getFloat32(12, true), px: new Uint8Array(buf, 16)};
}
// Window/level and the roadmap blend through one lookup table, 256 × 256 entries indexed by
// (roadmap level, frame level): one array read per pixel (a 1024² plane in a few ms).
function lut() {
  const {op, win, lvl} = args, key = op + '/' + win + '/' + lvl;
  if (key === lutKey) return LUT;
  lutKey = key; LUT = new Uint32Array(65536);
  const lo = lvl - win / 2, k = 255 / win;
  for (let r = 0; r < 256; r++) {
    const a = r < 200 ? op * (1 - r / 200) : 0;
    for (let p = 0; p < 256; p++) {
      let v = (p - lo) * k; v = v < 0 ? 0 : v > 255 ? 255 : v;
      const g = v * (1 - a) + 51 * a, b = v * (1 - a) + 255 * a;
      LUT[(r << 8) | p] = (255 << 24) | ((b | 0) << 16) | ((g | 0) << 8) | (g | 0);
    }
  }
  return LUT;
}
// Draw frame `f` on plane `i`; the spread of its displayed levels (every 97th pixel), for the
// tests' "an image with contrast, not a flat canvas".
function draw(i, f) {
  const p = P[i], c = p.ctx.canvas;
  if (c.width !== f.w || c.height !== f.h) { c.width = f.w; c.height = f.h; }
  if (!p.img || p.img.width !== f.w || p.img.height !== f.h) p.img = p.ctx.createImageData(f.w, f.h);
  const out = new Uint32Array(p.img.data.buffer), px = f.px, n = px.length, t = lut();
  const rp = (p.road && p.road.px.length === n && args.op > 0) ? p.road.px : null;
  if (rp) { for (let j = 0; j < n; j++) out[j] = t[(rp[j] << 8) | px[j]]; }
  else { for (let j = 0; j < n; j++) out[j] = t[0xff00 | px[j]]; }
  p.ctx.putImageData(p.img, 0, 0);
  let lo = 255, hi = 0;
  for (let j = 0; j < n; j += 97) { const v = out[j] & 0xff; if (v < lo) lo = v; if (v > hi) hi = v; }
  return hi - lo;
}
async function poll(i) {
  const p = P[i];
  try {
    if (!frozen) {
      const r = await fetch('/frame/' + NAMES[i] + (p.id !== null ? '?have=' + p.id : ''));
      if (r.status === 200) {
        const f = parse(await r.arrayBuffer());
        // When it arrived, on the clock both sides share (each has its own performance.now()).
        const got = performance.timeOrigin + performance.now();
        // A frame that came in after the page froze the view is not drawn: the frozen one stays.
        if (!frozen) {
          const t0 = performance.now(), spread = draw(i, f);
          p.id = f.id;
          postMessage({plane: i, id: f.id, age: f.age, got, ms: performance.now() - t0, spread});
        }
      } else if (r.status !== 204) {
        throw r.status;
      }
    } else {
      await sleep(50);
    }
    // The server holds the request until a newer frame than ours (up to 500 ms): ask again at once.
    setTimeout(() => poll(i), 0);
  } catch (e) {
    setTimeout(() => poll(i), 200);
  }
}
async function roadmaps() {
  for (let i = 0; i < 2; i++) {
    try { const r = await fetch('/roadmap/' + NAMES[i]); if (r.status === 200) P[i].road = parse(await r.arrayBuffer()); } catch (e) {}
  }
  setTimeout(roadmaps, 5000);
}
onmessage = (e) => {
  const m = e.data;
  if (m.canvases) {
    m.canvases.forEach((c, i) => { P[i].ctx = c.getContext('2d'); });
    poll(0); poll(1); roadmaps();
  }
  if (m.args) args = m.args;
  if (m.frozen !== undefined) frozen = m.frozen;
};
