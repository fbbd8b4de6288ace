//! `/v1/replays`: start, list, view and stop replays of recordings on Zenoh.

use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::common::{join_failed, json_object, read_body, ApiState, Problem};
use super::recordings::{bad_name, check_recording_name};
use super::sims::SimKeys;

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
    /// With `usmd serve --foxglove`: the replay's own Foxglove WebSocket server, whose
    /// playback control (play, pause, seek, speed) drives the replay.
    pub foxglove: Option<String>,
}

pub(super) fn replay_view(r: &crate::replay::Replay) -> ReplayView {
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
        foxglove: None,
    }
}

/// The view with the replay's Foxglove server, if it has one now.
fn with_foxglove(st: &ApiState, mut v: ReplayView) -> ReplayView {
    v.foxglove = st.foxglove.as_ref().and_then(|f| f.replay_server_now(&v.id)).map(|a| format!("ws://{a}"));
    v
}

/// Replay a recording over Zenoh (paced by its recorded simulation time, scaled by `rate`);
/// pause, resume and seek it through its `control` queryable.
#[utoipa::path(post, path = "/v1/replays", request_body = ReplayRequest,
    responses((status = 201, body = ReplayView), (status = 404, description = "no such recording"), (status = 409, description = "the recording cannot be replayed (unreadable, or nothing on the topics in the window)"), (status = 422, description = "an option out of its range, or a file or message over the server's limits"), (status = 429, description = "--max-replays replays are running")))]
pub(super) async fn create_replay(State(st): State<ApiState>, body: Body) -> Response {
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
        Ok(Ok((id, _, _))) => match st.registry.replay_view(&id, replay_view) {
            Some(mut v) => {
                // Its Foxglove server is opened now, so that the answer can name it.
                if let Some(f) = &st.foxglove {
                    v.foxglove = f.replay_server(&id).await.map(|a| format!("ws://{a}"));
                }
                (StatusCode::CREATED, Json(v)).into_response()
            }
            None => Problem::new(StatusCode::NOT_FOUND, format!("replay {id} ended")).into_response(),
        },
        Ok(Err(e)) => Problem::from(e).into_response(),
        Err(e) => join_failed("replay", &e),
    }
}

#[utoipa::path(get, path = "/v1/replays", responses((status = 200, body = Vec<ReplayView>)))]
pub(super) async fn list_replays(State(st): State<ApiState>) -> Json<Vec<ReplayView>> {
    Json(st.registry.replay_views(replay_view).into_iter().map(|v| with_foxglove(&st, v)).collect())
}

#[utoipa::path(get, path = "/v1/replays/{id}", params(("id" = String, Path)), responses((status = 200, body = ReplayView), (status = 404, description = "no such replay")))]
pub(super) async fn get_replay(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    match st.registry.replay_view(&id, replay_view) {
        Some(v) => Json(with_foxglove(&st, v)).into_response(),
        None => Problem::new(StatusCode::NOT_FOUND, format!("no replay {id:?}")).into_response(),
    }
}

#[utoipa::path(delete, path = "/v1/replays/{id}", params(("id" = String, Path)), responses((status = 204, description = "stopped"), (status = 404, description = "no such replay")))]
pub(super) async fn delete_replay(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    let reg = st.registry.clone();
    match tokio::task::spawn_blocking(move || reg.stop_replay(&id)).await {
        Ok(Ok(())) => StatusCode::NO_CONTENT.into_response(),
        Ok(Err(e)) => Problem::from(e).into_response(),
        Err(e) => join_failed("replay", &e),
    }
}

/// What to do to a replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReplayAction {
    Pause,
    Resume,
    /// From the start of its window.
    Reset,
    /// To `time_s`.
    Seek,
    /// To `rate`.
    Rate,
}

/// The field a control action takes besides `action`: its name, range and meaning (the
/// schema's and the handler's one definition).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionField {
    pub name: &'static str,
    pub min: f64,
    pub max: f64,
    pub what: &'static str,
}

