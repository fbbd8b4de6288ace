//! How a scenario is hosted: run mode, clock, real-time factor, watchdog, recording, and what
//! happens at the end of `duration`, read from the scenario file's host fields
//! ([`usm_core::scenario::HOST_FIELDS`]) and checked here, with their ranges and defaults.
//!
//! Owns the meaning of those six fields and nothing else: plain data, no I/O. The core keeps
//! the fields unread; a caller that hosts a scenario its own way (`usmd run`, a demo) builds
//! its own [`HostingSpec`] instead of editing the scenario.

use serde_json::{json, Map, Value};
use usm_core::scenario::{in_range, ScenarioError};
use usm_core::Scenario;
pub use usm_proto::vocab::{AtDuration, ClockMode, RunMode};

/// The most a real-time factor (or a replay rate) may be.
pub const MAX_REAL_TIME_FACTOR: f64 = 10_000.0;
/// The least a real-time factor (or a replay rate) may be: at 1 Hz one step per 1000 s of
/// wall time. Below it the period of a step is no longer a time a scheduler can wait for
/// (1e-300 overflows every clock type).
pub const MIN_REAL_TIME_FACTOR: f64 = 1e-3;
/// The shortest and longest watchdog timeout of a hosted simulation [s].
pub const MIN_WATCHDOG_TIMEOUT_S: f64 = 1e-3;
pub const MAX_WATCHDOG_TIMEOUT_S: f64 = 86_400.0;
/// Default watchdog timeout of `wrench` and `direct` simulations [s].
pub const DEFAULT_WATCHDOG_S: f64 = 0.5;

/// Check a real-time factor or a replay rate (also when it is changed at run time, over
/// REST, Zenoh or for a replay): finite, within
/// [`MIN_REAL_TIME_FACTOR`]..=[`MAX_REAL_TIME_FACTOR`].
pub fn check_real_time_factor(field: &str, rtf: f64) -> Result<(), ScenarioError> {
    in_range(field, rtf, MIN_REAL_TIME_FACTOR, MAX_REAL_TIME_FACTOR)
}

/// Check a watchdog timeout [s]: within [`MIN_WATCHDOG_TIMEOUT_S`]..=[`MAX_WATCHDOG_TIMEOUT_S`].
pub fn check_watchdog_timeout(field: &str, seconds: f64) -> Result<(), ScenarioError> {
    in_range(field, seconds, MIN_WATCHDOG_TIMEOUT_S, MAX_WATCHDOG_TIMEOUT_S)
}

/// How one simulation is hosted.
#[derive(Debug, Clone, PartialEq)]
pub struct HostingSpec {
    pub mode: RunMode,
    pub clock: ClockMode,
    pub real_time_factor: f64,
    pub watchdog_timeout_s: f64,
    /// Record from creation (the server chooses the file).
    pub record: bool,
    pub at_duration: AtDuration,
}

impl Default for HostingSpec {
    fn default() -> Self {
        Self {
            mode: RunMode::default(),
            clock: ClockMode::default(),
            real_time_factor: 1.0,
            watchdog_timeout_s: DEFAULT_WATCHDOG_S,
            record: false,
            at_duration: AtDuration::default(),
        }
    }
}

fn invalid(field: &str, reason: impl Into<String>) -> ScenarioError {
    ScenarioError::Invalid { field: field.to_owned(), reason: reason.into() }
}

fn wrong_type(field: &str, want: &str, got: &Value) -> ScenarioError {
    ScenarioError::Parse { field: field.to_owned(), reason: format!("expected {want}, got {got}") }
}

fn choice<T>(
    field: &str,
    v: &Value,
    from_name: fn(&str) -> Option<T>,
    names: fn() -> String,
) -> Result<T, ScenarioError> {
    let name = v.as_str().ok_or_else(|| wrong_type(field, "a string", v))?;
    from_name(name).ok_or_else(|| ScenarioError::Parse {
        field: field.to_owned(),
        reason: format!("unknown variant `{name}`, expected one of {}", names()),
    })
}

/// The fields of a JSON object built here.
fn fields(v: Value) -> Map<String, Value> {
    match v {
        Value::Object(m) => m,
        _ => Map::new(),
    }
}

