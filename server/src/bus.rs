//! The Zenoh side: command subscribers, the info and control queryables, liveliness.
//!
//! One wildcard subscriber and two wildcard queryables serve every simulation of this
//! server (not one per simulation): their callbacks look the simulation up in the
//! registry. A key for a simulation this server does not host is answered only when no
//! live server could host it (its id names this server or an unknown one), so that several
//! connected servers do not answer for each other.
//!
//! Owns the Zenoh declarations of the server; never holds a simulation's lock for longer
//! than a bounded wait, never steps a simulation (step requests go to the scheduler).

use std::sync::Arc;

use usm_proto::v1::{self, ControlAction, EventKind};
use usm_proto::Message;
use zenoh::Wait;

use usm_proto::vocab::{CommandKind, Topic};

use crate::hosting::StepOutput;
use crate::keys;
use crate::registry::{Control, Registry};

/// Declarations kept alive for the server's lifetime.
#[derive(Debug)]
pub struct BusHandles {
    _commands: zenoh::pubsub::Subscriber<()>,
    _info: zenoh::query::Queryable<()>,
    _control: zenoh::query::Queryable<()>,
    _servers: zenoh::pubsub::Subscriber<()>,
    _token: zenoh::liveliness::LivelinessToken,
}

/// Whether this server must answer for a simulation id it does not host.
fn answers_for_unknown(reg: &Registry, sim_id: &str) -> bool {
    // A replay answers for itself, wherever it runs.
    if crate::replay::is_replay_id(sim_id) {
        return false;
    }
    match keys::issuing_server(sim_id) {
        Some(s) if s == reg.server_id => true,
        Some(s) => !reg.live_servers.read().contains(s),
        None => true,
    }
}

fn reject_unknown(reg: &Registry, sim_id: &str, key: &str, what: &str) {
    let ev = v1::Event {
        sim_id: sim_id.to_owned(),
        kind: EventKind::CommandRejected as i32,
        message: format!("rejected {what}: no simulation {sim_id:?} (server {})", reg.server_id),
        key: key.to_owned(),
        ..Default::default()
    };
    if let Err(e) = reg.session.put(keys::events(sim_id), ev.encode_to_vec()).wait() {
        tracing::warn!("publishing event: {e}");
    }
}

pub fn declare(reg: &Arc<Registry>) -> anyhow::Result<BusHandles> {
    let session = reg.session.clone();
    let zerr = |e: zenoh::Error| anyhow::anyhow!("zenoh: {e}");

    let r = reg.clone();
    let commands = session
        .declare_subscriber(keys::ALL_COMMANDS)
        .callback(move |sample| {
            let key = sample.key_expr().as_str().to_owned();
            let Some((sim_id, rest)) = keys::parse_sim_key(&key) else { return };
            let kind = Topic::from_suffix(rest).and_then(Topic::command);
            let payload = sample.payload().to_bytes();
            match (r.get(sim_id), kind) {
                (Some(entry), Some(kind)) => {
                    {
                        // Queued under the lock: a step of a worker cannot slip its state
                        // in between the command and what the command produced.
                        let Some(mut h) = entry.hosted.try_lock_for(crate::registry::COMMAND_LOCK_WAIT) else {
                            tracing::warn!(sim = %entry.id, "command dropped: the simulation is inside a step that has not returned");
                            return;
                        };
                        let out = h.command(kind, &payload, &key).unwrap_or_else(|ev| StepOutput {
                            state: None,
                            events: vec![ev],
                        });
                        entry.enqueue(out);
                    }
                    entry.flush();
                }
                (Some(entry), None) => {
                    let ev = {
                        let Some(mut h) = entry.hosted.try_lock_for(crate::registry::COMMAND_LOCK_WAIT) else { return };
                        let known: Vec<&str> = CommandKind::ALL.iter().map(|k| k.topic().suffix()).collect();
                        h.reject_command(format!("unknown command key {rest:?}: use {}", known.join(", ")), &key)
                    };
                    entry.publish_event(ev);
                }
                (None, _) => {
                    if answers_for_unknown(&r, sim_id) {
                        reject_unknown(&r, sim_id, &key, "command");
                    }
                }
            }
        })
        .wait()
        .map_err(zerr)?;

    let r = reg.clone();
    let info = session
        .declare_queryable(keys::ALL_INFO)
        .callback(move |query| {
            let key = query.key_expr().as_str().to_owned();
            let Some((sim_id, _)) = keys::parse_sim_key(&key) else { return };
            match r.get(sim_id) {
                Some(entry) => {
                    let Some(h) = entry.hosted.try_lock_for(crate::registry::LOCK_WAIT) else {
                        let _ = query
                            .reply_err(format!(
                                "simulation {sim_id} is inside a step that has not returned; try again later"
                            ))
                            .wait();
                        return;
                    };
                    let info = h.info(&r.server_id);
                    drop(h);
                    if let Err(e) = query.reply(key.clone(), info.encode_to_vec()).wait() {
                        tracing::warn!("info reply: {e}");
                    }
                }
                None if answers_for_unknown(&r, sim_id) => {
                    let _ = query.reply_err(format!("no simulation {sim_id:?}")).wait();
                }
                None => {}
            }
        })
        .wait()
        .map_err(zerr)?;

    let r = reg.clone();
    let control = session
        .declare_queryable(keys::ALL_CONTROL)
        .callback(move |query| {
            let key = query.key_expr().as_str().to_owned();
            let Some((sim_id, _)) = keys::parse_sim_key(&key) else { return };
            if r.get(sim_id).is_none() && !answers_for_unknown(&r, sim_id) {
                return;
            }
            let payload = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            // A step request is answered when its last step is published (by the scheduler's
            // thread that publishes it), never waited for here.
            let reply = match decode_control(&payload) {
                Ok(Request::Step(steps)) => {
                    let slot = Arc::new(parking_lot::Mutex::new(Some(query)));
                    let answer = slot.clone();
                    let done: crate::registry::StepDone = Box::new(move |result| {
                        if let Some(q) = answer.lock().take() {
                            send_control_reply(&q, &control_reply(result));
                        }
                    });
                    match r.step(sim_id, steps, done) {
                        Ok(()) => return,
                        Err(e) => {
                            // Refused before it started: answered here.
                            if let Some(q) = slot.lock().take() {
                                send_control_reply(&q, &control_reply(Err(e.to_string())));
                            }
                            return;
                        }
                    }
                }
                Ok(Request::Control(op)) => control_reply(r.control(sim_id, op).map_err(|e| e.to_string())),
                Err(e) => control_reply(Err(e)),
            };
            send_control_reply(&query, &reply);
        })
        .wait()
        .map_err(zerr)?;

    let r = reg.clone();
    let servers = session
        .liveliness()
        .declare_subscriber(keys::ALL_SERVERS)
        .history(true)
        .callback(move |sample| {
            let key = sample.key_expr().as_str();
            let Some(id) = key.strip_prefix(keys::SERVERS_PREFIX) else { return };
            let mut live = r.live_servers.write();
            match sample.kind() {
                zenoh::sample::SampleKind::Put => {
                    live.insert(id.to_owned());
                }
                zenoh::sample::SampleKind::Delete => {
                    if id != r.server_id {
                        live.remove(id);
                    }
                }
            }
        })
        .wait()
        .map_err(zerr)?;

    let token = session.liveliness().declare_token(keys::server(&reg.server_id)).wait().map_err(zerr)?;
    Ok(BusHandles { _commands: commands, _info: info, _control: control, _servers: servers, _token: token })
}

