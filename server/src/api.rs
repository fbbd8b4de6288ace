//! The REST API (axum, JSON). Errors are RFC 9457 problem details naming the field and the
//! reason; every bad request is a 4xx, never a 5xx or a hang.

use std::sync::Arc;

use axum::body::{Body, Bytes};
use axum::extract::{Path, Query, Request, State};
use axum::http::{header, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use utoipa::{OpenApi, ToSchema};

use crate::hosted::status_name;
use crate::keys;
use crate::registry::{Control, Registry, RegistryError};

#[derive(Debug, Clone)]
pub struct ApiState {
    pub registry: Arc<Registry>,
    pub api_token: Option<String>,
    /// Host names accepted in `Host` and `Origin` (lower case, no port; `*`: any).
    pub allowed_hosts: Arc<Vec<String>>,
    /// Places for concurrent recording downloads (`Limits::max_downloads`).
    pub downloads: Arc<tokio::sync::Semaphore>,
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
    fn field(mut self, f: impl Into<String>) -> Self {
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

/// The Zenoh keys of a simulation.
#[derive(Debug, Serialize, ToSchema)]
pub struct SimKeys {
    pub state: String,
    pub events: String,
    pub cmd_effectors: String,
    pub cmd_joints: String,
    pub cmd_wrench: String,
    pub info: String,
    pub control: String,
    pub liveliness: String,
}

impl SimKeys {
    fn of(id: &str) -> Self {
        Self {
            state: keys::state(id),
            events: keys::events(id),
            cmd_effectors: keys::cmd(id, "effectors"),
            cmd_joints: keys::cmd(id, "joints"),
            cmd_wrench: keys::cmd(id, "wrench"),
            info: keys::info(id),
            control: keys::control(id),
            liveliness: keys::sim_root(id),
        }
    }
}

/// A simulation as the API shows it.
#[derive(Debug, Serialize, ToSchema)]
pub struct SimView {
    pub id: String,
    pub name: String,
    pub server_id: String,
    /// running, paused, faulted, waiting (lockstep)
    pub status: String,
    pub mode: String,
    pub clock: String,
    pub real_time_factor: f64,
    /// Simulated s per wall s since the last start, resume, reset or rate change.
    pub measured_real_time_factor: f64,
    /// Simulated s per wall s over about the last 10 s: what it achieves now.
    pub recent_real_time_factor: f64,
    pub step: u64,
    pub time_s: f64,
    pub step_hz: u32,
    pub publish_hz: f64,
    pub links: u32,
    pub effectors: u32,
    pub late_steps: u64,
    pub commands_rejected: u64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fault: Option<String>,
    /// The recording file (see `/v1/recordings`) while recording.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recording: Option<String>,
    /// Messages the recorder had to drop (queue full); each loss is also noted in the file.
    pub recording_lost: u64,
    /// Why the last recording stopped, when it failed (write error, size or duration limit).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recording_error: Option<String>,
    /// Steps of a step request not taken yet (a 202 answer's progress).
    pub steps_pending: u64,
    pub keys: SimKeys,
}

fn view(info: usm_proto::v1::SimInfo) -> SimView {
    let status = usm_proto::v1::SimStatus::try_from(info.status).unwrap_or_default();
    SimView {
        keys: SimKeys::of(&info.sim_id),
        id: info.sim_id,
        name: info.name,
        server_id: info.server_id,
        status: status_name(status).into(),
        mode: info.mode,
        clock: info.clock,
        real_time_factor: info.real_time_factor,
        measured_real_time_factor: info.measured_real_time_factor,
        recent_real_time_factor: info.recent_real_time_factor,
        step: info.step,
        time_s: info.time_s,
        step_hz: info.step_hz,
        publish_hz: info.publish_hz,
        links: info.links,
        effectors: info.effectors,
        late_steps: info.late_steps,
        commands_rejected: info.commands_rejected,
        fault: (!info.fault.is_empty()).then_some(info.fault),
        recording: (!info.recording.is_empty()).then_some(info.recording),
        recording_lost: info.recording_lost,
        recording_error: (!info.recording_error.is_empty()).then_some(info.recording_error),
        steps_pending: info.steps_pending,
    }
}

/// A recording file in the server's record directory.
#[derive(Debug, Serialize, ToSchema)]
pub struct RecordingView {
    pub name: String,
    pub size_bytes: u64,
    /// Last modification, Unix seconds.
    pub modified_unix_s: u64,
    /// Whether a simulation is still writing it.
    pub open: bool,
    /// Where to download it.
    pub url: String,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct RecordingList {
    pub recordings: Vec<RecordingView>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct SimList {
    pub server_id: String,
    pub sims: Vec<SimView>,
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct StepRequest {
    /// Steps to take (default 1).
    #[schema(minimum = 1, maximum = 1_000_000)]
    #[serde(default, deserialize_with = "usm_core::scenario::whole::option_u32")]
    pub steps: Option<u32>,
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RateRequest {
    #[schema(minimum = 0.001, maximum = 10000.0)]
    pub real_time_factor: f64,
}

/// The query of a step request, read by hand so that a bad one gets problem details.
#[derive(Debug, Deserialize)]
pub struct StepQuery {
    pub steps: Option<String>,
}

impl StepQuery {
    /// `steps` as a whole number (`3` or `3.0`), or why not.
    fn steps(&self) -> Result<Option<u32>, Response> {
        let Some(text) = &self.steps else { return Ok(None) };
        let bad = || {
            Problem::new(StatusCode::BAD_REQUEST, format!("steps={text:?}: a whole number is expected"))
                .field("steps")
                .into_response()
        };
        let x: f64 = text.trim().parse().map_err(|_| bad())?;
        if x.fract() != 0.0 || !(0.0..=f64::from(u32::MAX)).contains(&x) {
            return Err(bad());
        }
        // Whole and within u32 (checked above): the cast is exact.
        Ok(Some(x as u32))
    }
}

#[derive(OpenApi)]
#[openapi(
    info(title = "usm-sim API", description = "Create and steer underwater swimming manipulator simulations"),
    paths(
        create_sim,
        list_sims,
        get_sim,
        delete_sim,
        pause_sim,
        resume_sim,
        reset_sim,
        step_sim,
        set_rate,
        put_rate,
        healthz,
        list_recordings,
        get_recording,
        start_recording,
        stop_recording,
        create_replay,
        list_replays,
        get_replay,
        delete_replay
    ),
    components(schemas(
        Problem,
        SimView,
        SimKeys,
        SimList,
        StepRequest,
        RateRequest,
        RecordingView,
        RecordingList,
        RecordingStarted,
        ReplayRequest,
        ReplayView
    ))
)]
#[derive(Debug)]
pub struct ApiDoc;

pub fn router(state: ApiState) -> Router {
    let limit = state.registry.limits.max_body_bytes;
    Router::new()
        .route("/v1/sims", post(create_sim).get(list_sims))
        .route("/v1/sims/{id}", get(get_sim).delete(delete_sim))
        .route("/v1/sims/{id}/pause", post(pause_sim))
        .route("/v1/sims/{id}/resume", post(resume_sim))
        .route("/v1/sims/{id}/reset", post(reset_sim))
        .route("/v1/sims/{id}/step", post(step_sim))
        .route("/v1/sims/{id}/real_time_factor", post(set_rate).put(put_rate))
        .route("/v1/sims/{id}/recording/start", post(start_recording))
        .route("/v1/sims/{id}/recording/stop", post(stop_recording))
        .route("/v1/recordings", get(list_recordings))
        .route("/v1/recordings/{name}", get(get_recording))
        .route("/v1/replays", post(create_replay).get(list_replays))
        .route("/v1/replays/{id}", get(get_replay).delete(delete_replay))
        .route("/v1/openapi.json", get(openapi))
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(axum::middleware::from_fn_with_state(state.clone(), guard))
        .layer(axum::extract::DefaultBodyLimit::max(limit))
        .with_state(state)
}

/// The host part of a `Host` header value or of an origin's authority: no port, no
/// brackets, lower case.
fn host_part(authority: &str) -> String {
    let a = authority.trim();
    let host = if let Some(rest) = a.strip_prefix('[') {
        rest.split(']').next().unwrap_or("")
    } else if a.matches(':').count() > 1 {
        a // a bare IPv6 address
    } else {
        a.split(':').next().unwrap_or("")
    };
    host.to_ascii_lowercase()
}

fn host_allowed(st: &ApiState, host: &str) -> bool {
    st.allowed_hosts.iter().any(|h| h == "*" || h == host)
}

fn forbidden(detail: String, field: &str) -> Response {
    Problem::new(StatusCode::FORBIDDEN, detail).field(field).into_response()
}

/// Who may send this request: the `Host` it names must be one of ours (a DNS-rebinding
/// page names its own), and a mutating request from a browser must come from one of our
/// origins and be JSON (a cross-site form or `text/plain` post is a "simple" request that
/// no CORS preflight stops).
fn check_origin(st: &ApiState, req: &Request, mutating: bool) -> Result<(), Response> {
    let headers = req.headers();
    if let Some(host) = headers.get(header::HOST) {
        let host = host_part(host.to_str().unwrap_or("\u{fffd}"));
        if !host_allowed(st, &host) {
            return Err(forbidden(
                format!("Host {host:?} is not one this server answers to; start usmd with --allowed-host {host} to allow it"),
                "Host",
            ));
        }
    }
    if !mutating {
        return Ok(());
    }
    if let Some(origin) = headers.get(header::ORIGIN) {
        let origin = origin.to_str().unwrap_or("null");
        let authority = origin.strip_prefix("http://").or_else(|| origin.strip_prefix("https://"));
        let ok = authority.is_some_and(|a| host_allowed(st, &host_part(a.split('/').next().unwrap_or(""))));
        if !ok {
            return Err(forbidden(
                format!(
                    "Origin {origin:?} may not change anything on this server (allowed hosts: {})",
                    st.allowed_hosts.join(", ")
                ),
                "Origin",
            ));
        }
    }
    if let Some(ct) = headers.get(header::CONTENT_TYPE) {
        let ct = ct.to_str().unwrap_or("");
        let essence = ct.split(';').next().unwrap_or("").trim().to_ascii_lowercase();
        if essence != "application/json" {
            return Err(Problem::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                format!("content type {ct:?}: this endpoint takes application/json (curl: -H 'Content-Type: application/json')"),
            )
            .field("Content-Type")
            .into_response());
        }
    }
    Ok(())
}

/// Host and origin rules, bearer token on mutating requests, body size limit with a JSON
/// answer.
async fn guard(State(st): State<ApiState>, req: Request, next: Next) -> Response {
    let mutating = !matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    if let Err(r) = check_origin(&st, &req, mutating) {
        return r;
    }
    if mutating {
        if let Some(token) = &st.api_token {
            let ok = req
                .headers()
                .get(header::AUTHORIZATION)
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.strip_prefix("Bearer "))
                .is_some_and(|t| constant_time_eq(t.as_bytes(), token.as_bytes()));
            if !ok {
                let mut r =
                    Problem::new(StatusCode::UNAUTHORIZED, "this endpoint needs 'Authorization: Bearer <token>'")
                        .into_response();
                r.headers_mut().insert(header::WWW_AUTHENTICATE, header::HeaderValue::from_static("Bearer"));
                return r;
            }
        }
    }
    let limit = st.registry.limits.max_body_bytes;
    if let Some(len) =
        req.headers().get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<usize>().ok())
    {
        if len > limit {
            return too_large(limit);
        }
    }
    next.run(req).await
}

/// A blocking task of a handler that did not finish (it panicked, or the runtime is
/// shutting down): logged with its cause, answered without it (no server internals in
/// responses).
fn join_failed(what: &str, e: &tokio::task::JoinError) -> Response {
    tracing::error!("{what}: {e}");
    if e.is_panic() {
        Problem::new(StatusCode::INTERNAL_SERVER_ERROR, format!("{what}: internal error (logged by the server)"))
            .into_response()
    } else {
        Problem::new(StatusCode::SERVICE_UNAVAILABLE, format!("{what}: the server is shutting down")).into_response()
    }
}

fn too_large(limit: usize) -> Response {
    let mut p = Problem::new(StatusCode::PAYLOAD_TOO_LARGE, format!("request body exceeds the limit of {limit} bytes"));
    p.limit = Some(format!("{limit} bytes"));
    p.into_response()
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// A request body that is a JSON object (or `null` where `T` is optional): serde would also
/// read a struct from an array of its fields in order, which no client means.
fn json_object<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, serde_json::Error> {
    let value: serde_json::Value = serde_json::from_slice(bytes)?;
    if value.is_array() {
        return Err(serde::de::Error::custom("an object is expected, not an array"));
    }
    serde_json::from_value(value)
}

async fn read_body(body: Body, limit: usize) -> Result<Bytes, Response> {
    axum::body::to_bytes(body, limit).await.map_err(|_| too_large(limit))
}

/// Create a simulation from a scenario file (`docs/scenario.md`), sent as it is.
#[utoipa::path(post, path = "/v1/sims", request_body(content = usm_core::Scenario, description = "a scenario (docs/scenario.md); rules across fields (one value per link, effectors on existing links, `heading` or `link_angles`) are checked by the server: 422 naming the field"),
    responses((status = 201, body = SimView, headers(("Location" = String, description = "the new simulation"))), (status = 422, description = "a value out of its range or inconsistent with another, or a simulation too heavy for one scheduler worker"), (status = 429, description = "the server is full: its limit of simulations, its measured capacity (--max-worker-utilisation) or its load budget (--max-load)"), (status = 503, description = "Zenoh failed")))]
async fn create_sim(State(st): State<ApiState>, body: Body) -> Response {
    // The content type was checked by `guard` (JSON only).
    let bytes = match read_body(body, st.registry.limits.max_body_bytes).await {
        Ok(b) => b,
        Err(r) => return r,
    };
    let Ok(text) = std::str::from_utf8(&bytes) else {
        return Problem::new(StatusCode::BAD_REQUEST, "the body is not UTF-8 text").into_response();
    };
    let reg = st.registry.clone();
    let text = text.to_owned();
    // Declaring Zenoh resources blocks briefly: keep it off the async workers.
    let result = tokio::task::spawn_blocking(move || reg.create(&text).map(|e| e.summary_view())).await;
    match result {
        Ok(Ok(info)) => {
            let v = view(info);
            let loc = format!("/v1/sims/{}", v.id);
            (StatusCode::CREATED, [(header::LOCATION, loc)], Json(v)).into_response()
        }
        Ok(Err(e)) => Problem::from(e).into_response(),
        Err(e) => join_failed("create failed", &e),
    }
}

#[utoipa::path(get, path = "/v1/sims", responses((status = 200, body = SimList)))]
async fn list_sims(State(st): State<ApiState>) -> Json<SimList> {
    let reg = &st.registry;
    let sims = reg.list().iter().map(|e| view(e.summary_view())).collect();
    Json(SimList { server_id: reg.server_id.clone(), sims })
}

#[utoipa::path(get, path = "/v1/sims/{id}", params(("id" = String, Path)), responses((status = 200, body = SimView), (status = 404, description = "no such simulation")))]
async fn get_sim(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    match st.registry.get(&id) {
        Some(e) => Json(view(e.summary_view())).into_response(),
        None => Problem::from(RegistryError::NotFound(id)).into_response(),
    }
}

#[utoipa::path(delete, path = "/v1/sims/{id}", params(("id" = String, Path)), responses((status = 204, description = "deleted (its recording closed)"), (status = 404, description = "no such simulation")))]
async fn delete_sim(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    // Closing a recording waits for the recorder (bounded): off the async workers.
    let reg = st.registry.clone();
    match tokio::task::spawn_blocking(move || reg.delete(&id)).await {
        Ok(Ok(())) => StatusCode::NO_CONTENT.into_response(),
        Ok(Err(e)) => Problem::from(e).into_response(),
        Err(e) => join_failed("delete failed", &e),
    }
}

fn control(st: &ApiState, id: &str, op: Control) -> Response {
    match st.registry.control(id, op) {
        Ok(info) => Json(view(info)).into_response(),
        Err(e) => Problem::from(e).into_response(),
    }
}

#[utoipa::path(post, path = "/v1/sims/{id}/pause", params(("id" = String, Path)), responses((status = 200, body = SimView), (status = 404, description = "no such simulation"), (status = 409, description = "not possible in its state")))]
async fn pause_sim(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    control(&st, &id, Control::Pause)
}

#[utoipa::path(post, path = "/v1/sims/{id}/resume", params(("id" = String, Path)), responses((status = 200, body = SimView), (status = 404, description = "no such simulation"), (status = 409, description = "not possible in its state"), (status = 422, description = "too heavy for one scheduler worker at its rate"), (status = 429, description = "the server is full (--max-worker-utilisation, --max-load)"), (status = 503, description = "inside a step that has not returned")))]
async fn resume_sim(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    control(&st, &id, Control::Resume)
}

#[utoipa::path(post, path = "/v1/sims/{id}/reset", params(("id" = String, Path)), responses((status = 200, body = SimView), (status = 404, description = "no such simulation"), (status = 409, description = "not possible in its state")))]
async fn reset_sim(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    control(&st, &id, Control::Reset)
}

/// Step a paused or lockstep simulation: `?steps=N` or a body `{"steps": N}` (default 1).
#[utoipa::path(post, path = "/v1/sims/{id}/step", params(("id" = String, Path), ("steps" = Option<u32>, Query, minimum = 1, maximum = 1_000_000, description = "steps to take (default 1; a body's `steps` wins)")),
    request_body(content = Option<StepRequest>), responses((status = 200, body = SimView, description = "the steps were taken"), (status = 202, body = SimView, description = "the steps go on (progress: steps_pending of GET /v1/sims/{id})", headers(("Location" = String))), (status = 404, description = "no such simulation"), (status = 409, description = "running on its clock, already stepping, or cancelled"), (status = 422, description = "steps out of 1..=1000000"), (status = 503, description = "the server is shutting down")))]