const TIME_S: ActionField =
    ActionField { name: "time_s", min: 0.0, max: crate::replay::MAX_WINDOW_S, what: "Simulated time to seek to [s]." };
const RATE: ActionField = ActionField {
    name: "rate",
    min: crate::hosting::spec::MIN_REAL_TIME_FACTOR,
    max: crate::hosting::spec::MAX_REAL_TIME_FACTOR,
    what: "Speed relative to the recording.",
};

impl ReplayAction {
    /// Every action, in the order the schema lists them.
    pub const ALL: [Self; 5] = [Self::Pause, Self::Resume, Self::Reset, Self::Seek, Self::Rate];

    /// Its name on the wire.
    pub fn name(self) -> &'static str {
        match self {
            Self::Pause => "pause",
            Self::Resume => "resume",
            Self::Reset => "reset",
            Self::Seek => "seek",
            Self::Rate => "rate",
        }
    }

    /// The one field this action takes besides `action`, if any: the schema's variant of the
    /// action requires it, and a request of any other action may not carry it.
    pub fn field(self) -> Option<ActionField> {
        match self {
            Self::Pause | Self::Resume | Self::Reset => None,
            Self::Seek => Some(TIME_S),
            Self::Rate => Some(RATE),
        }
    }
}

/// A change to a running replay, as its Zenoh `control` queryable takes it: a plain struct
/// (the wire format, and the 422 naming a missing field, as they always were), whose schema
/// says per action what [`ReplayControl::to_request`] accepts (below).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayControl {
    pub action: ReplayAction,
    /// Simulated time to seek to [s], for `seek` (`Some(None)`: an explicit `null`, which the
    /// schema does not allow either).
    #[serde(default, deserialize_with = "present")]
    pub time_s: Option<Option<f64>>,
    /// Speed relative to the recording, for `rate` (0.001 to 10000).
    #[serde(default, deserialize_with = "present")]
    pub rate: Option<Option<f64>>,
}

/// A field that is there, as opposed to missing (`null` is there, and refused).
fn present<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<Option<f64>>, D::Error> {
    Option::<f64>::deserialize(d).map(Some)
}

impl ReplayControl {
    /// The Zenoh control request this asks for, or a 422 naming the field: the action's own
    /// field is present and in its range, and no other action's field is there (it would be
    /// ignored, while the client meant something by it).
    fn to_request(&self) -> Result<usm_proto::v1::ControlRequest, Response> {
        use usm_proto::v1::{ControlAction, ControlRequest};
        let refuse =
            |field: &str, why: String| Problem::new(StatusCode::UNPROCESSABLE_ENTITY, why).field(field).into_response();
        let action = self.action.name();
        let own = self.action.field();
        for (field, value) in [(TIME_S, self.time_s), (RATE, self.rate)] {
            let name = field.name;
            if value == Some(None) {
                return Err(refuse(name, format!("{name}: must be a number, not null")));
            }
            match (own == Some(field), value.flatten()) {
                (true, None) => return Err(refuse(name, format!("{name}: missing ({action} needs it)"))),
                (true, Some(x)) => usm_core::scenario::in_range(name, x, field.min, field.max)
                    .map_err(|e| refuse(name, e.to_string()))?,
                (false, Some(_)) => {
                    let owner =
                        ReplayAction::ALL.into_iter().find(|a| a.field() == Some(field)).map_or("", |a| a.name());
                    return Err(refuse(name, format!("{name}: not a field of {action} (only of {owner})")));
                }
                (false, None) => {}
            }
        }
        let action = match self.action {
            ReplayAction::Pause => ControlAction::Pause,
            ReplayAction::Resume => ControlAction::Resume,
            ReplayAction::Reset => ControlAction::Reset,
            ReplayAction::Seek => ControlAction::Seek,
            ReplayAction::Rate => ControlAction::SetRealTimeFactor,
        };
        Ok(ControlRequest {
            action: action as i32,
            seek_time_s: self.time_s.flatten().unwrap_or(0.0),
            real_time_factor: self.rate.flatten().unwrap_or(0.0),
            ..Default::default()
        })
    }
}

