//! The OpenAPI document of the REST API as this server answers it: the operations declared
//! on the handlers (`sims.rs`, `recordings.rs`, `replays.rs`, `meta.rs`), then what every operation of a kind can also answer (problem
//! details for each error status), the bearer token when one is configured, and this
//! server's limits in the scenario schema (generated from the core's types). No I/O.

use axum::extract::State;
use axum::Json;
use serde_json::{json, Value};
use utoipa::OpenApi;

use super::common::{ApiState, Problem};
use super::{meta, peers, recordings, replays, sims, web};
use crate::config::Limits;

#[derive(OpenApi)]
#[openapi(
    info(title = "usm-sim API", description = "Create and steer underwater swimming manipulator simulations"),
    paths(
        sims::create_sim,
        sims::list_sims,
        sims::get_sim,
        sims::delete_sim,
        sims::pause_sim,
        sims::resume_sim,
        sims::reset_sim,
        sims::step_sim,
        sims::set_rate,
        sims::put_rate,
        meta::healthz,
        recordings::list_recordings,
        recordings::get_recording,
        recordings::start_recording,
        recordings::stop_recording,
        replays::create_replay,
        replays::list_replays,
        replays::get_replay,
        replays::delete_replay,
        replays::control_replay,
        web::list_scenarios,
        web::get_scenario,
        peers::list_peer_sims
    ),
    components(schemas(
        Problem,
        sims::SimView,
        sims::SimKeys,
        sims::SimList,
        sims::StepRequest,
        sims::RateRequest,
        recordings::RecordingView,
        recordings::RecordingList,
        recordings::RecordingStarted,
        replays::ReplayRequest,
        replays::ReplayView,
        replays::ReplayControl,
        web::ShippedScenario,
        peers::PeerSimList,
        peers::PeerSimView
    ))
)]
#[derive(Debug)]
pub struct ApiDoc;

/// `/v1/openapi.json`.
pub(super) async fn openapi(State(st): State<ApiState>) -> Json<serde_json::Value> {
    Json(document(ApiDoc::openapi(), &st.registry.limits, st.api_token.is_some()))
}

/// Errors every operation of a kind can answer, besides those declared on its handler.
fn common_errors(mutating: bool, has_body: bool, protected: bool) -> Vec<(&'static str, &'static str)> {
    let mut out = vec![("403", "the Host (or, for a change, the Origin) is not one this server answers to")];
    if mutating {
        out.push(("413", "the request body is larger than the server's limit (--max-body-bytes)"));
        out.push(("415", "a request body that is not application/json"));
        if protected {
            out.push(("401", "no bearer token, or not this server's (--api-token)"));
        }
    }
    if has_body {
        out.push(("400", "a body that is not the JSON this operation takes (the field and the reason)"));
    }
    out
}

/// The document served at `/v1/openapi.json`.
pub fn document(declared: utoipa::openapi::OpenApi, limits: &Limits, protected: bool) -> Value {
    let mut doc = serde_json::to_value(declared).unwrap_or_else(|_| json!({}));
    let problem = json!({"application/problem+json": {"schema": {"$ref": "#/components/schemas/Problem"}}});
    if let Some(paths) = doc.get_mut("paths").and_then(Value::as_object_mut) {
        for item in paths.values_mut() {
            let Some(item) = item.as_object_mut() else { continue };
            for (method, op) in item.iter_mut() {
                let mutating = method != "get" && method != "head";
                let has_body = op.get("requestBody").is_some();
                let Some(op) = op.as_object_mut() else { continue };
                if protected && mutating {
                    op.insert("security".into(), json!([{"bearer": []}]));
                }
                let responses = op.entry("responses").or_insert_with(|| json!({}));
                let Some(responses) = responses.as_object_mut() else { continue };
                for (code, why) in common_errors(mutating, has_body, protected) {
                    responses.entry(code).or_insert_with(|| json!({"description": why}));
                }
                for (code, response) in responses.iter_mut() {
                    if code.as_str() >= "400" {
                        if let Some(r) = response.as_object_mut() {
                            r.insert("content".into(), problem.clone());
                            r.entry("description").or_insert_with(|| json!("problem details (RFC 9457)"));
                        }
                    }
                }
            }
        }
    }
    if protected {
        let components = doc.as_object_mut().map(|d| d.entry("components").or_insert_with(|| json!({})));
        if let Some(Value::Object(c)) = components {
            c.insert(
                "securitySchemes".into(),
                json!({"bearer": {"type": "http", "scheme": "bearer", "description": "usmd --api-token"}}),
            );
        }
    }
    server_limits(&mut doc, limits);
    host_fields(&mut doc);
    links(&mut doc);
    // The paper's first case as the example of a scenario.
    if let (Some(Value::Object(body)), Ok(example)) = (
        doc.pointer_mut("/paths/~1v1~1sims/post/requestBody/content/application~1json"),
        serde_json::from_str::<Value>(include_str!("../../../scenarios/paper-case-1.json")),
    ) {
        body.insert("example".into(), example);
    }
    doc
}

