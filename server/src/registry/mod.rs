//! The simulations this server hosts, and the operations on them shared by the REST API
//! and the Zenoh control queryable.
//!
//! Ownership: the registry owns one `Arc<Entry>` per simulation; the scheduler's worker
//! holds another while the simulation is scheduled. Deleting removes it from the map and
//! marks it deleted; the worker drops its reference at the next tick, and the liveliness
//! token and publishers go with the last reference.
//!
//! Owns the map of simulations, admission (limits, measured capacity) and the operations
//! REST and Zenoh share; one simulation is an [`Entry`] (`entry.rs`). It hands the
//! scheduler [`Entry`]s as jobs; it knows nothing of HTTP.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use parking_lot::{Mutex, RwLock};
use usm_core::Scenario;
use usm_proto::v1::{self, EventKind};
use usm_proto::Message;

pub use self::entry::{panics_caught, Entry, StepDone, COMMAND_LOCK_WAIT, LOCK_WAIT, VIEW_LOCK_WAIT};
pub use self::error::RegistryError;
use crate::config::Limits;
use crate::hosting::clock::wall_ns;
use crate::hosting::{Hosted, HostingSpec, StepOutput};
use crate::recording::{utc_stamp, Recorder, Recording, SessionFile, SessionInfo};
use crate::scheduler::Scheduler;

mod entry;
mod error;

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
    scheduler: Arc<Scheduler>,
    /// Servers seen alive on the bus (liveliness), ours included.
    pub live_servers: RwLock<std::collections::BTreeSet<String>>,
    pub started: Instant,
    recorder: Arc<Recorder>,
    /// Where recordings are written; REST serves files from here only.
    pub record_dir: PathBuf,
    /// Replays started over REST, by their simulation id.
    replays: Mutex<BTreeMap<String, crate::replay::Replay>>,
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
    if h.clock != crate::hosting::ClockMode::Realtime {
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
        scheduler: Arc<Scheduler>,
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
            RegistryError::Recording(crate::recording::scrub_path(&e.to_string(), &path))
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
        h.start_recording(Box::new(rec));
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
            let Some(name) = h.recording().map(|r| r.name()) else {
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
            Err(crate::hosting::CloseError::Pending(_)) => Ok((name, false)),
            Err(crate::hosting::CloseError::Failed(why)) => Err(RegistryError::Recording(why)),
        }
    }

    /// The scheduler's workers as `/metrics` shows them.
    pub fn worker_stats(&self) -> Vec<crate::scheduler::WorkerStats> {
        self.scheduler.stats()
    }

    /// Each scheduler worker's busy fraction over the last second: what admission compares
    /// with `--max-worker-utilisation`.
    pub fn worker_utilisation(&self) -> Vec<f64> {
        self.scheduler.utilisation()
    }

    /// A view of every replay.
    pub fn replay_views<T>(&self, view: impl Fn(&crate::replay::Replay) -> T) -> Vec<T> {
        self.replays.lock().values().map(view).collect()
    }

    /// A view of one replay, if it runs.
    pub fn replay_view<T>(&self, id: &str, view: impl FnOnce(&crate::replay::Replay) -> T) -> Option<T> {
        self.replays.lock().get(id).map(view)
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
        let spec = HostingSpec::of(&scenario)?;
        self.create_from(scenario, spec)
    }

    /// Check limits, host `scenario` as `spec` says and schedule it.
    pub fn create_from(&self, scenario: Scenario, spec: HostingSpec) -> Result<Arc<Entry>, RegistryError> {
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
        let record = spec.record;
        let mut hosted = Hosted::new(id.clone(), scenario, spec)?;
        let name = &hosted.scenario.name;
        let (panic_at, hang_at) = (self.failpoints.step_panic_of(name), self.failpoints.step_hang_of(name));
        hosted.arm_failpoints(panic_at, hang_at);
        let probed = probe_step_cost(&hosted);
        hosted.estimate_step_cost(probed);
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
        // Opened last of what can fail before the simulation is in the map; removed again
        // if it does not get there, so that a failed create leaves no file behind.
        if record {
            let rec = self.open_recording(&hosted)?;
            hosted.start_recording(Box::new(rec));
        }
        let scheduled = hosted.is_scheduled();
        let created = hosted.event(EventKind::Created, format!("created from scenario {:?}", hosted.scenario.name), "");
        hosted.record_event(&created);
        let entry = Arc::new(Entry::new(hosted, &self.server_id, &self.session, worker)?);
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
                Err(e @ crate::hosting::CloseError::Pending(_)) => tracing::warn!(sim = %id, "{e}"),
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
                if h.status == crate::hosting::Status::Paused {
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
                crate::hosting::spec::check_real_time_factor("real_time_factor", rtf)?;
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
        entry.wait_steps(done);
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
            e => RegistryError::Conflict(crate::recording::scrub_path(&e.to_string(), &path)),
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
