//! Foxglove live (`usmd serve --foxglove 127.0.0.1:8765`): a Foxglove WebSocket server with
//! the channels and schemas of a recording (`usm/v1/sims/{id}/state` and `events` as
//! `usm.v1` protobuf, `.../foxglove/scene` and `.../foxglove/tf` as `foxglove.SceneUpdate`
//! and `foxglove.FrameTransforms`, drawn by [`crate::recording::scene`]) for every
//! simulation and replay on the Zenoh bus: this server's, its peers' and the replays'.
//!
//! Owns the Foxglove server and its channels. It is a Zenoh client of the bus like any
//! other (it finds simulations by their `info` queryables and subscribes to their states and
//! events), so it knows nothing of the registry, the scheduler or HTTP, and a simulation
//! does no work for it: a state is decoded and drawn only when a Foxglove client subscribes
//! to that robot's scene. It only publishes: no client publishing, services or parameters.
//!
//! The crate's servers listen on loopback ports of the system's choosing; the addresses
//! clients use are [`front`]'s, which caps the clients and bounds each in bytes and time
//! ([`Bounds`]): slow Foxglove clients lose messages, never block, and one that does not
//! read is closed.
//!
//! Each replay also gets a Foxglove server of its own (same host, a port of the system's
//! choosing, in the replay's REST view and `info`-less log line) with Foxglove's playback
//! control: one timeline per connection is what the protocol offers, and a replay is one
//! timeline. Play, pause, seek and speed become the replay's `control` requests on the bus,
//! so a replay of a connected server can be driven too.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::Arc;
use std::time::Duration;

use foxglove::websocket::{Capability, PlaybackCommand, PlaybackControlRequest, PlaybackState, PlaybackStatus};
use foxglove::{Context, PartialMetadata, RawChannel, Schema, WebSocketServerHandle};
use parking_lot::Mutex;
use usm_core::Scenario;
use usm_proto::v1;
use usm_proto::vocab::{Topic, SCENE_SUFFIX, TF_SUFFIX};
use usm_proto::Message as _;
use zenoh::Wait as _;

use crate::recording::scene::SceneBuilder;
use crate::{directory, keys};

mod front;
pub use front::{Bounds, HANDSHAKE_TIMEOUT, MAX_CLIENT_MESSAGE_BYTES};

/// Messages the crate queues for a client before it drops the oldest. Its client is our
/// relay, which reads at once, so this only holds a burst (the channels advertised at
/// connection are one message per 100 channels); the client's own backlog is the relay's,
/// in bytes ([`Bounds::backlog_bytes`]).
pub const BACKLOG: usize = 1024;
/// Where the crate's servers listen: only the relays of [`front`] connect to them.
const INNER_HOST: &str = "127.0.0.1";
/// Most robots shown at once (this server's, its peers' and replays together).
pub const MAX_ROBOTS: usize = directory::MAX_SIMS;
/// Most replays with a Foxglove server of their own at once.
pub const MAX_REPLAY_SERVERS: usize = 32;
/// How often the bus is asked which simulations exist.
const DISCOVERY_PERIOD: Duration = Duration::from_secs(1);
/// Rounds a simulation may miss before its channels are removed.
const MISSED_ROUNDS: u32 = 3;

#[derive(Debug, thiserror::Error)]
pub enum FoxgloveLiveError {
    #[error("foxglove server on {addr}: {reason}")]
    Start { addr: SocketAddr, reason: String },
    #[error("foxglove live on {addr}: {source}")]
    Bind { addr: SocketAddr, source: std::io::Error },
    #[error("zenoh: {0}")]
    Bus(String),
}

/// One robot's channels.
struct Robot {
    state: Arc<RawChannel>,
    events: Arc<RawChannel>,
    scene: Arc<RawChannel>,
    tf: Arc<RawChannel>,
    drawing: Mutex<Drawing>,
    /// Discovery rounds in a row that did not see it.
    missed: AtomicU32,
}

struct Drawing {
    builder: SceneBuilder,
    /// Whether the scene had a subscriber at the last state (a new one gets the links declared).
    watched: bool,
}

impl Robot {
    fn close(&self) {
        for c in [&self.state, &self.events, &self.scene, &self.tf] {
            c.close();
        }
    }

