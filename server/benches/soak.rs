//! Soak bench of `usmd serve`: a base load of paper-case simulations in real time (default
//! 400, about 80 % of the measured capacity of 500 on this 2-core machine) while a client
//! churns beside it for the whole window: creates and deletes simulations, starts and stops
//! recordings, downloads them, starts and deletes replays, and mixes in bad requests (absurd
//! numbers, foreign content types and origins, unknown ids, step requests on running
//! simulations, huge step requests). Prints, every 30 s and at the end, the base
//! simulations' late steps, usmd's resident memory and open descriptors: all three should
//! stay flat.
//!
//! cargo bench -p usm-server --bench soak                       (30 minutes, 400 simulations)
//! USM_SOAK_SECONDS=600 USM_SOAK_SIMS=400 cargo bench -p usm-server --bench soak
//!
//! Everything runs on 127.0.0.1 with ports chosen here; every loop is bounded in time.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use std::io::{BufRead, BufReader, Read};
use std::net::TcpListener;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn env_or(name: &str, default: u64) -> u64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

struct Http {
    base: String,
    agent: ureq::Agent,
}

impl Http {
    fn send(&self, method: &str, path: &str, body: Option<&str>, headers: &[(&str, &str)]) -> (u16, String) {
        let url = format!("{}{path}", self.base);
        let resp = match method {
            "GET" => {
                let mut r = self.agent.get(&url);
                for (k, v) in headers {
                    r = r.header(*k, *v);
                }
                r.call()
            }
            "DELETE" => self.agent.delete(&url).call(),
            _ => {
                let mut r = self.agent.post(&url);
                let mut typed = false;
                for (k, v) in headers {
                    typed |= k.eq_ignore_ascii_case("content-type");
                    r = r.header(*k, *v);
                }
                if !typed {
                    r = r.header("content-type", "application/json");
                }
                r.send(body.unwrap_or(""))
            }
        };
        match resp {
            Ok(mut r) => {
                let status = r.status().as_u16();
                let mut text = String::new();
                let _ = r.body_mut().as_reader().read_to_string(&mut text);
                (status, text)
            }
            Err(e) => (0, e.to_string()),
        }
    }

    fn json(&self, method: &str, path: &str, body: Option<&str>) -> (u16, serde_json::Value) {
        let (s, t) = self.send(method, path, body, &[]);
        (s, serde_json::from_str(&t).unwrap_or(serde_json::Value::Null))
    }
}

fn proc_figures(pid: u32) -> (u64, usize) {
    let rss_kb = std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines().find_map(|l| l.strip_prefix("VmRSS:").and_then(|v| v.trim().trim_end_matches(" kB").parse().ok()))
        })
        .unwrap_or(0);
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).map(|d| d.count()).unwrap_or(0);
    (rss_kb, fds)
}

/// (steps, late steps) summed over the given simulations.
fn late(http: &Http, base: &std::collections::BTreeSet<String>) -> (u64, u64) {
    let (_, v) = http.json("GET", "/v1/sims", None);
    let mut out = (0, 0);
    for s in v["sims"].as_array().into_iter().flatten() {
        if base.contains(s["id"].as_str().unwrap_or("")) {
            out.0 += s["step"].as_u64().unwrap_or(0);
            out.1 += s["late_steps"].as_u64().unwrap_or(0);
        }
    }
    out
}