fn send_control_reply(query: &zenoh::query::Query, reply: &v1::ControlReply) {
    if let Err(e) = query.reply(query.key_expr().clone(), reply.encode_to_vec()).wait() {
        tracing::warn!("control reply: {e}");
    }
}

fn control_reply(result: Result<v1::SimInfo, String>) -> v1::ControlReply {
    match result {
        Ok(info) => v1::ControlReply { ok: true, error: String::new(), info: Some(info) },
        Err(e) => v1::ControlReply { ok: false, error: e, info: None },
    }
}

/// What a control request asks for.
enum Request {
    Control(Control),
    Step(u32),
}

fn decode_control(payload: &[u8]) -> Result<Request, String> {
    let req: v1::ControlRequest = usm_proto::decode("ControlRequest", payload).map_err(|e| e.to_string())?;
    Ok(match ControlAction::try_from(req.action) {
        Ok(ControlAction::Pause) => Request::Control(Control::Pause),
        Ok(ControlAction::Resume) => Request::Control(Control::Resume),
        Ok(ControlAction::Reset) => Request::Control(Control::Reset),
        Ok(ControlAction::Step) => Request::Step(req.steps.max(1)),
        Ok(ControlAction::SetRealTimeFactor) => Request::Control(Control::SetRealTimeFactor(req.real_time_factor)),
        Ok(ControlAction::Seek) => return Err("seek applies to replays only".into()),
        _ => return Err(format!("unknown control action {}", req.action)),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Fuzz (seeded, bounded): random control payloads decode to a request or an error that
    /// says why; never a panic.
    #[test]
    fn random_control_payloads_never_panic() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(16);
        let mut errors = 0;
        for round in 0..2000 {
            let payload: Vec<u8> = if round % 2 == 0 {
                (0..rng.random_range(0..48)).map(|_| rng.random::<u8>()).collect()
            } else {
                v1::ControlRequest {
                    action: rng.random_range(-2..10),
                    steps: rng.random(),
                    real_time_factor: f64::from_bits(rng.random()),
                    seek_time_s: f64::from_bits(rng.random()),
                }
                .encode_to_vec()
            };
            if let Err(e) = decode_control(&payload) {
                assert!(!e.is_empty());
                errors += 1;
            }
        }
        assert!(errors > 0);
    }
}
