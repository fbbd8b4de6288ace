//! Recording sessions to MCAP.
//!
//! One file per simulation session. Channels: one per Zenoh key of the simulation (state,
//! each command key, events) with protobuf encoding and the `usm.v1` FileDescriptorSet as
//! schema, plus Foxglove's `foxglove.SceneUpdate` and `foxglove.FrameTransforms` (the robot as
//! [`super::scene`] draws it: links declared once a second, per drawing the chain of link
//! frames and the force arrows; drawn 25 times a second of simulated time), so that Foxglove shows
//! the robot with no set-up. Log time = simulation time of the step; publish time = wall time.
//! Metadata records carry the scenario and the server version.
//!
//! Commands are recorded as they were applied: with the simulation time of the step they
//! took effect at (the state they were applied to). Watchdog trips are recorded as events
//! (key `trip`), announced or not, so that a session can be re-simulated exactly.
//!
//! Crash safety: the writer does not seek (each chunk is written whole when it closes) and a
//! chunk is closed and flushed to the OS at least every [`FLUSH_INTERVAL`]: after a
//! `kill -9`, a non-seeking reader sees everything up to the last flush, and
//! `usmd recover` rewrites the file with a summary and index. A clean finish writes both.
//!
//! The recorder never blocks stepping: hosted simulations hand messages to one recorder
//! thread, each recording through its own bounded lane ([`LANE_JOBS`], [`LANE_BYTES`], all
//! together [`QUEUE_BYTES`]) that the thread serves in turn; when a lane is full the message
//! is dropped, counted in the simulation's status, and an event saying how many were lost is
//! written into the file before the next message that gets through.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use foxglove::Encode as _;
use mcap::write::NoSeek;
use parking_lot::Mutex;
use usm_core::model::Model;
use usm_proto::v1::{self, EventKind};
use usm_proto::Message;

use super::scene::SceneBuilder;
use crate::keys;

/// The recording format, in the session metadata. Readers refuse other major versions.
pub const FORMAT: &str = "usm-recording/1";
/// Metadata record with the scenario JSON (`json`).
pub const SCENARIO_METADATA: &str = "usm.scenario";
/// Metadata record with the session facts (format, server version, sim id, ...).
pub const SESSION_METADATA: &str = "usm.session";
/// Bytes of messages the recorder thread may have queued (all recordings together) before
/// new ones are dropped: the queue is bounded in memory, not only in messages.
pub const QUEUE_BYTES: usize = 256 << 20;
/// Longest time a recorded message waits in memory before it is in the file.
pub const FLUSH_INTERVAL: Duration = Duration::from_millis(250);
/// Uncompressed chunk size at which a chunk is closed early.
const CHUNK_BYTES: u64 = 1 << 20;

pub use usm_proto::vocab::{Topic, SCENE_SUFFIX, TF_SUFFIX};

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: MCAP: {source}")]
    Mcap { path: String, source: mcap::McapError },
    #[error("the recorder has stopped")]
    Stopped,
}

/// What a session file says about itself.
#[derive(Debug, Clone)]
pub struct SessionInfo {
    pub sim_id: String,
    pub server_id: String,
    pub scenario_json: String,
    pub step_hz: u32,
}

pub use crate::hosting::clock::{log_time_ns, wall_ns};

/// `YYYYmmddTHHMMSSZ` for a Unix time in seconds (UTC), for file names.
pub fn utc_stamp(unix_s: u64) -> String {
    let days = i64::try_from(unix_s / 86_400).unwrap_or(0);
    let secs = unix_s % 86_400;
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z", secs / 3600, secs % 3600 / 60, secs % 60)
}

/// One open MCAP session file.
pub struct SessionFile {
    path: PathBuf,
    writer: mcap::Writer<NoSeek<BufWriter<File>>>,
    channels: [u16; 6],
    scene: u16,
    tf: u16,
    scene_builder: SceneBuilder,
    sequence: u32,
    last_flush: Instant,
    unflushed: bool,
    /// Losses already written into the file as an event.
    loss_written: u64,
    sim_id: String,
    /// Message bytes written (uncompressed), for the size limit.
    bytes: u64,
    /// Log times of the first and the last message, for the duration limit.
    first_log_ns: Option<u64>,
    last_log_ns: u64,
}

impl std::fmt::Debug for SessionFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SessionFile").field("path", &self.path).field("sequence", &self.sequence).finish()
    }
}

