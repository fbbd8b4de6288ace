//! `/v1/sims`: create, list, view, delete, pause, resume, reset, step and the real-time
//! factor of the hosted simulations.

use axum::body::Body;
use axum::extract::{Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use usm_proto::vocab::{status_name, CommandKind};
use utoipa::ToSchema;

use super::common::{join_failed, json_object, read_body, ApiState, Problem};
use crate::keys;
use crate::registry::{Control, RegistryError};

/// The Zenoh keys of a simulation.
#[derive(Debug, Serialize, ToSchema)]
pub struct SimKeys {
    pub state: String,
    pub events: String,
    pub cmd_effectors: String,
    pub cmd_joints: String,
    pub cmd_wrench: String,
    pub cmd_actuation: String,
    pub info: String,
    pub control: String,
    pub liveliness: String,
}

impl SimKeys {
    pub fn of(id: &str) -> Self {
        Self {
            state: keys::state(id),
            events: keys::events(id),
            cmd_effectors: keys::cmd(id, CommandKind::Effectors),
            cmd_joints: keys::cmd(id, CommandKind::Joints),
            cmd_wrench: keys::cmd(id, CommandKind::Wrench),
            cmd_actuation: keys::cmd(id, CommandKind::Actuation),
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
        // The core's rule for counts in JSON (`3` or `3.0`, within u32), on the query's text.
        let mut de = serde_json::Deserializer::from_str(text.trim());
        let steps = usm_core::scenario::whole::u32(&mut de).map_err(|_| bad())?;
        de.end().map_err(|_| bad())?;
        Ok(Some(steps))
    }
}

/// Create a simulation from a scenario file (`docs/scenario.md`), sent as it is.
#[utoipa::path(post, path = "/v1/sims", request_body(content = usm_core::Scenario, description = "a scenario (docs/scenario.md); rules across fields (one value per link, effectors on existing links, `heading` or `link_angles`) are checked by the server: 422 naming the field"),
    responses((status = 201, body = SimView, headers(("Location" = String, description = "the new simulation"))), (status = 422, description = "a value out of its range or inconsistent with another, or a simulation too heavy for one scheduler worker"), (status = 429, description = "the server is full: its limit of simulations, its measured capacity (--max-worker-utilisation) or its load budget (--max-load)"), (status = 503, description = "Zenoh failed")))]
