//! Slow clients cannot hold the door (issue 22): floods of connections that never finish a
//! request (slowloris), against a real usmd, and what every well-behaved client must still
//! get meanwhile: `/healthz`, a create and a live state subscription each within 1 s, the
//! demo simulations on time, and memory and descriptors back to their level afterwards.

use std::io::{ErrorKind, Read, Write};
use std::net::TcpStream;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use usm_proto::v1;

use crate::harness::*;

const T: Duration = Duration::from_secs(10);
/// What each probe of a well-behaved client must take at most while the flood goes on.
const ANSWER: Duration = Duration::from_secs(1);

/// The test process holds thousands of sockets.
fn raise_own_descriptor_limit(need: u64) {
    let now = raise_descriptor_limit();
    assert!(now >= need, "this test needs {need} descriptors, the hard limit allows {now}");
}

fn rss_kib(pid: u32) -> u64 {
    rss_bytes(pid) / 1024
}

/// An attacker: `half_open` connections that send the start of a request and nothing more,
/// and `tricklers` that send one more header byte a second; each one the server closes is
/// opened again at once, for as long as the attack lasts.
struct Flood {
    stop: Arc<AtomicBool>,
    /// Connections the server closed (and were opened again).
    closed: Arc<AtomicU64>,
    /// Of those, the tricklers'.
    tricklers_closed: Arc<AtomicU64>,
    /// Connections open now.
    open: Arc<AtomicU64>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Flood {
    /// From `from`, a loopback address of the attacker's own (127.0.0.0/8 is all loopback).
    fn start(addr: &str, from: [u8; 4], half_open: usize, tricklers: usize) -> Self {
        let (stop, closed, open) =
            (Arc::new(AtomicBool::new(false)), Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
        let tricklers_closed = Arc::new(AtomicU64::new(0));
        let (s, c, o, tc, addr) =
            (stop.clone(), closed.clone(), open.clone(), tricklers_closed.clone(), addr.to_owned());
        let thread = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
            let from = std::net::SocketAddr::from((from, 0));
            let connect = |addr: &str| -> Option<TcpStream> {
                let to = addr.parse().ok()?;
                let t = rt.block_on(async {
                    let sock = tokio::net::TcpSocket::new_v4().ok()?;
                    sock.bind(from).ok()?;
                    tokio::time::timeout(Duration::from_secs(2), sock.connect(to)).await.ok()?.ok()
                })?;
                let mut t = t.into_std().ok()?;
                t.set_nonblocking(false).ok()?;
                t.write_all(b"GET /v1/sims HTTP/1.1\r\nHost: 127.0.0.1\r\n").ok()?;
                t.set_nonblocking(true).ok()?;
                Some(t)
            };
            let mut socks: Vec<(Option<TcpStream>, bool)> = Vec::with_capacity(half_open + tricklers);
            // The attack lasts at most a minute whatever the test does.
            let end = Instant::now() + Duration::from_secs(60);
            for k in 0..half_open + tricklers {
                if s.load(Ordering::Relaxed) || Instant::now() > end {
                    break;
                }
                socks.push((connect(&addr), k >= half_open));
            }
            let mut last_trickle = Instant::now();
            let mut buf = [0u8; 1024];
            while !s.load(Ordering::Relaxed) && Instant::now() < end {
                let trickle = last_trickle.elapsed() >= Duration::from_secs(1);
                if trickle {
                    last_trickle = Instant::now();
                }
                let mut n_open = 0;
                for (sock, trickler) in &mut socks {
                    let alive = match sock {
                        Some(t) => match t.read(&mut buf) {
                            Ok(0) => false,
                            Ok(_) => false, // an answer (an error status): the server is done with it
                            Err(e) if e.kind() == ErrorKind::WouldBlock => {
                                !(*trickler && trickle) || t.write_all(b"X").is_ok()
                            }
                            Err(_) => false,
                        },
                        None => false,
                    };
                    if !alive {
                        if sock.is_some() {
                            c.fetch_add(1, Ordering::Relaxed);
                            if *trickler {
                                tc.fetch_add(1, Ordering::Relaxed);
                            }
                        }
                        *sock = connect(&addr);
                    }
                    n_open += usize::from(sock.is_some());
                }
                o.store(n_open as u64, Ordering::Relaxed);
                std::thread::sleep(Duration::from_millis(100));
            }
        });
        Self { stop, closed, tricklers_closed, open, thread: Some(thread) }
    }