impl SessionFile {
    /// Create the file and write the header, schemas, channels and metadata.
    pub fn create(path: &Path, info: &SessionInfo, model: Arc<Model>) -> Result<Self, RecordError> {
        let p = path.display().to_string();
        let io = |source| RecordError::Io { path: p.clone(), source };
        let mc = |source| RecordError::Mcap { path: p.clone(), source };
        // Never through a link, never over an existing file: a name that exists (a symlink an
        // attacker left in the record directory included) is an error, not a target.
        let file = std::fs::OpenOptions::new().write(true).create_new(true).open(path).map_err(io)?;
        let options = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(CHUNK_BYTES))
            .disable_seeking(true)
            .library(format!("usmd {}", env!("CARGO_PKG_VERSION")))
            .profile("");
        let mut writer = options.create(NoSeek::new(BufWriter::new(file))).map_err(mc)?;
        let no_meta = BTreeMap::new();
        let mut channels = [0u16; 6];
        for t in Topic::ALL {
            let schema = writer.add_schema(t.schema(), "protobuf", usm_proto::FILE_DESCRIPTOR_SET).map_err(mc)?;
            channels[t.index()] = writer.add_channel(schema, &t.key(&info.sim_id), "protobuf", &no_meta).map_err(mc)?;
        }
        let fox = |writer: &mut mcap::Writer<_>, schema: Option<foxglove::Schema>, suffix: &str| {
            let s = schema.map_or(Ok(0), |s| writer.add_schema(&s.name, &s.encoding, &s.data))?;
            writer.add_channel(s, &format!("{}/{suffix}", keys::sim_root(&info.sim_id)), "protobuf", &no_meta)
        };
        let scene = fox(&mut writer, foxglove::messages::SceneUpdate::get_schema(), SCENE_SUFFIX).map_err(mc)?;
        let tf = fox(&mut writer, foxglove::messages::FrameTransforms::get_schema(), TF_SUFFIX).map_err(mc)?;
        let meta = |name: &str, pairs: &[(&str, String)]| mcap::records::Metadata {
            name: name.to_owned(),
            metadata: pairs.iter().map(|(k, v)| ((*k).to_owned(), v.clone())).collect(),
        };
        writer.write_metadata(&meta(SCENARIO_METADATA, &[("json", info.scenario_json.clone())])).map_err(mc)?;
        writer
            .write_metadata(&meta(
                SESSION_METADATA,
                &[
                    ("format", FORMAT.to_owned()),
                    ("server_version", env!("CARGO_PKG_VERSION").to_owned()),
                    ("server_id", info.server_id.clone()),
                    ("sim_id", info.sim_id.clone()),
                    ("step_hz", info.step_hz.to_string()),
                    ("started_utc", utc_stamp(wall_ns() / 1_000_000_000)),
                ],
            ))
            .map_err(mc)?;
        writer.flush().map_err(mc)?;
        Ok(Self {
            path: path.to_owned(),
            writer,
            channels,
            scene,
            tf,
            scene_builder: SceneBuilder::every(model, super::scene::RECORDING_DRAW_PERIOD_NS),
            sequence: 0,
            last_flush: Instant::now(),
            unflushed: false,
            loss_written: 0,
            sim_id: info.sim_id.clone(),
            bytes: 0,
            first_log_ns: None,
            last_log_ns: 0,
        })
    }

    /// Message bytes written so far (before compression).
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Simulated time the file spans so far [ns].
    pub fn span_ns(&self) -> u64 {
        self.first_log_ns.map_or(0, |f| self.last_log_ns.saturating_sub(f))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn mcap_err(&self, source: mcap::McapError) -> RecordError {
        RecordError::Mcap { path: self.path.display().to_string(), source }
    }

    fn put(&mut self, channel: u16, log_ns: u64, publish_ns: u64, data: &[u8]) -> Result<(), RecordError> {
        self.sequence = self.sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.sequence,
            log_time: log_ns,
            publish_time: publish_ns,
        };
        self.writer.write_to_known_channel(&header, data).map_err(|e| self.mcap_err(e))?;
        self.unflushed = true;
        self.bytes = self.bytes.saturating_add(data.len() as u64);
        self.first_log_ns.get_or_insert(log_ns);
        self.last_log_ns = log_ns;
        Ok(())
    }

    /// Write one message; a state also gives the Foxglove scene and transforms. `lost` is
    /// the sender's running count of dropped messages: new losses are written as an event
    /// first.
    pub fn write(
        &mut self,
        topic: Topic,
        log_ns: u64,
        publish_ns: u64,
        data: &[u8],
        lost: u64,
    ) -> Result<(), RecordError> {
        if lost > self.loss_written {
            let ev = v1::Event {
                sim_id: self.sim_id.clone(),
                kind: EventKind::Recording as i32,
                message: format!(
                    "{} message(s) lost before this point: the recorder queue was full ({} lost in all)",
                    lost - self.loss_written,
                    lost
                ),
                key: "loss".into(),
                time_s: log_ns as f64 * 1e-9,
                wall_time_ns: i64::try_from(publish_ns).unwrap_or(i64::MAX),
                ..Default::default()
            };
            self.loss_written = lost;
            self.put(self.channels[Topic::Events.index()], log_ns, publish_ns, &ev.encode_to_vec())?;
        }
        self.put(self.channels[topic.index()], log_ns, publish_ns, data)?;
        if topic == Topic::State {
            if let Ok(state) = v1::State::decode(data) {
                self.write_scene(&state, log_ns, publish_ns)?;
            }
        }
        Ok(())
    }

    /// The robot for Foxglove (see [`SceneBuilder`]).
    fn write_scene(&mut self, s: &v1::State, log_ns: u64, publish_ns: u64) -> Result<(), RecordError> {
        let Some(m) = self.scene_builder.draw(s, log_ns) else { return Ok(()) };
        if let Some(scene) = &m.scene {
            self.put(self.scene, log_ns, publish_ns, scene)?;
        }
        self.put(self.tf, log_ns, publish_ns, &m.tf)
    }

    /// Close the current chunk and hand everything to the OS when the interval has passed.
    pub fn flush_if_due(&mut self, now: Instant) -> Result<(), RecordError> {
        if self.unflushed && now.duration_since(self.last_flush) >= FLUSH_INTERVAL {
            self.flush()?;
        }
        Ok(())
    }

    pub fn flush(&mut self) -> Result<(), RecordError> {
        self.writer.flush().map_err(|e| self.mcap_err(e))?;
        self.last_flush = Instant::now();
        self.unflushed = false;
        Ok(())
    }

    /// Write the summary and index, and close the file.
    pub fn finish(mut self) -> Result<(), RecordError> {
        self.writer.finish().map_err(|e| self.mcap_err(e))?;
        let path = self.path.display().to_string();
        let mut inner = self.writer.into_inner().into_inner();
        inner.flush().map_err(|source| RecordError::Io { path: path.clone(), source })?;
        inner.get_ref().sync_all().map_err(|source| RecordError::Io { path, source })
    }
}