async fn step_sim(
    State(st): State<ApiState>,
    Path(id): Path<String>,
    query: Result<Query<StepQuery>, axum::extract::rejection::QueryRejection>,
    body: Body,
) -> Response {
    let query = match query {
        Ok(Query(q)) => q.steps(),
        Err(e) => Err(Problem::new(StatusCode::BAD_REQUEST, format!("query: {e}")).field("steps").into_response()),
    };
    let mut steps = match query {
        Ok(s) => s,
        Err(r) => return r,
    };
    let bytes = match read_body(body, st.registry.limits.max_body_bytes).await {
        Ok(b) => b,
        Err(r) => return r,
    };
    if !bytes.iter().all(u8::is_ascii_whitespace) {
        match json_object::<Option<StepRequest>>(&bytes) {
            Ok(r) => steps = r.and_then(|r| r.steps).or(steps),
            Err(e) => {
                return Problem::new(StatusCode::BAD_REQUEST, format!("step request: {e}"))
                    .field("steps")
                    .into_response()
            }
        }
    }
    let (tx, rx) = tokio::sync::oneshot::channel();
    let done: crate::registry::StepDone = Box::new(move |result| {
        let _ = tx.send(result);
    });
    if let Err(e) = st.registry.step(&id, steps.unwrap_or(1), done) {
        return Problem::from(e).into_response();
    }
    // The scheduler takes the steps between the other simulations' steps; this handler only
    // waits for the answer, and not for long: past STEP_WAIT it answers 202 with the
    // progress (`steps_pending` of GET /v1/sims/{id}), and the request goes on.
    match tokio::time::timeout(STEP_WAIT, rx).await {
        Ok(Ok(Ok(info))) => Json(view(info)).into_response(),
        Ok(Ok(Err(why))) => Problem::new(StatusCode::CONFLICT, why).into_response(),
        Ok(Err(_)) => Problem::new(StatusCode::SERVICE_UNAVAILABLE, "the server is shutting down").into_response(),
        Err(_) => match st.registry.get(&id) {
            Some(e) => {
                let v = view(e.summary_view());
                (StatusCode::ACCEPTED, [(header::LOCATION, format!("/v1/sims/{id}"))], Json(v)).into_response()
            }
            None => Problem::from(RegistryError::NotFound(id)).into_response(),
        },
    }
}

