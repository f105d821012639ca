//! The staff override panel as a page (issue #15): served by the site on loopback, for a touch
//! screen at the bedside.
//!
//! | route | what |
//! |---|---|
//! | `GET /` | the page (embedded in the binary; nothing fetched at run time) |
//! | `GET /state` | [`gateway_core::panel::PanelState`] as JSON, refreshed by the control loop at [`STATE_RATE_HZ`] |
//! | `POST /action` | one tap, a [`gateway_core::panel::PanelRequest`]: `202` queued for the next tick, `400` refused with the reason, `503` if the loop's queue is full |
//!
//! What a tap may do is core's ([`PanelRequest::command`]: reset and grant need the page's
//! confirmation); the control loop applies it on its next tick, through the journal like the
//! terminal panel's keys. Requests must name this server in `Host` (loopback, or over HTTPS one
//! of the site certificate's names) and a `POST` must come from this server's own page
//! (`Origin`), so a web page elsewhere in the same browser can neither read the panel (DNS
//! rebinding) nor tap it (a cross-site form post). Over HTTPS ([`gateway_link::http::Https`])
//! the browser must present a certificate of the site's CA, and only the staff role gets the
//! panel: any other role is answered `403` with why. The terminal panel and the physical e-stop
//! line stay: the page is never the only way to stop.

use std::convert::Infallible;
use std::net::SocketAddr;
use std::sync::atomic::AtomicBool;
use std::sync::mpsc::{SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{SystemTime, UNIX_EPOCH};

use gateway_core::panel::{PanelCommand, PanelRequest, MAX_PANEL_REQUEST};
use gateway_link::http::{self, host_is_loopback, host_of, reply, text, Https, Reply};
use hyper::{Method, Request, StatusCode};

/// The page.
const PAGE: &str = include_str!("page.html");

/// The panel state's refresh rate: 10 Hz, so a stop shows on the page within a tenth of a
/// second of the tick that made it (the page asks as often).
pub const STATE_RATE_HZ: f64 = 10.0;

/// One tap on its way to the control loop.
#[derive(Debug, Clone, Copy)]
pub struct PanelInput {
    /// What it asks for.
    pub command: PanelCommand,
    /// When the page saw the tap, Unix ms (measured against only).
    pub tapped_unix_ms: Option<f64>,
}

/// What the server and the control loop share.
pub struct PanelShared {
    state: Mutex<String>,
    tx: SyncSender<PanelInput>,
}

impl PanelShared {
    /// Shared state whose taps go to `tx`.
    pub fn new(tx: SyncSender<PanelInput>) -> Arc<Self> {
        Arc::new(Self {
            state: Mutex::new("{}".into()),
            tx,
        })
    }

    /// The state the page is sent next (JSON, set by the control loop).
    pub fn set_state(&self, json: String) {
        if let Ok(mut s) = self.state.try_lock() {
            *s = json;
        }
    }

    fn state(&self) -> String {
        self.state.lock().map(|s| s.clone()).unwrap_or_default()
    }
}

/// How the panel is served.
pub struct Serving {
    /// HTTPS with staff client certificates, and the names (the site certificate's) a request's
    /// `Host` may carry besides loopback; `None`: plain HTTP on loopback.
    pub https: Option<(Https, Vec<String>)>,
}

/// Serve the panel on `addr` until `shutdown`; returns the bound address. Plain HTTP only on
/// loopback: the page is then not authenticated.
pub fn serve(
    addr: SocketAddr,
    shared: Arc<PanelShared>,
    serving: Serving,
    shutdown: Arc<AtomicBool>,
) -> std::io::Result<SocketAddr> {
    if serving.https.is_none() && !addr.ip().is_loopback() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::PermissionDenied,
            format!("the staff panel is served over plain HTTP on loopback only, not {addr}"),
        ));
    }
    let https = serving
        .https
        .map(|(h, names)| (Arc::new(h), Arc::new(names)));
    http::spawn_server(addr, "staff-panel", move |listener, port| async move {
        http::accept_loop(listener, shutdown, move |stream| {
            let (shared, https) = (shared.clone(), https.clone());
            async move {
                let Some((tls, names)) = https else {
                    let site = Site {
                        port,
                        scheme: "http",
                        names: Arc::new(Vec::new()),
                    };
                    return http::serve_http1(stream, service(shared, site)).await;
                };
                let Some((stream, role)) = tls.accept(stream).await else {
                    return; // no certificate of the CA, or no handshake in time
                };
                let site = Site {
                    port,
                    scheme: "https",
                    names,
                };
                match gateway_core::panel::may_open(role.map_err(|e| e.to_string())) {
                    Ok(()) => http::serve_http1(stream, service(shared, site)).await,
                    Err(why) => {
                        let refuse = hyper::service::service_fn(move |_req| {
                            let why = why.clone();
                            async move { Ok::<_, Infallible>(text(StatusCode::FORBIDDEN, &why)) }
                        });
                        http::serve_http1(stream, refuse).await
                    }
                }
            }
        })
        .await;
    })
}

