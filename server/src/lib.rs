//! # usm-server
//!
//! The usm-sim service (`usmd`). Today: the batch runner behind `usmd run`, which steps
//! the same [`usm_core::Simulation`] the server will host and writes the trajectory CSV of
//! `docs/scenario.md`.

pub mod batch;
