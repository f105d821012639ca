//! The viewer's routes on the pages' HTTP server ([`gateway_link::http`], issue #13, defect 5).
//!
//! The hand-written server this replaced ran one request at a time on one thread with per-read
//! timeouts, so a client sending a byte every half second held it for minutes, and it read any
//! `Host`, so a web page in the operator's own browser could read patient frames by DNS
//! rebinding. The server's limits are `gateway_link::http`'s; here:
//! - the `Host` must name loopback (`localhost`, `127.0.0.1`, `[::1]`, with this port or none);
//!   anything else is `421 Misdirected Request`;
//! - only `GET`, and the console's WebSocket only from this server's own page.

use std::convert::Infallible;
use std::net::SocketAddr;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use gateway_link::http::{self, host_is_loopback, host_of, reply, text, Reply};
use hyper::{Method, Request, StatusCode};
use hyper_util::rt::TokioIo;

use gateway_core::fluoro::Kind;

use super::{Console, FrameSink, Shown};

/// The operator's console page (`--input console`): both planes, their painted ages, the
/// controls and the status (issue #14; docs/console.md).
const CONSOLE_PAGE: &str = include_str!("console.html");

/// Serve the viewer on `addr` until `shutdown`; returns the bound address. Only loopback
/// addresses are accepted: the page is not authenticated.
pub fn serve(
    addr: SocketAddr,
    sink: FrameSink,
    console: Option<Arc<Console>>,
    shutdown: Arc<AtomicBool>,
) -> std::io::Result<SocketAddr> {
    if !addr.ip().is_loopback() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::PermissionDenied,
            format!("the viewer serves loopback addresses only, not {addr}"),
        ));
    }
    http::spawn_server(addr, "viewer", move |listener, port| {
        accept_loop(listener, sink, console, port, shutdown)
    })
}

async fn accept_loop(
    listener: tokio::net::TcpListener,
    sink: FrameSink,
    console: Option<Arc<Console>>,
    port: u16,
    shutdown: Arc<AtomicBool>,
) {
    let stop = shutdown.clone();
    http::accept_loop(listener, stop, move |stream| {
        let (sink, console, shutdown) = (sink.clone(), console.clone(), shutdown.clone());
        let service = hyper::service::service_fn(move |mut req| {
            let upgrade = (req.uri().path() == "/console")
                .then(|| upgrade_console(&mut req, &sink, console.as_ref(), port, &shutdown));
            let (sink, console) = (sink.clone(), console.clone());
            async move {
                if let Some(r) = upgrade {
                    return Ok::<_, Infallible>(r);
                }
                // A page that has the newest frame waits here for the next one (up to
                // FRAME_WAIT), instead of asking again and again.
                let deadline = tokio::time::Instant::now() + FRAME_WAIT;
                loop {
                    let fresh = sink.fresh();
                    let next = fresh.notified();
                    let r = respond(&sink, console.as_deref(), port, &req);
                    if r.status() != StatusCode::NO_CONTENT
                        || tokio::time::timeout_at(deadline, next).await.is_err()
                    {
                        return Ok(r);
                    }
                }
            }
        });
        // With upgrades: the console's WebSocket takes the connection over (and is no longer
        // bound by the connection's lifetime, but by its own idle close).
        http::serve_http1(stream, service)
    })
    .await;
}

/// How long a request for a plane's frame (`/frame/A?have=ID`) waits for a newer frame than the
/// one the page has before answering "no content": 500 ms. The page asks again at once, so a
/// frame is handed over as soon as it is decoded, and an idle page costs two requests a second
/// per plane instead of one every 10 ms (measured: the console page's CPU, docs/console.md).
pub const FRAME_WAIT: Duration = Duration::from_millis(500);

/// The console page's WebSocket: checked (loopback `Host`, this server's own `Origin`, a
/// console to attach to, none attached yet), answered with `101 Switching Protocols`, and
/// served on a task of its own once hyper hands the connection over.
fn upgrade_console<B: Send + 'static>(
    req: &mut Request<B>,
    sink: &FrameSink,
    console: Option<&Arc<Console>>,
    port: u16,
    shutdown: &Arc<AtomicBool>,
) -> Reply {
    let host = host_of(req).to_string();
    if !host_is_loopback(&host, port) {
        return text(
            StatusCode::MISDIRECTED_REQUEST,
            "this viewer answers requests for localhost only",
        );
    }
    let Some(console) = console else {
        return text(
            StatusCode::NOT_FOUND,
            "this remote's input is not the console page (start it with --input console)",
        );
    };
    let header = |name: &str| req.headers().get(name).and_then(|v| v.to_str().ok());
    if !http::origin_is_this_server(header("origin"), "http", &host) {
        return text(
            StatusCode::FORBIDDEN,
            "the console socket is for this server's own page only",
        );
    }
    let accept = match http::websocket_accept(req) {
        Ok(a) => a,
        Err(r) => return r,
    };
    if let Err(e) = console.attach() {
        return text(StatusCode::CONFLICT, &e.to_string());
    }
    let upgrade = hyper::upgrade::on(req);
    let (console, sink, shutdown) = (console.clone(), sink.clone(), shutdown.clone());
    tokio::spawn(async move {
        match upgrade.await {
            Ok(upgraded) => {
                console
                    .serve_page(TokioIo::new(upgraded), sink, shutdown)
                    .await
            }
            Err(_) => console.detach(),
        }
    });
    http::switching_protocols(&accept, None)
}

