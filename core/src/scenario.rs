//! Scenario files (`docs/scenario.md`): plain serde data, then [`Scenario::validate`].
//!
//! Parsing rejects unknown fields and wrong types with the JSON path of the field;
//! validation rejects values that parse but make no physical or logical sense, again
//! naming the field. Nothing here panics on any input.

use serde::de::{self, Deserializer, MapAccess, SeqAccess, Visitor};
use serde::{Deserialize, Serialize};
use std::fmt;

/// The largest robot a scenario may describe. Keeps memory and step cost bounded for
/// untrusted input; the dynamics themselves have no such limit.
pub const MAX_LINKS: usize = 4096;
/// The largest number of effectors a scenario may describe.
pub const MAX_EFFECTORS: usize = 4096;
/// The longest scenario name [characters]; a name has no control characters (it is logged
/// and shown as it is).
pub const MAX_NAME_CHARS: usize = 256;
/// The fastest simulation tick a scenario may ask for.
pub const MAX_STEP_HZ: u32 = 100_000;

/// A whole scenario file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    #[serde(default = "default_name")]
    #[cfg_attr(feature = "schema", schema(min_length = 1, max_length = 256, pattern = r"^[^\u0000-\u001f\u007f]*$"))]
    pub name: String,
    #[cfg_attr(feature = "schema", schema(schema_with = schema::links))]
    pub links: LinksSpec,
    pub fluid: FluidSpec,
    #[serde(default)]
    #[cfg_attr(feature = "schema", schema(max_items = 4096))]
    pub effectors: Vec<EffectorSpec>,
    pub initial: InitialSpec,
    #[serde(default)]
    pub control: ControlSpec,
    #[serde(default)]
    pub rates: RatesSpec,
    /// Seconds of simulated time for a batch run.
    #[serde(default = "default_duration")]
    #[cfg_attr(feature = "schema", schema(exclusive_minimum = 0.0, maximum = 3.2e8))]
    pub duration: f64,
    /// The fields of the file that belong to its host (`usmd serve`: [`HOST_FIELDS`]), as
    /// they were written: the core keeps them without reading them, so that one file serves
    /// both the core and the server, and writes them back in [`Scenario::to_json`].
    #[serde(skip)]
    pub host_fields: serde_json::Map<String, serde_json::Value>,
}

/// The top-level fields of the scenario format that say how a server hosts the scenario
/// (`docs/scenario.md`), not what it is. Their types, ranges and defaults belong to the host
/// (usm-server's `hosting::spec`); the core accepts them in a file and passes them on.
pub const HOST_FIELDS: [&str; 6] = ["mode", "clock", "real_time_factor", "watchdog_timeout", "record", "at_duration"];

/// The longest simulated duration a scenario may ask for [s] (ten years).
pub const MAX_DURATION_S: f64 = 3.2e8;

/// A finite number within `min..=max`; the error names the field and the range.
pub fn in_range(field: &str, x: f64, min: f64, max: f64) -> Result<(), ScenarioError> {
    finite(field, x)?;
    if (min..=max).contains(&x) {
        Ok(())
    } else {
        Err(ScenarioError::invalid(field, format!("{x} is outside the accepted range {min}..={max}")))
    }
}

fn default_name() -> String {
    "scenario".to_owned()
}
fn default_duration() -> f64 {
    60.0
}

/// Either the uniform shorthand or one object per link (index 0 = link 1 = tail).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum LinksSpec {
    Uniform(UniformLinks),
    PerLink(Vec<LinkSpec>),
}

/// `{"count", "length", "mass", "semi_axes"}`: n identical links.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct UniformLinks {
    #[cfg_attr(feature = "schema", schema(minimum = 2, maximum = 4096))]
    #[serde(deserialize_with = "whole::usize")]
    pub count: usize,
    /// Full link length 2 l_i [m].
    #[cfg_attr(feature = "schema", schema(exclusive_minimum = 0.0))]
    pub length: f64,
    /// [kg]
    #[cfg_attr(feature = "schema", schema(exclusive_minimum = 0.0))]
    pub mass: f64,
    /// Semi-axes [a, b] of the elliptic section [m].
    #[cfg_attr(feature = "schema", schema(schema_with = schema::positive_pair))]
    pub semi_axes: [f64; 2],
}

