//! The server-side control stack, one function per stage so that a remote client can run
//! any of them instead: guidance (29) -> CM PD law (28) -> allocation (27), (32) -> joint
//! heading law (33). The joint servo (34) is not here: it models the joint motor's own
//! loop and runs continuously inside the dynamics ([`crate::dynamics::JointDrive`]).
//!
//! Everything here is evaluated once per step from the state at the start of the step and
//! held over it (zero-order hold).

use crate::allocation::{allocate, allocation_matrix, wrench, Allocation};
pub use crate::dynamics::{Gait, JointDrive};
use crate::guidance::{line_of_sight, GuidanceOutput, LinePath};
use crate::kinematics::LinkFrames;
use crate::model::Model;
use crate::scenario::{PathSpec, Scenario};
use crate::wrap_angle;

/// The CM PD law (28) with the reference of `scenario.md`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CmPdGains {
    pub kp: f64,
    pub kd: f64,
}

/// The joint servo (34) gains.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoGains {
    pub kp: f64,
    pub kd: f64,
}

/// Where the effector forces come from.
#[derive(Debug, Clone, PartialEq)]
pub enum EffectorSource {
    /// None: all zero.
    Zero,
    /// Constant forces (open loop).
    Constant(Vec<f64>),
    /// The CM PD wrench allocated by (32) with these weights.
    Allocated { gains: CmPdGains, weights: Vec<f64> },
    /// A wrench from outside (a remote CM law: wrench mode) allocated by (32) with these
    /// weights.
    Wrench { wrench: [f64; 3], weights: Vec<f64> },
}

/// Where the joint references come from.
#[derive(Debug, Clone, PartialEq)]
pub enum JointSource {
    /// q* = -k_psi wrap(psi_ref - psi_n) for every joint (33); k_psi = 0 holds the body straight.
    Heading { gain: f64 },
    /// The lateral-undulation gait.
    Gait(Gait),
    /// Setpoints q* [rad] from outside (direct mode), tracked by the servo (34).
    Setpoints(Vec<f64>),
    /// Joint torques u [N m] from outside (direct mode); the servo does not run.
    Torques(Vec<f64>),
}

/// The server-side stack of a scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct Controller {
    pub guidance: Option<(LinePath, f64)>,
    pub effectors: EffectorSource,
    pub joints: JointSource,
    /// None: no servo, the joints are limp.
    pub servo: Option<ServoGains>,
}

/// What the stack decided for one step, with its intermediate results.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ControlOutput {
    pub guidance: GuidanceOutput,
    /// tau_CM,d of (28), zero when no CM law runs.
    pub wrench_requested: [f64; 3],
    /// T(psi) f_p for the forces applied.
    pub wrench_achieved: [f64; 3],
    /// Condition number of T W^-1 T^T (0 when no allocation ran).
    pub allocation_condition: f64,
    pub actuation: Actuation,
}

/// The inputs the dynamics hold over a step.
#[derive(Debug, Clone, PartialEq)]
pub struct Actuation {
    /// f_p [N], one per effector.
    pub effector_forces_n: Vec<f64>,
    pub joints: JointDrive,
}

impl Default for Actuation {
    fn default() -> Self {
        Self { effector_forces_n: Vec::new(), joints: JointDrive::Free }
    }
}

/// Clip each force to its effector's `max_force`: a real thruster saturates whatever asks
/// for the force (the allocation applies the same clip to its own result).
pub fn saturate(model: &Model, forces_n: &mut [f64]) {
    for (f, e) in forces_n.iter_mut().zip(&model.effectors) {
        if let Some(max) = e.max_force_n {
            *f = f.clamp(-max, max);
        }
    }
}

/// CM PD law (28): tau_CM,d = kd (p_dot_ref - p_dot) + kp (p_ref - p), with the carrot
/// reference and p_dot_ref = 0; third row kp wrap(psi_ref - psi_n), no derivative term.
pub fn cm_pd(
    gains: CmPdGains,
    guidance: &GuidanceOutput,
    p_cm: [f64; 2],
    p_cm_dot: [f64; 2],
    heading_rad: f64,
) -> [f64; 3] {
    [
        gains.kd * (0.0 - p_cm_dot[0]) + gains.kp * (guidance.carrot_m[0] - p_cm[0]),
        gains.kd * (0.0 - p_cm_dot[1]) + gains.kp * (guidance.carrot_m[1] - p_cm[1]),
        gains.kp * wrap_angle(guidance.heading_ref_rad - heading_rad),
    ]
}

/// Joint heading law (33): q_i* = -k_psi wrap(psi_ref - psi_n), the same for every joint.
pub fn joint_heading(gain: f64, heading_ref_rad: f64, heading_rad: f64) -> f64 {
    -gain * wrap_angle(heading_ref_rad - heading_rad)
}

/// Who closes the loop: the scenario's own stack, or a client that sends a wrench or the
/// actuation itself (the scenario's `mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Source {
    /// The scenario's stack (guidance, CM law, allocation, joint law).
    #[default]
    Scenario,
    /// A client sends the CM wrench; allocation and the scenario's joint law run here.
    Wrench,
    /// A client sends effector forces and joint setpoints or torques.
    Direct,
}

