//! The operator's console page as an input source (`--input console`, issue #14): the page's
//! WebSocket on the viewer's server, and the command loop's view of it.
//!
//! Every decision is core's [`PageView`]: which frames count as shown (painted, and served to
//! this page), whether the page is alive (a message within 50 ms, visible, connected), when a
//! held deadman may pass again, and that one page holds the controls. This module carries bytes
//! and time to it: the page's messages from the socket, the frames the server hands the page,
//! the clock the command loop samples at.
//!
//! The socket is `/console` on the loopback viewer. A WebSocket is not held back by the
//! browser's same-origin rule, so any web page the operator opens could otherwise connect to it
//! and drive the arm: the upgrade is refused unless its `Origin` is this server itself
//! (`gateway_link::http::origin_is_this_server`). A local process can still forge an `Origin`; it runs as someone
//! on the operator's machine, who could read the operator's key file anyway
//! (docs/threat-model.md).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use gateway_core::console::{AuthorityIntent, PageFault, PageView, MAX_PAGE_MESSAGE};
use gateway_core::fluoro::FrameHeader;
use gateway_core::proctor::{ProctorMsg, Relayed};
use gateway_core::protocol::remote_to_site::ShownFrame;
use gateway_link::EpochClock;
use tokio_tungstenite::tungstenite::protocol::{Role, WebSocketConfig};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::WebSocketStream;

use super::FrameSink;
use crate::input::{InputSource, OperatorInput};

/// How often the page is sent the console's status: 10 Hz, fast enough for a stop to show
/// within a tenth of a second, a few kB/s.
pub const STATUS_EVERY: Duration = Duration::from_millis(100);

/// A page socket with nothing from the page for this long is closed: 5 s. The page's
/// controls stopped counting 50 ms into the silence ([`gateway_core::console::PAGE_SILENCE_LIMIT`]);
/// this only frees the socket of a page that froze for good.
pub const IDLE_CLOSE: Duration = Duration::from_secs(5);

/// Proctor messages from the page waiting to be sent, at most: 64 (a page sends a few a
/// second; more are refused back to the page, never queued without bound).
pub const PROCTOR_OUT: usize = 64;

/// Relayed proctor messages waiting for the page, at most: 256 (the oldest go first).
pub const PROCTOR_IN: usize = 256;

/// The console shared by the page's socket, the frame server and the command loop.
pub struct Console {
    view: Mutex<PageView>,
    clock: EpochClock,
    status: Mutex<String>,
    /// An observer's console: the page shows no controls and its intents move nothing.
    read_only: AtomicBool,
    /// Chat and telestration from the page, to the site.
    proctor_tx: std::sync::mpsc::SyncSender<ProctorMsg>,
    proctor_rx: Mutex<Option<std::sync::mpsc::Receiver<ProctorMsg>>>,
    /// Chat and telestration from the site (every console's), to the page.
    relayed: Mutex<std::collections::VecDeque<Relayed>>,
    relayed_new: tokio::sync::Notify,
    /// The page's newest ask about authority, for the command loop (the newest wins: asking
    /// and then handing over is a hand-over).
    authority: Mutex<Option<AuthorityIntent>>,
}

impl Console {
    /// A console with no page yet.
    pub fn new() -> Arc<Self> {
        let (proctor_tx, proctor_rx) = std::sync::mpsc::sync_channel(PROCTOR_OUT);
        Arc::new(Self {
            view: Mutex::new(PageView::new()),
            clock: EpochClock::starting_now(),
            status: Mutex::new("{}".into()),
            read_only: AtomicBool::new(false),
            proctor_tx,
            proctor_rx: Mutex::new(Some(proctor_rx)),
            relayed: Mutex::new(std::collections::VecDeque::new()),
            relayed_new: tokio::sync::Notify::new(),
            authority: Mutex::new(None),
        })
    }

    /// The command loop's input from this console.
    pub fn input(self: &Arc<Self>) -> ConsoleInput {
        ConsoleInput {
            console: self.clone(),
        }
    }

