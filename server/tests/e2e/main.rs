#![allow(clippy::unwrap_used, clippy::expect_used)]
//! End-to-end: real `usmd serve` processes on loopback, driven over HTTP and Zenoh.

mod clients;
mod foxglove_flood;
mod harness;
mod hostile;
mod recording;
mod slow_clients;

use std::time::{Duration, Instant};

use harness::*;
use serde_json::json;
use usm_proto::v1::{self, ControlAction, EventKind, SimStatus};
use zenoh::Wait;

const T: Duration = Duration::from_secs(10);

fn ctl(action: ControlAction) -> v1::ControlRequest {
    v1::ControlRequest { action: action as i32, ..Default::default() }
}

#[test]
fn lifecycle_over_rest_and_zenoh() {
    let server = Server::start("life", &[]);
    let z = client(&[&server.zenoh]);
    let id = server.create(&scenario_text("paper-case-1.json"));
    let v = server.sim(&id);
    assert_eq!(v["keys"]["state"], format!("usm/v1/sims/{id}/state"));
    assert_eq!(v["mode"], "server");

    // Discovery through liveliness.
    assert!(eventually(T, || live_sims(&z).contains(&id)), "sim {id} not discovered");

    // State at publish_hz (50 Hz) with increasing steps.
    let states: Sub<v1::State> = Sub::new(&z, &format!("usm/v1/sims/{id}/state"));
    states.next(T);
    states.drain();
    let t0 = Instant::now();
    let mut got = Vec::new();
    while t0.elapsed() < Duration::from_secs(2) {
        if let Ok((_, s)) = states.rx.recv_timeout(Duration::from_millis(100)) {
            got.push(s);
        }
    }
    let rate = got.len() as f64 / 2.0;
    assert!((40.0..=60.0).contains(&rate), "state rate {rate} Hz");
    assert!(got.windows(2).all(|w| w[1].step > w[0].step), "steps must increase");
    assert!(got.windows(2).all(|w| w[1].step - w[0].step == 2), "100 Hz steps, 50 Hz publication");
    let last = got.last().unwrap();
    assert_eq!(last.sim_id, id);
    assert_eq!(last.psi.len(), 16);
    assert_eq!(last.joint_angles.len(), 15);
    assert_eq!(last.effector_forces.len(), 3);
    assert_eq!(last.joint_torques.len(), 15);
    assert_eq!(last.status, SimStatus::Running as i32);
    assert!(last.wrench_requested.is_some() && last.wrench_achieved.is_some());

    // Pause (REST): the step stops.
    let (s, v) = server.request("POST", &format!("/v1/sims/{id}/pause"), None);
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["status"], "paused");
    let paused_at = v["step"].as_u64().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(server.sim(&id)["step"].as_u64().unwrap(), paused_at);
    // Step 5 (REST).
    let (s, v) = server.request("POST", &format!("/v1/sims/{id}/step"), Some(r#"{"steps": 5}"#));
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["step"].as_u64().unwrap(), paused_at + 5);
    // Step through the Zenoh control queryable.
    let reply =
        control(&z, &id, v1::ControlRequest { action: ControlAction::Step as i32, steps: 3, ..Default::default() });
    assert!(reply.ok, "{}", reply.error);
    assert_eq!(reply.info.unwrap().step, paused_at + 8);
    // Resume (Zenoh): it runs again.
    let reply = control(&z, &id, ctl(ControlAction::Resume));
    assert!(reply.ok);
    assert!(eventually(T, || server.sim(&id)["step"].as_u64().unwrap() > paused_at + 20));
    // Info queryable.
    let replies = get_one(&z, &format!("usm/v1/sims/{id}/info"));
    let info: v1::SimInfo = usm_proto::decode("SimInfo", &replies).unwrap();
    assert_eq!(info.links, 16);
    assert!(info.scenario_json.contains("paper-case-1"));
    // Reset: back to step 0, published.
    let events: Sub<v1::Event> = Sub::new(&z, &format!("usm/v1/sims/{id}/events"));
    // A subscription takes a moment to reach the server.
    std::thread::sleep(Duration::from_millis(300));
    let (s, v) = server.request("POST", &format!("/v1/sims/{id}/reset"), None);
    assert_eq!(s, 200, "{v}");
    assert!(v["step"].as_u64().unwrap() < 10);
    events.wait_for(T, |e| e.kind == EventKind::Reset as i32);
    // Real-time factor.
    let (s, v) =
        server.request("POST", &format!("/v1/sims/{id}/real_time_factor"), Some(r#"{"real_time_factor": 2.0}"#));
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["real_time_factor"], 2.0);
    // Delete: gone from REST and from liveliness.
    let (s, _) = server.request("DELETE", &format!("/v1/sims/{id}"), None);
    assert_eq!(s, 204);
    let (s, v) = server.request("GET", &format!("/v1/sims/{id}"), None);
    assert_eq!(s, 404, "{v}");
    assert!(eventually(T, || !live_sims(&z).contains(&id)), "liveliness token still there");
    // Service endpoints.
    let (s, v) = server.request("GET", "/healthz", None);
    assert_eq!((s, v["status"].as_str()), (200, Some("ok")));
    let (s, v) = server.request("GET", "/v1/openapi.json", None);
    assert_eq!(s, 200);
    assert!(v["openapi"].as_str().unwrap().starts_with('3'));
    assert!(v["paths"]["/v1/sims"].is_object());
}

fn lockstep_direct_run(server: &Server, z: &zenoh::Session, steps: usize) -> Vec<v1::State> {
    let id = server.create(&scenario_with("paper-case-1.json", json!({"mode": "direct", "clock": "lockstep"})));
    let states: Sub<v1::State> = Sub::new(z, &format!("usm/v1/sims/{id}/state"));
    std::thread::sleep(Duration::from_millis(300));
    let mut out = Vec::new();
    for k in 0..steps {
        let f = if k < steps / 2 { vec![2.0, 0.3, -0.2] } else { vec![1.0, -0.3, 0.2] };
        put(z, &format!("usm/v1/sims/{id}/cmd/effectors"), &v1::EffectorCommand { forces: f });
        if k % 10 == 0 {
            let q = vec![0.01 * k as f64; 15];
            put(
                z,
                &format!("usm/v1/sims/{id}/cmd/joints"),
                &v1::JointCommand { kind: v1::JointCommandKind::Setpoints as i32, values: q },
            );
        }
        // Each command takes exactly one step: wait for its state before the next.
        let s = states.wait_for(T, |s| s.step as usize > out.len());
        out.push(s);
        if k % 10 == 0 {
            out.push(states.wait_for(T, |s| s.step as usize > out.len()));
        }
    }
    out
}

#[test]
fn direct_mode_commands_move_the_robot_and_lockstep_is_bit_identical() {
    let server = Server::start("lock", &[]);
    let z = client(&[&server.zenoh]);
    let a = lockstep_direct_run(&server, &z, 60);
    let b = lockstep_direct_run(&server, &z, 60);
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.step, y.step);
        let bits = |s: &v1::State| s.psi.iter().chain(&s.psi_dot).map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(x), bits(y), "step {}", x.step);
        assert_eq!(x.p_cm, y.p_cm);
    }
    // The tail thruster pushed the robot forward: v_x grew from 0.
    let last = a.last().unwrap();
    assert!(last.p_cm_dot.unwrap().x > 0.01, "{:?}", last.p_cm_dot);
    assert!(last.joint_angles.iter().all(|q| *q > 0.0), "joint setpoints were tracked: {:?}", last.joint_angles);
}

