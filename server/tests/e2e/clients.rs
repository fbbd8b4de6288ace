//! The Rust client (`usm-client`) against real `usmd` processes (issue 5): discovery,
//! state, control, REST, and the remote control stack's exactness.

use std::time::{Duration, Instant};

use serde_json::json;
use usm_client::{remote, Client, ClientError};
use usm_proto::v1;

use crate::harness::*;

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap()
}

fn bits(s: &v1::State) -> Vec<u64> {
    let p = s.p_cm.unwrap_or_default();
    let v = s.p_cm_dot.unwrap_or_default();
    s.psi.iter().chain(&s.psi_dot).chain(&[p.x, p.y, v.x, v.y]).map(|x| x.to_bits()).collect()
}

/// The cross-track error shrank over the run by at least a centimetre.
fn assert_turned_onto_path(states: &[v1::State]) {
    let (first, last) = (&states[0], &states[states.len() - 1]);
    assert!(last.cross_track.abs() < first.cross_track.abs() - 0.01, "{} -> {}", first.cross_track, last.cross_track);
}

/// Paper case 1 twice in lockstep: in `direct` mode, for a remote stack, and in `server`
/// mode, the reference (ids in that order).
async fn direct_and_reference(client: &Client) -> (String, String) {
    let direct = client
        .create(&scenario_with("paper-case-1.json", json!({"mode": "direct", "clock": "lockstep"})))
        .await
        .unwrap()
        .id;
    let reference = client.create(&scenario_with("paper-case-1.json", json!({"clock": "lockstep"}))).await.unwrap().id;
    (direct, reference)
}

#[test]
fn remote_control_in_lockstep_equals_server_mode_bit_for_bit() {
    let server = Server::start("remote", &[]);
    rt().block_on(async {
        let client = Client::connect(&[&server.zenoh]).await.unwrap().with_http(&server.http);
        let (direct, reference) = direct_and_reference(&client).await;
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(client.list_sims().await.unwrap().contains(&direct));
        assert!(client.list_servers().await.unwrap().contains(&"remote".to_owned()));

        let steps = 300;
        let report = remote::run(&client, &direct, steps, true).await.unwrap();
        assert_eq!(report.steps, steps);

        let mut states = client.subscribe_state(&reference).await.unwrap();
        // The subscription reaches the server some time after it is declared (longer on a
        // loaded machine): step once until step 1 arrives, resetting when it was missed.
        let mut server_side = Vec::new();
        let settle = Instant::now() + Duration::from_secs(20);
        while server_side.is_empty() {
            assert!(Instant::now() < settle, "no state of the reference simulation");
            client.step(&reference, 1).await.unwrap();
            match states.recv_timeout(Duration::from_millis(300)).await {
                Some(s) if s.step == 1 => server_side.push(s),
                _ => {
                    client.reset(&reference).await.unwrap();
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    let _ = states.try_latest();
                }
            }
        }
        client.step(&reference, steps as u32 - 1).await.unwrap();
        while server_side.len() < steps as usize {
            let s = states.recv_timeout(Duration::from_secs(10)).await.expect("server-mode states");
            if s.step >= 1 {
                server_side.push(s);
            }
        }
        for (a, b) in report.states.iter().zip(&server_side) {
            assert_eq!(a.step, b.step);
            assert_eq!(bits(a), bits(b), "step {}", a.step);
        }
        // A direct-mode state shows the forces applied over the step that led to it; a
        // server-mode state the forces held from it on: the same numbers one step apart.
        for (a, b) in report.states.iter().skip(1).zip(&server_side) {
            assert_eq!(a.effector_forces, b.effector_forces, "step {}", a.step);
        }
        // The robot really turned onto the path under remote control.
        assert_turned_onto_path(&report.states);
        eprintln!(
            "lockstep remote control: command round trip p50 {:.0} us, p99 {:.0} us",
            report.percentile_s(0.5) * 1e6,
            report.percentile_s(0.99) * 1e6
        );
        client.delete(&direct).await.unwrap();
        assert!(matches!(client.info(&direct).await, Err(ClientError::Rejected { .. } | ClientError::NoSuchSim(_))));
    });
}

