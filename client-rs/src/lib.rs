//! # usm-client
//!
//! A typed async client of `usmd serve`: connect over Zenoh (client mode to a server's
//! listener, no router), discover simulations and servers through liveliness, subscribe to
//! decoded states and events, publish commands, call the control queryable, and create or
//! delete simulations over the REST API. [`remote`] runs the paper's control stack in the
//! client's process with the same `usm-core` code the server runs.
//!
//! A process that receives many states should call [`use_recommended_zenoh_runtime`] first
//! thing in `main` (three Zenoh threads instead of six, one wake-up per batch received
//! instead of two).
//!
//! ```no_run
//! # async fn demo() -> Result<(), usm_client::ClientError> {
//! let client = usm_client::Client::connect(&["tcp/127.0.0.1:7447"]).await?;
//! for sim in client.list_sims().await? {
//!     let mut states = client.subscribe_state(&sim).await?;
//!     if let Some(s) = states.recv().await {
//!         println!("{sim}: t = {} s, e = {} m", s.time_s, s.cross_track);
//!     }
//! }
//! # Ok(()) }
//! ```

pub mod recording;
pub mod remote;

use std::time::Duration;

use tokio::sync::mpsc;
use usm_proto::v1;
use usm_proto::vocab::CommandKind;
use usm_proto::Message;

pub use usm_proto::v1::{ControlAction, JointCommandKind, SimInfo, State};

/// Key expressions of the Zenoh interface (ARCHITECTURE.md).
pub use usm_proto::keys;
pub use usm_proto::runtime::{use_recommended_zenoh_runtime, RECOMMENDED_ZENOH_RUNTIME};

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("cannot reach a usm-sim server at {endpoints}: {reason}")]
    Unreachable { endpoints: String, reason: String },
    #[error("zenoh: {0}")]
    Bus(String),
    #[error("no simulation {0:?} answered (is it running, and is this client connected to its server?)")]
    NoSuchSim(String),
    #[error("simulation {sim}: {message}")]
    Rejected { sim: String, message: String },
    #[error("the reply of {what} could not be decoded: {reason}")]
    Decode { what: &'static str, reason: String },
    #[error("REST {url}: {message}")]
    Http { url: String, message: String },
    #[error("{0}")]
    Usage(String),
    #[error("zenoh config {path}: {reason}")]
    Config { path: String, reason: String },
}

/// A Zenoh error's text for a user, without Zenoh's source location.
fn zenoh_text(e: &zenoh::Error) -> String {
    usm_proto::keys::zenoh_error_text(&e.to_string()).to_owned()
}

fn bus(e: zenoh::Error) -> ClientError {
    ClientError::Bus(zenoh_text(&e))
}

/// A stream of decoded messages of one key.
#[derive(Debug)]
pub struct Messages<M> {
    rx: mpsc::UnboundedReceiver<M>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl<M> Messages<M> {
    /// The next message; None when the session closed.
    pub async fn recv(&mut self) -> Option<M> {
        self.rx.recv().await
    }

    /// The newest message already received, if any (older ones are dropped).
    pub fn try_latest(&mut self) -> Option<M> {
        let mut last = None;
        while let Ok(m) = self.rx.try_recv() {
            last = Some(m);
        }
        last
    }

    /// The next message within `timeout`.
    pub async fn recv_timeout(&mut self, timeout: Duration) -> Option<M> {
        tokio::time::timeout(timeout, self.rx.recv()).await.ok().flatten()
    }
}

impl<M> futures_core::Stream for Messages<M> {
    type Item = M;
    fn poll_next(mut self: std::pin::Pin<&mut Self>, cx: &mut std::task::Context<'_>) -> std::task::Poll<Option<M>> {
        self.rx.poll_recv(cx)
    }
}

/// A simulation created over REST.
#[derive(Debug, Clone)]
pub struct Created {
    pub id: String,
    pub body: serde_json::Value,
}

/// Rejection events of simulations this client commanded, raised by its next call for them.
#[derive(Debug, Default)]
struct Rejections {
    pending: std::collections::HashMap<String, Vec<String>>,
    watched: std::collections::HashMap<String, zenoh::pubsub::Subscriber<()>>,
}

/// A connection to one or more `usmd` servers.
///
/// Commands are fire-and-forget on the bus; the server answers a bad one (wrong number of
/// values, NaN, wrong mode, unknown simulation) with a rejection event. The client watches
/// the events of every simulation it commands and returns such a rejection, with the server's
/// reason, from its next command to that simulation or from [`Client::check`].
#[derive(Debug, Clone)]
pub struct Client {
    session: zenoh::Session,
    rejections: std::sync::Arc<std::sync::Mutex<Rejections>>,
    endpoints: Vec<String>,
    /// Base URL of a server's REST API, for create and delete.
    http: Option<String>,
    /// Bearer token for the REST API of a server started with `--api-token`.
    api_token: Option<String>,
    /// How long queries wait for replies.
    pub timeout: Duration,
}

impl Client {
    /// Connect in client mode to these endpoints (a `usmd serve` listener), scouting off.
    /// Fails with the endpoints named when none answers.
    pub async fn connect(endpoints: &[&str]) -> Result<Self, ClientError> {
        Self::connect_opts(endpoints, None).await
    }

