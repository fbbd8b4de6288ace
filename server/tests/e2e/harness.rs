//! Real `usmd` processes on 127.0.0.1 with ports chosen here, and real clients: HTTP
//! (ureq) and Zenoh (client mode, multicast scouting off, explicit endpoints). Every wait
//! is bounded.

use std::io::{BufRead, BufReader};
use std::net::TcpListener;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use usm_proto::v1;
use usm_proto::Message;
use zenoh::Wait;

pub fn free_port() -> u16 {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

pub fn scenario_text(name: &str) -> String {
    std::fs::read_to_string(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios").join(name)).unwrap()
}

/// A scenario file with some top-level fields replaced.
pub fn scenario_with(name: &str, patch: serde_json::Value) -> String {
    let mut v: serde_json::Value = serde_json::from_str(&scenario_text(name)).unwrap();
    for (k, x) in patch.as_object().unwrap() {
        v[k] = x.clone();
    }
    v.to_string()
}

pub struct Server {
    pub child: Child,
    pub http: String,
    pub zenoh: String,
}

impl Server {
    pub fn start(server_id: &str, extra: &[&str]) -> Self {
        Self::start_with_env(server_id, extra, &[])
    }

    pub fn start_with_env(server_id: &str, extra: &[&str], env: &[(&str, &str)]) -> Self {
        Self::start_with_stderr(server_id, extra, env, Stdio::inherit())
    }

    /// As `start_with_env`, with usmd's stderr (its log) going to `stderr`, e.g. a file.
    pub fn start_with_stderr(server_id: &str, extra: &[&str], env: &[(&str, &str)], stderr: Stdio) -> Self {
        let http_port = free_port();
        let zenoh_port = free_port();
        let zenoh = format!("tcp/127.0.0.1:{zenoh_port}");
        let mut child = Command::new(env!("CARGO_BIN_EXE_usmd"))
            .args([
                "serve",
                "--http",
                &format!("127.0.0.1:{http_port}"),
                "--zenoh-listen",
                &zenoh,
                "--server-id",
                server_id,
            ])
            .args(extra)
            // `USM_TEST_USMD_LOG` (a RUST_LOG filter) to see more of usmd when a test fails.
            .env("RUST_LOG", std::env::var("USM_TEST_USMD_LOG").unwrap_or_else(|_| "warn".to_owned()))
            .env_remove("ZENOH_RUNTIME")
            .envs(env.iter().copied())
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            assert!(!left.is_zero(), "usmd did not start in 30 s");
            match rx.recv_timeout(left) {
                Ok(line) if line.starts_with("usmd serving") => break,
                Ok(_) | Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    panic!("usmd exited before serving: {:?} (its stderr says why)", child.wait())
                }
            }
        }
        Self { child, http: format!("http://127.0.0.1:{http_port}"), zenoh }
    }

    fn agent() -> ureq::Agent {
        ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(20)))
            .build()
            .into()
    }

    /// (status, JSON body or Null).
    pub fn request(&self, method: &str, path: &str, body: Option<&str>) -> (u16, serde_json::Value) {
        self.request_with(method, path, body, &[])
    }

    pub fn request_with(
        &self,
        method: &str,
        path: &str,
        body: Option<&str>,
        headers: &[(&str, &str)],
    ) -> (u16, serde_json::Value) {
        let url = format!("{}{path}", self.http);
        let agent = Self::agent();
        let resp = match method {
            "GET" | "DELETE" => {
                let mut r = if method == "GET" { agent.get(&url) } else { agent.delete(&url) };
                for (k, v) in headers {
                    r = r.header(*k, *v);
                }
                r.call()
            }
            _ => {
                let mut r = match method {
                    "POST" => agent.post(&url),
                    "PUT" => agent.put(&url),
                    "PATCH" => agent.patch(&url),
                    _ => panic!("{method}"),
                };
                r = r.header("content-type", "application/json");
                for (k, v) in headers {
                    r = r.header(*k, *v);
                }
                r.send(body.unwrap_or(""))
            }
        };
        let mut resp = resp.unwrap();
        let status = resp.status().as_u16();
        let text = resp.body_mut().with_config().limit(64 << 20).read_to_string().unwrap_or_default();
        (status, serde_json::from_str(&text).unwrap_or(serde_json::Value::Null))
    }

    /// (status, body as text) of a GET.
    pub fn get_text(&self, path: &str) -> (u16, String) {
        let mut resp = Self::agent().get(format!("{}{path}", self.http)).call().unwrap();
        let status = resp.status().as_u16();
        (status, resp.body_mut().read_to_string().unwrap_or_default())
    }

    pub fn create(&self, scenario: &str) -> String {
        let (status, v) = self.request("POST", "/v1/sims", Some(scenario));
        assert_eq!(status, 201, "{v}");
        v["id"].as_str().unwrap().to_owned()
    }

    pub fn sim(&self, id: &str) -> serde_json::Value {
        let (status, v) = self.request("GET", &format!("/v1/sims/{id}"), None);
        assert_eq!(status, 200, "{v}");
        v
    }

    /// The names of the process's threads.
    #[cfg(target_os = "linux")]
    pub fn thread_names(&self) -> Vec<String> {
        let tasks = std::fs::read_dir(format!("/proc/{}/task", self.child.id())).unwrap();
        tasks
            .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("comm")).ok())
            .map(|n| n.trim().to_owned())
            .collect()
    }

    /// Send the process a signal (`TERM`, `STOP`, `CONT`, ...).
    pub fn signal(&self, name: &str) {
        let status = Command::new("kill").args([&format!("-{name}"), &self.child.id().to_string()]).status().unwrap();
        assert!(status.success(), "kill -{name}: {status}");
    }

    pub fn terminate(&mut self) -> ExitStatus {
        self.signal("TERM");
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                return st;
            }
            assert!(Instant::now() < deadline, "usmd did not exit within 20 s of SIGTERM");
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A Zenoh client session connected to the given endpoints only.
pub fn client(endpoints: &[&str]) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"client\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    c.insert_json5("connect/endpoints", &serde_json::to_string(endpoints).unwrap()).unwrap();
    zenoh::open(c).wait().unwrap()
}