#[test]
fn server_mode_lockstep_matches_usmd_run_csv() {
    let server = Server::start("csv", &[]);
    let z = client(&[&server.zenoh]);
    let scenario = scenario_with("paper-case-1.json", json!({"clock": "lockstep"}));
    let id = server.create(&scenario);
    let states: Sub<v1::State> = Sub::new(&z, &format!("usm/v1/sims/{id}/state"));
    std::thread::sleep(Duration::from_millis(300));
    let steps = 150;
    let reply =
        control(&z, &id, v1::ControlRequest { action: ControlAction::Step as i32, steps, ..Default::default() });
    assert!(reply.ok, "{}", reply.error);
    let mut got = Vec::new();
    while got.len() < steps as usize {
        let s = states.next(T);
        if s.step >= 1 {
            got.push(s);
        }
    }
    // The batch runner on the same scenario (without the server-only fields).
    let batch = usm_core::Scenario::from_json(&scenario_text("paper-case-1.json")).unwrap();
    let mut csv = Vec::new();
    usm_server::batch::run(&batch, Some(f64::from(steps) / 100.0), Some(&mut csv), false, None).unwrap();
    let text = String::from_utf8(csv).unwrap();
    let rows: Vec<Vec<f64>> =
        text.lines().skip(1).map(|l| l.split(',').map(|x| x.parse().unwrap()).collect()).collect();
    for s in &got {
        let row = &rows[s.step as usize];
        let mut ours =
            vec![s.time_s, s.p_cm.unwrap().x, s.p_cm.unwrap().y, s.p_cm_dot.unwrap().x, s.p_cm_dot.unwrap().y];
        ours.extend(&s.psi);
        ours.extend(&s.psi_dot);
        ours.extend(&s.effector_forces);
        ours.extend(&s.joint_torques);
        ours.push(s.cross_track);
        ours.push(s.heading_ref);
        assert_eq!(ours.len(), row.len());
        for (i, (a, b)) in ours.iter().zip(row).enumerate() {
            assert_eq!(a.to_bits(), b.to_bits(), "step {} column {i}: {a} vs {b}", s.step);
        }
    }
}

