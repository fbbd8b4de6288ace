//! One simulation: the model (shared, const), the state (the only thing a step mutates),
//! the controller and the scratch workspace. A step is
//! guidance -> control law -> allocation -> joint reference (held) -> integration.

use std::sync::Arc;

use crate::control::{Actuation, ControlOutput, Controller, JointDrive};
use crate::integrator::Integrator;
use crate::model::Model;
use crate::scenario::{Scenario, ScenarioError};

/// Integrator substeps per control step to try first. A step is then refined (2, 4, ...
/// substeps, up to [`MAX_REFINEMENT`] times more) while the embedded error estimate of
/// ROS34PW2 exceeds [`LOCAL_TOLERANCE`]: the quiet parts of a run take one 10 ms substep,
/// turns and command jumps take more, and the error of the paper cases stays near 1e-5 over
/// 60 s (see the tests and docs/performance-notes.md). The choice depends on the state only, so runs
/// stay deterministic.
pub const DEFAULT_SUBSTEPS: u32 = 1;

/// Largest local error estimate accepted for a step: positions [rad, m] and velocities times
/// the substep [rad, m].
pub const LOCAL_TOLERANCE: f64 = 1e-6;

/// At most this many times the first-try substeps.
pub const MAX_REFINEMENT: u32 = 8;

/// Substeps per gait period at least: the gait reference moves continuously inside the
/// step, and its accuracy (distance swum over a minute) needs h <= 1 / (400 f).
pub const GAIT_SUBSTEPS_PER_PERIOD: f64 = 400.0;

/// The dynamic state of the robot.
#[derive(Debug, Clone, PartialEq)]
pub struct State {
    /// Steps taken; simulated time = step / step_hz.
    pub step: u64,
    /// psi_1..psi_n [rad] (tail first).
    pub psi: Vec<f64>,
    /// p_CM [m].
    pub p_cm: [f64; 2],
    /// psi_dot [rad/s].
    pub psi_dot: Vec<f64>,
    /// p_CM_dot [m/s].
    pub p_cm_dot: [f64; 2],
}

impl State {
    /// The initial state of a validated scenario.
    pub fn initial(s: &Scenario) -> Self {
        let n = s.link_count();
        let ini = &s.initial;
        let psi = match (&ini.link_angles, ini.heading) {
            (Some(a), _) => a.clone(),
            (None, Some(h)) => vec![h; n],
            (None, None) => vec![0.0; n],
        };
        Self {
            step: 0,
            psi,
            p_cm: ini.position,
            psi_dot: ini.link_rates.clone().unwrap_or_else(|| vec![0.0; n]),
            p_cm_dot: ini.velocity.unwrap_or([0.0; 2]),
        }
    }

    /// Joint angles q = D psi.
    pub fn joint_angles(&self) -> impl Iterator<Item = f64> + '_ {
        self.psi.windows(2).map(|w| w[0] - w[1])
    }

    fn is_finite(&self) -> bool {
        self.psi.iter().chain(&self.psi_dot).chain(&self.p_cm).chain(&self.p_cm_dot).all(|x| x.is_finite())
    }
}

/// Why a step failed. The state is left as it was before the step.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StepError {
    #[error("step {step}: the state diverged (non-finite values)")]
    Diverged { step: u64 },
    #[error("step {step}: {source}")]
    Singular { step: u64, source: crate::dynamics::SingularChain },
    #[error("actuation has {got} effector forces, the model has {expected} effectors")]
    EffectorCount { got: usize, expected: usize },
    #[error("actuation has {got} joint values, the model has {expected} joints")]
    JointCount { got: usize, expected: usize },
    #[error("actuation value {what} is not finite")]
    NonFinite { what: &'static str },
}

/// A running simulation.
#[derive(Debug, Clone)]
pub struct Simulation {
    model: Arc<Model>,
    controller: Controller,
    step_hz: u32,
    /// Fixed substeps per step; None = the automatic choice of [`Simulation::substeps_for`]
    /// refined by the error estimate.
    substeps: Option<u32>,
    /// Local error tolerance of the automatic choice.
    tolerance: f64,
    /// Substeps the last step took.
    last_substeps: u32,
    /// Substeps the next automatic step tries first (0: the drive's first choice). Kept
    /// from step to step so that a busy phase does not pay a rejected try every step.
    next_try: u32,
    state: State,
    integrator: Integrator,
    control: ControlOutput,
    t_matrix: Vec<f64>,
    y: Vec<f64>,
}

impl Simulation {
    /// Build from a scenario (validated again here, so any `Scenario` value is safe).
    pub fn new(scenario: &Scenario) -> Result<Self, ScenarioError> {
        scenario.validate()?;
        let model = Arc::new(Model::from_scenario(scenario));
        let controller = Controller::from_scenario(scenario);
        Ok(Self::from_parts(model, controller, scenario.rates.step_hz, State::initial(scenario)))
    }

