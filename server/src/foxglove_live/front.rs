//! Foxglove live's front door: the public address of a Foxglove server is ours, not the
//! `foxglove` crate's. The crate (0.30) has no connection cap, bounds each client's queues in
//! messages only, and waits without end on a client that does not read (its last writes
//! too): 3,000 connections of which 1,500 subscribed to everything and never read grew usmd
//! to 2.9 GB and made the simulations late. So every connection is accepted here, counted
//! (past [`Bounds::max_clients`] it gets a 503 and is closed at once, never queued), and
//! relayed to the crate's server on a loopback port of the system's choosing, with:
//!
//! - towards the client, a backlog bounded in bytes ([`Bounds::backlog_bytes`]): when it is
//!   full, the oldest message data and time messages are dropped (what the crate does with
//!   its own queue, by count); a control message (advertise, server info, status) waits for
//!   room, and the crate's side is not read meanwhile;
//! - a client that takes no byte for [`Bounds::stall`] while it has some waiting is closed;
//! - a client must finish its WebSocket handshake within [`HANDSHAKE_TIMEOUT`], and may
//!   send messages of at most [`MAX_CLIENT_MESSAGE_BYTES`] (the crate would take 64 MiB).
//!
//! The relay reads the crate's side as fast as it comes, so the crate's own queues stay
//! short whatever the client does. Owns the listening socket and the relays; knows of the
//! WebSocket framing only what tells a droppable message from another, and nothing of
//! channels, the bus or the rest of usmd.

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use parking_lot::Mutex;
use tokio::io::AsyncWriteExt as _;
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::net::{TcpListener, TcpSocket, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::task::{JoinHandle, JoinSet};
use tokio::time::Instant;

/// The bounds of one Foxglove server's clients.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    /// Most clients connected at once; more are refused.
    pub max_clients: usize,
    /// Most bytes waiting for one client (plus at most as much for one message arriving).
    pub backlog_bytes: usize,
    /// How long a client with bytes waiting may take none before it is closed.
    pub stall: Duration,
}

impl Default for Bounds {
    fn default() -> Self {
        Self { max_clients: 64, backlog_bytes: 1 << 20, stall: Duration::from_secs(5) }
    }
}

/// Time a client has from its connection to the end of its WebSocket handshake.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(5);
/// Largest message a client may send (a subscription to 8,000 channels is about 300 KB).
pub const MAX_CLIENT_MESSAGE_BYTES: usize = 512 * 1024;
/// Largest HTTP head of the handshake, either way.
const MAX_HEAD_BYTES: usize = 16 * 1024;
/// One read from a socket.
const CHUNK_BYTES: usize = 16 * 1024;
/// The kernel's send buffer of a client's socket [bytes] (Linux doubles it): 2.5 MB/s at
/// 100 ms of round trip, more than all channels of the demo.
const SEND_BUFFER_BYTES: u32 = 128 * 1024;
/// Connections the kernel holds before we accept them (each is then accepted or refused at once).
const LISTEN_BACKLOG: u32 = 1024;
/// Time to reach the crate's server on loopback.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(2);
/// A failed `accept` (out of descriptors) is retried after this, not in a spin.
const ACCEPT_RETRY: Duration = Duration::from_millis(50);
/// At most one log line per this about refused or dropped clients (an attacker must not
/// fill the log).
const LOG_PERIOD: Duration = Duration::from_secs(10);

const REFUSAL: &[u8] = b"HTTP/1.1 503 Service Unavailable\r\nConnection: close\r\nRetry-After: 5\r\n\
Content-Type: text/plain\r\nContent-Length: 57\r\n\r\nfoxglove live: too many clients (--max-foxglove-clients)\n";

/// Why a relay ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Closed {
    Client,
    Server,
    /// Took no byte for the stall time with some waiting.
    Stalled,
    HandshakeTimeout,
    /// A message or handshake head over its limit, or not WebSocket.
    TooLarge,
    Io,
}

