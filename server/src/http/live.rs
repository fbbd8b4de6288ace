//! `/v1/live`: a WebSocket that streams the states of the simulations a page watches, drawn
//! to scale: each state as the links' positions (the core's kinematics), the effector forces,
//! the guidance outputs and the line-of-sight target, decimated to what a screen needs.
//!
//! A page sends `{"watch": ["ID", ...]}` (at most [`MAX_WATCHED`]; a new message replaces the
//! list). For each simulation it first gets a `model` message (links, effectors, path,
//! current), then `state` messages at most [`MAX_RATE_HZ`] a second. The simulation is found
//! on the bus (its `info` queryable), so a simulation of a connected server can be watched
//! too. Each page has a bounded queue that drops its oldest message when the page falls
//! behind, and a send that does not complete within [`SEND_TIMEOUT`] closes the page's
//! socket: a slow or frozen tab never slows a simulation, the bus or another page.
//!
//! Owns the pages' sockets and their Zenoh subscriptions; never a simulation's lock.

use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::ws::{Message as WsMessage, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use parking_lot::Mutex;
use serde_json::{json, Value};
use usm_core::guidance::{line_of_sight, LinePath};
use usm_core::kinematics::LinkFrames;
use usm_core::model::Model;
use usm_core::scenario::PathSpec;
use usm_core::Scenario;
use usm_proto::v1;
use usm_proto::vocab::status_name_of;
use usm_proto::Message as _;

use super::common::{ApiState, Problem};
use crate::keys;

/// Most simulations one page watches at once.
pub const MAX_WATCHED: usize = 16;
/// Most states a second a page gets of one simulation.
pub const MAX_RATE_HZ: f64 = 30.0;
/// Most messages queued for one page; past it the oldest is dropped.
pub const QUEUE: usize = 256;
/// A page that does not take a message within this long is disconnected.
pub const SEND_TIMEOUT: Duration = Duration::from_secs(5);
/// Largest message a page may send [bytes].
const MAX_PAGE_MESSAGE: usize = 16 * 1024;
/// How long finding a simulation on the bus may take.
const INFO_TIMEOUT: Duration = Duration::from_secs(2);

/// The messages waiting for one page: bounded, the oldest dropped first.
#[derive(Debug, Default)]
struct Outbox {
    queue: Mutex<VecDeque<String>>,
    ready: tokio::sync::Notify,
    dropped: std::sync::atomic::AtomicU64,
}

impl Outbox {
    fn push(&self, text: String) {
        {
            let mut q = self.queue.lock();
            if q.len() >= QUEUE {
                q.pop_front();
                self.dropped.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
            q.push_back(text);
        }
        self.ready.notify_one();
    }

    fn pop(&self) -> Option<String> {
        self.queue.lock().pop_front()
    }
}

/// `GET /v1/live`: upgrade to the live WebSocket (within the server's limit of pages).
pub(super) async fn live(State(st): State<ApiState>, ws: WebSocketUpgrade) -> Response {
    let Ok(permit) = st.live_pages.clone().try_acquire_owned() else {
        let mut p = Problem::new(StatusCode::TOO_MANY_REQUESTS, "the server has as many live pages open as it allows");
        p.limit = Some(format!("{} pages", st.registry.limits.max_live_pages));
        return p.into_response();
    };
    ws.max_message_size(MAX_PAGE_MESSAGE)
        .on_upgrade(move |socket| async move {
            page(socket, st).await;
            drop(permit);
        })
        .into_response()
}

/// One simulation a page watches: its subscription (dropping it undeclares).
struct Watch {
    _states: zenoh::pubsub::Subscriber<()>,
}

async fn page(mut socket: WebSocket, st: ApiState) {
    let out = Arc::new(Outbox::default());
    let mut watched: BTreeMap<String, Watch> = BTreeMap::new();
    loop {
        tokio::select! {
            incoming = socket.recv() => {
                let Some(Ok(msg)) = incoming else { break };
                match msg {
                    WsMessage::Text(text) => {
                        let ids = match parse_watch(text.as_str()) {
                            Ok(ids) => ids,
                            Err(why) => {
                                out.push(json!({"type": "error", "message": why}).to_string());
                                continue;
                            }
                        };
                        watched.retain(|id, _| ids.contains(id));
                        for id in ids {
                            if watched.contains_key(&id) {
                                continue;
                            }
                            match watch(&st, &id, out.clone()).await {
                                Ok(w) => {
                                    watched.insert(id, w);
                                }
                                Err(why) => out.push(json!({"type": "error", "sim": id, "message": why}).to_string()),
                            }
                        }
                    }
                    WsMessage::Close(_) => break,
                    _ => {}
                }
            }
            () = out.ready.notified() => {
                while let Some(text) = out.pop() {
                    match tokio::time::timeout(SEND_TIMEOUT, socket.send(WsMessage::Text(text.into()))).await {
                        Ok(Ok(())) => {}
                        // Gone, or too slow to take a message in SEND_TIMEOUT: let it go.
                        _ => return,
                    }
                }
            }
        }
    }
}

/// The ids of a `{"watch": [...]}` message, or why it is not one.
fn parse_watch(text: &str) -> Result<Vec<String>, String> {
    let v: Value = serde_json::from_str(text).map_err(|e| format!("not JSON: {e}"))?;
    let list = v.get("watch").and_then(Value::as_array).ok_or("expected {\"watch\": [simulation ids]}")?;
    if list.len() > MAX_WATCHED {
        return Err(format!("watch: at most {MAX_WATCHED} simulations at once, got {}", list.len()));
    }
    list.iter()
        .map(|x| {
            x.as_str()
                .filter(|s| {
                    !s.is_empty() && s.len() <= 128 && s.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
                })
                .map(str::to_owned)
                .ok_or_else(|| format!("watch: {x} is not a simulation id"))
        })
        .collect()
}

/// What a page needs to draw one simulation, from its scenario.
struct Drawing {
    model: Arc<Model>,
    path: Option<(LinePath, f64)>,
}

/// Find a simulation on the bus, send the page its model and subscribe to its states.
async fn watch(st: &ApiState, id: &str, out: Arc<Outbox>) -> Result<Watch, String> {
    let session = &st.registry.session;
    let replies =
        session.get(keys::info(id)).timeout(INFO_TIMEOUT).await.map_err(|e| format!("simulation {id}: {e}"))?;
    let reply = replies.recv_async().await.map_err(|_| format!("no simulation {id} answered"))?;
    let sample =
        reply.result().map_err(|e| format!("simulation {id}: {}", e.payload().try_to_string().unwrap_or_default()))?;
    let info = v1::SimInfo::decode(&*sample.payload().to_bytes()).map_err(|e| format!("simulation {id}: {e}"))?;
    let scenario = Scenario::from_json(&info.scenario_json).map_err(|e| format!("simulation {id}: {e}"))?;
    let drawing = Drawing {
        model: Arc::new(Model::from_scenario(&scenario)),
        path: scenario.control.guidance.as_ref().map(|g| match &g.path {
            PathSpec::Line(l) => (LinePath { through_m: l.through, angle_rad: l.angle }, g.lookahead),
        }),
    };
    out.push(model_message(id, &info, &scenario, &drawing));
    // Zenoh calls the callback from its threads (one at a time per subscriber).
    let scratch = Mutex::new((LinkFrames::with_links(drawing.model.link_count()), None::<Instant>));
    let period = Duration::from_secs_f64(1.0 / MAX_RATE_HZ);
    let sim = id.to_owned();
    let states = session
        .declare_subscriber(keys::state(id))
        .callback(move |sample| {
            let now = Instant::now();
            let mut scratch = scratch.lock();
            let (frames, last) = &mut *scratch;
            if last.is_some_and(|t| now.duration_since(t) < period) {
                return;
            }
            let Ok(s) = v1::State::decode(&*sample.payload().to_bytes()) else { return };
            if let Some(text) = state_message(&sim, &s, &drawing, frames) {
                *last = Some(now);
                out.push(text);
            }
        })
        .await
        .map_err(|e| format!("simulation {id}: {e}"))?;
    Ok(Watch { _states: states })
}

fn round(x: f64) -> f64 {
    (x * 1e4).round() / 1e4
}

fn model_message(id: &str, info: &v1::SimInfo, scenario: &Scenario, d: &Drawing) -> String {
    let links: Vec<Value> = d
        .model
        .links
        .iter()
        .enumerate()
        .map(|(i, l)| {
            let a = match &scenario.links {
                usm_core::scenario::LinksSpec::Uniform(u) => u.semi_axes[0],
                usm_core::scenario::LinksSpec::PerLink(v) => v.get(i).map_or(0.03, |s| s.semi_axes[0]),
            };
            json!({"half_length": l.half_length_m, "half_width": a})
        })
        .collect();
    let effectors: Vec<Value> = d
        .model
        .effectors
        .iter()
        .map(|e| json!({"link": e.link, "angle": e.angle_rad, "max_force": e.max_force_n}))
        .collect();
    json!({
        "type": "model",
        "sim": id,
        "name": info.name,
        "server": info.server_id,
        "mode": info.mode,
        "step_hz": info.step_hz,
        "links": links,
        "effectors": effectors,
        "path": d.path.as_ref().map(|(p, lookahead)| json!({"through": p.through_m, "angle": p.angle_rad, "lookahead": lookahead})),
        "current": d.model.current_mps,
    })
    .to_string()
}

fn state_message(id: &str, s: &v1::State, d: &Drawing, frames: &mut LinkFrames) -> Option<String> {
    let n = d.model.link_count();
    if s.psi.len() != n {
        return None;
    }
    let p = s.p_cm.map_or([0.0; 2], |v| [v.x, v.y]);
    let zeros = vec![0.0; n];
    frames.update(&d.model, &s.psi, p, &zeros, [0.0; 2]);
    let xy: Vec<f64> = frames.position_m.iter().flat_map(|q| [round(q[0]), round(q[1])]).collect();
    let carrot = d.path.as_ref().map(|(path, lookahead)| {
        let g = line_of_sight(path, *lookahead, p);
        [round(g.carrot_m[0]), round(g.carrot_m[1])]
    });
    Some(
        json!({
            "type": "state",
            "sim": id,
            "step": s.step,
            "t": s.time_s,
            "status": status_name_of(s.status),
            "p": [round(p[0]), round(p[1])],
            "xy": xy,
            "psi": s.psi.iter().map(|x| round(*x)).collect::<Vec<_>>(),
            "q": s.joint_angles.iter().map(|x| round(*x)).collect::<Vec<_>>(),
            "f": s.effector_forces.iter().map(|x| round(*x)).collect::<Vec<_>>(),
            "e": round(s.cross_track),
            "href": round(s.heading_ref),
            "head": round(s.psi[n - 1]),
            "carrot": carrot,
            "replay": !s.replay_id.is_empty(),
        })
        .to_string(),
    )
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn a_watch_message_is_checked() {
        assert_eq!(parse_watch(r#"{"watch": ["a-1", "b-2.replay1"]}"#).unwrap(), vec!["a-1", "b-2.replay1"]);
        assert!(parse_watch("nope").unwrap_err().contains("not JSON"));
        assert!(parse_watch(r#"{"watch": [1]}"#).unwrap_err().contains("not a simulation id"));
        assert!(parse_watch(r#"{"watch": ["a/b"]}"#).is_err());
        let many = format!(r#"{{"watch": [{}]}}"#, (0..17).map(|i| format!("\"s-{i}\"")).collect::<Vec<_>>().join(","));
        assert!(parse_watch(&many).unwrap_err().contains("at most 16"));
    }

    #[test]
    fn a_full_outbox_drops_the_oldest() {
        let o = Outbox::default();
        for k in 0..(QUEUE + 5) {
            o.push(k.to_string());
        }
        assert_eq!(o.pop().as_deref(), Some("5"));
        assert_eq!(o.dropped.load(std::sync::atomic::Ordering::Relaxed), 5);
    }

    /// The links drawn are where the core's kinematics puts them, and the CM is their
    /// mass-weighted mean (eq. 1): an independent check of the positions sent.
    #[test]
    fn the_drawn_links_have_the_robots_centre_of_mass() {
        let scenario = Scenario::from_json(include_str!("../../../scenarios/paper-case-1.json")).unwrap();
        let d = Drawing { model: Arc::new(Model::from_scenario(&scenario)), path: None };
        let n = d.model.link_count();
        let s = v1::State {
            psi: (0..n).map(|i| 0.1 * i as f64).collect(),
            p_cm: Some(v1::Vec2 { x: 1.5, y: -2.0 }),
            ..Default::default()
        };
        let mut frames = LinkFrames::with_links(n);
        let v: Value = serde_json::from_str(&state_message("s-1", &s, &d, &mut frames).unwrap()).unwrap();
        let xy: Vec<f64> = v["xy"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        let (mut cx, mut cy) = (0.0, 0.0);
        for i in 0..n {
            cx += d.model.mass_fraction[i] * xy[2 * i];
            cy += d.model.mass_fraction[i] * xy[2 * i + 1];
        }
        assert!((cx - 1.5).abs() < 1e-3 && (cy + 2.0).abs() < 1e-3, "{cx} {cy}");
        // Neighbouring centres are l_i + l_{i+1} apart (the joint constraint (3)).
        for i in 0..n - 1 {
            let dist = (xy[2 * i + 2] - xy[2 * i]).hypot(xy[2 * i + 3] - xy[2 * i + 1]);
            let want = d.model.links[i].half_length_m + d.model.links[i + 1].half_length_m;
            assert!((dist - want).abs() < 1e-3, "{i}: {dist} vs {want}");
        }
    }
}
