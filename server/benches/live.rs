//! What the live view costs: usmd's CPU with 100 paper-case simulations at 100 Hz in real
//! time, first with no page open, then with 1, 2 and 4 pages that each watch 16 of them
//! (the most one page may) and read every message, as a browser tab does. Prints usmd's
//! CPU [cores] over each window and the cost per page, and what the pages received.
//!
//! cargo bench -p usm-server --bench live
//! USM_LIVE_SIMS=100 USM_LIVE_SECONDS=20 cargo bench -p usm-server --bench live
//!
//! Everything runs on 127.0.0.1 with ports chosen here; every loop is bounded in time.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use std::io::{BufRead, BufReader};
use std::net::{TcpListener, TcpStream};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn env_or(name: &str, default: u64) -> u64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

struct KillOnDrop(std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// usmd's user + system CPU time so far [s].
fn cpu_s(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // Fields after the command name (which is in parentheses): utime is the 14th field.
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = rest.split(' ').collect();
    let ticks: f64 = f[11].parse::<f64>().unwrap() + f[12].parse::<f64>().unwrap();
    ticks / 100.0 // USER_HZ
}

fn main() {
    let sims = env_or("USM_LIVE_SIMS", 100);
    let seconds = env_or("USM_LIVE_SECONDS", 20);
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let scenario = std::fs::read_to_string(root.join("scenarios/paper-case-1.json")).unwrap().replacen(
        "\"duration\"",
        "\"at_duration\": \"continue\", \"duration\"",
        1,
    );
    let http_port = free_port();
    let child = Command::new(env!("CARGO_BIN_EXE_usmd"))
        .args(["serve", "--http", &format!("127.0.0.1:{http_port}")])
        .args(["--zenoh-listen", &format!("tcp/127.0.0.1:{}", free_port()), "--server-id", "live"])
        .arg("--record-dir")
        .arg(std::env::temp_dir().join(format!("usm-live-{}", std::process::id())))
        .env("RUST_LOG", "error")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut child = KillOnDrop(child);
    let pid = child.0.id();
    let mut lines = BufReader::new(child.0.stdout.take().unwrap()).lines();
    let started = Instant::now();
    loop {
        assert!(started.elapsed() < Duration::from_secs(30), "usmd did not start");
        match lines.next() {
            Some(Ok(l)) if l.starts_with("usmd serving") => break,
            Some(_) => {}
            None => panic!("usmd exited"),
        }
    }
    let agent: ureq::Agent = ureq::Agent::config_builder().http_status_as_error(false).build().into();
    let mut ids = Vec::new();
    for _ in 0..sims {
        let mut r = agent
            .post(format!("http://127.0.0.1:{http_port}/v1/sims"))
            .header("content-type", "application/json")
            .send(&scenario)
            .unwrap();
        let v: serde_json::Value = serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap();
        ids.push(v["id"].as_str().unwrap().to_owned());
    }
    std::thread::sleep(Duration::from_secs(3));
    println!("live: {sims} simulations at 100 Hz, {seconds} s windows, usmd pid {pid}");
    println!("pages  usmd CPU [cores]  per page [cores]  messages/s received");
    let mut base = 0.0;
    for pages in [0usize, 1, 2, 4] {
        let stop = Arc::new(AtomicBool::new(false));
        let received = Arc::new(AtomicU64::new(0));
        let mut threads = Vec::new();
        for p in 0..pages {
            let watch: Vec<&String> = ids.iter().cycle().skip(16 * p).take(16).collect();
            let msg = serde_json::json!({ "watch": watch }).to_string();
            let (stop, received) = (stop.clone(), received.clone());
            let addr = format!("127.0.0.1:{http_port}");
            threads.push(std::thread::spawn(move || {
                let stream = TcpStream::connect(&addr).unwrap();
                stream.set_read_timeout(Some(Duration::from_millis(500))).unwrap();
                let (mut ws, _) = tungstenite::client(format!("ws://{addr}/v1/live"), stream).unwrap();
                ws.send(tungstenite::Message::text(msg)).unwrap();
                while !stop.load(Ordering::Relaxed) {
                    if let Ok(tungstenite::Message::Text(_)) = ws.read() {
                        received.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }));
        }
        std::thread::sleep(Duration::from_secs(3)); // the pages settle in
        let (c0, r0, t0) = (cpu_s(pid), received.load(Ordering::Relaxed), Instant::now());
        std::thread::sleep(Duration::from_secs(seconds));
        let wall = t0.elapsed().as_secs_f64();
        let cores = (cpu_s(pid) - c0) / wall;
        let rate = (received.load(Ordering::Relaxed) - r0) as f64 / wall;
        stop.store(true, Ordering::Relaxed);
        for t in threads {
            let _ = t.join();
        }
        if pages == 0 {
            base = cores;
        }
        let per = if pages == 0 { 0.0 } else { (cores - base) / pages as f64 };
        println!("{pages:>5}  {cores:>16.3}  {per:>16.4}  {rate:>10.0}");
    }
}