    /// [`Client::connect`] to servers started with `--api-token`: the token is presented as
    /// Zenoh credentials (without them such a server refuses the session) and sent with
    /// REST requests.
    pub async fn connect_with_token(endpoints: &[&str], token: &str) -> Result<Self, ClientError> {
        Ok(Self::connect_opts(endpoints, Some(token)).await?.with_api_token(token))
    }

    /// Present `token` as the Zenoh credentials of a server started with `--api-token`
    /// (for [`Client::connect_with_config`]).
    pub fn authenticate(config: &mut zenoh::Config, token: &str) -> Result<(), ClientError> {
        for (k, v) in keys::zenoh_credentials(token) {
            config.insert_json5(k, &v).map_err(|e| ClientError::Usage(format!("zenoh credentials: {e}")))?;
        }
        Ok(())
    }

    async fn connect_opts(endpoints: &[&str], token: Option<&str>) -> Result<Self, ClientError> {
        let list = endpoints.join(", ");
        let unreachable = |reason: String| ClientError::Unreachable { endpoints: list.clone(), reason };
        if endpoints.is_empty() {
            return Err(unreachable("no endpoint given".into()));
        }
        let mut c = zenoh::Config::default();
        let set =
            |c: &mut zenoh::Config, k: &str, v: &str| c.insert_json5(k, v).map_err(|e| unreachable(e.to_string()));
        set(&mut c, "mode", "\"client\"")?;
        set(&mut c, "scouting/multicast/enabled", "false")?;
        set(&mut c, "connect/endpoints", &serde_json::to_string(endpoints).unwrap_or_default())?;
        set(&mut c, "connect/timeout_ms", "3000")?;
        if let Some(t) = token {
            Self::authenticate(&mut c, t)?;
        }
        let session = zenoh::open(c).await.map_err(|e| unreachable(zenoh_text(&e)))?;
        Ok(Self {
            session,
            rejections: std::sync::Arc::default(),
            endpoints: endpoints.iter().map(|s| (*s).to_owned()).collect(),
            http: None,
            api_token: None,
            timeout: Duration::from_secs(5),
        })
    }

    /// Connect with a Zenoh config file (json5) as it is: TLS, credentials, a router,
    /// scouting, the LowLatency transport (`client-rs/zenoh-lowlatency-client.example.json5`);
    /// `endpoints`, when not empty, replace its `connect/endpoints`. TLS needs this crate's
    /// `zenoh-tls` feature.
    pub async fn connect_with_config_file(path: &std::path::Path, endpoints: &[&str]) -> Result<Self, ClientError> {
        let config_err = |reason: String| ClientError::Config {
            path: path.display().to_string(),
            reason: usm_proto::keys::zenoh_error_text(&reason).to_owned(),
        };
        let mut c = zenoh::Config::from_file(path).map_err(|e| config_err(e.to_string()))?;
        if !endpoints.is_empty() {
            c.insert_json5("connect/endpoints", &serde_json::to_string(endpoints).unwrap_or_default())
                .map_err(|e| config_err(e.to_string()))?;
        }
        Self::connect_with_config(c).await
    }