    /// Relay a state (decoded and drawn only for subscribers; `decode` for its log time).
    fn on_state(&self, payload: &[u8], decode: bool) -> Option<u64> {
        let watched = self.scene.has_sinks() || self.tf.has_sinks();
        if !watched {
            self.drawing.lock().watched = false;
            if !decode && !self.state.has_sinks() {
                return None;
            }
        }
        let s = v1::State::decode(payload).ok()?;
        let log_ns = ns_of(s.time_s);
        if self.state.has_sinks() {
            self.state.log_with_meta(payload, PartialMetadata::with_log_time(log_ns));
        }
        if watched {
            let mut d = self.drawing.lock();
            if !std::mem::replace(&mut d.watched, true) {
                d.builder.redeclare();
            }
            if let Some(m) = d.builder.draw(&s, log_ns) {
                if let Some(scene) = &m.scene {
                    self.scene.log_with_meta(scene, PartialMetadata::with_log_time(log_ns));
                }
                self.tf.log_with_meta(&m.tf, PartialMetadata::with_log_time(log_ns));
            }
        }
        Some(log_ns)
    }

    fn on_event(&self, payload: &[u8]) {
        if !self.events.has_sinks() {
            return;
        }
        let log_ns = v1::Event::decode(payload).map_or(0, |e| ns_of(e.time_s));
        self.events.log_with_meta(payload, PartialMetadata::with_log_time(log_ns));
    }
}

/// Simulated seconds as log-time nanoseconds (a recording's log time), saturating.
fn ns_of(time_s: f64) -> u64 {
    if time_s.is_finite() && time_s > 0.0 {
        (time_s * 1e9).min(u64::MAX as f64) as u64
    } else {
        0
    }
}

type Robots = Arc<Mutex<HashMap<String, Arc<Robot>>>>;

/// A replay's own Foxglove server, with playback control.
struct ReplayServer {
    robot: Arc<Robot>,
    handle: Mutex<Option<WebSocketServerHandle>>,
    front: front::Front,
}

impl ReplayServer {
    fn on_state(&self, payload: &[u8]) {
        if let Some(ns) = self.robot.on_state(payload, true) {
            if let Some(h) = &*self.handle.lock() {
                h.broadcast_time(ns);
            }
        }
    }

    fn stop(&self) {
        self.robot.close();
        self.front.stop();
        if let Some(h) = self.handle.lock().take() {
            drop(h.stop());
        }
    }
}

type ReplayServers = Arc<Mutex<HashMap<String, Arc<ReplayServer>>>>;

/// Foxglove's playback control of one replay, as the replay's `control` requests.
struct PlaybackListener {
    session: zenoh::Session,
    sim_id: String,
}

impl PlaybackListener {
    fn control(&self, req: v1::ControlRequest) -> Result<v1::ControlReply, String> {
        use usm_proto::Message as _;
        let replies = self
            .session
            .get(keys::control(&self.sim_id))
            .payload(req.encode_to_vec())
            .timeout(Duration::from_secs(1))
            .wait()
            .map_err(|e| e.to_string())?;
        let reply = replies.recv_timeout(Duration::from_secs(1)).map_err(|e| e.to_string())?.ok_or("no reply")?;
        let sample = reply.result().map_err(|e| format!("{e:?}"))?;
        let r = v1::ControlReply::decode(&*sample.payload().to_bytes()).map_err(|e| e.to_string())?;
        if r.ok {
            Ok(r)
        } else {
            Err(r.error)
        }
    }
}

