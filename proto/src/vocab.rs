//! The product's vocabulary, defined once: the channels of a simulation (Zenoh keys and
//! MCAP topics), its command kinds, the names of its statuses, of the control actions and of
//! the hosting choices (run mode, clock, what happens at the end of `duration`).
//! The server, the Rust client, the REST key lists and the recordings use these; the Python
//! client's `usm_client/vocab.py` is generated from them ([`python_module`]) and a test
//! fails when the checked-in file differs, so that a new command cannot be added in one
//! place only.
//!
//! Owns names only: no I/O, no key parsing beyond a suffix (that is [`crate::keys`]).

use crate::v1::{ControlAction, EventKind, SimStatus};

/// A command channel of a simulation: `usm/v1/sims/{id}/cmd/{name}`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CommandKind {
    Effectors,
    Joints,
    Wrench,
    /// Effectors and joints at once.
    Actuation,
}

impl CommandKind {
    pub const ALL: [Self; 4] = [Self::Effectors, Self::Joints, Self::Wrench, Self::Actuation];

    /// The last segment of the command's key.
    pub fn name(self) -> &'static str {
        match self {
            Self::Effectors => "effectors",
            Self::Joints => "joints",
            Self::Wrench => "wrench",
            Self::Actuation => "actuation",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == s)
    }

    /// The channel this command is published and recorded on.
    pub fn topic(self) -> Topic {
        match self {
            Self::Effectors => Topic::Effectors,
            Self::Joints => Topic::Joints,
            Self::Wrench => Topic::Wrench,
            Self::Actuation => Topic::Actuation,
        }
    }
}

/// A channel of a simulation, below `usm/v1/sims/{id}/`: what Zenoh carries and what a
/// recording stores under the same name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Topic {
    State,
    Effectors,
    Joints,
    Wrench,
    Actuation,
    Events,
}

impl Topic {
    pub const ALL: [Self; 6] =
        [Self::State, Self::Effectors, Self::Joints, Self::Wrench, Self::Actuation, Self::Events];

    /// The protobuf message type the channel carries.
    pub fn schema(self) -> &'static str {
        match self {
            Self::State => "usm.v1.State",
            Self::Effectors => "usm.v1.EffectorCommand",
            Self::Joints => "usm.v1.JointCommand",
            Self::Wrench => "usm.v1.WrenchCommand",
            Self::Actuation => "usm.v1.ActuationCommand",
            Self::Events => "usm.v1.Event",
        }
    }

    /// The key suffix after `usm/v1/sims/{id}/`.
    pub fn suffix(self) -> &'static str {
        match self {
            Self::State => "state",
            Self::Effectors => "cmd/effectors",
            Self::Joints => "cmd/joints",
            Self::Wrench => "cmd/wrench",
            Self::Actuation => "cmd/actuation",
            Self::Events => "events",
        }
    }

    pub fn from_suffix(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.suffix() == s)
    }

    /// The command this channel carries, if it is a command channel.
    pub fn command(self) -> Option<CommandKind> {
        CommandKind::ALL.into_iter().find(|k| k.topic() == self)
    }

    /// The full key of this channel of simulation `sim_id`.
    pub fn key(self, sim_id: &str) -> String {
        format!("{}/{}", crate::keys::sim_root(sim_id), self.suffix())
    }

    /// Position in [`Topic::ALL`] (for per-channel tables).
    pub fn index(self) -> usize {
        match self {
            Self::State => 0,
            Self::Effectors => 1,
            Self::Joints => 2,
            Self::Wrench => 3,
            Self::Actuation => 4,
            Self::Events => 5,
        }
    }
}

