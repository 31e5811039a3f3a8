//! The HTTP server loop: hyper (HTTP/1.1 and HTTP/2) on the station's listener, bounding
//! what idle or slow clients can hold, so that a STOP always finds a socket:
//! - a request head must arrive within [`HEADER_READ_TIMEOUT`] (slow-loris);
//! - a connection with no open request (HTTP/1 keep-alive, or HTTP/2 with no open
//!   stream, silent or not) is closed once idle for [`IDLE_TIMEOUT`] — a live SSE
//!   stream is an open request and is never cut; HTTP/2 peers are also pinged
//!   ([`H2_PING_INTERVAL`]) and dropped when they do not answer;
//! - at most [`max_connections`] connections (from `RLIMIT_NOFILE`, keeping room for the
//!   database, the devices and the STOP that comes next): at the cap, accepting one more
//!   first drops the least recently active idle connection (or, with none idle, the
//!   least recently active one); out of file descriptors, the same eviction, never a spin;
//! - a bounded graceful shutdown.

use std::collections::HashMap;
use std::convert::Infallible;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::Router;
use axum::body::Body;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto::Builder;
use hyper_util::service::TowerToHyperService;
use tokio::net::TcpListener;
use tokio::sync::Notify;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tower::ServiceExt;

/// Longest time a client may take to send a request's head (line and headers).
pub const HEADER_READ_TIMEOUT: Duration = Duration::from_secs(5);

/// Longest time a connection is kept with no open request (HTTP/1 and HTTP/2 alike).
pub const IDLE_TIMEOUT: Duration = Duration::from_secs(5);

/// HTTP/2 keep-alive: a PING this often, the peer dropped if it does not answer within
/// [`H2_PING_TIMEOUT`].
pub const H2_PING_INTERVAL: Duration = Duration::from_secs(10);
pub const H2_PING_TIMEOUT: Duration = Duration::from_secs(5);

/// Longest time in-flight requests get once shutdown starts.
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(5);

/// How long a connection asked to close gracefully (idle, shutdown) may take before it
/// is dropped: a silent HTTP/2 peer never acknowledges the GOAWAY.
const CLOSE_GRACE: Duration = Duration::from_secs(1);

/// File descriptors kept for everything but client connections (database and its
/// journal, serial devices, logs, the listener) and for the connection that comes next.
pub const FD_RESERVE: usize = 64;

/// The open-file limit (soft) of this process, if it can be read.
pub fn nofile_limit() -> Option<u64> {
    nix::sys::resource::getrlimit(nix::sys::resource::Resource::RLIMIT_NOFILE)
        .ok()
        .map(|(soft, _)| soft)
}

/// Raises the open-file soft limit to the hard limit (the common soft 1,024 is few for
/// a server); returns (before, after).
pub fn raise_nofile_limit() -> std::io::Result<(u64, u64)> {
    use nix::sys::resource::{Resource, getrlimit, setrlimit};
    let (soft, hard) = getrlimit(Resource::RLIMIT_NOFILE).map_err(std::io::Error::from)?;
    if soft < hard {
        setrlimit(Resource::RLIMIT_NOFILE, hard, hard).map_err(std::io::Error::from)?;
    }
    Ok((soft, hard.max(soft)))
}

/// How many client connections the server holds at once: the open-file limit less
/// [`FD_RESERVE`] (at least 16).
pub fn max_connections() -> usize {
    let limit = nofile_limit().unwrap_or(1024).min(1 << 20) as usize;
    limit.saturating_sub(FD_RESERVE).max(16)
}

/// One client connection as the server sees it.
struct Conn {
    /// Requests open on it (until their response body has been sent or dropped).
    active: AtomicUsize,
    /// Last request start or end, ms since [`Conns::epoch`].
    last_ms: AtomicU64,
    /// Told to close now (evicted).
    evict: Notify,
}

impl Conn {
    /// When to look again whether the connection is idle: [`IDLE_TIMEOUT`] after its
    /// last request ended, or from now while a request is open (an SSE stream).
    fn idle_check_at(&self, conns: &Conns) -> Instant {
        let now = conns.now_ms();
        let from = if self.active.load(Ordering::Relaxed) > 0 {
            now
        } else {
            self.last_ms.load(Ordering::Relaxed).min(now)
        };
        conns.epoch + Duration::from_millis(from) + IDLE_TIMEOUT
    }

    /// No open request, and none started or ended for `d`.
    fn is_idle_for(&self, conns: &Conns, d: Duration) -> bool {
        let last = self.last_ms.load(Ordering::Relaxed);
        self.active.load(Ordering::Relaxed) == 0
            && Duration::from_millis(conns.now_ms().saturating_sub(last)) >= d
    }
}

/// Every open connection, for the cap and the eviction.
struct Conns {
    epoch: Instant,
    next_id: AtomicU64,
    map: Mutex<HashMap<u64, Arc<Conn>>>,
}

impl Conns {
    fn now_ms(&self) -> u64 {
        self.epoch.elapsed().as_millis() as u64
    }

    fn add(&self) -> (u64, Arc<Conn>) {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let conn = Arc::new(Conn {
            active: AtomicUsize::new(0),
            last_ms: AtomicU64::new(self.now_ms()),
            evict: Notify::new(),
        });
        self.map
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(id, conn.clone());
        (id, conn)
    }

    fn remove(&self, id: u64) {
        self.map
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(&id);
    }