/// How long a step request's answer waits for its steps before it says 202 Accepted.
const STEP_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

#[utoipa::path(post, path = "/v1/sims/{id}/real_time_factor", params(("id" = String, Path)), request_body = RateRequest,
    responses((status = 200, body = SimView), (status = 404, description = "no such simulation"), (status = 409, description = "not on the realtime clock"), (status = 422, description = "out of 0.001..=10000, or too heavy for one scheduler worker at that rate"), (status = 429, description = "the server is full (--max-worker-utilisation, --max-load)"), (status = 503, description = "inside a step that has not returned")))]
async fn set_rate(State(st): State<ApiState>, Path(id): Path<String>, body: Body) -> Response {
    let bytes = match read_body(body, st.registry.limits.max_body_bytes).await {
        Ok(b) => b,
        Err(r) => return r,
    };
    match json_object::<RateRequest>(&bytes) {
        Ok(r) => control(&st, &id, Control::SetRealTimeFactor(r.real_time_factor)),
        Err(e) => Problem::new(StatusCode::BAD_REQUEST, format!("rate request: {e}"))
            .field("real_time_factor")
            .into_response(),
    }
}

/// `PUT` does what `POST` does (the rate is a property of the simulation).
#[utoipa::path(put, path = "/v1/sims/{id}/real_time_factor", params(("id" = String, Path)), request_body = RateRequest,
    responses((status = 200, body = SimView), (status = 404, description = "no such simulation"), (status = 409, description = "not on the realtime clock"), (status = 422, description = "out of 0.001..=10000, or too heavy for one scheduler worker at that rate"), (status = 429, description = "the server is full (--max-worker-utilisation, --max-load)"), (status = 503, description = "inside a step that has not returned")))]