#[test]
fn bad_input_gets_clear_errors_and_the_rest_keeps_running() {
    let server = Server::start("bad", &["--max-body-bytes", "20000", "--max-sims", "4"]);
    let z = client(&[&server.zenoh]);
    let good = server.create(&scenario_text("paper-case-3.json"));

    // HTTP.
    let (s, v) = server.request("POST", "/v1/sims", Some("{ not json"));
    assert_eq!(s, 400, "{v}");
    assert_eq!(v["status"], 400);
    let (s, v) =
        server.request("POST", "/v1/sims", Some(&scenario_with("paper-case-1.json", json!({"colour": "red"}))));
    assert_eq!(s, 400, "{v}");
    assert_eq!(v["field"], "colour");
    let mut bad: serde_json::Value = serde_json::from_str(&scenario_text("paper-case-1.json")).unwrap();
    bad["effectors"][2]["link"] = json!(17);
    let (s, v) = server.request("POST", "/v1/sims", Some(&bad.to_string()));
    assert_eq!(s, 422, "{v}");
    assert_eq!(v["field"], "effectors[2].link");
    assert!(v["detail"].as_str().unwrap().contains("out of range"));
    bad["effectors"][2]["link"] = json!(14);
    bad["links"]["mass"] = json!(-1.0);
    let (s, v) = server.request("POST", "/v1/sims", Some(&bad.to_string()));
    assert_eq!((s, v["field"].as_str()), (422, Some("links.mass")), "{v}");
    let (s, v) = server.request("GET", "/v1/sims/nope-1", None);
    assert_eq!(s, 404, "{v}");
    let (s, v) = server.request("POST", "/v1/sims/nope-1/pause", None);
    assert_eq!(s, 404, "{v}");
    let big = format!("{{\"name\": \"{}\"}}", "x".repeat(30000));
    let (s, v) = server.request("POST", "/v1/sims", Some(&big));
    assert_eq!(s, 413, "{v}");
    assert_eq!(v["limit"], "20000 bytes");
    let (s, v) = server.request("PATCH", "/v1/sims", Some("{}"));
    assert_eq!(s, 405, "{v}");
    assert_eq!(v["status"], 405);
    let mut many = bad.clone();
    many["links"]["mass"] = json!(0.6597);
    many["links"]["count"] = json!(1000);
    many["control"]["guidance"]["lookahead"] = json!(140.0);
    let (s, v) = server.request("POST", "/v1/sims", Some(&many.to_string()));
    assert_eq!(s, 422, "{v}");
    assert_eq!(v["field"], "links.count");
    assert!(v["limit"].is_string());
    // Simulation limit (4): 1 exists, 3 more fit, the 5th is refused.
    let direct =
        server.create(&scenario_with("paper-case-1.json", json!({"mode": "direct", "watchdog_timeout": 100.0})));
    let extra1 = server.create(&scenario_text("paper-case-2.json"));
    server.create(&scenario_text("paper-case-4.json"));
    let (s, v) = server.request("POST", "/v1/sims", Some(&scenario_text("paper-case-1.json")));
    assert_eq!(s, 429, "{v}");
    assert_eq!(v["limit"], "4");
    server.request("DELETE", &format!("/v1/sims/{extra1}"), None);

    // Bus: each bad command gets a rejection event that says why, and is counted.
    let events: Sub<v1::Event> = Sub::new(&z, &format!("usm/v1/sims/{direct}/events"));
    std::thread::sleep(Duration::from_millis(300));
    let key = format!("usm/v1/sims/{direct}/cmd/effectors");
    put(&z, &key, &v1::EffectorCommand { forces: vec![1.0, 2.0] });
    let e = events.wait_for(T, |e| e.kind == EventKind::CommandRejected as i32);
    assert!(e.message.contains("got 2 values, expected 3"), "{}", e.message);
    assert_eq!(e.key, key);
    put(&z, &key, &v1::EffectorCommand { forces: vec![1.0, f64::NAN, 0.0] });
    let e = events.wait_for(T, |e| e.kind == EventKind::CommandRejected as i32);
    assert!(e.message.contains("forces[1]") && e.message.contains("not a finite number"), "{}", e.message);
    z.put(&key, vec![0xff, 0xff, 0xff]).wait().unwrap();
    let e = events.wait_for(T, |e| e.kind == EventKind::CommandRejected as i32);
    assert!(e.message.contains("undecodable"), "{}", e.message);
    put(&z, &format!("usm/v1/sims/{direct}/cmd/joints"), &v1::JointCommand { kind: 1, values: vec![0.0; 3] });
    let e = events.wait_for(T, |e| e.kind == EventKind::CommandRejected as i32);
    assert!(e.message.contains("expected 15"), "{}", e.message);
    put(
        &z,
        &format!("usm/v1/sims/{direct}/cmd/wrench"),
        &v1::WrenchCommand { wrench: Some(v1::Wrench { fx: 1.0, fy: 0.0, mz: 0.0 }) },
    );
    let e = events.wait_for(T, |e| e.kind == EventKind::CommandRejected as i32);
    assert!(e.message.contains("wrench mode"), "{}", e.message);
    assert!(eventually(T, || server.sim(&direct)["commands_rejected"].as_u64() == Some(5)));
    // Unknown simulation of this server.
    let ghost: Sub<v1::Event> = Sub::new(&z, "usm/v1/sims/bad-999/events");
    std::thread::sleep(Duration::from_millis(200));
    put(&z, "usm/v1/sims/bad-999/cmd/effectors", &v1::EffectorCommand { forces: vec![1.0] });
    let e = ghost.next(T);
    assert!(e.message.contains("no simulation"), "{}", e.message);
    // A valid command after all that still works.
    put(&z, &key, &v1::EffectorCommand { forces: vec![3.0, 0.0, 0.0] });

    // A diverging simulation faults alone: absurd joint torques blow it up.
    put(
        &z,
        &format!("usm/v1/sims/{direct}/cmd/joints"),
        &v1::JointCommand { kind: v1::JointCommandKind::Torques as i32, values: vec![1e300; 15] },
    );
    events.wait_for(T, |e| e.kind == EventKind::Fault as i32);
    assert!(eventually(T, || server.sim(&direct)["status"] == "faulted"));
    assert!(
        server.sim(&direct)["fault"].as_str().unwrap().contains("diverged")
            || server.sim(&direct)["fault"].as_str().unwrap().contains("singular")
    );
    // The other simulation is untouched and still stepping.
    let before = server.sim(&good)["step"].as_u64().unwrap();
    assert!(eventually(T, || server.sim(&good)["step"].as_u64().unwrap() > before + 20));
    assert_eq!(server.sim(&good)["status"], "running");
    // Reset brings the faulted one back.
    let (s, v) = server.request("POST", &format!("/v1/sims/{direct}/reset"), None);
    assert_eq!((s, v["status"].as_str()), (200, Some("running")), "{v}");
}

