
// The console's 3D view, in a worker on the page's OffscreenCanvas (three.js 0.187.0, vendored:
// gateway-remote/assets/vendor/three/README.md). Drawn from the site's own scene message (its arm,
// magnet, keep-out volumes and twin) as the page hands it over; at most one render at a time,
// the newest scene wins.
import * as THREE from '/three.module.js';
let canvas = null, renderer = null, renders = 0;
const world = new THREE.Scene(); world.background = new THREE.Color(0x151515);
world.add(new THREE.AmbientLight(0xffffff, 1.2));
const sun = new THREE.DirectionalLight(0xffffff, 2.0); sun.position.set(500, -1500, 2500); world.add(sun);
const room = new THREE.PerspectiveCamera(40, 1, 10, 20000); room.up.set(0, 0, 1);
const close = new THREE.PerspectiveCamera(40, 1, 1, 5000); close.up.set(0, 0, 1);
const dynamic = new THREE.Group(), fixed = new THREE.Group(); world.add(dynamic, fixed);
const mat = (color, opacity) => new THREE.MeshLambertMaterial({color, transparent: opacity < 1, opacity: opacity ?? 1, depthWrite: (opacity ?? 1) >= 1});
const lineMat = (color) => new THREE.LineBasicMaterial({color});
const v3 = (p) => new THREE.Vector3(p[0], p[1], p[2]);
function rod(a, b, r, material) {
  const d = new THREE.Vector3().subVectors(b, a), len = d.length();
  const m = new THREE.Mesh(new THREE.CylinderGeometry(r, r, Math.max(len, 1e-3), 12), material);
  m.position.copy(a).addScaledVector(d, 0.5);
  m.quaternion.setFromUnitVectors(new THREE.Vector3(0, 1, 0), d.clone().normalize());
  return m;
}
function clear(g) { while (g.children.length) { const c = g.children.pop(); c.traverse(o => { if (o.geometry) o.geometry.dispose(); }); } }
let phantom = null, fixedKey = '';
function buildFixed(s) {
  clear(fixed);
  for (const o of s.obstacles) {
    const m = mat(o.kind === 'ellipsoid' ? 0xd8b4a0 : o.kind === 'box' ? 0x6688aa : 0x88aa66, 0.28);
    if (o.kind === 'ellipsoid') { const e = new THREE.Mesh(new THREE.SphereGeometry(1, 20, 10), m); e.scale.set(...o.semi_axes); e.position.set(...o.center); fixed.add(e); }
    else if (o.kind === 'box') { const b = new THREE.Mesh(new THREE.BoxGeometry(2 * o.half_extents[0], 2 * o.half_extents[1], 2 * o.half_extents[2]), m); b.position.set(...o.center); fixed.add(b); }
    else { fixed.add(rod(v3(o.a), v3(o.b), o.radius, m)); for (const e of [o.a, o.b]) { const c = new THREE.Mesh(new THREE.SphereGeometry(o.radius, 16, 8), m); c.position.set(...e); fixed.add(c); } }
  }
  if (phantom) {
    const vessel = mat(0xaa3333, 0.45);
    for (const seg of phantom.segments) {
      const pts = seg.points.map(p => new THREE.Vector3(p[0] + s.target[0], p[1] + s.target[1], p[2] + s.target[2]));
      fixed.add(new THREE.Mesh(new THREE.TubeGeometry(new THREE.CatmullRomCurve3(pts), 24, seg.radius_mm, 6, false), vessel));
    }
  }
  const t = new THREE.Mesh(new THREE.SphereGeometry(2, 12, 8), mat(0x33ff66)); t.position.set(...s.target); fixed.add(t);
}
// The planned poses as ghost magnets: the selected one brighter, with its moment's arrow. Only
// the room view draws them (layer 1): in the close-up at the tip a ghost magnet would hide the
// wire.
const GHOSTS = 1;
room.layers.enable(GHOSTS);
function ghosts(s, selected) {
  (s.poses || []).forEach((p, i) => {
    const on = i === selected, c = v3(p.center), ax = v3(p.axis).normalize();
    const g = [rod(c.clone().addScaledVector(ax, -s.magnet_size[1]), c.clone().addScaledVector(ax, s.magnet_size[1]), s.magnet_size[0], mat(0x33ccff, on ? 0.6 : 0.2))];
    if (on) g.push(new THREE.ArrowHelper(ax, c, 220, 0x33ccff, 40, 25));
    for (const o of g) { o.traverse(x => x.layers.set(GHOSTS)); dynamic.add(o); }
  });
}
function draw(s, selected) {
  if (!renderer) return;
  const key = JSON.stringify(s.obstacles) + s.target + (phantom ? 1 : 0);
  if (key !== fixedKey) { buildFixed(s); fixedKey = key; }
  clear(dynamic);
  const arm = mat(0xff8c1a), joint = mat(0xdddddd);
  for (let i = 0; i + 1 < s.arm.length - 1; i++) dynamic.add(rod(v3(s.arm[i]), v3(s.arm[i + 1]), 45, arm));
  for (const p of s.arm.slice(0, -1)) { const j = new THREE.Mesh(new THREE.SphereGeometry(55, 10, 6), joint); j.position.set(...p); dynamic.add(j); }
  const c = v3(s.magnet_center), ax = v3(s.magnet_axis).normalize();
  const mag = rod(c.clone().addScaledVector(ax, -s.magnet_size[1]), c.clone().addScaledVector(ax, s.magnet_size[1]), s.magnet_size[0], mat(0xe02020));
  dynamic.add(mag, new THREE.ArrowHelper(ax, c, 220, 0xff4040, 40, 25));
  if (s.wire.length > 1) dynamic.add(new THREE.Line(new THREE.BufferGeometry().setFromPoints(s.wire.map(v3)), lineMat(0xffffff)));
  if (s.tip) dynamic.add(rod(v3(s.tip[0]), v3(s.tip[1]), 0.35, mat(0xffdd33)));
  ghosts(s, selected);
  const target = v3(s.target);
  room.position.set(target.x + 1500, target.y - 1700, target.z + 1000); room.lookAt(target.x - 200, target.y, target.z + 150);
  const look = s.tip ? v3(s.tip[0]) : target;
  close.position.set(look.x + 35, look.y - 70, look.z + 45); close.lookAt(look);
  const w = canvas.width, h = canvas.height, half = Math.floor(w / 2);
  renderer.setScissorTest(true);
  for (const [cam, x] of [[room, 0], [close, half]]) {
    cam.aspect = half / h; cam.updateProjectionMatrix();
    renderer.setViewport(x, 0, half, h); renderer.setScissor(x, 0, half, h); renderer.render(world, cam);
  }
  renders++;
}
// What the canvas holds after a render, from its pixels (for the tests).
function pixels(gl) {
  const w = gl.drawingBufferWidth, h = gl.drawingBufferHeight, d = new Uint8Array(w * h * 4);
  gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, d);
  let lit = 0, red = 0, orange = 0, ghost = 0;
  for (let i = 0; i < d.length; i += 4) {
    const r = d[i], g = d[i + 1], b = d[i + 2];
    if (Math.abs(r - 0x15) + Math.abs(g - 0x15) + Math.abs(b - 0x15) > 24) lit++;
    if (r > 150 && g < 80 && b < 80) red++;
    if (r > 180 && g > 90 && g < 170 && b < 60) orange++;
    if (b > 120 && g > 90 && r < 90 && b > r + 60) ghost++;
  }
  return {lit, red, orange, ghost, total: w * h};
}
// At most one render a second: in software rendering (no GPU, as on the 2-core test machine) a
// frame costs 75–180 ms of a core the gateways also need (measured, Chromium 148 SwiftShader).
const MIN_INTERVAL_MS = 1000;
let pending = null, busy = false, last = -Infinity, selected = null;
function next() {
  if (busy || !pending || !renderer) return;
  const wait = last + MIN_INTERVAL_MS - performance.now();
  if (wait > 0) { setTimeout(next, wait); return; }
  const s = pending; pending = null; busy = true; last = performance.now();
  try { draw(s, selected); postMessage({rendered: renders, pixels: pixels(renderer.getContext()), ms: performance.now() - last}); }
  catch (e) { postMessage({error: String(e)}); }
  busy = false;
}
onmessage = (e) => {
  const m = e.data;
  if (m.canvas) {
    canvas = m.canvas;
    try { renderer = new THREE.WebGLRenderer({canvas, antialias: false, preserveDrawingBuffer: true}); }
    catch (err) { postMessage({error: String(err)}); }
  }
  if (m.phantom) { phantom = m.phantom; fixedKey = ''; }
  if (m.scene) { pending = m.scene; selected = m.selected ?? null; next(); }
};