    /// Connect with a full Zenoh configuration (TLS, access control, a router, ...), used as
    /// it is.
    pub async fn connect_with_config(config: zenoh::Config) -> Result<Self, ClientError> {
        let endpoints: Vec<String> =
            config.get_json("connect/endpoints").ok().and_then(|j| serde_json::from_str(&j).ok()).unwrap_or_default();
        let session = zenoh::open(config).await.map_err(|e| ClientError::Unreachable {
            endpoints: if endpoints.is_empty() { "(the configured endpoints)".into() } else { endpoints.join(", ") },
            reason: zenoh_text(&e),
        })?;
        Ok(Self {
            session,
            rejections: std::sync::Arc::default(),
            endpoints,
            http: None,
            api_token: None,
            timeout: Duration::from_secs(5),
        })
    }

    /// Use this server's REST API (`http://127.0.0.1:8080`) for `create` and `delete`.
    pub fn with_http(mut self, base_url: &str) -> Self {
        self.http = Some(base_url.trim_end_matches('/').to_owned());
        self
    }

    /// Send this bearer token with REST requests (a server started with `--api-token`).
    pub fn with_api_token(mut self, token: &str) -> Self {
        self.api_token = (!token.is_empty()).then(|| token.to_owned());
        self
    }

    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    async fn liveliness(&self, key: &str, prefix: &str) -> Result<Vec<String>, ClientError> {
        let replies = self.session.liveliness().get(key).timeout(self.timeout).await.map_err(bus)?;
        let mut out = Vec::new();
        while let Ok(r) = replies.recv_async().await {
            if let Ok(s) = r.result() {
                if let Some(id) = s.key_expr().as_str().strip_prefix(prefix) {
                    out.push(id.to_owned());
                }
            }
        }
        out.sort();
        out.dedup();
        Ok(out)
    }

    /// Simulations alive on the bus, of every connected server (and replays).
    pub async fn list_sims(&self) -> Result<Vec<String>, ClientError> {
        self.liveliness(keys::ALL_SIMS, keys::SIMS_PREFIX).await
    }

    /// Servers alive on the bus.
    pub async fn list_servers(&self) -> Result<Vec<String>, ClientError> {
        self.liveliness(keys::ALL_SERVERS, keys::SERVERS_PREFIX).await
    }

    async fn subscribe<M: Message + Default + Send + 'static>(&self, key: String) -> Result<Messages<M>, ClientError> {
        let (tx, rx) = mpsc::unbounded_channel();
        let sub = self
            .session
            .declare_subscriber(key)
            .callback(move |s| {
                if let Ok(m) = M::decode(&*s.payload().to_bytes()) {
                    let _ = tx.send(m);
                }
            })
            .await
            .map_err(bus)?;
        Ok(Messages { rx, _sub: sub })
    }

    /// Decoded states of a simulation, as they are published.
    pub async fn subscribe_state(&self, sim: &str) -> Result<Messages<v1::State>, ClientError> {
        self.subscribe(keys::state(sim)).await
    }

    /// Events of a simulation (rejected commands with the reason, faults, ...).
    pub async fn subscribe_events(&self, sim: &str) -> Result<Messages<v1::Event>, ClientError> {
        self.subscribe(keys::events(sim)).await
    }

    async fn watch(&self, sim: &str) -> Result<(), ClientError> {
        if self.rejections.lock().map(|r| r.watched.contains_key(sim)).unwrap_or(true) {
            return Ok(());
        }
        let store = self.rejections.clone();
        let id = sim.to_owned();
        let sub = self
            .session
            .declare_subscriber(keys::events(sim))
            .callback(move |s| {
                let Ok(ev) = v1::Event::decode(&*s.payload().to_bytes()) else { return };
                if ev.kind == v1::EventKind::CommandRejected as i32 {
                    if let Ok(mut r) = store.lock() {
                        r.pending.entry(id.clone()).or_default().push(ev.message);
                    }
                }
            })
            .await
            .map_err(bus)?;
        if let Ok(mut r) = self.rejections.lock() {
            r.watched.insert(sim.to_owned(), sub);
        }
        Ok(())
    }