#[test]
fn watchdog_holds_safe_commands_when_the_client_goes_silent() {
    let server = Server::start("dog", &[]);
    let z = client(&[&server.zenoh]);
    let id = server.create(&scenario_with("paper-case-1.json", json!({"mode": "direct", "watchdog_timeout": 0.2})));
    let events: Sub<v1::Event> = Sub::new(&z, &format!("usm/v1/sims/{id}/events"));
    let states: Sub<v1::State> = Sub::new(&z, &format!("usm/v1/sims/{id}/state"));
    std::thread::sleep(Duration::from_millis(300));
    let key = format!("usm/v1/sims/{id}/cmd/effectors");
    put(&z, &key, &v1::EffectorCommand { forces: vec![2.0, 0.0, 0.0] });
    let s = states.wait_for(T, |s| s.effector_forces.first() == Some(&2.0));
    assert_eq!(s.effector_forces, vec![2.0, 0.0, 0.0]);
    let e = events.wait_for(Duration::from_secs(3), |e| e.kind == EventKind::Watchdog as i32);
    assert!(e.message.contains("holding zero forces"), "{}", e.message);
    let s = states.wait_for(T, |s| s.effector_forces.iter().all(|f| *f == 0.0));
    assert!(s.step > 0);
    put(&z, &key, &v1::EffectorCommand { forces: vec![1.0, 0.0, 0.0] });
    let e = events.wait_for(T, |e| e.kind == EventKind::Watchdog as i32);
    assert!(e.message.contains("resumed"), "{}", e.message);
}

#[test]
fn two_connected_servers_are_seen_by_one_client() {
    two_connected_servers(("alpha", "beta"), &[], client);
}

/// The same with both servers and the client on Zenoh's LowLatency transport.
#[test]
fn two_connected_servers_on_the_lowlatency_transport_too() {
    let config = lowlatency_config();
    two_connected_servers(("alpha_ll", "beta_ll"), &["--zenoh-config", &config], |e| lowlatency_client(e, None));
}

