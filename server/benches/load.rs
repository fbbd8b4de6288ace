//! Load bench of `usmd serve`: N concurrent paper-case simulations at 100 Hz in real time,
//! each publishing state at 50 Hz; prints the sustained figures, the CPU use, and the
//! state-publication latency to a subscriber in this (another) process, and the VM's steal
//! time over the measured window (time the hypervisor took the CPUs away) and the mean
//! utilisation of usmd's scheduler workers (from its /metrics).
//!
//! When usmd's admission refuses a simulation (429: its workers are as busy as
//! --max-worker-utilisation allows), creation stops there: the run says how many were
//! admitted, the load usmd measured (its workers' utilisation, the running load in cores) and
//! the reason the 429 gave, measures the admitted ones, and the next N follows.
//!
//! cargo bench -p usm-server --bench load            (N = 10, 100, 200, ..., 600)
//! USM_BENCH_SIMS=500 cargo bench -p usm-server --bench load
//! USM_BENCH_SUBSCRIBE=0 ...: nobody subscribes to the states (they are still published),
//! which shows the server's own capacity without the subscriber's CPU on the same 2 cores.
//! USM_BENCH_USMD=PATH: run that usmd binary instead of this build's (A/B comparisons).
//! USM_BENCH_ZENOH_CONFIG=FILE: passed to usmd as --zenoh-config.
//! USM_BENCH_LOWLATENCY=1: Zenoh's LowLatency transport (QoS off) for usmd (through a config
//! file written here, unless USM_BENCH_ZENOH_CONFIG is given) and for the subscriber; each put
//! is written to the socket by the thread that puts, with no transmit thread and no dropping
//! (docs/performance-notes.md has what that costs when a subscriber stops reading).
//! USM_BENCH_SECONDS=S: measure over S seconds after the warm-up (default 10; late steps come
//! in rare bursts, so a longer window estimates their rate better).
//! USM_BENCH_TIMELINE=1: also print when in the window the late steps fell.
//! USM_BENCH_PERCENTILES=1: also print more latency percentiles (p90 ... max).
//! USM_BENCH_PHASES=1: also print the median latency by the time of creation modulo 4 ms (the
//! kernel's tick here) and 1 ms, and the spread of the simulations' median latencies.
//! USM_BENCH_FREEZE_MS=M: stop usmd (SIGSTOP, SIGCONT) for M ms every 10 s of the window
//! (the first 5 s in), which emulates the VM's pauses (measured here: 25-100 ms of both vCPUs
//! at once every minute or two) and measures how fast the scheduler catches up after one.
//! ZENOH_RUNTIME=RON: Zenoh's runtime threads, for usmd and this process (default: usm-sim's
//! recommended runtimes, `usm_proto::runtime`; `()` for Zenoh's defaults).
//! USM_BENCH_CPU_LATENCY_US=N|off: usmd's --cpu-latency-us (default 0: idle CPUs poll, the
//! real-time setting; needs root); `off` measures the machine's stock idle behaviour.
//!
//! Everything runs on 127.0.0.1 with ports chosen here; every loop is bounded in time.
//!
//! Run by `cargo test` (without `--bench`), it is a smoke test of the refusal path against a
//! real usmd: 2 then 6 simulations with `--max-sims 4` and a 1 s window; the second must stop
//! at simulation 5 with 4 admitted and measured (it once panicked on the 429).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use usm_proto::v1;
use usm_proto::Message;
use zenoh::Wait;

/// One state received by the subscriber.
#[derive(Debug, Clone, Copy)]
struct Received {
    /// The number in the simulation's id (`bench-17`: 17).
    sim: u32,
    /// Its `publish_time_ns` and the subscriber's clock at the callback [ns since the epoch].
    created_ns: i64,
    received_ns: i64,
}

impl Received {
    fn latency_ns(&self) -> i64 {
        self.received_ns - self.created_ns
    }
}

/// Most states kept for the latency figures (24 bytes each: 1.6 GB).
const MAX_RECEIVED: usize = 1 << 26;

