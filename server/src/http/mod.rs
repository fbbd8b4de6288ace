//! The REST API (axum, JSON): one file per resource, each handler a thin layer over the
//! registry. Errors are RFC 9457 problem details naming the field and the reason; every bad
//! request is a 4xx, never a 5xx or a hang.
//!
//! - [`common`]: state, problem details, bodies; [`guard`]: host, origin, token, size.
//! - [`sims`], [`recordings`], [`replays`]: the resources; [`meta`]: health, metrics.
//! - [`live`]: the WebSocket of live states; [`web`]: the page served at `/`; [`peers`]: the
//!   connected servers' simulations, for the page.
//! - [`doc`]: the OpenAPI document; [`listener`]: the bounded HTTP listener.
//!
//! Owns nothing but the mapping of HTTP onto registry operations: no simulation state, no
//! files except streaming a recording out, and no Zenoh except the lookups of the bus in
//! `crate::directory` (peers) and a simulation's `info` (live).

use axum::routing::{get, post};
use axum::Router;

pub mod common;
pub mod doc;
pub mod guard;
pub mod listener;
pub mod live;
pub mod meta;
pub mod peers;
pub mod recordings;
pub mod replays;
pub mod sims;
pub mod web;

pub use common::{ApiState, Problem};
pub use recordings::check_recording_name;

/// The REST API's routes behind the guard.
pub fn router(state: ApiState) -> Router {
    let limit = state.registry.limits.max_body_bytes;
    Router::new()
        .route("/v1/sims", post(sims::create_sim).get(sims::list_sims))
        .route("/v1/sims/{id}", get(sims::get_sim).delete(sims::delete_sim))
        .route("/v1/sims/{id}/pause", post(sims::pause_sim))
        .route("/v1/sims/{id}/resume", post(sims::resume_sim))
        .route("/v1/sims/{id}/reset", post(sims::reset_sim))
        .route("/v1/sims/{id}/step", post(sims::step_sim))
        .route("/v1/sims/{id}/real_time_factor", post(sims::set_rate).put(sims::put_rate))
        .route("/v1/sims/{id}/recording/start", post(recordings::start_recording))
        .route("/v1/sims/{id}/recording/stop", post(recordings::stop_recording))
        .route("/v1/recordings", get(recordings::list_recordings))
        .route("/v1/recordings/{name}", get(recordings::get_recording))
        .route("/v1/replays", post(replays::create_replay).get(replays::list_replays))
        .route("/v1/replays/{id}", get(replays::get_replay).delete(replays::delete_replay))
        .route("/v1/replays/{id}/control", post(replays::control_replay))
        .route("/v1/peers/sims", get(peers::list_peer_sims))
        .route("/v1/openapi.json", get(doc::openapi))
        .route("/v1/live", get(live::live))
        .route("/v1/scenarios", get(web::list_scenarios))
        .route("/v1/scenarios/{name}", get(web::get_scenario))
        .route("/", get(web::index))
        .route("/web/app.js", get(web::app_js))
        .route("/web/style.css", get(web::style_css))
        .route("/healthz", get(meta::healthz))
        .route("/metrics", get(meta::metrics))
        .fallback(meta::not_found)
        .method_not_allowed_fallback(meta::method_not_allowed)
        .layer(axum::middleware::from_fn_with_state(state.clone(), guard::guard))
        .layer(axum::extract::DefaultBodyLimit::max(limit))
        .with_state(state)
}