fn two_connected_servers(ids: (&str, &str), extra: &[&str], client: impl Fn(&[&str]) -> zenoh::Session) {
    let a = Server::start(ids.0, extra);
    let b = Server::start(ids.1, &[extra, &["--zenoh-connect", &a.zenoh]].concat());
    let ia = a.create(&scenario_text("paper-case-1.json"));
    let ib = b.create(&scenario_text("paper-case-2.json"));
    // The client connects to A only.
    let z = client(&[&a.zenoh]);
    assert!(eventually(T, || {
        let live = live_sims(&z);
        live.contains(&ia) && live.contains(&ib)
    }));
    // B's simulation answers its info query and streams its state through A.
    let payload = get_one(&z, &format!("usm/v1/sims/{ib}/info"));
    let info: v1::SimInfo = usm_proto::decode("SimInfo", &payload).unwrap();
    assert_eq!(info.server_id, ids.1);
    let states: Sub<v1::State> = Sub::new(&z, &format!("usm/v1/sims/{ib}/state"));
    assert_eq!(states.next(T).sim_id, ib);
    // The servers see each other.
    let servers = z.liveliness().get("usm/v1/servers/*").timeout(T).wait().unwrap();
    let mut names = Vec::new();
    while let Ok(Some(r)) = servers.recv_timeout(Duration::from_secs(6)) {
        if let Ok(s) = r.result() {
            names.push(s.key_expr().as_str().to_owned());
        }
    }
    assert!(
        names.contains(&format!("usm/v1/servers/{}", ids.0)) && names.contains(&format!("usm/v1/servers/{}", ids.1)),
        "{names:?}"
    );
    // Each server lists the other's simulation (not its own) for the web page.
    for (server, own, theirs, their_server) in [(&a, &ia, &ib, ids.1), (&b, &ib, &ia, ids.0)] {
        let (s, v) = server.request("GET", "/v1/peers/sims", None);
        assert_eq!(s, 200, "{v}");
        let sims = v["sims"].as_array().unwrap();
        assert!(sims.iter().all(|x| x["id"] != own.as_str()), "{v}");
        let peer = sims.iter().find(|x| x["id"] == theirs.as_str()).unwrap_or_else(|| panic!("{theirs} in {v}"));
        assert_eq!(peer["server_id"], their_server);
        assert_eq!(peer["status"], "running");
        assert!(peer["time_s"].as_f64().unwrap() > 0.0, "{peer}");
    }
}

#[test]
fn api_token_protects_mutating_endpoints() {
    let server = Server::start("auth", &["--api-token", "s3cret"]);
    let (s, v) = server.request("POST", "/v1/sims", Some(&scenario_text("paper-case-1.json")));
    assert_eq!(s, 401, "{v}");
    let (s, v) = server.request_with(
        "POST",
        "/v1/sims",
        Some(&scenario_text("paper-case-1.json")),
        &[("authorization", "Bearer wrong")],
    );
    assert_eq!(s, 401, "{v}");
    let (s, v) = server.request_with(
        "POST",
        "/v1/sims",
        Some(&scenario_text("paper-case-1.json")),
        &[("authorization", "Bearer s3cret")],
    );
    assert_eq!(s, 201, "{v}");
    let (s, _) = server.request("GET", "/v1/sims", None);
    assert_eq!(s, 200);
    // The Rust client sends the token it is given (on Zenoh too: without it, no session).
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().unwrap();
    rt.block_on(async {
        assert!(usm_client::Client::connect(&[&server.zenoh]).await.is_err());
        let c = usm_client::Client::connect_with_token(&[&server.zenoh], "s3cret").await.unwrap();
        let anonymous = c.clone().with_http(&server.http).with_api_token("");
        let e = anonymous.create(&scenario_text("paper-case-1.json")).await.unwrap_err();
        assert!(e.to_string().contains("401"), "{e}");
        let c = c.with_http(&server.http);
        let created = c.create(&scenario_text("paper-case-1.json")).await.unwrap();
        c.delete(&created.id).await.unwrap();
        c.close().await;
    });
}

#[test]
fn sigterm_under_load_exits_cleanly() {
    let mut server = Server::start("term", &["--demo"]);
    for _ in 0..30 {
        server.create(&scenario_with("paper-case-1.json", json!({"clock": "fast"})));
    }
    std::thread::sleep(Duration::from_millis(500));
    let (s, v) = server.request("GET", "/v1/sims", None);
    assert_eq!(s, 200);
    assert_eq!(v["sims"].as_array().unwrap().len(), 34);
    let t = Instant::now();
    let status = server.terminate();
    assert!(status.success(), "exit status {status:?}");
    assert!(t.elapsed() < Duration::from_secs(10), "took {:?}", t.elapsed());
}

