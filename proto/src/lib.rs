//! # usm-proto
//!
//! The versioned wire schemas of usm-sim (`usm.v1`, `proto/usm/v1/usm.proto`) as prost
//! types, and every conversion between them and `usm-core` types: the core never sees
//! prost.

#[allow(clippy::all, missing_debug_implementations)]
pub mod v1 {
    include!(concat!(env!("OUT_DIR"), "/usm.v1.rs"));
}

/// The encoded `google.protobuf.FileDescriptorSet` of `usm.v1` (for MCAP schema records and
/// for decoders that build their descriptor pool at run time).
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/usm_v1_descriptor.bin"));

pub use prost::Message;

pub mod keys;
pub mod runtime;
pub mod vocab;

use usm_core::sim::StepError;

/// A command payload that does not fit the simulation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CommandError {
    #[error("undecodable {what} payload: {reason}")]
    Decode { what: &'static str, reason: String },
    #[error("{what}: got {got} values, expected {expected}")]
    Count { what: &'static str, got: usize, expected: usize },
    #[error("{what}[{index}] = {value} is not a finite number")]
    NonFinite { what: &'static str, index: usize, value: f64 },
    #[error("{0}")]
    Invalid(String),
}

impl From<StepError> for CommandError {
    fn from(e: StepError) -> Self {
        Self::Invalid(e.to_string())
    }
}

/// Decode a protobuf message, naming it in the error.
pub fn decode<M: Message + Default>(what: &'static str, bytes: &[u8]) -> Result<M, CommandError> {
    M::decode(bytes).map_err(|e| CommandError::Decode { what, reason: e.to_string() })
}

/// Check a value vector's length and finiteness.
pub fn check_values(what: &'static str, values: &[f64], expected: usize) -> Result<(), CommandError> {
    if values.len() != expected {
        return Err(CommandError::Count { what, got: values.len(), expected });
    }
    if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(CommandError::NonFinite { what, index, value });
    }
    Ok(())
}

impl From<[f64; 3]> for v1::Wrench {
    fn from(w: [f64; 3]) -> Self {
        Self { fx: w[0], fy: w[1], mz: w[2] }
    }
}

impl From<v1::Wrench> for [f64; 3] {
    fn from(w: v1::Wrench) -> Self {
        [w.fx, w.fy, w.mz]
    }
}

impl From<[f64; 2]> for v1::Vec2 {
    fn from(v: [f64; 2]) -> Self {
        Self { x: v[0], y: v[1] }
    }
}

/// Build the `State` message of a simulation's current state and held control output.
pub fn state_message(
    sim_id: &str,
    sim: &usm_core::Simulation,
    actuation: &usm_core::Actuation,
    wrench_achieved: [f64; 3],
    status: v1::SimStatus,
    publish_time_ns: i64,
) -> v1::State {
    let s = sim.state();
    let c = sim.control();
    v1::State {
        sim_id: sim_id.to_owned(),
        step: s.step,
        time_s: sim.time_s(),
        p_cm: Some(s.p_cm.into()),
        p_cm_dot: Some(s.p_cm_dot.into()),
        psi: s.psi.clone(),
        psi_dot: s.psi_dot.clone(),
        joint_angles: s.joint_angles().collect(),
        effector_forces: actuation.effector_forces_n.clone(),
        joint_torques: sim.joint_torques(actuation),
        wrench_requested: Some(c.wrench_requested.into()),
        wrench_achieved: Some(wrench_achieved.into()),
        cross_track: c.guidance.cross_track_m,
        heading_ref: c.guidance.heading_ref_rad,
        status: status as i32,
        allocation_condition: c.allocation_condition,
        publish_time_ns,
        replay_id: String::new(),
    }
}