/// OpenAPI links from what creates a resource to every operation on it, so that a client
/// generator (or a stateful tester) knows where an id comes from.
fn links(doc: &mut Value) {
    // (creating operation, its status, the operations' path prefix, parameter, where the value is)
    let from = [
        ("/v1/sims", "post", "201", "/v1/sims/{id}", "id", "$response.body#/id"),
        ("/v1/replays", "post", "201", "/v1/replays/{id}", "id", "$response.body#/id"),
        ("/v1/sims/{id}/recording/start", "post", "201", "/v1/recordings/{name}", "name", "$response.body#/recording"),
    ];
    for (path, method, status, prefix, param, expr) in from {
        let mut targets = serde_json::Map::new();
        if let Some(Value::Object(paths)) = doc.get("paths") {
            for (p, item) in paths.iter().filter(|(p, _)| p.starts_with(prefix)) {
                let Some(item) = item.as_object() else { continue };
                for (m, op) in item {
                    if let Some(id) = op.get("operationId").and_then(Value::as_str) {
                        targets.insert(
                            id.to_owned(),
                            json!({"operationId": id, "parameters": {param: expr}, "description": format!("{} {p}", m.to_uppercase())}),
                        );
                    }
                }
            }
        }
        let pointer = format!("/paths/{}/{method}/responses/{status}", path.replace('~', "~0").replace('/', "~1"));
        if let Some(Value::Object(r)) = doc.pointer_mut(&pointer) {
            r.insert("links".into(), Value::Object(targets));
        }
    }
}

/// The scenario file's host fields, with hosting's names, ranges and defaults: the core's
/// schema of a scenario leaves them out (it keeps them unread), the server reads them.
fn host_fields(doc: &mut Value) {
    if let Some(Value::Object(props)) = doc.pointer_mut("/components/schemas/Scenario/properties") {
        props.extend(crate::hosting::HostingSpec::schema_properties());
    }
}

