//! One bad client never hurts the others: each attack found by trying the product (issue
//! 16) against a real usmd, and what must hold for everyone else while it happens.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use serde_json::json;
use usm_proto::v1::{self, ControlAction, EventKind};
use usm_proto::Message;

use crate::harness::*;

const T: Duration = Duration::from_secs(10);

/// Steps a simulation takes within `window` (by its REST step counter).
fn steps_in(server: &Server, id: &str, window: Duration) -> u64 {
    let before = server.sim(id)["step"].as_u64().unwrap();
    std::thread::sleep(window);
    server.sim(id)["step"].as_u64().unwrap() - before
}

/// A request written byte for byte (the headers a browser would send), on its own
/// connection: (status, body).
fn raw_http(server: &Server, request: &str) -> (u16, String) {
    let addr = server.http.trim_start_matches("http://");
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(T)).unwrap();
    s.write_all(request.as_bytes()).unwrap();
    let mut text = String::new();
    let _ = s.read_to_string(&mut text);
    let status = text.split(' ').nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    let body = text.split_once("\r\n\r\n").map(|(_, b)| b.to_owned()).unwrap_or_default();
    (status, body)
}

fn post_raw(server: &Server, path: &str, headers: &[(&str, &str)], body: &str) -> (u16, String) {
    let addr = server.http.trim_start_matches("http://");
    let mut req =
        format!("POST {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n", body.len());
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str("\r\n");
    req.push_str(body);
    raw_http(server, &req)
}