fn median_us(v: &mut [i64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mid = v.len() / 2;
    *v.select_nth_unstable(mid).1 as f64 / 1000.0
}

/// Whether the latency depends on when in the kernel's 4 ms tick (HZ = 250 here) or in the
/// millisecond a state was made, and how far the simulations' own medians spread: a
/// simulation's states are made at a fixed phase of both (50 Hz), so a phase effect shows as
/// simulations that are always slow.
fn print_phases(received: &[Received]) {
    for (period_ns, name) in [(4_000_000i64, "4 ms"), (1_000_000, "1 ms")] {
        let mut bins: Vec<Vec<i64>> = vec![Vec::new(); 8];
        for r in received {
            let phase = r.created_ns.rem_euclid(period_ns);
            bins[(phase * 8 / period_ns) as usize].push(r.latency_ns());
        }
        let medians: Vec<String> = bins.iter_mut().map(|b| format!("{:.0}", median_us(b))).collect();
        println!("median latency [us] by creation time mod {name}, in eighths: {}", medians.join(" "));
    }
    let mut per_sim: std::collections::BTreeMap<u32, Vec<i64>> = std::collections::BTreeMap::new();
    for r in received {
        per_sim.entry(r.sim).or_default().push(r.latency_ns());
    }
    let mut medians: Vec<f64> = per_sim.values_mut().map(|v| median_us(v)).collect();
    medians.sort_by(f64::total_cmp);
    if let (Some(lo), Some(hi)) = (medians.first(), medians.last()) {
        let q = |p: f64| medians[((medians.len() - 1) as f64 * p) as usize];
        println!(
            "simulations' median latencies [us]: min {lo:.0}, p25 {:.0}, p50 {:.0}, p75 {:.0}, max {hi:.0}",
            q(0.25),
            q(0.5),
            q(0.75)
        );
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    // Fields after the parenthesised command name; utime and stime are 14 and 15.
    let after = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

/// Steal time of all CPUs so far [s]: time the hypervisor ran something else while this VM
/// wanted to run (the 8th number of /proc/stat's `cpu` line, in 1/100 s).
fn steal_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let cpu = stat.lines().next().unwrap_or_default();
    cpu.split_whitespace().nth(8).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0) / 100.0
}

/// Where admission stopped the creation of a run's simulations: the first refused one, the
/// load usmd measured then, and the reason its 429 gave.
struct Refusal {
    /// The number of the refused simulation (1-based): `at - 1` were admitted.
    at: usize,
    /// Each scheduler worker's busy fraction over the last second (`usm_worker_utilisation`,
    /// what admission compares with --max-worker-utilisation), or the rate of its busy
    /// counter over a second for a usmd without that gauge.
    utilisation: Vec<f64>,
    /// The running realtime simulations' estimated cores (`usm_load_cores`, --max-load).
    load_cores: Option<f64>,
    /// The 429's `detail`, and its `limit` when it names one.
    reason: String,
}

/// A gauge's values in Prometheus text, in the order listed.
fn gauge(text: &str, name: &str) -> Vec<f64> {
    text.lines()
        .filter(|l| l.strip_prefix(name).is_some_and(|rest| rest.starts_with(['{', ' '])))
        .filter_map(|l| l.rsplit_once(' ').and_then(|(_, v)| v.parse().ok()))
        .collect()
}

impl Refusal {
    fn read(agent: &ureq::Agent, base: &str, at: usize, body: &str) -> Self {
        let metrics = || agent.get(format!("{base}/metrics")).call().unwrap().body_mut().read_to_string().unwrap();
        let text = metrics();
        let mut utilisation = gauge(&text, "usm_worker_utilisation");
        if utilisation.is_empty() {
            let busy0 = gauge(&text, "usm_worker_busy_seconds_total");
            let t0 = Instant::now();
            std::thread::sleep(Duration::from_secs(1));
            let busy1 = gauge(&metrics(), "usm_worker_busy_seconds_total");
            let dt = t0.elapsed().as_secs_f64();
            utilisation = busy1.iter().zip(&busy0).map(|(b1, b0)| (b1 - b0) / dt).collect();
        }
        let problem: serde_json::Value = serde_json::from_str(body).unwrap_or_default();
        let mut reason = problem["detail"].as_str().unwrap_or(body).to_owned();
        if let Some(limit) = problem["limit"].as_str() {
            reason = format!("{reason} (limit {limit})");
        }
        Self { at, utilisation, load_cores: gauge(&text, "usm_load_cores").first().copied(), reason }
    }
}

struct Figures {
    /// Simulations admitted and measured, of `asked`.
    sims: usize,
    asked: usize,
    refusal: Option<Refusal>,
    state_rate: f64,
    min_recent_rtf: f64,
    min_rtf: f64,
    mean_rtf: f64,
    late_fraction: f64,
    steal_fraction: f64,
    /// Mean utilisation of the scheduler workers (stepping and publishing).
    worker_busy: f64,
    cpu_cores: f64,
    subscriber_cores: f64,
    p50_us: f64,
    p99_us: f64,
}

/// How long the figures are measured, after the warm-up (USM_BENCH_SECONDS, default 10).
fn measured_window() -> Duration {
    if smoke() {
        return Duration::from_secs(1);
    }
    let s = std::env::var("USM_BENCH_SECONDS").ok().and_then(|v| v.parse::<f64>().ok()).unwrap_or(10.0);
    Duration::from_secs_f64(s.clamp(1.0, 3600.0))
}

/// How long to stop usmd every 10 s of the window (USM_BENCH_FREEZE_MS), if at all.
fn freeze_ms() -> Option<u64> {
    std::env::var("USM_BENCH_FREEZE_MS").ok().and_then(|v| v.parse().ok()).filter(|&ms| ms > 0)
}

/// usmd's `--cpu-latency-us` for this run, None for `off`.
fn cpu_latency_us() -> Option<String> {
    if smoke() {
        return None;
    }
    match std::env::var("USM_BENCH_CPU_LATENCY_US") {
        Ok(v) if v == "off" => None,
        Ok(v) => Some(v),
        Err(_) => Some("0".to_owned()),
    }
}

/// usmd's Zenoh config for `USM_BENCH_LOWLATENCY=1`: its defaults (peer, no multicast
/// scouting; the bench gives the endpoints) with the LowLatency transport, which needs QoS off.
const LOWLATENCY_JSON5: &str = r#"{
  mode: "peer",
  scouting: { multicast: { enabled: false } },
  transport: { unicast: { lowlatency: true, qos: { enabled: false } } },
}
"#;