enum Job {
    Open {
        id: u64,
        file: Box<SessionFile>,
        limits: RecordingLimits,
        ended: Arc<Ended>,
    },
    Message {
        id: u64,
        topic: Topic,
        log_ns: u64,
        publish_ns: u64,
        data: Vec<u8>,
        lost: u64,
    },
    /// Finish the file (summary and index); `done` is told the result when someone waits.
    Close {
        id: u64,
        done: Option<std::sync::mpsc::Sender<Result<(), String>>>,
    },
    /// Drop the file and remove it (a create that failed after opening it).
    Discard {
        id: u64,
    },
}

/// The most one recording may hold; reaching either ends it cleanly (summary and index),
/// with an event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordingLimits {
    /// Message bytes (before compression).
    pub max_bytes: u64,
    /// Simulated time the file spans [ns].
    pub max_span_ns: u64,
}

impl Default for RecordingLimits {
    fn default() -> Self {
        Self { max_bytes: u64::MAX, max_span_ns: u64::MAX }
    }
}

/// Why a recording ended on the recorder's side (a write error, a limit), set once by the
/// recorder thread and read by the simulation at its next step and in its status.
#[derive(Debug, Default)]
pub struct Ended(Mutex<Option<String>>);

impl Ended {
    fn set(&self, why: String) {
        self.0.lock().get_or_insert(why);
    }

    pub fn get(&self) -> Option<String> {
        self.0.lock().clone()
    }
}

/// Recordings that ended on an error since the server started (`/metrics`).
static FAILURES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Recordings that ended on a write error since the server started.
pub fn recording_failures() -> u64 {
    FAILURES.load(std::sync::atomic::Ordering::Relaxed)
}

/// One recording's queue: its jobs in order (open, messages, close), served in turn with
/// every other recording's, so that a recording that produces more than the disk takes
/// loses its own messages and delays only its own close, never another's.
#[derive(Default)]
struct Lane {
    jobs: Mutex<VecDeque<Job>>,
    /// Bytes of message data in `jobs`.
    bytes: std::sync::atomic::AtomicUsize,
}