/// The core's bounds of a scenario, narrowed to this server's `--max-links` and
/// `--max-step-hz`.
fn server_limits(doc: &mut Value, limits: &Limits) {
    let links = json!(limits.max_links);
    for (pointer, key, value) in [
        ("Scenario/properties/links/oneOf/0/properties/count", "maximum", links.clone()),
        ("Scenario/properties/links/oneOf/1", "maxItems", links.clone()),
        ("EffectorSpec/properties/link", "maximum", links),
        ("RatesSpec/properties/step_hz", "maximum", json!(limits.max_step_hz)),
    ] {
        if let Some(Value::Object(o)) = doc.pointer_mut(&format!("/components/schemas/{pointer}")) {
            o.insert(key.to_owned(), value);
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::hosting::spec as hs;
    use usm_core::scenario as sc;

    fn doc(protected: bool) -> Value {
        let limits = Limits { max_links: 100, max_step_hz: 500, ..Limits::default() };
        document(ApiDoc::openapi(), &limits, protected)
    }

    fn at<'a>(d: &'a Value, pointer: &str) -> &'a Value {
        d.pointer(pointer).unwrap_or_else(|| panic!("no {pointer}"))
    }

    /// The schema's bounds are the core's (one definition of every number), narrowed to the
    /// server's limits.
    #[test]
    fn the_scenario_schema_carries_the_cores_bounds_and_the_servers_limits() {
        let d = doc(false);
        let s = "/components/schemas";
        let f = |x: &Value| x.as_f64().unwrap();
        assert_eq!(f(at(&d, &format!("{s}/Scenario/properties/duration/maximum"))), sc::MAX_DURATION_S);
        assert_eq!(f(at(&d, &format!("{s}/Scenario/properties/real_time_factor/minimum"))), hs::MIN_REAL_TIME_FACTOR);
        assert_eq!(f(at(&d, &format!("{s}/Scenario/properties/real_time_factor/maximum"))), hs::MAX_REAL_TIME_FACTOR);
        assert_eq!(f(at(&d, &format!("{s}/Scenario/properties/watchdog_timeout/minimum"))), hs::MIN_WATCHDOG_TIMEOUT_S);
        assert_eq!(f(at(&d, &format!("{s}/Scenario/properties/watchdog_timeout/maximum"))), hs::MAX_WATCHDOG_TIMEOUT_S);
        assert_eq!(f(at(&d, &format!("{s}/Scenario/properties/name/maxLength"))), sc::MAX_NAME_CHARS as f64);
        assert_eq!(f(at(&d, &format!("{s}/Scenario/properties/effectors/maxItems"))), sc::MAX_EFFECTORS as f64);
        assert_eq!(f(at(&d, &format!("{s}/Scenario/properties/links/oneOf/0/properties/count/maximum"))), 100.0);
        assert_eq!(f(at(&d, &format!("{s}/Scenario/properties/links/oneOf/1/maxItems"))), 100.0);
        assert_eq!(f(at(&d, &format!("{s}/RatesSpec/properties/step_hz/maximum"))), 500.0);
        assert_eq!(
            f(at(&d, &format!("{s}/RateRequest/properties/real_time_factor/maximum"))),
            hs::MAX_REAL_TIME_FACTOR
        );
        assert_eq!(
            f(at(&d, &format!("{s}/StepRequest/properties/steps/maximum"))),
            f64::from(crate::registry::MAX_STEPS_PER_REQUEST)
        );
        let required = at(&d, &format!("{s}/Scenario/required")).as_array().unwrap();
        for field in ["links", "fluid", "initial"] {
            assert!(required.iter().any(|r| r == field), "{field} is required: {required:?}");
        }
        assert_eq!(at(&d, &format!("{s}/Scenario/additionalProperties")), &json!(false));
        // The shipped example is a valid scenario.
        let example = at(&d, "/paths/~1v1~1sims/post/requestBody/content/application~1json/example");
        usm_core::Scenario::from_json(&example.to_string()).unwrap();
    }

    #[test]
    fn every_error_is_problem_details_and_the_token_is_declared_when_set() {
        for protected in [false, true] {
            let d = doc(protected);
            for (path, item) in d["paths"].as_object().unwrap() {
                for (method, op) in item.as_object().unwrap() {
                    let responses = op["responses"].as_object().unwrap();
                    assert!(responses.contains_key("403"), "{method} {path}");
                    for (code, r) in responses {
                        if code.as_str() >= "400" {
                            assert!(r["content"]["application/problem+json"].is_object(), "{method} {path} {code}");
                        }
                    }
                    let mutating = method != "get";
                    assert_eq!(responses.contains_key("401"), protected && mutating, "{method} {path}");
                    assert_eq!(op.get("security").is_some(), protected && mutating, "{method} {path}");
                }
            }
            assert_eq!(d.pointer("/components/securitySchemes/bearer").is_some(), protected);
        }
    }

    /// Issue 22: replay control is one variant per action, each with `action` a single
    /// value, its own field required within the handler's range, and nothing else.
    #[test]
    fn the_replay_control_schema_has_one_exact_variant_per_action() {
        let d = doc(false);
        let body = at(&d, "/paths/~1v1~1replays~1{id}~1control/post/requestBody/content/application~1json/schema");
        assert_eq!(body, &json!({"$ref": "#/components/schemas/ReplayControl"}));
        let variants = at(&d, "/components/schemas/ReplayControl/oneOf").as_array().unwrap();
        assert_eq!(variants.len(), replays::ReplayAction::ALL.len());
        for (v, action) in variants.iter().zip(replays::ReplayAction::ALL) {
            assert_eq!(v["properties"]["action"]["enum"], json!([action.name()]), "{v}");
            assert_eq!(v["additionalProperties"], json!(false), "{v}");
            let props: Vec<&String> = v["properties"].as_object().unwrap().keys().collect();
            let mut required: Vec<&str> =
                v["required"].as_array().unwrap().iter().map(|r| r.as_str().unwrap()).collect();
            required.sort_unstable();
            match action.field() {
                None => {
                    assert_eq!(props, ["action"], "{v}");
                    assert_eq!(required, ["action"], "{v}");
                }
                Some(f) => {
                    assert_eq!(props.len(), 2, "{v}");
                    let mut want = vec!["action", f.name];
                    want.sort_unstable();
                    assert_eq!(required, want, "{v}");
                    let field = &v["properties"][f.name];
                    assert_eq!((field["minimum"].as_f64(), field["maximum"].as_f64()), (Some(f.min), Some(f.max)));
                }
            }
        }
    }

    #[test]
    fn creations_link_to_the_operations_on_what_they_create() {
        let d = doc(false);
        let links = at(&d, "/paths/~1v1~1sims/post/responses/201/links").as_object().unwrap();
        for op in ["get_sim", "delete_sim", "pause_sim", "step_sim", "set_rate", "start_recording"] {
            assert_eq!(links[op]["parameters"]["id"], "$response.body#/id", "{op}");
        }
        let links = at(&d, "/paths/~1v1~1replays/post/responses/201/links").as_object().unwrap();
        assert!(links.contains_key("get_replay") && links.contains_key("delete_replay"), "{links:?}");
    }
}