#[test]
fn a_stalled_server_catches_up_on_its_absolute_deadlines() {
    // The whole process stopped for 300 ms (as when the VM is paused): the steps due meanwhile
    // are late and counted, then caught up at once, so simulated time keeps pace with the
    // wall clock with no step lost and no drift.
    let server = Server::start("stall", &[]);
    let ids: Vec<String> = (0..4).map(|_| server.create(&scenario_text("paper-case-1.json"))).collect();
    std::thread::sleep(Duration::from_millis(1200));
    // (wall time at the request's middle [s], simulated time [s], late steps) per simulation.
    let probe = |t0: Instant| -> Vec<(f64, f64, u64)> {
        ids.iter()
            .map(|id| {
                let before = t0.elapsed().as_secs_f64();
                let v = server.sim(id);
                let wall = 0.5 * (before + t0.elapsed().as_secs_f64());
                (wall, v["time_s"].as_f64().unwrap(), v["late_steps"].as_u64().unwrap())
            })
            .collect()
    };
    let t0 = Instant::now();
    let before = probe(t0);
    server.signal("STOP");
    std::thread::sleep(Duration::from_millis(300));
    server.signal("CONT");
    std::thread::sleep(Duration::from_millis(1000));
    let after = probe(t0);
    for ((id, (w0, s0, l0)), (w1, s1, l1)) in ids.iter().zip(before).zip(after) {
        let lag_s = (w1 - w0) - (s1 - s0);
        eprintln!("{id}: {} late steps, {:.1} ms behind the wall clock after the stall", l1 - l0, lag_s * 1e3);
        assert!(lag_s.abs() < 0.05, "{id}: simulated {:.3} s in {:.3} s of wall time", s1 - s0, w1 - w0);
        // About 29 steps ended more than a period after their deadline.
        assert!((20..=80).contains(&(l1 - l0)), "{id}: {} late steps", l1 - l0);
    }
}

#[test]
fn a_command_between_two_steps_is_applied_at_the_next_step() {
    let server = Server::start("next", &[]);
    let z = client(&[&server.zenoh]);
    let id = server.create(&scenario_with("paper-case-1.json", json!({"mode": "direct", "watchdog_timeout": 100.0})));
    let states: Sub<v1::State> = Sub::new(&z, &format!("usm/v1/sims/{id}/state"));
    std::thread::sleep(Duration::from_millis(300));
    let (_, v) = server.request("POST", &format!("/v1/sims/{id}/pause"), None);
    let k = v["step"].as_u64().unwrap();
    put(&z, &format!("usm/v1/sims/{id}/cmd/effectors"), &v1::EffectorCommand { forces: vec![1.5, -0.5, 0.25] });
    // The command is held; the very next step applies it.
    std::thread::sleep(Duration::from_millis(200));
    states.drain();
    let (s, v) = server.request("POST", &format!("/v1/sims/{id}/step"), None);
    assert_eq!(s, 200, "{v}");
    let st = states.wait_for(T, |s| s.step == k + 1);
    assert_eq!(st.effector_forces, vec![1.5, -0.5, 0.25]);
}

#[test]
fn both_pacings_publish_every_state_in_order_at_the_rate() {
    for pacing in ["coarse", "fine"] {
        let server = Server::start(&format!("pace_{pacing}"), &["--pacing", pacing]);
        let z = client(&[&server.zenoh]);
        let ids: Vec<String> = (0..8).map(|_| server.create(&scenario_text("paper-case-1.json"))).collect();
        let states: Sub<v1::State> = Sub::new(&z, "usm/v1/sims/*/state");
        states.next(T);
        states.drain();
        let t0 = Instant::now();
        let mut by_sim: std::collections::HashMap<String, Vec<u64>> = std::collections::HashMap::new();
        while t0.elapsed() < Duration::from_secs(2) {
            if let Ok((_, s)) = states.rx.recv_timeout(Duration::from_millis(100)) {
                by_sim.entry(s.sim_id).or_default().push(s.step);
            }
        }
        for id in &ids {
            let steps = by_sim.get(id).unwrap_or_else(|| panic!("{pacing}: no state of {id}"));
            let rate = steps.len() as f64 / 2.0;
            assert!((40.0..=60.0).contains(&rate), "{pacing}: {id} state rate {rate} Hz");
            assert!(steps.windows(2).all(|w| w[1] == w[0] + 2), "{pacing}: {id} steps {steps:?}");
        }
        let v = server.sim(&ids[0]);
        let rtf = v["measured_real_time_factor"].as_f64().unwrap();
        assert!((0.9..=1.1).contains(&rtf), "{pacing}: real-time factor {rtf}");
        // Over 2 s the recent span is still the whole window.
        let recent = v["recent_real_time_factor"].as_f64().unwrap();
        assert!((0.9..=1.1).contains(&recent), "{pacing}: recent real-time factor {recent}");
    }
}

