//! Serving connections: the accept loop, with a bound on open connections and timeouts for
//! connections that hold a descriptor without asking anything.
//!
//! A connection is *busy* while one of its requests is in flight (from its complete header to
//! the end of its response body), and *idle* otherwise. An idle connection is closed
//! - `header_timeout` after it was accepted when no request header has arrived yet (silent
//!   clients, clients that send half a request line and stop), and
//! - `keep_alive` after its last response when the next request's header is not complete by
//!   then (kept-alive connections nobody uses, or slow headers on them).
//!
//! (hyper's own header read timeout is off: it starts when a connection waits for a request,
//! so it would cut kept-alive connections at the header timeout.) At most `max_connections` are open: when one more arrives,
//! the oldest idle connection is closed to make room, and when every open connection is busy
//! the new one is closed at once. So thousands of slow or silent connections cost at most
//! `max_connections` descriptors, and a real request (`/healthz`) still gets in.

use std::collections::BTreeMap;
use std::convert::Infallible;
use std::future::Future;
use std::pin::{Pin, pin};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::Router;
use axum::body::Body;
use axum::extract::Request;
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::net::TcpListener;
use tokio::sync::{Notify, watch};
use tokio::time::Instant;
use tower::ServiceExt;

/// How often the accept loop looks whether many connections have closed, or memory was freed
/// elsewhere ([`crate::memory::note_freed`]), to give the freed memory back.
const TRIM_EVERY: Duration = Duration::from_secs(10);
/// This many fewer open connections than at the peak since the last look: give the freed
/// memory back.
const TRIM_AFTER_CLOSED: usize = 256;

/// The limits on connections (from the configuration's flags).
#[derive(Debug, Clone, Copy)]
pub struct ConnLimits {
    /// Most connections open at once (at least 1).
    pub max_connections: usize,
    /// A new connection's first request header must be complete within this.
    pub header_timeout: Duration,
    /// A kept-alive connection's next request header must be complete this long after its
    /// last response.
    pub keep_alive: Duration,
}

impl ConnLimits {
    /// The limits `config` asks for.
    pub fn from_config(config: &crate::config::Config) -> Self {
        ConnLimits {
            max_connections: config.max_connections.max(1),
            header_timeout: Duration::from_secs(config.header_timeout_secs.max(1)),
            keep_alive: Duration::from_secs(config.keep_alive_secs.max(1)),
        }
    }
}

/// One open connection, as the accept loop and its own task see it.
#[derive(Debug)]
struct Conn {
    /// Requests in flight (hyper's HTTP/1 serves one at a time; a count is simply robust).
    active: AtomicUsize,
    /// Whether a request has arrived on it yet.
    served: AtomicBool,
    /// When it last became idle (accepted, or a response ended).
    idle_since: Mutex<Instant>,
    /// Told to close (evicted to make room for a new connection).
    close: Notify,
    /// Woken when a request ends, to recompute the idle deadline.
    changed: Notify,
}

impl Conn {
    fn new() -> Self {
        Conn {
            active: AtomicUsize::new(0),
            served: AtomicBool::new(false),
            idle_since: Mutex::new(Instant::now()),
            close: Notify::new(),
            changed: Notify::new(),
        }
    }

    fn is_idle(&self) -> bool {
        self.active.load(Ordering::SeqCst) == 0
    }

    /// When an idle connection is to be closed; `None` while a request is in flight.
    fn deadline(&self, limits: &ConnLimits) -> Option<Instant> {
        if !self.is_idle() {
            return None;
        }
        let since = *self.idle_since.lock().expect("connection state lock");
        Some(if self.served.load(Ordering::SeqCst) {
            since + limits.keep_alive
        } else {
            since + limits.header_timeout
        })
    }
}

/// Marks its connection busy until dropped (with the response body, or with the request when
/// the handler never answered).
struct Busy(Arc<Conn>);

impl Busy {
    fn begin(conn: Arc<Conn>) -> Self {
        conn.served.store(true, Ordering::SeqCst);
        conn.active.fetch_add(1, Ordering::SeqCst);
        Busy(conn)
    }
}

impl Drop for Busy {
    fn drop(&mut self) {
        *self.0.idle_since.lock().expect("connection state lock") = Instant::now();
        self.0.active.fetch_sub(1, Ordering::SeqCst);
        self.0.changed.notify_one();
    }
}

/// A response body that keeps its connection busy until it is sent (or dropped).
struct TrackedBody {
    inner: Body,
    _busy: Busy,
}