    /// Build from a scenario with `source` closing the loop (a client's wrench or actuation
    /// in place of the scenario's own stack, see [`Controller::for_source`]).
    pub fn with_source(scenario: &Scenario, source: crate::control::Source) -> Result<Self, ScenarioError> {
        scenario.validate()?;
        let model = Arc::new(Model::from_scenario(scenario));
        let controller = Controller::for_source(scenario, source);
        Ok(Self::from_parts(model, controller, scenario.rates.step_hz, State::initial(scenario)))
    }

    /// Build from parts; the state must match the model's link count.
    pub fn from_parts(model: Arc<Model>, controller: Controller, step_hz: u32, state: State) -> Self {
        let integrator = Integrator::new(&model);
        let n = model.link_count();
        let mut sim = Self {
            controller,
            step_hz,
            substeps: None,
            tolerance: LOCAL_TOLERANCE,
            last_substeps: 0,
            next_try: 0,
            state,
            integrator,
            control: ControlOutput::default(),
            t_matrix: Vec::new(),
            y: vec![0.0; 2 * (n + 2)],
            model,
        };
        sim.evaluate_control();
        sim
    }

    pub fn model(&self) -> &Arc<Model> {
        &self.model
    }
    pub fn controller(&self) -> &Controller {
        &self.controller
    }
    pub fn state(&self) -> &State {
        &self.state
    }
    pub fn step_hz(&self) -> u32 {
        self.step_hz
    }
    /// Simulated time of the current state [s].
    pub fn time_s(&self) -> f64 {
        self.state.step as f64 / f64::from(self.step_hz)
    }
    /// The control stack's output for the current state (what the next `step` applies).
    pub fn control(&self) -> &ControlOutput {
        &self.control
    }
    /// Right-hand-side evaluations so far.
    pub fn rhs_evaluations(&self) -> u64 {
        self.integrator.rhs_evaluations
    }
    /// Integrator substeps the next step tries first.
    pub fn substeps(&self) -> u32 {
        self.substeps_for(&self.control.actuation.joints)
    }
    /// Integrator substeps the last step took (after refinement; 0 before the first step).
    pub fn last_substeps(&self) -> u32 {
        self.last_substeps
    }
    /// Fix the integrator substeps per step (at least 1), overriding the automatic choice
    /// and its refinement.
    pub fn set_substeps(&mut self, substeps: u32) {
        self.substeps = Some(substeps.max(1));
    }
    /// Set the local error tolerance of the automatic substep choice (default
    /// [`LOCAL_TOLERANCE`]); values that are not positive and finite are ignored.
    pub fn set_local_tolerance(&mut self, tolerance: f64) {
        if tolerance.is_finite() && tolerance > 0.0 {
            self.tolerance = tolerance;
        }
    }

    /// Replace the state (reset); the control output is re-evaluated for it.
    pub fn set_state(&mut self, state: State) {
        self.state = state;
        self.next_try = 0;
        self.evaluate_control();
    }

    /// Change the stack (a client's new command, a watchdog that takes over); the control
    /// output is evaluated again for the current state, so that the next step applies it.
    pub fn update_controller(&mut self, change: impl FnOnce(&mut Controller)) {
        change(&mut self.controller);
        self.evaluate_control();
    }

    /// Run the server-side stack on the current state; the result is held by `step`.
    pub fn evaluate_control(&mut self) -> &ControlOutput {
        let s = &self.state;
        let frames = &mut self.integrator.dynamics().frames;
        frames.update(&self.model, &s.psi, s.p_cm, &s.psi_dot, s.p_cm_dot);
        self.controller.evaluate(
            &self.model,
            &s.psi,
            s.p_cm,
            s.p_cm_dot,
            frames,
            &mut self.t_matrix,
            &mut self.control,
        );
        &self.control
    }

    /// One step with the server-side stack: apply the held control output, integrate over
    /// 1 / step_hz, then evaluate the stack on the new state.
    pub fn step(&mut self) -> Result<(), StepError> {
        let actuation = std::mem::take(&mut self.control.actuation);
        let result = self.integrate(&actuation);
        self.control.actuation = actuation;
        result?;
        self.evaluate_control();
        Ok(())
    }

    /// One step with an externally given actuation (direct mode), held over the step.
    pub fn step_with(&mut self, actuation: &Actuation) -> Result<(), StepError> {
        self.check_actuation(actuation)?;
        self.integrate(actuation)?;
        self.evaluate_control();
        Ok(())
    }