fn number(field: &str, v: &Value) -> Result<f64, ScenarioError> {
    v.as_f64().ok_or_else(|| wrong_type(field, "a number", v))
}

impl HostingSpec {
    /// What `usmd run` does with any scenario: the whole stack server-side, as fast as it
    /// goes, nothing recorded by the host, and the run's length its own.
    pub fn batch() -> Self {
        Self { clock: ClockMode::Fast, at_duration: AtDuration::Continue, ..Self::default() }
    }

    /// Read and check a scenario's host fields (absent ones take their defaults). The error
    /// names the field.
    pub fn of(scenario: &Scenario) -> Result<Self, ScenarioError> {
        let mut spec = Self::default();
        for (key, v) in &scenario.host_fields {
            let key = key.as_str();
            if v.is_null() {
                continue;
            }
            match key {
                "mode" => spec.mode = choice(key, v, RunMode::from_name, RunMode::names)?,
                "clock" => spec.clock = choice(key, v, ClockMode::from_name, ClockMode::names)?,
                "at_duration" => spec.at_duration = choice(key, v, AtDuration::from_name, AtDuration::names)?,
                "real_time_factor" => {
                    spec.real_time_factor = number(key, v)?;
                    check_real_time_factor(key, spec.real_time_factor)?;
                }
                "watchdog_timeout" => {
                    spec.watchdog_timeout_s = number(key, v)?;
                    check_watchdog_timeout(key, spec.watchdog_timeout_s)?;
                }
                "record" => spec.record = v.as_bool().ok_or_else(|| wrong_type(key, "true or false", v))?,
                // The core lets through only HOST_FIELDS; a new one it names is read here.
                other => return Err(invalid(other, "not a field this server knows how to host")),
            }
        }
        let effectors = scenario.effectors.len();
        if spec.mode == RunMode::Wrench && effectors < 3 {
            return Err(invalid(
                "mode",
                format!("wrench mode allocates tau_CM to the effectors: {effectors} effectors, at least 3 are needed"),
            ));
        }
        Ok(spec)
    }

    /// The spec as the scenario file's host fields (what a recording's metadata says the
    /// session was hosted as).
    pub fn to_fields(&self) -> Map<String, Value> {
        let v = json!({
            "mode": self.mode.name(),
            "clock": self.clock.name(),
            "real_time_factor": self.real_time_factor,
            "watchdog_timeout": self.watchdog_timeout_s,
            "record": self.record,
            "at_duration": self.at_duration.name(),
        });
        fields(v)
    }

    /// The scenario as hosted: its own fields, and this spec as its host fields.
    pub fn applied_to(&self, scenario: &Scenario) -> Scenario {
        let mut s = scenario.clone();
        s.host_fields = self.to_fields();
        s
    }

    /// JSON Schema of the host fields, merged into the scenario's schema of the OpenAPI
    /// document: the same names, ranges and defaults as [`HostingSpec::of`] (`null` is
    /// accepted as "the default", as it always was).
    pub fn schema_properties() -> Map<String, Value> {
        // A closed set of names (`null` too: the default).
        let choice = |names: Vec<&'static str>, default: &str, description: &str| {
            let mut values: Vec<Value> = names.into_iter().map(Value::from).collect();
            values.push(Value::Null);
            json!({"type": ["string", "null"], "enum": values, "default": default, "description": description})
        };
        let d = Self::default();
        let v = json!({
            "mode": choice(
                RunMode::ALL.iter().map(|m| m.name()).collect(),
                d.mode.name(),
                "Who computes the commands when hosted by `usmd serve`: the scenario's whole stack (`server`), a client's tau_CM (`wrench`), or a client's effector forces and joint commands (`direct`).",
            ),
            "clock": choice(
                ClockMode::ALL.iter().map(|m| m.name()).collect(),
                d.clock.name(),
                "How a hosted simulation advances: paced at `real_time_factor`, as fast as it goes, or one step per command or step request.",
            ),
            "real_time_factor": {
                "type": ["number", "null"], "minimum": MIN_REAL_TIME_FACTOR, "maximum": MAX_REAL_TIME_FACTOR,
                "default": d.real_time_factor,
                "description": "Target real-time factor of the `realtime` clock.",
            },
            "watchdog_timeout": {
                "type": ["number", "null"], "minimum": MIN_WATCHDOG_TIMEOUT_S, "maximum": MAX_WATCHDOG_TIMEOUT_S,
                "default": d.watchdog_timeout_s,
                "description": "Seconds without a client command after which `wrench` and `direct` simulations hold safe commands.",
            },
            "record": {
                "type": ["boolean", "null"], "default": d.record,
                "description": "Record the hosted session to MCAP from its creation; the server chooses the file.",
            },
            "at_duration": choice(
                AtDuration::ALL.iter().map(|m| m.name()).collect(),
                d.at_duration.name(),
                "What a hosted simulation does when it reaches `duration`: finish (status `finished`, recording closed), pause, or continue.",
            ),
        });
        fields(v)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn case1() -> Value {
        serde_json::from_str(include_str!("../../../scenarios/paper-case-1.json")).unwrap()
    }