#[test]
fn remote_control_of_a_wrench_mode_simulation_equals_server_mode_too() {
    // The client sends tau_CM; the server allocates it and runs the joint law.
    let server = Server::start("wrench", &[]);
    rt().block_on(async {
        let client = Client::connect(&[&server.zenoh]).await.unwrap().with_http(&server.http);
        let id = client
            .create(&scenario_with("paper-case-3.json", json!({"mode": "wrench", "clock": "lockstep"})))
            .await
            .unwrap()
            .id;
        // At once: remote::run itself copes with a state subscription that reaches the server late.
        let report = remote::run(&client, &id, 150, true).await.unwrap();
        eprintln!("wrench-mode remote control: {} of 150 states fetched with info", report.fetched);
        let s = usm_core::Scenario::from_json(&scenario_text("paper-case-3.json")).unwrap();
        let mut sim = usm_core::Simulation::new(&s).unwrap();
        for st in &report.states {
            sim.step().unwrap();
            let ours = sim.state();
            assert_eq!(st.step, ours.step);
            let theirs: Vec<u64> = st.psi.iter().map(|x| x.to_bits()).collect();
            let mine: Vec<u64> = ours.psi.iter().map(|x| x.to_bits()).collect();
            assert_eq!(theirs, mine, "step {}", st.step);
        }
    });
}