fn respond<B>(sink: &FrameSink, console: Option<&Console>, port: u16, req: &Request<B>) -> Reply {
    let host = host_of(req);
    if !host_is_loopback(host, port) {
        return text(
            StatusCode::MISDIRECTED_REQUEST,
            "this viewer answers requests for localhost only",
        );
    }
    if req.method() != Method::GET {
        return text(StatusCode::METHOD_NOT_ALLOWED, "GET only");
    }
    let have: Option<u64> = req
        .uri()
        .query()
        .unwrap_or("")
        .split('&')
        .find_map(|kv| kv.strip_prefix("have="))
        .and_then(|v| v.parse().ok());
    let plane = |name: &str| match name {
        "A" => Some(0),
        "B" => Some(1),
        _ => None,
    };
    match req.uri().path() {
        "/" => reply(
            StatusCode::OK,
            "text/html; charset=utf-8",
            match console {
                Some(_) => CONSOLE_PAGE.as_bytes().to_vec(),
                None => PAGE.as_bytes().to_vec(),
            },
        ),
        "/phantom.json" => reply(
            StatusCode::OK,
            "application/json",
            phantom_json().into_bytes(),
        ),
        "/three.module.js" => reply(
            StatusCode::OK,
            "text/javascript; charset=utf-8",
            THREE_MODULE_JS.to_vec(),
        ),
        "/planes.js" => reply(
            StatusCode::OK,
            "text/javascript; charset=utf-8",
            PLANES_JS.as_bytes().to_vec(),
        ),
        "/view3d.js" => reply(
            StatusCode::OK,
            "text/javascript; charset=utf-8",
            VIEW3D_JS.as_bytes().to_vec(),
        ),
        "/three.core.js" => reply(
            StatusCode::OK,
            "text/javascript; charset=utf-8",
            THREE_CORE_JS.to_vec(),
        ),
        "/stats" => reply(
            StatusCode::OK,
            "application/json",
            serde_json::to_vec(&sink.stats()).unwrap_or_default(),
        ),
        p => {
            let (kind, name) = match (p.strip_prefix("/frame/"), p.strip_prefix("/roadmap/")) {
                (Some(n), _) => (Kind::Live, n),
                (_, Some(n)) => (Kind::Roadmap, n),
                _ => return text(StatusCode::NOT_FOUND, "not found"),
            };
            let Some(i) = plane(name) else {
                return text(StatusCode::NOT_FOUND, "planes are A and B");
            };
            let f = match kind {
                Kind::Live => sink.live(i),
                Kind::Roadmap => sink.roadmap(i),
            };
            match f {
                Some(f) if Some(f.header.id) != have => {
                    // What the page may acknowledge as painted: only frames it was given.
                    if let (Some(c), Kind::Live) = (console, kind) {
                        c.on_served(&f.header);
                    }
                    reply(StatusCode::OK, "application/octet-stream", frame_body(&f))
                }
                Some(_) => text(StatusCode::NO_CONTENT, ""),
                None => text(StatusCode::NOT_FOUND, "no frame yet"),
            }
        }
    }
}

/// three.js, vendored from the npm registry (gateway-remote/assets/vendor/three/README.md: version,
/// licence), for the console's 3D view; served from the binary, nothing fetched at run time.
const THREE_MODULE_JS: &[u8] = include_bytes!("../../assets/vendor/three/three.module.js");
const THREE_CORE_JS: &[u8] = include_bytes!("../../assets/vendor/three/three.core.js");

/// The 3D view's worker (it renders off the page's main thread).
const VIEW3D_JS: &str = include_str!("view3d.js");
/// The console's planes, fetched and drawn in a worker.
const PLANES_JS: &str = include_str!("planes.js");

