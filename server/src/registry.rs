//! The simulations this server hosts, and the operations on them shared by the REST API
//! and the Zenoh control queryable.
//!
//! Ownership: the registry owns one `Arc<Entry>` per simulation; the scheduler's worker
//! holds another while the simulation is scheduled. Deleting removes it from the map and
//! marks it deleted; the worker drops its reference at the next tick, and the liveliness
//! token and publishers go with the last reference.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use parking_lot::{Mutex, RwLock};
use usm_core::Scenario;
use usm_proto::v1::{self, EventKind};
use usm_proto::Message;
use zenoh::Wait;

use crate::config::Limits;
use crate::hosted::{Hosted, StepOutput};
use crate::keys;
use crate::record::{utc_stamp, wall_ns, Recorder, Recording, SessionFile, SessionInfo};
use crate::scheduler::Scheduler;

/// Told how a step request ended: the simulation's info after its last step, or why it
/// was cancelled. Called once, by whoever publishes the request's last state, after it.
pub type StepDone = Box<dyn FnOnce(Result<v1::SimInfo, String>) + Send>;

/// One hosted simulation with its bus handles.
#[derive(Debug)]
pub struct Entry {
    pub id: String,
    server_id: Arc<str>,
    pub hosted: Mutex<Hosted>,
    state_pub: zenoh::pubsub::Publisher<'static>,
    events_pub: zenoh::pubsub::Publisher<'static>,
    _token: zenoh::liveliness::LivelinessToken,
    /// The worker this simulation is assigned to.
    pub worker: usize,
    /// Whether the worker currently holds it in its queue; read and written under
    /// `hosted`'s lock so that resume and the worker agree.
    pub queued: AtomicBool,
    /// Bumped to queue the simulation again while it is queued (its worker then drops the
    /// older place): after a rate change, the next deadline is one new period away.
    pub generation: AtomicU64,
    pub deleted: AtomicBool,
    /// What was produced and not yet published, in the order it was produced: the scheduler
    /// publishes a burst's states after the burst, and anyone else publishing for this
    /// simulation sends these first, so that a subscriber never sees a state older than
    /// the one before it.
    outbox: Mutex<Outbox>,
    /// Held by whoever is publishing the outbox, across the puts (not `outbox` itself: a
    /// worker queueing a step must never wait for Zenoh).
    publishing: Mutex<()>,
    /// Who waits for the step request in progress (REST handlers, Zenoh queries); only
    /// changed under `hosted`'s lock.
    step_waiters: Mutex<Waiters>,
    /// The last summary taken, answered while `hosted` is held by a step that does not return.
    snapshot: Mutex<Option<v1::SimInfo>>,
}

/// How long a request or a Zenoh query waits for a simulation's lock before it answers
/// without it: a step holds it for microseconds; one that does not return (stuck) must not
/// hold every request that names the simulation, or every listing.
pub const LOCK_WAIT: Duration = Duration::from_millis(250);
/// The same for a view (a summary, a listing, a metrics row), often on the HTTP runtime's
/// threads: a step is over long before it; past it the last summary taken is answered.
pub const VIEW_LOCK_WAIT: Duration = Duration::from_millis(20);
/// The same for a command, on Zenoh's receiving thread (shared by every simulation's
/// commands): a command that finds its simulation stuck for longer is dropped.
pub const COMMAND_LOCK_WAIT: Duration = Duration::from_millis(5);

impl Entry {
    /// The simulation's lock, within `wait`; else the request is refused (503: try again).
    pub fn lock_for(&self, wait: Duration) -> Result<parking_lot::MutexGuard<'_, Hosted>, RegistryError> {
        self.hosted.try_lock_for(wait).ok_or_else(|| {
            RegistryError::Busy(format!(
                "simulation {} is inside a step that has not returned (its worker was taken over); try again later",
                self.id
            ))
        })
    }

    /// Its summary: fresh, or the last one taken while a step that does not return holds it.
    pub fn summary_view(&self) -> v1::SimInfo {
        if let Some(h) = self.hosted.try_lock_for(VIEW_LOCK_WAIT) {
            let s = h.summary(&self.server_id);
            drop(h);
            *self.snapshot.lock() = Some(s.clone());
            return s;
        }
        self.snapshot.lock().clone().unwrap_or_else(|| v1::SimInfo { sim_id: self.id.clone(), ..Default::default() })
    }
}

