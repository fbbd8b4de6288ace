//! The REST API's TCP listener and what each connection may hold: the bounds axum's own
//! lacks, so that slow or idle clients cannot hold the door against everyone else
//! (slowloris; docs/reliability.md).
//!
//! - **A cap sized by descriptors**: at most `max_connections` at once (by default from the
//!   process's descriptor limit, [`default_max_connections`]). When the cap is reached, the
//!   connection that has held its place longest *without a request in progress* (headers
//!   not yet complete, or a keep-alive connection between requests) is closed to admit the
//!   new one; only when every connection is inside a request is the new one refused, at once,
//!   with a 503.
//! - **A header deadline not reset by bytes**: a request's headers must be complete within
//!   `header_timeout` of its first byte (a new connection's first request: of the accept),
//!   however slowly they trickle; a keep-alive connection may wait `idle` for its next request.
//!   Headers larger than [`MAX_HEADER_BYTES`] close the connection.
//! - **A minimum body rate**: after `header_timeout` of grace, a request body must have come
//!   at `min_body_rate` bytes per second on average ([`MinRateBody`], answered 408).
//! - **An idle timeout inside a request**: a request whose connection neither sends nor takes
//!   a byte for `idle` (a download nobody reads, an upgraded WebSocket gone quiet) is closed.
//!
//! "A request in progress" is known from the service side: [`track_requests`] (the outermost
//! layer) marks it from the moment hyper hands over the parsed headers until the response
//! body has been handed back, and for good on a connection upgraded to a WebSocket.
//!
//! Owns: sockets, their places and deadlines. Does not touch the registry or any simulation.

use std::collections::BTreeMap;
use std::future::Future as _;
use std::net::IpAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll, Waker};
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::{ConnectInfo, Request};
use axum::http::StatusCode;
use axum::middleware::Next;
use axum::response::{IntoResponse as _, Response};
use parking_lot::Mutex;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::time::{Instant, Sleep};

/// Most bytes a request's headers may take; a connection past it is closed (hyper's own
/// limit is about 400 KiB a connection, which times the cap is too much memory to let a
/// client hold).
pub const MAX_HEADER_BYTES: usize = 32 << 10;
/// Descriptors kept for everything but HTTP connections (Zenoh links, recordings, replays,
/// Foxglove clients, downloads' files).
pub const RESERVED_DESCRIPTORS: u64 = 1024;
/// The default cap's ceiling: memory, not descriptors, bounds it beyond (about 10 KiB of
/// buffers for an idle connection, up to [`MAX_HEADER_BYTES`] more for one sending headers).
pub const MAX_DEFAULT_CONNECTIONS: usize = 16_384;

const NO_BODY: u64 = u64::MAX;

/// The deadlines every connection is held to.
#[derive(Debug, Clone, Copy)]
pub struct Policy {
    pub max_connections: usize,
    /// Headers complete within this of their first byte (of the accept, for a new connection).
    pub header_timeout: Duration,
    /// A keep-alive connection's wait for its next request, and the longest a request's
    /// connection may make no progress.
    pub idle: Duration,
    /// Slowest average request body after `header_timeout` of grace [bytes/s].
    pub min_body_rate: f64,
}

/// The connection cap from the descriptor limit: all but [`RESERVED_DESCRIPTORS`], at most
/// [`MAX_DEFAULT_CONNECTIONS`], at least 64.
pub fn default_max_connections(descriptor_limit: u64) -> usize {
    let free = descriptor_limit.saturating_sub(RESERVED_DESCRIPTORS);
    usize::try_from(free).unwrap_or(usize::MAX).clamp(64, MAX_DEFAULT_CONNECTIONS)
}

/// Raise the soft descriptor limit to the hard one, as servers do (the soft one is often
/// 1024), and return the limit in force afterwards (`u64::MAX`: unlimited).
pub fn raise_descriptor_limit() -> u64 {
    use rustix::process::{getrlimit, setrlimit, Resource};
    let mut limit = getrlimit(Resource::Nofile);
    if limit.current != limit.maximum {
        limit.current = limit.maximum;
        if let Err(e) = setrlimit(Resource::Nofile, limit) {
            tracing::warn!("raising the descriptor limit to its hard limit: {e}");
        }
    }
    // None is "unlimited".
    getrlimit(Resource::Nofile).current.unwrap_or(u64::MAX)
}