/// The same on Zenoh's LowLatency transport (usmd must have it too, else the two fall back
/// to the ordinary one); `rcvbuf`: the TCP receive buffer [bytes].
pub fn lowlatency_client(endpoints: &[&str], rcvbuf: Option<usize>) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"client\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    c.insert_json5("connect/endpoints", &serde_json::to_string(endpoints).unwrap()).unwrap();
    c.insert_json5("transport/unicast/lowlatency", "true").unwrap();
    c.insert_json5("transport/unicast/qos/enabled", "false").unwrap();
    if let Some(bytes) = rcvbuf {
        c.insert_json5("transport/link/tcp/so_rcvbuf", &bytes.to_string()).unwrap();
    }
    zenoh::open(c).wait().unwrap()
}

/// usmd's shipped LowLatency config (`server/zenoh-lowlatency.example.json5`).
pub fn lowlatency_config() -> String {
    concat!(env!("CARGO_MANIFEST_DIR"), "/../server/zenoh-lowlatency.example.json5").to_owned()
}

/// Decoded messages of one key expression, as a channel.
pub struct Sub<M> {
    pub rx: mpsc::Receiver<(String, M)>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl<M: Message + Default + Send + 'static> Sub<M> {
    pub fn new(session: &zenoh::Session, key: &str) -> Self {
        let (tx, rx) = mpsc::channel();
        let sub = session
            .declare_subscriber(key)
            .callback(move |s| {
                if let Ok(m) = M::decode(&*s.payload().to_bytes()) {
                    let _ = tx.send((s.key_expr().as_str().to_owned(), m));
                }
            })
            .wait()
            .unwrap();
        Self { rx, _sub: sub }
    }

    pub fn next(&self, timeout: Duration) -> M {
        self.rx.recv_timeout(timeout).map(|(_, m)| m).expect("no message in time")
    }

    /// The first message that satisfies `pred` within `timeout`.
    pub fn wait_for(&self, timeout: Duration, mut pred: impl FnMut(&M) -> bool) -> M {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let (_, m) = self.rx.recv_timeout(left).expect("no matching message in time");
            if pred(&m) {
                return m;
            }
        }
    }

    pub fn drain(&self) {
        while self.rx.try_recv().is_ok() {}
    }
}

pub fn put<M: Message>(session: &zenoh::Session, key: &str, m: &M) {
    session.put(key, m.encode_to_vec()).wait().unwrap();
}

/// Query a control action and decode the reply.
pub fn control(session: &zenoh::Session, sim: &str, req: v1::ControlRequest) -> v1::ControlReply {
    let replies = session
        .get(format!("usm/v1/sims/{sim}/control"))
        .payload(req.encode_to_vec())
        .timeout(Duration::from_secs(10))
        .wait()
        .unwrap();
    let reply = replies.recv_timeout(Duration::from_secs(10)).unwrap().expect("a control reply");
    let sample = reply.result().expect("an ok reply");
    v1::ControlReply::decode(&*sample.payload().to_bytes()).unwrap()
}

/// Simulation ids alive on the bus (liveliness), as seen from this session.
pub fn live_sims(session: &zenoh::Session) -> Vec<String> {
    let replies = session.liveliness().get("usm/v1/sims/*").timeout(Duration::from_secs(5)).wait().unwrap();
    let mut ids = Vec::new();
    while let Ok(Some(r)) = replies.recv_timeout(Duration::from_secs(6)) {
        if let Ok(s) = r.result() {
            if let Some(id) = s.key_expr().as_str().strip_prefix("usm/v1/sims/") {
                ids.push(id.to_owned());
            }
        }
    }
    ids.sort();
    ids
}

/// Wait until `cond` holds, polling, at most `timeout`.
pub fn eventually(timeout: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if cond() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    cond()
}

/// The first reply payload of a get.
pub fn get_one(session: &zenoh::Session, key: &str) -> Vec<u8> {
    let r = session.get(key).timeout(Duration::from_secs(10)).wait().unwrap();
    let reply = r.recv_timeout(Duration::from_secs(10)).unwrap().expect("a reply");
    reply.result().expect("an ok reply").payload().to_bytes().into_owned()
}

/// Tests that open thousands of sockets: the soft descriptor limit goes up to the hard one
/// (a usmd started afterwards inherits it); the limit in force.
pub fn raise_descriptor_limit() -> u64 {
    use rustix::process::{getrlimit, setrlimit, Resource, Rlimit};
    let r = getrlimit(Resource::Nofile);
    let _ = setrlimit(Resource::Nofile, Rlimit { current: r.maximum, maximum: r.maximum });
    getrlimit(Resource::Nofile).current.unwrap_or(u64::MAX)
}

/// A process's resident memory [bytes], from /proc.
pub fn rss_bytes(pid: u32) -> u64 {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kib: u64 = text
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:").and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok()))
        .unwrap_or_else(|| panic!("no VmRSS in /proc/{pid}/status"));
    kib * 1024
}

/// A process's open descriptors, from /proc.
pub fn descriptors(pid: u32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/fd")).map(|d| d.count()).unwrap_or(0)
}