/// The waiters of a step request (a newtype for `Debug`).
#[derive(Default)]
struct Waiters(Vec<StepDone>);

impl std::fmt::Debug for Waiters {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} waiter(s)", self.0.len())
    }
}

/// Most outputs an outbox keeps: past it the oldest state without events is dropped (the
/// publisher fell behind; states, like Zenoh's droppable samples, may be lost, events not).
const MAX_OUTBOX: usize = 256;

/// The outputs of one simulation not yet published: first in, first out, bounded by
/// [`MAX_OUTBOX`] for states (an output that carries events is never dropped); and the
/// step requests that ended, answered after the outputs queued before them.
#[derive(Default)]
struct Outbox {
    outputs: Vec<StepOutput>,
    answers: Vec<Answer>,
}

/// A step request's waiter with what it is to be told.
type Answer = (StepDone, Result<v1::SimInfo, String>);

impl std::fmt::Debug for Outbox {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Outbox").field("outputs", &self.outputs.len()).field("answers", &self.answers.len()).finish()
    }
}

impl Outbox {
    fn push(&mut self, out: StepOutput) {
        if out.is_empty() {
            return;
        }
        if self.outputs.len() >= MAX_OUTBOX {
            if let Some(i) = self.outputs.iter().position(|o| o.events.is_empty()) {
                self.outputs.remove(i);
            }
        }
        self.outputs.push(out);
    }

    fn take(&mut self) -> (Vec<StepOutput>, Vec<Answer>) {
        (std::mem::take(&mut self.outputs), std::mem::take(&mut self.answers))
    }
}

impl Entry {
    /// Queue what a step or a command produced; call it with `hosted` locked, so that the
    /// queue is in the order the outputs were made.
    pub fn enqueue(&self, out: StepOutput) {
        self.outbox.lock().push(out);
    }

    /// Answer the waiters of the step request in progress (after the outputs queued so far);
    /// call it with `hosted` locked.
    /// Returns whether anyone was waiting (an answer is then queued).
    pub fn answer_steps(&self, result: &Result<v1::SimInfo, String>) -> bool {
        let waiters = std::mem::take(&mut self.step_waiters.lock().0);
        if waiters.is_empty() {
            return false;
        }
        let mut outbox = self.outbox.lock();
        for w in waiters {
            outbox.answers.push((w, result.clone()));
        }
        true
    }

    /// What the step request in progress ended with, for [`Entry::answer_steps`]: the info.
    pub fn info_of(&self, h: &Hosted) -> v1::SimInfo {
        h.info(&self.server_id)
    }

    /// Publish everything queued, in order.
    pub fn flush(&self) {
        // Two flushes never interleave their messages.
        let _publishing = self.publishing.lock();
        let (outbox, answers) = self.outbox.lock().take();
        for out in outbox {
            if let Some(s) = out.state {
                if let Err(e) = self.state_pub.put(s.into_encoded()).wait() {
                    tracing::warn!(sim = %self.id, "publishing state: {e}");
                }
            }
            for ev in out.events {
                self.put_event(&ev);
            }
        }
        for (done, result) in answers {
            done(result);
        }
    }

    /// Publish what a step or a command produced, after anything still queued.
    pub fn publish(&self, out: StepOutput) {
        self.enqueue(out);
        self.flush();
    }

    pub fn publish_event(&self, ev: v1::Event) {
        self.publish(StepOutput { state: None, events: vec![ev] });
    }

    fn put_event(&self, ev: &v1::Event) {
        if let Err(e) = self.events_pub.put(ev.encode_to_vec()).wait() {
            tracing::warn!(sim = %self.id, "publishing event: {e}");
        }
    }
}

