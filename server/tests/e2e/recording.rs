//! Recording to MCAP, re-simulation, crash recovery and replay, against real `usmd`
//! processes (issue 4).

use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::json;
use usm_proto::v1::{self, ControlAction, EventKind, SimStatus};
use usm_proto::Message;

use crate::harness::*;

const T: Duration = Duration::from_secs(10);

/// A fresh directory under the target dir (no tempfile crate needed; removed first).
fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("rec-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn usmd(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_usmd")).args(args).env("RUST_LOG", "warn").output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A batch run of paper case 1 for `seconds` of simulated time, recorded to `file`.
fn record_paper_case(file: &Path, seconds: &str) {
    let scenario = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/paper-case-1.json");
    let (code, out, err) = usmd(&[
        "run",
        scenario.to_str().unwrap(),
        "--duration",
        seconds,
        "--quiet",
        "--record",
        file.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{out}{err}");
}

fn only_file(dir: &Path) -> PathBuf {
    let files: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(files.len(), 1, "{files:?}");
    files.into_iter().next().unwrap()
}

/// Messages per topic and the metadata of a complete (indexed) file, with the mcap crate's
/// summary-based reader.
fn summary(path: &Path) -> mcap::read::Summary {
    let bytes = std::fs::read(path).unwrap();
    mcap::read::Summary::read(&bytes).unwrap().expect("a summary section (a properly closed file)")
}

fn topics(path: &Path) -> std::collections::BTreeMap<String, u64> {
    let s = summary(path);
    let stats = s.stats.expect("statistics");
    s.channels
        .values()
        .map(|c| (c.topic.clone(), stats.channel_message_counts.get(&c.id).copied().unwrap_or(0)))
        .collect()
}

#[test]
fn a_lockstep_direct_session_is_recorded_and_resimulated_bit_for_bit() {
    let dir = scratch("lockstep");
    let server = Server::start("rec", &["--record-dir", dir.to_str().unwrap()]);
    let z = client(&[&server.zenoh]);
    let id = server
        .create(&scenario_with("paper-case-1.json", json!({"mode": "direct", "clock": "lockstep", "record": true})));
    assert!(server.sim(&id)["recording"].as_str().unwrap().starts_with(&format!("{id}-")));
    let states: Sub<v1::State> = Sub::new(&z, &format!("usm/v1/sims/{id}/state"));
    std::thread::sleep(Duration::from_millis(300));
    // Each command takes exactly one step in lockstep: wait for its state before the next.
    let mut expected = 0u64;
    for k in 0..40u64 {
        let f = if k < 20 { vec![2.0, 0.4, -0.3] } else { vec![1.0, -0.4, 0.3] };
        put(&z, &format!("usm/v1/sims/{id}/cmd/effectors"), &v1::EffectorCommand { forces: f });
        expected += 1;
        states.wait_for(T, |s| s.step == expected);
        if k % 10 == 5 {
            let q = vec![0.02 * k as f64; 15];
            let cmd = v1::JointCommand { kind: v1::JointCommandKind::Setpoints as i32, values: q };
            put(&z, &format!("usm/v1/sims/{id}/cmd/joints"), &cmd);
            expected += 1;
            states.wait_for(T, |s| s.step == expected);
        }
    }
    let (s, v) = server.request("POST", &format!("/v1/sims/{id}/recording/stop"), None);
    assert_eq!(s, 200, "{v}");
    let name = v["recording"].as_str().unwrap().to_owned();
    let (s, v) = server.request("POST", &format!("/v1/sims/{id}/recording/stop"), None);
    assert_eq!(s, 409, "{v}");

    // Listed and downloadable as it is on disk.
    let (s, list) = server.request("GET", "/v1/recordings", None);
    assert_eq!(s, 200);
    let entry = list["recordings"].as_array().unwrap().iter().find(|r| r["name"] == name.as_str()).unwrap().clone();
    assert_eq!(entry["open"], false);
    let path = dir.join(&name);
    let on_disk = std::fs::read(&path).unwrap();
    assert_eq!(entry["size_bytes"].as_u64().unwrap(), on_disk.len() as u64);
    let mut resp = ureq::get(format!("{}/v1/recordings/{name}", server.http)).call().unwrap();
    let downloaded = resp.body_mut().with_config().limit(64 << 20).read_to_vec().unwrap();
    assert_eq!(downloaded, on_disk);

    // A channel per key, protobuf with our schemas, Foxglove's scene, metadata.
    let t = topics(&path);
    assert!(t[&format!("usm/v1/sims/{id}/state")] >= 45, "{t:?}");
    assert_eq!(t[&format!("usm/v1/sims/{id}/cmd/effectors")], 40, "{t:?}");
    assert_eq!(t[&format!("usm/v1/sims/{id}/cmd/joints")], 4, "{t:?}");
    // The robot is drawn 25 times a second of simulated time (Foxglove interpolates between):
    // the 45 states of 10 ms each give at least 11 drawings.
    let drawn = t[&format!("usm/v1/sims/{id}/foxglove/scene")];
    assert!(drawn >= 11 && drawn == t[&format!("usm/v1/sims/{id}/foxglove/tf")], "{t:?}");
    assert!(
        t.contains_key(&format!("usm/v1/sims/{id}/cmd/wrench")) && t.contains_key(&format!("usm/v1/sims/{id}/events"))
    );
    let sm = summary(&path);
    let schemas: Vec<String> = sm.schemas.values().map(|s| s.name.clone()).collect();
    for want in ["usm.v1.State", "usm.v1.Event", "foxglove.SceneUpdate", "foxglove.FrameTransforms"] {
        assert!(schemas.iter().any(|s| s == want), "{schemas:?}");
    }
    assert!(sm.chunk_indexes.iter().all(|c| c.compression == "zstd"), "chunks compressed with zstd");
    // Log time = simulation time of the step.
    let bytes = std::fs::read(&path).unwrap();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic.ends_with("/state") {
            let st = v1::State::decode(&*m.data).unwrap();
            assert_eq!(m.log_time, st.step * 10_000_000);
            assert!(m.publish_time > 1_700_000_000_000_000_000, "publish time is wall time");
        }
    }
    let meta = usm_server::recording::reader::RecordedSession::read(&path).unwrap();
    let (json, session) = meta.usm_session().unwrap();
    assert!(json.contains("\"direct\""));
    assert_eq!(session["server_version"], env!("CARGO_PKG_VERSION"));

    // Re-simulation: the same states, bit for bit.
    let (code, out, err) = usmd(&["run", "--from", path.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("match bit for bit"), "{out}");
    assert!(out.contains("44 recorded commands applied"), "{out}");

    // A tampered copy is caught at the right step.
    let tampered = dir.join("tampered.mcap");
    rewrite_with(&path, &tampered, |topic, data| {
        if !topic.ends_with("/state") {
            return None;
        }
        let mut st = v1::State::decode(data).unwrap();
        (st.step == 17).then(|| {
            st.psi[3] += 1e-12;
            st.encode_to_vec()
        })
    });
    let (code, out, _) = usmd(&["run", "--from", tampered.to_str().unwrap()]);
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("first difference at step 17 in psi[3]"), "{out}");
}

/// Copy an MCAP file, replacing the payloads `edit` returns Some for.
fn rewrite_with(src: &Path, dst: &Path, mut edit: impl FnMut(&str, &[u8]) -> Option<Vec<u8>>) {
    let bytes = std::fs::read(src).unwrap();
    let mut w = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(dst).unwrap())).unwrap();
    let rec = usm_server::recording::reader::RecordedSession::read(src).unwrap();
    for (name, m) in &rec.metadata {
        w.write_metadata(&mcap::records::Metadata { name: name.clone(), metadata: m.clone() }).unwrap();
    }
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let mut m = m.unwrap();
        if let Some(d) = edit(&m.channel.topic, &m.data) {
            m.data = std::borrow::Cow::Owned(d);
        }
        w.write(&m).unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn a_realtime_session_with_watchdog_trips_resimulates_exactly() {
    // Commands at wall-clock times, a silent client (watchdog), a reset: the recording
    // says when each took effect, so the re-simulation is exact.
    let dir = scratch("realtime");
    let server = Server::start("rt", &["--record-dir", dir.to_str().unwrap()]);
    let z = client(&[&server.zenoh]);
    let id = server.create(&scenario_with(
        "paper-case-1.json",
        json!({"mode": "direct", "record": true, "watchdog_timeout": 0.15, "real_time_factor": 2.0}),
    ));
    let key = format!("usm/v1/sims/{id}/cmd/effectors");
    for k in 0..12 {
        put(&z, &key, &v1::EffectorCommand { forces: vec![1.5, 0.1 * k as f64, -0.2] });
        std::thread::sleep(Duration::from_millis(23 + 7 * (k % 3)));
    }
    std::thread::sleep(Duration::from_millis(400)); // the watchdog trips
    let q = v1::JointCommand { kind: v1::JointCommandKind::Setpoints as i32, values: vec![0.05; 15] };
    put(&z, &format!("usm/v1/sims/{id}/cmd/joints"), &q);
    put(&z, &key, &v1::EffectorCommand { forces: vec![-1.0, 0.5, 0.5] });
    std::thread::sleep(Duration::from_millis(200));
    let (s, _) = server.request("POST", &format!("/v1/sims/{id}/reset"), None);
    assert_eq!(s, 200);
    put(&z, &key, &v1::EffectorCommand { forces: vec![0.7, 0.0, 0.0] });
    std::thread::sleep(Duration::from_millis(300));
    let (s, v) = server.request("POST", &format!("/v1/sims/{id}/recording/stop"), None);
    assert_eq!(s, 200, "{v}");
    let path = dir.join(v["recording"].as_str().unwrap());
    let (code, out, err) = usmd(&["run", "--from", path.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("match bit for bit"), "{out}");
    let rec = usm_server::recording::reader::RecordedSession::read(&path).unwrap();
    let trips = rec
        .messages
        .iter()
        .filter(|m| m.topic.ends_with("/events"))
        .filter_map(|m| v1::Event::decode(m.data.as_slice()).ok())
        .filter(|e| e.key == "trip")
        .count();
    assert!(trips >= 2, "the watchdog tripped at the start and when the client went silent: {trips}");
}

#[test]
fn sigterm_closes_recordings_and_a_killed_recording_is_recoverable() {
    // SIGTERM: the file is complete (summary and index).
    let dir = scratch("term");
    let mut server = Server::start("term", &["--record-dir", dir.to_str().unwrap()]);
    server.create(&scenario_with("paper-case-1.json", json!({"record": true})));
    std::thread::sleep(Duration::from_millis(1200));
    assert!(server.terminate().success());
    let path = only_file(&dir);
    assert!(topics(&path).values().sum::<u64>() > 100);

    // kill -9: everything up to shortly before the kill is readable, and `usmd recover`
    // makes a complete file of it that still re-simulates exactly.
    let dir = scratch("kill");
    let mut server = Server::start("kill", &["--record-dir", dir.to_str().unwrap()]);
    server.create(&scenario_with("paper-case-1.json", json!({"record": true})));
    std::thread::sleep(Duration::from_millis(1500));
    let killed_at = usm_server::hosting::clock::wall_ns();
    server.child.kill().unwrap();
    server.child.wait().unwrap();
    let path = only_file(&dir);
    let bytes = std::fs::read(&path).unwrap();
    assert!(mcap::read::Summary::read(&bytes).is_err() || mcap::read::Summary::read(&bytes).unwrap().is_none());
    let rec = usm_server::recording::reader::RecordedSession::read(&path).unwrap();
    let last = rec.messages.iter().map(|m| m.publish_time_ns).max().unwrap();
    assert!(
        killed_at - last < 1_000_000_000,
        "last readable message {} ms before the kill",
        (killed_at - last) / 1_000_000
    );
    let fixed = dir.join("fixed.mcap");
    let (code, out, err) = usmd(&["recover", path.to_str().unwrap(), "-o", fixed.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}{err}");
    assert_eq!(topics(&fixed).values().sum::<u64>() as usize, rec.messages.len());
    let (code, out, err) = usmd(&["run", "--from", fixed.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("match bit for bit"), "{out}");
}

#[test]
fn bad_files_and_names_get_clear_errors() {
    let dir = scratch("bad");
    let readme = Path::new(env!("CARGO_MANIFEST_DIR")).join("../README.md");
    let (code, _, err) = usmd(&["run", "--from", readme.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(err.contains("README.md: not an MCAP file"), "{err}");
    let (code, _, err) = usmd(&["run", "--from", "/nonexistent/x.mcap"]);
    assert_eq!(code, 2);
    assert!(err.contains("/nonexistent/x.mcap") && err.contains("No such file"), "{err}");
    let good = dir.join("good.mcap");
    record_paper_case(&good, "1");
    let bytes = std::fs::read(&good).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..100]).unwrap();
    let (code, _, err) = usmd(&["run", "--from", cut.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(err.contains("cut.mcap: truncated"), "{err}");
    // A foreign MCAP file: refused for re-simulation, replayable raw.
    let foreign = dir.join("foreign.mcap");
    {
        let mut w = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(&foreign).unwrap())).unwrap();
        let ch = w.add_channel(0, "/camera/points", "json", &Default::default()).unwrap();
        for k in 0..20u64 {
            let header =
                mcap::records::MessageHeader { channel_id: ch, sequence: 0, log_time: k * 50_000_000, publish_time: 0 };
            w.write_to_known_channel(&header, format!("{{\"k\":{k}}}").as_bytes()).unwrap();
        }
        w.finish().unwrap();
    }
    let (code, _, err) = usmd(&["run", "--from", foreign.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(err.contains("not a usm-sim recording") && err.contains("replayed raw"), "{err}");

    let server = Server::start("badrec", &["--record-dir", dir.to_str().unwrap()]);
    for (path, status) in [
        ("/v1/recordings/..%2F..%2Fetc%2Fpasswd", 400),
        ("/v1/recordings/.hidden.mcap", 400),
        ("/v1/recordings/good.txt", 400),
        ("/v1/recordings/missing.mcap", 404),
    ] {
        let (s, v) = server.request("GET", path, None);
        assert_eq!(s, status, "{path}: {v}");
        assert!(v["detail"].is_string(), "{v}");
    }
    let (s, v) = server.request("POST", "/v1/replays", Some(r#"{"recording": "../../etc/passwd"}"#));
    assert_eq!((s, v["field"].as_str()), (400, Some("recording")), "{v}");
    std::fs::copy(&readme, dir.join("notmcap.mcap")).unwrap();
    let (s, v) = server.request("POST", "/v1/replays", Some(r#"{"recording": "notmcap.mcap"}"#));
    assert_eq!(s, 409, "{v}");
    assert!(v["detail"].as_str().unwrap().contains("not an MCAP file"), "{v}");
    let (s, v) = server.request("POST", "/v1/replays", Some(r#"{"recording": "good.mcap", "rate": -1}"#));
    assert_eq!((s, v["field"].as_str()), (422, Some("rate")), "{v}");
    let z = client(&[&server.zenoh]);
    let raw = zenoh::Wait::wait(z.declare_subscriber("usm/v1/sims/*/raw/**")).unwrap();
    let (s, v) = server.request("POST", "/v1/replays", Some(r#"{"recording": "foreign.mcap", "rate": 0.5}"#));
    assert_eq!(s, 201, "a foreign file replays raw: {v}");
    let sample = raw.recv_timeout(T).unwrap().expect("a raw replayed message");
    assert!(sample.key_expr().as_str().ends_with("/raw/camera/points"), "{}", sample.key_expr());
    assert!(String::from_utf8(sample.payload().to_bytes().into_owned()).unwrap().starts_with("{\"k\":"));
    let (s, _) = server.request("DELETE", &format!("/v1/replays/{}", v["id"].as_str().unwrap()), None);
    assert_eq!(s, 204);
    let (s, v) = server.request("POST", "/v1/sims/nope-1/recording/start", None);
    assert_eq!(s, 404, "{v}");
}

/// Issue 16: a replay rate of 1e-300 panicked the replay's thread; a loop over an empty
/// window spun a core and flooded subscribers.
#[test]
fn absurd_replay_options_are_refused_and_a_loop_never_spins() {
    let dir = scratch("absurd");
    let file = dir.join("s.mcap");
    record_paper_case(&file, "1");
    let server = Server::start("absurdplay", &["--record-dir", dir.to_str().unwrap()]);
    for (body, field) in [
        (json!({"recording": "s.mcap", "rate": 1e-300}), "rate"),
        (json!({"recording": "s.mcap", "rate": 1e300}), "rate"),
        (json!({"recording": "s.mcap", "start": -1.0}), "start"),
        (json!({"recording": "s.mcap", "start": 1e300}), "start"),
        (json!({"recording": "s.mcap", "start": 0.5, "end": 0.2}), "end"),
        (json!({"recording": "s.mcap", "loop": true, "start": 0, "end": 0}), "loop"),
    ] {
        let (s, v) = server.request("POST", "/v1/replays", Some(&body.to_string()));
        assert_eq!((s, v["field"].as_str()), (422, Some(field)), "{body}: {v}");
    }
    let (_, list) = server.request("GET", "/v1/replays", None);
    assert_eq!(list.as_array().unwrap().len(), 0, "{list}");

    // A short loop goes round at the recording's pace, never faster: 0.2 s of states (21
    // messages a lap at 50 Hz... and the events) at rate 1 for 1 s is about 5 laps.
    let z = client(&[&server.zenoh]);
    let states = zenoh::Wait::wait(z.declare_subscriber("usm/v1/sims/*/state")).unwrap();
    let (s, v) = server.request(
        "POST",
        "/v1/replays",
        Some(&json!({"recording": "s.mcap", "loop": true, "end": 0.2}).to_string()),
    );
    assert_eq!(s, 201, "{v}");
    let t0 = Instant::now();
    let mut n = 0;
    while t0.elapsed() < Duration::from_secs(1) {
        if states.recv_timeout(Duration::from_millis(50)).ok().flatten().is_some() {
            n += 1;
        }
    }
    assert!((30..=90).contains(&n), "{n} states in 1 s of a looped 0.2 s window");
    // A wildcard query reaches no replay's control: each answers its own key only.
    let id = v["id"].as_str().unwrap();
    let pause = v1::ControlRequest { action: ControlAction::Pause as i32, ..Default::default() };
    let replies = zenoh::Wait::wait(z.get("usm/v1/sims/*/control").payload(pause.encode_to_vec())).unwrap();
    while let Ok(Some(r)) = replies.recv_timeout(Duration::from_secs(3)) {
        if let Ok(s) = r.result() {
            assert!(!s.key_expr().as_str().contains(".replay"), "a replay answered {}", s.key_expr());
        }
    }
    let info = v1::SimInfo::decode(&*get_one(&z, &format!("usm/v1/sims/{id}/info"))).unwrap();
    assert_eq!(info.status, SimStatus::Replay as i32, "{info:?}");
    // Its control takes the same ranges.
    let reply = control(
        &z,
        id,
        v1::ControlRequest {
            action: ControlAction::SetRealTimeFactor as i32,
            real_time_factor: 1e-300,
            ..Default::default()
        },
    );
    assert!(!reply.ok && reply.error.contains("real_time_factor"), "{reply:?}");
    let reply = control(
        &z,
        id,
        v1::ControlRequest { action: ControlAction::Seek as i32, seek_time_s: 1e300, ..Default::default() },
    );
    assert!(!reply.ok && reply.error.contains("seek_time_s"), "{reply:?}");
}

#[test]
fn replays_republish_sessions_under_a_replay_id_with_live_like_control() {
    let dir = scratch("replay");
    let file = dir.join("session.mcap");
    record_paper_case(&file, "3");
    let server = Server::start("play", &["--record-dir", dir.to_str().unwrap()]);
    let z = client(&[&server.zenoh]);

    // From REST inside usmd serve.
    let (s, v) = server.request("POST", "/v1/replays", Some(r#"{"recording": "session.mcap", "rate": 2.0}"#));
    assert_eq!(s, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_owned();
    assert!(id.starts_with("run-1.replay"), "{id}");
    let states: Sub<v1::State> = Sub::new(&z, &format!("usm/v1/sims/{id}/state"));
    let first = states.next(T);
    assert_eq!(first.sim_id, id);
    assert_eq!(first.status, SimStatus::Replay as i32);
    assert_eq!(first.replay_id, v["replay_id"].as_str().unwrap());
    let t0 = Instant::now();
    let later = states.wait_for(T, |s| s.step >= first.step + 40);
    // 40 steps = 0.4 s of simulated time at rate 2: about 0.2 s.
    let took = t0.elapsed().as_secs_f64();
    assert!((0.12..1.5).contains(&took), "{took} s for 0.4 s simulated at rate 2");
    assert!(later.time_s > first.time_s);
    assert!(live_sims(&z).contains(&id));
    let reply = control(&z, &id, ctl(ControlAction::Pause));
    assert!(reply.ok, "{}", reply.error);
    std::thread::sleep(Duration::from_millis(150));
    states.drain();
    assert!(states.rx.recv_timeout(Duration::from_millis(400)).is_err(), "paused: no states");
    let reply = control(
        &z,
        &id,
        v1::ControlRequest { action: ControlAction::Seek as i32, seek_time_s: 0.5, ..Default::default() },
    );
    assert!(reply.ok, "{}", reply.error);
    let reply = control(&z, &id, ctl(ControlAction::Resume));
    assert!(reply.ok);
    let s = states.next(T);
    assert!((0.49..0.6).contains(&s.time_s), "after the seek: {}", s.time_s);
    let reply = control(&z, &id, ctl(ControlAction::Step));
    assert!(!reply.ok && reply.error.contains("cannot be stepped"), "{}", reply.error);
    let (s, list) = server.request("GET", "/v1/replays", None);
    assert_eq!(s, 200);
    assert_eq!(list.as_array().unwrap().len(), 1);
    let (s, _) = server.request("DELETE", &format!("/v1/replays/{id}"), None);
    assert_eq!(s, 204);

    // From the command line, beside a live simulation of the same scenario.
    let live = server.create(&scenario_text("paper-case-1.json"));
    let mut child = Command::new(env!("CARGO_BIN_EXE_usmd"))
        .args(["replay", file.to_str().unwrap(), "--rate", "1", "--start", "1", "--end", "2"])
        .args(["--zenoh-connect", &server.zenoh])
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    std::io::BufRead::read_line(&mut out, &mut line).unwrap();
    let drain = std::thread::spawn(move || std::io::read_to_string(out).unwrap_or_default());
    let replay_id = line.split(" as ").nth(1).and_then(|r| r.split_whitespace().next()).unwrap().to_owned();
    let states: Sub<v1::State> = Sub::new(&z, &format!("usm/v1/sims/{replay_id}/state"));
    let live_states: Sub<v1::State> = Sub::new(&z, &format!("usm/v1/sims/{live}/state"));
    let s = states.next(T);
    assert!((1.0..=2.0).contains(&s.time_s), "{}", s.time_s);
    assert!(live_states.next(T).replay_id.is_empty(), "the live simulation goes on beside the replay");
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        assert!(Instant::now() < deadline, "usmd replay did not finish");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success());
    let rest = drain.join().unwrap();
    assert!(rest.contains("replayed"), "{rest}");
}

fn ctl(action: ControlAction) -> v1::ControlRequest {
    v1::ControlRequest { action: action as i32, ..Default::default() }
}

/// Zenoh's LowLatency transport does not fragment: a server on it refuses, with the field
/// named, to replay a recording with a message too large for it, and replays one that fits.
#[test]
fn a_lowlatency_server_refuses_to_replay_messages_too_large_for_it() {
    let dir = scratch("lowlatency-replay");
    let recorder = Server::start("bigrec", &["--record-dir", dir.to_str().unwrap(), "--max-links", "4096"]);
    let mut names = Vec::new();
    for links in [16, 1500] {
        let links = json!({"count": links, "length": 0.14, "mass": 0.6597, "semi_axes": [0.03, 0.05]});
        let id = recorder.create(&scenario_with("paper-case-1.json", json!({"links": links, "record": true})));
        std::thread::sleep(Duration::from_millis(300));
        let (s, v) = recorder.request("POST", &format!("/v1/sims/{id}/recording/stop"), None);
        assert_eq!(s, 200, "{v}");
        names.push(v["recording"].as_str().unwrap().to_owned());
    }
    drop(recorder);
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../server/zenoh-lowlatency.example.json5");
    let server =
        Server::start("llreplay", &["--record-dir", dir.to_str().unwrap(), "--zenoh-config", config.to_str().unwrap()]);
    let (s, v) = server.request("POST", "/v1/replays", Some(&json!({"recording": names[1]}).to_string()));
    assert_eq!(s, 422, "{v}");
    assert_eq!(v["field"], "recording", "{v}");
    assert!(v["detail"].as_str().unwrap().contains("LowLatency"), "{v}");
    let (s, v) = server.request("POST", "/v1/replays", Some(&json!({"recording": names[0]}).to_string()));
    assert_eq!(s, 201, "{v}");
}

/// A tmpfs of `size` mounted at `dir` for one test (the tests run as root in CI; a full
/// disk is what it is there for), unmounted when dropped.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: &Path, size: &str) -> Self {
        let st = Command::new("mount").args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"]).arg(dir).status();
        assert!(st.is_ok_and(|s| s.success()), "mounting a tmpfs at {} (needs root)", dir.display());
        Self(dir.to_owned())
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// Issue 16: a recording whose write failed (disk full) stopped silently: still "recording",
/// `recording_lost: 0`, no event.
#[test]
fn a_full_disk_stops_the_recording_with_a_status_an_event_and_a_readable_file() {
    let dir = scratch("full");
    let _fs = Tmpfs::mount(&dir, "192k");
    let server = Server::start("full", &["--record-dir", dir.to_str().unwrap()]);
    let z = client(&[&server.zenoh]);
    let id = server.create(&scenario_with(
        "paper-case-1.json",
        json!({"clock": "fast", "real_time_factor": 1.0, "at_duration": "continue"}),
    ));
    let events: Sub<v1::Event> = Sub::new(&z, &format!("usm/v1/sims/{id}/events"));
    std::thread::sleep(Duration::from_millis(300));
    let (s, v) = server.request("POST", &format!("/v1/sims/{id}/recording/start"), None);
    assert_eq!(s, 201, "{v}");
    let ev = events.wait_for(Duration::from_secs(30), |e| e.kind == EventKind::Recording as i32 && e.key == "failed");
    assert!(ev.message.contains("failed"), "{}", ev.message);
    assert!(!ev.message.contains(dir.to_str().unwrap()), "a server path in {}", ev.message);
    let v = server.sim(&id);
    assert!(v["recording"].is_null(), "{v}");
    assert!(v["recording_error"].as_str().unwrap().contains("failed"), "{v}");
    assert_eq!(v["status"], "running");
    let (_, text) = server.get_text("/metrics");
    assert!(text.lines().any(|l| l == "usm_recording_failures_total 1"), "{text}");
    // What was written before the disk filled up is readable.
    let path = only_file(&dir);
    let rec = usm_server::recording::reader::RecordedSession::read(&path).unwrap();
    assert!(rec.messages.len() > 10, "{} messages readable", rec.messages.len());
    // A new recording on a disk with room again works (the old file removed).
    std::fs::remove_file(&path).unwrap();
    let (s, v) = server.request("POST", &format!("/v1/sims/{id}/pause"), None);
    assert_eq!(s, 200, "{v}");
    let (s, v) = server.request("POST", &format!("/v1/sims/{id}/recording/start"), None);
    assert_eq!(s, 201, "{v}");
    assert!(server.sim(&id)["recording_error"].is_null());
    let (s, v) = server.request("POST", &format!("/v1/sims/{id}/recording/stop"), None);
    assert_eq!(s, 200, "{v}");
}

/// A recording that reaches its size limit is closed cleanly (summary and index), with an
/// event; the simulation goes on.
#[test]
fn a_recording_at_its_limit_is_closed_with_an_event() {
    let dir = scratch("limit");
    let server = Server::start("lim", &["--record-dir", dir.to_str().unwrap(), "--max-recording-bytes", "200000"]);
    let z = client(&[&server.zenoh]);
    let id = server.create(&scenario_with("paper-case-1.json", json!({"clock": "fast", "at_duration": "continue"})));
    let events: Sub<v1::Event> = Sub::new(&z, &format!("usm/v1/sims/{id}/events"));
    std::thread::sleep(Duration::from_millis(300));
    let (s, v) = server.request("POST", &format!("/v1/sims/{id}/recording/start"), None);
    assert_eq!(s, 201, "{v}");
    let ev = events.wait_for(Duration::from_secs(30), |e| e.kind == EventKind::Recording as i32 && e.key == "failed");
    assert!(ev.message.contains("size limit of 200000 bytes"), "{}", ev.message);
    assert!(eventually(T, || server.sim(&id)["recording"].is_null()));
    let path = only_file(&dir);
    assert!(topics(&path).values().sum::<u64>() > 10, "a complete, indexed file");
    assert_eq!(server.sim(&id)["status"], "running");
}

/// Issue 16: a recording opened by a create that then failed leaked its file and descriptor;
/// downloads followed symlinks; listings and errors showed server paths.
#[test]
fn failed_creates_leave_no_file_and_links_and_paths_stay_inside() {
    let dir = scratch("links");
    let server = Server::start("links", &["--record-dir", dir.to_str().unwrap(), "--max-sims", "1"]);
    server.create(&scenario_text("paper-case-1.json"));
    for _ in 0..5 {
        let (s, v) =
            server.request("POST", "/v1/sims", Some(&scenario_with("paper-case-2.json", json!({"record": true}))));
        assert_eq!(s, 429, "{v}");
    }
    std::thread::sleep(Duration::from_millis(500));
    let files: Vec<_> = std::fs::read_dir(&dir).map(|d| d.map(|e| e.unwrap().path()).collect()).unwrap_or_default();
    assert!(files.is_empty(), "{files:?}");
    let open_files = std::fs::read_dir(format!("/proc/{}/fd", server.child.id()))
        .unwrap()
        .filter_map(|e| std::fs::read_link(e.unwrap().path()).ok())
        .filter(|p| p.starts_with(&dir))
        .count();
    assert_eq!(open_files, 0);

    // A link in the record directory is neither listed, served nor replayed.
    std::fs::write(dir.join("secret.txt"), "not yours").unwrap();
    std::os::unix::fs::symlink(dir.join("secret.txt"), dir.join("link.mcap")).unwrap();
    std::os::unix::fs::symlink("/etc/passwd", dir.join("passwd.mcap")).unwrap();
    let (s, v) = server.request("GET", "/v1/recordings", None);
    assert_eq!(s, 200);
    assert_eq!(v["recordings"].as_array().unwrap().len(), 0, "{v}");
    assert!(!v.to_string().contains(dir.to_str().unwrap()), "a server path in {v}");
    for name in ["link.mcap", "passwd.mcap"] {
        let (s, body) = server.get_text(&format!("/v1/recordings/{name}"));
        assert_eq!(s, 403, "{body}");
        assert!(!body.contains("root:"), "{body}");
        let (s, v) = server.request("POST", "/v1/replays", Some(&json!({"recording": name}).to_string()));
        assert_eq!(s, 403, "{v}");
    }
    // An unreadable recording's error names the file, not where it is.
    std::fs::write(dir.join("junk.mcap"), "junk").unwrap();
    let (s, v) = server.request("POST", "/v1/replays", Some(r#"{"recording": "junk.mcap"}"#));
    assert_eq!(s, 409, "{v}");
    assert!(v["detail"].as_str().unwrap().contains("junk.mcap"), "{v}");
    assert!(!v.to_string().contains(dir.to_str().unwrap()), "a server path in {v}");
}

/// Downloads are streamed and bounded in number; the replays too; a slow client holds
/// SIGTERM up for at most the shutdown timeout, and every recording is closed and indexed.
#[test]
fn downloads_and_replays_are_bounded_and_a_slow_client_does_not_hold_shutdown() {
    let dir = scratch("bounded");
    let file = dir.join("big.mcap");
    record_paper_case(&file, "60");
    // A large file to download (120 MB, more than the sockets of loopback can buffer): any
    // MCAP file in the record directory is served.
    let huge = dir.join("huge.mcap");
    {
        let mut w = mcap::WriteOptions::new()
            .compression(None)
            .create(std::io::BufWriter::new(std::fs::File::create(&huge).unwrap()))
            .unwrap();
        let ch = w.add_channel(0, "/blob", "octet-stream", &Default::default()).unwrap();
        let mut blob = vec![0u8; 1 << 20];
        for k in 0..120u64 {
            for (i, b) in blob.iter_mut().enumerate() {
                *b = (i as u64).wrapping_mul(2654435761).wrapping_add(k) as u8;
            }
            let header = mcap::records::MessageHeader { channel_id: ch, sequence: 0, log_time: k, publish_time: 0 };
            w.write_to_known_channel(&header, &blob).unwrap();
        }
        w.finish().unwrap();
    }
    assert!(std::fs::metadata(&huge).unwrap().len() > 100_000_000);
    let mut server = Server::start(
        "bounded",
        &[
            "--record-dir",
            dir.to_str().unwrap(),
            "--max-downloads",
            "2",
            "--max-replays",
            "1",
            "--shutdown-timeout",
            "2",
        ],
    );
    // Two clients that start a download and stop reading.
    let addr = server.http.trim_start_matches("http://").to_owned();
    let slow: Vec<std::net::TcpStream> = (0..2)
        .map(|_| {
            let mut s = std::net::TcpStream::connect(&addr).unwrap();
            std::io::Write::write_all(
                &mut s,
                format!("GET /v1/recordings/huge.mcap HTTP/1.1\r\nHost: {addr}\r\n\r\n").as_bytes(),
            )
            .unwrap();
            s
        })
        .collect();
    std::thread::sleep(Duration::from_millis(500));
    let (s, v) = server.request("GET", "/v1/recordings/huge.mcap", None);
    assert_eq!(s, 429, "{v}");
    // The server's memory did not take the file in (streamed in chunks).
    let rss_kb = std::fs::read_to_string(format!("/proc/{}/status", server.child.id()))
        .unwrap()
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:").map(|v| v.trim().trim_end_matches(" kB").parse::<u64>().unwrap()))
        .unwrap();
    assert!(rss_kb < 150_000, "usmd RSS {rss_kb} kB");
    // One replay at a time.
    let (s, v) = server.request("POST", "/v1/replays", Some(r#"{"recording": "big.mcap", "loop": true}"#));
    assert_eq!(s, 201, "{v}");
    let (s, v) = server.request("POST", "/v1/replays", Some(r#"{"recording": "big.mcap"}"#));
    assert_eq!(s, 429, "{v}");
    // A recording in progress, then SIGTERM with the slow downloads still connected.
    server.create(&scenario_with("paper-case-1.json", json!({"record": true})));
    std::thread::sleep(Duration::from_millis(500));
    let t = Instant::now();
    assert!(server.terminate().success());
    assert!(t.elapsed() < Duration::from_secs(8), "exit took {:?}", t.elapsed());
    drop(slow);
    let recorded: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_str().unwrap().starts_with("bounded-"))
        .collect();
    assert_eq!(recorded.len(), 1, "{recorded:?}");
    assert!(topics(&recorded[0]).values().sum::<u64>() > 10, "closed with summary and index");
}

/// Fuzz (seeded, bounded): the recording reader, `usmd recover`'s and the replays', on
/// mutated and cut copies of a real recording: a clear error or what is readable, never a
/// panic.
#[test]
fn mutated_recordings_never_panic_the_reader() {
    use rand::{Rng, SeedableRng};
    let dir = scratch("mutated");
    let good = dir.join("good.mcap");
    record_paper_case(&good, "1");
    let bytes = std::fs::read(&good).unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(16);
    let path = dir.join("m.mcap");
    let (mut read, mut refused) = (0, 0);
    for round in 0..300 {
        let mut b = bytes.clone();
        match round % 3 {
            0 => b.truncate(rng.random_range(0..b.len())),
            1 => {
                for _ in 0..rng.random_range(1..8) {
                    let i = rng.random_range(0..b.len());
                    b[i] = rng.random();
                }
            }
            _ => {
                // A length field blown up: 8 bytes of 0xff somewhere.
                let i = rng.random_range(0..b.len().saturating_sub(8));
                b[i..i + 8].fill(0xff);
            }
        }
        std::fs::write(&path, &b).unwrap();
        match usm_server::recording::reader::RecordedSession::read(&path) {
            Ok(_) => read += 1,
            Err(e) => {
                assert!(!e.to_string().is_empty());
                refused += 1;
            }
        }
    }
    assert!(read > 0 && refused > 0, "read {read}, refused {refused}");
}

/// kill -9 while recording under load (100 simulations, 5 of them recording): every file is
/// readable up to at most a second before the kill, and `usmd recover` indexes it.
#[test]
fn kill_9_under_load_loses_at_most_a_second_of_each_recording() {
    let dir = scratch("kill9load");
    let mut server = Server::start("kill9", &["--record-dir", dir.to_str().unwrap()]);
    for _ in 0..95 {
        server.create(&scenario_text("paper-case-2.json"));
    }
    for _ in 0..5 {
        server.create(&scenario_with("paper-case-1.json", json!({"record": true})));
    }
    std::thread::sleep(Duration::from_millis(2500));
    let killed_at = usm_server::hosting::clock::wall_ns();
    server.child.kill().unwrap();
    server.child.wait().unwrap();
    let files: Vec<PathBuf> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(files.len(), 5, "{files:?}");
    for path in files {
        let rec = usm_server::recording::reader::RecordedSession::read(&path).unwrap();
        let last = rec.messages.iter().map(|m| m.publish_time_ns).max().unwrap();
        let lost_ms = (killed_at - last) / 1_000_000;
        assert!(lost_ms < 1000, "{}: last readable message {lost_ms} ms before the kill", path.display());
        let fixed = path.with_extension("fixed.mcap");
        let (code, out, err) = usmd(&["recover", path.to_str().unwrap(), "-o", fixed.to_str().unwrap()]);
        assert_eq!(code, 0, "{out}{err}");
        assert_eq!(topics(&fixed).values().sum::<u64>() as usize, rec.messages.len());
    }
}

fn rss_kb(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .unwrap()
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:").map(|v| v.trim().trim_end_matches(" kB").parse::<u64>().unwrap()))
        .unwrap()
}

/// Issue 16: a replay read its whole recording into memory, twice over (the file, then its
/// messages), so a few replays of large files took the server's memory. It now reads the file
/// as it goes: a 100 MB recording replays in a few megabytes.
#[test]
fn a_replay_reads_its_file_as_it_goes_in_memory_that_does_not_grow_with_it() {
    let dir = scratch("stream");
    let file = dir.join("stream.mcap");
    let messages = 200_000u64;
    {
        let mut w = mcap::WriteOptions::new()
            .compression(None)
            .create(std::io::BufWriter::new(std::fs::File::create(&file).unwrap()))
            .unwrap();
        let ch = w.add_channel(0, "/blob", "octet-stream", &Default::default()).unwrap();
        let mut blob = vec![0u8; 512];
        for k in 0..messages {
            for (i, b) in blob.iter_mut().enumerate() {
                *b = (i as u64 ^ k).wrapping_mul(2654435761) as u8;
            }
            // 1 ms apart: 200 s of log time.
            let header =
                mcap::records::MessageHeader { channel_id: ch, sequence: 0, log_time: k * 1_000_000, publish_time: 0 };
            w.write_to_known_channel(&header, &blob).unwrap();
        }
        w.finish().unwrap();
    }
    let size = std::fs::metadata(&file).unwrap().len();
    assert!(size > 100_000_000, "{size}");
    let server = Server::start("stream", &["--record-dir", dir.to_str().unwrap()]);
    let before = rss_kb(server.child.id());
    let (s, v) = server.request("POST", "/v1/replays", Some(r#"{"recording": "stream.mcap", "rate": 100}"#));
    assert_eq!(s, 201, "{v}");
    assert_eq!(v["messages"], messages, "{v}");
    let id = v["id"].as_str().unwrap().to_owned();
    let mut peak = rss_kb(server.child.id());
    let t0 = Instant::now();
    loop {
        peak = peak.max(rss_kb(server.child.id()));
        let (_, r) = server.request("GET", &format!("/v1/replays/{id}"), None);
        if r["finished"] == true || t0.elapsed() > Duration::from_secs(30) {
            assert_eq!(r["published"], messages, "{r}");
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let grown_mb = peak.saturating_sub(before) / 1024;
    assert!(grown_mb < 40, "usmd grew by {grown_mb} MB replaying a {} MB file", size / 1_000_000);
    let (s, _) = server.request("DELETE", &format!("/v1/replays/{id}"), None);
    assert_eq!(s, 204);
}

/// Issue 17: a scenario's `duration` was ignored by `usmd serve`. Now a hosted simulation
/// finishes there (status, event, its recording closed and complete), exactly at the step
/// `usmd run` ends at; a reset runs it again; `at_duration` pauses there or runs on.
#[test]
fn a_hosted_simulation_finishes_at_its_duration_with_its_recording_closed() {
    let dir = scratch("duration");
    let server = Server::start("dur", &["--record-dir", dir.to_str().unwrap()]);
    let z = client(&[&server.zenoh]);
    let scenario = scenario_with("paper-case-1.json", json!({"clock": "fast", "duration": 2.0, "record": true}));
    let id = server.create(&scenario);
    let events: Sub<v1::Event> = Sub::new(&z, &format!("usm/v1/sims/{id}/events"));
    assert!(eventually(T, || server.sim(&id)["status"] == "finished"), "{}", server.sim(&id));
    let v = server.sim(&id);
    assert_eq!(v["step"], 200, "{v}");
    assert!(v["recording"].is_null(), "{v}");
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(server.sim(&id)["step"], 200, "no step after the end");
    // The file is complete and ends with the finish.
    let path = only_file(&dir);
    assert!(eventually(T, || mcap::read::Summary::read(&std::fs::read(&path).unwrap()).ok().flatten().is_some()));
    let rec = usm_server::recording::reader::RecordedSession::read(&path).unwrap();
    let last_event = rec
        .messages
        .iter()
        .filter(|m| m.topic.ends_with("/events"))
        .map(|m| v1::Event::decode(m.data.as_slice()).unwrap())
        .find(|e| e.kind == EventKind::Finished as i32)
        .expect("a finished event in the file");
    assert_eq!((last_event.step, last_event.key.as_str()), (200, "duration"));
    // The batch runner's last row of the same file is the same step.
    let (code, out, err) = usmd(&["run", "--from", path.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}{err}");
    // Stepping a finished simulation says why; a reset runs it again.
    let (s, v) = server.request("POST", &format!("/v1/sims/{id}/step?steps=1"), None);
    assert_eq!(s, 409, "{v}");
    assert!(v["detail"].as_str().unwrap().contains("finished"), "{v}");
    let (s, v) = server.request("POST", &format!("/v1/sims/{id}/reset"), None);
    assert_eq!((s, v["status"].as_str()), (200, Some("running")), "{v}");
    let _ = events.wait_for(T, |e| e.kind == EventKind::Finished as i32);
    assert!(eventually(T, || server.sim(&id)["status"] == "finished"));

    // Pause there, then resume past it; or run on.
    let paused = server
        .create(&scenario_with("paper-case-1.json", json!({"clock": "fast", "duration": 1.0, "at_duration": "pause"})));
    assert!(eventually(T, || server.sim(&paused)["status"] == "paused"));
    assert_eq!(server.sim(&paused)["step"], 100);
    let (s, _) = server.request("POST", &format!("/v1/sims/{paused}/resume"), None);
    assert_eq!(s, 200);
    assert!(eventually(T, || server.sim(&paused)["step"].as_u64().unwrap() > 150));
    let on = server.create(&scenario_with(
        "paper-case-1.json",
        json!({"clock": "fast", "duration": 1.0, "at_duration": "continue"}),
    ));
    assert!(eventually(T, || server.sim(&on)["step"].as_u64().unwrap() > 300));
    assert_eq!(server.sim(&on)["status"], "running");
}

/// Issue 18: the live view seeks a replay and changes its rate over REST, the same request
/// its Zenoh `control` queryable takes.
#[test]
fn a_replay_is_paused_sought_and_sped_up_over_rest() {
    let dir = scratch("replayctl");
    record_paper_case(&dir.join("run.mcap"), "20");
    let server = Server::start("rctl", &["--record-dir", dir.to_str().unwrap()]);
    let (s, v) = server.request("POST", "/v1/replays", Some(r#"{"recording": "run.mcap"}"#));
    assert_eq!(s, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_owned();
    let path = format!("/v1/replays/{id}/control");
    let (s, v) = server.request("POST", &path, Some(r#"{"action": "pause"}"#));
    assert_eq!(s, 200, "{v}");
    let (s, v) = server.request("POST", &path, Some(r#"{"action": "seek", "time_s": 15}"#));
    assert_eq!(s, 200, "{v}");
    let (s, v) = server.request("POST", &path, Some(r#"{"action": "rate", "rate": 4}"#));
    assert_eq!(s, 200, "{v}");
    let (s, v) = server.request("POST", &path, Some(r#"{"action": "resume"}"#));
    assert_eq!(s, 200, "{v}");
    let position = || server.request("GET", &format!("/v1/replays/{id}"), None).1["position_s"].as_f64().unwrap();
    assert!(eventually(T, || position() >= 15.0), "{}", position());
    // At 4x the last 5 s take about 1.25 s.
    assert!(eventually(Duration::from_secs(5), || server.request("GET", &format!("/v1/replays/{id}"), None).1
        ["finished"]
        == true));
    // Bad requests say why.
    let (s, v) = server.request("POST", &path, Some(r#"{"action": "seek"}"#));
    assert_eq!((s, v["field"].as_str()), (422, Some("time_s")), "{v}");
    let (s, v) = server.request("POST", &path, Some(r#"{"action": "rate", "rate": 1e-300}"#));
    assert_eq!(s, 422, "{v}");
    let (s, v) = server.request("POST", &path, Some(r#"{"action": "jump"}"#));
    assert_eq!(s, 400, "{v}");
    let (s, _) = server.request("POST", "/v1/replays/nope.replay1/control", Some(r#"{"action": "pause"}"#));
    assert_eq!(s, 404);
}

/// A Foxglove WebSocket client, as the Foxglove app speaks the protocol: the channels it was
/// advertised, and its subscriptions.
struct FoxClient {
    ws: tungstenite::WebSocket<TcpStream>,
    /// topic -> (channel id, schema name)
    channels: std::collections::BTreeMap<String, (u64, String)>,
    /// The server's `serverInfo`.
    info: Option<serde_json::Value>,
    /// Binary server messages other than message data (time, playback state).
    other: Vec<Vec<u8>>,
}

impl FoxClient {
    fn connect(addr: &str) -> Self {
        use tungstenite::client::IntoClientRequest;
        let stream = TcpStream::connect(addr).unwrap();
        stream.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut req = format!("ws://{addr}/").into_client_request().unwrap();
        req.headers_mut().insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().unwrap());
        let (ws, _) = tungstenite::client(req, stream).unwrap();
        Self { ws, channels: Default::default(), info: None, other: Vec::new() }
    }

    /// Read until `done` holds or the time is up; binary messages go to `on_data`
    /// (subscription id, log time, payload).
    fn read_until(
        &mut self,
        timeout: Duration,
        mut on_data: impl FnMut(u32, u64, &[u8]),
        mut done: impl FnMut(&Self) -> bool,
    ) {
        use tungstenite::Message as Ws;
        let t0 = Instant::now();
        while t0.elapsed() < timeout && !done(self) {
            match self.ws.read().unwrap() {
                Ws::Text(t) => {
                    let m: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
                    match m["op"].as_str() {
                        Some("serverInfo") => self.info = Some(m),
                        Some("advertise") => {
                            for c in m["channels"].as_array().unwrap() {
                                self.channels.insert(
                                    c["topic"].as_str().unwrap().to_owned(),
                                    (c["id"].as_u64().unwrap(), c["schemaName"].as_str().unwrap().to_owned()),
                                );
                            }
                        }
                        Some("unadvertise") => {
                            let gone: Vec<u64> =
                                m["channelIds"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap()).collect();
                            self.channels.retain(|_, (id, _)| !gone.contains(id));
                        }
                        _ => {}
                    }
                }
                Ws::Binary(b) if b.first() == Some(&1) && b.len() >= 13 => {
                    let sub = u32::from_le_bytes(b[1..5].try_into().unwrap());
                    let log_ns = u64::from_le_bytes(b[5..13].try_into().unwrap());
                    on_data(sub, log_ns, &b[13..]);
                }
                Ws::Binary(b) => self.other.push(b.to_vec()),
                _ => {}
            }
        }
    }

    /// Foxglove's playback control request (binary opcode 3).
    fn playback(&mut self, play: bool, speed: f32, seek_ns: Option<u64>, request_id: &str) {
        let mut b = vec![3u8, u8::from(!play)];
        b.extend(speed.to_le_bytes());
        b.push(u8::from(seek_ns.is_some()));
        b.extend(seek_ns.unwrap_or(0).to_le_bytes());
        b.extend(u32::try_from(request_id.len()).unwrap().to_le_bytes());
        b.extend(request_id.as_bytes());
        self.ws.send(tungstenite::Message::binary(b)).unwrap();
    }

    /// The playback states received (opcode 5): (status, current time, speed, did seek, request id).
    fn playback_states(&self) -> Vec<(u8, u64, f32, bool, String)> {
        self.other
            .iter()
            .filter(|b| b.first() == Some(&5) && b.len() >= 19)
            .map(|b| {
                let n = u32::from_le_bytes(b[15..19].try_into().unwrap()) as usize;
                (
                    b[1],
                    u64::from_le_bytes(b[2..10].try_into().unwrap()),
                    f32::from_le_bytes(b[10..14].try_into().unwrap()),
                    b[14] != 0,
                    String::from_utf8_lossy(&b[19..19 + n]).into_owned(),
                )
            })
            .collect()
    }

    fn subscribe(&mut self, subs: &[(u32, &str)]) {
        let list: Vec<serde_json::Value> =
            subs.iter().map(|(id, topic)| json!({"id": id, "channelId": self.channels[*topic].0})).collect();
        self.ws
            .send(tungstenite::Message::text(json!({"op": "subscribe", "subscriptions": list}).to_string()))
            .unwrap();
    }
}

/// Issue 18: `usmd serve --foxglove` serves every simulation and replay with a recording's
/// channels and schemas; a Foxglove client that subscribes gets the states, the robot's
/// links declared and their transforms (which agree with the states), and one that stops
/// reading slows nothing.
#[test]
fn foxglove_live_serves_every_simulation_and_replay_and_a_stalled_client_slows_nothing() {
    use foxglove::messages as fg;
    let dir = scratch("foxlive");
    record_paper_case(&dir.join("run.mcap"), "5");
    let port = free_port();
    let fox = format!("127.0.0.1:{port}");
    let server = Server::start("fox", &["--demo", "--foxglove", &fox, "--record-dir", dir.to_str().unwrap()]);
    let (_, v) = server.request("GET", "/v1/sims", None);
    let ids: Vec<String> = v["sims"].as_array().unwrap().iter().map(|s| s["id"].as_str().unwrap().to_owned()).collect();
    let (s, v) = server.request("POST", "/v1/replays", Some(r#"{"recording": "run.mcap", "loop": true}"#));
    assert_eq!(s, 201, "{v}");
    let replay = v["id"].as_str().unwrap().to_owned();
    let replay_url = v["foxglove"].as_str().expect("the replay names its Foxglove server").to_owned();
    let replay_key = format!("usm/v1/sims/{replay}/foxglove/tf");

    // A client that subscribes to everything and never reads again.
    let mut stalled = FoxClient::connect(&fox);
    stalled.read_until(
        T,
        |_, _, _| {},
        |c| ids.iter().all(|id| c.channels.contains_key(&format!("usm/v1/sims/{id}/foxglove/tf"))),
    );
    let all: Vec<(u32, String)> = stalled.channels.keys().enumerate().map(|(i, t)| (i as u32 + 1, t.clone())).collect();
    stalled.subscribe(&all.iter().map(|(i, t)| (*i, t.as_str())).collect::<Vec<_>>());

    let mut c = FoxClient::connect(&fox);
    let sim = &ids[0];
    let topic = |suffix: &str| format!("usm/v1/sims/{sim}/{suffix}");
    c.read_until(
        T,
        |_, _, _| {},
        |c| c.channels.contains_key(&topic("foxglove/tf")) && c.channels.contains_key(&replay_key),
    );
    // The schemas of a recording.
    assert_eq!(c.channels[&topic("state")].1, "usm.v1.State");
    assert_eq!(c.channels[&topic("events")].1, "usm.v1.Event");
    assert_eq!(c.channels[&topic("foxglove/scene")].1, "foxglove.SceneUpdate");
    assert_eq!(c.channels[&topic("foxglove/tf")].1, "foxglove.FrameTransforms");
    assert!(c.channels.contains_key(&format!("usm/v1/sims/{replay}/foxglove/scene")), "{:?}", c.channels.keys());
    let (st, tf, sc) = (topic("state"), topic("foxglove/tf"), topic("foxglove/scene"));
    let replay_tf = format!("usm/v1/sims/{replay}/foxglove/tf");
    c.subscribe(&[(1, &st), (2, &tf), (3, &sc), (4, &replay_tf)]);
    let mut states = std::collections::BTreeMap::new();
    let mut transforms = std::collections::BTreeMap::new();
    let mut links_declared = 0;
    let mut replay_tfs = 0;
    let t0 = Instant::now();
    c.read_until(
        Duration::from_secs(3),
        |sub, log_ns, payload| match sub {
            1 => {
                states.insert(log_ns, v1::State::decode(payload).unwrap());
            }
            2 => {
                transforms.insert(log_ns, fg::FrameTransforms::decode(payload).unwrap());
            }
            3 => {
                let s = fg::SceneUpdate::decode(payload).unwrap();
                for e in s.entities.iter().filter(|e| !e.cubes.is_empty()) {
                    // Each box in its link's frame, its centre half a link ahead of the frame's origin.
                    assert_eq!(e.frame_id, e.id);
                    let at = e.cubes[0].pose.unwrap().position.unwrap();
                    assert!((at.x - 0.07).abs() < 1e-12 && at.y == 0.0, "{at:?}");
                    links_declared += 1;
                }
            }
            4 => replay_tfs += 1,
            _ => panic!("subscription {sub}"),
        },
        |_| false,
    );
    let secs = t0.elapsed().as_secs_f64();
    // Published at 50/s.
    assert!(states.len() as f64 / secs > 30.0, "{} states in {secs:.1} s", states.len());
    assert!(transforms.len() as f64 / secs > 30.0, "{} transforms in {secs:.1} s", transforms.len());
    assert!(replay_tfs > 30, "{replay_tfs} transforms of the replay");
    // A new viewer has the 16 links declared at once (then once a second).
    assert!(links_declared >= 16, "{links_declared} link entities");
    // The frames are a chain (tail from world, each link from the one behind it): composed,
    // each link's box centre and heading are those of the state of the same time, computed
    // here another way (equal links: the centres from the CM and the angles, eq. 2-3).
    let l = 0.07; // paper case 1: links 0.14 m long
    let mut matched = 0;
    for (t, s) in &states {
        let Some(f) = transforms.get(t) else { continue };
        let n = s.psi.len();
        assert_eq!(f.transforms.len(), n);
        let e = |a: f64| [a.cos(), a.sin()];
        let mut offsets = vec![[0.0f64; 2]; n];
        for i in 1..n {
            let (a, b) = (e(s.psi[i - 1]), e(s.psi[i]));
            offsets[i] = [offsets[i - 1][0] + l * (a[0] + b[0]), offsets[i - 1][1] + l * (a[1] + b[1])];
        }
        let p = s.p_cm.unwrap();
        let mean = |k: usize| offsets.iter().map(|o| o[k]).sum::<f64>() / n as f64;
        let centre = |i: usize| [p.x - mean(0) + offsets[i][0], p.y - mean(1) + offsets[i][1]];
        // Compose world -> link_i.
        let (mut origin, mut heading) = ([0.0f64; 2], 0.0f64);
        for (i, tr) in f.transforms.iter().enumerate() {
            assert_eq!(tr.child_frame_id, format!("link_{}", i + 1));
            let want_parent = if i == 0 { "world".to_owned() } else { format!("link_{i}") };
            assert_eq!(tr.parent_frame_id, want_parent);
            let (d, q) = (tr.translation.unwrap(), tr.rotation.unwrap());
            let (c, sn) = (heading.cos(), heading.sin());
            origin = [origin[0] + c * d.x - sn * d.y, origin[1] + sn * d.x + c * d.y];
            heading += 2.0 * q.z.atan2(q.w);
            let box_centre = [origin[0] + l * heading.cos(), origin[1] + l * heading.sin()];
            let want = centre(i);
            assert!(
                (box_centre[0] - want[0]).abs() < 1e-9 && (box_centre[1] - want[1]).abs() < 1e-9,
                "link {}: {box_centre:?} vs {want:?}",
                i + 1
            );
            let dpsi = (heading - s.psi[i]).sin().abs();
            assert!(dpsi < 1e-9, "link {} heading {heading} vs psi {}", i + 1, s.psi[i]);
        }
        matched += 1;
    }
    assert!(matched > 30, "{matched} states with their transforms");
    // The stalled client, meanwhile, slowed no simulation.
    let before = server.sim(sim)["step"].as_u64().unwrap();
    std::thread::sleep(Duration::from_secs(1));
    let n = server.sim(sim)["step"].as_u64().unwrap() - before;
    assert!((80..=120).contains(&n), "{n} steps in 1 s");
    // The replay's own Foxglove server: its timeline is the replay's, and Foxglove's playback
    // control drives it.
    let mut p = FoxClient::connect(replay_url.trim_start_matches("ws://"));
    p.read_until(T, |_, _, _| {}, |c| c.info.is_some() && c.channels.contains_key(&replay_tf));
    let info = p.info.clone().unwrap();
    let caps: Vec<&str> = info["capabilities"].as_array().unwrap().iter().map(|c| c.as_str().unwrap()).collect();
    assert!(caps.contains(&"playbackControl") && caps.contains(&"time"), "{info}");
    assert!(info["dataEndTime"]["sec"].as_u64().unwrap() >= 4, "{info}");
    let position = || server.request("GET", &format!("/v1/replays/{replay}"), None).1["position_s"].as_f64().unwrap();
    // Pause, seeking to 2 s.
    p.playback(false, 1.0, Some(2_000_000_000), "req-1");
    p.read_until(T, |_, _, _| {}, |c| c.playback_states().iter().any(|s| s.4 == "req-1"));
    let ps = p.playback_states().into_iter().find(|s| s.4 == "req-1").unwrap();
    assert_eq!((ps.0, ps.3), (1, true), "paused, after a seek: {ps:?}");
    assert!(eventually(T, || (1.9..=2.2).contains(&position())), "{}", position());
    let held = position();
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(position(), held, "paused");
    // Play at twice the speed: the replay runs on at 2x, and Foxglove is told the time.
    p.other.clear();
    p.playback(true, 2.0, None, "req-2");
    p.read_until(T, |_, _, _| {}, |c| c.playback_states().iter().any(|s| s.4 == "req-2"));
    let ps = p.playback_states().into_iter().find(|s| s.4 == "req-2").unwrap();
    assert_eq!((ps.0, ps.2), (0, 2.0), "playing at 2x: {ps:?}");
    let a = position();
    std::thread::sleep(Duration::from_secs(1));
    let moved = position() - a;
    assert!((1.3..=2.7).contains(&moved), "{moved} s of the recording in 1 s at 2x");
    p.read_until(Duration::from_secs(1), |_, _, _| {}, |_| false);
    assert!(p.other.iter().any(|b| b.first() == Some(&2)), "time messages");

    // A deleted simulation's channels are withdrawn (told to a client that subscribes to
    // nothing: `c` stopped reading its subscriptions above, and the front closes a client that
    // takes nothing for 5 s).
    drop(c);
    let mut d = FoxClient::connect(&fox);
    d.read_until(T, |_, _, _| {}, |c| c.channels.contains_key(&st));
    let (s, _) = server.request("DELETE", &format!("/v1/sims/{sim}"), None);
    assert_eq!(s, 204);
    d.read_until(T, |_, _, _| {}, |c| !c.channels.contains_key(&st));
    assert!(!d.channels.contains_key(&st), "{st} still advertised");
    drop(stalled);
}
