//! # usm-server
//!
//! The usm-sim service (`usmd`): `usmd serve` hosts many simulations of
//! [`usm_core::Simulation`] at fixed rates behind Zenoh and a REST API; `usmd run` is the
//! batch runner on the same core.

pub mod api;
pub mod api_doc;
pub mod batch;
pub mod bus;
pub mod config;
pub mod cpu_latency;
pub mod hosted;
pub mod http_listener;
pub use usm_proto::keys;
pub mod record;
pub mod registry;
pub mod replay;
pub mod resim;
pub mod rtf;
pub mod scheduler;
pub mod serve;
pub mod session_file;