    fn wait_open(&self, n: u64, within: Duration) {
        assert!(
            eventually(within, || self.open.load(Ordering::Relaxed) >= n),
            "only {} connections open",
            self.open.load(Ordering::Relaxed)
        );
    }

    fn stop(mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            t.join().unwrap();
        }
    }
}

/// What a well-behaved client does, each timed: a health check, a create (then delete), and
/// a live page that watches a simulation until its first state.
struct Probe {
    healthz: Vec<Duration>,
    create: Vec<Duration>,
    live_state: Vec<Duration>,
    zenoh_state: Vec<Duration>,
    /// The most connections usmd said it held (`usm_http_connections`).
    max_connections: u64,
}

fn probe(server: &Server, watched: &str, z: &zenoh::Session, scenario: &str, p: &mut Probe) {
    let t = Instant::now();
    let (s, v) = server.request("GET", "/healthz", None);
    p.healthz.push(t.elapsed());
    assert_eq!(s, 200, "{v}");

    let t = Instant::now();
    let (s, v) = server.request("POST", "/v1/sims", Some(scenario));
    p.create.push(t.elapsed());
    assert_eq!(s, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_owned();

    let t = Instant::now();
    let addr = server.http.trim_start_matches("http://");
    let stream = TcpStream::connect(addr).unwrap();
    stream.set_read_timeout(Some(T)).unwrap();
    let (mut ws, _) = tungstenite::client(format!("ws://{addr}/v1/live"), stream).unwrap();
    ws.send(tungstenite::Message::text(serde_json::json!({"watch": [watched]}).to_string())).unwrap();
    loop {
        let tungstenite::Message::Text(text) = ws.read().unwrap() else { continue };
        let m: serde_json::Value = serde_json::from_str(text.as_str()).unwrap();
        if m["type"] == "state" {
            break;
        }
        assert!(t.elapsed() < T, "no state on the live page");
    }
    p.live_state.push(t.elapsed());
    let _ = ws.close(None);

    let t = Instant::now();
    let states: Sub<v1::State> = Sub::new(z, &format!("usm/v1/sims/{id}/state"));
    states.next(T);
    p.zenoh_state.push(t.elapsed());
    let (s, _) = server.request("DELETE", &format!("/v1/sims/{id}"), None);
    assert_eq!(s, 204);
    let (_, m) = server.get_text("/metrics");
    let held = m.lines().find_map(|l| l.strip_prefix("usm_http_connections ")).and_then(|v| v.trim().parse().ok());
    p.max_connections = p.max_connections.max(held.unwrap());
}

fn worst(d: &[Duration]) -> Duration {
    d.iter().copied().max().unwrap_or_default()
}

/// Steps of each simulation by the REST counter.
fn steps(server: &Server, ids: &[String]) -> Vec<u64> {
    ids.iter().map(|id| server.sim(id)["step"].as_u64().unwrap()).collect()
}

/// The flood at `half_open` + `tricklers` while a well-behaved client probes for `window`.
fn under_flood(
    server: &Server,
    from: [u8; 4],
    half_open: usize,
    tricklers: usize,
    window: Duration,
) -> (Probe, Flood, u64, usize) {
    let (_, v) = server.request("GET", "/v1/sims", None);
    let ids: Vec<String> = v["sims"].as_array().unwrap().iter().map(|s| s["id"].as_str().unwrap().to_owned()).collect();
    assert_eq!(ids.len(), 4, "the demos");
    let rates: Vec<f64> = ids.iter().map(|id| server.sim(id)["step_hz"].as_f64().unwrap()).collect();
    let z = client(&[&server.zenoh]);
    let scenario = scenario_with("paper-case-1.json", serde_json::json!({"mode": "direct"}));
    let addr = server.http.trim_start_matches("http://").to_owned();
    let pid = server.child.id();

    let flood = Flood::start(&addr, from, half_open, tricklers);
    flood.wait_open(((half_open + tricklers) * 9 / 10) as u64, Duration::from_secs(30));
    let mut p = Probe { healthz: vec![], create: vec![], live_state: vec![], zenoh_state: vec![], max_connections: 0 };
    let (mut peak_rss, mut peak_fds) = (0, 0);
    let before = steps(server, &ids);
    let t0 = Instant::now();
    while t0.elapsed() < window {
        probe(server, &ids[0], &z, &scenario, &mut p);
        peak_rss = peak_rss.max(rss_kib(pid));
        peak_fds = peak_fds.max(descriptors(pid));
        std::thread::sleep(Duration::from_millis(200));
    }
    let dt = t0.elapsed().as_secs_f64();
    let after = steps(server, &ids);
    for (k, id) in ids.iter().enumerate() {
        let rate = (after[k] - before[k]) as f64 / dt;
        assert!(rate >= 0.9 * rates[k], "{id} stepped at {rate:.1}/s of {} during the flood", rates[k]);
    }
    (p, flood, peak_rss, peak_fds)
}

fn assert_answered_in_time(p: &Probe, what: &str, bound: Duration) {
    for (name, d) in
        [("healthz", &p.healthz), ("create", &p.create), ("live state", &p.live_state), ("zenoh state", &p.zenoh_state)]
    {
        assert!(worst(d) < bound, "{what}: {name} took up to {:?} ({} probes)", worst(d), d.len());
    }
}

/// Issue 22, point 2: 2,000 half-open connections and 100 that trickle a byte a second
/// (reopened as soon as the server closes them), with the default cap.
#[test]
fn a_slowloris_flood_leaves_every_other_client_answered_within_a_second() {
    raise_own_descriptor_limit(4096);
    let server = Server::start("slowloris", &["--demo"]);
    let pid = server.child.id();
    // Settle: the demos started, the first requests served.
    for _ in 0..5 {
        server.request("GET", "/healthz", None);
    }
    std::thread::sleep(Duration::from_millis(500));
    let (rss0, fds0) = (rss_kib(pid), descriptors(pid));

    // Longer than the header deadline (5 s): the flood's connections are cut and come back.
    let (p, flood, peak_rss, peak_fds) = under_flood(&server, [127, 0, 0, 1], 2000, 100, Duration::from_secs(12));
    let closed = flood.closed.load(Ordering::Relaxed);
    let tricklers_closed = flood.tricklers_closed.load(Ordering::Relaxed);
    flood.stop();
    // Each trickler sent a byte a second for 12 s: a deadline reset by bytes never cuts one.
    assert!(tricklers_closed >= 100, "the header deadline cut only {tricklers_closed} of 100 tricklers in 12 s");
    assert_answered_in_time(&p, "2,000 half-open + 100 trickling", ANSWER);
    assert!(closed >= 2000, "the header deadline cut only {closed} of the flood's connections in 12 s");
    assert!(peak_fds >= 2000, "the flood's connections were not accepted ({peak_fds} descriptors): nothing was tested");
    eprintln!(
        "slowloris: healthz <= {:?}, create <= {:?}, live state <= {:?}, zenoh state <= {:?}; {closed} cut; \
         RSS {rss0} -> {peak_rss} KiB, fds {fds0} -> {peak_fds}",
        worst(&p.healthz),
        worst(&p.create),
        worst(&p.live_state),
        worst(&p.zenoh_state)
    );
    // Afterwards: descriptors back at once, memory within a few MB of where it was.
    assert!(
        eventually(T, || descriptors(pid) <= fds0 + 8),
        "descriptors {} after the flood, {fds0} before",
        descriptors(pid)
    );
    // jemalloc's background thread gives freed pages back after its decay times (10 s dirty,
    // then 10 s muzzy).
    assert!(
        eventually(Duration::from_secs(40), || rss_kib(pid) <= rss0 + 16 * 1024),
        "RSS {} KiB after the flood, {rss0} KiB before (peak {peak_rss})",
        rss_kib(pid)
    );
    eprintln!("slowloris: afterwards RSS {} KiB, fds {}", rss_kib(pid), descriptors(pid));
    let (_, m) = server.get_text("/metrics");
    assert!(m.contains("usm_http_header_timeouts_total"), "{m}");
}

/// The cap's attack at ten times its size: `--max-connections 200` and 2,000 connections from
/// another host (127.0.0.2) that never finish their headers and come back as soon as they are
/// closed. Each new connection takes the place of the flood's own idle longest, so a
/// well-behaved client is served at once.
#[test]
fn at_the_connection_cap_the_idle_longest_makes_room_for_a_new_client() {
    raise_own_descriptor_limit(4096);
    let server = Server::start("capped", &["--demo", "--max-connections", "200"]);
    let (p, flood, _, peak_fds) = under_flood(&server, [127, 0, 0, 2], 2000, 0, Duration::from_secs(4));
    flood.stop();
    // The flood reopens about 10,000 connections a second here, on the same 2 cores as usmd
    // and the rest of the suite: 2 s (alone, each probe takes well under 1 s).
    assert_answered_in_time(&p, "2,000 half-open at a cap of 200", 2 * ANSWER);
    // The table never holds more than the cap; descriptors of evicted connections close as
    // soon as their tasks run (a few hundred may wait on a loaded machine).
    assert!(p.max_connections <= 200, "{} connections held at a cap of 200", p.max_connections);
    assert!(peak_fds < 1000, "the flood held {peak_fds} descriptors at a cap of 200");
    let (_, m) = server.get_text("/metrics");
    let evicted: u64 = m
        .lines()
        .find_map(|l| l.strip_prefix("usm_http_connections_evicted_total "))
        .and_then(|v| v.trim().parse().ok())
        .unwrap();
    assert!(evicted >= 1800, "only {evicted} evicted: {m}");
}

/// The deadlines themselves: headers that trickle are cut at the header timeout from their
/// first byte (not reset by each byte), a body that trickles is answered 408, a keep-alive
/// connection waits its idle time for the next request, and a request in progress is never
/// cut by the cap.
#[test]
fn slow_headers_and_bodies_are_cut_at_their_deadlines() {
    let server = Server::start(
        "deadlines",
        &["--http-header-timeout", "1", "--http-idle-timeout", "2", "--http-min-body-rate", "1000"],
    );
    let addr = server.http.trim_start_matches("http://").to_owned();

    // Headers, a byte every 200 ms: cut 1 s after the first byte.
    let mut s = TcpStream::connect(&addr).unwrap();
    s.set_read_timeout(Some(Duration::from_millis(100))).unwrap();
    let t = Instant::now();
    s.write_all(b"GET /healthz HTTP/1.1\r\n").unwrap();
    let cut = loop {
        let mut b = [0u8; 256];
        match s.read(&mut b) {
            Ok(0) => break t.elapsed(),
            Err(e) if e.kind() == ErrorKind::WouldBlock || e.kind() == ErrorKind::TimedOut => {}
            Err(_) => break t.elapsed(),
            Ok(n) => panic!("an answer to headers never finished: {:?}", String::from_utf8_lossy(&b[..n])),
        }
        if s.write_all(b"X").is_err() {
            break t.elapsed();
        }
        std::thread::sleep(Duration::from_millis(100));
        assert!(t.elapsed() < Duration::from_secs(5), "a trickle of header bytes held the connection for 5 s");
    };
    assert!(cut >= Duration::from_millis(900) && cut < Duration::from_millis(2500), "cut after {cut:?}");

    // A connection that sends nothing at all: cut at the header timeout too.
    let mut s = TcpStream::connect(&addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let t = Instant::now();
    let mut b = [0u8; 16];
    assert!(matches!(s.read(&mut b), Ok(0) | Err(_)));
    assert!(t.elapsed() < Duration::from_millis(2500), "{:?}", t.elapsed());

    // A body at 100 bytes/s against a minimum of 1000: 408 naming the rate, after the grace.
    let mut s = TcpStream::connect(&addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let body = scenario_text("paper-case-1.json");
    write!(
        s,
        "POST /v1/sims HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        body.len()
    )
    .unwrap();
    let t = Instant::now();
    let mut answer = String::new();
    for chunk in body.as_bytes().chunks(10) {
        if s.write_all(chunk).is_err() {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
        s.set_nonblocking(true).unwrap();
        let mut b = [0u8; 4096];
        if let Ok(n) = s.read(&mut b) {
            answer.push_str(&String::from_utf8_lossy(&b[..n]));
        }
        s.set_nonblocking(false).unwrap();
        if !answer.is_empty() || t.elapsed() > Duration::from_secs(8) {
            break;
        }
    }
    if answer.is_empty() {
        let _ = s.read_to_string(&mut answer);
    }
    assert!(answer.starts_with("HTTP/1.1 408"), "{answer:?} after {:?}", t.elapsed());
    assert!(answer.contains("bytes/s"), "{answer}");
    assert!(t.elapsed() < Duration::from_secs(4), "{:?}", t.elapsed());

    // Keep-alive: a second request after 1.5 s on the same connection is still served (the
    // idle time, 2 s, is the wait for the next request, not the header deadline).
    let mut s = TcpStream::connect(&addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let get = format!("GET /healthz HTTP/1.1\r\nHost: {addr}\r\n\r\n");
    s.write_all(get.as_bytes()).unwrap();
    assert_eq!(crate::hostile::read_response(&mut s).map(|(status, _)| status), Some(200));
    std::thread::sleep(Duration::from_millis(1500));
    s.write_all(get.as_bytes()).unwrap();
    assert_eq!(
        crate::hostile::read_response(&mut s).map(|(status, _)| status),
        Some(200),
        "a keep-alive connection was cut before its idle time"
    );
    // And after the idle time it is closed.
    let t = Instant::now();
    let mut b = [0u8; 16];
    assert!(matches!(s.read(&mut b), Ok(0) | Err(_)));
    assert!(t.elapsed() > Duration::from_millis(1500) && t.elapsed() < Duration::from_secs(4), "{:?}", t.elapsed());
}

/// A request in progress keeps its place: at a cap of 2 with both places inside a request (a
/// live page each), a third connection gets 503 at once, naming the cap, instead of closing
/// a page or waiting.
#[test]
fn when_every_place_is_inside_a_request_a_new_connection_is_refused_at_once() {
    let server = Server::start("busy", &["--demo", "--max-connections", "2"]);
    let addr = server.http.trim_start_matches("http://").to_owned();
    let (_, v) = server.request("GET", "/v1/sims", None);
    let id = v["sims"][0]["id"].as_str().unwrap().to_owned();
    // That request's connection is gone before the pages take the two places.
    std::thread::sleep(Duration::from_millis(300));
    let pages: Vec<_> = (0..2)
        .map(|_| {
            let stream = TcpStream::connect(&addr).unwrap();
            stream.set_read_timeout(Some(T)).unwrap();
            let (mut ws, _) = tungstenite::client(format!("ws://{addr}/v1/live"), stream).unwrap();
            ws.send(tungstenite::Message::text(serde_json::json!({"watch": [id]}).to_string())).unwrap();
            ws
        })
        .collect();
    let t = Instant::now();
    let mut s = TcpStream::connect(&addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let mut text = String::new();
    let _ = s.read_to_string(&mut text);
    assert!(text.starts_with("HTTP/1.1 503"), "{text:?}");
    assert!(text.contains("2 connections"), "{text}");
    assert!(t.elapsed() < ANSWER, "{:?}", t.elapsed());
    // Both pages still get states.
    for mut ws in pages {
        let t = Instant::now();
        loop {
            let tungstenite::Message::Text(m) = ws.read().unwrap() else { continue };
            if m.as_str().contains("\"state\"") {
                break;
            }
            assert!(t.elapsed() < T);
        }
    }
}