    /// The rejections of commands this client sent to `sim` since the last check, as an error
    /// with the server's reasons.
    pub fn check(&self, sim: &str) -> Result<(), ClientError> {
        let pending = self.rejections.lock().ok().and_then(|mut r| r.pending.remove(sim)).unwrap_or_default();
        if pending.is_empty() {
            Ok(())
        } else {
            Err(ClientError::Rejected { sim: sim.to_owned(), message: pending.join("; ") })
        }
    }

    async fn put<M: Message>(&self, key: String, m: &M) -> Result<(), ClientError> {
        if let Some((sim, _)) = keys::parse_sim_key(&key) {
            self.watch(sim).await?;
            self.check(sim)?;
        }
        self.session.put(key, m.encode_to_vec()).await.map_err(bus)
    }

    /// Effector forces f_p [N] (direct mode).
    pub async fn send_effectors(&self, sim: &str, forces_n: &[f64]) -> Result<(), ClientError> {
        self.put(keys::cmd(sim, CommandKind::Effectors), &v1::EffectorCommand { forces: forces_n.to_vec() }).await
    }

    /// Joint setpoints [rad] or torques [N m] (direct mode).
    pub async fn send_joints(&self, sim: &str, kind: JointCommandKind, values: &[f64]) -> Result<(), ClientError> {
        self.put(keys::cmd(sim, CommandKind::Joints), &v1::JointCommand { kind: kind as i32, values: values.to_vec() })
            .await
    }

    /// Forces and joint values at once: one step in lockstep (direct mode).
    pub async fn send_actuation(
        &self,
        sim: &str,
        forces_n: &[f64],
        kind: JointCommandKind,
        joint_values: &[f64],
    ) -> Result<(), ClientError> {
        let c = v1::ActuationCommand {
            forces: forces_n.to_vec(),
            joint_kind: kind as i32,
            joint_values: joint_values.to_vec(),
        };
        self.put(keys::cmd(sim, CommandKind::Actuation), &c).await
    }

    /// The desired CM wrench tau_CM (wrench mode; the server allocates it).
    pub async fn send_wrench(&self, sim: &str, wrench: [f64; 3]) -> Result<(), ClientError> {
        self.put(keys::cmd(sim, CommandKind::Wrench), &v1::WrenchCommand { wrench: Some(wrench.into()) }).await
    }

    async fn query(&self, key: String, payload: Option<Vec<u8>>, sim: &str) -> Result<Vec<u8>, ClientError> {
        let mut get = self.session.get(key).timeout(self.timeout);
        if let Some(p) = payload {
            get = get.payload(p);
        }
        let replies = get.await.map_err(bus)?;
        match replies.recv_async().await {
            Ok(r) => match r.result() {
                Ok(s) => Ok(s.payload().to_bytes().into_owned()),
                Err(e) => Err(ClientError::Rejected {
                    sim: sim.to_owned(),
                    message: String::from_utf8_lossy(&e.payload().to_bytes()).into_owned(),
                }),
            },
            Err(_) => Err(ClientError::NoSuchSim(sim.to_owned())),
        }
    }

    /// The simulation's info: scenario, robot, status, counters.
    pub async fn info(&self, sim: &str) -> Result<SimInfo, ClientError> {
        let bytes = self.query(keys::info(sim), None, sim).await?;
        SimInfo::decode(bytes.as_slice()).map_err(|e| ClientError::Decode { what: "info", reason: e.to_string() })
    }

    /// A control request; a refusal (wrong state, bad value) is an error with the server's reason.
    pub async fn control(&self, sim: &str, req: v1::ControlRequest) -> Result<SimInfo, ClientError> {
        let bytes = self.query(keys::control(sim), Some(req.encode_to_vec()), sim).await?;
        let reply = v1::ControlReply::decode(bytes.as_slice())
            .map_err(|e| ClientError::Decode { what: "control", reason: e.to_string() })?;
        if !reply.ok {
            return Err(ClientError::Rejected { sim: sim.to_owned(), message: reply.error });
        }
        reply.info.ok_or(ClientError::Decode { what: "control", reason: "no info in the reply".into() })
    }

