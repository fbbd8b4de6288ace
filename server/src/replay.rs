//! Replay of recorded sessions over Zenoh, to the same subscribers that watch live runs.
//!
//! A replay publishes under `usm/v1/sims/{sim}.replay{tag}/...`: the recorded simulation's
//! id with a replay tag, so that a live simulation and any number of replays of it coexist.
//! States carry the replay id (`State.replay_id`) and the status `REPLAY`. Like a live
//! simulation it has a liveliness token and `info` and `control` queryables (pause, resume,
//! seek, set real-time factor = replay rate, reset = back to the start).
//!
//! Timing: the recorded log times (simulation time) scaled by the rate; where log time goes
//! back (a reset in the session) the clock starts again from there. A recording that is not
//! ours is replayed raw: every channel's bytes as they are, under `.../raw/{topic}`.
//!
//! Memory: the file is read from disk as the replay goes, a chunk at a time
//! ([`Cursor`]); a pass at the start checks what it holds (messages on the chosen topics in
//! the window, the largest one, the span of a lap), and a seek, a reset or a new lap reads
//! it again from its start.

use std::collections::HashMap;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use parking_lot::{Condvar, Mutex};
use usm_proto::v1::{self, ControlAction, SimStatus};
use usm_proto::Message;
use zenoh::Wait;

use crate::keys;
use crate::recording::reader::{usm_metadata, Cursor, CursorMessage, SessionFileError};

/// Topics replayed when none are chosen: what live subscribers watch.
pub const DEFAULT_TOPICS: [&str; 2] = ["state", "events"];

#[derive(Debug, Clone)]
pub struct ReplayOptions {
    /// Speed relative to the recording (1 = as recorded).
    pub rate: f64,
    pub looped: bool,
    /// Simulated time [s] to start and end at.
    pub start_s: Option<f64>,
    pub end_s: Option<f64>,
    /// Key suffixes to replay (`state`, `events`, `cmd/effectors`, ..., `foxglove/scene`);
    /// empty: [`DEFAULT_TOPICS`].
    pub topics: Vec<String>,
    /// The largest message the Zenoh transport can carry, when it does not fragment
    /// (LowLatency); a recording with a larger message on the chosen topics is refused.
    pub max_message_bytes: Option<usize>,
}

/// The latest start or end time a replay accepts [s] (the scenario's longest duration).
pub(crate) const MAX_WINDOW_S: f64 = usm_core::scenario::MAX_DURATION_S;

impl ReplayOptions {
    /// The accepted ranges, with the REST request's field names: `rate` as a real-time factor,
    /// `start` and `end` times >= 0 within the longest duration, `end` after `start`.
    pub fn validate(&self) -> Result<(), usm_core::ScenarioError> {
        use crate::hosting::spec::check_real_time_factor;
        use usm_core::scenario::in_range;
        check_real_time_factor("rate", self.rate)?;
        if let Some(a) = self.start_s {
            in_range("start", a, 0.0, MAX_WINDOW_S)?;
        }
        if let Some(b) = self.end_s {
            in_range("end", b, 0.0, MAX_WINDOW_S)?;
            if let Some(a) = self.start_s {
                if b < a {
                    return Err(usm_core::ScenarioError::Invalid {
                        field: "end".into(),
                        reason: format!("{b} s is before start ({a} s)"),
                    });
                }
            }
        }
        Ok(())
    }
}

/// Nanoseconds of a validated time in seconds (within [`MAX_WINDOW_S`]).
fn ns_of(s: f64) -> u64 {
    // Within range after validation; `as` saturates on anything else.
    (s.max(0.0) * 1e9) as u64
}

