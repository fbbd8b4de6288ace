//! # usm-core
//!
//! The pure heart of usm-sim: the model of an underwater swimming manipulator (USM) of
//! Sverdrup-Thygeson et al., "Modeling of underwater swimming manipulators", IFAC 2016,
//! with the corrections of `docs/model.md`; its hydrodynamics, a stiff-capable integrator
//! (ROS34PW2, each control step refined where its error estimate asks), LOS guidance, the
//! CM PD law, force allocation with T(psi), the joint heading law and the joint servo. No
//! async runtime, no network, no files; the same scenario gives bit-identical results on
//! the same machine.
//!
//! ```
//! use usm_core::{Scenario, Simulation};
//!
//! let json = r#"{
//!   "name": "demo",
//!   "links": {"count": 8, "length": 0.14, "mass": 0.6597, "semi_axes": [0.03, 0.05]},
//!   "fluid": {"density": 1000.0, "cf": 0.03, "cd": 2.0, "ca": 1.0, "cm": 1.0},
//!   "effectors": [{"link": 1, "angle": 0.0}],
//!   "initial": {"position": [0.0, 0.0], "heading": 0.0},
//!   "control": {"effector_forces": [1.0], "joint_servo": {"kp": 20.0, "kd": 10.0}},
//!   "duration": 1.0
//! }"#;
//! let scenario = Scenario::from_json(json)?;
//! let mut sim = Simulation::new(&scenario)?;
//! for _ in 0..100 {
//!     sim.step()?;
//! }
//! // One second of a tail thruster pushing forward along +x.
//! assert!(sim.state().p_cm_dot[0] > 0.0);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod allocation;
pub mod control;
pub mod dynamics;
pub mod guidance;
pub mod hydro;
pub mod integrator;
pub mod kinematics;
pub mod model;
pub mod paper;
pub mod scenario;
pub mod sim;

pub use allocation::{Allocation, AllocationMethod};
pub use control::{Actuation, ControlOutput, Controller, JointDrive};
pub use model::Model;
pub use scenario::{Scenario, ScenarioError};
pub use sim::{Simulation, State, StepError};

/// Wrap an angle to (-pi, pi].
#[inline]
pub fn wrap_angle(a: f64) -> f64 {
    use std::f64::consts::PI;
    let mut w = a.rem_euclid(2.0 * PI);
    if w > PI {
        w -= 2.0 * PI;
    }
    w
}