    fn spec_of(v: &Value) -> Result<HostingSpec, ScenarioError> {
        HostingSpec::of(&Scenario::from_json(&v.to_string()).unwrap())
    }

    #[test]
    fn absent_fields_take_their_defaults() {
        let mut v = case1();
        for k in usm_core::scenario::HOST_FIELDS {
            v.as_object_mut().unwrap().remove(k);
        }
        assert_eq!(spec_of(&v).unwrap(), HostingSpec::default());
    }

    #[test]
    fn every_field_is_read_and_written_back() {
        let mut v = case1();
        v["mode"] = json!("direct");
        v["clock"] = json!("lockstep");
        v["real_time_factor"] = json!(2.5);
        v["watchdog_timeout"] = json!(3.0);
        v["record"] = json!(true);
        v["at_duration"] = json!("pause");
        let spec = spec_of(&v).unwrap();
        let want = HostingSpec {
            mode: RunMode::Direct,
            clock: ClockMode::Lockstep,
            real_time_factor: 2.5,
            watchdog_timeout_s: 3.0,
            record: true,
            at_duration: AtDuration::Pause,
        };
        assert_eq!(spec, want);
        let scenario = Scenario::from_json(&v.to_string()).unwrap();
        let again = Scenario::from_json(&spec.applied_to(&scenario).to_json()).unwrap();
        assert_eq!(HostingSpec::of(&again).unwrap(), want);
    }

    /// Issue 16: every hosting number has one range, and its ends are accepted.
    #[test]
    fn hosting_numbers_have_one_range_with_accepted_ends() {
        for (field, bad) in [
            ("real_time_factor", json!(1e-300)),
            ("real_time_factor", json!(0.0)),
            ("real_time_factor", json!(1e5)),
            ("real_time_factor", json!("fast")),
            ("watchdog_timeout", json!(1e20)),
            ("watchdog_timeout", json!(1e-300)),
            ("mode", json!("sideways")),
            ("mode", json!(3)),
            ("clock", json!("slow")),
            ("at_duration", json!("never")),
            ("record", json!("yes")),
        ] {
            let mut v = case1();
            v[field] = bad.clone();
            let e = spec_of(&v).unwrap_err();
            assert_eq!(e.field(), field, "{field}={bad}: {e}");
        }
        for (field, ok) in [
            ("real_time_factor", MIN_REAL_TIME_FACTOR),
            ("real_time_factor", MAX_REAL_TIME_FACTOR),
            ("watchdog_timeout", MIN_WATCHDOG_TIMEOUT_S),
            ("watchdog_timeout", MAX_WATCHDOG_TIMEOUT_S),
        ] {
            let mut v = case1();
            v[field] = json!(ok);
            spec_of(&v).unwrap_or_else(|e| panic!("{field}={ok}: {e}"));
        }
    }

    #[test]
    fn wrench_mode_needs_three_effectors() {
        let mut v = case1();
        v["effectors"] = json!([{"link": 1, "angle": 0.0}]);
        v["control"] = json!({});
        v["mode"] = json!("wrench");
        assert_eq!(spec_of(&v).unwrap_err().field(), "mode");
    }

    #[test]
    fn the_schema_names_every_host_field() {
        let props = HostingSpec::schema_properties();
        let mut keys: Vec<&str> = props.keys().map(String::as_str).collect();
        keys.sort_unstable();
        let mut want = usm_core::scenario::HOST_FIELDS.to_vec();
        want.sort_unstable();
        assert_eq!(keys, want);
    }
}