    fn len(&self) -> usize {
        self.map.lock().unwrap_or_else(|e| e.into_inner()).len()
    }

    /// Drops the least recently active idle connection (or, with none idle, the least
    /// recently active one); false when there is none.
    fn evict_one(&self) -> bool {
        let map = self.map.lock().unwrap_or_else(|e| e.into_inner());
        let key = |c: &Arc<Conn>| c.last_ms.load(Ordering::Relaxed);
        let victim = map
            .values()
            .filter(|c| c.active.load(Ordering::Relaxed) == 0)
            .min_by_key(|c| key(c))
            .or_else(|| map.values().min_by_key(|c| key(c)));
        match victim {
            Some(c) => {
                // Told once: its task drops it at once (a permit is kept if it is busy).
                c.evict.notify_one();
                c.last_ms.store(u64::MAX, Ordering::Relaxed);
                true
            }
            None => false,
        }
    }
}

/// Marks a request open on its connection until dropped (with the response body).
struct Active {
    conn: Arc<Conn>,
    conns: Arc<Conns>,
}

impl Active {
    fn new(conn: Arc<Conn>, conns: Arc<Conns>) -> Active {
        conn.active.fetch_add(1, Ordering::Relaxed);
        conn.last_ms.store(conns.now_ms(), Ordering::Relaxed);
        Active { conn, conns }
    }
}

impl Drop for Active {
    fn drop(&mut self) {
        self.conn
            .last_ms
            .store(self.conns.now_ms(), Ordering::Relaxed);
        self.conn.active.fetch_sub(1, Ordering::Relaxed);
    }
}

/// A response body that keeps its request counted as open until it is done.
struct TrackedBody {
    inner: Body,
    _active: Active,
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

/// Serves `router` on `listener` until `shutdown` resolves, then lets in-flight
/// requests finish for at most [`SHUTDOWN_GRACE`].
pub async fn serve(
    listener: TcpListener,
    router: Router,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let mut builder = Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(HEADER_READ_TIMEOUT);
    builder
        .http2()
        .timer(TokioTimer::new())
        .keep_alive_interval(H2_PING_INTERVAL)
        .keep_alive_timeout(H2_PING_TIMEOUT);
    let cap = max_connections();
    tracing::debug!(max_connections = cap, "serving HTTP");
    let conns = Arc::new(Conns {
        epoch: Instant::now(),
        next_id: AtomicU64::new(0),
        map: Mutex::new(HashMap::new()),
    });
    let closing = CancellationToken::new();
    let tasks = TaskTracker::new();
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            accepted = listener.accept() => {
                let stream = match accepted {
                    Ok((stream, _peer)) => stream,
                    Err(e) => {
                        // Out of file descriptors (or another transient error): free one
                        // and back off a moment instead of spinning.
                        tracing::warn!(error = %e, "accepting a connection failed");
                        conns.evict_one();
                        tokio::time::sleep(Duration::from_millis(10)).await;
                        continue;
                    }
                };
                if conns.len() >= cap {
                    conns.evict_one();
                }
                let _ = stream.set_nodelay(true);
                let (id, conn) = conns.add();
                let svc = {
                    let (conn, conns, router) = (conn.clone(), conns.clone(), router.clone());
                    tower::service_fn(move |req: axum::extract::Request<hyper::body::Incoming>| {
                        let active = Active::new(conn.clone(), conns.clone());
                        let fut = router.clone().oneshot(req);
                        async move {
                            let resp = fut.await.unwrap_or_else(|e: Infallible| match e {});
                            Ok::<_, Infallible>(resp.map(|inner| {
                                Body::new(TrackedBody { inner, _active: active })
                            }))
                        }
                    })
                };
                let served = builder
                    .serve_connection_with_upgrades(TokioIo::new(stream), TowerToHyperService::new(svc))
                    .into_owned();
                let (conns, closing) = (conns.clone(), closing.clone());
                tasks.spawn(async move {
                    tokio::pin!(served);
                    // Set once the connection was asked to close: dropped at this instant.
                    let mut drop_at: Option<Instant> = None;
                    loop {
                        let wake = drop_at.unwrap_or_else(|| conn.idle_check_at(&conns));
                        tokio::select! {
                            r = served.as_mut() => {
                                if let Err(e) = r {
                                    tracing::debug!(error = %e, "HTTP connection ended with an error");
                                }
                                break;
                            }
                            _ = conn.evict.notified() => {
                                tracing::debug!("HTTP connection dropped: the connection cap");
                                break;
                            }
                            _ = closing.cancelled(), if drop_at.is_none() => {
                                served.as_mut().graceful_shutdown();
                                drop_at = Some(Instant::now() + SHUTDOWN_GRACE);
                            }
                            _ = tokio::time::sleep_until(wake) => {
                                if drop_at.is_some() {
                                    break;
                                }
                                if conn.is_idle_for(&conns, IDLE_TIMEOUT) {
                                    served.as_mut().graceful_shutdown();
                                    drop_at = Some(Instant::now() + CLOSE_GRACE);
                                }
                            }
                        }
                    }
                    conns.remove(id);
                });
            }
            _ = &mut shutdown => break,
        }
    }
    drop(listener);
    closing.cancel();
    tasks.close();
    if tokio::time::timeout(SHUTDOWN_GRACE + CLOSE_GRACE, tasks.wait())
        .await
        .is_err()
    {
        tracing::warn!("HTTP connections still open after {SHUTDOWN_GRACE:?}: closing them");
    }
    Ok(())
}
