//! One hosted simulation: the core `Simulation` plus what hosting adds (run mode, clock,
//! held client commands, watchdog, status, counters, what to record).
//!
//! Owns the hosting state machine and nothing else: no Zenoh, HTTP, MCAP, threads or
//! sleeps. Its clocks are injected ([`clock::Clock`]), its recording is a
//! [`sink::RecordSink`]; the scheduler and the bus call in, and get back the messages to
//! publish.

use std::time::{Duration, Instant};

use usm_core::control::{Actuation, Controller, EffectorSource, JointSource, Source};
use usm_core::{Scenario, Simulation, State};
use usm_proto::v1::{self, EventKind, SimStatus};
use usm_proto::{check_values, decode, CommandError, Message};

use usm_proto::vocab::Topic;
pub use usm_proto::vocab::{status_name, CommandKind};

use self::clock::{log_time_ns, Clock, SystemClock};
use self::rtf::RtfMeter;
pub use self::sink::{CloseError, RecordSink};

pub mod clock;
pub mod rtf;
pub mod sink;
pub mod spec;

pub use self::spec::{AtDuration, ClockMode, HostingSpec, RunMode};

/// Steps per measurement window of a simulation's step cost.
pub const COST_WINDOW: usize = 32;

/// The largest command payload accepted [bytes]: a 4096-link robot's command is under 80 KB.
pub const MAX_COMMAND_BYTES: usize = 1 << 20;

/// A client's joint command.
#[derive(Debug, Clone, PartialEq)]
enum JointHold {
    Setpoints(Vec<f64>),
    Torques(Vec<f64>),
}

/// What a step produced for the bus.
#[derive(Debug, Default)]
pub struct StepOutput {
    /// The state to publish (when the publication rate says so).
    pub state: Option<StateOut>,
    pub events: Vec<v1::Event>,
}

/// A state to publish, encoded at most once: the recording and the publication share the
/// bytes.
#[derive(Debug)]
pub struct StateOut {
    pub msg: v1::State,
    encoded: std::cell::OnceCell<Vec<u8>>,
}

impl From<v1::State> for StateOut {
    fn from(msg: v1::State) -> Self {
        Self { msg, encoded: std::cell::OnceCell::new() }
    }
}

impl StateOut {
    /// The protobuf encoding (computed on the first call).
    pub fn encoded(&self) -> &[u8] {
        self.encoded.get_or_init(|| self.msg.encode_to_vec())
    }

    pub fn into_encoded(self) -> Vec<u8> {
        let Self { msg, encoded } = self;
        encoded.into_inner().unwrap_or_else(|| msg.encode_to_vec())
    }
}

impl StepOutput {
    pub fn is_empty(&self) -> bool {
        self.state.is_none() && self.events.is_empty()
    }
}

/// Run state of a hosted simulation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    Running,
    Paused,
    Faulted,
    /// Reached its scenario's `duration` (`at_duration: finish`); a reset runs it again.
    Finished,
}

/// The hosted simulation. Lives behind a mutex in the registry.
#[derive(Debug)]
pub struct Hosted {
    pub id: String,
    pub scenario: Scenario,
    pub mode: RunMode,
    pub clock: ClockMode,
    pub real_time_factor: f64,
    pub status: Status,
    pub fault: Option<String>,
    /// What happens at the scenario's duration, and the step that ends it.
    at_duration: AtDuration,
    end_step: u64,
    sim: Simulation,
    initial: State,
    /// The core's stack for this mode before any command ([`Controller::for_source`]): what
    /// the client's commands are put into ([`Hosted::sync_controller`]).
    baseline: Controller,
    /// Client commands, held until replaced.
    effectors: Option<Vec<f64>>,
    joints: Option<JointHold>,
    wrench: Option<[f64; 3]>,
    last_command: Option<Instant>,
    watchdog: Duration,
    watchdog_tripped: bool,
    /// Whether the trip was announced (not before the first command ever).
    watchdog_announced: bool,
    /// Setpoints latched when the watchdog tripped: the joints are held where they were.
    safe_setpoints: Vec<f64>,
    /// The actuation applied by the last step (for the state message).
    applied: Actuation,
    /// Publish every k-th step via a phase accumulator (publish_hz need not divide step_hz).
    publish_phase: f64,
    pub commands_rejected: u64,
    pub late_steps: u64,
    pub steps_taken: u64,
    /// Steps a step request asked for and the scheduler has not taken yet: it takes them
    /// one per turn between the other simulations' steps, never all at once under this lock.
    steps_pending: u64,
    /// Estimated wall time of one step [s], for the server's load budget: a probe when the
    /// simulation was admitted, then what its worker measures (see [`Hosted::note_step_cost`]).
    step_cost_s: f64,
    /// The step times of the current measurement window [s].
    cost_window: Vec<f64>,
    /// Test failpoint (`USMD_FAILPOINTS`): the step from this step number on panics, as a bug
    /// in the step would, so that the tests can show that a panic faults only its simulation.
    panic_at_step: Option<u64>,
    /// Test failpoint: the step from this step number does not return for a while (once;
    /// the scheduler makes it wait, see [`Hosted::take_hang`]).
    hang_at_step: Option<u64>,
    /// The open recording, if any.
    recording: Option<Box<dyn RecordSink>>,
    /// The clocks this simulation reads.
    clock_source: std::sync::Arc<dyn Clock>,
    /// Messages lost by this simulation's earlier recordings.
    recording_lost_before: u64,
    /// Why the last recording ended on the recorder's side (write error, limit).
    recording_error: Option<String>,
    /// Re-simulation: the watchdog trips only when told to (as recorded), never on time.
    driven: bool,
    /// The measured real-time factor.
    pub rtf: RtfMeter,
}