impl Controller {
    /// The stack of a scenario when `source` closes the loop: a client's wrench or actuation
    /// takes the place of the scenario's CM law and allocation (and, for direct, of its
    /// joint law), starting from zero until the client sends one. Guidance still runs, for
    /// what the state shows (cross-track error, heading reference).
    pub fn for_source(s: &Scenario, source: Source) -> Self {
        let mut c = Self::from_scenario(s);
        let r = s.effectors.len();
        match source {
            Source::Scenario => {}
            Source::Wrench => {
                let weights =
                    s.control.allocation.as_ref().and_then(|a| a.weights.clone()).unwrap_or_else(|| vec![1.0; r]);
                c.effectors = EffectorSource::Wrench { wrench: [0.0; 3], weights };
            }
            Source::Direct => {
                c.effectors = EffectorSource::Constant(vec![0.0; r]);
                c.joints = JointSource::Setpoints(vec![0.0; s.link_count().saturating_sub(1)]);
            }
        }
        c
    }

    /// The stack a validated scenario asks for.
    pub fn from_scenario(s: &Scenario) -> Self {
        let c = &s.control;
        let guidance = c.guidance.as_ref().map(|g| match &g.path {
            PathSpec::Line(l) => (LinePath { through_m: l.through, angle_rad: l.angle }, g.lookahead),
        });
        let r = s.effectors.len();
        let effectors = if let (Some(pd), Some(a)) = (&c.cm_pd, &c.allocation) {
            EffectorSource::Allocated {
                gains: CmPdGains { kp: pd.kp, kd: pd.kd },
                weights: a.weights.clone().unwrap_or_else(|| vec![1.0; r]),
            }
        } else if let Some(f) = &c.effector_forces {
            EffectorSource::Constant(f.clone())
        } else {
            EffectorSource::Zero
        };
        let joints = match &c.gait {
            Some(g) => JointSource::Gait(Gait {
                amplitude_rad: g.amplitude,
                frequency_hz: g.frequency_hz,
                phase_offset_rad: g.phase_offset,
                offset_rad: g.offset,
            }),
            None => JointSource::Heading { gain: c.joint_heading_gain.unwrap_or(0.0) },
        };
        let servo = c.joint_servo.as_ref().map(|s| ServoGains { kp: s.kp, kd: s.kd });
        Self { guidance, effectors, joints, servo }
    }

    /// Evaluate the stack for the state at the start of a step. `frames` must hold the
    /// link positions of that state.
    #[allow(clippy::too_many_arguments)]
    pub fn evaluate(
        &self,
        model: &Model,
        psi: &[f64],
        p_cm: [f64; 2],
        p_cm_dot: [f64; 2],
        frames: &LinkFrames,
        t_matrix: &mut Vec<f64>,
        out: &mut ControlOutput,
    ) {
        let n = model.link_count();
        let r = model.effector_count();
        let heading = psi[n - 1]; // (30)
        out.guidance = match &self.guidance {
            Some((path, lookahead)) => line_of_sight(path, *lookahead, p_cm),
            None => GuidanceOutput::default(),
        };
        out.wrench_requested = [0.0; 3];
        out.allocation_condition = 0.0;
        if r > 0 {
            t_matrix.resize(3 * r, 0.0);
            allocation_matrix(model, psi, frames, p_cm, t_matrix);
        }
        let forces = &mut out.actuation.effector_forces_n;
        forces.resize(r, 0.0);
        match &self.effectors {
            EffectorSource::Zero => forces.fill(0.0),
            EffectorSource::Constant(f) => {
                forces.copy_from_slice(f);
                saturate(model, forces);
            }
            EffectorSource::Allocated { gains, weights } => {
                let tau = cm_pd(*gains, &out.guidance, p_cm, p_cm_dot, heading);
                let Allocation { forces_n, condition, .. } = allocate(model, t_matrix, weights, tau);
                forces.copy_from_slice(&forces_n);
                out.wrench_requested = tau;
                out.allocation_condition = condition;
            }
            EffectorSource::Wrench { wrench: tau, weights } => {
                let Allocation { forces_n, condition, .. } = allocate(model, t_matrix, weights, *tau);
                forces.copy_from_slice(&forces_n);
                out.wrench_requested = *tau;
                out.allocation_condition = condition;
            }
        }
        out.wrench_achieved = if r > 0 { wrench(t_matrix, forces) } else { [0.0; 3] };
        out.actuation.joints = match (&self.servo, &self.joints) {
            (_, JointSource::Torques(u)) => JointDrive::Torque(u.clone()),
            (None, _) => JointDrive::Free,
            (Some(g), JointSource::Setpoints(q)) => JointDrive::Servo { q_ref: q.clone(), kp: g.kp, kd: g.kd },
            (Some(g), JointSource::Gait(gait)) => JointDrive::Gait { gait: *gait, kp: g.kp, kd: g.kd },
            (Some(g), JointSource::Heading { gain }) => {
                let q = if *gain != 0.0 { joint_heading(*gain, out.guidance.heading_ref_rad, heading) } else { 0.0 };
                // Reuse the held vector's allocation across steps.
                let mut q_ref = match std::mem::replace(&mut out.actuation.joints, JointDrive::Free) {
                    JointDrive::Servo { q_ref, .. } => q_ref,
                    _ => Vec::new(),
                };
                q_ref.clear();
                q_ref.resize(n - 1, q);
                JointDrive::Servo { q_ref, kp: g.kp, kd: g.kd }
            }
        };
    }
}