impl std::fmt::Debug for Lane {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Lane").field("bytes", &self.bytes).finish_non_exhaustive()
    }
}

/// What the recorder thread is woken by.
#[derive(Debug)]
struct Shared {
    /// Lanes of the open recordings, in the order the thread serves them.
    lanes: Mutex<Vec<Arc<Lane>>>,
    /// Bytes of message data queued in all lanes.
    queued_bytes: std::sync::atomic::AtomicUsize,
    stop: std::sync::atomic::AtomicBool,
    /// Rung (never blocking: capacity 1, `try_send`) when a lane gets a job.
    doorbell: SyncSender<()>,
}

impl Shared {
    /// No lanes yet; `doorbell` wakes the recorder thread.
    fn new(doorbell: SyncSender<()>) -> Arc<Self> {
        Arc::new(Self {
            lanes: Mutex::new(Vec::new()),
            queued_bytes: std::sync::atomic::AtomicUsize::new(0),
            stop: std::sync::atomic::AtomicBool::new(false),
            doorbell,
        })
    }

    fn ring(&self) {
        let _ = self.doorbell.try_send(());
    }
}

/// The recorder thread and its lanes.
#[derive(Debug)]
pub struct Recorder {
    shared: Arc<Shared>,
    thread: Mutex<Option<JoinHandle<()>>>,
    next_id: std::sync::atomic::AtomicU64,
}

impl Recorder {
    pub fn start() -> std::io::Result<Arc<Self>> {
        let (doorbell, rx) = sync_channel(1);
        let shared = Shared::new(doorbell);
        let sh = shared.clone();
        let thread = std::thread::Builder::new().name("usm-recorder".into()).spawn(move || run(&sh, &rx))?;
        Ok(Arc::new(Self { shared, thread: Mutex::new(Some(thread)), next_id: std::sync::atomic::AtomicU64::new(1) }))
    }

    /// Hand a created session file to the recorder thread.
    pub fn attach(&self, file: SessionFile) -> Result<Recording, RecordError> {
        self.attach_limited(file, RecordingLimits::default())
    }

    /// Hand a created session file to the recorder thread, with limits.
    pub fn attach_limited(&self, file: SessionFile, limits: RecordingLimits) -> Result<Recording, RecordError> {
        if self.shared.stop.load(std::sync::atomic::Ordering::Acquire) {
            return Err(RecordError::Stopped);
        }
        let id = self.next_id.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let path = file.path().to_owned();
        let ended = Arc::new(Ended::default());
        let lane = Arc::new(Lane::default());
        lane.jobs.lock().push_back(Job::Open { id, file: Box::new(file), limits, ended: ended.clone() });
        self.shared.lanes.lock().push(lane.clone());
        self.shared.ring();
        Ok(Recording {
            id,
            path,
            lane,
            shared: self.shared.clone(),
            max_lane_jobs: LANE_JOBS,
            lost: 0,
            blocking: false,
            ended,
            closed: false,
        })
    }

    /// Like [`Recorder::attach`], but recording waits for queue space instead of dropping
    /// (batch runs: nothing runs in real time there).
    pub fn attach_blocking(&self, file: SessionFile) -> Result<Recording, RecordError> {
        let mut r = self.attach(file)?;
        r.blocking = true;
        Ok(r)
    }

    /// Write what is queued, finish every open file and stop the thread (bounded by
    /// `timeout`).
    pub fn stop(&self, timeout: Duration) {
        self.shared.stop.store(true, std::sync::atomic::Ordering::Release);
        self.shared.ring();
        if let Some(t) = self.thread.lock().take() {
            crate::threads::join_until(t, Instant::now() + timeout, "the recorder (finishing its files)");
        }
    }
}

/// Jobs one lane may hold before new messages are dropped.
pub const LANE_JOBS: usize = 16_384;
/// Bytes of messages one lane may hold before new ones are dropped (a quarter of the whole).
pub const LANE_BYTES: usize = QUEUE_BYTES / 4;
/// Bytes every lane may hold even when the lanes together are at [`QUEUE_BYTES`]: heavy
/// recordings fill the whole, and a light one still records.
pub const LANE_RESERVE_BYTES: usize = 256 << 10;
/// Jobs the recorder takes from one lane before it turns to the next.
const TURN_JOBS: usize = 64;