/// Counters of what the bounds did, for `/metrics`.
#[derive(Debug, Default)]
pub struct ConnectionStats {
    pub accepted: AtomicU64,
    /// Closed to admit a new connection while the cap was reached.
    pub evicted: AtomicU64,
    /// Refused at once: the cap was reached and every connection was inside a request.
    pub refused: AtomicU64,
    /// Closed because their headers did not complete in time (or grew too large).
    pub header_timeouts: AtomicU64,
    /// Request bodies refused for coming slower than the minimum rate.
    pub slow_bodies: AtomicU64,
    /// Closed for making no progress inside a request, or between requests.
    pub idle_timeouts: AtomicU64,
}

/// Every open connection, and the policy they are held to.
#[derive(Debug)]
pub struct Connections {
    pub policy: Policy,
    pub stats: ConnectionStats,
    open: Mutex<BTreeMap<u64, Arc<Connection>>>,
    next_id: AtomicU64,
    epoch: Instant,
}

impl Connections {
    pub fn new(policy: Policy) -> Arc<Self> {
        let policy = Policy { max_connections: policy.max_connections.max(1), ..policy };
        Arc::new(Self {
            policy,
            stats: ConnectionStats::default(),
            open: Mutex::new(BTreeMap::new()),
            next_id: AtomicU64::new(0),
            epoch: Instant::now(),
        })
    }

    /// Connections open now.
    pub fn len(&self) -> usize {
        self.open.lock().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn now_ns(&self) -> u64 {
        u64::try_from(self.epoch.elapsed().as_nanos()).unwrap_or(u64::MAX)
    }

    /// A place for a connection from `peer`: free, or taken from the connection idle longest
    /// of the peer address that holds the most idle ones (so that a flood from one host
    /// makes room out of its own places first). `None`: every connection is inside a request.
    fn admit(self: &Arc<Self>, peer: IpAddr) -> Option<Arc<Connection>> {
        let mut open = self.open.lock();
        if open.len() >= self.policy.max_connections {
            // O(open) only while the cap is reached: well under a millisecond at the default cap.
            let mut idle: BTreeMap<IpAddr, (usize, u64, u64)> = BTreeMap::new();
            for c in open.values().filter(|c| !c.busy()) {
                let since = c.idle_since_ns.load(Ordering::Relaxed);
                let e = idle.entry(c.peer).or_insert((0, u64::MAX, c.id));
                e.0 += 1;
                if since < e.1 {
                    (e.1, e.2) = (since, c.id);
                }
            }
            // Most idle places, then the one idle longest; with none idle, the request that has
            // been receiving its body longest (slow bodies cannot hold every place either).
            let id = match idle.into_values().max_by_key(|&(n, since, _)| (n, std::cmp::Reverse(since))) {
                Some((_, _, id)) => id,
                None => open.values().filter_map(|c| Some((c.receiving_since_ns()?, c.id))).min()?.1,
            };
            if let Some(victim) = open.remove(&id) {
                victim.evict();
            }
            self.stats.evicted.fetch_add(1, Ordering::Relaxed);
        }
        let now = self.now_ns();
        let c = Arc::new(Connection {
            id: self.next_id.fetch_add(1, Ordering::Relaxed),
            peer: host_of(peer),
            started: AtomicU64::new(0),
            finished: AtomicU64::new(0),
            upgraded: AtomicBool::new(false),
            body_since_ns: AtomicU64::new(NO_BODY),
            idle_since_ns: AtomicU64::new(now),
            evicted: AtomicBool::new(false),
            waker: Mutex::new(None),
            all: Arc::downgrade(self),
        });
        open.insert(c.id, c.clone());
        self.stats.accepted.fetch_add(1, Ordering::Relaxed);
        Some(c)
    }

    fn remove(&self, id: u64) {
        self.open.lock().remove(&id);
    }
}

/// The unit the cap's fairness counts by: an IPv4 address, or an IPv6 address's /64 (a host
/// is usually given a whole /64, so one attacker could otherwise be many addresses).
fn host_of(peer: IpAddr) -> IpAddr {
    match peer {
        IpAddr::V4(_) => peer,
        IpAddr::V6(a) => match a.to_ipv4_mapped() {
            Some(v4) => IpAddr::V4(v4),
            None => IpAddr::V6(std::net::Ipv6Addr::from(a.to_bits() & !((1u128 << 64) - 1))),
        },
    }
}

/// One connection as the cap and the request tracking see it.
#[derive(Debug)]
pub struct Connection {
    id: u64,
    /// Its peer's host: the address, an IPv6 one as its /64 (one host's usual share).
    peer: IpAddr,
    /// Requests whose headers hyper handed over, and those whose response body was handed back.
    started: AtomicU64,
    finished: AtomicU64,
    /// Upgraded (a WebSocket): in progress for good.
    upgraded: AtomicBool,
    /// When its request's body began to be read, while it is being read [ns of the table's
    /// epoch]; [`NO_BODY`] otherwise.
    body_since_ns: AtomicU64,
    /// When it last had no request in progress (its accept, or its last response) [ns of
    /// the table's epoch].
    idle_since_ns: AtomicU64,
    evicted: AtomicBool,
    /// Its task's waker while it waits to read: an eviction wakes it to close.
    waker: Mutex<Option<Waker>>,
    all: std::sync::Weak<Connections>,
}

impl Connection {
    /// Inside a request. SeqCst with `evict` and `track_requests`: a request that starts as
    /// its connection is chosen for eviction sees the eviction, or the evictor sees it.
    fn busy(&self) -> bool {
        self.upgraded.load(Ordering::SeqCst)
            || self.started.load(Ordering::SeqCst) != self.finished.load(Ordering::SeqCst)
    }