/// The vessel phantom's centerlines and radii (phantom frame, mm) for the 3D view, which places
/// it at the site's field target (from the scene). The phantom is core's, the site's twin uses
/// the same one.
fn phantom_json() -> String {
    let tree = gateway_core::vessel::VesselTree::left_ica_mca();
    let segments: Vec<serde_json::Value> = tree
        .segments()
        .iter()
        .map(|s| {
            let n = 24;
            let points: Vec<[f64; 3]> = (0..=n)
                .map(|i| {
                    let (p, _) = s.at(s.length_m() * i as f64 / n as f64);
                    [p.x * 1e3, p.y * 1e3, p.z * 1e3]
                })
                .collect();
            serde_json::json!({ "name": s.name, "radius_mm": s.radius_m * 1e3, "points": points })
        })
        .collect();
    serde_json::json!({ "segments": segments }).to_string()
}

fn frame_body(f: &Shown) -> Vec<u8> {
    let mut b = Vec::with_capacity(16 + f.pixels.len());
    b.extend_from_slice(&f.header.width.to_le_bytes());
    b.extend_from_slice(&f.header.height.to_le_bytes());
    b.extend_from_slice(&f.header.id.to_le_bytes());
    b.extend_from_slice(&(f.age_ms.unwrap_or(f64::NAN) as f32).to_le_bytes());
    b.extend_from_slice(&f.pixels);
    b
}

const PAGE: &str = r#"<!doctype html>
<html><head><meta charset="utf-8"><title>Fluoroscopy — remote viewer</title>
<style>
body{background:#111;color:#ddd;font:14px system-ui,sans-serif;margin:12px}
.planes{display:flex;gap:12px;flex-wrap:wrap}
figure{margin:0}canvas{width:min(46vw,640px);aspect-ratio:1;background:#000;display:block}
figcaption{margin-top:4px}.stale{color:#f55;font-weight:bold}pre{font-size:12px;color:#aaa}
</style></head><body>
<h3>Live fluoroscopy (latest frame wins) <label><input type="checkbox" id="overlay"> DSA roadmap overlay</label></h3>
<div class="planes">
<figure><canvas id="cA"></canvas><figcaption id="iA">plane A: waiting</figcaption></figure>
<figure><canvas id="cB"></canvas><figcaption id="iB">plane B: waiting</figcaption></figure>
</div>
<pre id="stats"></pre>
<script>
const planes = {A:{id:null, road:null, shownAt:0, age:NaN}, B:{id:null, road:null, shownAt:0, age:NaN}};
function parse(buf){const d=new DataView(buf);return {w:d.getUint16(0,true),h:d.getUint16(2,true),
  id:Number(d.getBigUint64(4,true)),age:d.getFloat32(12,true),px:new Uint8Array(buf,16)};}
function draw(name,f){const c=document.getElementById('c'+name);if(c.width!==f.w){c.width=f.w;c.height=f.h;}
  const ctx=c.getContext('2d');const img=ctx.createImageData(f.w,f.h);const road=planes[name].road;
  const ov=document.getElementById('overlay').checked&&road&&road.px.length===f.px.length;
  for(let i=0;i<f.px.length;i++){let v=f.px[i];if(ov){v=v*(0.55+0.45*road.px[i]/255);}
    img.data[4*i]=v;img.data[4*i+1]=v;img.data[4*i+2]=ov&&road.px[i]<200?Math.min(255,v+40):v;img.data[4*i+3]=255;}
  ctx.putImageData(img,0,0);}
async function poll(name){
  try{const p=planes[name];const r=await fetch('/frame/'+name+(p.id!==null?'?have='+p.id:''));
    if(r.status===200){const f=parse(await r.arrayBuffer());p.id=f.id;p.age=f.age;p.shownAt=performance.now();draw(name,f);}
  }catch(e){}
  const p=planes[name];const since=p.shownAt?performance.now()-p.shownAt:NaN;
  const el=document.getElementById('i'+name);
  el.textContent='plane '+name+': frame '+(p.id??'-')+', age when shown '+(isNaN(p.age)?'-':p.age.toFixed(0)+' ms')+
    ', last update '+(isNaN(since)?'-':since.toFixed(0)+' ms ago');
  el.className=since>300||isNaN(since)?'stale':'';
  setTimeout(()=>poll(name),15);}
async function roadmaps(){for(const n of ['A','B']){try{const r=await fetch('/roadmap/'+n);
  if(r.status===200){planes[n].road=parse(await r.arrayBuffer());}}catch(e){}}setTimeout(roadmaps,5000);}
async function stats(){try{const s=await (await fetch('/stats')).json();
  document.getElementById('stats').textContent=JSON.stringify(s,null,1);}catch(e){}setTimeout(stats,1000);}
poll('A');poll('B');roadmaps();stats();
</script></body></html>
"#;