/// Names of a closed set of choices, spelled as scenario files, REST and the CLI spell them.
macro_rules! names {
    ($(#[$doc:meta])* $ty:ident {
        $(#[$d0:meta])* $v0:ident => $n0:literal,
        $($(#[$vdoc:meta])* $v:ident => $name:literal),+ $(,)?
    }) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
        pub enum $ty {
            $(#[$d0])*
            #[default]
            $v0,
            $($(#[$vdoc])* $v),+
        }

        impl $ty {
            pub const ALL: &'static [Self] = &[Self::$v0, $(Self::$v),+];

            pub fn name(self) -> &'static str {
                match self {
                    Self::$v0 => $n0,
                    $(Self::$v => $name),+
                }
            }

            pub fn from_name(s: &str) -> Option<Self> {
                Self::ALL.iter().copied().find(|x| x.name() == s)
            }

            /// The names, comma-separated (for error messages).
            pub fn names() -> String {
                Self::ALL.iter().map(|x| x.name()).collect::<Vec<_>>().join(", ")
            }
        }
    };
}

names! {
    /// Who computes a hosted simulation's commands (scenario field `mode`; the first is the
    /// default).
    RunMode {
        /// The whole stack of `control` runs server-side.
        Server => "server",
        /// A client sends tau_CM; the server allocates and runs the joint law.
        Wrench => "wrench",
        /// A client sends effector forces and joint setpoints or torques.
        Direct => "direct",
    }
}

names! {
    /// How a hosted simulation advances (scenario field `clock`).
    ClockMode {
        /// Paced against the wall clock at `real_time_factor`.
        Realtime => "realtime",
        /// As fast as the machine allows.
        Fast => "fast",
        /// One step per command received or per step request.
        Lockstep => "lockstep",
    }
}

names! {
    /// What a hosted simulation does at the end of its scenario's `duration` (scenario field
    /// `at_duration`).
    AtDuration {
        /// Stop stepping with status `finished` (an event says so, a recording is closed); a
        /// reset runs it again. What `usmd run` does with the same file.
        Finish => "finish",
        /// Pause there (resume runs on past the duration).
        Pause => "pause",
        /// Run on until stopped.
        Continue => "continue",
    }
}

/// Queryables of a simulation, below `usm/v1/sims/{id}/`.
pub const INFO_SUFFIX: &str = "info";
pub const CONTROL_SUFFIX: &str = "control";

/// Foxglove channels of a recording (below the simulation's key root): the robot as a scene
/// and as frame transforms.
pub const SCENE_SUFFIX: &str = "foxglove/scene";
pub const TF_SUFFIX: &str = "foxglove/tf";

/// A status as REST, the CLI and the logs spell it.
pub fn status_name(s: SimStatus) -> &'static str {
    match s {
        SimStatus::Running => "running",
        SimStatus::Paused => "paused",
        SimStatus::Faulted => "faulted",
        SimStatus::Waiting => "waiting",
        SimStatus::Replay => "replay",
        SimStatus::Finished => "finished",
        SimStatus::Unspecified => "unspecified",
    }
}

/// The status a name spells (the inverse of [`status_name`]).
pub fn status_from_name(name: &str) -> Option<SimStatus> {
    STATUSES.into_iter().find(|s| status_name(*s) == name)
}

/// The status of an integer from the wire, spelled (unknown values say so).
pub fn status_name_of(value: i32) -> &'static str {
    SimStatus::try_from(value).map_or("unknown", status_name)
}

const STATUSES: [SimStatus; 7] = [
    SimStatus::Unspecified,
    SimStatus::Running,
    SimStatus::Paused,
    SimStatus::Faulted,
    SimStatus::Waiting,
    SimStatus::Replay,
    SimStatus::Finished,
];

/// A control action as the REST paths and the CLI spell it.
pub fn control_action_name(a: ControlAction) -> &'static str {
    match a {
        ControlAction::Pause => "pause",
        ControlAction::Resume => "resume",
        ControlAction::Reset => "reset",
        ControlAction::Step => "step",
        ControlAction::SetRealTimeFactor => "real_time_factor",
        ControlAction::Seek => "seek",
        ControlAction::Unspecified => "unspecified",
    }
}

const CONTROL_ACTIONS: [ControlAction; 6] = [
    ControlAction::Pause,
    ControlAction::Resume,
    ControlAction::Reset,
    ControlAction::Step,
    ControlAction::SetRealTimeFactor,
    ControlAction::Seek,
];

/// An event kind, spelled for logs and the CLI.
pub fn event_kind_name(k: EventKind) -> &'static str {
    match k {
        EventKind::Unspecified => "unspecified",
        EventKind::CommandRejected => "command_rejected",
        EventKind::Fault => "fault",
        EventKind::Paused => "paused",
        EventKind::Resumed => "resumed",
        EventKind::Reset => "reset",
        EventKind::Watchdog => "watchdog",
        EventKind::Created => "created",
        EventKind::Deleted => "deleted",
        EventKind::RateChanged => "rate_changed",
        EventKind::Recording => "recording",
        EventKind::Info => "info",
        EventKind::Finished => "finished",
    }
}

