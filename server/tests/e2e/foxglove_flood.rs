//! Issue 22: a flood of Foxglove clients. `usmd serve --demo --foxglove` and 3,000 WebSocket
//! connections to the Foxglove port, half of them subscribed to every channel and never
//! reading: the simulations stay on time, `/healthz` answers within 1 s, usmd's memory stays
//! under the bound docs/live-view.md states, and once the flood is gone its memory and
//! descriptors come back and a well-behaved client is served.

use std::io::Read as _;
use std::net::TcpStream;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::json;
use tungstenite::Message as Ws;

use crate::harness::*;

const CONNECTIONS: usize = 3000;
const SUBSCRIBERS: usize = 1500;
/// usmd's default `--max-foxglove-clients`.
const MAX_CLIENTS: usize = 64;
/// The bound docs/live-view.md states for the defaults, over usmd's memory before the flood:
/// 64 clients x 3 MiB (the 1 MiB backlog, or a control message of up to 1.25 MiB, twice:
/// queued and arriving; the read buffers; a client's message of at most 0.5 MiB).
const RELAY_BOUND_BYTES: u64 = 64 * (3 << 20);
/// Every other wait.
const T: Duration = Duration::from_secs(10);
/// How long the flood holds its connections (longer than the 5 s a client that does not
/// read is given).
const HOLD: Duration = Duration::from_secs(10);

/// A Foxglove client's WebSocket handshake, bounded in time; `None` when refused or closed.
fn handshake(addr: &str) -> Option<tungstenite::WebSocket<TcpStream>> {
    use tungstenite::client::IntoClientRequest;
    let stream = TcpStream::connect_timeout(&addr.parse().ok()?, Duration::from_secs(5)).ok()?;
    stream.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    stream.set_write_timeout(Some(Duration::from_secs(5))).ok()?;
    let mut req = format!("ws://{addr}/").into_client_request().ok()?;
    req.headers_mut().insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().ok()?);
    tungstenite::client(req, stream).ok().map(|(ws, _)| ws)
}

/// Read advertisements until every topic wanted is there (or the time is up): topic -> channel id.
fn channels_of(
    ws: &mut tungstenite::WebSocket<TcpStream>,
    wanted: &[String],
    timeout: Duration,
) -> std::collections::BTreeMap<String, u64> {
    let mut channels = std::collections::BTreeMap::new();
    let t0 = Instant::now();
    while t0.elapsed() < timeout && !wanted.iter().all(|t| channels.contains_key(t)) {
        match ws.read() {
            Ok(Ws::Text(t)) => {
                let m: serde_json::Value = serde_json::from_str(t.as_str()).unwrap_or_default();
                if m["op"] == "advertise" {
                    for c in m["channels"].as_array().into_iter().flatten() {
                        if let (Some(topic), Some(id)) = (c["topic"].as_str(), c["id"].as_u64()) {
                            channels.insert(topic.to_owned(), id);
                        }
                    }
                }
            }
            Ok(_) => {}
            Err(_) => break,
        }
    }
    channels
}

fn subscribe_all(ws: &mut tungstenite::WebSocket<TcpStream>, channels: &std::collections::BTreeMap<String, u64>) {
    let list: Vec<serde_json::Value> =
        channels.values().enumerate().map(|(i, id)| json!({"id": i + 1, "channelId": id})).collect();
    let _ = ws.send(Ws::text(json!({"op": "subscribe", "subscriptions": list}).to_string()));
}

/// What the main thread saw while the flood held.
#[derive(Debug, Default)]
struct Watch {
    peak_rss: u64,
    worst_healthz: Duration,
    /// Steps per second of each demo simulation over each window, the lowest.
    slowest_steps_per_s: f64,
    /// Over the whole flood, the slowest simulation's.
    mean_steps_per_s: f64,
    peak_descriptors: usize,
}