pub(super) async fn create_sim(State(st): State<ApiState>, body: Body) -> Response {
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
pub(super) async fn list_sims(State(st): State<ApiState>) -> Json<SimList> {
    let reg = &st.registry;
    let sims = reg.list().iter().map(|e| view(e.summary_view())).collect();
    Json(SimList { server_id: reg.server_id.clone(), sims })
}

#[utoipa::path(get, path = "/v1/sims/{id}", params(("id" = String, Path)), responses((status = 200, body = SimView), (status = 404, description = "no such simulation")))]
pub(super) async fn get_sim(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    match st.registry.get(&id) {
        Some(e) => Json(view(e.summary_view())).into_response(),
        None => Problem::from(RegistryError::NotFound(id)).into_response(),
    }
}

#[utoipa::path(delete, path = "/v1/sims/{id}", params(("id" = String, Path)), responses((status = 204, description = "deleted (its recording closed)"), (status = 404, description = "no such simulation")))]
pub(super) async fn delete_sim(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    // Closing a recording waits for the recorder (bounded): off the async workers.
    let reg = st.registry.clone();
    match tokio::task::spawn_blocking(move || reg.delete(&id)).await {
        Ok(Ok(())) => StatusCode::NO_CONTENT.into_response(),
        Ok(Err(e)) => Problem::from(e).into_response(),
        Err(e) => join_failed("delete failed", &e),
    }
}

pub(super) fn control(st: &ApiState, id: &str, op: Control) -> Response {
    match st.registry.control(id, op) {
        Ok(info) => Json(view(info)).into_response(),
        Err(e) => Problem::from(e).into_response(),
    }
}

#[utoipa::path(post, path = "/v1/sims/{id}/pause", params(("id" = String, Path)), responses((status = 200, body = SimView), (status = 404, description = "no such simulation"), (status = 409, description = "not possible in its state")))]
pub(super) async fn pause_sim(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    control(&st, &id, Control::Pause)
}

#[utoipa::path(post, path = "/v1/sims/{id}/resume", params(("id" = String, Path)), responses((status = 200, body = SimView), (status = 404, description = "no such simulation"), (status = 409, description = "not possible in its state"), (status = 422, description = "too heavy for one scheduler worker at its rate"), (status = 429, description = "the server is full (--max-worker-utilisation, --max-load)"), (status = 503, description = "inside a step that has not returned")))]
pub(super) async fn resume_sim(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    control(&st, &id, Control::Resume)
}

#[utoipa::path(post, path = "/v1/sims/{id}/reset", params(("id" = String, Path)), responses((status = 200, body = SimView), (status = 404, description = "no such simulation"), (status = 409, description = "not possible in its state")))]
pub(super) async fn reset_sim(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    control(&st, &id, Control::Reset)
}

/// Step a paused or lockstep simulation: `?steps=N` or a body `{"steps": N}` (default 1).
#[utoipa::path(post, path = "/v1/sims/{id}/step", params(("id" = String, Path), ("steps" = Option<u32>, Query, minimum = 1, maximum = 1_000_000, description = "steps to take (default 1; a body's `steps` wins)")),
    request_body(content = Option<StepRequest>), responses((status = 200, body = SimView, description = "the steps were taken"), (status = 202, body = SimView, description = "the steps go on (progress: steps_pending of GET /v1/sims/{id})", headers(("Location" = String))), (status = 404, description = "no such simulation"), (status = 409, description = "running on its clock, already stepping, or cancelled"), (status = 422, description = "steps out of 1..=1000000"), (status = 503, description = "the server is shutting down")))]
pub(super) async fn step_sim(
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
pub(super) async fn set_rate(State(st): State<ApiState>, Path(id): Path<String>, body: Body) -> Response {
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
pub(super) async fn put_rate(st: State<ApiState>, id: Path<String>, body: Body) -> Response {
    set_rate(st, id, body).await
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use usm_proto::vocab::Topic;

    use super::*;

    /// Every channel of the vocabulary (a new command kind included) is in the REST keys.
    #[test]
    fn rest_keys_list_every_key_of_a_simulation() {
        let v = serde_json::to_value(SimKeys::of("s-1")).unwrap();
        let listed: Vec<&str> = v.as_object().unwrap().values().map(|k| k.as_str().unwrap()).collect();
        for t in Topic::ALL {
            assert!(listed.contains(&t.key("s-1").as_str()), "{} missing from {listed:?}", t.key("s-1"));
        }
        for k in [keys::info("s-1"), keys::control("s-1"), keys::sim_root("s-1")] {
            assert!(listed.contains(&k.as_str()), "{k} missing");
        }
        assert_eq!(listed.len(), Topic::ALL.len() + 3);
    }

    /// `?steps=` follows the core's rule for counts: whole, `3` or `3.0`, within u32.
    #[test]
    fn step_counts_are_whole_numbers_as_in_scenarios() {
        let q = |t: &str| StepQuery { steps: Some(t.to_owned()) }.steps().ok().flatten();
        assert_eq!(q("3"), Some(3));
        assert_eq!(q(" 3.0 "), Some(3));
        assert_eq!(q("4294967295"), Some(u32::MAX));
        for bad in ["2.5", "-1", "4294967296", "abc", "1e400", "NaN", "3 4", ""] {
            assert_eq!(q(bad), None, "{bad:?}");
        }
        assert_eq!(StepQuery { steps: None }.steps().ok(), Some(None));
    }
}
