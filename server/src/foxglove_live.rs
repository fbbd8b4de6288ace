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
//! to that robot's scene. Slow Foxglove clients lose messages, never block: each has the
//! crate's bounded backlog ([`BACKLOG`]). It only publishes: no client publishing, services
//! or parameters.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use foxglove::{Context, PartialMetadata, RawChannel, Schema};
use parking_lot::Mutex;
use usm_core::Scenario;
use usm_proto::v1;
use usm_proto::vocab::{Topic, SCENE_SUFFIX, TF_SUFFIX};
use usm_proto::Message as _;
use zenoh::Wait as _;

use crate::keys;
use crate::recording::scene::SceneBuilder;

/// Messages a Foxglove client may be behind before the oldest are dropped.
pub const BACKLOG: usize = 1024;
/// Most robots shown at once (this server's, its peers' and replays together).
pub const MAX_ROBOTS: usize = 1024;
/// How often the bus is asked which simulations exist.
const DISCOVERY_PERIOD: Duration = Duration::from_secs(1);
/// Rounds a simulation may miss before its channels are removed.
const MISSED_ROUNDS: u32 = 3;

#[derive(Debug, thiserror::Error)]
pub enum FoxgloveLiveError {
    #[error("foxglove server on {addr}: {reason}")]
    Start { addr: SocketAddr, reason: String },
    #[error("zenoh: {0}")]
    Bus(String),
}

/// One robot's channels.
struct Robot {
    state: Arc<RawChannel>,
    events: Arc<RawChannel>,
    scene: Arc<RawChannel>,
    tf: Arc<RawChannel>,
    builder: Mutex<SceneBuilder>,
    /// Whether the scene had a subscriber at the last state (a new one gets the links declared).
    scene_watched: Mutex<bool>,
    missed: Mutex<u32>,
}

impl Robot {
    fn close(&self) {
        for c in [&self.state, &self.events, &self.scene, &self.tf] {
            c.close();
        }
    }

    fn on_state(&self, payload: &[u8]) {
        let watched = self.scene.has_sinks() || self.tf.has_sinks();
        if !watched && !self.state.has_sinks() {
            *self.scene_watched.lock() = false;
            return;
        }
        let Ok(s) = v1::State::decode(payload) else { return };
        let log_ns = ns_of(s.time_s);
        self.state.log_with_meta(payload, PartialMetadata::with_log_time(log_ns));
        if !watched {
            *self.scene_watched.lock() = false;
            return;
        }
        let mut b = self.builder.lock();
        {
            let mut was = self.scene_watched.lock();
            if !*was {
                b.redeclare();
                *was = true;
            }
        }
        if let Some(m) = b.draw(&s, log_ns) {
            if let Some(scene) = &m.scene {
                self.scene.log_with_meta(scene, PartialMetadata::with_log_time(log_ns));
            }
            self.tf.log_with_meta(&m.tf, PartialMetadata::with_log_time(log_ns));
        }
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

/// The running Foxglove server; dropping it stops it.
pub struct FoxgloveLive {
    pub addr: SocketAddr,
    handle: Option<foxglove::WebSocketServerHandle>,
    discovery: tokio::task::JoinHandle<()>,
    robots: Robots,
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
        builder: Mutex::new(SceneBuilder::new(Arc::new(usm_core::model::Model::from_scenario(&scenario)))),
        scene_watched: Mutex::new(false),
        missed: Mutex::new(0),
    })
}