/// One link of the per-link form.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct LinkSpec {
    /// Full link length 2 l_i [m].
    #[cfg_attr(feature = "schema", schema(exclusive_minimum = 0.0))]
    pub length: f64,
    /// [kg]
    #[cfg_attr(feature = "schema", schema(exclusive_minimum = 0.0))]
    pub mass: f64,
    /// Semi-axes [a, b] of the elliptic section [m].
    #[cfg_attr(feature = "schema", schema(schema_with = schema::positive_pair))]
    pub semi_axes: [f64; 2],
    /// Moment of inertia about the link centre [kg m^2]; default m l^2 / 3.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "schema", schema(exclusive_minimum = 0.0))]
    pub inertia: Option<f64>,
    /// Overrides of the computed hydrodynamic coefficients of this link.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "schema", schema(inline))]
    pub hydro: Option<HydroOverride>,
}

/// Per-link hydrodynamic coefficients that replace the computed ones; absent = computed.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct HydroOverride {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "schema", schema(minimum = 0.0))]
    pub ct: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "schema", schema(minimum = 0.0))]
    pub cn: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "schema", schema(minimum = 0.0))]
    pub mu: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "schema", schema(minimum = 0.0))]
    pub lambda1: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "schema", schema(minimum = 0.0))]
    pub lambda2: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "schema", schema(minimum = 0.0))]
    pub lambda3: Option<f64>,
}