/// Seconds as a `Duration`, never panicking: the validated ranges keep every value here far
/// inside what a `Duration` holds; anything else saturates (NaN and negatives to zero, huge
/// values to about four months, so that `Instant + seconds(x)` cannot overflow either).
pub fn seconds(s: f64) -> Duration {
    const MAX_S: f64 = 1e7;
    if s.is_nan() || s <= 0.0 {
        Duration::ZERO
    } else {
        Duration::from_secs_f64(s.min(MAX_S))
    }
}

impl Hosted {
    /// Host a validated scenario as `spec` says, on the process's clocks.
    pub fn new(id: String, scenario: Scenario, spec: HostingSpec) -> Result<Self, usm_core::ScenarioError> {
        Self::with_clock(id, scenario, spec, std::sync::Arc::new(SystemClock))
    }

    /// Host a validated scenario as `spec` says, on the given clocks.
    pub fn with_clock(
        id: String,
        scenario: Scenario,
        spec: HostingSpec,
        clock_source: std::sync::Arc<dyn Clock>,
    ) -> Result<Self, usm_core::ScenarioError> {
        let mode = spec.mode;
        let sim = Simulation::with_source(&scenario, source_of(mode))?;
        let n = sim.model().link_count();
        let initial = sim.state().clone();
        let applied = sim.control().actuation.clone();
        let baseline = sim.controller().clone();
        Ok(Self {
            id,
            mode,
            clock: spec.clock,
            real_time_factor: spec.real_time_factor,
            watchdog: seconds(spec.watchdog_timeout_s),
            status: Status::Running,
            fault: None,
            at_duration: spec.at_duration,
            end_step: scenario.duration_steps(),
            // What the session's metadata and `info` say it was hosted as.
            scenario: spec.applied_to(&scenario),
            sim,
            initial,
            baseline,
            effectors: None,
            joints: None,
            wrench: None,
            last_command: None,
            watchdog_tripped: false,
            watchdog_announced: false,
            safe_setpoints: vec![0.0; n - 1],
            applied,
            publish_phase: 1.0,
            commands_rejected: 0,
            late_steps: 0,
            steps_taken: 0,
            steps_pending: 0,
            step_cost_s: 0.0,
            cost_window: Vec::new(),
            panic_at_step: None,
            hang_at_step: None,
            recording: None,
            recording_lost_before: 0,
            recording_error: None,
            driven: false,
            rtf: RtfMeter::new(clock_source.now()),
            clock_source,
        })
    }

    /// Host a recorded scenario for re-simulation, as its host fields say: commands and
    /// watchdog trips come from the recording (see [`Hosted::trip_watchdog`]), never from
    /// the wall clock.
    pub fn new_driven(id: String, scenario: Scenario) -> Result<Self, usm_core::ScenarioError> {
        let spec = HostingSpec::of(&scenario)?;
        let mut h = Self::new(id, scenario, spec)?;
        h.driven = true;
        Ok(h)
    }

    /// Arm the test failpoints (`USMD_FAILPOINTS`): a step panics from step `panic_at` on,
    /// and the step `hang_at` does not return for a while.
    pub fn arm_failpoints(&mut self, panic_at: Option<u64>, hang_at: Option<u64>) {
        self.panic_at_step = panic_at;
        self.hang_at_step = hang_at;
    }

    /// Set the estimate of one step's wall time [s] before any is measured (the admission's
    /// probe); the worker's measurements replace it ([`Hosted::note_step_cost`]).
    pub fn estimate_step_cost(&mut self, seconds: f64) {
        self.step_cost_s = if seconds.is_finite() && seconds >= 0.0 { seconds } else { 0.0 };
    }

    /// The estimated wall time of one step [s].
    pub fn step_cost_s(&self) -> f64 {
        self.step_cost_s
    }

    /// The wall clock as the wire's signed nanoseconds.
    fn wall_ns_i64(&self) -> i64 {
        i64::try_from(self.clock_source.wall_ns()).unwrap_or(i64::MAX)
    }

    /// The hang failpoint is due at this step (and is cleared): the caller makes the step
    /// wait, with its lock held, as a step that does not return would.
    pub fn take_hang(&mut self) -> bool {
        if self.hang_at_step == Some(self.sim.state().step) {
            self.hang_at_step = None;
            return true;
        }
        false
    }

    /// Start recording into `rec`: the current state is its first message.
    pub fn start_recording(&mut self, rec: Box<dyn RecordSink>) {
        self.recording = Some(rec);
        self.recording_error = None;
        let state = self.state_message();
        self.record(Topic::State, state.encode_to_vec());
    }

    /// Stop recording; the caller closes the file.
    pub fn take_recording(&mut self) -> Option<Box<dyn RecordSink>> {
        let rec = self.recording.take();
        if let Some(r) = &rec {
            self.recording_lost_before += r.lost();
        }
        rec
    }

    pub fn recording(&self) -> Option<&dyn RecordSink> {
        self.recording.as_deref().filter(|r| r.ended().is_none())
    }

    /// A recording the recorder ended (a write error, a full disk, its size or duration
    /// limit) stops here: the status says why and an event is published.
    fn check_recording(&mut self, out: &mut StepOutput) {
        let Some(why) = self.recording.as_ref().and_then(|r| r.ended()) else { return };
        drop(self.take_recording());
        self.recording_error = Some(why.clone());
        out.events.push(self.event(EventKind::Recording, why, "failed"));
    }