/// Prometheus text: (name with labels, value) per sample; every sample's family must have
/// been declared by HELP and TYPE lines before it.
fn parse_metrics(text: &str) -> std::collections::BTreeMap<String, f64> {
    let mut declared = std::collections::BTreeSet::new();
    let mut samples = std::collections::BTreeMap::new();
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("# TYPE ") {
            let mut f = rest.split_whitespace();
            let name = f.next().unwrap().to_owned();
            assert!(matches!(f.next(), Some("counter" | "gauge")), "{line}");
            declared.insert(name);
        } else if !line.starts_with('#') && !line.is_empty() {
            let (key, value) = line.rsplit_once(' ').unwrap_or_else(|| panic!("{line}"));
            let family = key.split('{').next().unwrap();
            assert!(declared.contains(family), "{family} has no TYPE line before {line}");
            samples.insert(key.to_owned(), value.parse::<f64>().unwrap_or_else(|e| panic!("{line}: {e}")));
        }
    }
    samples
}

#[test]
fn metrics_report_every_simulation_and_the_workers() {
    let server = Server::start("metrics", &["--workers", "2"]);
    let running: Vec<String> = (0..2).map(|_| server.create(&scenario_text("paper-case-1.json"))).collect();
    let paused = server.create(&scenario_text("paper-case-2.json"));
    assert_eq!(server.request("POST", &format!("/v1/sims/{paused}/pause"), None).0, 200);
    // Long enough for both real-time factors (reported from 1 s on).
    std::thread::sleep(Duration::from_millis(1600));
    let (status, text) = server.get_text("/metrics");
    assert_eq!(status, 200);
    let m = parse_metrics(&text);
    let get = |k: &str| *m.get(k).unwrap_or_else(|| panic!("no {k} in\n{text}"));
    assert_eq!(get("usm_sims"), 3.0);
    for id in &running {
        let steps = get(&format!("usm_sim_steps_total{{sim=\"{id}\"}}"));
        assert!(steps >= 100.0, "{id}: {steps} steps");
        for rtf in ["usm_sim_real_time_factor", "usm_sim_recent_real_time_factor"] {
            let v = get(&format!("{rtf}{{sim=\"{id}\"}}"));
            assert!((0.9..=1.1).contains(&v), "{rtf} of {id}: {v}");
        }
        // Present (its value depends on the machine's load).
        assert!(get(&format!("usm_sim_late_steps_total{{sim=\"{id}\"}}")) >= 0.0);
    }
    assert!(get(&format!("usm_sim_steps_total{{sim=\"{paused}\"}}")) < 50.0);
    // Two workers; the paused simulation waits outside their queues.
    let workers = ["0", "1"];
    let sims: f64 = workers.iter().map(|w| get(&format!("usm_worker_sims{{worker=\"{w}\"}}"))).sum();
    assert_eq!(sims, 2.0);
    let busy: f64 = workers.iter().map(|w| get(&format!("usm_worker_busy_seconds_total{{worker=\"{w}\"}}"))).sum();
    let uptime = get("usm_uptime_seconds");
    // Stepping two paper cases takes well under a core, but it takes some time.
    assert!(busy > 0.0 && busy < uptime, "workers busy {busy} s in {uptime} s");
    for w in workers {
        assert!(get(&format!("usm_worker_stuck_seconds{{worker=\"{w}\"}}")) < 0.5, "worker {w} stuck");
        // Admission's own measure (issue 22: what a refused client, or the load bench, reads).
        let u = get(&format!("usm_worker_utilisation{{worker=\"{w}\"}}"));
        assert!((0.0..1.0).contains(&u), "worker {w} utilisation {u}");
    }
    // The running (realtime) one counts in the load, by its admission estimate.
    assert!(get("usm_load_cores") > 0.0);
}