impl Default for ReplayOptions {
    fn default() -> Self {
        Self { rate: 1.0, looped: false, start_s: None, end_s: None, topics: Vec::new(), max_message_bytes: None }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The file cannot be read as a recording.
    #[error(transparent)]
    File(#[from] SessionFileError),
    /// A replay option out of its range; `field` is the REST request's name of it.
    #[error("{0}")]
    Option(#[from] usm_core::ScenarioError),
    #[error("{path}: nothing to replay ({why})")]
    Nothing { path: String, why: String },
    #[error("zenoh: {0}")]
    Bus(String),
    #[error(
        "{path}: a message of {bytes} bytes on the chosen topics, over the {limit} bytes that Zenoh's \
         LowLatency transport carries (it does not fragment)"
    )]
    TooLarge { path: String, bytes: usize, limit: usize },
}

struct Control {
    paused: bool,
    rate: f64,
    seek_s: Option<f64>,
    restart: bool,
    stop: bool,
    finished: bool,
    position_s: f64,
    published: u64,
}

struct Shared {
    ctl: Mutex<Control>,
    wake: Condvar,
}

/// How a replayed message's payload is made from the recorded one.
#[derive(Clone, Copy, PartialEq, Eq)]
enum OutKind {
    State,
    Event,
    Raw,
}

/// Which recorded messages a replay publishes, and under which of its keys: the same
/// decision for the first pass over the file and for every lap of the replay.
struct Selector {
    /// A usm-sim recording (its keys are mapped), or a foreign file (replayed raw).
    ours: bool,
    prefix: String,
    topics: Vec<String>,
    start_ns: u64,
    end_ns: u64,
    sim_root: String,
    /// Key of each channel id, once seen (`None`: not replayed).
    by_channel: HashMap<u16, Option<(usize, OutKind)>>,
    key_names: Vec<String>,
}

impl Selector {
    fn select(&mut self, cursor: &Cursor, m: &CursorMessage) -> Option<(usize, OutKind)> {
        if m.log_time_ns < self.start_ns || m.log_time_ns > self.end_ns {
            return None;
        }
        if let Some(known) = self.by_channel.get(&m.channel_id) {
            return *known;
        }
        let topic = cursor.channel(m.channel_id).map(|c| c.topic.clone()).unwrap_or_default();
        let chosen = if self.ours {
            topic.strip_prefix(&self.prefix).filter(|suffix| self.topics.iter().any(|t| t == suffix)).map(|suffix| {
                let kind = match suffix {
                    "state" => OutKind::State,
                    "events" => OutKind::Event,
                    _ => OutKind::Raw,
                };
                (suffix.to_owned(), kind)
            })
        } else {
            Some((format!("raw/{}", key_safe(&topic)), OutKind::Raw))
        };
        let out = chosen.map(|(suffix, kind)| {
            let key = format!("{}/{suffix}", self.sim_root);
            let index = self.key_names.iter().position(|k| *k == key).unwrap_or_else(|| {
                self.key_names.push(key);
                self.key_names.len() - 1
            });
            (index, kind)
        });
        self.by_channel.insert(m.channel_id, out);
        out
    }
}

/// What the first pass over the file found among the selected messages.
struct Scan {
    messages: usize,
    largest: usize,
    first_ns: u64,
    last_ns: u64,
}

/// A running replay; dropping it stops it.
pub struct Replay {
    pub replay_id: String,
    /// The id its keys use: `{recorded id}.replay{tag}`.
    pub sim_id: String,
    pub recorded_id: String,
    pub file: String,
    pub messages: usize,
    /// Why the file's readable part ends early (a crash cut it short), if it does.
    pub truncated: Option<String>,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for Replay {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Replay").field("sim_id", &self.sim_id).field("file", &self.file).finish()
    }
}

/// Zenoh keys cannot hold `*`, `$`, `?`, `#` or empty chunks.
fn key_safe(topic: &str) -> String {
    let cleaned: Vec<String> = topic
        .split('/')
        .filter(|c| !c.is_empty())
        .map(|c| c.chars().map(|ch| if matches!(ch, '*' | '$' | '?' | '#') { '_' } else { ch }).collect())
        .collect();
    if cleaned.is_empty() {
        "_".into()
    } else {
        cleaned.join("/")
    }
}

fn random_tag() -> String {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::from_os_rng();
    (0..6).map(|_| char::from(b"0123456789abcdef"[rng.random_range(0..16)])).collect()
}

/// Whether a simulation id names a replay (its keys are answered by the replay itself).
pub fn is_replay_id(sim_id: &str) -> bool {
    sim_id.contains(".replay")
}

impl Replay {
    /// Prepare and start a replay of the recording at `path` on `session`. The file is read
    /// from disk as the replay goes (a pass first, to check what it holds), never held in
    /// memory whole.
    pub fn start(session: &zenoh::Session, path: &std::path::Path, opts: ReplayOptions) -> Result<Self, ReplayError> {
        opts.validate()?;
        let shown = path.display().to_string();
        // The metadata records come first (the recorder writes them at the start).
        let mut head = Cursor::open(path)?;
        let first = head.next_message();
        if head.metadata.is_empty() && first.is_none() && head.truncated.is_some() {
            return Err(SessionFileError::Empty { path: shown }.into());
        }
        let usm = usm_metadata(&shown, &head.metadata).ok();
        let ours = usm.is_some();
        let scenario_json = usm.map(|(json, _)| json.to_owned()).unwrap_or_default();
        let recorded_id = usm.and_then(|(_, session)| session.get("sim_id").cloned()).unwrap_or_else(|| {
            path.file_stem().map_or_else(|| "file".to_owned(), |s| key_safe(&s.to_string_lossy()).replace('/', "_"))
        });
        drop(head);
        let tag = random_tag();
        let replay_id = format!("replay{tag}");
        let sim_id = format!("{recorded_id}.{replay_id}");
        let topics: Vec<String> = if opts.topics.is_empty() {
            DEFAULT_TOPICS.iter().map(|s| (*s).to_owned()).collect()
        } else {
            opts.topics.clone()
        };
        let mut selector = Selector {
            ours,
            prefix: format!("{}/", keys::sim_root(&recorded_id)),
            topics: topics.clone(),
            start_ns: opts.start_s.map_or(0, ns_of),
            end_ns: opts.end_s.map_or(u64::MAX, ns_of),
            sim_root: keys::sim_root(&sim_id),
            by_channel: HashMap::new(),
            key_names: Vec::new(),
        };
        let mut scan = Scan { messages: 0, largest: 0, first_ns: 0, last_ns: 0 };
        let mut cursor = Cursor::open(path)?;
        while let Some(m) = cursor.next_message() {
            if selector.select(&cursor, &m).is_some() {
                if scan.messages == 0 {
                    scan.first_ns = m.log_time_ns;
                }
                scan.last_ns = m.log_time_ns;
                scan.messages += 1;
                scan.largest = scan.largest.max(m.data.len());
            }
        }
        if let Some(limit) = opts.max_message_bytes {
            // A replayed state also carries its replay id.
            let bytes = if scan.messages > 0 { scan.largest + replay_id.len() + 8 } else { 0 };
            if bytes > limit {
                return Err(ReplayError::TooLarge { path: shown, bytes, limit });
            }
        }
        if scan.messages == 0 {
            return Err(ReplayError::Nothing {
                path: shown,
                why: format!("no message on the topics {topics:?} in the chosen time window"),
            });
        }
        // A loop whose messages all have one log time would republish them as fast as the
        // machine allows: a lap lasts at least the window's span, and that must not be zero.
        let lap_ns = lap_ns(&scan);
        if opts.looped && lap_ns == 0 {
            return Err(ReplayError::Option(usm_core::ScenarioError::Invalid {
                field: "loop".into(),
                reason: "the chosen window holds messages of a single time: a loop needs a window \
                         that spans time (widen start/end)"
                    .into(),
            }));
        }
        let key_names = selector.key_names.clone();
        let path = path.to_owned();
        let truncated = cursor.truncated.take();
        let bus = |e: zenoh::Error| ReplayError::Bus(e.to_string());
        let mut publishers = Vec::new();
        for k in &key_names {
            publishers.push(session.declare_publisher(k.clone()).wait().map_err(bus)?);
        }
        let token = session.liveliness().declare_token(keys::sim_root(&sim_id)).wait().map_err(bus)?;
        let shared = Arc::new(Shared {
            ctl: Mutex::new(Control {
                paused: false,
                rate: opts.rate,
                seek_s: None,
                restart: false,
                stop: false,
                finished: false,
                position_s: 0.0,
                published: 0,
            }),
            wake: Condvar::new(),
        });
        let window_s = (scan.first_ns as f64 * 1e-9, scan.last_ns as f64 * 1e-9);
        let info = {
            let shared = shared.clone();
            let (sim_id, replay_id, recorded_id) = (sim_id.clone(), replay_id.clone(), recorded_id.clone());
            move || {
                let c = shared.ctl.lock();
                let status = if c.finished {
                    SimStatus::Finished
                } else if c.paused {
                    SimStatus::Paused
                } else {
                    SimStatus::Replay
                };
                v1::SimInfo {
                    sim_id: sim_id.clone(),
                    name: format!("replay of {recorded_id}"),
                    status: status as i32,
                    real_time_factor: c.rate,
                    time_s: c.position_s,
                    step: c.published,
                    scenario_json: scenario_json.clone(),
                    replay_id: replay_id.clone(),
                    replay_of: recorded_id.clone(),
                    replay_start_s: window_s.0,
                    replay_end_s: window_s.1,
                    ..Default::default()
                }
            }
        };
        let info = Arc::new(info);
        let i2 = info.clone();
        // A query whose key has wildcards (`usm/v1/sims/*/control`) reaches every replay's
        // queryable: each answers only its own key, so that nobody pauses every replay at once.
        let own_info = keys::info(&sim_id);
        let info_q = session
            .declare_queryable(own_info.clone())
            .callback(move |q| {
                if q.key_expr().as_str() == own_info {
                    let _ = q.reply(q.key_expr().clone(), i2().encode_to_vec()).wait();
                }
            })
            .wait()
            .map_err(bus)?;
        let s2 = shared.clone();
        let own_control = keys::control(&sim_id);
        let control_q = session
            .declare_queryable(own_control.clone())
            .callback(move |q| {
                if q.key_expr().as_str() != own_control {
                    return;
                }
                let payload = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                let reply = match control(&s2, &payload) {
                    Ok(()) => v1::ControlReply { ok: true, error: String::new(), info: Some(info()) },
                    Err(e) => v1::ControlReply { ok: false, error: e, info: None },
                };
                let _ = q.reply(q.key_expr().clone(), reply.encode_to_vec()).wait();
            })
            .wait()
            .map_err(bus)?;
        let messages = scan.messages;
        let t = shared.clone();
        let (sid, rid) = (sim_id.clone(), replay_id.clone());
        let looped = opts.looped;
        let thread = std::thread::Builder::new()
            .name("usm-replay".into())
            .spawn(move || {
                // The declarations live as long as the replay runs.
                let _keep = (token, info_q, control_q);
                run(&t, &path, selector, &publishers, &sid, &rid, looped.then_some(lap_ns));
            })
            .map_err(|e| ReplayError::Bus(e.to_string()))?;
        Ok(Self { replay_id, sim_id, recorded_id, file: shown, messages, truncated, shared, thread: Some(thread) })
    }

