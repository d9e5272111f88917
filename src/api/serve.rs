//! The connection loop: HTTP/1.1 over hyper with timers, so no client can hold the server.
//!
//! * **Header timeout**: a connection that has not sent complete request headers within
//!   `header_timeout` of opening (or of its previous answer, on a kept-alive connection) is
//!   closed; this is also the keep-alive idle limit.
//! * **Write stalls**: an answer the client does not read for `idle_timeout` is abandoned.
//! * **Connection cap**: at most `max_connections` at once; beyond that new connections wait
//!   in the kernel's accept queue until one closes (no file descriptor is spent on them).
//! * **Per-client cap**: with `max_per_client`, a connection from an address that already
//!   has that many open is answered `429` at once, its request unread, and closed; so one
//!   client cannot hold every slot while the others (the probes too) wait.
//! * **Shutdown**: when `shutdown` resolves, the listener closes, connections with no request
//!   in progress are closed at once, the others finish their request; whatever is still open
//!   `shutdown_grace` later is dropped. So `serve` returns at most `shutdown_grace` after
//!   `shutdown`, whatever the clients do.

use std::collections::HashMap;
use std::convert::Infallible;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::ConnectInfo;
use axum::http::{HeaderValue, Request, Response, header};
use axum::response::IntoResponse;
use http_body::{Frame, SizeHint};
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Semaphore, watch};
use tokio::task::JoinSet;
use tower::ServiceExt;

use super::{ApiError, AppState, router, worker_router};
use crate::metrics::Metrics;

/// Timeouts and caps of the connection loop (see the module docs).
#[derive(Debug, Clone, Copy)]
pub struct ConnLimits {
    /// Longest wait for complete request headers (`--header-timeout`).
    pub header_timeout: Duration,
    /// Longest stall of an answer the client does not read (`--idle-timeout`).
    pub idle_timeout: Duration,
    /// Connections served at once (`--max-connections`).
    pub max_connections: usize,
    /// After shutdown starts, how long requests in progress may take (`--shutdown-grace`).
    pub shutdown_grace: Duration,
    /// Connections one client address may have open at once
    /// (`--max-connections-per-client`); `None`: as many as `max_connections`.
    pub max_per_client: Option<usize>,
}

impl Default for ConnLimits {
    fn default() -> Self {
        ConnLimits {
            header_timeout: Duration::from_secs(30),
            idle_timeout: Duration::from_secs(60),
            max_connections: 1000,
            shutdown_grace: Duration::from_secs(10),
            max_per_client: None,
        }
    }
}

/// Serve [`router`]`(state)` on `listener` until `shutdown` resolves, then close the
/// listener and return within `limits.shutdown_grace`.
pub async fn serve(
    listener: TcpListener,
    state: AppState,
    limits: ConnLimits,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let metrics = state.inner.metrics.clone();
    serve_app(listener, router(state), metrics, limits, shutdown).await
}

/// Serve a worker's probes and metrics ([`worker_router`]) on `listener`, with the same
/// connection loop as [`serve`].
pub async fn serve_worker(
    listener: TcpListener,
    state: AppState,
    limits: ConnLimits,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let metrics = state.inner.metrics.clone();
    serve_app(listener, worker_router(state), metrics, limits, shutdown).await
}