/// A simulation's handle on its open recording. Dropping it finishes the file (without
/// waiting); [`Recording::close`] waits; [`Recording::discard`] removes it.
#[derive(Debug)]
pub struct Recording {
    id: u64,
    path: PathBuf,
    lane: Arc<Lane>,
    shared: Arc<Shared>,
    max_lane_jobs: usize,
    /// Messages dropped because the queue was full.
    pub lost: u64,
    blocking: bool,
    ended: Arc<Ended>,
    closed: bool,
}

impl Recording {
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The file name (what REST lists and serves).
    pub fn name(&self) -> String {
        self.path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
    }

    /// Why the recorder ended this recording (a write error, a limit reached), if it did.
    pub fn ended(&self) -> Option<String> {
        self.ended.get()
    }

    /// Whether a message of `len` bytes fits in this lane now.
    fn fits(&self, len: usize) -> bool {
        use std::sync::atomic::Ordering;
        let lane = self.lane.bytes.load(Ordering::Acquire).saturating_add(len);
        let all = self.shared.queued_bytes.load(Ordering::Acquire).saturating_add(len);
        self.lane.jobs.lock().len() < self.max_lane_jobs
            && lane <= LANE_BYTES
            && (all <= QUEUE_BYTES || lane <= LANE_RESERVE_BYTES)
    }

    /// Queue a message without blocking; a full lane drops it and counts the loss.
    pub fn record(&mut self, topic: Topic, log_ns: u64, publish_ns: u64, data: Vec<u8>) {
        use std::sync::atomic::Ordering;
        let len = data.len();
        if self.blocking {
            // Batch runs: wait for the recorder (bounded: it writes while we wait).
            let t0 = Instant::now();
            while !self.fits(len) && t0.elapsed() < Duration::from_secs(60) {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        if !self.fits(len) || self.shared.stop.load(Ordering::Acquire) {
            self.lost += 1;
            return;
        }
        self.lane.bytes.fetch_add(len, Ordering::AcqRel);
        self.shared.queued_bytes.fetch_add(len, Ordering::AcqRel);
        self.lane.jobs.lock().push_back(Job::Message { id: self.id, topic, log_ns, publish_ns, data, lost: self.lost });
        self.shared.ring();
    }

    fn push(&self, job: Job) {
        self.lane.jobs.lock().push_back(job);
        self.shared.ring();
    }

    /// Finish the file (summary, index) and wait for it, at most `timeout`. Past it the
    /// recorder still finishes the file, after the messages queued before the close.
    pub fn close(mut self, timeout: Duration) -> Result<(), CloseError> {
        self.closed = true;
        let (done_tx, done_rx) = std::sync::mpsc::channel();
        self.push(Job::Close { id: self.id, done: Some(done_tx) });
        match done_rx.recv_timeout(timeout) {
            Ok(result) => result.map_err(CloseError::Failed),
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => Err(CloseError::Pending(self.name())),
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                Err(CloseError::Failed("the recorder has stopped".to_owned()))
            }
        }
    }

    /// Remove the file: the session it was opened for never started.
    pub fn discard(mut self) {
        self.closed = true;
        self.push(Job::Discard { id: self.id });
    }
}

pub use crate::hosting::CloseError;

impl crate::hosting::RecordSink for Recording {
    fn name(&self) -> String {
        Recording::name(self)
    }

    fn record(&mut self, topic: Topic, log_time_ns: u64, wall_ns: u64, data: Vec<u8>) {
        Recording::record(self, topic, log_time_ns, wall_ns, data);
    }

    fn lost(&self) -> u64 {
        self.lost
    }

    fn ended(&self) -> Option<String> {
        Recording::ended(self)
    }

    fn close(self: Box<Self>, timeout: Duration) -> Result<(), CloseError> {
        Recording::close(*self, timeout)
    }

    fn discard(self: Box<Self>) {
        Recording::discard(*self);
    }
}

impl Drop for Recording {
    fn drop(&mut self) {
        if !self.closed {
            // Never blocks: a short lock of this recording's lane.
            self.push(Job::Close { id: self.id, done: None });
        }
    }
}

/// An open file on the recorder's side.
struct Open {
    file: Box<SessionFile>,
    limits: RecordingLimits,
    ended: Arc<Ended>,
}

/// The recorder's files and what it does with each job.
#[derive(Default)]
struct Files {
    open: HashMap<u64, Open>,
    failed: HashMap<u64, String>,
}

impl Files {
    /// A file is ended (by an error or a limit) where it happens; the simulation hears of it
    /// through `Ended` and stops recording at its next step.
    fn fail(&mut self, id: u64, why: String) {
        if let Some(open) = self.open.remove(&id) {
            tracing::error!("recording {}: {why}; this recording stops", open.file.path().display());
            FAILURES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let name = open.file.path().file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            open.ended.set(format!("recording {name} failed: {}", scrub_path(&why, open.file.path())));
        }
        self.failed.insert(id, why);
    }