    fn action(action: ControlAction) -> v1::ControlRequest {
        v1::ControlRequest { action: action as i32, ..Default::default() }
    }
    pub async fn pause(&self, sim: &str) -> Result<SimInfo, ClientError> {
        self.control(sim, Self::action(ControlAction::Pause)).await
    }
    pub async fn resume(&self, sim: &str) -> Result<SimInfo, ClientError> {
        self.control(sim, Self::action(ControlAction::Resume)).await
    }
    pub async fn reset(&self, sim: &str) -> Result<SimInfo, ClientError> {
        self.control(sim, Self::action(ControlAction::Reset)).await
    }
    pub async fn step(&self, sim: &str, steps: u32) -> Result<SimInfo, ClientError> {
        self.control(sim, v1::ControlRequest { steps, ..Self::action(ControlAction::Step) }).await
    }
    pub async fn set_real_time_factor(&self, sim: &str, rtf: f64) -> Result<SimInfo, ClientError> {
        self.control(
            sim,
            v1::ControlRequest { real_time_factor: rtf, ..Self::action(ControlAction::SetRealTimeFactor) },
        )
        .await
    }

    fn http_base(&self) -> Result<String, ClientError> {
        self.http.clone().ok_or_else(|| ClientError::Usage("no REST address: use Client::with_http".into()))
    }

    /// Create a simulation from a scenario file's text (REST `POST /v1/sims`).
    pub async fn create(&self, scenario_json: &str) -> Result<Created, ClientError> {
        let url = format!("{}/v1/sims", self.http_base()?);
        let body = scenario_json.to_owned();
        let (status, v) = http(url.clone(), "POST", Some(body), self.api_token.clone(), self.timeout).await?;
        if status != 201 {
            return Err(ClientError::Http { url, message: problem(status, &v) });
        }
        let id = v["id"].as_str().unwrap_or_default().to_owned();
        Ok(Created { id, body: v })
    }

    /// Delete a simulation (REST `DELETE /v1/sims/{id}`).
    pub async fn delete(&self, sim: &str) -> Result<(), ClientError> {
        let url = format!("{}/v1/sims/{sim}", self.http_base()?);
        let (status, v) = http(url.clone(), "DELETE", None, self.api_token.clone(), self.timeout).await?;
        if status != 204 {
            return Err(ClientError::Http { url, message: problem(status, &v) });
        }
        Ok(())
    }

    pub fn endpoints(&self) -> &[String] {
        &self.endpoints
    }

    pub async fn close(self) {
        let _ = self.session.close().await;
    }
}

fn problem(status: u16, v: &serde_json::Value) -> String {
    match v["detail"].as_str() {
        Some(d) => format!("{status}: {d}"),
        None => format!("status {status}"),
    }
}

async fn http(
    url: String,
    method: &'static str,
    body: Option<String>,
    token: Option<String>,
    timeout: Duration,
) -> Result<(u16, serde_json::Value), ClientError> {
    let u = url.clone();
    let result = tokio::task::spawn_blocking(move || {
        let agent: ureq::Agent =
            ureq::Agent::config_builder().http_status_as_error(false).timeout_global(Some(timeout)).build().into();
        let auth = token.map(|t| format!("Bearer {t}"));
        let resp = match (method, body) {
            ("DELETE", _) => {
                let r = agent.delete(&u);
                match &auth {
                    Some(a) => r.header("authorization", a).call(),
                    None => r.call(),
                }
            }
            (_, Some(b)) => {
                let r = agent.post(&u).header("content-type", "application/json");
                match &auth {
                    Some(a) => r.header("authorization", a).send(b.as_str()),
                    None => r.send(b.as_str()),
                }
            }
            (_, None) => agent.get(&u).call(),
        };
        let mut resp = resp.map_err(|e| e.to_string())?;
        let status = resp.status().as_u16();
        let text = resp.body_mut().read_to_string().unwrap_or_default();
        Ok::<_, String>((status, serde_json::from_str(&text).unwrap_or(serde_json::Value::Null)))
    })
    .await
    .map_err(|e| ClientError::Http { url: url.clone(), message: e.to_string() })?;
    result.map_err(|message| ClientError::Http { url, message })
}
