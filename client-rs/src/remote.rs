//! The paper's control stack run in the client's process: LOS guidance (29), the CM PD law
//! (28), allocation with T(psi) (27), (32) and the joint heading law (33), with the same
//! `usm-core` code the server runs, against a simulation in `direct` mode (forces and joint
//! setpoints sent) or `wrench` mode (tau_CM sent, allocation left to the server).
//!
//! In lockstep the result is exact: each state gives one command, each command one step, and
//! the states equal, bit for bit, those of the same scenario in `server` mode.

use std::time::{Duration, Instant};

use usm_core::control::JointDrive;
use usm_core::{Scenario, Simulation};
use usm_proto::v1;
use usm_proto::vocab::{ClockMode, RunMode};

use crate::{Client, ClientError, JointCommandKind};

/// What the stack asks for at one state.
#[derive(Debug, Clone, PartialEq)]
pub enum RemoteCommand {
    /// Direct mode: effector forces [N] and joint setpoints [rad] or torques [N m].
    Actuation { forces_n: Vec<f64>, joint_kind: JointCommandKind, joint_values: Vec<f64> },
    /// Wrench mode: tau_CM.
    Wrench([f64; 3]),
}

/// The control stack of a hosted scenario, evaluated on received states.
#[derive(Debug)]
pub struct RemoteStack {
    sim: Simulation,
    mode: RunMode,
    pub clock: ClockMode,
}

impl RemoteStack {
    /// The stack of the scenario a simulation runs (from its info).
    pub fn from_info(info: &v1::SimInfo) -> Result<Self, ClientError> {
        let scenario = Scenario::from_json(&info.scenario_json)
            .map_err(|e| ClientError::Usage(format!("simulation {}: its scenario does not parse: {e}", info.sim_id)))?;
        // The server says how it hosts the simulation (the scenario's own fields may be
        // absent, meaning the defaults).
        let choice = |field: &str, name: &str| {
            ClientError::Usage(format!("simulation {}: unknown {field} {name:?} in its info", info.sim_id))
        };
        let mode = RunMode::from_name(&info.mode).ok_or_else(|| choice("mode", &info.mode))?;
        if mode == RunMode::Server {
            return Err(ClientError::Usage(format!(
                "simulation {} runs in server mode (its stack runs server-side); create it with \"mode\": \"direct\" or \"wrench\"",
                info.sim_id
            )));
        }
        let clock = ClockMode::from_name(&info.clock).ok_or_else(|| choice("clock", &info.clock))?;
        let sim = Simulation::new(&scenario).map_err(|e| ClientError::Usage(e.to_string()))?;
        Ok(Self { sim, mode, clock })
    }

    /// The command for a received state: the server's own evaluation of the stack, run here.
    pub fn command_for(&mut self, s: &v1::State) -> Result<RemoteCommand, ClientError> {
        let n = self.sim.model().link_count();
        if s.psi.len() != n || s.psi_dot.len() != n {
            return Err(ClientError::Usage(format!(
                "state of step {} has {} link angles, the model {n}",
                s.step,
                s.psi.len()
            )));
        }
        let p = s.p_cm.unwrap_or_default();
        let v = s.p_cm_dot.unwrap_or_default();
        self.sim.set_state(usm_core::State {
            step: s.step,
            psi: s.psi.clone(),
            p_cm: [p.x, p.y],
            psi_dot: s.psi_dot.clone(),
            p_cm_dot: [v.x, v.y],
        });
        let c = self.sim.control();
        if self.mode == RunMode::Wrench {
            return Ok(RemoteCommand::Wrench(c.wrench_requested));
        }
        let (joint_kind, joint_values) = match &c.actuation.joints {
            JointDrive::Servo { q_ref, .. } => (JointCommandKind::Setpoints, q_ref.clone()),
            JointDrive::Torque(u) => (JointCommandKind::Torques, u.clone()),
            JointDrive::Free => (JointCommandKind::Torques, vec![0.0; n - 1]),
            JointDrive::Gait { .. } => return Err(ClientError::Usage(
                "a gait reference moves within the step: it cannot be sent as held setpoints; run gaits in server mode"
                    .into(),
            )),
        };
        Ok(RemoteCommand::Actuation { forces_n: c.actuation.effector_forces_n.clone(), joint_kind, joint_values })
    }
}