fn lowlatency() -> bool {
    std::env::var("USM_BENCH_LOWLATENCY").is_ok_and(|v| v == "1")
}

fn run(n: usize, subscribe: bool) -> Figures {
    let http_port = free_port();
    let zenoh = format!("tcp/127.0.0.1:{}", free_port());
    let usmd = std::env::var("USM_BENCH_USMD").unwrap_or_else(|_| env!("CARGO_BIN_EXE_usmd").to_owned());
    let written = (lowlatency() && std::env::var_os("USM_BENCH_ZENOH_CONFIG").is_none()).then(|| {
        let path = std::env::temp_dir().join(format!("usm-bench-lowlatency-{}.json5", std::process::id()));
        std::fs::write(&path, LOWLATENCY_JSON5).unwrap();
        path
    });
    let zenoh_config =
        std::env::var("USM_BENCH_ZENOH_CONFIG").ok().or_else(|| written.as_ref().map(|p| p.display().to_string()));
    let mut child = Command::new(usmd)
        .args(["serve", "--http", &format!("127.0.0.1:{http_port}"), "--zenoh-listen", &zenoh, "--server-id", "bench"])
        .args(["--max-sims", if smoke() { "4" } else { "5000" }])
        .args(zenoh_config.map(|f| vec!["--zenoh-config".to_string(), f]).unwrap_or_default())
        .args(cpu_latency_us().map(|us| vec!["--cpu-latency-us".to_string(), us]).unwrap_or_default())
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(30) {
        match lines.next() {
            Some(Ok(l)) if l.starts_with("usmd serving") => {
                if let Some(p) = &written {
                    let _ = std::fs::remove_file(p);
                }
                break;
            }
            Some(_) => {}
            None => panic!(
                "usmd exited before serving (its stderr says why; without root use USM_BENCH_CPU_LATENCY_US=off)"
            ),
        }
    }
    let agent: ureq::Agent = ureq::Agent::config_builder().http_status_as_error(false).build().into();
    let base = format!("http://127.0.0.1:{http_port}");
    // The simulations run for the whole measurement, past the scenario's 60 s.
    let scenario = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../scenarios/paper-case-1.json"))
        .unwrap()
        .replacen("\"duration\"", "\"at_duration\": \"continue\", \"duration\"", 1);
    // Admission may refuse before n (429: the server is full, by its measured utilisation or
    // load budget): that is the server doing its job, so creation stops at the first refusal,
    // says where and why, and what was admitted is measured. Any other answer is a failure.
    let mut admitted = 0;
    let mut refusal = None;
    for i in 1..=n {
        let mut r =
            agent.post(format!("{base}/v1/sims")).header("content-type", "application/json").send(&scenario).unwrap();
        let status = r.status().as_u16();
        let body = r.body_mut().read_to_string().unwrap_or_default();
        match status {
            201 => admitted += 1,
            429 => {
                refusal = Some(Refusal::read(&agent, &base, i, &body));
                break;
            }
            _ => panic!("creating simulation {i} of {n}: {status} {body}"),
        }
    }
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"client\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    c.insert_json5("connect/endpoints", &format!("[\"{zenoh}\"]")).unwrap();
    if lowlatency() {
        c.insert_json5("transport/unicast/lowlatency", "true").unwrap();
        c.insert_json5("transport/unicast/qos/enabled", "false").unwrap();
    }
    let z = zenoh::open(c).wait().unwrap();
    let count = Arc::new(AtomicU64::new(0));
    // Every state of the window (25,000/s at 500 simulations: 180 MB for 300 s), up to a bound.
    let latencies: Arc<Mutex<Vec<Received>>> = Arc::new(Mutex::new(Vec::with_capacity(1 << 20)));
    let (cnt, lat) = (count.clone(), latencies.clone());
    let key = if subscribe { "usm/v1/sims/*/state" } else { "usm/v1/nobody/listens/here" };
    let _sub = z
        .declare_subscriber(key)
        .callback(move |s| {
            let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as i64;
            if let Ok(m) = v1::State::decode(&*s.payload().to_bytes()) {
                cnt.fetch_add(1, Ordering::Relaxed);
                if let Ok(mut l) = lat.try_lock() {
                    if l.len() < MAX_RECEIVED {
                        let sim = m.sim_id.rsplit('-').next().and_then(|n| n.parse().ok()).unwrap_or(0);
                        l.push(Received { sim, created_ns: m.publish_time_ns, received_ns: now });
                    }
                }
            }
        })
        .wait()
        .unwrap();
    let sims = |agent: &ureq::Agent| -> serde_json::Value {
        let mut r = agent.get(format!("{base}/v1/sims")).call().unwrap();
        serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap()
    };
    // Sum over the scheduler workers of their busy time [s] and how many there are.
    let workers_busy = |agent: &ureq::Agent| -> (f64, usize) {
        let mut r = agent.get(format!("{base}/metrics")).call().unwrap();
        let text = r.body_mut().read_to_string().unwrap();
        let busy: Vec<f64> = text
            .lines()
            .filter(|l| l.starts_with("usm_worker_busy_seconds_total{"))
            .filter_map(|l| l.rsplit_once(' ').and_then(|(_, v)| v.parse().ok()))
            .collect();
        (busy.iter().sum(), busy.len())
    };
    let late_total = |v: &serde_json::Value| -> (u64, u64) {
        let a = v["sims"].as_array().unwrap();
        (a.iter().map(|s| s["late_steps"].as_u64().unwrap()).sum(), a.iter().map(|s| s["step"].as_u64().unwrap()).sum())
    };
    // Warm up, then measure.
    let window = measured_window();
    std::thread::sleep(Duration::from_secs(4));
    let v0 = sims(&agent);
    let (late0, steps0) = late_total(&v0);
    let cpu0 = cpu_seconds(child.id());
    let own0 = cpu_seconds(std::process::id());
    let steal0 = steal_seconds();
    let (busy0, _) = workers_busy(&agent);
    count.store(0, Ordering::Relaxed);
    latencies.lock().unwrap().clear();
    let t0 = Instant::now();
    let freezer = freeze_ms().map(|ms| {
        let pid = child.id().to_string();
        std::thread::spawn(move || {
            let mut freezes = 0u32;
            let mut next = Duration::from_secs(5);
            while next + Duration::from_millis(ms + 500) < window {
                std::thread::sleep(next.saturating_sub(t0.elapsed()));
                let _ = Command::new("kill").args(["-STOP", &pid]).status();
                std::thread::sleep(Duration::from_millis(ms));
                let _ = Command::new("kill").args(["-CONT", &pid]).status();
                freezes += 1;
                next += Duration::from_secs(10);
            }
            freezes
        })
    });
    if std::env::var("USM_BENCH_TIMELINE").is_ok_and(|v| v == "1") {
        // Where in the window the late steps fell (a stall or spread out); the polling
        // itself costs usmd a little.
        let mut prev = late0;
        let mut bursts = Vec::new();
        while t0.elapsed() < window {
            std::thread::sleep(Duration::from_millis(250));
            let (late, _) = late_total(&sims(&agent));
            if late > prev {
                bursts.push(format!("{:.2} s: {}", t0.elapsed().as_secs_f64(), late - prev));
            }
            prev = late;
        }
        println!(
            "late steps by quarter second of the window: {}",
            if bursts.is_empty() { "none".to_owned() } else { bursts.join(", ") }
        );
    } else {
        std::thread::sleep(window);
    }
    let freezes = freezer.map_or(0, |f| f.join().unwrap());
    let wall = t0.elapsed().as_secs_f64();
    let received = count.load(Ordering::Relaxed);
    let cpu1 = cpu_seconds(child.id());
    let own1 = cpu_seconds(std::process::id());
    let steal1 = steal_seconds();
    let (busy1, workers) = workers_busy(&agent);
    let v1 = sims(&agent);
    let (late1, steps1) = late_total(&v1);
    let rtfs_of = |field: &str| -> Vec<f64> {
        v1["sims"].as_array().unwrap().iter().map(|s| s[field].as_f64().unwrap()).collect()
    };
    let (rtfs, recent) = (rtfs_of("measured_real_time_factor"), rtfs_of("recent_real_time_factor"));
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
    let _ = Command::new("kill").args(["-TERM", &child.id().to_string()]).status();
    let _ = child.wait();
    let states = std::mem::take(&mut *latencies.lock().unwrap());
    if std::env::var("USM_BENCH_PHASES").is_ok_and(|v| v == "1") {
        print_phases(&states);
    }
    let mut l: Vec<i64> = states.iter().map(Received::latency_ns).collect();
    l.sort_unstable();
    let pct = |p: f64| if l.is_empty() { f64::NAN } else { l[((l.len() - 1) as f64 * p) as usize] as f64 / 1000.0 };
    if std::env::var("USM_BENCH_PERCENTILES").is_ok_and(|v| v == "1") {
        println!(
            "latency [us]: p50 {:.0}, p90 {:.0}, p95 {:.0}, p99 {:.0}, p99.9 {:.0}, max {:.0}",
            pct(0.5),
            pct(0.9),
            pct(0.95),
            pct(0.99),
            pct(0.999),
            pct(1.0)
        );
    }
    if freezes > 0 {
        println!(
            "usmd stopped {freezes} times for {} ms: {:.0} late steps per stop",
            freeze_ms().unwrap_or(0),
            (late1 - late0) as f64 / f64::from(freezes)
        );
    }
    Figures {
        sims: admitted,
        asked: n,
        refusal,
        state_rate: received as f64 / wall,
        min_recent_rtf: recent.iter().copied().fold(f64::INFINITY, f64::min),
        min_rtf: rtfs.iter().copied().fold(f64::INFINITY, f64::min),
        mean_rtf: rtfs.iter().sum::<f64>() / rtfs.len().max(1) as f64,
        late_fraction: (late1 - late0) as f64 / (steps1 - steps0).max(1) as f64,
        steal_fraction: (steal1 - steal0) / (wall * cores),
        worker_busy: (busy1 - busy0) / (wall * workers.max(1) as f64),
        cpu_cores: (cpu1 - cpu0) / wall,
        subscriber_cores: (own1 - own0) / wall,
        p50_us: pct(0.5),
        p99_us: pct(0.99),
    }
}

