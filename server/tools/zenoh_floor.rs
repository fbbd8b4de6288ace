//! The transport's own latency on this machine, without usmd: one process publishes
//! 8-byte timestamps on a key, another (Zenoh client mode, as the load bench's subscriber)
//! receives them and prints the p50/p99 of publication-to-callback latency. It is the floor
//! under `cargo bench -p usm-server --bench load`'s latency figures (docs/performance-notes.md).
//!
//! cargo run --release -p usm-server --example zenoh_floor -- pub tcp/127.0.0.1:17447 500 &
//! cargo run --release -p usm-server --example zenoh_floor -- sub tcp/127.0.0.1:17447

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::Context;
use zenoh::Wait;

fn now_ns() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX))
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let role = args.next().context("usage: zenoh_floor pub|sub ENDPOINT [RATE_HZ]")?;
    let endpoint = args.next().context("an endpoint, e.g. tcp/127.0.0.1:17447")?;
    let rate_hz: u64 = args.next().and_then(|x| x.parse().ok()).unwrap_or(500).max(1);
    let zerr = |e: zenoh::Error| anyhow::anyhow!("{e}");
    let mut c = zenoh::Config::default();
    c.insert_json5("scouting/multicast/enabled", "false").map_err(zerr)?;
    if role == "pub" {
        c.insert_json5("mode", "\"peer\"").map_err(zerr)?;
        c.insert_json5("listen/endpoints", &format!("[\"{endpoint}\"]")).map_err(zerr)?;
        let z = zenoh::open(c).wait().map_err(zerr)?;
        let p = z.declare_publisher("usm/floor").wait().map_err(zerr)?;
        loop {
            std::thread::sleep(Duration::from_micros(1_000_000 / rate_hz));
            p.put(now_ns().to_le_bytes().to_vec()).wait().map_err(zerr)?;
        }
    }
    c.insert_json5("mode", "\"client\"").map_err(zerr)?;
    c.insert_json5("connect/endpoints", &format!("[\"{endpoint}\"]")).map_err(zerr)?;
    let z = zenoh::open(c).wait().map_err(zerr)?;
    let (tx, rx) = std::sync::mpsc::channel();
    let _sub = z
        .declare_subscriber("usm/floor")
        .callback(move |s| {
            let b = s.payload().to_bytes();
            if let Some(t) = b.get(..8).and_then(|x| <[u8; 8]>::try_from(x).ok()) {
                let _ = tx.send(now_ns() - i64::from_le_bytes(t));
            }
        })
        .wait()
        .map_err(zerr)?;
    std::thread::sleep(Duration::from_secs(1));
    while rx.try_recv().is_ok() {}
    let mut v = Vec::with_capacity(3000);
    while v.len() < 3000 {
        v.push(rx.recv_timeout(Duration::from_secs(10)).context("no sample within 10 s: is the publisher running?")?);
    }
    v.sort_unstable();
    let pct = |p: f64| v[((v.len() - 1) as f64 * p) as usize] as f64 / 1000.0;
    println!("{} samples: p50 {:.0} us, p99 {:.0} us", v.len(), pct(0.5), pct(0.99));
    Ok(())
}