async fn put_rate(st: State<ApiState>, id: Path<String>, body: Body) -> Response {
    set_rate(st, id, body).await
}

/// A recording's file name as REST takes it: a plain `*.mcap` name in the record
/// directory, never a path. The error says why.
pub fn check_recording_name(name: &str) -> Result<(), String> {
    let plain = !name.is_empty()
        && !name.starts_with('.')
        && !name.contains("..")
        && name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '_'));
    if !plain {
        return Err(format!(
            "recording name {name:?} refused: a plain file name is expected (letters, digits, '.', '-', '_'; no paths)"
        ));
    }
    if !name.ends_with(".mcap") {
        return Err(format!("recording name {name:?}: not an .mcap file"));
    }
    Ok(())
}

fn bad_name(field: &str, why: String) -> Response {
    Problem::new(StatusCode::BAD_REQUEST, why).field(field).into_response()
}

fn open_recordings(reg: &Registry) -> std::collections::BTreeSet<String> {
    reg.list()
        .iter()
        .filter_map(|e| {
            e.hosted.try_lock_for(crate::registry::VIEW_LOCK_WAIT)?.recording().map(crate::record::Recording::name)
        })
        .collect()
}

#[utoipa::path(get, path = "/v1/recordings", responses((status = 200, body = RecordingList)))]
async fn list_recordings(State(st): State<ApiState>) -> Response {
    let reg = st.registry.clone();
    let open = open_recordings(&reg);
    let dir = reg.record_dir.clone();
    let listed = tokio::task::spawn_blocking(move || -> std::io::Result<Vec<RecordingView>> {
        let mut out = Vec::new();
        let rd = match std::fs::read_dir(&dir) {
            Ok(rd) => rd,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
            Err(e) => return Err(e),
        };
        for entry in rd.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if check_recording_name(&name).is_err() {
                continue;
            }
            // DirEntry::metadata does not follow links: a link is not listed.
            let Ok(meta) = entry.metadata() else { continue };
            if !meta.is_file() {
                continue;
            }
            let modified = meta
                .modified()
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_secs());
            out.push(RecordingView {
                url: format!("/v1/recordings/{name}"),
                open: open.contains(&name),
                name,
                size_bytes: meta.len(),
                modified_unix_s: modified,
            });
        }
        out.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(out)
    })
    .await;
    match listed {
        Ok(Ok(recordings)) => Json(RecordingList { recordings }).into_response(),
        Ok(Err(e)) => {
            tracing::error!("listing the record directory: {e}");
            Problem::new(StatusCode::INTERNAL_SERVER_ERROR, format!("listing recordings: {}", e.kind())).into_response()
        }
        Err(e) => join_failed("listing recordings", &e),
    }
}