impl Closed {
    /// Whether the relay ended it (rather than one of the two ends).
    fn dropped(self) -> bool {
        !matches!(self, Self::Client | Self::Server | Self::Io)
    }
}

/// Counts behind the throttled log lines.
#[derive(Default)]
struct Tally {
    refused: AtomicU64,
    dropped: AtomicU64,
    messages_dropped: AtomicU64,
    told: Mutex<Option<Instant>>,
}

impl Tally {
    /// Log the counts since the last line, at most once per [`LOG_PERIOD`].
    fn maybe_log(&self, addr: SocketAddr, why: &str) {
        {
            let mut told = self.told.lock();
            if told.is_some_and(|t| t.elapsed() < LOG_PERIOD) {
                return;
            }
            *told = Some(Instant::now());
        }
        let refused = self.refused.swap(0, Ordering::Relaxed);
        let dropped = self.dropped.swap(0, Ordering::Relaxed);
        let messages = self.messages_dropped.swap(0, Ordering::Relaxed);
        tracing::warn!(
            %addr,
            refused,
            dropped,
            messages_dropped = messages,
            "foxglove live: {why} (counts since the last such line)"
        );
    }
}

/// The listening front of one Foxglove server; dropping it closes every client's relay.
pub struct Front {
    pub addr: SocketAddr,
    slots: Arc<Semaphore>,
    max_clients: usize,
    task: JoinHandle<()>,
}

impl Front {
    /// Listen on `public` and relay each admitted client to the crate's server at `inner`.
    pub async fn bind(public: SocketAddr, inner: SocketAddr, bounds: Bounds) -> std::io::Result<Self> {
        let socket = if public.is_ipv4() { TcpSocket::new_v4()? } else { TcpSocket::new_v6()? };
        socket.set_reuseaddr(true)?;
        // Inherited by the accepted sockets: what the kernel holds for a client that does
        // not read stays small, and such a client is found stalled within seconds.
        socket.set_send_buffer_size(SEND_BUFFER_BYTES)?;
        socket.bind(public)?;
        let listener = socket.listen(LISTEN_BACKLOG)?;
        let addr = listener.local_addr()?;
        let max_clients = bounds.max_clients.max(1);
        let slots = Arc::new(Semaphore::new(max_clients));
        let task = tokio::spawn(accept(listener, addr, inner, Bounds { max_clients, ..bounds }, slots.clone()));
        Ok(Self { addr, slots, max_clients, task })
    }

    /// Clients connected now.
    pub fn clients(&self) -> usize {
        self.max_clients.saturating_sub(self.slots.available_permits())
    }

    /// Stop listening and close every relay.
    pub fn stop(&self) {
        self.task.abort();
    }
}

impl Drop for Front {
    fn drop(&mut self) {
        self.task.abort();
    }
}

async fn accept(listener: TcpListener, addr: SocketAddr, inner: SocketAddr, bounds: Bounds, slots: Arc<Semaphore>) {
    // Owned here: when this task is aborted, every relay is.
    let mut relays = JoinSet::new();
    let tally = Arc::new(Tally::default());
    loop {
        tokio::select! {
            r = listener.accept() => match r {
                Ok((stream, peer)) => match slots.clone().try_acquire_owned() {
                    Ok(slot) => {
                        relays.spawn(relay(stream, peer, inner, bounds, slot, tally.clone()));
                    }
                    Err(_) => {
                        // Not read: what the client sent is discarded with the socket. The
                        // answer is one write that fits any socket buffer; never waited for.
                        let _ = stream.try_write(REFUSAL);
                        tally.refused.fetch_add(1, Ordering::Relaxed);
                        tally.maybe_log(addr, "clients refused: --max-foxglove-clients reached");
                    }
                },
                Err(e) => {
                    tracing::debug!(%addr, "foxglove live: accept: {e}");
                    tokio::time::sleep(ACCEPT_RETRY).await;
                }
            },
            Some(_) = relays.join_next(), if !relays.is_empty() => {}
        }
    }
}