/// Who this server is, for the `Host` and `Origin` checks.
#[derive(Clone)]
struct Site {
    port: u16,
    scheme: &'static str,
    /// Over HTTPS, the site certificate's names.
    names: Arc<Vec<String>>,
}

impl Site {
    /// Whether a `Host` names this server: loopback, or one of the certificate's names (with
    /// this port or none).
    fn is(&self, host: &str) -> bool {
        host_is_loopback(host, self.port)
            || self.names.iter().any(|n| {
                let (name, port) = match host.rsplit_once(':') {
                    Some((h, p)) if !host.ends_with(']') => (h, Some(p)),
                    _ => (host, None),
                };
                let name = name.trim_start_matches('[').trim_end_matches(']');
                name.eq_ignore_ascii_case(n) && port.is_none_or(|p| p == self.port.to_string())
            })
    }
}

fn service(
    shared: Arc<PanelShared>,
    site: Site,
) -> impl hyper::service::Service<
    Request<hyper::body::Incoming>,
    Response = Reply,
    Error = Infallible,
    Future = impl std::future::Future<Output = Result<Reply, Infallible>> + Send,
> + Send
       + 'static {
    hyper::service::service_fn(move |req| {
        let (shared, site) = (shared.clone(), site.clone());
        async move { Ok::<_, Infallible>(respond(&shared, &site, req).await) }
    })
}

async fn respond(shared: &PanelShared, site: &Site, req: Request<hyper::body::Incoming>) -> Reply {
    let host = host_of(&req).to_string();
    if !site.is(&host) {
        return text(
            StatusCode::MISDIRECTED_REQUEST,
            "this panel answers requests for its own address only",
        );
    }
    match (req.method(), req.uri().path()) {
        (&Method::GET, "/") => reply(
            StatusCode::OK,
            "text/html; charset=utf-8",
            PAGE.as_bytes().to_vec(),
        ),
        (&Method::GET, "/state") => reply(
            StatusCode::OK,
            "application/json",
            shared.state().into_bytes(),
        ),
        (&Method::POST, "/action") => {
            let origin = req.headers().get("origin").and_then(|v| v.to_str().ok());
            if !http::origin_is_this_server(origin, site.scheme, &host) {
                return text(
                    StatusCode::FORBIDDEN,
                    "panel actions are taken from this server's own page only",
                );
            }
            let body = match http::read_body(req.into_body(), MAX_PANEL_REQUEST).await {
                Ok(b) => b,
                Err((status, why)) => return refused(status, why),
            };
            let request = match PanelRequest::parse(&body) {
                Ok(r) => r,
                Err(e) => return refused(StatusCode::BAD_REQUEST, &e.to_string()),
            };
            let command = match request.command() {
                Ok(c) => c,
                Err(e) => return refused(StatusCode::BAD_REQUEST, &e.to_string()),
            };
            let tapped_unix_ms = request
                .tapped_unix_ms
                .filter(|t| t.is_finite() && (0.0..1e15).contains(t));
            match shared.tx.try_send(PanelInput {
                command,
                tapped_unix_ms,
            }) {
                Ok(()) => reply(
                    StatusCode::ACCEPTED,
                    "application/json",
                    serde_json::json!({ "queued": format!("{:?}", request.action), "at_unix_ms": unix_ms() })
                        .to_string()
                        .into_bytes(),
                ),
                Err(TrySendError::Full(_)) => refused(
                    StatusCode::SERVICE_UNAVAILABLE,
                    "the site's control loop is not taking actions (queue full): use the physical e-stop",
                ),
                Err(TrySendError::Disconnected(_)) => refused(
                    StatusCode::SERVICE_UNAVAILABLE,
                    "the site's control loop has stopped: use the physical e-stop",
                ),
            }
        }
        (_, "/" | "/state" | "/action") => text(StatusCode::METHOD_NOT_ALLOWED, "wrong method"),
        _ => text(StatusCode::NOT_FOUND, "not found"),
    }
}

fn refused(status: StatusCode, why: &str) -> Reply {
    reply(
        status,
        "application/json",
        serde_json::json!({ "refused": why })
            .to_string()
            .into_bytes(),
    )
}

/// Wall time, Unix ms (the site's report of when each staff action was applied is measured
/// against the page's and the terminal's tap times on the same machine).
pub fn unix_ms() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64() * 1e3)
}