    fn record(&mut self, topic: Topic, data: Vec<u8>) {
        let log_ns = log_time_ns(self.sim.state().step, self.sim.step_hz());
        if let Some(r) = &mut self.recording {
            r.record(topic, log_ns, self.clock_source.wall_ns(), data);
        }
    }

    /// Record what an operation produced (events first: they happened before the state).
    pub fn record_out(&mut self, out: &StepOutput) {
        if self.recording.is_none() {
            return;
        }
        for ev in &out.events {
            self.record_event(ev);
        }
        if let Some(st) = &out.state {
            self.record(Topic::State, st.encoded().to_vec());
        }
    }

    pub fn record_event(&mut self, ev: &v1::Event) {
        if let Some(r) = &mut self.recording {
            let log_ns = log_time_ns(ev.step, self.sim.step_hz());
            r.record(Topic::Events, log_ns, self.clock_source.wall_ns(), ev.encode_to_vec());
        }
    }

    /// Re-simulation: trip the watchdog now, as the recording says the server did.
    pub fn trip_watchdog(&mut self) {
        self.watchdog_tripped = true;
        self.safe_setpoints = self.sim.state().joint_angles().collect();
        self.sync_controller();
    }

    /// Re-simulation: apply a recorded command (it was valid when recorded).
    pub fn apply_recorded(&mut self, kind: CommandKind, payload: &[u8]) -> Result<(), CommandError> {
        self.apply_command(kind, payload)?;
        self.watchdog_tripped = false;
        self.sync_controller();
        Ok(())
    }

    pub fn sim(&self) -> &Simulation {
        &self.sim
    }

    /// Wall-clock period of one step at the target real-time factor.
    pub fn period(&self) -> Duration {
        seconds(1.0 / (f64::from(self.sim.step_hz()) * self.real_time_factor))
    }

    /// Whether the simulation advances on its own clock (realtime or fast, running).
    pub fn runs_on_clock(&self) -> bool {
        self.status == Status::Running && self.clock != ClockMode::Lockstep
    }

    /// Whether the scheduler has work for it: its clock, or the steps of a step request.
    pub fn is_scheduled(&self) -> bool {
        self.runs_on_clock() || self.steps_pending > 0
    }

    /// The CPU this simulation takes while it runs [cores]: its step cost times the steps a
    /// second its realtime clock asks for. Fast and lockstep clocks take what is left (their
    /// steps only fill the time between the realtime deadlines), paused ones nothing.
    pub fn load_cores(&self) -> f64 {
        if self.runs_on_clock() {
            self.load_cores_at(self.real_time_factor)
        } else {
            0.0
        }
    }

    /// What it takes while running at a real-time factor (to check a change or a resume
    /// before it is made) [cores].
    pub fn load_cores_at(&self, real_time_factor: f64) -> f64 {
        if self.clock != ClockMode::Realtime {
            return 0.0;
        }
        self.step_cost_s * f64::from(self.sim.step_hz()) * real_time_factor
    }

    /// Note the wall time one step took. Every [`COST_WINDOW`] steps the estimate becomes the
    /// window's mean with each sample clipped at three times the window's fastest: a step
    /// preempted by another thread (or the VM) says nothing about what the step costs.
    pub fn note_step_cost(&mut self, seconds: f64) {
        if !seconds.is_finite() || seconds < 0.0 {
            return;
        }
        self.cost_window.push(seconds);
        if self.cost_window.len() >= COST_WINDOW {
            let fastest = self.cost_window.iter().copied().fold(f64::INFINITY, f64::min);
            let clip = 3.0 * fastest;
            let sum: f64 = self.cost_window.iter().map(|s| s.min(clip)).sum();
            self.step_cost_s = sum / self.cost_window.len() as f64;
            self.cost_window.clear();
        }
    }

    /// Steps of a step request not taken yet.
    pub fn steps_pending(&self) -> u64 {
        self.steps_pending
    }

    /// Accept a step request of `steps` steps (a paused or lockstep simulation, no request
    /// in progress); the scheduler then takes them through [`Hosted::step_pending`]. The error
    /// says why not.
    pub fn request_steps(&mut self, steps: u64) -> Result<(), String> {
        let id = &self.id;
        if self.runs_on_clock() {
            return Err(format!(
                "simulation {id} is running on its clock; pause it (or use the lockstep clock) to step it"
            ));
        }
        if self.status == Status::Faulted {
            return Err(format!("simulation {id} is faulted; reset it first"));
        }
        if self.status == Status::Finished {
            return Err(format!("simulation {id} has finished (its scenario's duration); reset it to run again"));
        }
        if self.steps_pending > 0 {
            return Err(format!(
                "simulation {id} is still taking a step request ({} steps left); wait for it, or pause to cancel it",
                self.steps_pending
            ));
        }
        self.steps_pending = steps;
        Ok(())
    }

    /// Cancel a step request in progress; returns how many of its steps were not taken.
    pub fn cancel_steps(&mut self) -> u64 {
        std::mem::take(&mut self.steps_pending)
    }

    /// One step of a step request. In lockstep every state is published; a paused
    /// simulation publishes only the state after the request's last step (and every event).
    /// A fault ends the request.
    pub fn step_pending(&mut self, now: Instant) -> StepOutput {
        if self.steps_pending == 0 {
            return StepOutput::default();
        }
        self.steps_pending -= 1;
        let mut out = self.step(now);
        if self.status == Status::Faulted {
            self.steps_pending = 0;
        }
        if self.clock != ClockMode::Lockstep {
            if self.steps_pending == 0 {
                if out.state.is_none() {
                    out.state = Some(self.state_message().into());
                }
            } else {
                out.state = None;
            }
        }
        out
    }