    pub fn is_finished(&self) -> bool {
        self.shared.ctl.lock().finished
    }

    pub fn position_s(&self) -> f64 {
        self.shared.ctl.lock().position_s
    }

    pub fn published(&self) -> u64 {
        self.shared.ctl.lock().published
    }

    /// Wait until the replay has finished (not looping), at most `timeout`.
    pub fn wait(&self, timeout: Duration) -> bool {
        let end = Instant::now() + timeout;
        let mut c = self.shared.ctl.lock();
        while !c.finished {
            if self.shared.wake.wait_until(&mut c, end).timed_out() {
                return c.finished;
            }
        }
        true
    }

    pub fn stop(&mut self) {
        self.shared.ctl.lock().stop = true;
        self.shared.wake.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Replay {
    fn drop(&mut self) {
        self.stop();
    }
}

fn control(s: &Shared, payload: &[u8]) -> Result<(), String> {
    let req: v1::ControlRequest = usm_proto::decode("ControlRequest", payload).map_err(|e| e.to_string())?;
    let mut c = s.ctl.lock();
    match ControlAction::try_from(req.action) {
        Ok(ControlAction::Pause) => c.paused = true,
        Ok(ControlAction::Resume) => c.paused = false,
        Ok(ControlAction::Seek) => {
            usm_core::scenario::in_range("seek_time_s", req.seek_time_s, 0.0, MAX_WINDOW_S)
                .map_err(|e| e.to_string())?;
            c.seek_s = Some(req.seek_time_s);
        }
        Ok(ControlAction::Reset) => c.restart = true,
        Ok(ControlAction::SetRealTimeFactor) => {
            let r = req.real_time_factor;
            crate::hosting::spec::check_real_time_factor("real_time_factor", r).map_err(|e| e.to_string())?;
            c.rate = r;
        }
        Ok(ControlAction::Step) => return Err("a replay cannot be stepped; pause, seek or resume it".into()),
        _ => return Err(format!("unknown control action {}", req.action)),
    }
    drop(c);
    s.wake.notify_all();
    Ok(())
}

/// How long one lap of a looped replay lasts in log time: the messages' span plus their mean
/// gap (so that the last and the first message of two laps are as far apart as the others).
fn lap_ns(scan: &Scan) -> u64 {
    if scan.messages == 0 {
        return 0;
    }
    let span = scan.last_ns.saturating_sub(scan.first_ns);
    let gaps = u64::try_from(scan.messages.saturating_sub(1)).unwrap_or(u64::MAX).max(1);
    span.saturating_add(span / gaps)
}

/// The replay's thread: reads the file as it publishes; a seek, a reset or a new lap opens it
/// again at its start.
fn run(
    s: &Shared,
    path: &std::path::Path,
    mut selector: Selector,
    publishers: &[zenoh::pubsub::Publisher<'static>],
    sim_id: &str,
    replay_id: &str,
    lap_ns: Option<u64>,
) {
    let mut cursor: Option<Cursor> = None;
    // The next selected message, read and not yet published.
    let mut pending: Option<(CursorMessage, usize, OutKind)> = None;
    let mut at_end = false;
    // Skip messages before this log time (a seek).
    let mut skip_to_ns = 0u64;
    // (wall instant, log time) that the pacing is measured from.
    let mut base: Option<(Instant, u64)> = None;
    // When the current lap of a loop started (wall time), for its minimum length.
    let mut lap_started = Instant::now();
    let rewind = |cursor: &mut Option<Cursor>, pending: &mut Option<_>, at_end: &mut bool| {
        *cursor = None;
        *pending = None;
        *at_end = false;
    };
    // A seek shows the state it lands on even while paused (a player scrubbing its timeline).
    let mut show_frame = false;
    loop {
        let mut c = s.ctl.lock();
        if c.stop {
            return;
        }
        if let Some(t) = c.seek_s.take() {
            rewind(&mut cursor, &mut pending, &mut at_end);
            skip_to_ns = (t * 1e9) as u64;
            base = None;
            c.finished = false;
            c.position_s = t;
            show_frame = true;
        }
        if std::mem::take(&mut c.restart) {
            rewind(&mut cursor, &mut pending, &mut at_end);
            skip_to_ns = 0;
            base = None;
            c.finished = false;
        }
        if c.paused && !show_frame {
            base = None;
            s.wake.wait_for(&mut c, Duration::from_millis(200));
            continue;
        }
        if pending.is_none() && !at_end {
            // Reading happens without the control lock.
            drop(c);
            if cursor.is_none() {
                match Cursor::open(path) {
                    Ok(cur) => cursor = Some(cur),
                    Err(e) => {
                        tracing::warn!("replay {sim_id}: {e}");
                        at_end = true;
                    }
                }
            }
            if let Some(cur) = cursor.as_mut() {
                loop {
                    let Some(m) = cur.next_message() else {
                        at_end = true;
                        break;
                    };
                    if m.log_time_ns < skip_to_ns {
                        continue;
                    }
                    if let Some((key_index, kind)) = selector.select(cur, &m) {
                        pending = Some((m, key_index, kind));
                        break;
                    }
                }
            }
            continue;
        }
        let Some((o, key_index, kind)) = pending.take() else {
            // The end of the file.
            if let Some(lap_ns) = lap_ns {
                // The next lap starts a whole lap (span plus one mean gap) after this one.
                let next_lap = lap_started + crate::hosting::seconds(lap_ns as f64 * 1e-9 / c.rate);
                if Instant::now() < next_lap {
                    s.wake.wait_until(&mut c, next_lap);
                    continue;
                }
                lap_started = Instant::now();
                rewind(&mut cursor, &mut pending, &mut at_end);
                skip_to_ns = 0;
                base = None;
                continue;
            }
            c.finished = true;
            s.wake.notify_all();
            // Stay answerable (info says finished) until stopped, resumed by a seek or reset.
            s.wake.wait_for(&mut c, Duration::from_millis(200));
            continue;
        };
        let rate = c.rate;
        let (t0, log0) = match base {
            Some((t0, log0)) if o.log_time_ns >= log0 => (t0, log0),
            // First message, after a pause/seek, or log time went back (a reset): restart here.
            _ => {
                let b = (Instant::now(), o.log_time_ns);
                base = Some(b);
                b
            }
        };
        let due = t0 + crate::hosting::seconds((o.log_time_ns - log0) as f64 * 1e-9 / rate);
        if c.paused {
            // The frame a seek landed on, at once; nothing more until resumed.
            base = None;
            if kind == OutKind::State {
                show_frame = false;
            }
        } else if due > Instant::now() {
            // Woken early by a control request: re-evaluate.
            pending = Some((o, key_index, kind));
            s.wake.wait_until(&mut c, due);
            continue;
        }
        c.position_s = o.log_time_ns as f64 * 1e-9;
        c.published += 1;
        drop(c);
        let payload = match kind {
            OutKind::State => match v1::State::decode(o.data.as_slice()) {
                Ok(mut st) => {
                    st.sim_id = sim_id.to_owned();
                    st.replay_id = replay_id.to_owned();
                    st.status = SimStatus::Replay as i32;
                    st.publish_time_ns = i64::try_from(crate::hosting::clock::wall_ns()).unwrap_or(i64::MAX);
                    st.encode_to_vec()
                }
                Err(_) => o.data,
            },
            OutKind::Event => match v1::Event::decode(o.data.as_slice()) {
                Ok(mut ev) => {
                    ev.sim_id = sim_id.to_owned();
                    ev.encode_to_vec()
                }
                Err(_) => o.data,
            },
            OutKind::Raw => o.data,
        };
        if let Some(p) = publishers.get(key_index) {
            if let Err(e) = p.put(payload).wait() {
                tracing::warn!("replay {sim_id}: publishing: {e}");
            }
        }
    }
}