/// Why an operation failed; the REST layer maps these to problem details.
#[derive(Debug, thiserror::Error)]
pub enum RegistryError {
    #[error("{0}")]
    Scenario(#[from] usm_core::ScenarioError),
    #[error("no simulation {0:?} on this server")]
    NotFound(String),
    #[error("limit reached: {what} (limit {limit})")]
    Limit { what: &'static str, field: &'static str, limit: String },
    #[error("{0}")]
    Conflict(String),
    #[error("{0}")]
    Forbidden(String),
    /// The simulation alone needs more CPU than a scheduler worker has (422, naming the
    /// field to lower).
    #[error("{1}")]
    TooHeavy(&'static str, String),
    /// The simulation's lock is held by a step that does not return (503: try again).
    #[error("{0}")]
    Busy(String),
    /// The server has no CPU left for this (429): its realtime simulations would get late.
    #[error("the server is full: {0}")]
    Full(String),
    #[error("zenoh: {0}")]
    Bus(String),
    #[error("recording: {0}")]
    Recording(String),
}

/// A control operation (steps are [`Registry::step`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Control {
    Pause,
    Resume,
    Reset,
    SetRealTimeFactor(f64),
}

/// Most steps one step request may take.
pub const MAX_STEPS_PER_REQUEST: u32 = 1_000_000;

#[derive(Debug)]
pub struct Registry {
    pub server_id: String,
    pub limits: Limits,
    pub session: zenoh::Session,
    sims: RwLock<BTreeMap<String, Arc<Entry>>>,
    next_id: AtomicU64,
    pub scheduler: Scheduler,
    /// Servers seen alive on the bus (liveliness), ours included.
    pub live_servers: RwLock<std::collections::BTreeSet<String>>,
    pub started: Instant,
    pub recorder: Arc<Recorder>,
    /// Where recordings are written; REST serves files from here only.
    pub record_dir: PathBuf,
    /// Replays started over REST, by their simulation id.
    pub replays: Mutex<BTreeMap<String, crate::replay::Replay>>,
    /// Test failpoints (`USMD_FAILPOINTS`), none in normal use.
    pub failpoints: crate::config::Failpoints,
}

/// The scenario field that says how many links a robot has, for errors about its size.
fn links_field(scenario: &Scenario) -> &'static str {
    if matches!(scenario.links, usm_core::scenario::LinksSpec::Uniform(_)) {
        "links.count"
    } else {
        "links"
    }
}

/// The metadata of a recording of the record directory: a regular file, not a link (a link
/// there could point anywhere on the server).
pub fn recording_file(path: &std::path::Path, name: &str) -> Result<std::fs::Metadata, RegistryError> {
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.file_type().is_symlink() => {
            Err(RegistryError::Forbidden(format!("recording {name} is a symbolic link; only regular files are served")))
        }
        Ok(m) if m.is_file() => Ok(m),
        Ok(_) | Err(_) => Err(RegistryError::NotFound(format!("recording {name}"))),
    }
}

/// The most one simulation may take [cores]: one worker thread, with room for its bursts.
const MAX_CORES_PER_SIMULATION: f64 = 0.9;
/// Steps a new simulation takes on a copy to estimate its cost; the fastest of the last
/// quarter counts (the first 0.6 s of the paper's runs cost several times their later steps;
/// preemption only makes a step slower).
const PROBE_STEPS: usize = 80;

/// The wall time of one of the simulation's steps [s], measured on a copy of it.
fn probe_step_cost(h: &Hosted) -> f64 {
    if h.clock != usm_core::scenario::ClockMode::Realtime {
        return 0.0;
    }
    let mut sim = h.sim().clone();
    let mut best = f64::INFINITY;
    for k in 0..PROBE_STEPS {
        let t = Instant::now();
        if sim.step().is_err() {
            break;
        }
        if k >= PROBE_STEPS * 3 / 4 {
            best = best.min(t.elapsed().as_secs_f64());
        }
    }
    if best.is_finite() {
        best
    } else {
        0.0
    }
}

/// How long stopping a recording may wait for the recorder to finish the file.
const CLOSE_TIMEOUT: Duration = Duration::from_secs(10);
/// How long a delete waits for its recording's file to be finished.
const DELETE_CLOSE_WAIT: Duration = Duration::from_secs(2);

impl Registry {
    pub fn new(
        server_id: String,
        limits: Limits,
        session: zenoh::Session,
        scheduler: Scheduler,
        recorder: Arc<Recorder>,
        record_dir: PathBuf,
    ) -> Self {
        let mut live = std::collections::BTreeSet::new();
        live.insert(server_id.clone());
        Self {
            server_id,
            limits,
            session,
            sims: RwLock::new(BTreeMap::new()),
            next_id: AtomicU64::new(1),
            scheduler,
            live_servers: RwLock::new(live),
            started: Instant::now(),
            recorder,
            record_dir,
            replays: Mutex::new(BTreeMap::new()),
            failpoints: crate::config::Failpoints::default(),
        }
    }