    /// Fault the simulation for a reason outside the model (a panic in its step, a failed
    /// publication): it stops stepping, its status and an event say why, a reset clears it.
    pub fn fault_internal(&mut self, why: &str) -> StepOutput {
        self.status = Status::Faulted;
        self.steps_pending = 0;
        let msg = format!("simulation faulted: internal error: {why}");
        self.fault = Some(msg.clone());
        let mut out = StepOutput::default();
        out.events.push(self.event(EventKind::Fault, msg, "internal"));
        out.state = Some(self.state_message().into());
        self.record_out(&out);
        out
    }

    pub fn wire_status(&self) -> SimStatus {
        match self.status {
            Status::Running if self.clock == ClockMode::Lockstep => SimStatus::Waiting,
            Status::Running => SimStatus::Running,
            Status::Paused => SimStatus::Paused,
            Status::Faulted => SimStatus::Faulted,
            Status::Finished => SimStatus::Finished,
        }
    }

    /// A command this simulation will not take (a key it has no command for): counted, and
    /// the event that says why returned for publication.
    pub fn reject_command(&mut self, why: String, key: &str) -> v1::Event {
        self.commands_rejected += 1;
        self.event(EventKind::CommandRejected, why, key)
    }

    /// One of its steps ended after its next deadline (the scheduler's measure).
    pub fn note_late_step(&mut self) {
        self.late_steps += 1;
    }

    pub fn event(&self, kind: EventKind, message: impl Into<String>, key: &str) -> v1::Event {
        v1::Event {
            sim_id: self.id.clone(),
            step: self.sim.state().step,
            time_s: self.sim.time_s(),
            kind: kind as i32,
            message: message.into(),
            key: key.to_owned(),
            wall_time_ns: self.wall_ns_i64(),
        }
    }

    /// The current state as a message (for `info`, replies and forced publications).
    pub fn state_message(&self) -> v1::State {
        // Server mode shows the command held from this state on (as the CSV does), whose
        // achieved wrench the stack already computed; other modes show the last applied one.
        let (actuation, achieved) = if self.mode == RunMode::Server {
            let c = self.sim.control();
            (&c.actuation, c.wrench_achieved)
        } else {
            (&self.applied, self.sim.achieved_wrench(&self.applied.effector_forces_n))
        };
        usm_proto::state_message(&self.id, &self.sim, actuation, achieved, self.wire_status(), self.wall_ns_i64())
    }

    /// Decode, check and hold a client command. In lockstep, the command also takes a step.
    pub fn command(&mut self, kind: CommandKind, payload: &[u8], key: &str) -> Result<StepOutput, v1::Event> {
        if payload.len() > MAX_COMMAND_BYTES {
            self.commands_rejected += 1;
            let why = format!("{} bytes exceed the limit of {MAX_COMMAND_BYTES} bytes for a command", payload.len());
            let ev = self.event(EventKind::CommandRejected, format!("rejected {}: {why}", kind.name()), key);
            self.record_event(&ev);
            return Err(ev);
        }
        match self.apply_command(kind, payload) {
            Ok(canonical) => {
                // Recorded as applied: at the state the next step starts from.
                let topic = kind.topic();
                // The command as understood (re-encoded: unknown fields are not recorded).
                self.record(topic, canonical);
                self.last_command = Some(self.clock_source.now());
                let mut out = StepOutput::default();
                if self.watchdog_tripped {
                    self.watchdog_tripped = false;
                    if std::mem::take(&mut self.watchdog_announced) {
                        out.events.push(self.event(EventKind::Watchdog, "client commands resumed", key));
                    }
                }
                self.sync_controller();
                self.record_out(&out);
                if self.clock == ClockMode::Lockstep && self.status == Status::Running {
                    // step() records its own output.
                    let step = self.step(self.clock_source.now());
                    out.state = step.state;
                    out.events.extend(step.events);
                }
                Ok(out)
            }
            Err(e) => {
                self.commands_rejected += 1;
                let ev = self.event(EventKind::CommandRejected, format!("rejected {}: {e}", kind.name()), key);
                self.record_event(&ev);
                Err(ev)
            }
        }
    }

    fn require_mode(&self, needed: RunMode, what: &str) -> Result<(), CommandError> {
        if self.mode == needed {
            return Ok(());
        }
        Err(CommandError::Invalid(format!(
            "{what} commands need {} mode; this simulation runs in {} mode",
            needed.name(),
            self.mode.name()
        )))
    }

    /// Decode, check and hold a command; returns it re-encoded (what is recorded).
    fn apply_command(&mut self, kind: CommandKind, payload: &[u8]) -> Result<Vec<u8>, CommandError> {
        let model = self.sim.model();
        let (r, nj) = (model.effector_count(), model.joint_count());
        Ok(match kind {
            CommandKind::Effectors => {
                let c: v1::EffectorCommand = decode("EffectorCommand", payload)?;
                self.require_mode(RunMode::Direct, "effector")?;
                check_values("forces", &c.forces, r)?;
                let canonical = c.encode_to_vec();
                self.effectors = Some(c.forces);
                canonical
            }
            CommandKind::Joints => {
                let c: v1::JointCommand = decode("JointCommand", payload)?;
                self.require_mode(RunMode::Direct, "joint")?;
                check_values("values", &c.values, nj)?;
                let canonical = c.encode_to_vec();
                self.joints = Some(self.joint_hold(c.kind, c.values)?);
                canonical
            }
            CommandKind::Actuation => {
                let c: v1::ActuationCommand = decode("ActuationCommand", payload)?;
                self.require_mode(RunMode::Direct, "actuation")?;
                check_values("forces", &c.forces, r)?;
                check_values("joint_values", &c.joint_values, nj)?;
                let canonical = c.encode_to_vec();
                let hold = self.joint_hold(c.joint_kind, c.joint_values)?;
                self.effectors = Some(c.forces);
                self.joints = Some(hold);
                canonical
            }
            CommandKind::Wrench => {
                let c: v1::WrenchCommand = decode("WrenchCommand", payload)?;
                self.require_mode(RunMode::Wrench, "wrench")?;
                let w: [f64; 3] =
                    c.wrench.ok_or_else(|| CommandError::Invalid("the wrench field is missing".into()))?.into();
                check_values("wrench", &w, 3)?;
                self.wrench = Some(w);
                c.encode_to_vec()
            }
        })
    }