/// The Python client's `usm_client/vocab.py`: this module's names as Python constants.
pub fn python_module() -> String {
    use std::fmt::Write as _;
    let mut s = String::from(
        "\"\"\"The product's vocabulary: key roots, channels, command kinds, status and control\n\
         action names.\n\n\
         Generated from usm-proto's `vocab` module (proto/src/vocab.rs); do not edit. A test in\n\
         usm-proto fails when this file differs; regenerate it with\n\
         `USM_BLESS=1 cargo test -p usm-proto vocab`.\n\"\"\"\n\n",
    );
    let _ = writeln!(s, "ROOT = {:?}", crate::keys::ROOT);
    let _ = writeln!(s, "SIMS = {:?}", format!("{}/sims", crate::keys::ROOT));
    let _ = writeln!(s, "SERVERS = {:?}", format!("{}/servers", crate::keys::ROOT));
    let _ = writeln!(s, "ZENOH_AUTH_USER = {:?}", crate::keys::ZENOH_AUTH_USER);
    let _ = writeln!(s, "INFO = {INFO_SUFFIX:?}");
    let _ = writeln!(s, "CONTROL = {CONTROL_SUFFIX:?}");
    s.push_str("\n# Channel suffix below usm/v1/sims/{id}/ -> protobuf message type.\nTOPICS = {\n");
    for t in Topic::ALL {
        let _ = writeln!(s, "    {:?}: {:?},", t.suffix(), t.schema());
    }
    s.push_str("}\n");
    let _ = writeln!(s, "STATE = {:?}", Topic::State.suffix());
    let _ = writeln!(s, "EVENTS = {:?}", Topic::Events.suffix());
    s.push_str("\n# Command kind -> channel suffix.\nCOMMANDS = {\n");
    for k in CommandKind::ALL {
        let _ = writeln!(s, "    {:?}: {:?},", k.name(), k.topic().suffix());
    }
    s.push_str("}\n\n# SimStatus value -> name.\nSTATUS_NAMES = {\n");
    for st in STATUSES {
        let _ = writeln!(s, "    {}: {:?},", st as i32, status_name(st));
    }
    s.push_str("}\n\n# ControlAction value -> name.\nCONTROL_ACTIONS = {\n");
    for a in CONTROL_ACTIONS {
        let _ = writeln!(s, "    {}: {:?},", a as i32, control_action_name(a));
    }
    s.push_str("}\n\n# Hosting choices of a scenario (the first of each is the default).\n");
    let list =
        |names: Vec<&str>| format!("({})", names.iter().map(|n| format!("{n:?}")).collect::<Vec<_>>().join(", "));
    let _ = writeln!(s, "MODES = {}", list(RunMode::ALL.iter().map(|m| m.name()).collect()));
    let _ = writeln!(s, "CLOCKS = {}", list(ClockMode::ALL.iter().map(|m| m.name()).collect()));
    let _ = writeln!(s, "AT_DURATION = {}", list(AtDuration::ALL.iter().map(|m| m.name()).collect()));
    s
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn every_name_reads_back() {
        for k in CommandKind::ALL {
            assert_eq!(CommandKind::from_name(k.name()), Some(k));
            assert_eq!(k.topic().command(), Some(k));
            assert_eq!(Topic::from_suffix(k.topic().suffix()), Some(k.topic()));
        }
        for (i, t) in Topic::ALL.into_iter().enumerate() {
            assert_eq!(t.index(), i);
            assert_eq!(Topic::from_suffix(t.suffix()), Some(t));
        }
        for st in STATUSES {
            assert_eq!(status_from_name(status_name(st)), Some(st));
            assert_eq!(status_name_of(st as i32), status_name(st));
        }
        assert_eq!(status_name_of(99), "unknown");
        for m in RunMode::ALL {
            assert_eq!(RunMode::from_name(m.name()), Some(*m));
        }
        for c in ClockMode::ALL {
            assert_eq!(ClockMode::from_name(c.name()), Some(*c));
        }
        for a in AtDuration::ALL {
            assert_eq!(AtDuration::from_name(a.name()), Some(*a));
        }
        assert_eq!(
            (RunMode::default(), ClockMode::default(), AtDuration::default()),
            (RunMode::Server, ClockMode::Realtime, AtDuration::Finish)
        );
    }

    /// The Python client's copy of the vocabulary is this module's, byte for byte.
    #[test]
    fn vocab_python_module_is_generated_from_this_one() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../python-client/usm_client/vocab.py");
        let want = python_module();
        if std::env::var_os("USM_BLESS").is_some() {
            std::fs::write(&path, &want).unwrap();
        }
        let have = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            have == want,
            "{} is not generated from proto/src/vocab.rs; run `USM_BLESS=1 cargo test -p usm-proto vocab`",
            path.display()
        );
    }
}
