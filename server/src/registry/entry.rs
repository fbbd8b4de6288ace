//! One hosted simulation as the server runs it: its [`Hosted`] behind a lock, its Zenoh
//! publishers and liveliness token, the outputs not yet published and the waiters of its
//! step request. It is the scheduler's [`Job`]: one step under the lock, its outputs
//! published after it, in order.
//!
//! Owns the per-simulation bus handles and queues; never the map of simulations, never a
//! thread (the scheduler's workers and the publisher call in).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::hosting::ClockMode;
use parking_lot::Mutex;
use usm_proto::v1;
use usm_proto::Message;
use zenoh::Wait;

use super::error::RegistryError;
use crate::hosting::{Hosted, StepOutput};
use crate::keys;
use crate::scheduler::{Job, Ticked};
use crate::threads::panic_message;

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
    /// A new simulation with its publishers and liveliness token on `session`, placed on
    /// `worker`.
    pub fn new(
        hosted: Hosted,
        server_id: &str,
        session: &zenoh::Session,
        worker: usize,
    ) -> Result<Self, RegistryError> {
        let bus = |e: zenoh::Error| RegistryError::Bus(e.to_string());
        let id = hosted.id.clone();
        // Not express: at hundreds of simulations, batching is what keeps the bus cheap.
        let state_pub = session.declare_publisher(keys::state(&id)).wait().map_err(bus)?;
        let events_pub = session.declare_publisher(keys::events(&id)).wait().map_err(bus)?;
        let token = session.liveliness().declare_token(keys::sim_root(&id)).wait().map_err(bus)?;
        Ok(Self {
            id,
            server_id: Arc::from(server_id),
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
        })
    }

    /// Wait for this simulation's step request to end (`done` is told how).
    pub fn wait_steps(&self, done: StepDone) {
        self.step_waiters.lock().0.push(done);
    }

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

impl Job for Entry {
    fn name(&self) -> &str {
        &self.id
    }

    fn worker(&self) -> usize {
        self.worker
    }

    fn generation(&self) -> u64 {
        self.generation.load(Ordering::Acquire)
    }

    fn queued_at(&self, now: Instant) {
        // The window opens one period before the first deadline: the first step is computed
        // at the start of the interval it simulates.
        if let Some(mut h) = self.hosted.try_lock_for(LOCK_WAIT) {
            if h.runs_on_clock() {
                let period = h.period();
                h.start_rtf_window_at(now.checked_sub(period).unwrap_or(now));
            }
        }
    }

    /// One step of a scheduled simulation: of its clock, or of a step request (as fast as
    /// the worker's turns allow, one step per turn). A panic inside the step faults this
    /// simulation only (status, event, `usm_sim_panics_total`); the worker goes on.
    fn tick(&self, deadline: Instant) -> Ticked {
        if self.deleted.load(Ordering::Acquire) {
            return Ticked::none();
        }
        let mut h = self.hosted.lock();
        if !h.is_scheduled() {
            self.queued.store(false, Ordering::Release);
            return Ticked::none();
        }
        if h.take_hang() {
            // Test failpoint: a step that does not return for a while, with its lock held.
            std::thread::sleep(crate::config::HANG);
        }
        let requested = !h.runs_on_clock();
        let period = h.period();
        let start = Instant::now();
        let stepped = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            if requested {
                h.step_pending(start)
            } else {
                h.step(start)
            }
        }));
        let out = match stepped {
            Ok(out) => out,
            Err(panic) => {
                PANICS.fetch_add(1, Ordering::Relaxed);
                let why = panic_message(panic.as_ref());
                tracing::error!(sim = %self.id, "panic in a step, the simulation is faulted: {why}");
                h.fault_internal(&format!("panic in its step: {why}"))
            }
        };
        // A fast clock and step requests run as fast as the turns come round.
        let fast = requested || h.clock == ClockMode::Fast;
        let done = Instant::now();
        h.note_step_cost(done.saturating_duration_since(start).as_secs_f64());
        let late = !fast && done > deadline + period;
        let next = if fast {
            done
        } else {
            if late {
                h.note_late_step();
            }
            let next = deadline + period;
            if done > next + Duration::from_secs(1) {
                // Far behind (machine overloaded, process stopped): do not burst to catch up.
                done
            } else {
                next
            }
        };
        let keep = h.is_scheduled();
        if !keep {
            self.queued.store(false, Ordering::Release);
        }
        let mut produced = !out.is_empty();
        self.enqueue(out);
        if requested && h.steps_pending() == 0 {
            // The request's last step (or a fault ended it): answered after its state.
            let info = self.info_of(&h);
            produced |= self.answer_steps(&Ok(info));
        }
        drop(h);
        Ticked { next: keep.then_some(next), produced, started: start, done, late }
    }

    fn flush(&self) {
        Entry::flush(self);
    }

    fn fault(&self, why: &str) {
        let mut h = self.hosted.lock();
        let o = h.fault_internal(why);
        self.queued.store(false, Ordering::Release);
        self.enqueue(o);
        self.answer_steps(&Err(format!("simulation {} faulted: {why}", self.id)));
    }
}

/// Panics caught in simulation steps since the start (`/metrics`).
static PANICS: AtomicU64 = AtomicU64::new(0);

/// Panics caught in simulation steps since the server started.
pub fn panics_caught() -> u64 {
    PANICS.load(Ordering::Relaxed)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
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