    fn joint_hold(&self, kind: i32, values: Vec<f64>) -> Result<JointHold, CommandError> {
        match v1::JointCommandKind::try_from(kind) {
            Ok(v1::JointCommandKind::Setpoints) => {
                if self.sim.controller().servo.is_none() {
                    return Err(CommandError::Invalid(
                        "joint setpoints need a joint_servo block in the scenario; send torques instead".into(),
                    ));
                }
                Ok(JointHold::Setpoints(values))
            }
            Ok(v1::JointCommandKind::Torques) => Ok(JointHold::Torques(values)),
            _ => Err(CommandError::Invalid(format!("kind {kind} is neither SETPOINTS nor TORQUES"))),
        }
    }

    /// The watchdog of `wrench` and `direct` modes, at the start of a step at `now`: a
    /// client silent for longer than the timeout gets zero forces and its joints held where
    /// they are, until its next command. Returns the event of a trip to announce.
    fn check_watchdog(&mut self, now: Instant) -> Option<v1::Event> {
        let silent = !self.driven && self.last_command.is_none_or(|t| now.duration_since(t) > self.watchdog);
        // Lockstep runs on commands: a quiet client is not a fault there.
        if self.clock == ClockMode::Lockstep || !silent || self.watchdog_tripped {
            return None;
        }
        self.watchdog_tripped = true;
        self.safe_setpoints = self.sim.state().joint_angles().collect();
        self.sync_controller();
        // Key "trip": re-simulation replays the trip at this step (announced or not).
        let trip = self.event(
            EventKind::Watchdog,
            format!(
                "no client command for {:.3} s: holding zero forces and the current joint angles",
                self.watchdog.as_secs_f64()
            ),
            "trip",
        );
        if self.last_command.is_some() {
            self.watchdog_announced = true;
            Some(trip)
        } else {
            self.record_event(&trip);
            None
        }
    }

    /// Put what the client holds (or, after a watchdog trip, the safe hold) into the core's
    /// stack, so that the next step applies it: one control path for every mode, one
    /// allocation per evaluation.
    fn sync_controller(&mut self) {
        let nj = self.sim.model().joint_count();
        let r = self.sim.model().effector_count();
        let tripped = self.watchdog_tripped && self.clock != ClockMode::Lockstep;
        let (effectors, joints) = match self.mode {
            RunMode::Server => return,
            _ if tripped => (EffectorSource::Zero, JointSource::Setpoints(self.safe_setpoints.clone())),
            RunMode::Wrench => {
                let effectors = match &self.baseline.effectors {
                    EffectorSource::Wrench { weights, .. } => {
                        EffectorSource::Wrench { wrench: self.wrench.unwrap_or([0.0; 3]), weights: weights.clone() }
                    }
                    other => other.clone(),
                };
                (effectors, self.baseline.joints.clone())
            }
            RunMode::Direct => (
                EffectorSource::Constant(self.effectors.clone().unwrap_or_else(|| vec![0.0; r])),
                match &self.joints {
                    Some(JointHold::Torques(u)) => JointSource::Torques(u.clone()),
                    Some(JointHold::Setpoints(q)) => JointSource::Setpoints(q.clone()),
                    None => JointSource::Setpoints(vec![0.0; nj]),
                },
            ),
        };
        self.sim.update_controller(|c| {
            c.effectors = effectors;
            c.joints = joints;
        });
    }

    /// Take one step with the mode's commands. Publishes (returns) the new state when due.
    pub fn step(&mut self, now: Instant) -> StepOutput {
        let mut out = StepOutput::default();
        if matches!(self.status, Status::Faulted | Status::Finished) {
            return out;
        }
        if self.panic_at_step.is_some_and(|k| self.sim.state().step >= k) {
            panic!("failpoint step-panic at step {}", self.sim.state().step);
        }
        if self.mode != RunMode::Server {
            out.events.extend(self.check_watchdog(now));
            // The state shows what this step applies (a client's command over the step).
            self.applied.clone_from(&self.sim.control().actuation);
        }
        let result = self.sim.step();
        if let Err(e) = result {
            self.status = Status::Faulted;
            let msg = format!("simulation faulted: {e}");
            self.fault = Some(msg.clone());
            out.events.push(self.event(EventKind::Fault, msg, ""));
            out.state = Some(self.state_message().into());
            self.record_out(&out);
            self.check_recording(&mut out);
            return out;
        }
        self.steps_taken += 1;
        self.rtf.step_done(now, self.sim.time_s());
        let hz = f64::from(self.sim.step_hz());
        self.publish_phase += self.scenario.rates.publish_hz / hz;
        // In lockstep the client sets the pace: every step is published.
        if self.clock == ClockMode::Lockstep || self.publish_phase >= 1.0 - 1e-9 {
            self.publish_phase = (self.publish_phase - 1.0).max(0.0);
            out.state = Some(self.state_message().into());
        }
        let ends = self.at_duration != AtDuration::Continue && self.sim.state().step == self.end_step;
        if ends {
            self.end_of_duration(&mut out);
        }
        self.record_out(&out);
        self.check_recording(&mut out);
        if ends && self.status == Status::Finished {
            // Its last message is in the recording: dropping the handle finishes the file
            // (the recorder does it after what was queued; nothing waits here).
            drop(self.take_recording());
        }
        out
    }