async fn relay(
    client: TcpStream,
    peer: SocketAddr,
    inner: SocketAddr,
    bounds: Bounds,
    _slot: OwnedSemaphorePermit,
    tally: Arc<Tally>,
) {
    let handshake_by = Instant::now() + HANDSHAKE_TIMEOUT;
    let server = match tokio::time::timeout(CONNECT_TIMEOUT, TcpStream::connect(inner)).await {
        Ok(Ok(s)) => s,
        Ok(Err(e)) => return tracing::warn!(%inner, "foxglove live: its server: {e}"),
        Err(_) => return tracing::warn!(%inner, "foxglove live: its server did not accept in time"),
    };
    // Small messages (a subscription, a state) go out at once.
    let _ = client.set_nodelay(true);
    let _ = server.set_nodelay(true);
    let (client_rx, client_tx) = client.into_split();
    let (server_rx, server_tx) = server.into_split();
    let mut down = Down::new(bounds.backlog_bytes);
    let why = tokio::select! {
        why = upstream(client_rx, server_tx, bounds.stall) => why,
        why = downstream(server_rx, client_tx, &mut down, bounds.stall, handshake_by) => why,
    };
    tracing::debug!(%peer, ?why, messages_dropped = down.dropped, "foxglove live: client closed");
    tally.messages_dropped.fetch_add(down.dropped, Ordering::Relaxed);
    if why.dropped() {
        tally.dropped.fetch_add(1, Ordering::Relaxed);
        tally.maybe_log(inner, "clients closed for not reading or over a bound");
    }
}

/// Client to server: bytes as they come, sizes checked.
async fn upstream(mut from: OwnedReadHalf, mut to: OwnedWriteHalf, stall: Duration) -> Closed {
    use tokio::io::AsyncReadExt as _;
    let mut buf = vec![0u8; CHUNK_BYTES];
    let mut frames = Frames::new(MAX_CLIENT_MESSAGE_BYTES);
    loop {
        let n = match from.read(&mut buf).await {
            Ok(0) => return Closed::Client,
            Ok(n) => n,
            Err(_) => return Closed::Io,
        };
        if let Err(why) = frames.check(&buf[..n]) {
            return why;
        }
        // The crate reads its side without pause; a wait here is a server in trouble.
        match tokio::time::timeout(stall, to.write_all(&buf[..n])).await {
            Ok(Ok(())) => {}
            Ok(Err(_)) => return Closed::Server,
            Err(_) => return Closed::Stalled,
        }
    }
}

/// Checks a client's stream as it goes: an HTTP head of at most [`MAX_HEAD_BYTES`], then
/// WebSocket frames whose messages are at most `max_message` bytes.
struct Frames {
    max_message: usize,
    in_head: bool,
    head_bytes: usize,
    /// The last bytes of the head seen (its end is `\r\n\r\n`).
    head_tail: [u8; 4],
    header: Vec<u8>,
    payload_left: u64,
    message_bytes: u64,
}

impl Frames {
    fn new(max_message: usize) -> Self {
        Self {
            max_message,
            in_head: true,
            head_bytes: 0,
            head_tail: [0; 4],
            header: Vec::with_capacity(14),
            payload_left: 0,
            message_bytes: 0,
        }
    }