/// Kills usmd when the bench ends in any way (a failed assertion included), so that no
/// orphaned server loads the machine after it.
struct KillOnDrop(std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn main() {
    let seconds = env_or("USM_SOAK_SECONDS", 1800);
    let sims = env_or("USM_SOAK_SIMS", 400);
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    // The base load runs for the whole soak, past the scenario's 60 s.
    let scenario = std::fs::read_to_string(root.join("scenarios/paper-case-1.json")).unwrap().replacen(
        "\"duration\"",
        "\"at_duration\": \"continue\", \"duration\"",
        1,
    );
    let record_dir = std::env::temp_dir().join(format!("usm-soak-{}", std::process::id()));
    std::fs::create_dir_all(&record_dir).unwrap();
    let http_port = free_port();
    let child = Command::new(env!("CARGO_BIN_EXE_usmd"))
        .args(["serve", "--http", &format!("127.0.0.1:{http_port}")])
        .args(["--zenoh-listen", &format!("tcp/127.0.0.1:{}", free_port()), "--server-id", "soak"])
        .arg("--record-dir")
        .arg(&record_dir)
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
    let http = Http {
        base: format!("http://127.0.0.1:{http_port}"),
        agent: ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(30)))
            .build()
            .into(),
    };
    let mut base = std::collections::BTreeSet::new();
    for k in 0..sims {
        let (s, v) = http.json("POST", "/v1/sims", Some(&scenario));
        assert_eq!(s, 201, "base simulation {k}: {v}");
        base.insert(v["id"].as_str().unwrap().to_owned());
        if k % 50 == 49 {
            std::thread::sleep(Duration::from_millis(500));
        }
    }
    println!("soak: {sims} base simulations, {seconds} s of churn; usmd pid {pid}");
    std::thread::sleep(Duration::from_secs(5));
    let (steps0, late0) = late(&http, &base);
    let (rss0, fds0) = proc_figures(pid);
    println!(
        "{:>6} {:>12} {:>10} {:>9} {:>5} {:>8} {:>8}",
        "t [s]", "base steps", "late", "late %", "fds", "RSS MB", "requests"
    );
    let t0 = Instant::now();
    let mut next_report = Duration::from_secs(30);
    let mut churn: Vec<String> = Vec::new();
    let mut requests = 0u64;
    let mut unexpected = Vec::new();
    let mut round = 0u64;
    let expect = |what: &str, got: u16, ok: &[u16], unexpected: &mut Vec<String>| {
        if !ok.contains(&got) {
            unexpected.push(format!("{what}: {got}"));
        }
    };
    while t0.elapsed() < Duration::from_secs(seconds) {
        round += 1;
        // Churn: five simulations come, the five oldest go.
        for _ in 0..5 {
            let (s, v) = http.json("POST", "/v1/sims", Some(&scenario));
            expect("create", s, &[201, 429], &mut unexpected);
            if let Some(id) = v["id"].as_str() {
                churn.push(id.to_owned());
            }
            requests += 1;
        }
        while churn.len() > 20 {
            let id = churn.remove(0);
            let (s, _) = http.json("DELETE", &format!("/v1/sims/{id}"), None);
            expect("delete", s, &[204], &mut unexpected);
            requests += 1;
        }
        // Bad requests, every round.
        let absurd = scenario.replacen("\"duration\"", "\"real_time_factor\": 1e-300, \"duration\"", 1);
        for (what, method, path, body, headers, ok) in [
            ("absurd rate", "POST", "/v1/sims".to_owned(), absurd.as_str(), vec![], vec![422u16]),
            ("bad json", "POST", "/v1/sims".to_owned(), "{ nope", vec![], vec![400]),
            (
                "text/plain",
                "POST",
                "/v1/sims".to_owned(),
                scenario.as_str(),
                vec![("content-type", "text/plain")],
                vec![415],
            ),
            (
                "foreign origin",
                "POST",
                "/v1/sims".to_owned(),
                scenario.as_str(),
                vec![("origin", "http://evil.example")],
                vec![403],
            ),
            ("unknown id", "POST", "/v1/sims/soak-0/pause".to_owned(), "", vec![], vec![404]),
            (
                "step running",
                "POST",
                format!("/v1/sims/{}/step?steps=1000000", base.first().unwrap()),
                "",
                vec![],
                vec![409],
            ),
            ("rebinding", "GET", "/v1/sims".to_owned(), "", vec![("host", "evil.example")], vec![403]),
        ] {
            let (s, _) = http.send(method, &path, Some(body), &headers);
            expect(what, s, &ok, &mut unexpected);
            requests += 1;
        }
        // Every 10 rounds: a recording of a churn simulation, downloaded and replayed; a
        // huge step request on a paused one, cancelled by deleting it.
        if round % 10 == 0 {
            if let Some(id) = churn.last().cloned() {
                let (s, v) = http.json("POST", &format!("/v1/sims/{id}/recording/start"), None);
                expect("record", s, &[201], &mut unexpected);
                std::thread::sleep(Duration::from_millis(300));
                let (s, _) = http.json("POST", &format!("/v1/sims/{id}/recording/stop"), None);
                expect("stop", s, &[200, 202], &mut unexpected);
                if let Some(name) = v["recording"].as_str() {
                    let (s, _) = http.send("GET", &format!("/v1/recordings/{name}"), None, &[]);
                    expect("download", s, &[200], &mut unexpected);
                    let (s, r) =
                        http.json("POST", "/v1/replays", Some(&format!("{{\"recording\": \"{name}\", \"rate\": 4}}")));
                    expect("replay", s, &[201], &mut unexpected);
                    if let Some(rid) = r["id"].as_str() {
                        let (s, _) = http.json("DELETE", &format!("/v1/replays/{rid}"), None);
                        expect("replay delete", s, &[204], &mut unexpected);
                    }
                    let _ = std::fs::remove_file(record_dir.join(name));
                }
                http.json("POST", &format!("/v1/sims/{id}/pause"), None);
                let (s, _) = http.json("POST", &format!("/v1/sims/{id}/step?steps=1000000"), None);
                expect("huge step", s, &[200, 202], &mut unexpected);
                requests += 8;
            }
        }
        if t0.elapsed() >= next_report {
            next_report += Duration::from_secs(30);
            let (steps, l) = late(&http, &base);
            let (rss, fds) = proc_figures(pid);
            let (ds, dl) = (steps - steps0, l - late0);
            println!(
                "{:>6.0} {:>12} {:>10} {:>9.4} {:>5} {:>8.1} {:>8}",
                t0.elapsed().as_secs_f64(),
                ds,
                dl,
                100.0 * dl as f64 / ds.max(1) as f64,
                fds,
                rss as f64 / 1024.0,
                requests
            );
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let (steps, l) = late(&http, &base);
    let (rss, fds) = proc_figures(pid);
    println!(
        "soak: {:.0} s; base steps {}, late {} ({:.4} %); RSS {:.1} -> {:.1} MB; fds {fds0} -> {fds}; {requests} requests, {} unexpected answers {:?}",
        t0.elapsed().as_secs_f64(),
        steps - steps0,
        l - late0,
        100.0 * (l - late0) as f64 / (steps - steps0).max(1) as f64,
        rss0 as f64 / 1024.0,
        rss as f64 / 1024.0,
        unexpected.len(),
        unexpected.iter().take(10).collect::<Vec<_>>()
    );
    let _ = Command::new("kill").args(["-TERM", &pid.to_string()]).status();
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(20) {
        if let Ok(Some(st)) = child.0.try_wait() {
            println!("soak: usmd exited {st} {:.2} s after SIGTERM", t.elapsed().as_secs_f64());
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    drop(child);
    let _ = std::fs::remove_dir_all(&record_dir);
}