impl FoxgloveLive {
    /// Start the Foxglove server on `addr` and follow the bus of `session`.
    pub async fn start(session: zenoh::Session, addr: SocketAddr, server_id: &str) -> Result<Self, FoxgloveLiveError> {
        let start_err = |reason: String| FoxgloveLiveError::Start { addr, reason };
        let ctx = Context::new();
        let handle = foxglove::WebSocketServer::new()
            .name(format!("usmd {server_id}"))
            .bind(addr.ip().to_string(), addr.port())
            .context(&ctx)
            .message_backlog_size(BACKLOG)
            .start()
            .await
            .map_err(|e| start_err(e.to_string()))?;
        let addr = SocketAddr::new(addr.ip(), handle.port());
        let robots: Robots = Arc::default();
        let bus = |e: zenoh::Error| FoxgloveLiveError::Bus(e.to_string());
        let mut subscribers = Vec::new();
        for (suffix, is_state) in [(Topic::State.suffix(), true), (Topic::Events.suffix(), false)] {
            let r = robots.clone();
            let sub = session
                .declare_subscriber(format!("{}/sims/*/{suffix}", keys::ROOT))
                .callback(move |sample| {
                    let Some(id) = sim_of(sample.key_expr().as_str()) else { return };
                    let Some(robot) = r.lock().get(id).cloned() else { return };
                    let payload = sample.payload().to_bytes();
                    if is_state {
                        robot.on_state(&payload);
                    } else {
                        robot.on_event(&payload);
                    }
                })
                .wait()
                .map_err(bus)?;
            subscribers.push(sub);
        }
        let discovery = tokio::spawn(discover(session, ctx, robots.clone()));
        tracing::info!(%addr, "foxglove live: ws://{addr}");
        Ok(Self { addr, handle: Some(handle), discovery, robots, _subscribers: subscribers })
    }

    /// Ids of the simulations shown now.
    pub fn robots(&self) -> Vec<String> {
        let mut ids: Vec<String> = self.robots.lock().keys().cloned().collect();
        ids.sort();
        ids
    }

    /// Stop serving (bounded: the crate closes its clients' connections).
    pub async fn stop(mut self, timeout: Duration) {
        self.discovery.abort();
        if let Some(h) = self.handle.take() {
            if tokio::time::timeout(timeout, h.stop().wait()).await.is_err() {
                tracing::warn!("foxglove live: clients did not close in time");
            }
        }
    }
}

impl Drop for FoxgloveLive {
    fn drop(&mut self) {
        self.discovery.abort();
        if let Some(h) = self.handle.take() {
            drop(h.stop());
        }
    }
}

/// The ids of the simulations alive on the bus (their liveliness tokens).
async fn alive(session: &zenoh::Session) -> Option<Vec<String>> {
    let prefix = format!("{}/sims/", keys::ROOT);
    let replies = match session.liveliness().get(format!("{prefix}*")).timeout(Duration::from_secs(2)).await {
        Ok(r) => r,
        Err(e) => {
            tracing::warn!("foxglove live: asking which simulations are alive: {e}");
            return None;
        }
    };
    let mut ids = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            if let Some(id) = sample.key_expr().as_str().strip_prefix(&prefix) {
                ids.push(id.to_owned());
            }
        }
        if ids.len() > MAX_ROBOTS {
            break;
        }
    }
    Some(ids)
}

/// One simulation's info (queryables answer only their own key, never a wildcard).
async fn info_of(session: &zenoh::Session, sim_id: &str) -> Option<v1::SimInfo> {
    let replies = session.get(keys::info(sim_id)).timeout(Duration::from_secs(2)).await.ok()?;
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            if let Ok(info) = v1::SimInfo::decode(&*sample.payload().to_bytes()) {
                return Some(info);
            }
        }
    }
    None
}

/// Follow the bus: channels for new simulations, removed for those gone.
async fn discover(session: zenoh::Session, ctx: Arc<Context>, robots: Robots) {
    loop {
        if let Some(ids) = alive(&session).await {
            let new: Vec<String> = {
                let map = robots.lock();
                for (id, r) in map.iter() {
                    let mut missed = r.missed.lock();
                    *missed = if ids.contains(id) { 0 } else { *missed + 1 };
                }
                ids.iter().filter(|id| !map.contains_key(*id)).cloned().collect()
            };
            tracing::debug!(alive = ids.len(), new = new.len(), "foxglove live: simulations on the bus");
            for id in new {
                if robots.lock().len() >= MAX_ROBOTS {
                    break;
                }
                let Some(info) = info_of(&session, &id).await else { continue };
                match robot(&ctx, &info) {
                    Some(r) => {
                        robots.lock().insert(id, Arc::new(r));
                    }
                    None => tracing::debug!(sim = %id, "foxglove live: its scenario does not parse"),
                }
            }
            robots.lock().retain(|_, r| {
                let keep = *r.missed.lock() < MISSED_ROUNDS;
                if !keep {
                    r.close();
                }
                keep
            });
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