impl foxglove::websocket::ServerListener for PlaybackListener {
    fn on_playback_control_request(&self, request: PlaybackControlRequest) -> Option<PlaybackState> {
        use usm_proto::v1::ControlAction as A;
        let ask = |action: A, f: &dyn Fn(&mut v1::ControlRequest)| {
            let mut req = v1::ControlRequest { action: action as i32, ..Default::default() };
            f(&mut req);
            let r = self.control(req);
            if let Err(e) = &r {
                tracing::warn!(replay = %self.sim_id, "foxglove playback control: {e}");
            }
            r.ok()
        };
        let mut last = None;
        if let Some(t_ns) = request.seek_time {
            last = ask(A::Seek, &|r| r.seek_time_s = t_ns as f64 * 1e-9).or(last);
        }
        let speed = f64::from(request.playback_speed);
        if speed.is_finite() && speed > 0.0 {
            let rate =
                speed.clamp(crate::hosting::spec::MIN_REAL_TIME_FACTOR, crate::hosting::spec::MAX_REAL_TIME_FACTOR);
            last = ask(A::SetRealTimeFactor, &|r| r.real_time_factor = rate).or(last);
        }
        let (action, status) = match request.playback_command {
            PlaybackCommand::Play => (A::Resume, PlaybackStatus::Playing),
            PlaybackCommand::Pause => (A::Pause, PlaybackStatus::Paused),
        };
        last = ask(action, &|_| {}).or(last);
        let info = last.and_then(|r| r.info).unwrap_or_default();
        let status = if info.status == v1::SimStatus::Finished as i32 { PlaybackStatus::Ended } else { status };
        Some(PlaybackState {
            status,
            current_time: ns_of(info.time_s),
            playback_speed: info.real_time_factor as f32,
            did_seek: request.seek_time.is_some(),
            request_id: Some(request.request_id),
        })
    }
}

/// The running Foxglove server; dropping it stops it.
pub struct FoxgloveLive {
    pub addr: SocketAddr,
    front: front::Front,
    handle: Mutex<Option<foxglove::WebSocketServerHandle>>,
    discovery: tokio::task::JoinHandle<()>,
    replays: ReplayServers,
    session: zenoh::Session,
    bounds: Bounds,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl std::fmt::Debug for FoxgloveLive {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FoxgloveLive").field("addr", &self.addr).finish()
    }
}

/// The id of the simulation a key `usm/v1/sims/{id}/...` belongs to.
fn sim_of(key: &str) -> Option<&str> {
    key.strip_prefix(&format!("{}/sims/", keys::ROOT)).and_then(|rest| rest.split('/').next())
}

fn channel(ctx: &Arc<Context>, topic: String, schema: Option<Schema>) -> Option<Arc<RawChannel>> {
    ctx.channel_builder(topic).message_encoding("protobuf").schema(schema).build_raw().ok()
}

fn usm_schema(t: Topic) -> Schema {
    Schema::new(t.schema(), "protobuf", usm_proto::FILE_DESCRIPTOR_SET)
}

fn robot(ctx: &Arc<Context>, info: &v1::SimInfo) -> Option<Robot> {
    use foxglove::Encode as _;
    let scenario = Scenario::from_json(&info.scenario_json).ok()?;
    let root = keys::sim_root(&info.sim_id);
    Some(Robot {
        state: channel(ctx, Topic::State.key(&info.sim_id), Some(usm_schema(Topic::State)))?,
        events: channel(ctx, Topic::Events.key(&info.sim_id), Some(usm_schema(Topic::Events)))?,
        scene: channel(ctx, format!("{root}/{SCENE_SUFFIX}"), foxglove::messages::SceneUpdate::get_schema())?,
        tf: channel(ctx, format!("{root}/{TF_SUFFIX}"), foxglove::messages::FrameTransforms::get_schema())?,
        drawing: Mutex::new(Drawing {
            builder: SceneBuilder::new(Arc::new(usm_core::model::Model::from_scenario(&scenario))),
            watched: false,
        }),
        missed: AtomicU32::new(0),
    })
}