    /// Open a new session file for a hosted simulation, named by its id and the UTC time.
    fn open_recording(&self, h: &Hosted) -> Result<Recording, RegistryError> {
        let dir = &self.record_dir;
        std::fs::create_dir_all(dir).map_err(|e| {
            tracing::error!("record directory {}: {e}", dir.display());
            RegistryError::Recording(format!("the record directory cannot be created: {e}"))
        })?;
        let stamp = utc_stamp(wall_ns() / 1_000_000_000);
        let mut path = dir.join(format!("{}-{stamp}.mcap", h.id));
        let mut k = 2;
        while path.exists() {
            path = dir.join(format!("{}-{stamp}-{k}.mcap", h.id));
            k += 1;
        }
        let info = SessionInfo {
            sim_id: h.id.clone(),
            server_id: self.server_id.clone(),
            scenario_json: h.scenario.to_json(),
            step_hz: h.sim().step_hz(),
        };
        // The details (with the server's paths) go to the log; the answer names the file only.
        let file = SessionFile::create(&path, &info, h.sim().model().clone()).map_err(|e| {
            tracing::error!("opening a recording: {e}");
            RegistryError::Recording(crate::record::scrub_path(&e.to_string(), &path))
        })?;
        self.recorder.attach_limited(file, self.limits.recording()).map_err(|e| RegistryError::Recording(e.to_string()))
    }

    /// Start recording a running simulation; returns the file name.
    pub fn start_recording(&self, id: &str) -> Result<String, RegistryError> {
        let entry = self.get(id).ok_or_else(|| RegistryError::NotFound(id.to_owned()))?;
        let mut h = entry.lock_for(LOCK_WAIT)?;
        if let Some(r) = h.recording() {
            return Err(RegistryError::Conflict(format!("simulation {id} is already recording to {}", r.name())));
        }
        let rec = self.open_recording(&h)?;
        let name = rec.name();
        h.start_recording(rec);
        let ev = h.event(EventKind::Recording, format!("recording to {name}"), "start");
        h.record_event(&ev);
        drop(h);
        entry.publish_event(ev);
        Ok(name)
    }

    /// Stop recording: the file gets its summary and index; returns the file name and
    /// whether the file is finished (else the recorder finishes it after what was queued).
    pub fn stop_recording(&self, id: &str) -> Result<(String, bool), RegistryError> {
        let entry = self.get(id).ok_or_else(|| RegistryError::NotFound(id.to_owned()))?;
        let (rec, ev) = {
            let mut h = entry.lock_for(LOCK_WAIT)?;
            let Some(name) = h.recording().map(Recording::name) else {
                return Err(RegistryError::Conflict(format!("simulation {id} is not recording")));
            };
            let ev = h.event(EventKind::Recording, format!("recording to {name} stopped"), "stop");
            h.record_event(&ev);
            (h.take_recording(), ev)
        };
        entry.publish_event(ev);
        let rec = rec.ok_or_else(|| RegistryError::Conflict(format!("simulation {id} is not recording")))?;
        let name = rec.name();
        match rec.close(CLOSE_TIMEOUT) {
            Ok(()) => Ok((name, true)),
            Err(crate::record::CloseError::Pending(_)) => Ok((name, false)),
            Err(crate::record::CloseError::Failed(why)) => Err(RegistryError::Recording(why)),
        }
    }

    pub fn get(&self, id: &str) -> Option<Arc<Entry>> {
        self.sims.read().get(id).cloned()
    }

    pub fn list(&self) -> Vec<Arc<Entry>> {
        self.sims.read().values().cloned().collect()
    }

