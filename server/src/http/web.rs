//! The live view: a page served by usmd itself (`/`, no build step, no CDN: plain
//! JavaScript compiled into the binary from `server/web/`), and the shipped scenarios it
//! offers (`/v1/scenarios`). The page uses the same REST API as curl and `/v1/live`.
//!
//! Owns the page's assets; no state.

use axum::extract::Path;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;

use super::common::Problem;

/// The scenarios shipped with usm-sim (`scenarios/`); the paper's four cases first.
pub const SHIPPED_SCENARIOS: [(&str, &str); 6] = [
    ("paper-case-1", include_str!("../../../scenarios/paper-case-1.json")),
    ("paper-case-2", include_str!("../../../scenarios/paper-case-2.json")),
    ("paper-case-3", include_str!("../../../scenarios/paper-case-3.json")),
    ("paper-case-4", include_str!("../../../scenarios/paper-case-4.json")),
    ("eel-gait", include_str!("../../../scenarios/eel-gait.json")),
    ("open-loop-current", include_str!("../../../scenarios/open-loop-current.json")),
];

const INDEX_HTML: &str = include_str!("../../web/index.html");
const APP_JS: &str = include_str!("../../web/app.js");
const STYLE_CSS: &str = include_str!("../../web/style.css");

/// Only our own scripts, styles and connections: the page loads nothing from elsewhere.
const CSP: &str = "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; \
                   connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'";

fn asset(content_type: &'static str, body: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CONTENT_SECURITY_POLICY, CSP),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

pub(super) async fn index() -> Response {
    asset("text/html; charset=utf-8", INDEX_HTML)
}

pub(super) async fn app_js() -> Response {
    asset("text/javascript; charset=utf-8", APP_JS)
}

pub(super) async fn style_css() -> Response {
    asset("text/css; charset=utf-8", STYLE_CSS)
}

/// A shipped scenario.
#[derive(Debug, Serialize, ToSchema)]
pub struct ShippedScenario {
    pub name: String,
    /// Where its file is.
    pub url: String,
}

#[utoipa::path(get, path = "/v1/scenarios", responses((status = 200, body = Vec<ShippedScenario>)))]
pub(super) async fn list_scenarios() -> Json<Vec<ShippedScenario>> {
    Json(
        SHIPPED_SCENARIOS
            .iter()
            .map(|(name, _)| ShippedScenario { name: (*name).to_owned(), url: format!("/v1/scenarios/{name}") })
            .collect(),
    )
}

#[utoipa::path(get, path = "/v1/scenarios/{name}", params(("name" = String, Path)), responses((status = 200, description = "the scenario file (docs/scenario.md)", body = usm_core::Scenario, content_type = "application/json"), (status = 404, description = "no such shipped scenario")))]
pub(super) async fn get_scenario(Path(name): Path<String>) -> Response {
    match SHIPPED_SCENARIOS.iter().find(|(n, _)| *n == name) {
        Some((_, json)) => ([(header::CONTENT_TYPE, "application/json")], *json).into_response(),
        None => Problem::new(StatusCode::NOT_FOUND, format!("no shipped scenario {name:?}")).into_response(),
    }
}