    /// An observer's console: no motion.
    pub fn set_read_only(&self, read_only: bool) {
        self.read_only.store(read_only, Ordering::Relaxed);
    }

    /// Whether this console may not move anything.
    pub fn read_only(&self) -> bool {
        self.read_only.load(Ordering::Relaxed)
    }

    /// The page's proctor messages, for the sender (taken once).
    pub fn take_proctor_messages(&self) -> Option<std::sync::mpsc::Receiver<ProctorMsg>> {
        self.proctor_rx.lock().ok()?.take()
    }

    /// The page's ask about authority since the last call, if any (for the command loop).
    pub fn take_authority_intent(&self) -> Option<AuthorityIntent> {
        self.authority.lock().ok()?.take()
    }

    /// A proctor message the site relayed, for the page.
    pub fn on_relayed(&self, r: Relayed) {
        if let Ok(mut q) = self.relayed.lock() {
            if q.len() == PROCTOR_IN {
                q.pop_front();
            }
            q.push_back(r);
        }
        self.relayed_new.notify_one();
    }

    fn take_relayed(&self) -> Vec<Relayed> {
        self.relayed
            .lock()
            .map(|mut q| q.drain(..).collect())
            .unwrap_or_default()
    }

    /// The status the page is sent next (JSON, set by the command loop).
    pub fn set_status(&self, json: String) {
        if let Ok(mut s) = self.status.lock() {
            *s = json;
        }
    }