    pub fn len(&self) -> usize {
        self.sims.read().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Parse, check limits, host and schedule a scenario.
    pub fn create(&self, json: &str) -> Result<Arc<Entry>, RegistryError> {
        let scenario = Scenario::from_json(json)?;
        self.create_from(scenario)
    }

    pub fn create_from(&self, scenario: Scenario) -> Result<Arc<Entry>, RegistryError> {
        let l = &self.limits;
        if scenario.link_count() > l.max_links {
            return Err(RegistryError::Limit {
                what: "links per simulation",
                field: links_field(&scenario),
                limit: l.max_links.to_string(),
            });
        }
        if scenario.rates.step_hz > l.max_step_hz {
            return Err(RegistryError::Limit {
                what: "step rate",
                field: "rates.step_hz",
                limit: format!("{} Hz", l.max_step_hz),
            });
        }
        if self.len() >= l.max_sims {
            return Err(RegistryError::Limit {
                what: "simulations per server",
                field: "",
                limit: l.max_sims.to_string(),
            });
        }
        let n = self.next_id.fetch_add(1, Ordering::Relaxed);
        let id = format!("{}-{n}", self.server_id);
        let record = scenario.record == Some(true);
        let mut hosted = Hosted::new(id.clone(), scenario)?;
        hosted.panic_at_step = self.failpoints.step_panic_of(&hosted.scenario.name);
        hosted.hang_at_step = self.failpoints.step_hang_of(&hosted.scenario.name);
        hosted.step_cost_s = probe_step_cost(&hosted);
        let worker = self.pick_worker();
        self.admit(hosted.load_cores(), 0.0, "rates.step_hz", worker)?;
        if let Some(max) = l.max_message_bytes {
            let largest = hosted.info(&self.server_id).encoded_len().max(hosted.state_message().encoded_len());
            if largest > max {
                return Err(RegistryError::Limit {
                    what: "message size on Zenoh's LowLatency transport, which does not fragment \
                           (this simulation's state or info message would be larger; fewer links \
                           or effectors, or the default transport)",
                    field: links_field(&hosted.scenario),
                    limit: format!("{max} bytes, this simulation {largest}"),
                });
            }
        }
        let bus = |e: zenoh::Error| RegistryError::Bus(e.to_string());
        // Not express: at hundreds of simulations, batching is what keeps the bus cheap.
        let state_pub = self.session.declare_publisher(keys::state(&id)).wait().map_err(bus)?;
        let events_pub = self.session.declare_publisher(keys::events(&id)).wait().map_err(bus)?;
        let token = self.session.liveliness().declare_token(keys::sim_root(&id)).wait().map_err(bus)?;
        // Opened last of what can fail before the simulation is in the map; removed again
        // if it does not get there, so that a failed create leaves no file behind.
        if record {
            let rec = self.open_recording(&hosted)?;
            hosted.start_recording(rec);
        }
        let scheduled = hosted.is_scheduled();
        let created = hosted.event(EventKind::Created, format!("created from scenario {:?}", hosted.scenario.name), "");
        hosted.record_event(&created);
        let entry = Arc::new(Entry {
            id: id.clone(),
            server_id: Arc::from(self.server_id.as_str()),
            hosted: Mutex::new(hosted),
            state_pub,
            events_pub,
            _token: token,
            worker,
            queued: AtomicBool::new(false),
            generation: AtomicU64::new(0),
            deleted: AtomicBool::new(false),
            outbox: Mutex::new(Outbox::default()),
            publishing: Mutex::new(()),
            step_waiters: Mutex::new(Waiters::default()),
            snapshot: Mutex::new(None),
        });
        {
            let mut sims = self.sims.write();
            if sims.len() >= l.max_sims {
                drop(sims);
                if let Some(rec) = entry.hosted.lock().take_recording() {
                    rec.discard();
                }
                return Err(RegistryError::Limit {
                    what: "simulations per server",
                    field: "",
                    limit: l.max_sims.to_string(),
                });
            }
            sims.insert(id.clone(), entry.clone());
        }
        entry.publish_event(created);
        // Publish the initial state so that subscribers see step 0.
        let initial = entry.hosted.lock().state_message();
        entry.publish(StepOutput { state: Some(initial.into()), events: Vec::new() });
        if scheduled {
            self.enqueue(&entry);
        }
        tracing::info!(sim = %id, "created");
        Ok(entry)
    }

    /// The CPU the running realtime simulations take [cores], by their admission estimates.
    pub fn load_cores(&self) -> f64 {
        // A simulation stuck in a step holds its lock: it takes no CPU of the budget meanwhile.
        self.list().iter().filter_map(|e| e.hosted.try_lock_for(LOCK_WAIT).map(|h| h.load_cores())).sum()
    }

    /// Admission by cost: a simulation that would take `cores` (in place of `replacing`, its
    /// own share before a change) fits when no worker is too small for it and the running
    /// ones stay within the budget; else the answer says how much it needs and what is left.
    /// `field` is what the client can lower (a refusal of the simulation on its own is the
    /// request's fault: 422 naming it; a full server is its state: 429). `worker`
    /// is the one it runs on.
    fn admit(&self, cores: f64, replacing: f64, field: &'static str, worker: usize) -> Result<(), RegistryError> {
        if cores <= 0.0 {
            return Ok(());
        }
        if cores > MAX_CORES_PER_SIMULATION {
            return Err(RegistryError::TooHeavy(
                field,
                format!(
                "this simulation alone needs an estimated {cores:.3} cores at its step rate and real-time factor, more \
                 than one scheduler worker can give ({MAX_CORES_PER_SIMULATION}); lower rates.step_hz or \
                 real_time_factor, or use the fast or lockstep clock"
            ),
            ));
        }
        // The worker's measured busy fraction (steps and publication, over the last second):
        // what the estimates miss (publication, the cache) is in it.
        let busy = self.scheduler.utilisation().get(worker).copied().unwrap_or(0.0);
        let max = self.limits.max_worker_utilisation;
        if busy + (cores - replacing).max(0.0) > max {
            return Err(RegistryError::Full(format!(
                "scheduler worker {worker} is busy {:.0} % of its time (the last second) and this simulation \
                 needs an estimated {cores:.3} cores more than it takes now; the limit is {:.0} % \
                 (--max-worker-utilisation): its realtime simulations would get late",
                busy * 100.0,
                max * 100.0
            )));
        }
        if !self.limits.max_load.is_finite() {
            // No budget (the default): no need to sum every simulation's share.
            return Ok(());
        }
        let used = self.load_cores() - replacing;
        if used + cores > self.limits.max_load {
            return Err(RegistryError::Full(format!(
                "this simulation needs an estimated {cores:.3} cores; {used:.3} of the {:.2} cores of the load budget \
                 (--max-load) are taken by running realtime simulations",
                self.limits.max_load
            )));
        }
        Ok(())
    }

    /// The worker with the least estimated load (cores of step time of its running realtime
    /// simulations), then the fewest simulations: a few heavy simulations do not share a
    /// worker while another has light ones only.
    fn pick_worker(&self) -> usize {
        let stats = self.scheduler.stats();
        let mut cores = vec![0.0f64; stats.len()];
        for e in self.list() {
            if let (Some(h), Some(c)) = (e.hosted.try_lock_for(VIEW_LOCK_WAIT), cores.get_mut(e.worker)) {
                *c += h.load_cores();
            }
        }
        (0..stats.len())
            .min_by(|&a, &b| cores[a].total_cmp(&cores[b]).then(stats[a].sims.cmp(&stats[b].sims)))
            .unwrap_or_else(|| self.scheduler.pick_worker())
    }

    fn enqueue(&self, entry: &Arc<Entry>) {
        if !entry.queued.swap(true, Ordering::AcqRel) {
            self.scheduler.schedule(entry.clone());
        }
    }

    pub fn delete(&self, id: &str) -> Result<(), RegistryError> {
        let entry = self.sims.write().remove(id).ok_or_else(|| RegistryError::NotFound(id.to_owned()))?;
        entry.deleted.store(true, Ordering::Release);
        let Some(mut h) = entry.hosted.try_lock_for(LOCK_WAIT) else {
            // Inside a step that does not return: gone from the registry now; its worker drops
            // it when the step returns, and its recording is finished when the last handle
            // on it goes.
            tracing::warn!(sim = %id, "deleted while inside a step that has not returned");
            return Ok(());
        };
        let (ev, rec) = {
            let ev = h.event(EventKind::Deleted, "deleted", "");
            h.record_event(&ev);
            if h.cancel_steps() > 0 {
                entry.answer_steps(&Err(format!("simulation {id} was deleted during the step request")));
            }
            (ev, h.take_recording())
        };
        drop(h);
        entry.publish_event(ev);
        if let Some(rec) = rec {
            let name = rec.name();
            // A delete answers soon: a file still being written is finished after its backlog.
            match rec.close(DELETE_CLOSE_WAIT) {
                Ok(()) => {}
                Err(e @ crate::record::CloseError::Pending(_)) => tracing::warn!(sim = %id, "{e}"),
                Err(e) => tracing::error!(sim = %id, "closing recording {name}: {e}"),
            }
        }
        tracing::info!(sim = %id, "deleted");
        Ok(())
    }

    /// Pause, resume, reset or change the rate; returns the info afterwards. Pause, resume
    /// and reset cancel a step request in progress (its waiters are told). Bounded work:
    /// one lock of one simulation, no step.
    pub fn control(&self, id: &str, op: Control) -> Result<v1::SimInfo, RegistryError> {
        let entry = self.get(id).ok_or_else(|| RegistryError::NotFound(id.to_owned()))?;
        let now = Instant::now();
        let mut h = entry.lock_for(LOCK_WAIT)?;
        let mut out = StepOutput::default();
        let cancelled_by = match op {
            Control::Pause => {
                out.events.extend(h.pause());
                Some("pause")
            }
            Control::Resume => {
                if h.status == crate::hosted::Status::Paused {
                    // Not counted while paused: admitted again on resume.
                    let would = h.load_cores_at(h.real_time_factor);
                    drop(h);
                    self.admit(would, 0.0, "real_time_factor", entry.worker)?;
                    h = entry.lock_for(LOCK_WAIT)?;
                }
                out.events.extend(h.resume(now));
                Some("resume")
            }
            Control::Reset => {
                out.events.push(h.reset());
                out.state = Some(h.state_message().into());
                Some("reset")
            }
            Control::SetRealTimeFactor(rtf) => {
                usm_core::scenario::check_real_time_factor("real_time_factor", rtf)?;
                let (now_cores, new_cores) = (h.load_cores(), h.load_cores_at(rtf));
                if new_cores > now_cores {
                    drop(h);
                    self.admit(new_cores, now_cores, "real_time_factor", entry.worker)?;
                    h = entry.lock_for(LOCK_WAIT)?;
                }
                out.events.push(h.set_real_time_factor(rtf)?);
                None
            }
        };
        h.record_out(&out);
        entry.enqueue(out);
        if let Some(what) = cancelled_by {
            let left = h.cancel_steps();
            if left > 0 {
                entry.answer_steps(&Err(format!("the step request was cancelled by {what} with {left} steps left")));
            }
        }
        if h.is_scheduled() {
            if !entry.queued.swap(true, Ordering::AcqRel) {
                self.scheduler.schedule(entry.clone());
            } else if matches!(op, Control::SetRealTimeFactor(_)) {
                // Its next deadline was computed with the old period (up to 1000 s away).
                entry.generation.fetch_add(1, Ordering::AcqRel);
                self.scheduler.schedule(entry.clone());
            }
        }
        let info = h.info(&self.server_id);
        drop(h);
        entry.flush();
        Ok(info)
    }

    /// Take `steps` steps of a paused or lockstep simulation. The steps are work for the
    /// scheduler, which takes them one per turn between the other simulations' steps, so
    /// that no caller and no lock waits for them; `done` is told the info after the last
    /// step (after its state was published), or why the request was cancelled (pause,
    /// resume, reset, delete). A request that cannot start is refused here.
    pub fn step(&self, id: &str, steps: u32, done: StepDone) -> Result<(), RegistryError> {
        if steps == 0 || steps > MAX_STEPS_PER_REQUEST {
            return Err(RegistryError::Limit {
                what: "steps per request",
                field: "steps",
                limit: format!("1..={MAX_STEPS_PER_REQUEST}"),
            });
        }
        let entry = self.get(id).ok_or_else(|| RegistryError::NotFound(id.to_owned()))?;
        let mut h = entry.lock_for(LOCK_WAIT)?;
        h.request_steps(u64::from(steps)).map_err(RegistryError::Conflict)?;
        entry.step_waiters.lock().0.push(done);
        if !entry.queued.swap(true, Ordering::AcqRel) {
            self.scheduler.schedule(entry.clone());
        }
        Ok(())
    }

    /// Replay a recording of the record directory (`name` checked by the caller).
    pub fn start_replay(
        &self,
        name: &str,
        opts: crate::replay::ReplayOptions,
    ) -> Result<(String, String, usize), RegistryError> {
        opts.validate()?;
        let max = self.limits.max_replays;
        if self.replays.lock().len() >= max {
            return Err(RegistryError::Limit { what: "replays running at once", field: "", limit: max.to_string() });
        }
        let path = self.record_dir.join(name);
        let file = recording_file(&path, name)?;
        let max_bytes = self.limits.max_replay_file_bytes;
        if file.len() > max_bytes {
            return Err(RegistryError::Limit {
                what: "size of a recording to replay (a replay reads the whole file once before it starts)",
                field: "recording",
                limit: format!("{max_bytes} bytes, this file {}", file.len()),
            });
        }
        let opts = crate::replay::ReplayOptions { max_message_bytes: self.limits.max_message_bytes, ..opts };
        let replay = crate::replay::Replay::start(&self.session, &path, opts).map_err(|e| match e {
            crate::replay::ReplayError::TooLarge { limit, .. } => RegistryError::Limit {
                what: "message size on Zenoh's LowLatency transport, which does not fragment (a \
                       message of this recording on the chosen topics would be larger)",
                field: "recording",
                limit: format!("{limit} bytes"),
            },
            crate::replay::ReplayError::Option(se) => RegistryError::Scenario(se),
            e => RegistryError::Conflict(crate::record::scrub_path(&e.to_string(), &path)),
        })?;
        let out = (replay.sim_id.clone(), replay.replay_id.clone(), replay.messages);
        let mut replays = self.replays.lock();
        if replays.len() >= max {
            return Err(RegistryError::Limit { what: "replays running at once", field: "", limit: max.to_string() });
        }
        replays.insert(replay.sim_id.clone(), replay);
        Ok(out)
    }

    pub fn stop_replay(&self, sim_id: &str) -> Result<(), RegistryError> {
        let replay = self.replays.lock().remove(sim_id);
        match replay {
            Some(mut r) => {
                r.stop();
                Ok(())
            }
            None => Err(RegistryError::NotFound(sim_id.to_owned())),
        }
    }

    /// Delete everything (shutdown).
    pub fn clear(&self) {
        let replays = std::mem::take(&mut *self.replays.lock());
        drop(replays);
        let all: Vec<_> = std::mem::take(&mut *self.sims.write()).into_values().collect();
        for e in all {
            e.deleted.store(true, Ordering::Release);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(step: u64) -> StepOutput {
        StepOutput { state: Some(v1::State { step, ..Default::default() }.into()), events: Vec::new() }
    }

    fn steps(outs: &[StepOutput]) -> Vec<u64> {
        outs.iter().map(|o| o.state.as_ref().map_or(u64::MAX, |s| s.msg.step)).collect()
    }

    #[test]
    fn outbox_keeps_the_order_of_production_and_skips_empty_outputs() {
        let mut o = Outbox::default();
        o.push(state(1));
        o.push(StepOutput::default());
        o.push(StepOutput { state: None, events: vec![v1::Event { message: "paused".into(), ..Default::default() }] });
        o.push(state(2));
        let (out, _) = o.take();
        assert_eq!(steps(&out), [1, u64::MAX, 2]);
        assert_eq!(out[1].events[0].message, "paused");
        assert!(o.take().0.is_empty());
    }

    #[test]
    fn a_full_outbox_drops_its_oldest_plain_state_never_an_event() {
        let mut o = Outbox::default();
        let ev = v1::Event { message: "reset".into(), ..Default::default() };
        o.push(StepOutput { state: Some(v1::State { step: 0, ..Default::default() }.into()), events: vec![ev] });
        for k in 1..=(MAX_OUTBOX as u64 + 10) {
            o.push(state(k));
        }
        let (out, _) = o.take();
        assert_eq!(out.len(), MAX_OUTBOX);
        // The event-carrying output stays at the head and the newest MAX_OUTBOX - 1 states
        // follow it: states 1..=11 were dropped.
        assert_eq!(out[0].events.len(), 1);
        let kept = steps(&out[1..]);
        assert_eq!(kept.first(), Some(&12));
        assert_eq!(kept.last(), Some(&(MAX_OUTBOX as u64 + 10)));
        assert!(kept.windows(2).all(|w| w[0] + 1 == w[1]));
    }
}