/// Run by `cargo test` (no `--bench` argument): the smoke test of the refusal path.
fn smoke() -> bool {
    static SMOKE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *SMOKE.get_or_init(|| !std::env::args().any(|a| a == "--bench"))
}

fn main() {
    // The subscriber here is set up as usm-client recommends (usmd does the same for
    // itself); ZENOH_RUNTIME='()' in the environment measures Zenoh's default runtimes.
    usm_proto::runtime::use_recommended_zenoh_runtime();
    // `cargo bench` passes --bench; `cargo test` nothing (the smoke test).
    let counts: Vec<usize> = match std::env::var("USM_BENCH_SIMS") {
        _ if smoke() => vec![2, 6],
        Ok(v) => v.split(',').filter_map(|x| x.trim().parse().ok()).collect(),
        Err(_) => vec![10, 100, 200, 300, 400, 500, 600],
    };
    let subscribe = std::env::var("USM_BENCH_SUBSCRIBE").map_or(true, |v| v != "0");
    println!(
        "machine: {} cores; each sim: paper case 1, 100 Hz steps, 50 Hz state; a subscriber to all states in this process: {subscribe}; Zenoh transport: {}; usmd --cpu-latency-us: {}; measured over {:.0} s after a 4 s warm-up",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        if lowlatency() { "lowlatency" } else { "universal" },
        cpu_latency_us().unwrap_or_else(|| "off".to_owned()),
        measured_window().as_secs_f64()
    );
    println!(
        "{:>6} {:>10} {:>10} {:>11} {:>9} {:>9} {:>8} {:>8} {:>7} {:>9} {:>9} {:>7} {:>7}",
        "sims",
        "states/s",
        "expected/s",
        "min rtf 10s",
        "min rtf",
        "mean rtf",
        "late %",
        "steal %",
        "busy %",
        "cpu cores",
        "sub cores",
        "p50 us",
        "p99 us"
    );
    let mut rows = Vec::new();
    for n in counts {
        let f = run(n, subscribe);
        println!(
            "{:>6} {:>10.0} {:>10} {:>11.4} {:>9.4} {:>9.4} {:>8.4} {:>8.3} {:>7.1} {:>9.2} {:>9.2} {:>7.0} {:>7.0}",
            f.sims,
            f.state_rate,
            f.sims * 50,
            f.min_recent_rtf,
            f.min_rtf,
            f.mean_rtf,
            100.0 * f.late_fraction,
            100.0 * f.steal_fraction,
            100.0 * f.worker_busy,
            f.cpu_cores,
            f.subscriber_cores,
            f.p50_us,
            f.p99_us
        );
        if let Some(r) = &f.refusal {
            let busy: Vec<String> = r.utilisation.iter().map(|u| format!("{:.0} %", 100.0 * u)).collect();
            println!(
                "       admission refused simulation {} of {}: {} admitted (measured above); workers busy {} (last second), running realtime load {} cores; 429: {}",
                r.at,
                f.asked,
                f.sims,
                busy.join(", "),
                r.load_cores.map_or("n/a".to_owned(), |c| format!("{c:.2}")),
                r.reason
            );
        }
        rows.push((f.asked, f.sims, f.refusal.as_ref().map(|r| r.at)));
    }
    if smoke() {
        // 2 of 2 admitted; of 6, simulation 5 refused (the 429 of --max-sims 4) and 4 measured.
        assert_eq!(rows, [(2, 2, None), (6, 4, Some(5))], "(asked, admitted and measured, refused at)");
        println!("load bench smoke: 1 passed, 0 failed");
    }
}