    fn status(&self) -> String {
        self.status.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// A live frame is being handed to the page.
    pub fn on_served(&self, h: &FrameHeader) {
        if let Ok(mut v) = self.view.lock() {
            v.on_served(h);
        }
    }

    /// Why the page may not move anything now, or none.
    pub fn fault(&self) -> Option<PageFault> {
        let now = self.clock.now();
        self.view
            .lock()
            .map_or(Some(PageFault::Closed), |v| v.fault(now))
    }

    /// Whether a held deadman is withheld until the page releases it once.
    pub fn awaiting_release(&self) -> bool {
        self.view.lock().map_or(true, |v| v.awaiting_release())
    }

    /// The page view's counters.
    pub fn counts(&self) -> gateway_core::console::PageCounts {
        self.view.lock().map(|v| v.counts()).unwrap_or_default()
    }

    /// Try to attach a page (refused while one is attached).
    pub(crate) fn attach(&self) -> Result<(), gateway_core::console::PageBusy> {
        self.view
            .lock()
            .map_err(|_| gateway_core::console::PageBusy)?
            .attach()
    }

    /// The attached page is gone (its socket closed, or its upgrade never completed).
    pub(crate) fn detach(&self) {
        if let Ok(mut v) = self.view.lock() {
            v.detach();
        }
    }

    /// A proctor message from the page, queued for the site; why not, if it is refused.
    fn proctor_out(&self, p: Result<ProctorMsg, String>) -> Option<String> {
        match p {
            Ok(msg) => self
                .proctor_tx
                .try_send(msg)
                .err()
                .map(|_| "too many proctor messages waiting".to_string()),
            Err(why) => Some(why),
        }
    }

    /// The page's ask about authority, for the command loop (an observer's page has no such
    /// controls, and is refused); why not, if it is refused.
    fn authority_ask(&self, a: Result<AuthorityIntent, String>) -> Option<String> {
        match a {
            Ok(_) if self.read_only() => {
                Some("an observer console cannot hold authority".to_string())
            }
            Ok(intent) => {
                if let Ok(mut slot) = self.authority.lock() {
                    *slot = Some(intent);
                }
                None
            }
            Err(why) => Some(why),
        }
    }

    /// Serve an attached page's socket until it closes, is idle for [`IDLE_CLOSE`], or
    /// `shutdown`. The page must already be [`attach`](Self::attach)ed; it is detached here
    /// however this ends.
    pub(crate) async fn serve_page<S>(
        self: Arc<Self>,
        io: S,
        sink: FrameSink,
        shutdown: Arc<AtomicBool>,
    ) where
        S: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin,
    {
        let config = WebSocketConfig::default()
            .max_message_size(Some(MAX_PAGE_MESSAGE * 4))
            .max_frame_size(Some(MAX_PAGE_MESSAGE * 4));
        let mut ws = WebSocketStream::from_raw_socket(io, Role::Server, Some(config)).await;
        let mut status = tokio::time::interval(STATUS_EVERY);
        let mut last_heard = Instant::now();
        // Relayed messages from before this page attached are not replayed to it.
        let _ = self.take_relayed();
        while !shutdown.load(Ordering::Relaxed) && last_heard.elapsed() < IDLE_CLOSE {
            tokio::select! {
                _ = self.relayed_new.notified() => {
                    for r in self.take_relayed() {
                        let text = serde_json::json!({ "proctor": r }).to_string();
                        if ws.send(Message::text(text)).await.is_err() {
                            break;
                        }
                    }
                }
                m = ws.next() => {
                    let bytes = match m {
                        Some(Ok(Message::Text(t))) => t.as_bytes().to_vec(),
                        Some(Ok(Message::Binary(b))) => b.to_vec(),
                        Some(Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_))) => continue,
                        // Closed, or a protocol error (oversized, malformed frame): done.
                        Some(Ok(Message::Close(_))) | Some(Err(_)) | None => break,
                    };
                    // Chat and telestration to the site, asking for or handing over control to
                    // the command loop: never to the page view (no intent, no heartbeat).
                    let aside = if let Some(p) = gateway_core::console::page_proctor(&bytes) {
                        Some(("proctor_refused", self.proctor_out(p)))
                    } else {
                        gateway_core::console::page_authority(&bytes)
                            .map(|a| ("refused", self.authority_ask(a)))
                    };
                    if let Some((key, refused)) = aside {
                        if let Some(why) = refused {
                            let text = serde_json::json!({ key: why }).to_string();
                            if ws.send(Message::text(text)).await.is_err() {
                                break;
                            }
                        }
                        continue;
                    }
                    last_heard = Instant::now();
                    let at = self.clock.now();
                    let result = match self.view.lock() {
                        Ok(mut v) => v.on_message(at, &bytes),
                        Err(_) => break,
                    };
                    match result {
                        Ok(newly) => {
                            for h in newly {
                                sink.on_painted(&h, Instant::now());
                            }
                        }
                        Err(e) => {
                            let text = serde_json::json!({ "refused": e.to_string() }).to_string();
                            if ws.send(Message::text(text)).await.is_err() {
                                break;
                            }
                        }
                    }
                }
                _ = status.tick() => {
                    if ws.send(Message::text(self.status())).await.is_err() {
                        break;
                    }
                }
            }
        }
        self.detach();
        let _ = ws.close(None).await;
    }
}

/// The command loop's input from the console page.
pub struct ConsoleInput {
    console: Arc<Console>,
}

impl InputSource for ConsoleInput {
    fn sample(&mut self, _since_start: Duration) -> OperatorInput {
        let now = self.console.clock.now();
        let Ok(mut v) = self.console.view.lock() else {
            return OperatorInput::default();
        };
        let i = v.intent(now);
        if self.console.read_only() {
            return OperatorInput::default();
        }
        OperatorInput {
            deadman: i.deadman,
            twist: i.twist,
            guidewire: i.guidewire,
            catheter: i.catheter,
            mode: i.mode,
        }
    }

    fn shown(&mut self, _decoded: Option<ShownFrame>) -> Option<ShownFrame> {
        let now = self.console.clock.now();
        self.console.view.lock().ok()?.shown(now)
    }

    fn console(&self) -> Option<Arc<Console>> {
        Some(self.console.clone())
    }

    fn name(&self) -> &'static str {
        "console"
    }
}