    /// Since when its request has been receiving its body, while it is (a slow body holds a
    /// place; at a full cap with nothing idle, the oldest such is closed for the newcomer).
    fn receiving_since_ns(&self) -> Option<u64> {
        let t = self.body_since_ns.load(Ordering::SeqCst);
        (t != NO_BODY).then_some(t)
    }

    fn evict(&self) {
        self.evicted.store(true, Ordering::SeqCst);
        if let Some(w) = self.waker.lock().take() {
            w.wake();
        }
    }

    fn policy(&self) -> Option<Policy> {
        self.all.upgrade().map(|a| a.policy)
    }

    /// Count one more of what `counter` picks.
    fn count(&self, counter: impl FnOnce(&ConnectionStats) -> &AtomicU64) {
        if let Some(a) = self.all.upgrade() {
            counter(&a.stats).fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// The connection a request came on, for [`track_requests`] (axum's `ConnectInfo`).
#[derive(Debug, Clone)]
pub struct ConnHandle(Option<Arc<Connection>>);

impl axum::extract::connect_info::Connected<axum::serve::IncomingStream<'_, BoundedListener>> for ConnHandle {
    fn connect_info(stream: axum::serve::IncomingStream<'_, BoundedListener>) -> Self {
        Self(Some(stream.io().conn.clone()))
    }
}

/// A listener whose connections take a place under the cap, and are held to the deadlines.
#[derive(Debug)]
pub struct BoundedListener {
    inner: TcpListener,
    connections: Arc<Connections>,
}

impl BoundedListener {
    pub fn new(inner: TcpListener, connections: Arc<Connections>) -> Self {
        Self { inner, connections }
    }
}

impl axum::serve::Listener for BoundedListener {
    type Io = BoundedStream;
    type Addr = std::net::SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        loop {
            match self.inner.accept().await {
                Ok((stream, addr)) => {
                    let _ = stream.set_nodelay(true);
                    let Some(conn) = self.connections.admit(addr.ip()) else {
                        self.connections.stats.refused.fetch_add(1, Ordering::Relaxed);
                        refuse(&stream, self.connections.policy.max_connections);
                        continue;
                    };
                    let policy = self.connections.policy;
                    let io = BoundedStream {
                        stream,
                        conn,
                        phase_of: 0,
                        header_started: None,
                        header_bytes: 0,
                        accepted: Instant::now(),
                        last_progress: Instant::now(),
                        policy,
                        timer: Box::pin(tokio::time::sleep(policy.header_timeout)),
                    };
                    return (io, addr);
                }
                Err(e) => {
                    // Out of descriptors, or a connection reset before accept: wait a little.
                    tracing::warn!("accepting an HTTP connection: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            }
        }
    }

    fn local_addr(&self) -> std::io::Result<Self::Addr> {
        self.inner.local_addr()
    }
}

/// Every place is inside a request: say so and close (best effort, never waits).
fn refuse(stream: &TcpStream, cap: usize) {
    let body = format!(
        r#"{{"type":"about:blank","title":"Service Unavailable","status":503,"detail":"the server has {cap} HTTP connections, every one inside a request: try again shortly","limit":"{cap} connections"}}"#
    );
    let text = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/problem+json\r\nretry-after: 1\r\nconnection: close\r\ncontent-length: {}\r\n\r\n{body}",
        body.len()
    );
    let _ = stream.try_write(text.as_bytes());
}

/// Why a connection was closed by its bounds.
fn closed(kind: std::io::ErrorKind, why: String) -> std::io::Error {
    std::io::Error::new(kind, why)
}

/// One connection: its place, and the deadline it is held to now.
#[derive(Debug)]
pub struct BoundedStream {
    stream: TcpStream,
    conn: Arc<Connection>,
    /// `finished` when the current request-less phase began (a change means a new phase).
    phase_of: u64,
    /// The first byte of the headers being read, if any has come since the last request.
    header_started: Option<Instant>,
    header_bytes: usize,
    accepted: Instant,
    last_progress: Instant,
    policy: Policy,
    timer: Pin<Box<Sleep>>,
}

enum Deadline {
    Headers(Instant),
    KeepAlive(Instant),
    Progress(Instant),
}

impl BoundedStream {
    /// The deadline in force: headers (from their first byte, or the accept), the wait for a
    /// keep-alive's next request, or progress inside a request.
    fn deadline(&mut self) -> Deadline {
        if self.conn.busy() {
            self.header_started = None;
            self.header_bytes = 0;
            return Deadline::Progress(self.last_progress + self.policy.idle);
        }
        let finished = self.conn.finished.load(Ordering::Acquire);
        if finished != self.phase_of {
            // A response went out since: a new wait for the next request begins.
            self.phase_of = finished;
            self.header_started = None;
            self.header_bytes = 0;
        }
        match self.header_started {
            // A new connection's first request: from its accept, whenever its first byte came.
            _ if finished == 0 => Deadline::Headers(self.accepted + self.policy.header_timeout),
            Some(t) => Deadline::Headers(t + self.policy.header_timeout),
            None => Deadline::KeepAlive(self.last_progress + self.policy.idle),
        }
    }

    /// Pending: is the deadline in force past? Then the connection fails (and closes).
    fn check<T>(&mut self, cx: &mut Context<'_>) -> Poll<std::io::Result<T>> {
        // Whatever it waits for (to read or to write), an eviction wakes it.
        {
            let mut w = self.conn.waker.lock();
            if !w.as_ref().is_some_and(|w| w.will_wake(cx.waker())) {
                *w = Some(cx.waker().clone());
            }
        }
        // Evicted before the waker was in place.
        if let Some(p) = self.evicted() {
            return p;
        }
        let (at, kind) = match self.deadline() {
            Deadline::Headers(at) => (at, 0),
            Deadline::KeepAlive(at) => (at, 1),
            Deadline::Progress(at) => (at, 2),
        };
        if self.timer.deadline() != at {
            self.timer.as_mut().reset(at);
        }
        match self.timer.as_mut().poll(cx) {
            Poll::Ready(()) => {
                let why = match kind {
                    0 => {
                        self.conn.count(|s| &s.header_timeouts);
                        format!("request headers not complete within {:?}: closed", self.policy.header_timeout)
                    }
                    1 => {
                        self.conn.count(|s| &s.idle_timeouts);
                        format!("no request for {:?} on a keep-alive connection: closed", self.policy.idle)
                    }
                    _ => {
                        self.conn.count(|s| &s.idle_timeouts);
                        format!("no progress for {:?}: closed", self.policy.idle)
                    }
                };
                Poll::Ready(Err(closed(std::io::ErrorKind::TimedOut, why)))
            }
            Poll::Pending => Poll::Pending,
        }
    }

    fn evicted<T>(&self) -> Option<Poll<std::io::Result<T>>> {
        self.conn.evicted.load(Ordering::Acquire).then(|| {
            Poll::Ready(Err(closed(
                std::io::ErrorKind::ConnectionAborted,
                "closed to admit a new connection: the server was at its connection cap and this one had no request in progress".into(),
            )))
        })
    }
}

impl Drop for BoundedStream {
    fn drop(&mut self) {
        if let Some(all) = self.conn.all.upgrade() {
            all.remove(self.conn.id);
        }
    }
}

impl AsyncRead for BoundedStream {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<std::io::Result<()>> {
        if let Some(p) = self.evicted() {
            return p;
        }
        // hyper asks for more bytes with no request in progress: its headers are not complete
        // in what it has (a read may also bring body bytes, so the size is judged here, not
        // where they are read).
        if self.header_bytes > MAX_HEADER_BYTES && !self.conn.busy() {
            let _ = self.deadline();
            if self.header_bytes > MAX_HEADER_BYTES {
                self.conn.count(|s| &s.header_timeouts);
                return Poll::Ready(Err(closed(
                    std::io::ErrorKind::InvalidData,
                    format!("request headers larger than {MAX_HEADER_BYTES} bytes: closed"),
                )));
            }
        }
        let before = buf.filled().len();
        match Pin::new(&mut self.stream).poll_read(cx, buf) {
            Poll::Ready(r) => {
                let n = buf.filled().len() - before;
                let now = Instant::now();
                self.last_progress = now;
                if n > 0 && !self.conn.busy() {
                    // Bytes of the next request's headers (the phase is settled first).
                    let _ = self.deadline();
                    self.header_started.get_or_insert(now);
                    self.header_bytes += n;
                }
                Poll::Ready(r)
            }
            Poll::Pending => self.check(cx),
        }
    }
}

impl AsyncWrite for BoundedStream {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<std::io::Result<usize>> {
        if let Some(p) = self.evicted() {
            return p;
        }
        match Pin::new(&mut self.stream).poll_write(cx, buf) {
            Poll::Ready(r) => {
                self.last_progress = Instant::now();
                Poll::Ready(r)
            }
            Poll::Pending => self.check(cx),
        }
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        match Pin::new(&mut self.stream).poll_flush(cx) {
            Poll::Ready(r) => Poll::Ready(r),
            Poll::Pending => self.check(cx),
        }
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }
}

/// One request in progress on its connection, until its response body is handed back.
struct InProgress(Arc<Connection>);

impl Drop for InProgress {
    fn drop(&mut self) {
        if let Some(all) = self.0.all.upgrade() {
            self.0.idle_since_ns.store(all.now_ns(), Ordering::Relaxed);
        }
        self.0.finished.fetch_add(1, Ordering::AcqRel);
    }
}

/// The outermost layer: marks a request in progress on its connection (so that the cap does
/// not close it, and its headers' deadline no longer runs), holds its body to the minimum
/// rate, and keeps an upgraded connection in progress for good.
pub async fn track_requests(req: Request, next: Next) -> Response {
    let Some(conn) = req.extensions().get::<ConnectInfo<ConnHandle>>().and_then(|c| c.0 .0.clone()) else {
        return next.run(req).await;
    };
    conn.started.fetch_add(1, Ordering::SeqCst);
    let guard = InProgress(conn.clone());
    if conn.evicted.load(Ordering::SeqCst) {
        // Chosen to make room just as this request came: its answer could not be written,
        // so it does nothing (a create that the client would never hear of).
        // (Problem details written here: `common` uses this module, not the other way.)
        let body = r#"{"type":"about:blank","title":"Service Unavailable","status":503,"detail":"this connection was closed to admit another: retry"}"#;
        return (
            StatusCode::SERVICE_UNAVAILABLE,
            [(axum::http::header::CONTENT_TYPE, "application/problem+json")],
            body,
        )
            .into_response();
    }
    let req = match conn.policy() {
        Some(p) if p.min_body_rate > 0.0 => {
            req.map(|b| Body::new(MinRateBody::new(b, p.min_body_rate, p.header_timeout, conn.clone())))
        }
        _ => req,
    };
    let res = next.run(req).await;
    if res.status() == StatusCode::SWITCHING_PROTOCOLS {
        conn.upgraded.store(true, Ordering::Release);
    }
    res.map(|b| Body::new(Guarded { inner: b, _guard: guard }))
}

/// A response body that ends its request's progress when hyper is done with it.
struct Guarded {
    inner: Body,
    _guard: InProgress,
}

impl http_body::Body for Guarded {
    type Data = Bytes;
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

/// A request body that came slower than the minimum rate (answered 408).
#[derive(Debug, thiserror::Error)]
#[error("the request body came slower than {min_rate} bytes/s ({received} bytes in {elapsed_s:.1} s)")]
pub struct SlowBody {
    pub min_rate: f64,
    pub received: u64,
    pub elapsed_s: f64,
}

/// A request body held to an average of `min_rate` bytes/s after `grace`.
#[derive(Debug)]
pub struct MinRateBody {
    inner: Body,
    started: Instant,
    received: u64,
    min_rate: f64,
    grace: Duration,
    timer: Pin<Box<Sleep>>,
    conn: Arc<Connection>,
}

impl MinRateBody {
    fn new(inner: Body, min_rate: f64, grace: Duration, conn: Arc<Connection>) -> Self {
        let started = Instant::now();
        if !http_body::Body::is_end_stream(&inner) {
            if let Some(all) = conn.all.upgrade() {
                conn.body_since_ns.store(all.now_ns(), Ordering::SeqCst);
            }
        }
        Self { inner, started, received: 0, min_rate, grace, timer: Box::pin(tokio::time::sleep(grace)), conn }
    }

    /// When the body falls below the rate with what it has now: grace + received / rate.
    fn due(&self) -> Instant {
        let s = (self.received as f64 / self.min_rate).min(1e9);
        self.started + self.grace + Duration::from_secs_f64(s)
    }
}

impl Drop for MinRateBody {
    fn drop(&mut self) {
        self.conn.body_since_ns.store(NO_BODY, Ordering::SeqCst);
    }
}

impl http_body::Body for MinRateBody {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        match Pin::new(&mut self.inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(d) = frame.data_ref() {
                    self.received += d.len() as u64;
                }
                Poll::Ready(Some(Ok(frame)))
            }
            Poll::Ready(other) => {
                self.conn.body_since_ns.store(NO_BODY, Ordering::SeqCst);
                Poll::Ready(other)
            }
            Poll::Pending => {
                let due = self.due();
                if self.timer.deadline() != due {
                    self.timer.as_mut().reset(due);
                }
                match self.timer.as_mut().poll(cx) {
                    Poll::Ready(()) => {
                        self.conn.count(|s| &s.slow_bodies);
                        let e = SlowBody {
                            min_rate: self.min_rate,
                            received: self.received,
                            elapsed_s: self.started.elapsed().as_secs_f64(),
                        };
                        Poll::Ready(Some(Err(axum::Error::new(e))))
                    }
                    Poll::Pending => Poll::Pending,
                }
            }
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_cap_follows_the_descriptor_limit_within_its_bounds() {
        assert_eq!(default_max_connections(1024), 64);
        assert_eq!(default_max_connections(4096), 3072);
        assert_eq!(default_max_connections(20_000), MAX_DEFAULT_CONNECTIONS);
        assert_eq!(default_max_connections(u64::MAX), MAX_DEFAULT_CONNECTIONS);
        assert_eq!(default_max_connections(0), 64);
    }

    fn policy(max: usize) -> Policy {
        Policy {
            max_connections: max,
            header_timeout: Duration::from_secs(5),
            idle: Duration::from_secs(30),
            min_body_rate: 1024.0,
        }
    }

    #[test]
    fn at_the_cap_the_longest_idle_place_is_taken_and_busy_ones_never() {
        let all = Connections::new(policy(3));
        let a = all.admit(HOST).unwrap();
        let b = all.admit(HOST).unwrap();
        let c = all.admit(HOST).unwrap();
        // b idles longest: a and c are inside requests... a becomes idle later than b.
        a.started.fetch_add(1, Ordering::AcqRel);
        c.started.fetch_add(1, Ordering::AcqRel);
        let d = all.admit(HOST).unwrap();
        assert!(b.evicted.load(Ordering::Acquire), "b was idle");
        assert!(!a.evicted.load(Ordering::Acquire) && !c.evicted.load(Ordering::Acquire));
        assert_eq!(all.len(), 3);
        // d is busy too: no place to take, the next is refused.
        d.upgraded.store(true, Ordering::Release);
        assert!(all.admit(HOST).is_none());
        // a's request ends: its place can be taken.
        drop(InProgress(a.clone()));
        assert!(all.admit(HOST).is_some());
        assert!(a.evicted.load(Ordering::Acquire));
    }

    #[test]
    fn at_a_full_cap_with_nothing_idle_the_oldest_body_still_coming_makes_room() {
        let all = Connections::new(policy(2));
        let slow = all.admit(HOST).unwrap();
        let answering = all.admit(HOST).unwrap();
        for c in [&slow, &answering] {
            c.started.fetch_add(1, Ordering::SeqCst);
        }
        slow.body_since_ns.store(all.now_ns(), Ordering::SeqCst);
        let newcomer = all.admit(HOST).unwrap();
        assert!(slow.evicted.load(Ordering::SeqCst) && !answering.evicted.load(Ordering::SeqCst));
        // No body coming and nothing idle: refused.
        newcomer.started.fetch_add(1, Ordering::SeqCst);
        assert!(all.admit(HOST).is_none());
        assert!(!answering.evicted.load(Ordering::SeqCst) && !newcomer.evicted.load(Ordering::SeqCst));
    }

    #[test]
    fn an_ipv6_host_counts_as_its_64() {
        let a: IpAddr = "2001:db8:1:2::1".parse().unwrap();
        let b: IpAddr = "2001:db8:1:2:ffff::9".parse().unwrap();
        let c: IpAddr = "2001:db8:1:3::1".parse().unwrap();
        assert_eq!(host_of(a), host_of(b));
        assert_ne!(host_of(a), host_of(c));
        assert_eq!(host_of("::ffff:127.0.0.2".parse().unwrap()), "127.0.0.2".parse::<IpAddr>().unwrap());
        assert_eq!(host_of(HOST), HOST);
    }

    const HOST: IpAddr = IpAddr::V4(std::net::Ipv4Addr::new(127, 0, 0, 1));

    #[test]
    fn a_flood_from_one_address_makes_room_out_of_its_own_places() {
        let flood = IpAddr::V4(std::net::Ipv4Addr::new(127, 0, 0, 2));
        let all = Connections::new(policy(4));
        // The well-behaved client's idle keep-alive is the oldest place.
        let mine = all.admit(HOST).unwrap();
        let theirs: Vec<_> = (0..3).map(|_| all.admit(flood).unwrap()).collect();
        for _ in 0..20 {
            all.admit(flood).unwrap();
        }
        assert!(!mine.evicted.load(Ordering::Acquire), "the flood took the other host's place");
        assert!(theirs.iter().all(|c| c.evicted.load(Ordering::Acquire)));
        // Once the other host holds as many idle places as the flood, its own longest idle goes.
        let mine2 = all.admit(HOST).unwrap();
        let _mine3 = all.admit(HOST).unwrap();
        all.admit(flood).unwrap();
        assert!(mine.evicted.load(Ordering::Acquire) && !mine2.evicted.load(Ordering::Acquire));
    }
}