    /// The scenario's duration is reached: finish (or pause) here, as `usmd run` ends there.
    fn end_of_duration(&mut self, out: &mut StepOutput) {
        self.steps_pending = 0;
        let at = format!("its duration of {} s (step {})", self.scenario.duration, self.end_step);
        match self.at_duration {
            AtDuration::Continue => return,
            AtDuration::Pause => {
                self.status = Status::Paused;
                out.events.push(self.event(EventKind::Paused, format!("paused at {at}"), "duration"));
            }
            AtDuration::Finish => {
                self.status = Status::Finished;
                out.events.push(self.event(EventKind::Finished, format!("finished at {at}"), "duration"));
                if let Some(name) = self.recording().map(|r| r.name()) {
                    out.events.push(self.event(EventKind::Recording, format!("recording to {name} closed"), "stop"));
                }
            }
        }
        // Subscribers see the last state, whatever the publication rate.
        out.state = Some(self.state_message().into());
    }

    /// Start the measurement window at `start` (see [`RtfMeter::start_at`]).
    pub fn start_rtf_window_at(&mut self, start: Instant) {
        self.rtf.start_at(start, self.sim.time_s());
    }

    /// Restart the measurement window (after a pause or a rate change).
    pub fn restart_rtf_window(&mut self) {
        self.rtf.restart();
    }

    pub fn pause(&mut self) -> Option<v1::Event> {
        (self.status == Status::Running).then(|| {
            self.status = Status::Paused;
            self.event(EventKind::Paused, "paused", "")
        })
    }

    pub fn resume(&mut self, now: Instant) -> Option<v1::Event> {
        (self.status == Status::Paused).then(|| {
            self.status = Status::Running;
            self.restart_rtf_window();
            // A client that was quiet while paused is not at fault.
            if self.last_command.is_some() {
                self.last_command = Some(now);
            }
            self.event(EventKind::Resumed, "resumed", "")
        })
    }

    /// Back to the initial state; commands cleared; a faulted simulation runs again.
    pub fn reset(&mut self) -> v1::Event {
        self.sim.set_state(self.initial.clone());
        self.effectors = None;
        self.joints = None;
        self.wrench = None;
        self.last_command = None;
        self.watchdog_tripped = false;
        self.watchdog_announced = false;
        self.sync_controller();
        self.applied = self.sim.control().actuation.clone();
        if matches!(self.status, Status::Faulted | Status::Finished) {
            self.status = Status::Running;
            self.fault = None;
        }
        self.publish_phase = 1.0;
        self.restart_rtf_window();
        self.event(EventKind::Reset, "reset to the initial state", "")
    }

    pub fn set_real_time_factor(&mut self, rtf: f64) -> Result<v1::Event, usm_core::ScenarioError> {
        spec::check_real_time_factor("real_time_factor", rtf)?;
        self.real_time_factor = rtf;
        self.restart_rtf_window();
        Ok(self.event(EventKind::RateChanged, format!("real-time factor set to {rtf}"), ""))
    }

    /// Everything a client may ask for: status, counters, the scenario and the current state.
    pub fn info(&self, server_id: &str) -> v1::SimInfo {
        v1::SimInfo {
            scenario_json: self.scenario.to_json(),
            state: Some(self.state_message()),
            ..self.summary(server_id)
        }
    }

    /// The status and counters only (what the REST views show): cheap enough to take for
    /// every simulation of a list under each one's lock.
    pub fn summary(&self, server_id: &str) -> v1::SimInfo {
        let model = self.sim.model();
        v1::SimInfo {
            sim_id: self.id.clone(),
            server_id: server_id.to_owned(),
            name: self.scenario.name.clone(),
            status: self.wire_status() as i32,
            mode: self.mode.name().into(),
            clock: self.clock.name().into(),
            real_time_factor: self.real_time_factor,
            links: u32::try_from(model.link_count()).unwrap_or(u32::MAX),
            effectors: u32::try_from(model.effector_count()).unwrap_or(u32::MAX),
            step: self.sim.state().step,
            time_s: self.sim.time_s(),
            measured_real_time_factor: self.rtf.since_start(),
            recent_real_time_factor: self.rtf.recent(),
            late_steps: self.late_steps,
            commands_rejected: self.commands_rejected,
            step_hz: self.sim.step_hz(),
            publish_hz: self.scenario.rates.publish_hz,
            scenario_json: String::new(),
            fault: self.fault.clone().unwrap_or_default(),
            recording: self.recording().map(|r| r.name()).unwrap_or_default(),
            recording_lost: self.recording_lost_before + self.recording.as_ref().map_or(0, |r| r.lost()),
            replay_id: String::new(),
            replay_of: String::new(),
            state: None,
            steps_pending: self.steps_pending,
            recording_error: self
                .recording
                .as_ref()
                .and_then(|r| r.ended())
                .or_else(|| self.recording_error.clone())
                .unwrap_or_default(),
            replay_start_s: 0.0,
            replay_end_s: 0.0,
        }
    }
}

