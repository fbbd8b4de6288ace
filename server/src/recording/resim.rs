//! `usmd run --from FILE.mcap`: re-simulate a recorded session with its recorded commands,
//! step for step, and check that the new states equal the recorded ones bit for bit.
//!
//! The session is replayed through the same [`Hosted`] code that ran it, driven by the
//! recording: commands at the step they took effect, watchdog trips (events with key
//! `trip`) at the step they happened, resets where they were. Wall-clock decisions are
//! never re-taken, so the check is exact.

use std::time::Instant;

use usm_proto::v1::{self, EventKind};
use usm_proto::Message;

use usm_proto::vocab::Topic;

use super::reader::{RecordedSession, SessionFileError};
use crate::hosting::{Hosted, Status};

#[derive(Debug, thiserror::Error)]
pub enum ResimError {
    #[error(transparent)]
    File(#[from] SessionFileError),
    #[error("{path}: the recorded scenario is invalid: {source}")]
    Scenario { path: String, source: usm_core::ScenarioError },
    #[error("{path}: the recording starts at step {step} (it was started on a running simulation); re-simulation needs a session recorded from its first step")]
    StartsLate { path: String, step: u64 },
    #[error("{path}: message {index} ({topic}) cannot be decoded: {reason}")]
    Undecodable { path: String, index: usize, topic: String, reason: String },
}

/// The first difference between a recorded and a re-simulated state.
#[derive(Debug, Clone, PartialEq)]
pub struct Difference {
    pub step: u64,
    pub field: String,
    pub recorded: String,
    pub resimulated: String,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ResimReport {
    pub sim_id: String,
    pub steps: u64,
    pub states_compared: u64,
    pub commands_applied: u64,
    pub first_difference: Option<Difference>,
    /// The recorder dropped messages: an exact re-simulation cannot be promised.
    pub lossy: bool,
    /// The file was cut short (crash); everything before the damage was checked.
    pub truncated: Option<String>,
}

impl ResimReport {
    pub fn matches(&self) -> bool {
        self.first_difference.is_none()
    }
}

impl std::fmt::Display for ResimReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "recording of       {}", self.sim_id)?;
        writeln!(f, "re-simulated       {} steps, {} recorded commands applied", self.steps, self.commands_applied)?;
        if let Some(t) = &self.truncated {
            writeln!(f, "file               cut short ({t}); checked up to the damage")?;
        }
        if self.lossy {
            writeln!(f, "warning            the recorder dropped messages in this session")?;
        }
        match &self.first_difference {
            None => write!(f, "determinism        all {} recorded states match bit for bit", self.states_compared),
            Some(d) => write!(
                f,
                "determinism        MISMATCH: first difference at step {} in {}: recorded {}, re-simulated {} ({} states matched before)",
                d.step, d.field, d.recorded, d.resimulated, self.states_compared
            ),
        }
    }
}

/// The parts of a state that a re-simulation must reproduce (wall time and status aside).
fn comparable(mut s: v1::State) -> v1::State {
    s.publish_time_ns = 0;
    s.status = 0;
    s.replay_id.clear();
    s
}

fn first_field_difference(a: &v1::State, b: &v1::State) -> (String, String, String) {
    let vecs: [(&str, &[f64], &[f64]); 5] = [
        ("psi", &a.psi, &b.psi),
        ("psi_dot", &a.psi_dot, &b.psi_dot),
        ("joint_angles", &a.joint_angles, &b.joint_angles),
        ("effector_forces", &a.effector_forces, &b.effector_forces),
        ("joint_torques", &a.joint_torques, &b.joint_torques),
    ];
    let pa = a.p_cm.unwrap_or_default();
    let pb = b.p_cm.unwrap_or_default();
    for (name, x, y) in [("p_cm.x", pa.x, pb.x), ("p_cm.y", pa.y, pb.y)] {
        if x.to_bits() != y.to_bits() {
            return (name.into(), format!("{x:e}"), format!("{y:e}"));
        }
    }
    for (name, x, y) in vecs {
        if x.len() != y.len() {
            return (name.into(), format!("{} values", x.len()), format!("{} values", y.len()));
        }
        if let Some(i) = x.iter().zip(y).position(|(p, q)| p.to_bits() != q.to_bits()) {
            return (format!("{name}[{i}]"), format!("{:e}", x[i]), format!("{:e}", y[i]));
        }
    }
    if a.step != b.step {
        return ("step".into(), a.step.to_string(), b.step.to_string());
    }
    ("another field".into(), format!("{a:?}"), format!("{b:?}"))
}

