//! # usm-server
//!
//! The usm-sim service (`usmd`): `usmd serve` hosts many simulations of
//! [`usm_core::Simulation`] at fixed rates behind Zenoh and a REST API; `usmd run` is the
//! batch runner on the same core. ARCHITECTURE.md draws the rooms and what each may use;
//! `tests/layering.rs` fails on an import cycle between them.

pub mod batch;
pub mod bus;
pub mod config;
pub mod directory;
pub mod foxglove_live;
pub mod hosting;
pub mod http;
pub use usm_proto::keys;
pub mod recording;
pub mod registry;
pub mod replay;
pub mod scheduler;
pub mod serve;
pub mod threads;
