#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Scenario parsing and validation: every bad value names its field and the reason.

mod common;

use common::*;
use serde_json::{json, Value};
use usm_core::{Scenario, ScenarioError, Simulation};

fn case1() -> Value {
    serde_json::from_str(&std::fs::read_to_string(scenario_path("paper-case-1.json")).unwrap()).unwrap()
}

fn err_of(v: &Value) -> ScenarioError {
    Scenario::from_json(&v.to_string()).expect_err("must be rejected")
}

fn expect(v: Value, field: &str, reason_part: &str) {
    let e = err_of(&v);
    assert_eq!(e.field(), field, "{e}");
    assert!(e.reason().contains(reason_part), "reason {:?} lacks {reason_part:?}", e.reason());
}

#[test]
fn shipped_scenarios_parse_and_run_a_step() {
    for entry in std::fs::read_dir(scenario_path("")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "json") {
            let s = Scenario::from_json(&std::fs::read_to_string(&path).unwrap()).unwrap();
            let mut sim = Simulation::new(&s).unwrap();
            sim.step().unwrap();
        }
    }
}

#[test]
fn bad_values_name_their_field() {
    let mut v = case1();
    v["effectors"][2]["link"] = json!(17);
    expect(v, "effectors[2].link", "link 17 is out of range 1..=16");

    let mut v = case1();
    v["links"]["mass"] = json!(-0.5);
    expect(v, "links.mass", "must be > 0");

    let mut v = case1();
    v["control"]["guidance"]["lookahead"] = json!(0.0);
    expect(v, "control.guidance.lookahead", "must be > 0");

    let mut v = case1();
    v["effectors"] = json!([{"link": 1, "angle": 0.0}, {"link": 2, "angle": 1.0}]);
    v["control"]["allocation"]["weights"] = json!([1.0, 1.0]);
    expect(v, "control.allocation", "at least 3");

    let mut v = case1();
    v["control"]["allocation"]["weights"] = json!([1.0, 1.0]);
    expect(v, "control.allocation.weights", "expected 3");

    let mut v = case1();
    v["control"]["allocation"]["weights"] = json!([1.0, 0.0, 1.0]);
    expect(v, "control.allocation.weights[1]", "must be > 0");

    let mut v = case1();
    v["rates"]["step_hz"] = json!(0);
    expect(v, "rates.step_hz", "outside");

    let mut v = case1();
    v["links"]["count"] = json!(1);
    expect(v, "links.count", "at least 2");

    let mut v = case1();
    v["initial"]["link_angles"] = json!([0.0, 0.1]);
    v["initial"].as_object_mut().unwrap().remove("heading");
    expect(v, "initial.link_angles", "expected 16");

    let mut v = case1();
    v["initial"].as_object_mut().unwrap().remove("heading");
    expect(v, "initial.heading", "missing");

    let mut v = case1();
    v["links"] = json!([{"length": 0.1, "mass": 1.0, "semi_axes": [0.03, 0.05]}, {"length": 0.1, "mass": 1.0, "semi_axes": [0.03, -0.05]}]);
    v["effectors"] = json!([]);
    v["control"] = json!({});
    expect(v, "links[1].semi_axes[1]", "must be > 0");

    let mut v = case1();
    v["control"]["effector_forces"] = json!([1.0, 2.0, 3.0]);
    expect(v, "control.effector_forces", "cannot be combined with allocation");

    let mut v = case1();
    v["effectors"][0]["max_force"] = json!(-1.0);
    expect(v, "effectors[0].max_force", "must be > 0");

    let mut v = case1();
    v["fluid"]["current"] = json!([0.0, 1e308 * 10.0]);
    // serde_json cannot even represent it: the number is null and the type is wrong.
    let e = err_of(&v);
    assert!(e.field().starts_with("fluid.current"), "{e}");
}