/// Zenoh's LowLatency transport (`server/zenoh-lowlatency.example.json5`) writes each put from
/// the thread that puts; upstream, a subscriber that stops reading then blocks those puts, and
/// with them every simulation of the worker. With usm-sim's patch of it
/// (`vendor/zenoh-transport/USM-PATCH.md`) the states to that subscriber are dropped instead,
/// as in the default transport: the simulations go on, another subscriber gets every state,
/// and the stopped one gets the new states when it reads again.
#[test]
fn a_lowlatency_subscriber_that_stops_reading_loses_states_and_stalls_nothing() {
    let server = Server::start("stop", &["--zenoh-config", &lowlatency_config(), "--workers", "1"]);
    let ids: Vec<String> = (0..20)
        .map(|_| {
            server.create(&scenario_with("paper-case-1.json", json!({"rates": {"step_hz": 500, "publish_hz": 500}})))
        })
        .collect();
    // 10,000 states a second and a small receive buffer, so that the socket fills within a
    // second. Not smaller than a loopback segment (64 KiB): below that, Linux advertises a
    // closed window until the sender's zero-window probe, whose backoff grows while the reader
    // is stopped, and the reader waits seconds for data after it reads again.
    let stopped = lowlatency_client(&[&server.zenoh], Some(131_072));
    // Its callback blocks (Zenoh's reading thread with it) while the gate is shut.
    let gate = std::sync::Arc::new((std::sync::Mutex::new(true), std::sync::Condvar::new()));
    let g = gate.clone();
    let (tx, seen) = std::sync::mpsc::channel::<u64>();
    let first = format!("usm/v1/sims/{}/state", ids[0]);
    let f = first.clone();
    let entered = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let e = entered.clone();
    let _sub = stopped
        .declare_subscriber("usm/v1/sims/*/state")
        .callback(move |s| {
            e.store(true, std::sync::atomic::Ordering::Release);
            if s.key_expr().as_str() == f {
                if let Ok(m) = <v1::State as usm_proto::Message>::decode(&*s.payload().to_bytes()) {
                    let _ = tx.send(m.step);
                }
            }
            let (shut, cv) = &*g;
            let mut shut = shut.lock().unwrap();
            while *shut {
                shut = cv.wait_timeout(shut, Duration::from_secs(20)).unwrap().0;
            }
        })
        .wait()
        .unwrap();
    let reading = lowlatency_client(&[&server.zenoh], None);
    let states: Sub<v1::State> = Sub::new(&reading, &first);
    assert!(eventually(T, || entered.load(std::sync::atomic::Ordering::Acquire)), "the stopped subscriber got nothing");
    // It reads no more; past the buffers, usmd's puts to it find the socket full.
    std::thread::sleep(Duration::from_secs(1));
    states.drain();
    let step = |id: &str| server.sim(id)["step"].as_u64().unwrap();
    let before = step(&ids[0]);
    let t0 = Instant::now();
    let mut got = 0;
    while t0.elapsed() < Duration::from_secs(2) {
        if states.rx.recv_timeout(Duration::from_millis(100)).is_ok() {
            got += 1;
        }
    }
    let after = step(&ids[0]);
    assert!(after >= before + 750, "the simulation stalled: step {before} -> {after} in 2 s");
    assert!(got >= 750, "the reading subscriber got {got} states in 2 s (500 Hz)");
    let m = parse_metrics(&server.get_text("/metrics").1);
    assert!(m["usm_worker_stuck_seconds{worker=\"0\"}"] < 0.5, "the worker is stuck");

    let (shut, cv) = &*gate;
    *shut.lock().unwrap() = false;
    cv.notify_all();
    // The stopped one reads again: what its socket held, then the new states, with a gap
    // where states to it were dropped.
    let mut steps = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(20);
    while steps.last().is_none_or(|&s| s < after + 500) {
        assert!(Instant::now() < deadline, "no new states after reading again: {:?}", steps.last());
        if let Ok(s) = seen.recv_timeout(Duration::from_millis(100)) {
            steps.push(s);
        }
    }
    let gap = steps.windows(2).map(|w| w[1].saturating_sub(w[0])).max().unwrap_or(0);
    assert!(gap >= 50, "no states were dropped for the stopped subscriber (largest gap {gap} steps)");
}

/// usmd hands Zenoh's rx, acc and net runtimes over to its app runtime
/// (`usm_proto::runtime`) unless the environment sets `ZENOH_RUNTIME`, which then wins.
#[cfg(target_os = "linux")]
#[test]
fn usmd_runs_the_recommended_zenoh_runtimes_unless_the_environment_says_otherwise() {
    // With a client connected and a state received, so that every runtime the link uses
    // has started.
    let threads_serving = |server: &Server| -> Vec<String> {
        let z = client(&[&server.zenoh]);
        let id = server.create(&scenario_text("paper-case-1.json"));
        Sub::<v1::State>::new(&z, &usm_proto::keys::state(&id)).next(T);
        server.thread_names()
    };
    let zenoh_own = |names: &[String], runtime: &str| names.iter().any(|n| n.starts_with(&format!("{runtime}-")));

    let names = threads_serving(&Server::start("rt_recommended", &[]));
    assert!(names.iter().any(|n| n == "app-1") && names.iter().any(|n| n == "tx-0"), "{names:?}");
    for handed_over in ["rx", "acc", "net"] {
        assert!(!zenoh_own(&names, handed_over), "{handed_over}: {names:?}");
    }

    let names = threads_serving(&Server::start_with_env("rt_stock", &[], &[("ZENOH_RUNTIME", "()")]));
    for own in ["rx", "acc", "net", "tx", "app"] {
        assert!(zenoh_own(&names, own), "{own}: {names:?}");
    }
}