    /// Reject an actuation that does not fit the model.
    pub fn check_actuation(&self, a: &Actuation) -> Result<(), StepError> {
        let r = self.model.effector_count();
        let nj = self.model.joint_count();
        if a.effector_forces_n.len() != r {
            return Err(StepError::EffectorCount { got: a.effector_forces_n.len(), expected: r });
        }
        if a.effector_forces_n.iter().any(|f| !f.is_finite()) {
            return Err(StepError::NonFinite { what: "effector force" });
        }
        let joint_values: Option<&[f64]> = match &a.joints {
            JointDrive::Torque(u) => Some(u),
            JointDrive::Servo { q_ref, .. } => Some(q_ref),
            JointDrive::Free | JointDrive::Gait { .. } => None,
        };
        if let Some(v) = joint_values {
            if v.len() != nj {
                return Err(StepError::JointCount { got: v.len(), expected: nj });
            }
            if v.iter().any(|x| !x.is_finite()) {
                return Err(StepError::NonFinite { what: "joint value" });
            }
        }
        Ok(())
    }

    fn integrate(&mut self, actuation: &Actuation) -> Result<(), StepError> {
        let n = self.model.link_count();
        let step = self.state.step;
        let t0 = self.time_s();
        let first = self.substeps_for(&actuation.joints);
        let limit = if self.substeps.is_some() { first } else { first.saturating_mul(MAX_REFINEMENT) };
        let adaptive = self.substeps.is_none();
        let mut substeps = if adaptive { self.next_try.clamp(first, limit) } else { first };
        let mut error;
        loop {
            let s = &self.state;
            self.y[..n].copy_from_slice(&s.psi);
            self.y[n..n + 2].copy_from_slice(&s.p_cm);
            self.y[n + 2..2 * n + 2].copy_from_slice(&s.psi_dot);
            self.y[2 * n + 2..].copy_from_slice(&s.p_cm_dot);
            let h = 1.0 / (f64::from(self.step_hz) * f64::from(substeps));
            error = self
                .integrator
                .advance(&self.model, &mut self.y, t0, h, substeps, &actuation.effector_forces_n, &actuation.joints)
                .map_err(|source| StepError::Singular { step, source })?;
            // A NaN estimate is not below the tolerance: refine, then report divergence.
            if error <= self.tolerance || substeps >= limit {
                break;
            }
            substeps = substeps.saturating_mul(2).min(limit);
        }
        self.last_substeps = substeps;
        // Halving the substeps multiplies the estimate by about 2^3: try fewer next time only
        // when that would pass with a margin.
        self.next_try = if error * 4.0 <= self.tolerance { (substeps / 2).max(first) } else { substeps };
        if self.y.iter().any(|x| !x.is_finite()) {
            return Err(StepError::Diverged { step });
        }
        let s = &mut self.state;
        s.psi.copy_from_slice(&self.y[..n]);
        s.p_cm.copy_from_slice(&self.y[n..n + 2]);
        s.psi_dot.copy_from_slice(&self.y[n + 2..2 * n + 2]);
        s.p_cm_dot.copy_from_slice(&self.y[2 * n + 2..]);
        s.step += 1;
        debug_assert!(s.is_finite());
        Ok(())
    }

    /// Substeps a step with this joint drive tries first: the fixed number if one was set,
    /// else [`DEFAULT_SUBSTEPS`], more for a fast gait (see [`GAIT_SUBSTEPS_PER_PERIOD`]).
    pub fn substeps_for(&self, joints: &JointDrive) -> u32 {
        if let Some(fixed) = self.substeps {
            return fixed;
        }
        match joints {
            JointDrive::Gait { gait, .. } => {
                let needed = (GAIT_SUBSTEPS_PER_PERIOD * gait.frequency_hz / f64::from(self.step_hz)).ceil();
                // Bounded so that a hostile frequency cannot stall a step.
                DEFAULT_SUBSTEPS.max(needed.clamp(1.0, 1024.0) as u32)
            }
            _ => DEFAULT_SUBSTEPS,
        }
    }

    /// T(psi) f for the current configuration: the wrench these forces exert on the CM.
    pub fn achieved_wrench(&self, forces_n: &[f64]) -> [f64; 3] {
        let r = self.model.effector_count();
        if r == 0 || forces_n.len() != r {
            return [0.0; 3];
        }
        let mut frames = crate::kinematics::LinkFrames::with_links(self.model.link_count());
        let s = &self.state;
        frames.update(&self.model, &s.psi, s.p_cm, &s.psi_dot, s.p_cm_dot);
        let mut t = vec![0.0; 3 * r];
        crate::allocation::allocation_matrix(&self.model, &s.psi, &frames, s.p_cm, &mut t);
        crate::allocation::wrench(&t, forces_n)
    }

    /// The joint torques u at the current state for the held actuation (the CSV's u).
    pub fn joint_torques(&self, actuation: &Actuation) -> Vec<f64> {
        let mut u = vec![0.0; self.model.joint_count()];
        actuation.joints.torques(self.time_s(), &self.state.psi, &self.state.psi_dot, &mut u);
        u
    }
}