impl FoxgloveLive {
    /// Start the Foxglove server on `addr`, its clients within `bounds` (the replays' too),
    /// and follow the bus of `session`.
    pub async fn start(
        session: zenoh::Session,
        addr: SocketAddr,
        server_id: &str,
        bounds: Bounds,
    ) -> Result<Self, FoxgloveLiveError> {
        let start_err = |reason: String| FoxgloveLiveError::Start { addr, reason };
        let ctx = Context::new();
        let handle = foxglove::WebSocketServer::new()
            .name(format!("usmd {server_id}"))
            .bind(INNER_HOST, 0)
            .context(&ctx)
            .message_backlog_size(BACKLOG)
            .start()
            .await
            .map_err(|e| start_err(e.to_string()))?;
        let inner = inner_addr(&handle);
        let front = match front::Front::bind(addr, inner, bounds).await {
            Ok(f) => f,
            Err(source) => {
                drop(handle.stop());
                return Err(FoxgloveLiveError::Bind { addr, source });
            }
        };
        let addr = front.addr;
        let robots: Robots = Arc::default();
        let replays: ReplayServers = Arc::default();
        let bus = |e: zenoh::Error| FoxgloveLiveError::Bus(e.to_string());
        let mut subscribers = Vec::new();
        for (suffix, is_state) in [(Topic::State.suffix(), true), (Topic::Events.suffix(), false)] {
            let r = robots.clone();
            let rs = replays.clone();
            let sub = session
                .declare_subscriber(format!("{}/sims/*/{suffix}", keys::ROOT))
                .callback(move |sample| {
                    let Some(id) = sim_of(sample.key_expr().as_str()) else { return };
                    let robot = r.lock().get(id).cloned();
                    let replay = rs.lock().get(id).cloned();
                    if robot.is_none() && replay.is_none() {
                        return;
                    }
                    let payload = sample.payload().to_bytes();
                    if is_state {
                        if let Some(robot) = robot {
                            robot.on_state(&payload, false);
                        }
                        if let Some(replay) = replay {
                            replay.on_state(&payload);
                        }
                    } else {
                        for robot in robot.iter().chain(replay.as_ref().map(|r| &r.robot)) {
                            robot.on_event(&payload);
                        }
                    }
                })
                .wait()
                .map_err(bus)?;
            subscribers.push(sub);
        }
        let follow =
            Follow { session: session.clone(), ctx, robots, replays: replays.clone(), host: addr.ip(), bounds };
        let discovery = tokio::spawn(discover(follow));
        tracing::info!(%addr, max_clients = bounds.max_clients, "foxglove live: ws://{addr}");
        Ok(Self {
            addr,
            front,
            handle: Mutex::new(Some(handle)),
            discovery,
            replays,
            session,
            bounds,
            _subscribers: subscribers,
        })
    }

    /// The address of a replay's own Foxglove server (with playback control), opening it
    /// now if discovery has not yet; `None` when the replay is unknown or the servers are full.
    pub async fn replay_server(&self, sim_id: &str) -> Option<SocketAddr> {
        if let Some(r) = self.replays.lock().get(sim_id) {
            return Some(r.front.addr);
        }
        let info = directory::info_of(&self.session, sim_id).await?;
        open_replay(&self.session, &self.replays, self.addr.ip(), self.bounds, &info).await
    }

    /// The address of a replay's own Foxglove server, if it has one.
    pub fn replay_server_now(&self, sim_id: &str) -> Option<SocketAddr> {
        self.replays.lock().get(sim_id).map(|r| r.front.addr)
    }

    /// Clients connected to the main Foxglove server now.
    pub fn clients(&self) -> usize {
        self.front.clients()
    }

    /// Stop serving (bounded: the crate closes its clients' connections).
    pub async fn stop(&self, timeout: Duration) {
        self.discovery.abort();
        // The relays first: the crate's last writes then find closed sockets, not full ones.
        self.front.stop();
        for r in std::mem::take(&mut *self.replays.lock()).into_values() {
            r.stop();
        }
        let handle = self.handle.lock().take();
        if let Some(h) = handle {
            if tokio::time::timeout(timeout, h.stop().wait()).await.is_err() {
                tracing::warn!("foxglove live: clients did not close in time");
            }
        }
    }
}

impl Drop for FoxgloveLive {
    fn drop(&mut self) {
        self.discovery.abort();
        self.front.stop();
        for r in std::mem::take(&mut *self.replays.lock()).into_values() {
            r.stop();
        }
        if let Some(h) = self.handle.lock().take() {
            drop(h.stop());
        }
    }
}

/// What discovery keeps up to date.
struct Follow {
    session: zenoh::Session,
    ctx: Arc<Context>,
    robots: Robots,
    replays: ReplayServers,
    host: std::net::IpAddr,
    bounds: Bounds,
}

/// Where the crate's server listens.
fn inner_addr(handle: &WebSocketServerHandle) -> SocketAddr {
    SocketAddr::new(std::net::Ipv4Addr::LOCALHOST.into(), handle.port())
}