async fn serve_app(
    listener: TcpListener,
    app: axum::Router,
    metrics: Arc<Metrics>,
    limits: ConnLimits,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let slots = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    let clients = Arc::new(Clients::default());
    let refusals = Arc::new(Semaphore::new(MAX_REFUSALS));
    let (stop_tx, stop_rx) = watch::channel(false);
    let mut conns = JoinSet::new();
    let mut accept_errors = AcceptErrors::default();
    tokio::pin!(shutdown);
    loop {
        while conns.try_join_next().is_some() {}
        let slot = tokio::select! {
            () = &mut shutdown => break,
            s = slots.clone().acquire_owned() => match s {
                Ok(s) => s,
                Err(_) => break,
            },
        };
        let accepted = tokio::select! {
            () = &mut shutdown => break,
            a = listener.accept() => a,
        };
        let (stream, peer) = match accepted {
            Ok(a) => a,
            Err(e) => {
                // Out of file descriptors (EMFILE) and the like: wait instead of spinning,
                // and say so once per ten seconds (every 100 ms wrote 3.7 MB of log an hour).
                accept_errors.note(&e);
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        let share = match limits.max_per_client {
            Some(cap) => match clients.admit(peer.ip(), cap) {
                Some(share) => Some(share),
                None => {
                    // A refusal takes no served slot (a flood of refused connections held
                    // them all), but one of its own few; with none free it is dropped.
                    drop(slot);
                    metrics.connection_refused();
                    if let Ok(turn) = refusals.clone().try_acquire_owned() {
                        conns.spawn(async move {
                            let _turn = turn;
                            refuse_busy_client(stream, cap).await;
                        });
                    }
                    continue;
                }
            },
            None => None,
        };
        let conn = Conn {
            app: app.clone(),
            peer,
            limits,
            metrics: metrics.clone(),
        };
        let stop = stop_rx.clone();
        conns.spawn(async move {
            let _slot = (slot, share);
            conn.run(stream, stop).await;
        });
    }
    drop(listener);
    let _ = stop_tx.send(true);
    let open = conns.len();
    let finished = tokio::time::timeout(limits.shutdown_grace, async {
        while conns.join_next().await.is_some() {}
    })
    .await;
    if finished.is_err() {
        tracing::warn!(
            connections = conns.len(),
            of = open,
            grace = %humantime::format_duration(limits.shutdown_grace),
            "shutdown: dropping connections still open after the grace period"
        );
        conns.shutdown().await;
    }
    Ok(())
}

/// The connections open per client address, for the per-client cap.
#[derive(Debug, Default)]
struct Clients(Mutex<HashMap<IpAddr, usize>>);

impl Clients {
    /// Count one more connection from `ip`, unless it already has `cap` open; the share
    /// returned uncounts it when dropped.
    fn admit(self: &Arc<Self>, ip: IpAddr, cap: usize) -> Option<ClientShare> {
        let ip = client_of(ip);
        let mut open = self.0.lock().unwrap_or_else(|e| e.into_inner());
        let n = open.entry(ip).or_default();
        if *n >= cap {
            return None;
        }
        *n += 1;
        Some(ClientShare {
            clients: self.clone(),
            ip,
        })
    }
}

/// The client an address belongs to: an IPv4 address (also written IPv4-mapped, as on a
/// dual-stack socket), or an IPv6 address's /64, the block one host or site is given: a
/// client with a /64 could open a connection from each of its 2⁶⁴ addresses.
fn client_of(ip: IpAddr) -> IpAddr {
    match ip.to_canonical() {
        IpAddr::V6(v6) => IpAddr::V6((u128::from(v6) & !u128::from(u64::MAX)).into()),
        v4 => v4,
    }
}

/// One connection counted against its client's share.
#[derive(Debug)]
struct ClientShare {
    clients: Arc<Clients>,
    ip: IpAddr,
}

impl Drop for ClientShare {
    fn drop(&mut self) {
        let mut open = self.clients.0.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(n) = open.get_mut(&self.ip) {
            *n -= 1;
            if *n == 0 {
                open.remove(&self.ip);
            }
        }
    }
}

/// How long a refused connection may take to be answered and closed: a client that does
/// not read, or keeps sending, is dropped then.
const REFUSAL_TIME: Duration = Duration::from_secs(1);
/// Refused connections answered at once; more are closed without an answer. They hold no
/// slot of `max_connections`.
const MAX_REFUSALS: usize = 64;
/// What a refused connection may send before it is dropped: a request's headers, not its
/// body (a 1 GB body was read at full speed).
const REFUSAL_READ: u64 = 64 * 1024;

/// Answer `429` ([`ApiError::TooManyConnections`]) on a connection over its client's
/// share, without reading the request, and close it within [`REFUSAL_TIME`]. What the
/// client sends meanwhile (up to [`REFUSAL_READ`]) is read and dropped, so that closing
/// does not reset the connection before the answer is read.
async fn refuse_busy_client(mut stream: TcpStream, cap: usize) {
    let mut resp = ApiError::TooManyConnections(cap).into_response();
    // What the router's layers add to every answer (this one never reaches the router).
    let h = resp.headers_mut();
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    let answer = http1_bytes(resp).await;
    let _ = tokio::time::timeout(REFUSAL_TIME, async {
        stream.write_all(&answer).await?;
        stream.shutdown().await?;
        tokio::io::copy(
            &mut (&mut stream).take(REFUSAL_READ),
            &mut tokio::io::sink(),
        )
        .await?;
        Ok::<_, std::io::Error>(())
    })
    .await;
}

/// `resp` as HTTP/1.1 bytes, its body whole (an error answer, a few hundred bytes).
async fn http1_bytes(resp: Response<Body>) -> Vec<u8> {
    let (parts, body) = resp.into_parts();
    let body = axum::body::to_bytes(body, 64 * 1024)
        .await
        .unwrap_or_default();
    let mut head = format!(
        "HTTP/1.1 {} {}\r\n",
        parts.status.as_u16(),
        parts.status.canonical_reason().unwrap_or("")
    );
    for (name, value) in &parts.headers {
        if let Ok(value) = value.to_str() {
            head.push_str(&format!("{name}: {value}\r\n"));
        }
    }
    head.push_str(&format!("content-length: {}\r\n\r\n", body.len()));
    let mut out = head.into_bytes();
    out.extend_from_slice(&body);
    out
}

/// Failed accepts (out of file descriptors, mostly), logged at most once per
/// [`AcceptErrors::EVERY`] with the count since the last line.
#[derive(Default)]
struct AcceptErrors {
    last: Option<std::time::Instant>,
    unlogged: u64,
}

impl AcceptErrors {
    const EVERY: Duration = Duration::from_secs(10);

    /// Count a failed accept; log it (and the ones not logged since) when the last line
    /// is older than [`AcceptErrors::EVERY`]. Whether it logged.
    fn note(&mut self, e: &std::io::Error) -> bool {
        self.unlogged += 1;
        if self.last.is_some_and(|t| t.elapsed() < Self::EVERY) {
            return false;
        }
        tracing::warn!(error = %e, failures = self.unlogged, "accept failed; retrying every 100 ms (logged once per 10 s)");
        self.last = Some(std::time::Instant::now());
        self.unlogged = 0;
        true
    }
}

/// One accepted connection.
struct Conn {
    app: axum::Router,
    peer: SocketAddr,
    limits: ConnLimits,
    metrics: Arc<Metrics>,
}

impl Conn {
    async fn run(self, stream: TcpStream, mut stop: watch::Receiver<bool>) {
        let _open = self.metrics.connection_opened();
        let _ = stream.set_nodelay(true);
        let busy = Arc::new(AtomicUsize::new(0));
        let io = TokioIo::new(WriteStall::new(stream, self.limits.idle_timeout));
        let (peer, count, app) = (self.peer, busy.clone(), self.app.clone());
        let svc = tower::service_fn(move |mut req: Request<Incoming>| {
            // In progress from its headers until its answer is written (hyper drops the
            // answer's body then) or the connection is dropped.
            let guard = Busy::new(count.clone());
            req.extensions_mut().insert(ConnectInfo(peer));
            let app = app.clone();
            async move {
                let resp: Response<Body> = app.oneshot(req).await?;
                Ok::<_, Infallible>(resp.map(|inner| {
                    Body::new(Tracked {
                        inner,
                        _guard: guard,
                    })
                }))
            }
        });
        let mut http = hyper::server::conn::http1::Builder::new();
        http.timer(TokioTimer::new())
            .header_read_timeout(self.limits.header_timeout)
            .keep_alive(true);
        let conn = http.serve_connection(io, TowerToHyperService::new(svc));
        tokio::pin!(conn);
        tokio::select! {
            r = conn.as_mut() => {
                if let Err(e) = r {
                    tracing::debug!(peer = %self.peer, error = %e, "connection ended with an error");
                }
            }
            () = async {
                let _ = stop.wait_for(|s| *s).await;
            } => {
                // Nothing in progress (idle, or headers still arriving): close now.
                if busy.load(Ordering::SeqCst) == 0 {
                    return;
                }
                conn.as_mut().graceful_shutdown();
                let _ = conn.as_mut().await;
            }
        }
    }
}

/// Counts a request in progress on its connection while alive.
struct Busy(Arc<AtomicUsize>);

impl Busy {
    fn new(count: Arc<AtomicUsize>) -> Self {
        count.fetch_add(1, Ordering::SeqCst);
        Busy(count)
    }
}

impl Drop for Busy {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// An answer's body that keeps its request counted as in progress until hyper drops it.
struct Tracked {
    inner: Body,
    _guard: Busy,
}

impl http_body::Body for Tracked {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        Pin::new(&mut self.inner).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

/// A stream whose writes fail with `TimedOut` when they make no progress for `limit` (the
/// client stopped reading); reads are untouched.
struct WriteStall {
    inner: TcpStream,
    limit: Duration,
    stalled: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl WriteStall {
    fn new(inner: TcpStream, limit: Duration) -> Self {
        WriteStall {
            inner,
            limit,
            stalled: None,
        }
    }

    /// Map a write-side poll: progress clears the stall timer, `Pending` arms it, and a
    /// timer that has run out turns `Pending` into an error.
    fn watch<T>(
        &mut self,
        cx: &mut Context<'_>,
        p: Poll<std::io::Result<T>>,
    ) -> Poll<std::io::Result<T>> {
        if p.is_ready() {
            self.stalled = None;
            return p;
        }
        let limit = self.limit;
        let timer = self
            .stalled
            .get_or_insert_with(|| Box::pin(tokio::time::sleep(limit)));
        if timer.as_mut().poll(cx).is_ready() {
            return Poll::Ready(Err(std::io::Error::new(
                std::io::ErrorKind::TimedOut,
                format!("the client read nothing of the answer for {limit:?}"),
            )));
        }
        Poll::Pending
    }
}

impl AsyncRead for WriteStall {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl AsyncWrite for WriteStall {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        let p = Pin::new(&mut self.inner).poll_write(cx, buf);
        self.watch(cx, p)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        let p = Pin::new(&mut self.inner).poll_write_vectored(cx, bufs);
        self.watch(cx, p)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        let p = Pin::new(&mut self.inner).poll_flush(cx);
        self.watch(cx, p)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        let p = Pin::new(&mut self.inner).poll_shutdown(cx);
        self.watch(cx, p)
    }
}

#[cfg(test)]
mod tests {
    use super::{AcceptErrors, client_of};

    /// A burst of failed accepts (a process out of file descriptors retries every 100 ms)
    /// writes one log line, not one per failure; the count goes into the next line.
    #[test]
    fn failed_accepts_are_logged_once_per_interval() {
        let e = std::io::Error::from_raw_os_error(24);
        let mut errors = AcceptErrors::default();
        let logged = (0..1000).filter(|_| errors.note(&e)).count();
        assert_eq!(logged, 1);
        assert_eq!(errors.unlogged, 999);
        errors.last = Some(std::time::Instant::now() - AcceptErrors::EVERY);
        assert!(errors.note(&e));
        assert_eq!(errors.unlogged, 0);
    }

    /// One client per IPv4 address, however written, and per IPv6 /64: addresses of one
    /// /64 share a cap (a client could rotate through them), other /64s do not.
    #[test]
    fn clients_are_ipv4_addresses_and_ipv6_slash_64s() {
        let ip = |s: &str| s.parse::<std::net::IpAddr>().unwrap();
        assert_eq!(client_of(ip("::ffff:192.0.2.7")), ip("192.0.2.7"));
        assert_ne!(client_of(ip("192.0.2.7")), client_of(ip("192.0.2.8")));
        assert_eq!(client_of(ip("2001:db8:1:2::1")), ip("2001:db8:1:2::"));
        assert_eq!(
            client_of(ip("2001:db8:1:2:ffff:ffff:ffff:ffff")),
            client_of(ip("2001:db8:1:2::1"))
        );
        assert_ne!(
            client_of(ip("2001:db8:1:3::1")),
            client_of(ip("2001:db8:1:2::1"))
        );
        assert_eq!(client_of(ip("::1")), ip("::"));
    }
}