    fn check(&mut self, mut data: &[u8]) -> Result<(), Closed> {
        while !data.is_empty() {
            if self.in_head {
                let b = data[0];
                data = &data[1..];
                self.head_bytes += 1;
                self.head_tail = [self.head_tail[1], self.head_tail[2], self.head_tail[3], b];
                if self.head_tail == *b"\r\n\r\n" {
                    self.in_head = false;
                } else if self.head_bytes > MAX_HEAD_BYTES {
                    return Err(Closed::TooLarge);
                }
            } else if self.payload_left > 0 {
                let k = usize::try_from(self.payload_left).unwrap_or(usize::MAX).min(data.len());
                self.payload_left -= k as u64;
                data = &data[k..];
            } else {
                self.header.push(data[0]);
                data = &data[1..];
                if let Some(h) = header(&self.header) {
                    self.header.clear();
                    if !h.is_control() {
                        self.message_bytes = if h.opcode == 0 { self.message_bytes + h.payload } else { h.payload };
                        if self.message_bytes > self.max_message as u64 {
                            return Err(Closed::TooLarge);
                        }
                    }
                    self.payload_left = h.payload;
                } else if self.header.len() >= 14 {
                    return Err(Closed::TooLarge);
                }
            }
        }
        Ok(())
    }
}

/// A WebSocket frame header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Header {
    fin: bool,
    opcode: u8,
    /// Bytes of the header itself.
    len: usize,
    payload: u64,
}

impl Header {
    fn is_control(&self) -> bool {
        self.opcode >= 8
    }
}

/// The header at the start of `b`, once it is all there.
fn header(b: &[u8]) -> Option<Header> {
    let (b0, b1) = (*b.first()?, *b.get(1)?);
    let masked = b1 & 0x80 != 0;
    let (ext, payload) = match b1 & 0x7f {
        126 => (2, u64::from(u16::from_be_bytes([*b.get(2)?, *b.get(3)?]))),
        127 => (8, u64::from_be_bytes(b.get(2..10)?.try_into().ok()?)),
        n => (0, u64::from(n)),
    };
    let len = 2 + ext + if masked { 4 } else { 0 };
    (b.len() >= len).then_some(Header { fin: b0 & 0x80 != 0, opcode: b0 & 0x0f, len, payload })
}

/// One message waiting for the client: its bytes are the next `len` of [`Down::bytes`].
struct Item {
    len: usize,
    droppable: bool,
}

/// Server to client: the handshake's head, then whole frames in a backlog bounded in bytes.
/// The backlog is one ring of bytes, not a buffer per message: freed whole when the client
/// goes, it goes back to the system (thousands of small buffers stayed in the allocator).
struct Down {
    budget: usize,
    /// The bytes not yet written, of every item in order.
    bytes: VecDeque<u8>,
    items: VecDeque<Item>,
    /// Whether the first item is partly written (it is never dropped then).
    started: bool,
    /// Bytes read and not yet a whole item (the head, or the start of a frame).
    partial: Vec<u8>,
    in_head: bool,
    /// Bytes still to discard of a droppable frame too large for the backlog.
    skip: u64,
    /// A control message in `partial` waits for room: the server is not read meanwhile
    /// (the crate holds what follows, as it does for any client).
    blocked: bool,
    /// Messages dropped.
    dropped: u64,
}

impl Down {
    fn new(budget: usize) -> Self {
        Self {
            budget,
            bytes: VecDeque::new(),
            items: VecDeque::new(),
            started: false,
            partial: Vec::new(),
            in_head: true,
            skip: 0,
            blocked: false,
            dropped: 0,
        }
    }