/// Open a replay's own Foxglove server: its timeline spans the replay's window.
async fn open_replay(
    session: &zenoh::Session,
    replays: &ReplayServers,
    host: std::net::IpAddr,
    bounds: Bounds,
    info: &v1::SimInfo,
) -> Option<SocketAddr> {
    if info.replay_id.is_empty() || replays.lock().len() >= MAX_REPLAY_SERVERS {
        return None;
    }
    let ctx = Context::new();
    let robot = Arc::new(robot(&ctx, info)?);
    let (start, end) = (ns_of(info.replay_start_s), ns_of(info.replay_end_s));
    let listener = Arc::new(PlaybackListener { session: session.clone(), sim_id: info.sim_id.clone() });
    let handle = foxglove::WebSocketServer::new()
        .name(format!("usmd replay {}", info.sim_id))
        .bind(INNER_HOST, 0)
        .context(&ctx)
        .capabilities([Capability::Time])
        .playback_time_range(start, end.max(start))
        .listener(listener)
        .message_backlog_size(BACKLOG)
        .start()
        .await
        .map_err(|e| tracing::warn!(replay = %info.sim_id, "foxglove live: its server: {e}"))
        .ok()?;
    let front = match front::Front::bind(SocketAddr::new(host, 0), inner_addr(&handle), bounds).await {
        Ok(f) => f,
        Err(e) => {
            tracing::warn!(replay = %info.sim_id, "foxglove live: its server: {e}");
            drop(handle.stop());
            return None;
        }
    };
    let addr = front.addr;
    let server = Arc::new(ReplayServer { robot, handle: Mutex::new(Some(handle)), front });
    let mut map = replays.lock();
    if let Some(other) = map.get(&info.sim_id) {
        // Opened meanwhile (a REST request and discovery at once): keep that one.
        server.stop();
        return Some(other.front.addr);
    }
    map.insert(info.sim_id.clone(), server);
    tracing::info!(replay = %info.sim_id, "foxglove live: replay with playback control on ws://{addr}");
    Some(addr)
}

/// Follow the bus: channels for new simulations, removed for those gone; a Foxglove server
/// of its own for each replay.
async fn discover(f: Follow) {
    loop {
        let ids = directory::alive(&f.session)
            .await
            .map_err(|e| tracing::warn!("foxglove live: asking which simulations are alive: {e}"));
        if let Ok(ids) = ids {
            let new: Vec<String> = {
                let map = f.robots.lock();
                for (id, r) in map.iter() {
                    // `alive` returns the ids sorted.
                    if ids.binary_search(id).is_ok() {
                        r.missed.store(0, Ordering::Relaxed);
                    } else {
                        r.missed.fetch_add(1, Ordering::Relaxed);
                    }
                }
                ids.iter().filter(|id| !map.contains_key(*id)).cloned().collect()
            };
            tracing::debug!(alive = ids.len(), new = new.len(), "foxglove live: simulations on the bus");
            let room = MAX_ROBOTS.saturating_sub(f.robots.lock().len());
            // Asked all at once: a peer that does not answer costs one timeout, not one each.
            for info in directory::infos(&f.session, new.into_iter().take(room).collect()).await {
                let id = info.sim_id.clone();
                match robot(&f.ctx, &info) {
                    Some(r) => {
                        f.robots.lock().insert(id.clone(), Arc::new(r));
                    }
                    None => tracing::debug!(sim = %id, "foxglove live: its scenario does not parse"),
                }
                if !info.replay_id.is_empty() && !f.replays.lock().contains_key(&id) {
                    open_replay(&f.session, &f.replays, f.host, f.bounds, &info).await;
                }
            }
            let mut gone = Vec::new();
            f.robots.lock().retain(|id, r| {
                let keep = r.missed.load(Ordering::Relaxed) < MISSED_ROUNDS;
                if !keep {
                    r.close();
                    gone.push(id.clone());
                }
                keep
            });
            let mut replays = f.replays.lock();
            for id in gone {
                if let Some(r) = replays.remove(&id) {
                    r.stop();
                }
            }
        }
        tokio::time::sleep(DISCOVERY_PERIOD).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_name_their_simulation() {
        assert_eq!(sim_of("usm/v1/sims/a-1/state"), Some("a-1"));
        assert_eq!(sim_of("usm/v1/sims/a-1.replayab12/events"), Some("a-1.replayab12"));
        assert_eq!(sim_of("other/v1/sims/a-1/state"), None);
        assert_eq!(ns_of(1.5), 1_500_000_000);
        assert_eq!(ns_of(f64::NAN), 0);
        assert_eq!(ns_of(-1.0), 0);
        assert_eq!(ns_of(1e300), u64::MAX);
    }
}