    /// Do one job; true when it ended its recording (its lane is done).
    fn apply(&mut self, job: Job, queued_bytes: &std::sync::atomic::AtomicUsize, lane: &Lane) -> bool {
        match job {
            Job::Open { id, file, limits, ended } => {
                self.open.insert(id, Open { file, limits, ended });
                false
            }
            Job::Message { id, topic, log_ns, publish_ns, data, lost } => {
                queued_bytes.fetch_sub(data.len(), std::sync::atomic::Ordering::AcqRel);
                lane.bytes.fetch_sub(data.len(), std::sync::atomic::Ordering::AcqRel);
                let Some(open) = self.open.get_mut(&id) else { return false };
                if let Err(e) = open.file.write(topic, log_ns, publish_ns, &data, lost) {
                    self.fail(id, e.to_string());
                } else if open.file.bytes() >= open.limits.max_bytes || open.file.span_ns() >= open.limits.max_span_ns {
                    let why = if open.file.bytes() >= open.limits.max_bytes {
                        format!("reached its size limit of {} bytes", open.limits.max_bytes)
                    } else {
                        format!("reached its duration limit of {} s", open.limits.max_span_ns as f64 * 1e-9)
                    };
                    if let Some(open) = self.open.remove(&id) {
                        let name = open.file.path().file_name().map(|n| n.to_string_lossy().into_owned());
                        let name = name.unwrap_or_default();
                        match open.file.finish() {
                            Ok(()) => {
                                tracing::info!("recording {name} {why}: closed");
                                open.ended.set(format!("recording {name} {why}: closed with its index"));
                            }
                            Err(e) => open.ended.set(format!("recording {name} {why}; closing it failed: {e}")),
                        }
                        self.failed.insert(id, why);
                    }
                }
                false
            }
            Job::Close { id, done } => {
                let result = match self.open.remove(&id) {
                    Some(open) => open.file.finish().map_err(|e| e.to_string()),
                    None => Err(self.failed.remove(&id).unwrap_or_else(|| "no such open recording".into())),
                };
                if let Some(done) = done {
                    let _ = done.send(result);
                }
                true
            }
            Job::Discard { id } => {
                if let Some(open) = self.open.remove(&id) {
                    let path = open.file.path().to_owned();
                    drop(open);
                    if let Err(e) = std::fs::remove_file(&path) {
                        tracing::warn!("removing {}: {e}", path.display());
                    }
                }
                self.failed.remove(&id);
                true
            }
        }
    }