/// Download a recording (an open one is readable up to its last flush).
#[utoipa::path(get, path = "/v1/recordings/{name}", params(("name" = String, Path, pattern = r"^[A-Za-z0-9_-]+(\.[A-Za-z0-9_-]+)*\.mcap$")),
    responses((status = 200, content_type = "application/octet-stream", description = "the MCAP file", headers(("Content-Disposition" = String))), (status = 400, description = "not a plain .mcap file name"), (status = 404, description = "no such recording"), (status = 429, description = "--max-downloads downloads are running")))]
async fn get_recording(State(st): State<ApiState>, Path(name): Path<String>) -> Response {
    if let Err(why) = check_recording_name(&name) {
        return bad_name("name", why);
    }
    let Ok(permit) = st.downloads.clone().try_acquire_owned() else {
        let max = st.registry.limits.max_downloads;
        let mut p = Problem::new(
            StatusCode::TOO_MANY_REQUESTS,
            format!("{max} recordings are being downloaded already; try again when one has finished"),
        );
        p.limit = Some(max.to_string());
        return p.into_response();
    };
    let path = st.registry.record_dir.join(&name);
    let n = name.clone();
    let opened = tokio::task::spawn_blocking(move || -> Result<std::fs::File, RegistryError> {
        let meta = crate::registry::recording_file(&path, &n)?;
        let file = std::fs::File::open(&path).map_err(|_| RegistryError::NotFound(format!("recording {n}")))?;
        // The file opened is the regular file looked at (not a link swapped in between).
        use std::os::unix::fs::MetadataExt as _;
        let opened = file.metadata().map_err(|_| RegistryError::NotFound(format!("recording {n}")))?;
        if (opened.dev(), opened.ino()) != (meta.dev(), meta.ino()) {
            return Err(RegistryError::Forbidden(format!("recording {n} changed while it was opened")));
        }
        Ok(file)
    })
    .await;
    let file = match opened {
        Ok(Ok(f)) => f,
        Ok(Err(e)) => return Problem::from(e).into_response(),
        Err(e) => return join_failed("download", &e),
    };
    // Streamed from disk in chunks: memory does not grow with the file. The permit goes with
    // the body, so it counts until the download ends (or its connection times out).
    let reader = Permitted { file: tokio::fs::File::from_std(file), _permit: permit };
    let body = Body::from_stream(tokio_util::io::ReaderStream::with_capacity(reader, 64 * 1024));
    (
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_owned()),
            (header::CONTENT_DISPOSITION, format!("attachment; filename=\"{name}\"")),
        ],
        body,
    )
        .into_response()
}

