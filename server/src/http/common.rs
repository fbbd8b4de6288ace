//! What every handler of the REST API shares: its state, RFC 9457 problem details (and how
//! a registry error maps to one), and reading a JSON body within the server's limit.

use std::sync::Arc;

use axum::body::{Body, Bytes};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use crate::registry::{Registry, RegistryError};

#[derive(Debug, Clone)]
pub struct ApiState {
    pub registry: Arc<Registry>,
    pub api_token: Option<String>,
    /// Host names accepted in `Host` and `Origin` (lower case, no port; `*`: any).
    pub allowed_hosts: Arc<Vec<String>>,
    /// Places for concurrent recording downloads (`Limits::max_downloads`).
    pub downloads: Arc<tokio::sync::Semaphore>,
    /// Places for live pages (`Limits::max_live_pages`).
    pub live_pages: Arc<tokio::sync::Semaphore>,
    /// Foxglove live, when `--foxglove` is on (for the replays' own Foxglove servers).
    pub foxglove: Option<Arc<crate::foxglove_live::FoxgloveLive>>,
    /// The last lookup of the connected servers' simulations.
    pub peers: Arc<crate::directory::Cache>,
    /// The HTTP connections and their bounds (for `/metrics`).
    pub connections: Arc<super::listener::Connections>,
}

/// RFC 9457 problem details.
#[derive(Debug, Serialize, ToSchema)]
pub struct Problem {
    #[serde(rename = "type")]
    pub kind: String,
    pub title: String,
    pub status: u16,
    pub detail: String,
    /// The offending field (JSON path), when there is one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
    /// The limit that was hit, when there is one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub limit: Option<String>,
}

impl Problem {
    pub fn new(status: StatusCode, detail: impl Into<String>) -> Self {
        Self {
            kind: "about:blank".into(),
            title: status.canonical_reason().unwrap_or("error").into(),
            status: status.as_u16(),
            detail: detail.into(),
            field: None,
            limit: None,
        }
    }
    pub fn field(mut self, f: impl Into<String>) -> Self {
        let f = f.into();
        if !f.is_empty() {
            self.field = Some(f);
        }
        self
    }
}

impl IntoResponse for Problem {
    fn into_response(self) -> Response {
        let status = StatusCode::from_u16(self.status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
        let body = serde_json::to_vec(&self).unwrap_or_default();
        (status, [(header::CONTENT_TYPE, "application/problem+json")], body).into_response()
    }
}

impl From<RegistryError> for Problem {
    fn from(e: RegistryError) -> Self {
        match e {
            RegistryError::Scenario(se) => {
                let status = match se {
                    usm_core::ScenarioError::Parse { .. } => StatusCode::BAD_REQUEST,
                    usm_core::ScenarioError::Invalid { .. } => StatusCode::UNPROCESSABLE_ENTITY,
                };
                Problem::new(status, se.to_string()).field(se.field())
            }
            RegistryError::NotFound(_) => Problem::new(StatusCode::NOT_FOUND, e.to_string()),
            RegistryError::Limit { field, ref limit, .. } => {
                let status =
                    if field.is_empty() { StatusCode::TOO_MANY_REQUESTS } else { StatusCode::UNPROCESSABLE_ENTITY };
                let mut p = Problem::new(status, e.to_string()).field(field);
                p.limit = Some(limit.clone());
                p
            }
            RegistryError::Conflict(_) => Problem::new(StatusCode::CONFLICT, e.to_string()),
            RegistryError::Forbidden(_) => Problem::new(StatusCode::FORBIDDEN, e.to_string()),
            RegistryError::TooHeavy(field, _) => {
                Problem::new(StatusCode::UNPROCESSABLE_ENTITY, e.to_string()).field(field)
            }
            // Full: the server has no room for this now (429, as for any limit of things at
            // once: try later or elsewhere); Busy: a step that does not return (503).
            RegistryError::Full(_) => Problem::new(StatusCode::TOO_MANY_REQUESTS, e.to_string()),
            RegistryError::Busy(_) => Problem::new(StatusCode::SERVICE_UNAVAILABLE, e.to_string()),
            RegistryError::Bus(_) => Problem::new(StatusCode::SERVICE_UNAVAILABLE, e.to_string()),
            // The disk or the recorder failed: the server's problem, not the request's.
            RegistryError::Recording(_) => Problem::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
        }
    }
}

/// A blocking task of a handler that did not finish (it panicked, or the runtime is
/// shutting down): logged with its cause, answered without it (no server internals in
/// responses).
pub fn join_failed(what: &str, e: &tokio::task::JoinError) -> Response {
    tracing::error!("{what}: {e}");
    if e.is_panic() {
        Problem::new(StatusCode::INTERNAL_SERVER_ERROR, format!("{what}: internal error (logged by the server)"))
            .into_response()
    } else {
        Problem::new(StatusCode::SERVICE_UNAVAILABLE, format!("{what}: the server is shutting down")).into_response()
    }
}

pub fn too_large(limit: usize) -> Response {
    let mut p = Problem::new(StatusCode::PAYLOAD_TOO_LARGE, format!("request body exceeds the limit of {limit} bytes"));
    p.limit = Some(format!("{limit} bytes"));
    p.into_response()
}

/// A request body that is a JSON object (or `null` where `T` is optional): serde would also
/// read a struct from an array of its fields in order, which no client means.
pub fn json_object<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, serde_json::Error> {
    let value: serde_json::Value = serde_json::from_slice(bytes)?;
    if value.is_array() {
        return Err(serde::de::Error::custom("an object is expected, not an array"));
    }
    serde_json::from_value(value)
}

/// The body within `limit` bytes; a body that could not be read is answered by
/// [`body_refused`].
pub async fn read_body(body: Body, limit: usize) -> Result<Bytes, Response> {
    axum::body::to_bytes(body, limit).await.map_err(|e| body_refused(&e, limit))
}

/// Why a request body could not be read: 413 past the limit (a chunked body says so only as
/// it comes), 408 when it came slower than the listener's minimum rate
/// (`listener::MinRateBody`), 400 when the client cut it off.
pub fn body_refused(e: &axum::Error, limit: usize) -> Response {
    let mut cause: Option<&(dyn std::error::Error + 'static)> = Some(e);
    let mut length_limit = false;
    while let Some(c) = cause {
        if let Some(slow) = c.downcast_ref::<super::listener::SlowBody>() {
            let mut p = Problem::new(StatusCode::REQUEST_TIMEOUT, slow.to_string());
            p.limit = Some(format!("{} bytes/s", slow.min_rate));
            return p.into_response();
        }
        length_limit |= c.is::<http_body_util::LengthLimitError>();
        cause = c.source();
    }
    if length_limit {
        let mut p = Problem::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!("the request body was not read within the limit of {limit} bytes: {e}"),
        );
        p.limit = Some(format!("{limit} bytes"));
        p.into_response()
    } else {
        Problem::new(StatusCode::BAD_REQUEST, format!("the request body was cut off: {e}")).into_response()
    }
}