/// Where the commands of a simulation in `mode` come from.
fn source_of(mode: RunMode) -> Source {
    match mode {
        RunMode::Server => Source::Scenario,
        RunMode::Wrench => Source::Wrench,
        RunMode::Direct => Source::Direct,
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use std::sync::Arc;

    use rand::{Rng, SeedableRng};
    use usm_core::control::JointDrive;

    use super::*;

    fn hosted(mode: &str, clock: &str) -> Hosted {
        let text = include_str!("../../../scenarios/paper-case-1.json");
        let mut v: serde_json::Value = serde_json::from_str(text).unwrap();
        v["mode"] = serde_json::json!(mode);
        v["clock"] = serde_json::json!(clock);
        let scenario = Scenario::from_json(&v.to_string()).unwrap();
        let spec = HostingSpec::of(&scenario).unwrap();
        Hosted::new("t-1".into(), scenario, spec).unwrap()
    }

    /// Fuzz (seeded, bounded): random bytes and valid messages with extreme values on every
    /// command key, in every mode: rejected with a reason or held; the next steps never panic.
    #[test]
    fn random_and_extreme_commands_never_panic() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(16);
        let extremes = [0.0, -0.0, 1e-300, -1e-300, 1e308, -1e308, f64::NAN, f64::INFINITY, 1.0];
        let kinds = [CommandKind::Effectors, CommandKind::Joints, CommandKind::Wrench, CommandKind::Actuation];
        for (mode, clock) in
            [("direct", "lockstep"), ("wrench", "lockstep"), ("direct", "fast"), ("server", "lockstep")]
        {
            let mut h = hosted(mode, clock);
            for round in 0..400 {
                let kind = kinds[round % kinds.len()];
                let len = rng.random_range(0..20);
                let picks: Vec<usize> = (0..3 * len).map(|_| rng.random_range(0..extremes.len())).collect();
                let mut next = picks.chunks(len.max(1)).map(|c| c.iter().map(|&i| extremes[i]).collect::<Vec<f64>>());
                let mut values = || next.next().unwrap_or_default();
                let payload = match round % 5 {
                    0 => (0..rng.random_range(0..64)).map(|_| rng.random::<u8>()).collect(),
                    1 => v1::EffectorCommand { forces: values() }.encode_to_vec(),
                    2 => v1::JointCommand { kind: rng.random_range(-1..4), values: values() }.encode_to_vec(),
                    3 => {
                        v1::ActuationCommand { forces: values(), joint_kind: 1, joint_values: values() }.encode_to_vec()
                    }
                    _ => {
                        let w = values();
                        let at = |i: usize| w.get(i).copied().unwrap_or(0.0);
                        v1::WrenchCommand { wrench: Some(v1::Wrench { fx: at(0), fy: at(1), mz: at(2) }) }
                            .encode_to_vec()
                    }
                };
                let _ = h.command(kind, &payload, "k");
                let _ = h.step(Instant::now());
                if h.status == Status::Faulted {
                    h.reset();
                }
            }
            // Still a working simulation.
            h.reset();
            let before = h.sim().state().step;
            h.step(Instant::now());
            assert_eq!(h.sim().state().step, before + 1, "{mode}/{clock}");
        }
    }

    #[test]
    fn a_step_request_is_taken_step_by_step_and_cancelled() {
        let mut h = hosted("server", "realtime");
        assert!(h.request_steps(5).unwrap_err().contains("running on its clock"));
        h.pause();
        h.request_steps(5).unwrap();
        assert!(h.is_scheduled() && !h.runs_on_clock());
        assert!(h.request_steps(1).unwrap_err().contains("5 steps left"));
        let mut states = 0;
        for _ in 0..3 {
            states += usize::from(h.step_pending(Instant::now()).state.is_some());
        }
        assert_eq!((h.steps_pending(), states), (2, 0), "a paused simulation publishes only the last state");
        assert_eq!(h.cancel_steps(), 2);
        assert!(!h.is_scheduled());
        h.request_steps(2).unwrap();
        h.step_pending(Instant::now());
        assert!(h.step_pending(Instant::now()).state.is_some());
        assert_eq!(h.sim().state().step, 5);
    }

    #[test]
    fn the_step_cost_ignores_preempted_steps() {
        let mut h = hosted("server", "realtime");
        h.estimate_step_cost(1.0); // the probe's guess
        for k in 0..COST_WINDOW {
            // 10 us steps, one of them preempted for 5 ms.
            h.note_step_cost(if k == 7 { 5e-3 } else { 10e-6 });
        }
        assert!((h.step_cost_s - 10.625e-6).abs() < 1e-9, "{}", h.step_cost_s);
        assert!((h.load_cores() - 10.625e-4).abs() < 1e-9);
        h.pause();
        assert_eq!(h.load_cores(), 0.0);
        h.note_step_cost(f64::NAN);
    }

    fn hosted_on(mode: &str, clock: &str, extra: serde_json::Value) -> (Hosted, clock::ManualClock) {
        let text = include_str!("../../../scenarios/paper-case-1.json");
        let mut v: serde_json::Value = serde_json::from_str(text).unwrap();
        v["mode"] = serde_json::json!(mode);
        v["clock"] = serde_json::json!(clock);
        for (k, x) in extra.as_object().unwrap() {
            v[k] = x.clone();
        }
        let c = clock::ManualClock::new();
        let scenario = Scenario::from_json(&v.to_string()).unwrap();
        let spec = HostingSpec::of(&scenario).unwrap();
        let h = Hosted::with_clock("t-1".into(), scenario, spec, Arc::new(c.clone())).unwrap();
        (h, c)
    }

    fn kinds(out: &StepOutput) -> Vec<(EventKind, String)> {
        out.events.iter().map(|e| (EventKind::try_from(e.kind).unwrap(), e.key.clone())).collect()
    }

    /// The watchdog on the injected clock: quiet before the first command (recorded, not
    /// announced), a trip after the timeout of silence that holds zero forces, and commands
    /// that end it.
    #[test]
    fn the_watchdog_trips_on_silence_and_commands_end_it() {
        let (mut h, c) = hosted_on("direct", "realtime", serde_json::json!({"watchdog_timeout": 0.2}));
        let forces = v1::EffectorCommand { forces: vec![2.0, 0.0, 0.0] }.encode_to_vec();
        // Before any command: a silent trip, nothing announced.
        c.advance(Duration::from_millis(300));
        assert!(kinds(&h.step(c.now())).is_empty());
        h.command(CommandKind::Effectors, &forces, "k").unwrap();
        let out = h.command(CommandKind::Effectors, &forces, "k").unwrap();
        assert!(kinds(&out).is_empty(), "a second command ends nothing");
        for _ in 0..10 {
            c.advance(Duration::from_millis(10));
            h.step(c.now());
        }
        assert_eq!(h.applied.effector_forces_n, vec![2.0, 0.0, 0.0], "the held command is applied");
        // 0.2 s of silence: the trip, announced, and zero forces from that step on.
        c.advance(Duration::from_millis(200));
        let out = h.step(c.now());
        assert_eq!(kinds(&out), vec![(EventKind::Watchdog, "trip".to_owned())]);
        assert_eq!(h.applied.effector_forces_n, vec![0.0; 3]);
        let held: Vec<f64> = h.sim().state().joint_angles().collect();
        assert!(matches!(&h.sim().control().actuation.joints, JointDrive::Servo { q_ref, .. } if *q_ref == held));
        assert!(kinds(&h.step(c.now())).is_empty(), "announced once");
        // A command ends it.
        let out = h.command(CommandKind::Effectors, &forces, "k").unwrap();
        assert_eq!(kinds(&out), vec![(EventKind::Watchdog, "k".to_owned())]);
        h.step(c.now());
        assert_eq!(h.applied.effector_forces_n, vec![2.0, 0.0, 0.0]);
    }

    /// Lockstep runs on commands: silence is never a fault there.
    #[test]
    fn a_lockstep_client_may_be_silent() {
        let (mut h, c) = hosted_on("direct", "lockstep", serde_json::json!({"watchdog_timeout": 0.01}));
        let forces = v1::EffectorCommand { forces: vec![1.0, 0.0, 0.0] }.encode_to_vec();
        let out = h.command(CommandKind::Effectors, &forces, "k").unwrap();
        assert!(out.state.is_some(), "a lockstep command takes a step");
        c.advance(Duration::from_secs(100));
        let out = h.command(CommandKind::Effectors, &forces, "k").unwrap();
        assert!(kinds(&out).is_empty());
        assert_eq!(h.applied.effector_forces_n, vec![1.0, 0.0, 0.0]);
        assert_eq!(h.sim().state().step, 2);
    }

    /// Wrench mode's one control path against the core's allocation called by hand: the
    /// forces a step applies are (32) of the client's wrench with the scenario's weights at
    /// the state the step starts from.
    #[test]
    fn a_client_wrench_is_allocated_once_by_the_cores_stack() {
        let (mut h, c) = hosted_on("wrench", "lockstep", serde_json::json!({}));
        let tau = [3.0, -1.0, 0.5];
        let before = h.sim().state().clone();
        let cmd = v1::WrenchCommand { wrench: Some(tau.into()) }.encode_to_vec();
        c.advance(Duration::from_millis(10));
        h.command(CommandKind::Wrench, &cmd, "k").unwrap();
        let model = h.sim().model().clone();
        let mut frames = usm_core::kinematics::LinkFrames::with_links(model.link_count());
        frames.update(&model, &before.psi, before.p_cm, &before.psi_dot, before.p_cm_dot);
        let r = model.effector_count();
        let mut t = vec![0.0; 3 * r];
        usm_core::allocation::allocation_matrix(&model, &before.psi, &frames, before.p_cm, &mut t);
        let weights = h.scenario.control.allocation.as_ref().and_then(|a| a.weights.clone()).unwrap_or(vec![1.0; r]);
        let by_hand = usm_core::allocation::allocate(&model, &t, &weights, tau);
        assert_eq!(h.applied.effector_forces_n, by_hand.forces_n);
        assert_eq!(h.sim().control().wrench_requested, tau, "the state shows the client's wrench");
    }

    /// Pause, resume, reset and the rate on the injected clock.
    #[test]
    fn pause_resume_reset_and_rate() {
        let (mut h, c) = hosted_on("server", "realtime", serde_json::json!({}));
        for _ in 0..5 {
            c.advance(Duration::from_millis(10));
            h.step(c.now());
        }
        assert!(h.pause().is_some() && h.pause().is_none());
        assert!(!h.runs_on_clock());
        assert!(h.resume(c.now()).is_some() && h.resume(c.now()).is_none());
        assert!(h.set_real_time_factor(1e-300).is_err());
        h.set_real_time_factor(2.0).unwrap();
        assert_eq!(h.period(), Duration::from_millis(5));
        h.reset();
        assert_eq!(h.sim().state().step, 0);
        assert_eq!(h.status, Status::Running);
    }

    #[test]
    fn seconds_never_panics() {
        for s in [f64::NAN, -1.0, 0.0, 1e-300, 1e308, f64::INFINITY] {
            let d = seconds(s);
            let _ = Instant::now() + d;
        }
        assert_eq!(seconds(0.25), Duration::from_millis(250));
    }
}