#[test]
fn a_flood_of_foxglove_clients_that_never_read_leaves_usmd_on_time_and_bounded() {
    let limit = raise_descriptor_limit();
    assert!(limit >= 2 * CONNECTIONS as u64 + 512, "the descriptor limit ({limit}) is too low for this test");
    let fox = format!("127.0.0.1:{}", free_port());
    let server = Server::start("flood", &["--demo", "--foxglove", &fox]);
    let pid = server.child.id();
    let (_, v) = server.request("GET", "/v1/sims", None);
    let ids: Vec<String> = v["sims"].as_array().unwrap().iter().map(|s| s["id"].as_str().unwrap().to_owned()).collect();
    assert_eq!(ids.len(), 4, "{v}");
    let wanted: Vec<String> = ids.iter().map(|id| format!("usm/v1/sims/{id}/foxglove/tf")).collect();

    // A client watching everything for a moment, so that what serving costs is in the level.
    let mut warm = handshake(&fox).expect("a first client is served");
    let channels = channels_of(&mut warm, &wanted, T);
    assert!(wanted.iter().all(|t| channels.contains_key(t)), "{channels:?}");
    subscribe_all(&mut warm, &channels);
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(1) && warm.read().is_ok() {}
    drop(warm);
    std::thread::sleep(Duration::from_secs(1));
    let (rss_before, fds_before) = (rss_bytes(pid), descriptors(pid));

    // The flood: 3,000 connections from 50 threads; the first half of each thread's
    // subscribe to everything, then none reads again. They are held until `release`.
    let admitted = Arc::new(AtomicUsize::new(0));
    let subscribed = Arc::new(AtomicUsize::new(0));
    let held: Arc<Mutex<Vec<tungstenite::WebSocket<TcpStream>>>> = Arc::default();
    let flood_started = Instant::now();
    let threads: Vec<_> = (0..50)
        .map(|t| {
            let (fox, wanted, admitted, subscribed, held) =
                (fox.clone(), wanted.clone(), admitted.clone(), subscribed.clone(), held.clone());
            std::thread::spawn(move || {
                let per = CONNECTIONS / 50;
                for k in 0..per {
                    if flood_started.elapsed() > Duration::from_secs(30) {
                        break;
                    }
                    let Some(mut ws) = handshake(&fox) else { continue };
                    admitted.fetch_add(1, Ordering::Relaxed);
                    if k < SUBSCRIBERS / 50 {
                        let channels = channels_of(&mut ws, &wanted, Duration::from_secs(5));
                        if !channels.is_empty() {
                            subscribe_all(&mut ws, &channels);
                            subscribed.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    held.lock().unwrap().push(ws);
                    let _ = t;
                }
            })
        })
        .collect();

    // Meanwhile, and while the flood holds: the simulations' steps, /healthz, memory.
    let mut watch = Watch { slowest_steps_per_s: f64::INFINITY, ..Default::default() };
    let mut refused_fast = None;
    let watch_until = Instant::now() + Duration::from_secs(40);
    let mut flood_done_at = None;
    let steps = |id: &String| server.sim(id)["step"].as_u64().unwrap();
    let (first_steps, watch_started): (Vec<u64>, Instant) = (ids.iter().map(steps).collect(), Instant::now());
    loop {
        let before: Vec<u64> = ids.iter().map(steps).collect();
        let w0 = Instant::now();
        std::thread::sleep(Duration::from_millis(1000));
        let t = Instant::now();
        let (s, _) = server.request("GET", "/healthz", None);
        let healthz = t.elapsed();
        assert_eq!(s, 200);
        let after: Vec<u64> = ids.iter().map(steps).collect();
        let secs = w0.elapsed().as_secs_f64();
        for (b, a) in before.iter().zip(&after) {
            watch.slowest_steps_per_s = watch.slowest_steps_per_s.min((a - b) as f64 / secs);
        }
        watch.worst_healthz = watch.worst_healthz.max(healthz);
        watch.peak_rss = watch.peak_rss.max(rss_bytes(pid));
        watch.peak_descriptors = watch.peak_descriptors.max(descriptors(pid));
        // One connection past the cap, while the flood holds the places: answered at once.
        if refused_fast.is_none() && admitted.load(Ordering::Relaxed) >= MAX_CLIENTS {
            let t = Instant::now();
            let mut s = TcpStream::connect(&fox).unwrap();
            s.set_read_timeout(Some(Duration::from_secs(3))).unwrap();
            let _ = std::io::Write::write_all(&mut s, b"GET / HTTP/1.1\r\nHost: x\r\n\r\n");
            let mut answer = Vec::new();
            let _ = s.read_to_end(&mut answer);
            refused_fast =
                Some((t.elapsed(), String::from_utf8_lossy(&answer).lines().next().unwrap_or("").to_owned()));
        }
        if flood_done_at.is_none() && threads.iter().all(|t| t.is_finished()) {
            flood_done_at = Some(Instant::now());
        }
        if flood_done_at.is_some_and(|t| t.elapsed() >= HOLD) || Instant::now() > watch_until {
            break;
        }
    }
    let secs = watch_started.elapsed().as_secs_f64();
    watch.mean_steps_per_s =
        ids.iter().zip(&first_steps).map(|(id, b)| (steps(id) - b) as f64 / secs).fold(f64::INFINITY, f64::min);
    let flood_s = flood_done_at.map(|t| (t - flood_started).as_secs_f64());
    for t in threads {
        t.join().unwrap();
    }
    let (admitted, subscribed) = (admitted.load(Ordering::Relaxed), subscribed.load(Ordering::Relaxed));
    drop(std::mem::take(&mut *held.lock().unwrap()));

    // After: descriptors and memory back near their level.
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(15) && descriptors(pid) > fds_before + 8 {
        std::thread::sleep(Duration::from_millis(200));
    }
    std::thread::sleep(Duration::from_secs(1));
    let (rss_after, fds_after) = (rss_bytes(pid), descriptors(pid));
    eprintln!(
        "foxglove flood: {admitted} of {CONNECTIONS} admitted ({subscribed} subscribed) in {flood_s:?} s; \
         {watch:?}; refused probe {refused_fast:?}; RSS {} MB before, {} MB peak, {} MB after; \
         descriptors {fds_before} before, {fds_after} after",
        rss_before >> 20,
        watch.peak_rss >> 20,
        rss_after >> 20
    );

    // A well-behaved client after the flood is served: every robot, its transforms at 25/s.
    let mut c = handshake(&fox).expect("a client after the flood is served");
    let channels = channels_of(&mut c, &wanted, T);
    assert!(wanted.iter().all(|t| channels.contains_key(t)), "after the flood: {channels:?}");
    let tf = channels[&wanted[0]];
    let _ = c.send(Ws::text(json!({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": tf}]}).to_string()));
    let (mut got, t0) = (0, Instant::now());
    while t0.elapsed() < Duration::from_secs(2) {
        match c.read() {
            Ok(Ws::Binary(b)) if b.first() == Some(&1) => got += 1,
            Ok(_) => {}
            Err(e) => panic!("the client after the flood: {e}"),
        }
    }

    // 100 steps/s; a window of 1 s measured over REST, on a machine shared with the flood.
    assert!(watch.slowest_steps_per_s >= 70.0, "simulations late under the flood: {watch:?}");
    assert!(watch.mean_steps_per_s >= 90.0, "simulations late under the flood: {watch:?}");
    assert!(watch.worst_healthz < Duration::from_secs(1), "/healthz slow under the flood: {watch:?}");
    assert!(
        watch.peak_rss < rss_before + RELAY_BOUND_BYTES,
        "usmd grew from {} MB to {} MB, past the bound ({} MB more)",
        rss_before >> 20,
        watch.peak_rss >> 20,
        RELAY_BOUND_BYTES >> 20
    );
    // At most the cap at once; a place freed by a client closed for not reading may be
    // taken again while the flood goes on.
    assert!(admitted <= 2 * MAX_CLIENTS, "{admitted} clients admitted, with a cap of {MAX_CLIENTS}");
    let (elapsed, line) = refused_fast.expect("a connection past the cap was tried");
    assert!(elapsed < Duration::from_secs(1) && line.contains("503"), "past the cap: {line:?} in {elapsed:?}");
    assert!(fds_after <= fds_before + 8, "descriptors {fds_before} before the flood, {fds_after} after");
    // glibc keeps some of what the relays freed (45-50 MB here); far under the peak.
    assert!(rss_after < rss_before + (64 << 20), "RSS {} MB before, {} MB after", rss_before >> 20, rss_after >> 20);
    assert!(got >= 30, "{got} transforms in 2 s after the flood");
}