/// The request's schema, exactly what the handler accepts: one object per action (`oneOf`),
/// its `action` a single value, the action's own field required within its range, nothing
/// else (serde denies unknown fields, [`ReplayControl::to_request`] the other actions'). A
/// derive cannot say this of a struct.
impl utoipa::PartialSchema for ReplayControl {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{AdditionalProperties, ObjectBuilder, OneOfBuilder, Type};
        let mut one_of = OneOfBuilder::new().description(Some(
            "A change to a running replay, as its Zenoh `control` queryable takes it: `pause`, `resume`, \
             `reset` (to the start of its window), `seek` to `time_s`, `rate` to `rate`; each action with \
             its own field only.",
        ));
        for a in ReplayAction::ALL {
            let mut variant = ObjectBuilder::new()
                .title(Some(a.name()))
                .property("action", ObjectBuilder::new().schema_type(Type::String).enum_values(Some([a.name()])))
                .required("action")
                .additional_properties(Some(AdditionalProperties::FreeForm(false)));
            if let Some(f) = a.field() {
                let number = ObjectBuilder::new()
                    .schema_type(Type::Number)
                    .minimum(Some(f.min))
                    .maximum(Some(f.max))
                    .description(Some(f.what));
                variant = variant.property(f.name, number).required(f.name);
            }
            one_of = one_of.item(variant);
        }
        one_of.into()
    }
}

impl utoipa::ToSchema for ReplayControl {}

/// How long the replay's control queryable may take to answer.
const CONTROL_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

/// Pause, resume, seek, restart a replay or change its rate: the same request its Zenoh
/// `control` queryable takes, for the web view and curl.
#[utoipa::path(post, path = "/v1/replays/{id}/control", params(("id" = String, Path)), request_body = ReplayControl,
    responses((status = 200, body = ReplayView), (status = 400, description = "not a control request"), (status = 422, description = "an action without its field or with another action's, a value out of its range (the field named), or a value the replay refuses"), (status = 404, description = "no such replay"), (status = 503, description = "the replay did not answer in time")))]
pub(super) async fn control_replay(State(st): State<ApiState>, Path(id): Path<String>, body: Body) -> Response {
    use usm_proto::v1::ControlReply;
    use usm_proto::Message as _;
    let bytes = match read_body(body, st.registry.limits.max_body_bytes).await {
        Ok(b) => b,
        Err(r) => return r,
    };
    let req: ReplayControl = match json_object(&bytes) {
        Ok(r) => r,
        Err(e) => return Problem::new(StatusCode::BAD_REQUEST, format!("replay control: {e}")).into_response(),
    };
    let request = match req.to_request() {
        Ok(r) => r,
        Err(refused) => return refused,
    };
    if st.registry.replay_view(&id, |_| ()).is_none() {
        return Problem::new(StatusCode::NOT_FOUND, format!("no replay {id:?}")).into_response();
    }
    let session = &st.registry.session;
    let reply = async {
        let replies =
            session.get(crate::keys::control(&id)).payload(request.encode_to_vec()).timeout(CONTROL_WAIT).await.ok()?;
        let r = replies.recv_async().await.ok()?;
        let sample = r.result().ok()?;
        ControlReply::decode(&*sample.payload().to_bytes()).ok()
    };
    match tokio::time::timeout(CONTROL_WAIT + std::time::Duration::from_millis(500), reply).await {
        Ok(Some(r)) if r.ok => match st.registry.replay_view(&id, replay_view) {
            Some(v) => Json(v).into_response(),
            None => Problem::new(StatusCode::NOT_FOUND, format!("replay {id} ended")).into_response(),
        },
        Ok(Some(r)) => Problem::new(StatusCode::UNPROCESSABLE_ENTITY, r.error)
            .field(req.action.field().map_or("action", |f| f.name))
            .into_response(),
        _ => {
            Problem::new(StatusCode::SERVICE_UNAVAILABLE, format!("replay {id} did not answer in time")).into_response()
        }
    }
}