    /// Take bytes read from the server.
    fn take(&mut self, mut data: &[u8]) -> Result<(), Closed> {
        if self.skip > 0 {
            let k = usize::try_from(self.skip).unwrap_or(usize::MAX).min(data.len());
            self.skip -= k as u64;
            data = &data[k..];
        }
        // Taken out while frames move from it to the backlog; put back at the end.
        let mut partial = std::mem::take(&mut self.partial);
        partial.extend_from_slice(data);
        let mut at = 0;
        if self.in_head {
            match partial.windows(4).position(|w| w == b"\r\n\r\n") {
                Some(i) => {
                    at = i + 4;
                    self.in_head = false;
                    self.push(&partial[..at], false);
                }
                None if partial.len() > MAX_HEAD_BYTES => return Err(Closed::TooLarge),
                None => {
                    self.partial = partial;
                    return Ok(());
                }
            }
        }
        while let Some(h) = header(&partial[at..]) {
            let total = (h.len as u64).saturating_add(h.payload);
            let have = (partial.len() - at) as u64;
            // Message data (opcode 1) and time (2) in a whole binary frame: newer ones replace them.
            let first = partial.get(at + h.len).copied();
            let droppable = h.fin && h.opcode == 2 && matches!(first, Some(1 | 2));
            if h.opcode == 2 && h.fin && first.is_none() && have < total {
                break; // the first payload byte says whether it may be dropped
            }
            if total > self.budget as u64 && droppable {
                self.dropped += 1;
                let k = total.min(have);
                self.skip = total - k;
                at += k as usize;
                continue;
            }
            if have < total {
                break;
            }
            let end = at + total as usize;
            if !self.push(&partial[at..end], droppable) {
                // Left where it is; reading from the server waits until it fits.
                self.blocked = true;
                break;
            }
            at = end;
        }
        partial.drain(..at);
        self.partial = partial;
        Ok(())
    }

    /// Queue a frame; `false` when it is a control message that must wait for room. A
    /// message that can be dropped always goes (the oldest such make room, else it is
    /// dropped itself); a control message goes when it fits, or alone into an empty backlog
    /// (the advertisement of 100 channels, schemas included, is about 1 MB).
    fn push(&mut self, frame: &[u8], droppable: bool) -> bool {
        if !self.make_room(frame.len()) {
            if droppable {
                self.dropped += 1;
                return true;
            }
            // A control message into an empty backlog goes whatever its size (judged after
            // making room: dropping every data message may have emptied it).
            if !self.items.is_empty() {
                return false;
            }
        }
        // Grown by hand: a ring that doubled past the budget would hold twice its bytes.
        let want = self.bytes.len() + frame.len();
        if want > self.bytes.capacity() {
            let grown = (self.bytes.capacity() * 2).max(CHUNK_BYTES).min(self.budget).max(want);
            self.bytes.reserve_exact(grown - self.bytes.len());
        }
        self.bytes.extend(frame);
        self.items.push_back(Item { len: frame.len(), droppable });
        true
    }

    /// After a write: the control message that waited for room, if it fits now.
    fn unblock(&mut self) -> Result<(), Closed> {
        if self.blocked {
            self.blocked = false;
            return self.take(&[]);
        }
        Ok(())
    }

    /// Drop the oldest droppable messages (not one partly written) until `need` more fit.
    fn make_room(&mut self, need: usize) -> bool {
        let first = usize::from(self.started);
        while self.bytes.len() + need > self.budget {
            let Some(i) = self.items.iter().skip(first).position(|it| it.droppable).map(|k| k + first) else {
                return false;
            };
            // Usually near the front: little to move.
            let offset: usize = self.items.iter().take(i).map(|it| it.len).sum();
            if let Some(it) = self.items.remove(i) {
                self.bytes.drain(offset..offset + it.len);
                self.dropped += 1;
            }
        }
        true
    }

    /// What to write next (the bytes of one or more items).
    fn next(&self) -> Option<&[u8]> {
        let (a, _) = self.bytes.as_slices();
        (!a.is_empty()).then_some(a)
    }

    fn wrote(&mut self, mut n: usize) {
        self.bytes.drain(..n.min(self.bytes.len()));
        while n > 0 {
            let Some(front) = self.items.front_mut() else { break };
            if front.len > n {
                front.len -= n;
                self.started = true;
                return;
            }
            n -= front.len;
            self.items.pop_front();
            self.started = false;
        }
    }
}