    fn flush_due(&mut self, now: Instant) {
        let broken: Vec<(u64, String)> = self
            .open
            .iter_mut()
            .filter_map(|(id, open)| open.file.flush_if_due(now).err().map(|e| (*id, e.to_string())))
            .collect();
        for (id, why) in broken {
            self.fail(id, why);
        }
    }
}

fn run(shared: &Shared, doorbell: &Receiver<()>) {
    use std::sync::atomic::Ordering;
    let mut files = Files::default();
    let mut last_flush_check = Instant::now();
    loop {
        let stopping = shared.stop.load(Ordering::Acquire);
        let lanes: Vec<Arc<Lane>> = shared.lanes.lock().clone();
        let mut worked = false;
        let mut done_lanes = Vec::new();
        for lane in &lanes {
            for _ in 0..TURN_JOBS {
                // The lane's lock is held only to take a job, never while writing.
                let Some(job) = lane.jobs.lock().pop_front() else { break };
                worked = true;
                if files.apply(job, &shared.queued_bytes, lane) {
                    done_lanes.push(lane.clone());
                    break;
                }
            }
        }
        if !done_lanes.is_empty() {
            shared.lanes.lock().retain(|l| !done_lanes.iter().any(|d| Arc::ptr_eq(l, d)));
        }
        let now = Instant::now();
        if now.duration_since(last_flush_check) >= FLUSH_INTERVAL / 4 {
            files.flush_due(now);
            last_flush_check = now;
        }
        if stopping && !worked {
            // Everything queued before the stop is written: finish what is still open.
            for (_, open) in files.open.drain() {
                let path = open.file.path().display().to_string();
                if let Err(e) = open.file.finish() {
                    tracing::error!("finishing {path}: {e}");
                } else {
                    tracing::info!("recording closed: {path}");
                }
            }
            return;
        }
        if !worked {
            match doorbell.recv_timeout(FLUSH_INTERVAL / 4) {
                Ok(()) | Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => {
                    if shared.stop.load(Ordering::Acquire) {
                        continue;
                    }
                    std::thread::sleep(FLUSH_INTERVAL / 4);
                }
            }
        }
    }
}

/// An error text without the server's directories: only the file's name stays.
pub fn scrub_path(text: &str, path: &Path) -> String {
    let mut out = text.to_owned();
    if let Some(dir) = path.parent() {
        let dir = dir.display().to_string();
        if !dir.is_empty() {
            out = out.replace(&format!("{dir}/"), "");
        }
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn utc_stamps() {
        assert_eq!(utc_stamp(0), "19700101T000000Z");
        assert_eq!(utc_stamp(951_782_400), "20000229T000000Z");
        assert_eq!(utc_stamp(1_797_033_600 + 3_723), "20261212T010203Z");
    }

    /// A recorder's shared part with no thread yet, and its doorbell.
    fn unstarted() -> (Arc<Shared>, Receiver<()>) {
        let (doorbell, rx) = sync_channel(1);
        let shared = Shared::new(doorbell);
        (shared, rx)
    }

    fn recording_on(
        shared: &Arc<Shared>,
        id: u64,
        path: PathBuf,
        first: Option<Job>,
        max_lane_jobs: usize,
    ) -> Recording {
        let lane = Arc::new(Lane::default());
        if let Some(job) = first {
            lane.jobs.lock().push_back(job);
        }
        shared.lanes.lock().push(lane.clone());
        Recording {
            id,
            path,
            lane,
            shared: shared.clone(),
            max_lane_jobs,
            lost: 0,
            blocking: false,
            ended: Default::default(),
            closed: true,
        }
    }

    fn session(dir: &Path, name: &str) -> (PathBuf, SessionFile) {
        let scenario = usm_core::Scenario::from_json(include_str!("../../../scenarios/paper-case-1.json")).unwrap();
        let model = Arc::new(Model::from_scenario(&scenario));
        std::fs::create_dir_all(dir).unwrap();
        let path = dir.join(name);
        let info = SessionInfo {
            sim_id: "t-1".into(),
            server_id: "t".into(),
            scenario_json: scenario.to_json(),
            step_hz: 100,
        };
        let file = SessionFile::create(&path, &info, model).unwrap();
        (path, file)
    }

    #[test]
    fn a_full_queue_drops_counts_and_writes_the_loss_into_the_file() {
        let dir = std::env::temp_dir().join(format!("usm-loss-{}", std::process::id()));
        let (path, file) = session(&dir, "loss.mcap");
        // A lane of 2 with nobody draining it yet: the open job and one message fit.
        let (shared, rx) = unstarted();
        let open =
            Job::Open { id: 1, file: Box::new(file), limits: RecordingLimits::default(), ended: Default::default() };
        let mut rec = recording_on(&shared, 1, path.clone(), Some(open), 2);
        let ev = |k: u64| v1::Event { step: k, message: format!("event {k}"), ..Default::default() }.encode_to_vec();
        rec.record(Topic::Events, 0, 1, ev(0));
        rec.record(Topic::Events, 10, 2, ev(1));
        rec.record(Topic::Events, 20, 3, ev(2));
        assert_eq!(rec.lost, 2);
        let sh = shared.clone();
        let thread = std::thread::spawn(move || run(&sh, &rx));
        // Wait for lane space this time (the thread has only just started draining), so that
        // this message gets through and carries the loss count.
        rec.blocking = true;
        rec.record(Topic::Events, 30, 4, ev(3));
        assert_eq!(rec.lost, 2);
        rec.close(Duration::from_secs(10)).unwrap();
        shared.stop.store(true, std::sync::atomic::Ordering::Release);
        shared.ring();
        thread.join().unwrap();
        let rec = crate::recording::reader::RecordedSession::read(&path).unwrap();
        let texts: Vec<String> = rec
            .messages
            .iter()
            .filter(|m| m.topic.ends_with("/events"))
            .map(|m| v1::Event::decode(m.data.as_slice()).unwrap().message)
            .collect();
        assert_eq!(texts.len(), 3, "{texts:?}");
        assert_eq!(texts[0], "event 0");
        assert!(texts[1].starts_with("2 message(s) lost before this point"), "{texts:?}");
        assert_eq!(texts[2], "event 3");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Issue 16: one queue for all recordings made every recording's close wait behind the
    /// heaviest one's backlog (stops answered 500 after 10 s). With a lane each, a light
    /// recording's close is done after a turn of the heavy one's, long before its backlog.
    #[test]
    fn a_recording_backlog_delays_no_other_recordings_close() {
        let dir = std::env::temp_dir().join(format!("usm-lanes-{}", std::process::id()));
        let (heavy_path, heavy_file) = session(&dir, "heavy.mcap");
        let (light_path, light_file) = session(&dir, "light.mcap");
        let (shared, rx) = unstarted();
        let open = |id, file| Job::Open {
            id,
            file: Box::new(file),
            limits: RecordingLimits::default(),
            ended: Default::default(),
        };
        let mut heavy = recording_on(&shared, 1, heavy_path, Some(open(1, heavy_file)), LANE_JOBS);
        let light = recording_on(&shared, 2, light_path, Some(open(2, light_file)), LANE_JOBS);
        let backlog = 10_000;
        for k in 0..backlog {
            heavy.record(Topic::State, k * 10_000_000, k, vec![7u8; 4096]);
        }
        assert_eq!(heavy.lost, 0);
        let sh = shared.clone();
        let thread = std::thread::spawn(move || run(&sh, &rx));
        light.close(Duration::from_secs(10)).unwrap();
        let left = heavy.lane.jobs.lock().len();
        assert!(left > backlog as usize / 2, "the light close waited for the heavy backlog ({left} jobs left)");
        heavy.closed = false;
        drop(heavy);
        shared.stop.store(true, std::sync::atomic::Ordering::Release);
        shared.ring();
        thread.join().unwrap();
        assert!(shared.lanes.lock().is_empty());
        assert_eq!(shared.queued_bytes.load(std::sync::atomic::Ordering::Relaxed), 0);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn log_times_are_exact() {
        assert_eq!(log_time_ns(1, 100), 10_000_000);
        assert_eq!(log_time_ns(6000, 100), 60_000_000_000);
        assert_eq!(log_time_ns(1, 3), 333_333_333);
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod queue_bytes_tests {
    use super::*;

    /// The lanes are bounded in bytes too: past QUEUE_BYTES for all of them together, a
    /// lane over its reserve drops and counts, whatever the message count; a light lane
    /// still records.
    #[test]
    fn a_queue_full_of_bytes_drops_and_counts() {
        let (doorbell, _rx) = sync_channel(1);
        let shared = Shared::new(doorbell);
        shared.queued_bytes.store(QUEUE_BYTES - 10, std::sync::atomic::Ordering::Relaxed);
        let lane = Arc::new(Lane::default());
        let mut rec = Recording {
            id: 1,
            path: PathBuf::from("x.mcap"),
            lane: lane.clone(),
            shared: shared.clone(),
            max_lane_jobs: LANE_JOBS,
            lost: 0,
            blocking: false,
            ended: Default::default(),
            closed: true,
        };
        // A light lane (within its reserve) records although the whole is full.
        rec.record(Topic::Events, 0, 0, vec![0; 100]);
        assert_eq!(rec.lost, 0);
        // A heavy one does not.
        lane.bytes.store(LANE_RESERVE_BYTES, std::sync::atomic::Ordering::Relaxed);
        shared.queued_bytes.store(QUEUE_BYTES - 10, std::sync::atomic::Ordering::Relaxed);
        rec.record(Topic::Events, 0, 0, vec![0; 100]);
        assert_eq!(rec.lost, 1);
        rec.record(Topic::Events, 0, 0, vec![0; 10]);
        assert_eq!(rec.lost, 1);
        assert_eq!(shared.queued_bytes.load(std::sync::atomic::Ordering::Relaxed), QUEUE_BYTES);
        assert_eq!(lane.jobs.lock().len(), 2);
        // One lane never holds more than LANE_BYTES.
        lane.bytes.store(LANE_BYTES, std::sync::atomic::Ordering::Relaxed);
        shared.queued_bytes.store(0, std::sync::atomic::Ordering::Relaxed);
        rec.record(Topic::Events, 0, 0, vec![0; 1]);
        assert_eq!(rec.lost, 2);
    }
}