#[test]
fn unknown_fields_and_wrong_types_are_rejected_with_their_path() {
    let mut v = case1();
    v["control"]["cm_pd"]["ki"] = json!(1.0);
    let e = err_of(&v);
    assert_eq!(e.field(), "control.cm_pd.ki");
    assert!(e.reason().contains("unknown field `ki`"), "{e}");

    let mut v = case1();
    v["recording_path"] = json!("/tmp/x");
    let e = err_of(&v);
    assert!(e.reason().contains("unknown field `recording_path`"), "{e}");

    // The host's fields are known to the format, kept as written and written back; their
    // meaning and checks are the host's (usm-server's hosting::spec).
    let mut v = case1();
    v["mode"] = json!("sideways");
    v["real_time_factor"] = json!(2.5);
    let s = Scenario::from_json(&v.to_string()).unwrap();
    assert_eq!(s.host_fields.get("mode"), Some(&json!("sideways")));
    let back: serde_json::Value = serde_json::from_str(&s.to_json()).unwrap();
    assert_eq!((&back["mode"], &back["real_time_factor"]), (&json!("sideways"), &json!(2.5)));
    assert_eq!(Scenario::from_json(&s.to_json()).unwrap(), s);

    let mut v = case1();
    v["links"]["count"] = json!("sixteen");
    let e = err_of(&v);
    assert_eq!(e.field(), "links.count", "{e}");

    let mut v = case1();
    v["effectors"][1]["angle"] = json!(null);
    let e = err_of(&v);
    assert_eq!(e.field(), "effectors[1].angle", "{e}");

    let mut v = case1();
    v["links"] = json!([{"length": 0.1, "mass": 1.0, "semi_axes": [0.03, 0.05], "colour": "red"}]);
    let e = err_of(&v);
    assert_eq!(e.field(), "links[0].colour", "{e}");
    assert!(e.reason().contains("colour"), "{e}");
}

#[test]
fn garbage_never_panics() {
    let inputs = [
        "",
        "{",
        "null",
        "[]",
        "42",
        "{\"links\": {}}",
        "{\"links\": [], \"fluid\": {}, \"initial\": {}}",
        "{\"name\": \"x\", \"links\": {\"count\": 18446744073709551615, \"length\": 1, \"mass\": 1, \"semi_axes\": [1,1]}}",
    ];
    for text in inputs {
        let r = Scenario::from_json(text);
        assert!(r.is_err(), "{text}");
    }
    // Mutate every number of a valid scenario to hostile values: each either parses and
    // runs a step, or is rejected; none panics.
    let base = case1();
    let mut paths = Vec::new();
    collect_numbers(&base, String::new(), &mut paths);
    for p in &paths {
        for bad in [json!(0), json!(-1.0), json!(1e300), json!(-1e-300), json!(1e9)] {
            let mut v = base.clone();
            *v.pointer_mut(p).unwrap() = bad.clone();
            if let Ok(s) = Scenario::from_json(&v.to_string()) {
                if let Ok(mut sim) = Simulation::new(&s) {
                    let _ = sim.step();
                }
            }
        }
    }
    assert!(paths.len() > 20);
}

fn collect_numbers(v: &Value, path: String, out: &mut Vec<String>) {
    match v {
        Value::Number(_) => out.push(path),
        Value::Array(a) => a.iter().enumerate().for_each(|(i, x)| collect_numbers(x, format!("{path}/{i}"), out)),
        Value::Object(o) => o.iter().for_each(|(k, x)| collect_numbers(x, format!("{path}/{k}"), out)),
        _ => {}
    }
}

#[test]
fn per_link_form_and_overrides() {
    let s = load_scenario("open-loop-current.json");
    let m = usm_core::Model::from_scenario(&s);
    assert_eq!(m.link_count(), 12);
    assert_eq!(m.links[0].inertia_kgm2, 0.0012);
    assert_eq!(m.links[11].hydro.cn, 10.0);
    // linear_drag overrides the linear coefficients of every link.
    assert!(m.links.iter().all(|l| l.hydro.ct_lin == 0.2 && l.hydro.cn_lin == 2.0));
    assert_eq!(m.current_mps, [0.1, -0.05]);
    // Round trip through JSON keeps the scenario.
    let again = Scenario::from_json(&s.to_json()).unwrap();
    assert_eq!(again, s);
}

/// Issue 16: the duration has one range (the hosting numbers' are in usm-server's
/// `hosting::spec`).
#[test]
fn the_duration_has_one_range() {
    let mut v = case1();
    v["duration"] = json!(1e308);
    assert_eq!(err_of(&v).field(), "duration");
    let e = usm_core::scenario::in_range("rate", f64::NAN, 0.0, 1.0).unwrap_err();
    assert_eq!(e.field(), "rate");
}