/// A download's file with its place among the concurrent downloads.
struct Permitted {
    file: tokio::fs::File,
    _permit: tokio::sync::OwnedSemaphorePermit,
}

impl tokio::io::AsyncRead for Permitted {
    fn poll_read(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.file).poll_read(cx, buf)
    }
}

/// The answer to a recording's start or stop.
#[derive(Debug, Serialize, ToSchema)]
pub struct RecordingStarted {
    pub sim: String,
    /// The file's name in the record directory.
    pub recording: String,
    /// Where to download it.
    pub url: String,
}

fn recording_reply(status: StatusCode, id: &str, name: &str) -> Response {
    let r = RecordingStarted { sim: id.to_owned(), recording: name.to_owned(), url: format!("/v1/recordings/{name}") };
    (status, Json(r)).into_response()
}

/// Start recording a simulation to a new file in the record directory.
#[utoipa::path(post, path = "/v1/sims/{id}/recording/start", params(("id" = String, Path)),
    responses((status = 201, body = RecordingStarted), (status = 404, description = "no such simulation"), (status = 409, description = "already recording"), (status = 500, description = "the record directory cannot be written")))]
async fn start_recording(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    let reg = st.registry.clone();
    let i = id.clone();
    match tokio::task::spawn_blocking(move || reg.start_recording(&i)).await {
        Ok(Ok(name)) => recording_reply(StatusCode::CREATED, &id, &name),
        Ok(Err(e)) => Problem::from(e).into_response(),
        Err(e) => join_failed("start recording", &e),
    }
}

/// Stop recording: the file is finished with its summary and index.
#[utoipa::path(post, path = "/v1/sims/{id}/recording/stop", params(("id" = String, Path)),
    responses((status = 200, body = RecordingStarted, description = "stopped, the file finished with its index"), (status = 202, body = RecordingStarted, description = "stopped; the file is still being written (its own backlog of messages) and is finished after it"), (status = 404, description = "no such simulation"), (status = 409, description = "not recording"), (status = 500, description = "the file could not be finished")))]
async fn stop_recording(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    let reg = st.registry.clone();
    let i = id.clone();
    match tokio::task::spawn_blocking(move || reg.stop_recording(&i)).await {
        Ok(Ok((name, true))) => recording_reply(StatusCode::OK, &id, &name),
        // Another recording's backlog is not the cause (each has its own lane): this one's is.
        Ok(Ok((name, false))) => recording_reply(StatusCode::ACCEPTED, &id, &name),
        Ok(Err(e)) => Problem::from(e).into_response(),
        Err(e) => join_failed("stop recording", &e),
    }
}