impl<'de> Deserialize<'de> for LinksSpec {
    // Hand-written instead of `#[serde(untagged)]` so that an error inside either form
    // keeps its field path and message instead of "did not match any variant".
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct LinksVisitor;
        impl<'de> Visitor<'de> for LinksVisitor {
            type Value = LinksSpec;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("an object {count, length, mass, semi_axes} or an array of per-link objects")
            }
            fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<LinksSpec, A::Error> {
                UniformLinks::deserialize(de::value::MapAccessDeserializer::new(map)).map(LinksSpec::Uniform)
            }
            fn visit_seq<A: SeqAccess<'de>>(self, seq: A) -> Result<LinksSpec, A::Error> {
                Vec::<LinkSpec>::deserialize(de::value::SeqAccessDeserializer::new(seq)).map(LinksSpec::PerLink)
            }
        }
        deserializer.deserialize_any(LinksVisitor)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct FluidSpec {
    /// rho [kg/m^3]
    #[cfg_attr(feature = "schema", schema(exclusive_minimum = 0.0))]
    pub density: f64,
    #[cfg_attr(feature = "schema", schema(minimum = 0.0))]
    pub cf: f64,
    #[cfg_attr(feature = "schema", schema(minimum = 0.0))]
    pub cd: f64,
    #[cfg_attr(feature = "schema", schema(minimum = 0.0))]
    pub ca: f64,
    #[cfg_attr(feature = "schema", schema(minimum = 0.0))]
    pub cm: f64,
    /// Constant ocean current [V_x, V_y] in the global frame [m/s].
    #[serde(default)]
    #[cfg_attr(feature = "schema", schema(schema_with = schema::pair))]
    pub current: [f64; 2],
    /// [c_t_lin, c_n_lin] for the linear drag of eq. (9), the same for every link.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "schema", schema(schema_with = schema::optional_non_negative_pair))]
    pub linear_drag: Option<[f64; 2]>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct EffectorSpec {
    /// Link number 1..n (1 = tail).
    #[cfg_attr(feature = "schema", schema(minimum = 1, maximum = 4096))]
    #[serde(deserialize_with = "whole::usize")]
    pub link: usize,
    /// Force direction in the link frame [rad]; 0 = along the link x axis.
    pub angle: f64,
    /// Symmetric saturation [N] applied after the allocation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "schema", schema(exclusive_minimum = 0.0))]
    pub max_force: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct InitialSpec {
    /// p_CM(0) [m].
    #[cfg_attr(feature = "schema", schema(schema_with = schema::pair))]
    pub position: [f64; 2],
    /// All link angles equal to this [rad] (a straight body).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading: Option<f64>,
    /// psi_1..psi_n [rad], instead of `heading`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "schema", schema(max_items = 4096))]
    pub link_angles: Option<Vec<f64>>,
    /// CM velocity [m/s].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "schema", schema(schema_with = schema::optional_pair))]
    pub velocity: Option<[f64; 2]>,
    /// psi_dot_1..psi_dot_n [rad/s].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "schema", schema(max_items = 4096))]
    pub link_rates: Option<Vec<f64>>,
}

/// The server-side control stack; every part optional.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct ControlSpec {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub guidance: Option<GuidanceSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cm_pd: Option<CmPdSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub allocation: Option<AllocationSpec>,
    /// k_psi of eq. (33).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub joint_heading_gain: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub joint_servo: Option<ServoSpec>,
    /// Constant scalar effector forces f_1..f_r [N] (open loop).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "schema", schema(max_items = 4096))]
    pub effector_forces: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gait: Option<GaitSpec>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct GuidanceSpec {
    #[cfg_attr(feature = "schema", schema(schema_with = schema::path))]
    pub path: PathSpec,
    /// Delta of eq. (29) [m].
    #[cfg_attr(feature = "schema", schema(exclusive_minimum = 0.0))]
    pub lookahead: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields, rename_all = "snake_case")]
pub enum PathSpec {
    Line(LineSpec),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct LineSpec {
    /// A point of the line [m].
    #[cfg_attr(feature = "schema", schema(schema_with = schema::pair))]
    pub through: [f64; 2],
    /// Path direction gamma [rad].
    pub angle: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct CmPdSpec {
    #[cfg_attr(feature = "schema", schema(minimum = 0.0))]
    pub kp: f64,
    #[cfg_attr(feature = "schema", schema(minimum = 0.0))]
    pub kd: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct AllocationSpec {
    /// Diagonal of W in eq. (31); default all ones.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "schema", schema(schema_with = schema::optional_positive_vector))]
    pub weights: Option<Vec<f64>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct ServoSpec {
    #[cfg_attr(feature = "schema", schema(minimum = 0.0))]
    pub kp: f64,
    #[cfg_attr(feature = "schema", schema(minimum = 0.0))]
    pub kd: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct GaitSpec {
    /// alpha [rad]
    pub amplitude: f64,
    #[cfg_attr(feature = "schema", schema(minimum = 0.0))]
    pub frequency_hz: f64,
    /// delta [rad]
    pub phase_offset: f64,
    /// phi_0 [rad]
    #[serde(default)]
    pub offset: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct RatesSpec {
    /// The fixed simulation and control tick [Hz].
    #[serde(default = "default_step_hz", deserialize_with = "whole::u32")]
    #[cfg_attr(feature = "schema", schema(minimum = 1, maximum = 100000))]
    pub step_hz: u32,
    /// State publication rate [Hz].
    #[serde(default = "default_publish_hz")]
    #[cfg_attr(feature = "schema", schema(exclusive_minimum = 0.0))]
    pub publish_hz: f64,
}

fn default_step_hz() -> u32 {
    100
}
fn default_publish_hz() -> f64 {
    50.0
}

impl Default for RatesSpec {
    fn default() -> Self {
        Self { step_hz: default_step_hz(), publish_hz: default_publish_hz() }
    }
}

/// What is wrong with a scenario, always naming the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScenarioError {
    /// The JSON does not parse into the scenario types.
    #[error("{field}: {reason}")]
    Parse { field: String, reason: String },
    /// The JSON parses but a value is not acceptable.
    #[error("{field}: {reason}")]
    Invalid { field: String, reason: String },
}

impl ScenarioError {
    pub fn field(&self) -> &str {
        match self {
            Self::Parse { field, .. } | Self::Invalid { field, .. } => field,
        }
    }
    pub fn reason(&self) -> &str {
        match self {
            Self::Parse { reason, .. } | Self::Invalid { reason, .. } => reason,
        }
    }
    fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Invalid { field: field.into(), reason: reason.into() }
    }
}

impl Scenario {
    /// Parse and validate a scenario from JSON text.
    pub fn from_json(text: &str) -> Result<Self, ScenarioError> {
        let parse_error = |err: serde_path_to_error::Error<serde_json::Error>| {
            let path = err.path().to_string();
            let inner = err.into_inner();
            // serde_json appends " at line L column C" to a syntax error; the path locates
            // the rest.
            let field = if path == "." || path == "?" { "(document)".to_owned() } else { path };
            ScenarioError::Parse { field, reason: inner.to_string() }
        };
        let scenario: Scenario = match serde_json::from_str::<serde_json::Value>(text) {
            Ok(mut value) => {
                objects_only(&value)?;
                let mut host_fields = serde_json::Map::new();
                if let serde_json::Value::Object(fields) = &mut value {
                    for key in HOST_FIELDS {
                        if let Some(v) = fields.remove(key) {
                            host_fields.insert(key.to_owned(), v);
                        }
                    }
                }
                let mut scenario: Scenario = serde_path_to_error::deserialize(value).map_err(parse_error)?;
                scenario.host_fields = host_fields;
                scenario
            }
            // Not JSON: the text's own parser says where.
            Err(_) => {
                serde_path_to_error::deserialize(&mut serde_json::Deserializer::from_str(text)).map_err(parse_error)?
            }
        };
        scenario.validate()?;
        Ok(scenario)
    }

    /// Serialize back to pretty JSON (for metadata and `info` queries), the host's fields
    /// included.
    pub fn to_json(&self) -> String {
        let mut value = serde_json::to_value(self).unwrap_or_default();
        if let serde_json::Value::Object(fields) = &mut value {
            for (k, v) in &self.host_fields {
                fields.insert(k.clone(), v.clone());
            }
        }
        // Serialization of plain data with string keys cannot fail.
        serde_json::to_string_pretty(&value).unwrap_or_default()
    }

    /// Steps of `duration` at the scenario's step rate (rounded; at least 1).
    pub fn duration_steps(&self) -> u64 {
        let steps = (self.duration * f64::from(self.rates.step_hz)).round();
        // Validated to at most 1e12 steps; a value that was not saturates.
        if steps.is_finite() && steps >= 1.0 {
            steps.min(1e15) as u64
        } else {
            1
        }
    }

    /// Number of links n.
    pub fn link_count(&self) -> usize {
        match &self.links {
            LinksSpec::Uniform(u) => u.count,
            LinksSpec::PerLink(v) => v.len(),
        }
    }

    /// Check every value; the first problem found is returned.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        let chars = self.name.chars().count();
        if chars == 0 || chars > MAX_NAME_CHARS {
            return Err(ScenarioError::invalid("name", format!("{chars} characters: a name has 1..={MAX_NAME_CHARS}")));
        }
        if self.name.chars().any(char::is_control) {
            return Err(ScenarioError::invalid("name", "control characters are not allowed in a name"));
        }
        let n = self.validate_links()?;
        self.validate_fluid()?;
        let r = self.effectors.len();
        if r > MAX_EFFECTORS {
            return Err(ScenarioError::invalid(
                "effectors",
                format!("{r} effectors exceed the limit of {MAX_EFFECTORS}"),
            ));
        }
        for (i, e) in self.effectors.iter().enumerate() {
            let f = |name: &str| format!("effectors[{i}].{name}");
            if e.link < 1 || e.link > n {
                return Err(ScenarioError::invalid(
                    f("link"),
                    format!("link {} is out of range 1..={n} (links are numbered from the tail)", e.link),
                ));
            }
            finite(&f("angle"), e.angle)?;
            if let Some(m) = e.max_force {
                positive(&f("max_force"), m)?;
            }
        }
        self.validate_initial(n)?;
        self.validate_control(n, r)?;
        let rates = &self.rates;
        if rates.step_hz == 0 || rates.step_hz > MAX_STEP_HZ {
            return Err(ScenarioError::invalid(
                "rates.step_hz",
                format!("{} is outside 1..={MAX_STEP_HZ}", rates.step_hz),
            ));
        }
        positive("rates.publish_hz", rates.publish_hz)?;
        if rates.publish_hz > f64::from(rates.step_hz) {
            return Err(ScenarioError::invalid(
                "rates.publish_hz",
                format!("{} Hz is faster than step_hz {} Hz", rates.publish_hz, rates.step_hz),
            ));
        }
        positive("duration", self.duration)?;
        if self.duration > MAX_DURATION_S {
            return Err(ScenarioError::invalid(
                "duration",
                format!("{} s exceeds the limit of {MAX_DURATION_S} s", self.duration),
            ));
        }
        if self.duration * f64::from(rates.step_hz) > 1e12 {
            return Err(ScenarioError::invalid("duration", "more than 1e12 steps"));
        }
        Ok(())
    }

    fn validate_links(&self) -> Result<usize, ScenarioError> {
        let n = self.link_count();
        let field = match &self.links {
            LinksSpec::Uniform(_) => "links.count",
            LinksSpec::PerLink(_) => "links",
        };
        if n < 2 {
            return Err(ScenarioError::invalid(field, format!("{n} links: a USM has at least 2")));
        }
        if n > MAX_LINKS {
            return Err(ScenarioError::invalid(field, format!("{n} links exceed the limit of {MAX_LINKS}")));
        }
        match &self.links {
            LinksSpec::Uniform(u) => {
                positive("links.length", u.length)?;
                positive("links.mass", u.mass)?;
                positive("links.semi_axes[0]", u.semi_axes[0])?;
                positive("links.semi_axes[1]", u.semi_axes[1])?;
            }
            LinksSpec::PerLink(v) => {
                for (i, l) in v.iter().enumerate() {
                    let f = |name: &str| format!("links[{i}].{name}");
                    positive(&f("length"), l.length)?;
                    positive(&f("mass"), l.mass)?;
                    positive(&f("semi_axes[0]"), l.semi_axes[0])?;
                    positive(&f("semi_axes[1]"), l.semi_axes[1])?;
                    if let Some(j) = l.inertia {
                        positive(&f("inertia"), j)?;
                    }
                    if let Some(h) = &l.hydro {
                        for (name, value) in [
                            ("ct", h.ct),
                            ("cn", h.cn),
                            ("mu", h.mu),
                            ("lambda1", h.lambda1),
                            ("lambda2", h.lambda2),
                            ("lambda3", h.lambda3),
                        ] {
                            if let Some(x) = value {
                                non_negative(&f(&format!("hydro.{name}")), x)?;
                            }
                        }
                    }
                }
            }
        }
        Ok(n)
    }

    fn validate_fluid(&self) -> Result<(), ScenarioError> {
        let fl = &self.fluid;
        positive("fluid.density", fl.density)?;
        non_negative("fluid.cf", fl.cf)?;
        non_negative("fluid.cd", fl.cd)?;
        non_negative("fluid.ca", fl.ca)?;
        non_negative("fluid.cm", fl.cm)?;
        finite("fluid.current[0]", fl.current[0])?;
        finite("fluid.current[1]", fl.current[1])?;
        if let Some([t, nn]) = fl.linear_drag {
            non_negative("fluid.linear_drag[0]", t)?;
            non_negative("fluid.linear_drag[1]", nn)?;
        }
        Ok(())
    }

    fn validate_initial(&self, n: usize) -> Result<(), ScenarioError> {
        let ini = &self.initial;
        finite("initial.position[0]", ini.position[0])?;
        finite("initial.position[1]", ini.position[1])?;
        match (&ini.heading, &ini.link_angles) {
            (Some(_), Some(_)) => {
                return Err(ScenarioError::invalid(
                    "initial.link_angles",
                    "give either heading or link_angles, not both",
                ))
            }
            (None, None) => {
                return Err(ScenarioError::invalid("initial.heading", "missing: give heading or link_angles"))
            }
            (Some(h), None) => finite("initial.heading", *h)?,
            (None, Some(a)) => vector("initial.link_angles", a, n, "links")?,
        }
        if let Some(v) = ini.velocity {
            finite("initial.velocity[0]", v[0])?;
            finite("initial.velocity[1]", v[1])?;
        }
        if let Some(r) = &ini.link_rates {
            vector("initial.link_rates", r, n, "links")?;
        }
        Ok(())
    }

    fn validate_control(&self, _n: usize, r: usize) -> Result<(), ScenarioError> {
        let c = &self.control;
        if let Some(g) = &c.guidance {
            positive("control.guidance.lookahead", g.lookahead)?;
            match &g.path {
                PathSpec::Line(l) => {
                    finite("control.guidance.path.line.through[0]", l.through[0])?;
                    finite("control.guidance.path.line.through[1]", l.through[1])?;
                    finite("control.guidance.path.line.angle", l.angle)?;
                }
            }
        }
        if let Some(pd) = &c.cm_pd {
            non_negative("control.cm_pd.kp", pd.kp)?;
            non_negative("control.cm_pd.kd", pd.kd)?;
            if c.guidance.is_none() {
                return Err(ScenarioError::invalid("control.cm_pd", "needs a guidance block for its reference"));
            }
            if c.allocation.is_none() {
                return Err(ScenarioError::invalid(
                    "control.cm_pd",
                    "needs an allocation block to turn its wrench into effector forces",
                ));
            }
        }
        if let Some(a) = &c.allocation {
            if c.cm_pd.is_none() {
                return Err(ScenarioError::invalid(
                    "control.allocation",
                    "needs a cm_pd block for the wrench to allocate",
                ));
            }
            if r < 3 {
                return Err(ScenarioError::invalid(
                    "control.allocation",
                    format!("{r} effectors cannot produce the 3-DOF wrench (x, y, yaw): at least 3 are needed"),
                ));
            }
            if let Some(w) = &a.weights {
                vector("control.allocation.weights", w, r, "effectors")?;
                for (i, x) in w.iter().enumerate() {
                    positive(&format!("control.allocation.weights[{i}]"), *x)?;
                }
            }
        }
        if let Some(k) = c.joint_heading_gain {
            finite("control.joint_heading_gain", k)?;
            if k != 0.0 && c.guidance.is_none() {
                return Err(ScenarioError::invalid(
                    "control.joint_heading_gain",
                    "needs a guidance block for the heading reference",
                ));
            }
            if c.gait.is_some() && k != 0.0 {
                return Err(ScenarioError::invalid(
                    "control.joint_heading_gain",
                    "cannot be combined with gait: both set the joint references",
                ));
            }
        }
        if let Some(s) = &c.joint_servo {
            non_negative("control.joint_servo.kp", s.kp)?;
            non_negative("control.joint_servo.kd", s.kd)?;
        }
        if let Some(f) = &c.effector_forces {
            vector("control.effector_forces", f, r, "effectors")?;
            if c.allocation.is_some() {
                return Err(ScenarioError::invalid(
                    "control.effector_forces",
                    "cannot be combined with allocation: both set the effector forces",
                ));
            }
        }
        if let Some(g) = &c.gait {
            finite("control.gait.amplitude", g.amplitude)?;
            non_negative("control.gait.frequency_hz", g.frequency_hz)?;
            if g.frequency_hz > f64::from(self.rates.step_hz) / 2.0 {
                return Err(ScenarioError::invalid(
                    "control.gait.frequency_hz",
                    format!("{} Hz is above half the step rate ({} Hz)", g.frequency_hz, self.rates.step_hz),
                ));
            }
            finite("control.gait.phase_offset", g.phase_offset)?;
            finite("control.gait.offset", g.offset)?;
            if c.joint_servo.is_none() {
                return Err(ScenarioError::invalid("control.gait", "needs a joint_servo block to track the gait"));
            }
        }
        Ok(())
    }
}

/// serde reads a struct from a JSON array too (its fields in order): `"control": [null]`
/// would be a control block. The format has objects there, so an array is refused, naming
/// the field.
fn objects_only(root: &serde_json::Value) -> Result<(), ScenarioError> {
    use serde_json::Value;
    fn not_array(v: Option<&Value>, field: &str) -> Result<(), ScenarioError> {
        match v {
            Some(Value::Array(_)) => Err(ScenarioError::Parse {
                field: field.to_owned(),
                reason: "an object is expected here, not an array".to_owned(),
            }),
            _ => Ok(()),
        }
    }
    not_array(Some(root), "(document)")?;
    for key in ["fluid", "initial", "control", "rates"] {
        not_array(root.get(key), key)?;
    }
    if let Some(Value::Array(links)) = root.get("links") {
        for (i, l) in links.iter().enumerate() {
            not_array(Some(l), &format!("links[{i}]"))?;
            not_array(l.get("hydro"), &format!("links[{i}].hydro"))?;
        }
    }
    if let Some(Value::Array(effectors)) = root.get("effectors") {
        for (i, e) in effectors.iter().enumerate() {
            not_array(Some(e), &format!("effectors[{i}]"))?;
        }
    }
    if let Some(control) = root.get("control") {
        for key in ["guidance", "cm_pd", "allocation", "joint_servo", "gait"] {
            not_array(control.get(key), &format!("control.{key}"))?;
        }
        let path = control.get("guidance").and_then(|g| g.get("path"));
        not_array(path, "control.guidance.path")?;
        not_array(path.and_then(|p| p.get("line")), "control.guidance.path.line")?;
    }
    Ok(())
}

fn finite(field: &str, x: f64) -> Result<(), ScenarioError> {
    if x.is_finite() {
        Ok(())
    } else {
        Err(ScenarioError::invalid(field, format!("{x} is not a finite number")))
    }
}

fn positive(field: &str, x: f64) -> Result<(), ScenarioError> {
    finite(field, x)?;
    if x > 0.0 {
        Ok(())
    } else {
        Err(ScenarioError::invalid(field, format!("{x} must be > 0")))
    }
}

fn non_negative(field: &str, x: f64) -> Result<(), ScenarioError> {
    finite(field, x)?;
    if x >= 0.0 {
        Ok(())
    } else {
        Err(ScenarioError::invalid(field, format!("{x} must be >= 0")))
    }
}

fn vector(field: &str, v: &[f64], len: usize, what: &str) -> Result<(), ScenarioError> {
    if v.len() != len {
        return Err(ScenarioError::invalid(
            field,
            format!("has {} values, expected {len} (one per {})", v.len(), what.trim_end_matches('s')),
        ));
    }
    for (i, x) in v.iter().enumerate() {
        finite(&format!("{field}[{i}]"), *x)?;
    }
    Ok(())
}

/// Counts and indices as JSON numbers: a whole number, written `3` or `3.0` (JSON does not
/// tell them apart, nor does JSON Schema's `integer`), within the type's range.
pub mod whole {
    use serde::de::{self, Deserializer, Visitor};
    use std::fmt;

    struct Whole(u64);

    impl<'de> Visitor<'de> for Whole {
        type Value = u64;
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            write!(f, "a whole number from 0 to {}", self.0)
        }
        fn visit_u64<E: de::Error>(self, v: u64) -> Result<u64, E> {
            if v <= self.0 {
                Ok(v)
            } else {
                Err(E::invalid_value(de::Unexpected::Unsigned(v), &self))
            }
        }
        fn visit_i64<E: de::Error>(self, v: i64) -> Result<u64, E> {
            u64::try_from(v)
                .map_err(|_| E::invalid_value(de::Unexpected::Signed(v), &self))
                .and_then(|v| self.visit_u64(v))
        }
        fn visit_f64<E: de::Error>(self, v: f64) -> Result<u64, E> {
            // Below 2^53 every whole f64 is exact, and the cast cannot saturate.
            if v.fract() == 0.0 && (0.0..=9_007_199_254_740_992.0).contains(&v) {
                self.visit_u64(v as u64)
            } else {
                Err(E::invalid_value(de::Unexpected::Float(v), &self))
            }
        }
    }

    pub fn u64<'de, D: Deserializer<'de>>(d: D) -> Result<u64, D::Error> {
        d.deserialize_any(Whole(u64::MAX))
    }
    pub fn u32<'de, D: Deserializer<'de>>(d: D) -> Result<u32, D::Error> {
        let v = d.deserialize_any(Whole(u64::from(u32::MAX)))?;
        // Within u32 by the visitor's bound.
        Ok(u32::try_from(v).unwrap_or(u32::MAX))
    }
    pub fn usize<'de, D: Deserializer<'de>>(d: D) -> Result<usize, D::Error> {
        let max = u64::try_from(usize::MAX).unwrap_or(u64::MAX);
        let v = d.deserialize_any(Whole(max))?;
        Ok(usize::try_from(v).unwrap_or(usize::MAX))
    }
    /// An optional one (`null` or absent: `None`).
    pub fn option_u32<'de, D: Deserializer<'de>>(d: D) -> Result<Option<u32>, D::Error> {
        struct Opt;
        impl<'de> Visitor<'de> for Opt {
            type Value = Option<u32>;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a whole number or null")
            }
            fn visit_none<E: de::Error>(self) -> Result<Self::Value, E> {
                Ok(None)
            }
            fn visit_unit<E: de::Error>(self) -> Result<Self::Value, E> {
                Ok(None)
            }
            fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
                u32(d).map(Some)
            }
        }
        d.deserialize_option(Opt)
    }
}

/// The JSON Schema of the fields whose rules the derive cannot say (fixed pairs, item
/// bounds, the two forms of `links`). Its bounds are the ones [`Scenario::validate`] checks,
/// field by field (a test compares them); rules across fields (a vector per link, an effector
/// on an existing link, `heading` or `link_angles`) are beyond JSON Schema and left to it.
#[cfg(feature = "schema")]
mod schema {
    use utoipa::openapi::schema::{AdditionalProperties, ArrayBuilder, ObjectBuilder, OneOfBuilder, Schema, Type};
    use utoipa::openapi::RefOr;
    use utoipa::PartialSchema as _;

    fn number(min: Option<f64>, exclusive_min: Option<f64>) -> ObjectBuilder {
        ObjectBuilder::new().schema_type(Type::Number).minimum(min).exclusive_minimum(exclusive_min)
    }

    fn fixed_pair(item: ObjectBuilder) -> Schema {
        ArrayBuilder::new().items(item).min_items(Some(2)).max_items(Some(2)).into()
    }

    fn or_null(s: Schema) -> Schema {
        OneOfBuilder::new().item(s).item(ObjectBuilder::new().schema_type(Type::Null)).into()
    }

    pub fn pair() -> Schema {
        fixed_pair(number(None, None))
    }
    pub fn optional_pair() -> Schema {
        or_null(pair())
    }
    pub fn positive_pair() -> Schema {
        fixed_pair(number(None, Some(0.0)))
    }
    pub fn optional_non_negative_pair() -> Schema {
        or_null(fixed_pair(number(Some(0.0), None)))
    }
    pub fn optional_positive_vector() -> Schema {
        or_null(ArrayBuilder::new().items(number(None, Some(0.0))).max_items(Some(super::MAX_EFFECTORS)).into())
    }
    /// An externally tagged enum: exactly one key (the derive allows others beside it).
    pub fn path() -> Schema {
        ObjectBuilder::new()
            .property("line", super::LineSpec::schema())
            .required("line")
            .additional_properties(Some(AdditionalProperties::FreeForm(false)))
            .description(Some("the path to follow: `{\"line\": {through, angle}}`"))
            .into()
    }
    pub fn links() -> Schema {
        let per_link: RefOr<Schema> = super::LinkSpec::schema();
        OneOfBuilder::new()
            .item(super::UniformLinks::schema())
            .item(ArrayBuilder::new().items(per_link).min_items(Some(2)).max_items(Some(super::MAX_LINKS)))
            .description(Some(
                "`{count, length, mass, semi_axes}` for identical links, or one object per link (tail first)",
            ))
            .into()
    }
}