/// Re-simulate a recorded session and compare every recorded state.
pub fn resimulate(rec: &RecordedSession) -> Result<ResimReport, ResimError> {
    let path = rec.path.display().to_string();
    let (json, _) = rec.usm_session()?;
    let scenario =
        usm_core::Scenario::from_json(json).map_err(|source| ResimError::Scenario { path: path.clone(), source })?;
    let sim_id = rec.sim_id().unwrap_or("").to_owned();
    let mut h = Hosted::new_driven(sim_id.clone(), scenario)
        .map_err(|source| ResimError::Scenario { path: path.clone(), source })?;
    let step_hz = h.sim().step_hz();
    let prefix = format!("{}/", crate::keys::sim_root(&sim_id));
    let mut report = ResimReport {
        sim_id: sim_id.clone(),
        steps: 0,
        states_compared: 0,
        commands_applied: 0,
        first_difference: None,
        lossy: false,
        truncated: rec.truncated.clone(),
    };
    let now = Instant::now();
    let undecodable = |index: usize, topic: &str, e: &dyn std::fmt::Display| ResimError::Undecodable {
        path: path.clone(),
        index,
        topic: topic.to_owned(),
        reason: e.to_string(),
    };
    let mut seen_state = false;
    // Take steps until the simulation is at `target` (a fault stops it where it is).
    let advance = |h: &mut Hosted, target: u64, report: &mut ResimReport| {
        while h.sim().state().step < target && !matches!(h.status, Status::Faulted | Status::Finished) {
            h.step(now);
            report.steps += 1;
        }
    };
    for (index, m) in rec.messages.iter().enumerate() {
        let Some(suffix) = m.topic.strip_prefix(&prefix) else { continue };
        let Some(topic) = Topic::from_suffix(suffix) else { continue };
        // The step a message belongs to, from its log time (floor(step 1e9 / hz) is at most
        // a nanosecond short, so rounding inverts it exactly).
        let step_of = |log_ns: u64| {
            u64::try_from((u128::from(log_ns) * u128::from(step_hz) + 500_000_000) / 1_000_000_000).unwrap_or(u64::MAX)
        };
        match topic {
            Topic::State => {
                let recorded = v1::State::decode(m.data.as_slice()).map_err(|e| undecodable(index, &m.topic, &e))?;
                if !seen_state && recorded.step != 0 {
                    return Err(ResimError::StartsLate { path, step: recorded.step });
                }
                seen_state = true;
                advance(&mut h, recorded.step, &mut report);
                let mine = h.state_message();
                let (a, b) = (comparable(recorded), comparable(mine));
                if a.encode_to_vec() != b.encode_to_vec() {
                    let (field, r, s) = first_field_difference(&a, &b);
                    report.first_difference = Some(Difference { step: a.step, field, recorded: r, resimulated: s });
                    return Ok(report);
                }
                report.states_compared += 1;
            }
            Topic::Effectors | Topic::Joints | Topic::Wrench | Topic::Actuation => {
                let Some(kind) = topic.command() else { continue };
                advance(&mut h, step_of(m.log_time_ns), &mut report);
                h.apply_recorded(kind, &m.data).map_err(|e| undecodable(index, &m.topic, &e))?;
                report.commands_applied += 1;
            }
            Topic::Events => {
                let ev = v1::Event::decode(m.data.as_slice()).map_err(|e| undecodable(index, &m.topic, &e))?;
                match EventKind::try_from(ev.kind) {
                    Ok(EventKind::Watchdog) if ev.key == "trip" => {
                        advance(&mut h, ev.step, &mut report);
                        h.trip_watchdog();
                    }
                    Ok(EventKind::Reset) => {
                        h.reset();
                    }
                    Ok(EventKind::Recording) if ev.key == "loss" => report.lossy = true,
                    _ => {}
                }
            }
        }
    }
    Ok(report)
}