/// A replay to start: a recording of this server's record directory.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ReplayRequest {
    /// The recording's file name (see `/v1/recordings`).
    #[schema(pattern = r"^[A-Za-z0-9_-]+(\.[A-Za-z0-9_-]+)*\.mcap$")]
    pub recording: String,
    /// Speed relative to the recording (default 1).
    #[schema(minimum = 0.001, maximum = 10000.0)]
    pub rate: Option<f64>,
    /// Start again at the end (default false).
    #[serde(rename = "loop")]
    pub looped: Option<bool>,
    /// Simulated times [s] to start and end at (`end` not before `start`).
    #[schema(minimum = 0.0, maximum = 3.2e8)]
    pub start: Option<f64>,
    #[schema(minimum = 0.0, maximum = 3.2e8)]
    pub end: Option<f64>,
    /// Key suffixes to replay (default `state`, `events`).
    pub topics: Option<Vec<String>>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ReplayView {
    /// The id its keys use: `{recorded sim id}.replay{tag}`.
    pub id: String,
    pub replay_id: String,
    pub recording: String,
    pub recorded_sim: String,
    pub messages: usize,
    pub published: u64,
    pub position_s: f64,
    pub finished: bool,
    pub keys: SimKeys,
}

fn replay_view(r: &crate::replay::Replay) -> ReplayView {
    ReplayView {
        id: r.sim_id.clone(),
        replay_id: r.replay_id.clone(),
        recording: std::path::Path::new(&r.file)
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        recorded_sim: r.recorded_id.clone(),
        messages: r.messages,
        published: r.published(),
        position_s: r.position_s(),
        finished: r.is_finished(),
        keys: SimKeys::of(&r.sim_id),
    }
}

/// Replay a recording over Zenoh (paced by its recorded simulation time, scaled by `rate`);
/// pause, resume and seek it through its `control` queryable.
#[utoipa::path(post, path = "/v1/replays", request_body = ReplayRequest,
    responses((status = 201, body = ReplayView), (status = 404, description = "no such recording"), (status = 409, description = "the recording cannot be replayed (unreadable, or nothing on the topics in the window)"), (status = 422, description = "an option out of its range, or a file or message over the server's limits"), (status = 429, description = "--max-replays replays are running")))]
async fn create_replay(State(st): State<ApiState>, body: Body) -> Response {
    let bytes = match read_body(body, st.registry.limits.max_body_bytes).await {
        Ok(b) => b,
        Err(r) => return r,
    };
    let req: ReplayRequest = match json_object(&bytes) {
        Ok(r) => r,
        Err(e) => return Problem::new(StatusCode::BAD_REQUEST, format!("replay request: {e}")).into_response(),
    };
    if let Err(why) = check_recording_name(&req.recording) {
        return bad_name("recording", why);
    }
    let opts = crate::replay::ReplayOptions {
        rate: req.rate.unwrap_or(1.0),
        looped: req.looped.unwrap_or(false),
        start_s: req.start,
        end_s: req.end,
        topics: req.topics.unwrap_or_default(),
        max_message_bytes: None, // the registry sets its transport's
    };
    let reg = st.registry.clone();
    match tokio::task::spawn_blocking(move || reg.start_replay(&req.recording, opts)).await {
        Ok(Ok((id, _, _))) => match st.registry.replays.lock().get(&id) {
            Some(r) => (StatusCode::CREATED, Json(replay_view(r))).into_response(),
            None => Problem::new(StatusCode::NOT_FOUND, format!("replay {id} ended")).into_response(),
        },
        Ok(Err(e)) => Problem::from(e).into_response(),
        Err(e) => join_failed("replay", &e),
    }
}

#[utoipa::path(get, path = "/v1/replays", responses((status = 200, body = Vec<ReplayView>)))]
async fn list_replays(State(st): State<ApiState>) -> Json<Vec<ReplayView>> {
    Json(st.registry.replays.lock().values().map(replay_view).collect())
}

#[utoipa::path(get, path = "/v1/replays/{id}", params(("id" = String, Path)), responses((status = 200, body = ReplayView), (status = 404, description = "no such replay")))]
async fn get_replay(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    match st.registry.replays.lock().get(&id) {
        Some(r) => Json(replay_view(r)).into_response(),
        None => Problem::new(StatusCode::NOT_FOUND, format!("no replay {id:?}")).into_response(),
    }
}

#[utoipa::path(delete, path = "/v1/replays/{id}", params(("id" = String, Path)), responses((status = 204, description = "stopped"), (status = 404, description = "no such replay")))]
async fn delete_replay(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    let reg = st.registry.clone();
    match tokio::task::spawn_blocking(move || reg.stop_replay(&id)).await {
        Ok(Ok(())) => StatusCode::NO_CONTENT.into_response(),
        Ok(Err(e)) => Problem::from(e).into_response(),
        Err(e) => join_failed("replay", &e),
    }
}

async fn openapi(State(st): State<ApiState>) -> Json<serde_json::Value> {
    Json(crate::api_doc::document(ApiDoc::openapi(), &st.registry.limits, st.api_token.is_some()))
}

#[utoipa::path(get, path = "/healthz", responses((status = 200, description = "the server is up")))]
async fn healthz(State(st): State<ApiState>) -> Json<serde_json::Value> {
    Json(serde_json::json!({"status": "ok", "server_id": st.registry.server_id, "sims": st.registry.len()}))
}