#[test]
fn lockstep_remote_control_fetches_the_states_its_subscription_misses() {
    // The server's Zenoh access control drops every state publication (a subscription that
    // never reaches the server, at its worst): remote::run must get each state the
    // commands produce with info, and the run must still equal server mode bit for bit.
    let dir = std::env::temp_dir().join(format!("usm-acl-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("no-states.json5");
    std::fs::write(
        &cfg,
        r#"{
  mode: "peer",
  scouting: { multicast: { enabled: false } },
  access_control: {
    enabled: true,
    default_permission: "allow",
    rules: [{ id: "no states", permission: "deny", flows: ["egress"], messages: ["put"],
              key_exprs: ["usm/v1/sims/*/state"] }],
    subjects: [{ id: "loopback", interfaces: ["lo", "lo0"] }],
    policies: [{ rules: ["no states"], subjects: ["loopback"] }],
  },
}"#,
    )
    .unwrap();
    let server = Server::start("acl", &["--zenoh-config", cfg.to_str().unwrap()]);
    rt().block_on(async {
        let client = Client::connect(&[&server.zenoh]).await.unwrap().with_http(&server.http);
        let (direct, reference) = direct_and_reference(&client).await;
        let steps = 6;
        let report = remote::run(&client, &direct, steps, true).await.unwrap();
        assert_eq!(report.steps, steps);
        assert_eq!(report.fetched, steps, "every state came through info");
        for (i, st) in report.states.iter().enumerate() {
            let reference_state = client.step(&reference, 1).await.unwrap().state.expect("lockstep info has the state");
            assert_eq!(st.step, i as u64 + 1);
            assert_eq!(reference_state.step, st.step);
            assert_eq!(bits(st), bits(&reference_state), "step {}", st.step);
        }
    });
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn free_running_remote_control_keeps_up_and_stays_within_1_cm() {
    let server = Server::start("rtremote", &[]);
    rt().block_on(async {
        let client = Client::connect(&[&server.zenoh]).await.unwrap().with_http(&server.http);
        // Control at 100 Hz needs a state every step.
        let mut scenario: serde_json::Value =
            serde_json::from_str(&scenario_with("paper-case-1.json", json!({"mode": "direct"}))).unwrap();
        scenario["rates"]["publish_hz"] = json!(100.0);
        let id = client.create(&scenario.to_string()).await.unwrap().id;
        let t0 = Instant::now();
        let cycles = 300;
        let report = remote::run(&client, &id, cycles, true).await.unwrap();
        let wall = t0.elapsed().as_secs_f64();
        let last = report.states.last().unwrap().clone();
        // Kept up: one cycle per step at 100 Hz.
        assert!(report.steps <= cycles + 20, "{} steps for {cycles} cycles", report.steps);
        assert!(wall < cycles as f64 / 100.0 * 1.5 + 1.0, "{wall} s");
        // Against the same scenario run server-side to the same step.
        let s = usm_core::Scenario::from_json(&scenario_text("paper-case-1.json")).unwrap();
        let mut sim = usm_core::Simulation::new(&s).unwrap();
        while sim.state().step < last.step {
            sim.step().unwrap();
        }
        let p = last.p_cm.unwrap();
        let d = (p.x - sim.state().p_cm[0]).hypot(p.y - sim.state().p_cm[1]);
        eprintln!(
            "free-running remote control: {} cycles in {wall:.2} s, |dp_CM| {d:.2e} m at step {}, state age at command p50 {:.0} us p99 {:.0} us",
            report.round_trips_s.len(),
            last.step,
            remote::quantile(&report.state_age_s, 0.5) * 1e6,
            remote::quantile(&report.state_age_s, 0.99) * 1e6
        );
        assert!(d < 0.01, "{d} m from the server-side trajectory");
    });
}

#[test]
fn client_misuse_gets_clear_errors_not_hangs() {
    rt().block_on(async {
        let port = free_port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let t0 = Instant::now();
        let err = Client::connect(&[&endpoint]).await.unwrap_err();
        assert!(t0.elapsed() < Duration::from_secs(15));
        assert!(err.to_string().contains(&endpoint), "{err}");
    });
    let server = Server::start("misuse", &[]);
    rt().block_on(async {
        // A full Zenoh configuration works too.
        let mut c = zenoh::Config::default();
        c.insert_json5("mode", "\"client\"").unwrap();
        c.insert_json5("scouting/multicast/enabled", "false").unwrap();
        c.insert_json5("connect/endpoints", &serde_json::to_string(&[&server.zenoh]).unwrap()).unwrap();
        let configured = Client::connect_with_config(c).await.unwrap();
        assert_eq!(configured.list_servers().await.unwrap(), vec!["misuse".to_owned()]);
        configured.close().await;
        let client = Client::connect(&[&server.zenoh]).await.unwrap().with_http(&server.http);
        let err = client.info("misuse-999").await.unwrap_err();
        assert!(err.to_string().contains("misuse-999"), "{err}");
        let err = client.create("{\"links\": 3}").await.unwrap_err();
        assert!(err.to_string().contains("400") || err.to_string().contains("422"), "{err}");
        let id = client.create(&scenario_text("paper-case-1.json")).await.unwrap().id;
        let err = remote::run(&client, &id, 5, false).await.unwrap_err();
        assert!(err.to_string().contains("server mode"), "{err}");
        let direct = client
            .create(&scenario_with("paper-case-1.json", json!({"mode": "direct", "clock": "lockstep"})))
            .await
            .unwrap()
            .id;
        let mut events = client.subscribe_events(&direct).await.unwrap();
        // Reset (an event of its own) until the events subscription has reached the server.
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            client.reset(&direct).await.unwrap();
            if events.recv_timeout(Duration::from_millis(300)).await.is_some() {
                break;
            }
            assert!(Instant::now() < deadline, "no reset event");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
        let _ = events.try_latest();
        client.send_effectors(&direct, &[1.0, 2.0]).await.unwrap();
        let ev = events.recv_timeout(Duration::from_secs(10)).await.expect("a rejection event");
        assert!(ev.message.contains("forces") && ev.message.contains("3"), "{}", ev.message);
        // ... and it surfaces as an error of the client's next call for that simulation.
        let deadline = Instant::now() + Duration::from_secs(10);
        let err = loop {
            match client.check(&direct) {
                Err(e) => break e,
                Ok(()) if Instant::now() < deadline => tokio::time::sleep(Duration::from_millis(20)).await,
                Ok(()) => panic!("the rejection never surfaced"),
            }
        };
        assert!(err.to_string().contains("forces"), "{err}");
        client.check(&direct).unwrap();
        let err = client.step(&id, 1).await.unwrap_err();
        assert!(err.to_string().contains("running on its clock"), "{err}");
    });
}

#[test]
fn the_client_connects_with_a_zenoh_config_file() {
    let server = Server::start("zcfg", &[]);
    let dir = std::env::temp_dir().join(format!("usm-client-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let good = dir.join("client.json5");
    std::fs::write(
        &good,
        format!(
            "{{ mode: \"client\", scouting: {{ multicast: {{ enabled: false }} }}, connect: {{ endpoints: [\"{}\"] }} }}",
            server.zenoh
        ),
    )
    .unwrap();
    // The file's endpoint is wrong; the explicit one replaces it.
    let redirected = dir.join("redirected.json5");
    std::fs::write(
        &redirected,
        "{ mode: \"client\", scouting: { multicast: { enabled: false } }, connect: { endpoints: [\"tcp/127.0.0.1:1\"] } }",
    )
    .unwrap();
    let bad = dir.join("bad.json5");
    std::fs::write(&bad, "{ mode: \"sideways\" }").unwrap();
    rt().block_on(async {
        let id = server.create(&scenario_text("paper-case-1.json"));
        for client in [
            Client::connect_with_config_file(&good, &[]).await.unwrap(),
            Client::connect_with_config_file(&redirected, &[&server.zenoh]).await.unwrap(),
        ] {
            let t0 = Instant::now();
            while !client.list_sims().await.unwrap().contains(&id) {
                assert!(t0.elapsed() < Duration::from_secs(10), "sim {id} not seen through the config file");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
        match Client::connect_with_config_file(&bad, &[]).await {
            Err(ClientError::Config { path, reason }) => {
                assert!(path.ends_with("bad.json5"), "{path}");
                assert!(!reason.is_empty());
            }
            other => panic!("expected a config error, got {:?}", other.map(|_| ())),
        }
    });
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The shipped LowLatency configs (`server/zenoh-lowlatency.example.json5` for usmd, the
/// client's in `client-rs/`): they parse, the two sides negotiate Zenoh's LowLatency transport
/// (usmd's log says so), and the whole interface works over it (liveliness, the info and
/// control queryables, commands, state: a lockstep remote run); a client with Zenoh's default
/// transport still gets served beside it.
#[test]
fn the_shipped_lowlatency_configs_carry_the_whole_interface() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let log_path = std::env::temp_dir().join(format!("usmd-lowlatency-{}.log", std::process::id()));
    let log = std::fs::File::create(&log_path).unwrap();
    let server_config = root.join("server/zenoh-lowlatency.example.json5");
    let server = Server::start_with_stderr(
        "lowlat",
        &["--zenoh-config", server_config.to_str().unwrap(), "--max-links", "4096"],
        &[("RUST_LOG", "warn,zenoh_transport::unicast::manager=debug")],
        log.into(),
    );
    let client_config = root.join("client-rs/zenoh-lowlatency-client.example.json5");
    rt().block_on(async {
        let client =
            Client::connect_with_config_file(&client_config, &[&server.zenoh]).await.unwrap().with_http(&server.http);
        let id = client
            .create(&scenario_with("paper-case-1.json", json!({"mode": "direct", "clock": "lockstep"})))
            .await
            .unwrap()
            .id;
        let t0 = Instant::now();
        while !client.list_sims().await.unwrap().contains(&id) {
            assert!(t0.elapsed() < Duration::from_secs(10), "sim {id} not seen over the LowLatency transport");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        assert!(client.list_servers().await.unwrap().contains(&"lowlat".to_owned()));
        assert_eq!(client.info(&id).await.unwrap().links, 16);
        let report = remote::run(&client, &id, 200, true).await.unwrap();
        assert_eq!(report.steps, 200);
        assert_turned_onto_path(&report.states);

        let ordinary = Client::connect(&[&server.zenoh]).await.unwrap();
        assert_eq!(ordinary.pause(&id).await.unwrap().step, 200);
        client.delete(&id).await.unwrap();
    });
    // LowLatency does not fragment: a robot whose messages would not fit is refused, by name.
    let links = json!({"count": 1500, "length": 0.14, "mass": 0.6597, "semi_axes": [0.03, 0.05]});
    let (status, body) =
        server.request("POST", "/v1/sims", Some(&scenario_with("paper-case-1.json", json!({"links": links}))));
    assert_eq!(status, 422, "{body}");
    assert_eq!(body["field"], "links.count", "{body}");
    assert!(body["detail"].as_str().unwrap().contains("LowLatency"), "{body}");
    assert!(body["limit"].as_str().unwrap().contains("32768 bytes"), "{body}");
    let log = std::fs::read_to_string(&log_path).unwrap();
    let _ = std::fs::remove_file(&log_path);
    assert!(log.contains("Will use LowLatency transport"), "usmd did not negotiate LowLatency; its log:\n{log}");
}

/// Every public method of the Rust client against a real server, where no other test calls
/// it (the listing test below keeps it so).
#[test]
fn every_rust_client_method_works_against_a_real_server() {
    let server = Server::start("api", &[]);
    rt().block_on(async {
        let client = Client::connect(&[&server.zenoh]).await.unwrap().with_http(&server.http);
        assert_eq!(client.endpoints(), std::slice::from_ref(&server.zenoh));
        assert!(client.session().zid().to_string().len() > 4);
        let direct = client
            .create(&scenario_with("paper-case-1.json", json!({"mode": "direct", "clock": "lockstep"})))
            .await
            .unwrap()
            .id;
        let mut states = client.subscribe_state(&direct).await.unwrap();
        tokio::time::sleep(Duration::from_millis(300)).await;
        client.send_joints(&direct, usm_client::JointCommandKind::Setpoints, &[0.01; 15]).await.unwrap();
        let s = states.recv().await.unwrap();
        assert_eq!(s.step, 1);
        client
            .send_actuation(&direct, &[1.0, 0.0, 0.0], usm_client::JointCommandKind::Torques, &[0.0; 15])
            .await
            .unwrap();
        let s = states.recv().await.unwrap();
        assert_eq!((s.step, s.effector_forces[0]), (2, 1.0));
        // The remote stack's one step, by hand.
        let info = client.info(&direct).await.unwrap();
        let mut stack = remote::RemoteStack::from_info(&info).unwrap();
        match stack.command_for(info.state.as_ref().unwrap()).unwrap() {
            remote::RemoteCommand::Actuation { forces_n, joint_values, .. } => {
                assert_eq!((forces_n.len(), joint_values.len()), (3, 15));
            }
            other => panic!("{other:?}"),
        }

        let wrench = client
            .create(&scenario_with("paper-case-1.json", json!({"mode": "wrench", "clock": "lockstep"})))
            .await
            .unwrap()
            .id;
        let mut ws = client.subscribe_state(&wrench).await.unwrap();
        tokio::time::sleep(Duration::from_millis(300)).await;
        client.send_wrench(&wrench, [10.0, 0.0, 0.0]).await.unwrap();
        assert_eq!(ws.recv().await.unwrap().step, 1);
        client.check(&wrench).unwrap();

        let live = client.create(&scenario_text("paper-case-2.json")).await.unwrap().id;
        let ctl = v1::ControlRequest { action: v1::ControlAction::Pause as i32, ..Default::default() };
        assert_eq!(client.control(&live, ctl).await.unwrap().status, v1::SimStatus::Paused as i32);
        assert_eq!(client.set_real_time_factor(&live, 2.0).await.unwrap().real_time_factor, 2.0);
        assert_eq!(client.resume(&live).await.unwrap().status, v1::SimStatus::Running as i32);
        for id in [direct, wrench, live] {
            client.delete(&id).await.unwrap();
        }
        client.close().await;
    });
}

/// The Rust client's public API, listed from its source: each method must be called by a
/// test somewhere (e2e or the CLI's), so that none is added untested.
#[test]
fn every_public_rust_client_method_is_called_by_a_test() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let read = |p: &str| std::fs::read_to_string(root.join(p)).unwrap();
    let mut tests = String::new();
    for dir in ["server/tests/e2e", "client-rs/tests"] {
        for e in std::fs::read_dir(root.join(dir)).unwrap() {
            tests.push_str(&std::fs::read_to_string(e.unwrap().path()).unwrap());
        }
    }
    let mut missing = Vec::new();
    for src in ["client-rs/src/lib.rs", "client-rs/src/remote.rs"] {
        for line in read(src).lines() {
            let line = line.trim_start();
            let Some(rest) = line.strip_prefix("pub fn ").or_else(|| line.strip_prefix("pub async fn ")) else {
                continue;
            };
            let name: String = rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
            if !tests.contains(&format!(".{name}(")) && !tests.contains(&format!("::{name}(")) {
                missing.push(format!("{src}: {name}"));
            }
        }
    }
    assert!(missing.is_empty(), "public methods no test calls: {missing:?}");
}