/// What a remote control run measured.
#[derive(Debug, Clone, Default)]
pub struct RemoteReport {
    pub steps: u64,
    /// From sending a command to receiving the next state [s], sorted. In lockstep that
    /// state is the one the command produced: the bus round trip plus one step.
    pub round_trips_s: Vec<f64>,
    /// From a state's publication (its `publish_time_ns`) to sending the command computed
    /// from it [s], sorted: the control loop's delay (same-machine clocks only).
    pub state_age_s: Vec<f64>,
    pub states: Vec<v1::State>,
    /// Lockstep states that did not arrive on the subscription and were fetched with
    /// `info` instead (a subscription that reached the server late).
    pub fetched: u64,
}

impl RemoteReport {
    /// The p-quantile of the round trips [s].
    pub fn percentile_s(&self, p: f64) -> f64 {
        quantile(&self.round_trips_s, p)
    }
}

async fn send(client: &Client, sim: &str, cmd: &RemoteCommand) -> Result<(), ClientError> {
    match cmd {
        RemoteCommand::Actuation { forces_n, joint_kind, joint_values } => {
            client.send_actuation(sim, forces_n, *joint_kind, joint_values).await
        }
        RemoteCommand::Wrench(w) => client.send_wrench(sim, *w).await,
    }
}

/// Run the stack against `sim` for `steps` control cycles. Lockstep: one command per state,
/// exact. Real time: a command for every state received; the loop must keep up with the
/// publication rate (use `publish_hz` = `step_hz` for 100 Hz control).
pub async fn run(client: &Client, sim: &str, steps: u64, keep_states: bool) -> Result<RemoteReport, ClientError> {
    let info = client.info(sim).await?;
    let mut stack = RemoteStack::from_info(&info)?;
    let mut states = client.subscribe_state(sim).await?;
    let mut events = client.subscribe_events(sim).await?;
    let lockstep = stack.clock == ClockMode::Lockstep;
    let mut report = RemoteReport::default();
    let timeout = Duration::from_secs(10);
    let mut state = match (stack.clock, info.state.clone()) {
        (ClockMode::Lockstep, Some(s)) => s,
        _ => {
            let first = states
                .recv_timeout(timeout)
                .await
                .ok_or_else(|| ClientError::Rejected { sim: sim.to_owned(), message: "no state within 10 s".into() })?;
            // Free-running: start from the newest state, not one queued while we waited.
            states.try_latest().unwrap_or(first)
        }
    };
    // In lockstep a subscription that has not reached the server yet (it takes a moment
    // after it is declared, longer on a loaded machine) misses the state a command
    // produced, and no other state follows: after this long without it, ask for it.
    let lockstep_probe = Duration::from_millis(250);
    for _ in 0..steps {
        let cmd = stack.command_for(&state)?;
        let sent = Instant::now();
        send(client, sim, &cmd).await?;
        let age_ns = wall_ns() - state.publish_time_ns;
        report.state_age_s.push(age_ns as f64 * 1e-9);
        let give_up = sent + timeout;
        let next = loop {
            let wait = if lockstep { lockstep_probe } else { timeout };
            tokio::select! {
                s = states.recv_timeout(wait) => match s {
                    // Free-running: answer the newest state, not a queued older one.
                    Some(s) if s.step > state.step => break if lockstep { s } else { states.try_latest().unwrap_or(s) },
                    Some(_) => {}
                    None => {
                        if lockstep {
                            if let Some(s) = client.info(sim).await?.state.filter(|s| s.step > state.step) {
                                report.fetched += 1;
                                break s;
                            }
                        }
                        if Instant::now() >= give_up {
                            return Err(ClientError::Rejected {
                                sim: sim.to_owned(),
                                message: format!("no state after step {} within 10 s", state.step),
                            });
                        }
                    }
                },
                Some(ev) = events.recv() => {
                    if ev.kind == v1::EventKind::CommandRejected as i32 || ev.kind == v1::EventKind::Fault as i32 {
                        return Err(ClientError::Rejected { sim: sim.to_owned(), message: ev.message });
                    }
                }
            }
        };
        report.round_trips_s.push(sent.elapsed().as_secs_f64());
        report.steps += next.step - state.step;
        if keep_states {
            report.states.push(next.clone());
        }
        state = next;
    }
    report.round_trips_s.sort_by(f64::total_cmp);
    report.state_age_s.sort_by(f64::total_cmp);
    Ok(report)
}

fn wall_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX))
        .unwrap_or(0)
}

/// The p-quantile of sorted values (NaN when empty).
pub fn quantile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}