impl http_body::Body for TrackedBody {
    type Data = bytes::Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        Pin::new(&mut self.inner).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// The open connections, oldest first.
#[derive(Debug, Default)]
struct Registry {
    next_id: u64,
    open: BTreeMap<u64, Arc<Conn>>,
}

impl Registry {
    /// Registers a new connection: its id, or `None` when all `max` open ones are busy. At the
    /// limit, the oldest idle connection is told to close and leaves the registry.
    fn admit(&mut self, conn: Arc<Conn>, max: usize) -> Option<u64> {
        if self.open.len() >= max {
            let oldest_idle = self
                .open
                .iter()
                .find(|(_, c)| c.is_idle())
                .map(|(&id, _)| id)?;
            if let Some(evicted) = self.open.remove(&oldest_idle) {
                evicted.close.notify_one();
            }
        }
        let id = self.next_id;
        self.next_id += 1;
        self.open.insert(id, conn);
        Some(id)
    }
}

/// Serves `app` on `listener` within `limits` until `shutdown` completes; then stops accepting,
/// lets every connection finish its request in flight (idle ones close at once), and returns
/// when all are closed. The caller bounds that wait.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    limits: ConnLimits,
    shutdown: impl Future<Output = ()> + Send + 'static,
) {
    let registry = Arc::new(Mutex::new(Registry::default()));
    let (stop_tx, stop_rx) = watch::channel(false);
    let mut shutdown = pin!(shutdown);
    // After a burst of connections has closed, their buffers go back to the system.
    let mut trim = tokio::time::interval(TRIM_EVERY);
    let mut peak_open = 0usize;
    loop {
        let (stream, peer) = tokio::select! {
            _ = trim.tick() => {
                let open = registry.lock().expect("connection registry lock").open.len();
                if peak_open >= open + TRIM_AFTER_CLOSED {
                    crate::memory::note_freed();
                }
                tokio::task::spawn_blocking(crate::memory::release_if_freed);
                peak_open = open;
                continue;
            }
            accepted = listener.accept() => match accepted {
                Ok(accepted) => accepted,
                Err(err) => {
                    // Out of descriptors (or a connection reset while queued): wait a little
                    // rather than spin; open connections keep being served meanwhile.
                    tracing::warn!(%err, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            () = &mut shutdown => break,
        };
        let conn = Arc::new(Conn::new());
        let admitted = {
            let mut registry = registry.lock().expect("connection registry lock");
            let admitted = registry.admit(conn.clone(), limits.max_connections);
            peak_open = peak_open.max(registry.open.len());
            admitted
        };
        let Some(id) = admitted else {
            tracing::warn!(%peer, max_connections = limits.max_connections, "every connection is busy: closing a new one");
            drop(stream);
            continue;
        };
        let _ = stream.set_nodelay(true);
        let app = app.clone();
        let registry = registry.clone();
        let stop_rx = stop_rx.clone();
        tokio::spawn(async move {
            serve_connection(stream, conn, app, limits, stop_rx).await;
            registry
                .lock()
                .expect("connection registry lock")
                .open
                .remove(&id);
        });
    }
    drop(listener);
    drop(stop_rx);
    let _ = stop_tx.send(true);
    // Every connection task holds a receiver; they are all gone when the last one ends.
    stop_tx.closed().await;
}

async fn serve_connection(
    stream: tokio::net::TcpStream,
    conn: Arc<Conn>,
    app: Router,
    limits: ConnLimits,
    mut stop_rx: watch::Receiver<bool>,
) {
    let tracked = conn.clone();
    let service = hyper::service::service_fn(move |req: Request<Incoming>| {
        let busy = Busy::begin(tracked.clone());
        let app = app.clone();
        async move {
            let response = app.oneshot(req.map(Body::new)).await?;
            Ok::<_, Infallible>(response.map(|inner| TrackedBody { inner, _busy: busy }))
        }
    });
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder
        .timer(TokioTimer::new())
        .header_read_timeout(None)
        .keep_alive(true);
    let mut connection = pin!(builder.serve_connection(TokioIo::new(stream), service));
    let mut stopping = *stop_rx.borrow();
    if stopping {
        connection.as_mut().graceful_shutdown();
    }
    loop {
        // Far enough to mean "no deadline" while a request is in flight (re-armed when it ends).
        let deadline = conn
            .deadline(&limits)
            .unwrap_or_else(|| Instant::now() + Duration::from_secs(24 * 3600));
        tokio::select! {
            served = connection.as_mut() => {
                if let Err(err) = served {
                    tracing::debug!(%err, "connection ended with an error");
                }
                return;
            }
            () = conn.close.notified() => {
                tracing::debug!("idle connection closed to make room for a new one");
                return;
            }
            () = tokio::time::sleep_until(deadline) => {
                if conn.deadline(&limits).is_some_and(|d| d <= Instant::now()) {
                    tracing::debug!("idle connection timed out");
                    return;
                }
            }
            () = conn.changed.notified() => {}
            changed = stop_rx.changed(), if !stopping => {
                stopping = true;
                if changed.is_ok() {
                    connection.as_mut().graceful_shutdown();
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_registry_evicts_the_oldest_idle_connection() {
        let mut registry = Registry::default();
        let busy = Arc::new(Conn::new());
        let _request = Busy::begin(busy.clone());
        let idle = Arc::new(Conn::new());
        assert_eq!(registry.admit(busy.clone(), 2), Some(0));
        assert_eq!(registry.admit(idle.clone(), 2), Some(1));
        let third = Arc::new(Conn::new());
        assert_eq!(registry.admit(third.clone(), 2), Some(2));
        assert!(registry.open.contains_key(&0), "the busy one stays");
        assert!(!registry.open.contains_key(&1), "the idle one made room");
        // Now the idle third one goes; then only busy ones are left and a new one is refused.
        let _third_request = Busy::begin(third.clone());
        assert_eq!(registry.admit(Arc::new(Conn::new()), 2), None);
    }

    #[test]
    fn idle_deadlines_are_the_header_timeout_then_keep_alive() {
        let limits = ConnLimits {
            max_connections: 1,
            header_timeout: Duration::from_secs(5),
            keep_alive: Duration::from_secs(60),
        };
        let conn = Arc::new(Conn::new());
        let accepted = *conn.idle_since.lock().unwrap();
        assert_eq!(
            conn.deadline(&limits),
            Some(accepted + limits.header_timeout)
        );
        let request = Busy::begin(conn.clone());
        assert_eq!(conn.deadline(&limits), None);
        drop(request);
        let ended = *conn.idle_since.lock().unwrap();
        assert_eq!(conn.deadline(&limits), Some(ended + limits.keep_alive));
    }
}