/// Fuzz (seeded, bounded): scenario files with values replaced by extremes, wrong types and
/// huge counts parse to a clear error or to a scenario that builds and steps; never a panic.
#[test]
fn mutated_scenarios_never_panic() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::SmallRng::seed_from_u64(16);
    let extremes = [
        json!(1e-300),
        json!(-1e-300),
        json!(1e308),
        json!(-1e308),
        json!(0),
        json!(-1),
        json!(u64::MAX),
        json!(4097),
        json!(1e12),
        json!("x"),
        json!(null),
        json!([]),
        json!({}),
        json!(true),
        json!([1e308, -1e308]),
    ];
    // Every path to a scalar of a shipped scenario.
    fn paths(v: &Value, prefix: Vec<String>, out: &mut Vec<Vec<String>>) {
        match v {
            Value::Object(m) => m.iter().for_each(|(k, x)| {
                let mut p = prefix.clone();
                p.push(k.clone());
                out.push(p.clone());
                paths(x, p, out);
            }),
            Value::Array(a) => a.iter().enumerate().for_each(|(i, x)| {
                let mut p = prefix.clone();
                p.push(i.to_string());
                out.push(p.clone());
                paths(x, p, out);
            }),
            _ => {}
        }
    }
    let mut ok = 0;
    for file in ["paper-case-1.json", "paper-case-4.json", "eel-gait.json", "open-loop-current.json"] {
        let base: Value = serde_json::from_str(&std::fs::read_to_string(scenario_path(file)).unwrap()).unwrap();
        let mut all = Vec::new();
        paths(&base, Vec::new(), &mut all);
        for _ in 0..400 {
            let mut v = base.clone();
            for _ in 0..rng.random_range(1..=3) {
                let pointer: String = all[rng.random_range(0..all.len())].iter().map(|k| format!("/{k}")).collect();
                if let Some(at) = v.pointer_mut(&pointer) {
                    *at = extremes[rng.random_range(0..extremes.len())].clone();
                }
            }
            match Scenario::from_json(&v.to_string()) {
                Err(e) => assert!(!e.field().is_empty() || !e.reason().is_empty(), "{e}"),
                Ok(s) => {
                    if s.link_count() > 64 {
                        continue; // valid but slow to step in a test
                    }
                    if let Ok(mut sim) = Simulation::new(&s) {
                        for _ in 0..3 {
                            if sim.step().is_err() {
                                break;
                            }
                        }
                        ok += 1;
                    }
                }
            }
        }
    }
    assert!(ok > 50, "only {ok} mutated scenarios were valid: the mutations are too coarse to test stepping");
}

/// Issue 16 (found by Schemathesis): JSON Schema's `integer` includes `16.0`, which serde
/// refused for counts; and serde read a struct from an array of its fields in order, so
/// `"control": [null]` was a control block.
#[test]
fn counts_are_whole_numbers_in_either_spelling_and_blocks_are_objects() {
    let mut v = case1();
    v["links"]["count"] = json!(16.0);
    v["rates"]["step_hz"] = json!(100.0);
    v["effectors"][0]["link"] = json!(1.0);
    let s = Scenario::from_json(&v.to_string()).unwrap();
    assert_eq!((s.link_count(), s.rates.step_hz, s.effectors[0].link), (16, 100, 1));
    for (count, why) in [(json!(16.5), "whole number"), (json!(-3), "whole number"), (json!(1e300), "whole number")] {
        let mut v = case1();
        v["links"]["count"] = count;
        expect(v, "links.count", why);
    }
    let mut v = case1();
    v["rates"]["step_hz"] = json!(5e9);
    expect(v, "rates.step_hz", "whole number");
    for (field, pointer) in [
        ("control", "/control"),
        ("fluid", "/fluid"),
        ("rates", "/rates"),
        ("effectors[1]", "/effectors/1"),
        ("control.guidance", "/control/guidance"),
    ] {
        let mut v = case1();
        *v.pointer_mut(pointer).unwrap() = json!([null, null]);
        expect(v, field, "an object is expected");
    }
    expect(json!([1, 2]), "(document)", "an object is expected");
}

#[test]
fn a_name_is_short_printable_text() {
    for (name, why) in [("", "1..=256"), ("a\nb", "control characters"), ("\u{7}", "control characters")] {
        let mut v = case1();
        v["name"] = json!(name);
        expect(v, "name", why);
    }
    let mut v = case1();
    v["name"] = json!("x".repeat(257));
    expect(v, "name", "257 characters");
    let mut v = case1();
    v["name"] = json!("é".repeat(256));
    Scenario::from_json(&v.to_string()).unwrap();
}