/// Prometheus text format.
async fn metrics(State(st): State<ApiState>) -> Response {
    use std::fmt::Write as _;
    let reg = &st.registry;
    let mut out = String::new();
    let _ = writeln!(out, "# HELP usm_sims Simulations hosted.\n# TYPE usm_sims gauge\nusm_sims {}", reg.len());
    let _ = writeln!(
        out,
        "# HELP usm_uptime_seconds Server uptime.\n# TYPE usm_uptime_seconds gauge\nusm_uptime_seconds {}",
        reg.started.elapsed().as_secs_f64()
    );
    struct Row {
        sim: String,
        steps: u64,
        rtf_since_start: f64,
        rtf_recent: f64,
        late_steps: u64,
        commands_rejected: u64,
        sim_time_s: f64,
    }
    type Series = (&'static str, &'static str, &'static str, fn(&Row) -> String);
    let rows: Vec<Row> = reg
        .list()
        .iter()
        .filter_map(|e| {
            // A simulation inside a step that does not return has no row until it does.
            let h = e.hosted.try_lock_for(crate::registry::VIEW_LOCK_WAIT)?;
            Some(Row {
                sim: e.id.clone(),
                steps: h.steps_taken,
                rtf_since_start: h.rtf.since_start(),
                rtf_recent: h.rtf.recent(),
                late_steps: h.late_steps,
                commands_rejected: h.commands_rejected,
                sim_time_s: h.sim().time_s(),
            })
        })
        .collect();
    let series: [Series; 6] = [
        ("usm_sim_steps_total", "counter", "Steps taken.", |r| r.steps.to_string()),
        ("usm_sim_real_time_factor", "gauge", "Measured real-time factor since the last (re)start.", |r| {
            r.rtf_since_start.to_string()
        }),
        ("usm_sim_recent_real_time_factor", "gauge", "Measured real-time factor over about the last 10 s.", |r| {
            r.rtf_recent.to_string()
        }),
        ("usm_sim_late_steps_total", "counter", "Steps that ended after their next deadline.", |r| {
            r.late_steps.to_string()
        }),
        ("usm_sim_commands_rejected_total", "counter", "Commands rejected.", |r| r.commands_rejected.to_string()),
        ("usm_sim_time_seconds", "gauge", "Simulated time.", |r| r.sim_time_s.to_string()),
    ];
    for (name, kind, help, f) in series {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
        for r in &rows {
            let _ = writeln!(out, "{name}{{sim=\"{}\"}} {}", r.sim, f(r));
        }
    }
    let workers = reg.scheduler.stats();
    let _ = writeln!(
        out,
        "# HELP usm_worker_busy_seconds_total Wall time a scheduler worker spent stepping and publishing (its rate is the worker's utilisation).\n# TYPE usm_worker_busy_seconds_total counter"
    );
    for (i, w) in workers.iter().enumerate() {
        let _ = writeln!(out, "usm_worker_busy_seconds_total{{worker=\"{i}\"}} {}", w.busy_ns as f64 * 1e-9);
    }
    let _ = writeln!(
        out,
        "# HELP usm_worker_sims Simulations in a scheduler worker's queue (paused ones are in none).\n# TYPE usm_worker_sims gauge"
    );
    for (i, w) in workers.iter().enumerate() {
        let _ = writeln!(out, "usm_worker_sims{{worker=\"{i}\"}} {}", w.sims);
    }
    let _ = writeln!(
        out,
        "# HELP usm_worker_stuck_seconds How long a scheduler worker has been inside its current step and publication (microseconds normally; seconds mean a Zenoh put that cannot go out).\n# TYPE usm_worker_stuck_seconds gauge"
    );
    for (i, w) in workers.iter().enumerate() {
        let _ = writeln!(out, "usm_worker_stuck_seconds{{worker=\"{i}\"}} {}", w.stuck.as_secs_f64());
    }
    for (name, help, value) in [
        (
            "usm_sim_panics_total",
            "Panics caught in simulation steps (each faulted its simulation only).",
            crate::scheduler::panics_caught(),
        ),
        (
            "usm_worker_restarts_total",
            "Scheduler workers restarted after a panic outside a step.",
            crate::scheduler::worker_restarts(),
        ),
        (
            "usm_worker_replacements_total",
            "Scheduler worker threads replaced after staying inside one step for 2 s (a new thread took over their queue).",
            crate::scheduler::worker_replacements(),
        ),
        (
            "usm_recording_failures_total",
            "Recordings ended by a write error (a full disk, an I/O error).",
            crate::record::recording_failures(),
        ),
    ] {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {value}");
    }
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out).into_response()
}

async fn not_found(uri: axum::http::Uri) -> Problem {
    Problem::new(StatusCode::NOT_FOUND, format!("no endpoint {uri}"))
}

async fn method_not_allowed(method: Method, uri: axum::http::Uri) -> Problem {
    Problem::new(StatusCode::METHOD_NOT_ALLOWED, format!("{method} is not allowed on {uri}"))
}