/// Server to client: read the server's side whenever it has bytes, write what the backlog
/// holds whenever the client takes it.
async fn downstream(
    from: OwnedReadHalf,
    mut to: OwnedWriteHalf,
    down: &mut Down,
    stall: Duration,
    handshake_by: Instant,
) -> Closed {
    let mut buf = vec![0u8; CHUNK_BYTES];
    let mut server_open = true;
    // The last time the client took a byte, or its backlog went from empty to not.
    let mut progress = Instant::now();
    loop {
        let waiting = down.next().is_some();
        if !server_open && !waiting {
            let _ = to.shutdown().await;
            return Closed::Server;
        }
        tokio::select! {
            r = from.readable(), if server_open && !down.blocked => {
                if r.is_err() {
                    server_open = false;
                    continue;
                }
                match from.try_read(&mut buf) {
                    Ok(0) => server_open = false,
                    Ok(n) => {
                        if let Err(why) = down.take(&buf[..n]) {
                            return why;
                        }
                        if !waiting {
                            progress = Instant::now();
                        }
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
                    Err(_) => server_open = false,
                }
            }
            r = to.writable(), if waiting => {
                if r.is_err() {
                    return Closed::Io;
                }
                let Some(bytes) = down.next() else { continue };
                match to.try_write(bytes) {
                    Ok(n) => {
                        down.wrote(n);
                        progress = Instant::now();
                        if let Err(why) = down.unblock() {
                            return why;
                        }
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
                    Err(_) => return Closed::Io,
                }
            }
            () = tokio::time::sleep_until(progress + stall), if waiting => return Closed::Stalled,
            () = tokio::time::sleep_until(handshake_by), if down.in_head => return Closed::HandshakeTimeout,
            // Blocked with nothing to write cannot stay so (push queues a control message into
            // an empty backlog): take it again rather than wait on nothing.
            else => {
                if let Err(why) = down.unblock() {
                    return why;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(opcode: u8, payload: &[u8]) -> Vec<u8> {
        let mut f = vec![0x80 | opcode];
        match payload.len() {
            n if n < 126 => f.push(n as u8),
            n if n < 65536 => {
                f.push(126);
                f.extend((n as u16).to_be_bytes());
            }
            n => {
                f.push(127);
                f.extend((n as u64).to_be_bytes());
            }
        }
        f.extend(payload);
        f
    }

    /// The bytes of item `i` of the backlog.
    fn item(d: &Down, i: usize) -> Vec<u8> {
        let offset: usize = d.items.iter().take(i).map(|it| it.len).sum();
        d.bytes.iter().skip(offset).take(d.items[i].len).copied().collect()
    }

    fn data(len: usize) -> Vec<u8> {
        let mut p = vec![1u8];
        p.resize(len, 7);
        frame(2, &p)
    }

    #[test]
    fn headers_are_read_in_every_length() {
        assert_eq!(header(&[0x82]), None);
        assert_eq!(header(&[0x82, 5]), Some(Header { fin: true, opcode: 2, len: 2, payload: 5 }));
        assert_eq!(header(&[0x01, 126, 1]), None);
        assert_eq!(header(&[0x01, 126, 1, 0]), Some(Header { fin: false, opcode: 1, len: 4, payload: 256 }));
        let mut long = vec![0x82, 127];
        long.extend(70_000u64.to_be_bytes());
        assert_eq!(header(&long).map(|h| (h.len, h.payload)), Some((10, 70_000)));
        // Masked (a client's): four bytes of mask more.
        assert_eq!(header(&[0x81, 0x80 | 3, 0, 0, 0]), None);
        assert_eq!(header(&[0x81, 0x80 | 3, 0, 0, 0, 0]).map(|h| h.len), Some(6));
    }

    #[test]
    fn a_full_backlog_drops_its_oldest_message_data_and_keeps_control_messages() {
        let mut d = Down::new(1000);
        d.take(b"HTTP/1.1 101 Switching Protocols\r\n\r\n").unwrap();
        let advertise = frame(1, br#"{"op":"advertise"}"#);
        // Split across reads anywhere.
        let mut stream = advertise.clone();
        for _ in 0..20 {
            stream.extend(data(100));
        }
        for piece in stream.chunks(7) {
            d.take(piece).unwrap();
        }
        assert!(d.bytes.len() <= 1000, "{}", d.bytes.len());
        assert!(d.dropped > 0);
        // The head and the advertisement are still first, in order.
        assert!(item(&d, 0).starts_with(b"HTTP/1.1 101"));
        assert_eq!(item(&d, 1), advertise);
        // A control message that does not fit waits, and goes once the backlog is written.
        let big = frame(1, &vec![b'x'; 1200]);
        d.take(&big).unwrap();
        assert!(d.blocked);
        while let Some(n) = d.next().map(<[u8]>::len) {
            d.wrote(n);
            d.unblock().unwrap();
        }
        assert!(!d.blocked);
        assert!(d.partial.is_empty());
    }

    #[test]
    fn a_control_message_larger_than_the_backlog_goes_alone_once_data_made_room() {
        // Only data waiting, then a control message larger than the whole backlog: the data
        // is dropped and the control message goes alone (it once left the relay blocked with
        // nothing to write, every branch of its select disabled: a panic).
        let mut d = Down::new(1000);
        d.take(b"HTTP/1.1 101 Switching Protocols\r\n\r\n").unwrap();
        while let Some(n) = d.next().map(<[u8]>::len) {
            d.wrote(n);
        }
        for _ in 0..5 {
            d.take(&data(100)).unwrap();
        }
        let big = frame(1, &vec![b'x'; 1500]);
        d.take(&big).unwrap();
        assert!(!d.blocked, "blocked with only droppable data before it");
        assert_eq!(item(&d, 0), big);
    }

    #[test]
    fn message_data_larger_than_the_backlog_is_skipped_across_reads() {
        let mut d = Down::new(1000);
        d.take(b"HTTP/1.1 101 x\r\n\r\n").unwrap();
        let mut stream = data(5000);
        stream.extend(data(50));
        for piece in stream.chunks(300) {
            d.take(piece).unwrap();
        }
        assert_eq!(d.dropped, 1);
        assert_eq!(d.items.len(), 2);
        assert_eq!(item(&d, 1), data(50));
        assert!(d.partial.is_empty());
    }

    #[test]
    fn a_partly_written_message_is_never_dropped() {
        let mut d = Down::new(300);
        d.take(b"HTTP/1.1 101 x\r\n\r\n").unwrap();
        d.wrote(d.next().unwrap().len());
        d.take(&data(100)).unwrap();
        d.wrote(10);
        d.take(&data(150)).unwrap();
        d.take(&data(150)).unwrap();
        assert_eq!(d.items[0].len, data(100).len() - 10);
        assert!(d.started);
        assert!(d.bytes.len() <= 300);
        // Written to the end: the next item is whole again.
        d.wrote(d.items[0].len);
        assert!(!d.started);
        assert_eq!(d.bytes.len(), d.items.iter().map(|it| it.len).sum::<usize>());
    }

    #[test]
    fn a_client_may_not_send_a_huge_message_or_head() {
        let mut f = Frames::new(1000);
        f.check(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
        let mut masked = vec![0x81, 0x80 | 126];
        masked.extend(500u16.to_be_bytes());
        masked.extend([0; 4]);
        masked.extend(vec![0; 500]);
        f.check(&masked).unwrap();
        // Two fragments of 600: a message of 1200.
        let mut first = vec![0x02, 0x80 | 126];
        first.extend(600u16.to_be_bytes());
        first.extend([0; 4]);
        first.extend(vec![0; 600]);
        f.check(&first).unwrap();
        let mut cont = vec![0x80, 0x80 | 126];
        cont.extend(600u16.to_be_bytes());
        // Known once its mask (4 bytes) is there.
        cont.extend([0; 4]);
        assert_eq!(f.check(&cont), Err(Closed::TooLarge));
        let mut g = Frames::new(1000);
        assert_eq!(g.check(&vec![b'a'; MAX_HEAD_BYTES + 1]), Err(Closed::TooLarge));
    }
}