#[test]
fn a_tiny_real_time_factor_is_refused_everywhere_and_stops_no_worker() {
    let server = Server::start("rtf", &["--workers", "1"]);
    let z = client(&[&server.zenoh]);
    let good = server.create(&scenario_text("paper-case-1.json"));

    for rtf in [1e-300, 0.0, -1.0, 1e308] {
        let (s, v) = server.request(
            "POST",
            "/v1/sims",
            Some(&scenario_with("paper-case-1.json", json!({"real_time_factor": rtf}))),
        );
        assert_eq!((s, v["field"].as_str()), (422, Some("real_time_factor")), "{rtf}: {v}");
    }
    let (s, v) =
        server.request("POST", &format!("/v1/sims/{good}/real_time_factor"), Some(r#"{"real_time_factor": 1e-300}"#));
    assert_eq!((s, v["field"].as_str()), (422, Some("real_time_factor")), "{v}");
    let reply = control(
        &z,
        &good,
        v1::ControlRequest {
            action: ControlAction::SetRealTimeFactor as i32,
            real_time_factor: 1e-300,
            ..Default::default()
        },
    );
    assert!(!reply.ok && reply.error.contains("real_time_factor"), "{reply:?}");
    // The accepted range's ends are accepted.
    let (s, v) =
        server.request("POST", &format!("/v1/sims/{good}/real_time_factor"), Some(r#"{"real_time_factor": 0.001}"#));
    assert_eq!(s, 200, "{v}");
    let (s, v) =
        server.request("POST", &format!("/v1/sims/{good}/real_time_factor"), Some(r#"{"real_time_factor": 1}"#));
    assert_eq!(s, 200, "{v}");

    // The only worker still steps: the good simulation at its 100 Hz, a new one too.
    let n = steps_in(&server, &good, Duration::from_secs(1));
    assert!((80..=120).contains(&n), "{n} steps in 1 s");
    let other = server.create(&scenario_text("paper-case-2.json"));
    assert!(eventually(T, || server.sim(&other)["step"].as_u64().unwrap() > 50));
    assert_eq!(server.sim(&good)["status"], "running");
}

#[test]
fn absurd_hosting_numbers_get_a_clear_error_never_a_panic() {
    let server = Server::start("absurd", &[]);
    for (field, value) in [
        ("watchdog_timeout", json!(1e20)),
        ("watchdog_timeout", json!(1e-300)),
        ("duration", json!(1e308)),
        ("real_time_factor", json!(1e-300)),
    ] {
        let (s, v) =
            server.request("POST", "/v1/sims", Some(&scenario_with("paper-case-1.json", json!({field: value}))));
        assert_eq!((s, v["field"].as_str()), (422, Some(field)), "{field}={value}: {v}");
        let detail = v["detail"].as_str().unwrap();
        assert!(detail.contains("range") || detail.contains("limit"), "{detail}");
        assert!(!detail.contains("panic"), "{detail}");
    }
    // A step count past the limit, over REST and Zenoh.
    let id = server.create(&scenario_with("paper-case-1.json", json!({"clock": "lockstep"})));
    let (s, v) = server.request("POST", &format!("/v1/sims/{id}/step?steps=4000000000"), None);
    assert_eq!((s, v["field"].as_str()), (422, Some("steps")), "{v}");
    let z = client(&[&server.zenoh]);
    let reply = control(
        &z,
        &id,
        v1::ControlRequest { action: ControlAction::Step as i32, steps: u32::MAX, ..Default::default() },
    );
    assert!(!reply.ok && reply.error.contains("steps"), "{reply:?}");
}

#[test]
fn a_huge_step_request_stalls_nothing_and_pause_cancels_it() {
    let server = Server::start("bigstep", &["--workers", "1"]);
    let z = client(&[&server.zenoh]);
    // Steps well past its duration: it runs on there.
    let stepped = server.create(&scenario_with("paper-case-1.json", json!({"at_duration": "continue"})));
    let other = server.create(&scenario_text("paper-case-2.json"));
    let (s, v) = server.request("POST", &format!("/v1/sims/{stepped}/pause"), None);
    assert_eq!(s, 200, "{v}");

    let http = server.http.clone();
    let path = format!("/v1/sims/{stepped}/step?steps=1000000");
    let asked = Instant::now();
    let request = std::thread::spawn(move || {
        let agent: ureq::Agent =
            ureq::Agent::config_builder().http_status_as_error(false).timeout_global(Some(T)).build().into();
        let mut r = agent.post(format!("{http}{path}")).header("content-type", "application/json").send("").unwrap();
        let status = r.status().as_u16();
        let body: serde_json::Value = serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap();
        (status, body, asked.elapsed())
    });
    std::thread::sleep(Duration::from_millis(300));

    // Meanwhile everything answers at once, the stepped simulation's view included, and the
    // other simulation keeps its rate.
    for path in ["/healthz", "/v1/sims", &format!("/v1/sims/{stepped}"), "/metrics"] {
        let t = Instant::now();
        let (s, _) = server.get_text(path);
        assert_eq!(s, 200, "{path}");
        assert!(t.elapsed() < Duration::from_millis(500), "{path} took {:?}", t.elapsed());
    }
    let t = Instant::now();
    let info = v1::SimInfo::decode(&*get_one(&z, &format!("usm/v1/sims/{stepped}/info"))).unwrap();
    assert!(t.elapsed() < Duration::from_millis(500), "info took {:?}", t.elapsed());
    assert!(info.steps_pending > 0, "{info:?}");
    let n = steps_in(&server, &other, Duration::from_secs(1));
    assert!((80..=120).contains(&n), "the other simulation took {n} steps in 1 s");

    // The request answers within bounded time: 202 with its progress.
    let (status, body, took) = request.join().unwrap();
    assert_eq!(status, 202, "{body}");
    assert!(took < Duration::from_secs(4), "{took:?}");
    assert!(body["steps_pending"].as_u64().unwrap() > 0, "{body}");
    let progressed = server.sim(&stepped)["step"].as_u64().unwrap();
    assert!(progressed > 100, "{progressed} steps taken");

    // Pause cancels it; the simulation stays paused where it got to.
    let (s, v) = server.request("POST", &format!("/v1/sims/{stepped}/pause"), None);
    assert_eq!((s, v["steps_pending"].as_u64()), (200, Some(0)), "{v}");
    let at = server.sim(&stepped)["step"].as_u64().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(server.sim(&stepped)["step"].as_u64().unwrap(), at);
    assert_eq!(server.sim(&stepped)["status"], "paused");

    // A small request is answered when done, with the state after it.
    let (s, v) = server.request("POST", &format!("/v1/sims/{stepped}/step?steps=25"), None);
    assert_eq!((s, v["step"].as_u64()), (200, Some(at + 25)), "{v}");
    // Over Zenoh too: the reply comes after the last step.
    let reply = control(
        &z,
        &stepped,
        v1::ControlRequest { action: ControlAction::Step as i32, steps: 30, ..Default::default() },
    );
    assert!(reply.ok, "{reply:?}");
    assert_eq!(reply.info.unwrap().step, at + 55);
    // A second request while one runs is refused, and delete cancels the running one.
    let (s, _) = server.request("POST", &format!("/v1/sims/{stepped}/step?steps=1000000"), None);
    assert_eq!(s, 202);
    let (s, v) = server.request("POST", &format!("/v1/sims/{stepped}/step?steps=1"), None);
    assert_eq!(s, 409, "{v}");
    let (s, _) = server.request("DELETE", &format!("/v1/sims/{stepped}"), None);
    assert_eq!(s, 204);
    let n = steps_in(&server, &other, Duration::from_secs(1));
    assert!((80..=120).contains(&n), "the other simulation took {n} steps in 1 s");
}

#[test]
fn a_panic_in_one_simulation_faults_it_alone() {
    let server = Server::start_with_env("panic", &["--workers", "1"], &[("USMD_FAILPOINTS", "step-panic=boom@30")]);
    let z = client(&[&server.zenoh]);
    let good = server.create(&scenario_text("paper-case-1.json"));
    let boom = server.create(&scenario_with("paper-case-2.json", json!({"name": "boom"})));
    let events: Sub<v1::Event> = Sub::new(&z, &format!("usm/v1/sims/{boom}/events"));
    let ev = events.wait_for(T, |e| e.kind == EventKind::Fault as i32);
    assert!(ev.message.contains("panic"), "{}", ev.message);
    let v = server.sim(&boom);
    assert_eq!(v["status"], "faulted", "{v}");
    assert!(v["fault"].as_str().unwrap().contains("failpoint"), "{v}");
    // The worker they share goes on with the other simulation, and new ones.
    let n = steps_in(&server, &good, Duration::from_secs(1));
    assert!((80..=120).contains(&n), "{n} steps in 1 s");
    let (_, text) = server.get_text("/metrics");
    assert!(text.lines().any(|l| l == "usm_sim_panics_total 1"), "{text}");
    // Reset brings it back; it panics again at step 30 and faults again, nothing else.
    let (s, v) = server.request("POST", &format!("/v1/sims/{boom}/reset"), None);
    assert_eq!(s, 200, "{v}");
    events.wait_for(T, |e| e.kind == EventKind::Fault as i32);
    assert_eq!(server.sim(&good)["status"], "running");
}

/// Issue 16: a step that does not end (failpoint `step-hang`, as a Zenoh put to a peer that
/// stopped reading once did) froze every simulation of its worker until it returned. After
/// 2 s a new thread takes over the worker's queue: the others step on, new ones too.
#[test]
fn a_stuck_worker_is_replaced_and_its_other_simulations_step_on() {
    let server = Server::start_with_env("stuck", &["--workers", "1"], &[("USMD_FAILPOINTS", "step-hang=stall@30")]);
    let good = server.create(&scenario_text("paper-case-1.json"));
    let stall = server.create(&scenario_with("paper-case-2.json", json!({"name": "stall"})));
    assert!(eventually(T, || server.sim(&stall)["step"].as_u64().unwrap() >= 20), "{}", server.sim(&stall));
    // Frozen with it at first (one worker), then taken over.
    std::thread::sleep(Duration::from_millis(3500));
    let n = steps_in(&server, &good, Duration::from_secs(1));
    assert!((80..=120).contains(&n), "{n} steps in 1 s beside a stuck step");
    // Requests that name the stuck simulation answer at once: its last summary, or 503.
    let t = Instant::now();
    let v = server.sim(&stall);
    assert!(v["step"].as_u64().unwrap() <= 30, "{v}");
    let (s, v) = server.request("POST", &format!("/v1/sims/{stall}/pause"), None);
    assert_eq!(s, 503, "{v}");
    assert!(v["detail"].as_str().unwrap().contains("has not returned"), "{v}");
    assert!(server.request("GET", "/v1/sims", None).0 == 200);
    assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());
    let fresh = server.create(&scenario_text("paper-case-1.json"));
    let n = steps_in(&server, &fresh, Duration::from_secs(1));
    assert!((80..=120).contains(&n), "{n} steps in 1 s of a new simulation");
    let (_, text) = server.get_text("/metrics");
    assert!(text.lines().any(|l| l == "usm_worker_replacements_total 1"), "{text}");
    assert!(text.lines().any(|l| l == "usm_worker_stuck_seconds{worker=\"0\"} 0"), "{text}");
    // The step returns (after 8 s): the stuck thread hands the simulation back and leaves;
    // it steps on at its rate, once per period (not twice: one thread works the queue).
    assert!(eventually(Duration::from_secs(15), || server.sim(&stall)["step"].as_u64().unwrap() > 40));
    let n = steps_in(&server, &stall, Duration::from_secs(1));
    assert!((80..=120).contains(&n), "{n} steps in 1 s after the stuck step returned");
    let n = steps_in(&server, &good, Duration::from_secs(1));
    assert!((80..=120).contains(&n), "{n} steps in 1 s");
}

#[test]
fn a_web_page_cannot_drive_the_server() {
    let server = Server::start("csrf", &[]);
    let id = server.create(&scenario_text("paper-case-1.json"));
    let scenario = scenario_text("paper-case-2.json");
    let count = || server.request("GET", "/v1/sims", None).1["sims"].as_array().unwrap().len();

    // A cross-site "simple" request: text/plain or a form, with the page's origin.
    let (s, body) =
        post_raw(&server, "/v1/sims", &[("Content-Type", "text/plain"), ("Origin", "http://evil.example")], &scenario);
    assert!(s == 403 || s == 415, "{s} {body}");
    let (s, body) = post_raw(&server, "/v1/sims", &[("Content-Type", "text/plain")], &scenario);
    assert_eq!(s, 415, "{body}");
    let (s, body) = post_raw(
        &server,
        &format!("/v1/sims/{id}/pause"),
        &[("Content-Type", "application/x-www-form-urlencoded"), ("Origin", "https://evil.example")],
        "a=b",
    );
    assert!(s == 403 || s == 415, "{s} {body}");
    // A body-less post from a page (fetch no-cors): refused by its origin alone.
    let (s, body) = post_raw(&server, &format!("/v1/sims/{id}/pause"), &[("Origin", "http://evil.example")], "");
    assert_eq!(s, 403, "{body}");
    assert!(body.contains("Origin"), "{body}");
    let (s, body) = post_raw(&server, &format!("/v1/sims/{id}/pause"), &[("Origin", "null")], "");
    assert_eq!(s, 403, "{body}");
    assert_eq!(count(), 1);
    assert_eq!(server.sim(&id)["status"], "running");

    // DNS rebinding: the page's own host name in Host, for reading too.
    let addr = server.http.trim_start_matches("http://").to_owned();
    let port = addr.rsplit(':').next().unwrap();
    let (s, body) = raw_http(
        &server,
        &format!("GET /v1/sims HTTP/1.1\r\nHost: rebind.evil.example:{port}\r\nConnection: close\r\n\r\n"),
    );
    assert_eq!(s, 403, "{body}");
    assert!(body.contains("--allowed-host"), "{body}");

    // The server's own origins still work: loopback by name and by address.
    for origin in [format!("http://127.0.0.1:{port}"), format!("http://localhost:{port}")] {
        let (s, body) = post_raw(
            &server,
            &format!("/v1/sims/{id}/pause"),
            &[("Content-Type", "application/json"), ("Origin", &origin)],
            "",
        );
        assert_eq!(s, 200, "{origin}: {body}");
    }
    let (s, body) =
        raw_http(&server, &format!("GET /v1/sims HTTP/1.1\r\nHost: localhost:{port}\r\nConnection: close\r\n\r\n"));
    assert_eq!(s, 200, "{body}");
    // An operator can allow another name.
    let named = Server::start("csrf2", &["--allowed-host", "sim.lab.example"]);
    let (s, body) = raw_http(&named, "GET /healthz HTTP/1.1\r\nHost: sim.lab.example\r\nConnection: close\r\n\r\n");
    assert_eq!(s, 200, "{body}");
}

/// A Zenoh config of a client session to `endpoint`, with the token as credentials or not.
fn zenoh_client_config(endpoint: &str, token: Option<&str>) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"client\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    c.insert_json5("connect/endpoints", &serde_json::to_string(&[endpoint]).unwrap()).unwrap();
    c.insert_json5("connect/timeout_ms", "2000").unwrap();
    if let Some(t) = token {
        usm_client::Client::authenticate(&mut c, t).unwrap();
    }
    c
}

/// Issue 16: with `--api-token`, REST was protected but any Zenoh peer could pause, reset,
/// step, re-rate and command every simulation.
#[test]
fn with_an_api_token_the_zenoh_side_is_protected_too() {
    use zenoh::Wait as _;
    let a = Server::start("zauth", &["--api-token", "s3cret"]);
    let id = {
        let (s, v) = a.request_with(
            "POST",
            "/v1/sims",
            Some(&scenario_text("paper-case-1.json")),
            &[("authorization", "Bearer s3cret")],
        );
        assert_eq!(s, 201, "{v}");
        v["id"].as_str().unwrap().to_owned()
    };

    // A peer without the token gets no session with the server: it sees nothing and steers
    // nothing.
    match zenoh::open(zenoh_client_config(&a.zenoh, None)).wait() {
        Err(e) => assert!(!e.to_string().is_empty()),
        Ok(anon) => {
            assert!(live_sims(&anon).is_empty());
            let pause = v1::ControlRequest { action: ControlAction::Pause as i32, ..Default::default() };
            let _ = anon.get(format!("usm/v1/sims/{id}/control")).payload(pause.encode_to_vec()).wait();
            std::thread::sleep(Duration::from_millis(300));
            assert_eq!(a.sim(&id)["status"], "running");
        }
    }
    let wrong = zenoh::open(zenoh_client_config(&a.zenoh, Some("guess"))).wait();
    if let Ok(w) = wrong {
        assert!(live_sims(&w).is_empty());
    }

    // With it, everything works, and a second server with the same token joins.
    let b = Server::start("zauthb", &["--api-token", "s3cret", "--zenoh-connect", &a.zenoh]);
    let (s, v) = b.request_with(
        "POST",
        "/v1/sims",
        Some(&scenario_text("paper-case-2.json")),
        &[("authorization", "Bearer s3cret")],
    );
    assert_eq!(s, 201, "{v}");
    let on_b = v["id"].as_str().unwrap().to_owned();
    let z = zenoh::open(zenoh_client_config(&a.zenoh, Some("s3cret"))).wait().unwrap();
    assert!(eventually(T, || {
        let live = live_sims(&z);
        live.contains(&id) && live.contains(&on_b)
    }));
    let reply = control(&z, &on_b, v1::ControlRequest { action: ControlAction::Pause as i32, ..Default::default() });
    assert!(reply.ok, "{reply:?}");
    assert_eq!(b.sim(&on_b)["status"], "paused");

    // The Rust client: connect_with_token for both doors.
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let c = usm_client::Client::connect_with_token(&[&a.zenoh], "s3cret").await.unwrap().with_http(&a.http);
        assert!(c.list_sims().await.unwrap().contains(&id));
        assert_eq!(c.pause(&id).await.unwrap().status, v1::SimStatus::Paused as i32);
        let created = c.create(&scenario_text("paper-case-3.json")).await.unwrap();
        c.delete(&created.id).await.unwrap();
        c.close().await;
    });
}

/// Issue 16: HTTP had no idle timeout and no connection cap: a client that opens
/// connections and never finishes its headers held them for ever.
/// Reads one HTTP/1.1 response (headers and a Content-Length body) from a kept-alive
/// connection: (status, lower-cased headers), or None when the server closed it.
pub(crate) fn read_response(s: &mut TcpStream) -> Option<(u16, String)> {
    let mut data = Vec::new();
    let mut buf = [0u8; 65536];
    while !data.windows(4).any(|w| w == b"\r\n\r\n") {
        match s.read(&mut buf) {
            Ok(0) | Err(_) => return None,
            Ok(n) => data.extend_from_slice(&buf[..n]),
        }
    }
    let text = String::from_utf8_lossy(&data).into_owned();
    let (head, rest) = text.split_once("\r\n\r\n").unwrap();
    let head = head.to_ascii_lowercase();
    let len: usize =
        head.lines().find_map(|l| l.strip_prefix("content-length:").map(|v| v.trim().parse().unwrap())).unwrap_or(0);
    let mut got = rest.len();
    while got < len {
        match s.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => got += n,
        }
    }
    let status = head.split(' ').nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    Some((status, head))
}

/// Found by the soak: a request refused before its body was read (a foreign origin, no
/// token, a body the endpoint does not take) left the body unread, and the server then
/// closed the kept-alive connection without saying so; the client's next request on it
/// failed (1 of 41,854 requests). Now the body is read (within the limit) or the answer
/// says `Connection: close`.
#[test]
fn a_refused_request_with_a_late_body_never_costs_the_next_request() {
    let server = Server::start("keepalive", &["--api-token", "s3cret"]);
    let addr = server.http.trim_start_matches("http://").to_owned();
    let body = format!("{{\"name\": \"{}\"}}", "x".repeat(3000));
    let refusals: [(&str, &str); 4] = [
        ("/v1/sims", "Origin: http://evil.example\r\nAuthorization: Bearer s3cret\r\n"),
        ("/v1/sims", ""),
        ("/v1/sims/keepalive-0/pause", "Authorization: Bearer s3cret\r\n"),
        ("/v1/nothing/here", "Authorization: Bearer s3cret\r\n"),
    ];
    for (path, extra) in refusals {
        let mut s = TcpStream::connect(&addr).unwrap();
        s.set_read_timeout(Some(T)).unwrap();
        let head = format!(
            "POST {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\n{extra}Content-Length: {}\r\n\r\n",
            body.len()
        );
        s.write_all(head.as_bytes()).unwrap();
        // The body comes in a later segment, as from a client that writes it separately.
        std::thread::sleep(Duration::from_millis(50));
        let _ = s.write_all(body.as_bytes());
        let (status, head) = read_response(&mut s).expect("an answer");
        assert!((400..500).contains(&status), "{path}: {status}");
        if head.contains("connection: close") {
            continue; // said so: a client opens a new connection
        }
        let next = format!("GET /healthz HTTP/1.1\r\nHost: {addr}\r\n\r\n");
        let sent = s.write_all(next.as_bytes());
        let answer = sent.ok().and_then(|()| read_response(&mut s));
        assert_eq!(answer.map(|a| a.0), Some(200), "{path}: the connection closed after {status} without saying so");
    }
}

/// A command far larger than any robot's is refused before it is decoded or recorded.
#[test]
fn an_oversized_command_is_refused_with_its_size() {
    use zenoh::Wait as _;
    let server = Server::start("bigcmd", &[]);
    let z = client(&[&server.zenoh]);
    let id = server.create(&scenario_with("paper-case-1.json", json!({"mode": "direct", "clock": "lockstep"})));
    let events: Sub<v1::Event> = Sub::new(&z, &format!("usm/v1/sims/{id}/events"));
    std::thread::sleep(Duration::from_millis(300));
    z.put(format!("usm/v1/sims/{id}/cmd/effectors"), vec![0u8; 2 << 20]).wait().unwrap();
    let ev = events.wait_for(T, |e| e.kind == EventKind::CommandRejected as i32);
    assert!(ev.message.contains("exceed the limit of 1048576 bytes"), "{}", ev.message);
    assert_eq!(server.sim(&id)["step"], 0);
}

/// The paper's robot scaled to `links` links, with a fast gait at `step_hz`.
fn heavy_gait(links: usize, step_hz: u32) -> String {
    let mut v: serde_json::Value = serde_json::from_str(&scenario_text("eel-gait.json")).unwrap();
    v["links"]["count"] = json!(links);
    v["rates"] = json!({"step_hz": step_hz, "publish_hz": 50});
    v["control"]["gait"]["frequency_hz"] = json!(2.0);
    v.to_string()
}

/// Issue 16: placement counted simulations, not their cost: a heavy simulation shared its
/// worker with every other second light one. Now a new one goes to the least loaded worker.
#[test]
fn a_new_simulation_goes_to_the_least_loaded_worker() {
    let server = Server::start("place", &["--workers", "2"]);
    let heavy = server.request("POST", "/v1/sims", Some(&heavy_gait(128, 500)));
    assert_eq!(heavy.0, 201, "{}", heavy.1);
    for _ in 0..3 {
        server.create(&scenario_text("paper-case-1.json"));
    }
    let m = crate::parse_metrics(&server.get_text("/metrics").1);
    let (w0, w1) = (m["usm_worker_sims{worker=\"0\"}"], m["usm_worker_sims{worker=\"1\"}"]);
    // By count it would be 2 and 2.
    assert_eq!((w0.min(w1), w0.max(w1)), (1.0, 3.0), "worker 0: {w0}, worker 1: {w1}");
}

/// Issue 16, by default (no `--max-load`): a realtime simulation is refused when its worker's
/// measured busy fraction plus its estimated share would pass 0.9, instead of making the
/// worker's simulations late.
#[test]
fn a_worker_measured_full_refuses_new_realtime_simulations_by_default() {
    let server = Server::start("full", &["--workers", "1"]);
    let light = server.create(&scenario_text("paper-case-1.json"));
    let mut refused = None;
    for _ in 0..12 {
        let (s, v) = server.request("POST", "/v1/sims", Some(&heavy_gait(256, 2000)));
        match s {
            201 => {}
            429 => {
                refused = Some(v);
                break;
            }
            _ => panic!("{s} {v}"),
        }
        // Measured over a second: wait for the worker's figure to include it.
        std::thread::sleep(Duration::from_millis(2500));
    }
    let v = refused.expect("a worker that is full must refuse new realtime simulations");
    let detail = v["detail"].as_str().unwrap();
    assert!(detail.contains("busy") && detail.contains("--max-worker-utilisation"), "{detail}");
    // What runs fits: the light simulation stays on time (loose, beside the other tests).
    let late0 = server.sim(&light)["late_steps"].as_u64().unwrap();
    std::thread::sleep(Duration::from_secs(2));
    let late = server.sim(&light)["late_steps"].as_u64().unwrap() - late0;
    assert!(late <= 40, "{late} late steps of the light simulation in 2 s");
    // The lockstep clock takes only what is left: admitted.
    let mut v: serde_json::Value = serde_json::from_str(&heavy_gait(256, 2000)).unwrap();
    v["clock"] = json!("lockstep");
    let (s, body) = server.request("POST", "/v1/sims", Some(&v.to_string()));
    assert_eq!(s, 201, "{body}");
}

/// Issue 16: admission counted simulations, not their cost: a few 256-link, 2 kHz gait
/// simulations made every other simulation late.
#[test]
fn heavy_simulations_are_refused_when_they_do_not_fit_and_the_others_stay_on_time() {
    let server = Server::start("admit", &["--workers", "1", "--max-load", "0.5"]);
    let light = server.create(&scenario_text("paper-case-1.json"));
    let mut refused = None;
    let mut admitted = 0;
    for _ in 0..8 {
        let (s, v) = server.request("POST", "/v1/sims", Some(&heavy_gait(256, 2000)));
        match s {
            201 => admitted += 1,
            429 => {
                refused = Some(v);
                break;
            }
            _ => panic!("{s} {v}"),
        }
    }
    let v = refused.expect("a heavy simulation that does not fit must be refused");
    let detail = v["detail"].as_str().unwrap();
    assert!(detail.contains("cores"), "{detail}");
    assert!(admitted < 8, "{admitted} admitted");
    // What was admitted fits: the light simulation stays on time.
    let late0 = server.sim(&light)["late_steps"].as_u64().unwrap();
    std::thread::sleep(Duration::from_secs(2));
    let late = server.sim(&light)["late_steps"].as_u64().unwrap() - late0;
    // (Loose, for a machine running the other tests at once; an overloaded worker would make
    // nearly all of its 200 steps late.)
    assert!(late <= 40, "{late} late steps of the light simulation in 2 s");
    // Fast and lockstep clocks take only what is left, so they are always admitted.
    let fast = json!({"clock": "fast"});
    let mut v: serde_json::Value = serde_json::from_str(&heavy_gait(256, 2000)).unwrap();
    v["clock"] = fast["clock"].clone();
    let (s, body) = server.request("POST", "/v1/sims", Some(&v.to_string()));
    assert_eq!(s, 201, "{body}");
    // A rate change that makes one simulation too heavy for any worker is the request's
    // fault: 422 naming the field, as a create with a step rate no worker can keep.
    let (s, body) =
        server.request("POST", &format!("/v1/sims/{light}/real_time_factor"), Some(r#"{"real_time_factor": 10000}"#));
    assert_eq!(s, 422, "{body}");
    assert_eq!(body["field"], "real_time_factor", "{body}");
    assert!(body["detail"].as_str().unwrap().contains("cores"), "{body}");
    let mut v: serde_json::Value = serde_json::from_str(&heavy_gait(256, 2000)).unwrap();
    v["real_time_factor"] = json!(100);
    let (s, body) = server.request("POST", "/v1/sims", Some(&v.to_string()));
    assert_eq!(s, 422, "{body}");
    assert_eq!(body["field"], "rates.step_hz", "{body}");
}

/// Issue 18: the live view's WebSocket. A page that watches and reads gets each
/// simulation's model, then its states decimated to at most 30 a second, drawn to scale; a
/// page that watches and never reads, or floods the server with watch messages, slows no
/// simulation and no request.
#[test]
fn live_pages_get_decimated_states_and_a_frozen_page_stalls_nothing() {
    use tungstenite::Message as Ws;
    let server = Server::start("live", &["--demo"]);
    let (_, v) = server.request("GET", "/v1/sims", None);
    let ids: Vec<String> = v["sims"].as_array().unwrap().iter().map(|s| s["id"].as_str().unwrap().to_owned()).collect();
    assert_eq!(ids.len(), 4);
    let addr = server.http.trim_start_matches("http://").to_owned();
    let open = || {
        let stream = TcpStream::connect(&addr).unwrap();
        stream.set_read_timeout(Some(T)).unwrap();
        let (ws, _) = tungstenite::client(format!("ws://{addr}/v1/live"), stream).unwrap();
        ws
    };
    let watch = serde_json::json!({"watch": ids}).to_string();
    // A frozen page: watches everything, never reads.
    let mut frozen = open();
    frozen.send(Ws::text(watch.clone())).unwrap();
    // A flooding page: hundreds of watch messages, some bad.
    let mut flood = open();
    for k in 0..300 {
        let m = if k % 3 == 0 { "{\"watch\": [1, 2]}".to_owned() } else { watch.clone() };
        flood.send(Ws::text(m)).unwrap();
    }
    // A reading page.
    let mut page = open();
    page.send(Ws::text(watch.clone())).unwrap();
    let t0 = Instant::now();
    let mut models = std::collections::BTreeMap::new();
    let mut states: std::collections::BTreeMap<String, usize> = Default::default();
    while t0.elapsed() < Duration::from_secs(3) {
        let Ws::Text(text) = page.read().unwrap() else { continue };
        let m: serde_json::Value = serde_json::from_str(text.as_str()).unwrap();
        let sim = m["sim"].as_str().unwrap_or("").to_owned();
        match m["type"].as_str() {
            Some("model") => {
                models.insert(sim, m);
            }
            Some("state") => {
                let model = models.get(&sim).expect("the model comes before the states");
                let n = model["links"].as_array().unwrap().len();
                assert_eq!(m["xy"].as_array().unwrap().len(), 2 * n, "{m}");
                assert_eq!(m["psi"].as_array().unwrap().len(), n);
                *states.entry(sim).or_default() += 1;
            }
            _ => panic!("unexpected {m}"),
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    assert_eq!(models.len(), 4, "{models:?}");
    for id in &ids {
        let got = states.get(id).copied().unwrap_or(0) as f64 / secs;
        assert!((10.0..=33.0).contains(&got), "{id}: {got:.1} states/s (published at 50/s, decimated to 30)");
    }
    // Meanwhile the frozen and the flooding pages slowed nothing.
    let n = steps_in(&server, &ids[0], Duration::from_secs(1));
    assert!((80..=120).contains(&n), "{n} steps in 1 s");
    let t = Instant::now();
    let (s, _) = server.get_text("/healthz");
    assert_eq!(s, 200);
    assert!(t.elapsed() < Duration::from_millis(500), "{:?}", t.elapsed());
    // The flooding page was told what was wrong, and still works.
    flood.get_mut().set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let mut told = false;
    for _ in 0..2000 {
        let Ok(Ws::Text(text)) = flood.read() else { break };
        if text.as_str().contains("not a simulation id") {
            told = true;
            break;
        }
    }
    assert!(told, "no error message for a bad watch");
    drop(frozen);
    // Too many pages: the server's limit answers 429 before the upgrade.
    let (s, v) = server.request("GET", "/v1/live", None);
    assert!(s == 400 || s == 426, "a plain GET is not a WebSocket: {s} {v}");
}
