//! The fixed-rate scheduler: a bounded pool of worker threads (not a thread per
//! simulation). Each simulation belongs to one worker; each worker keeps a min-heap of
//! absolute deadlines, sleeps until the earliest, steps that simulation and re-queues it
//! at `deadline + period`, so that time does not drift. A step that ends after its next
//! deadline counts as late; a simulation more than a second behind is resynchronised.
//!
//! Bursts ([`Pacing`]): a worker sleeps at least a quantum between two wake-ups and then
//! steps every simulation due within a coalescing window, so that a step runs up to one
//! quantum after its deadline and never more than the window before it; the simulated
//! result depends on neither. Two presets, measured on the 2-core machine (BENCHMARKS.md):
//! - [`Pacing::COARSE`], when idle CPUs may halt (the default): 1 ms quantum, 0.5 ms window.
//!   Each wake-up after an idle sleep there finds the caches cold (a step costs about 14 us
//!   instead of 8), and back-to-back puts share Zenoh batches. The first 4 outputs of a burst
//!   are published by the worker right after their step; the rest wait in their
//!   simulations' outboxes until the burst ends and go through one publisher thread (at most
//!   [`MAX_HELD`] per hand-off), so that a Zenoh put that blocks on a full transmit queue
//!   never holds up this worker's other steps.
//! - [`Pacing::FINE`], when usmd holds a CPU latency request (`--cpu-latency-us`; idle CPUs
//!   poll): 0.2 ms quantum, 0.1 ms window, every output published right after its step.
//!   Caches stay warm, and at 500 simulations the latency p50 drops from about 0.5 ms to
//!   0.12-0.15 ms for the same late steps; with halting CPUs the same preset had more.
//!
//! In both presets a worker that is catching up (a step starting more than a quantum plus
//! [`BEHIND_MARGIN`] after its deadline) hands every output to the publisher thread: the
//! catch-up bursts can fill Zenoh's transmit queue, and a put waiting for room there would
//! stretch one stall into many late steps.
//!
//! After a stall (this worker preempted, the process stopped, the VM paused: measured here,
//! 25-100 ms of both vCPUs every minute or two) a worker steps each simulation it finds late
//! up to [`CATCH_UP_BATCH`] times in a row, while its data is in the caches, instead of
//! going round every backlog in deadline order.
//!
//! Channel policy: each worker's inbox is an unbounded std channel of *commands to the
//! worker* (schedule this simulation, stop), not of data: at most one message per
//! simulation state change, bounded by the number of simulations.

use std::cmp::Ordering as CmpOrdering;
use std::collections::BinaryHeap;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{channel, Receiver, RecvTimeoutError, Sender, TryRecvError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use parking_lot::Mutex;
use usm_core::scenario::ClockMode;

use crate::registry::Entry;

/// How a worker groups its wake-ups and publications (see the module's documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pacing {
    /// Shortest sleep between two bursts of a worker.
    pub quantum: Duration,
    /// Simulations due within this much of now are stepped now instead of sleeping until
    /// their exact deadline: a few hundred microseconds early changes nothing in the
    /// simulated result and saves one wake-up per step.
    pub coalesce: Duration,
    /// The first outputs of each burst that the worker publishes itself, right after the
    /// step; the rest go through the publisher thread at the burst's end.
    pub publish_inline: usize,
}

impl Pacing {
    pub const COARSE: Self =
        Self { quantum: Duration::from_millis(1), coalesce: Duration::from_micros(500), publish_inline: 4 };
    pub const FINE: Self =
        Self { quantum: Duration::from_micros(200), coalesce: Duration::from_micros(100), publish_inline: usize::MAX };
}

/// A step that starts this long past its deadline plus one quantum means its worker is
/// catching up; its output then goes through the publisher thread.
const BEHIND_MARGIN: Duration = Duration::from_millis(1);

/// Most steps a worker takes in a row of one simulation that is behind its deadlines.
const CATCH_UP_BATCH: u32 = 10;

/// Most step outputs a worker holds before publishing them (bounds the added latency to
/// about this many steps).
const MAX_HELD: usize = 64;

enum Msg {
    /// Queue a simulation, with its schedule generation when it was sent: two messages in
    /// flight for one simulation (two quick rate changes) must not both be current.
    Schedule(Arc<Entry>, u64),
    Stop,
}

struct Due {
    deadline: Instant,
    seq: u64,
    /// The entry's schedule generation when queued: an older one is stale (the simulation
    /// was queued again, e.g. after a rate change moved its next deadline).
    generation: u64,
    entry: Arc<Entry>,
}

impl PartialEq for Due {
    fn eq(&self, o: &Self) -> bool {
        self.deadline == o.deadline && self.seq == o.seq
    }
}
impl Eq for Due {}
impl PartialOrd for Due {
    fn partial_cmp(&self, o: &Self) -> Option<CmpOrdering> {
        Some(self.cmp(o))
    }
}
impl Ord for Due {
    // Reversed: BinaryHeap is a max-heap and we want the earliest deadline first.
    fn cmp(&self, o: &Self) -> CmpOrdering {
        o.deadline.cmp(&self.deadline).then(o.seq.cmp(&self.seq))
    }
}

#[derive(Debug)]
struct Worker {
    tx: Sender<Msg>,
    load: Arc<AtomicUsize>,
    busy_ns: Arc<AtomicU64>,
    inside: Arc<Inside>,
}

/// Since when a thread has been inside one step or publication, for [`Scheduler::stuck`]:
/// nanoseconds after the scheduler's epoch plus one, 0 when it is between two.
#[derive(Debug)]
struct Inside {
    epoch: Instant,
    since: AtomicU64,
}

impl Inside {
    fn new(epoch: Instant) -> Self {
        Self { epoch, since: AtomicU64::new(0) }
    }

    fn enter(&self) {
        let ns = u64::try_from(self.epoch.elapsed().as_nanos()).unwrap_or(u64::MAX - 1);
        self.since.store(ns + 1, Ordering::Relaxed);
    }

    fn leave(&self) {
        self.since.store(0, Ordering::Relaxed);
    }

    fn for_how_long(&self) -> Duration {
        match self.since.load(Ordering::Relaxed) {
            0 => Duration::ZERO,
            since => self.epoch.elapsed().saturating_sub(Duration::from_nanos(since - 1)),
        }
    }
}

/// What a worker has done so far (the metrics endpoint's figures).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WorkerStats {
    /// Simulations in its queue now (paused ones, and lockstep ones between step
    /// requests, are in no queue).
    pub sims: usize,
    /// Wall time spent stepping and publishing since the server started [ns]: its rate is
    /// the worker's utilisation, the headroom left before steps get late.
    pub busy_ns: u64,
    /// How long it has been inside its current step and publication (zero between two).
    pub stuck: Duration,
}

/// Handle to the worker pool.
#[derive(Debug)]
pub struct Scheduler {
    workers: Vec<Worker>,
    threads: Mutex<Vec<JoinHandle<()>>>,
    publisher: Mutex<Option<JoinHandle<()>>>,
    publisher_inside: Arc<Inside>,
    stopping: Arc<AtomicBool>,
}

impl Scheduler {
    pub fn new(workers: usize, pacing: Pacing) -> std::io::Result<Self> {
        let stopping = Arc::new(AtomicBool::new(false));
        let epoch = Instant::now();
        let mut ws = Vec::new();
        let mut threads = Vec::new();
        let (publish_tx, publish_rx) = channel::<Vec<Arc<Entry>>>();
        let publisher_inside = Arc::new(Inside::new(epoch));
        let inside = publisher_inside.clone();
        let publisher = std::thread::Builder::new().name("usm-publisher".into()).spawn(move || {
            // Ends when every worker has gone (their senders dropped).
            while let Ok(entries) = publish_rx.recv() {
                for e in entries {
                    inside.enter();
                    e.flush();
                    inside.leave();
                }
            }
        })?;
        for i in 0..workers.max(1) {
            let (tx, rx) = channel();
            let load = Arc::new(AtomicUsize::new(0));
            let l = load.clone();
            let busy_ns = Arc::new(AtomicU64::new(0));
            let busy = busy_ns.clone();
            let stop = stopping.clone();
            let out = publish_tx.clone();
            let inside = Arc::new(Inside::new(epoch));
            let ins = inside.clone();
            threads.push(
                std::thread::Builder::new()
                    .name(format!("usm-worker-{i}"))
                    .spawn(move || supervise(i, rx, out, l, busy, &ins, stop, pacing))?,
            );
            ws.push(Worker { tx, load, busy_ns, inside });
        }
        Ok(Self {
            workers: ws,
            threads: Mutex::new(threads),
            publisher: Mutex::new(Some(publisher)),
            publisher_inside,
            stopping,
        })
    }

    /// Per worker, in order.
    pub fn stats(&self) -> Vec<WorkerStats> {
        self.workers
            .iter()
            .map(|w| WorkerStats {
                sims: w.load.load(Ordering::Relaxed),
                busy_ns: w.busy_ns.load(Ordering::Relaxed),
                stuck: w.inside.for_how_long(),
            })
            .collect()
    }

    /// The threads (workers, then the publisher) that have been inside one step or
    /// publication for at least `at_least`, with how long. A step takes microseconds; what
    /// holds a thread for seconds is a Zenoh put that cannot go out, above all with the
    /// LowLatency transport, where a subscriber that stops reading blocks every put to it.
    pub fn stuck(&self, at_least: Duration) -> Vec<(String, Duration)> {
        let workers = self.workers.iter().enumerate().map(|(i, w)| (format!("usm-worker-{i}"), &w.inside));
        workers
            .chain(std::iter::once(("usm-publisher".to_owned(), &self.publisher_inside)))
            .map(|(name, inside)| (name, inside.for_how_long()))
            .filter(|(_, d)| *d >= at_least && !d.is_zero())
            .collect()
    }

    /// The least loaded worker, for a new simulation.
    pub fn pick_worker(&self) -> usize {
        self.workers.iter().enumerate().min_by_key(|(_, w)| w.load.load(Ordering::Relaxed)).map_or(0, |(i, _)| i)
    }

    pub fn schedule(&self, entry: Arc<Entry>) {
        if let Some(w) = self.workers.get(entry.worker) {
            let generation = entry.generation.load(Ordering::Acquire);
            let _ = w.tx.send(Msg::Schedule(entry, generation));
        }
    }

    /// Stop every worker after its current step; wait at most `timeout`.
    pub fn stop(&self, timeout: Duration) {
        self.stopping.store(true, Ordering::Release);
        for w in &self.workers {
            let _ = w.tx.send(Msg::Stop);
        }
        let deadline = Instant::now() + timeout;
        let threads = std::mem::take(&mut *self.threads.lock());
        for t in threads {
            join_until(t, deadline, "a scheduler worker");
        }
        if let Some(p) = self.publisher.lock().take() {
            join_until(p, deadline, "the publisher");
        }
    }
}

/// Join a thread that was asked to stop, waiting at most until `deadline`.
pub(crate) fn join_until(t: JoinHandle<()>, deadline: Instant, what: &str) {
    while !t.is_finished() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(2));
    }
    if t.is_finished() {
        let _ = t.join();
    } else {
        tracing::warn!("{what} did not stop in time");
    }
}

/// What a worker owns across a restart: its queue and the simulation it is working on.
#[derive(Default)]
struct WorkerQueue {
    heap: BinaryHeap<Due>,
    /// The simulation popped from the heap and not yet pushed back: if the worker panics,
    /// this is the one it was working on.
    current: Option<Arc<Entry>>,
}

/// Worker restarts after a panic outside a simulation's step (`/metrics`).
static RESTARTS: AtomicU64 = AtomicU64::new(0);

/// How often a worker was restarted after a panic since the server started.
pub fn worker_restarts() -> u64 {
    RESTARTS.load(Ordering::Relaxed)
}

/// Run a worker and restart it, with its queue, when it panics outside a step (a panic
/// inside one is caught by [`tick`]): the simulation it was working on is faulted, the
/// others go on. Says so in the log and in `usm_worker_restarts_total`.
#[allow(clippy::too_many_arguments)]
fn supervise(
    index: usize,
    rx: Receiver<Msg>,
    out: Sender<Vec<Arc<Entry>>>,
    load: Arc<AtomicUsize>,
    busy_ns: Arc<AtomicU64>,
    inside: &Inside,
    stopping: Arc<AtomicBool>,
    pacing: Pacing,
) {
    let mut queue = WorkerQueue::default();
    loop {
        let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            run_worker(&mut queue, &rx, &out, &load, &busy_ns, inside, &stopping, pacing);
        }));
        let Err(panic) = run else { return };
        inside.leave();
        RESTARTS.fetch_add(1, Ordering::Relaxed);
        let why = panic_message(panic.as_ref());
        if let Some(e) = queue.current.take() {
            tracing::error!(sim = %e.id, "usm-worker-{index} panicked working on it, restarted; the simulation is faulted: {why}");
            let mut h = e.hosted.lock();
            let o = h.fault_internal(&format!("panic in its worker: {why}"));
            e.queued.store(false, Ordering::Release);
            load.fetch_sub(1, Ordering::Relaxed);
            e.enqueue(o);
            e.answer_steps(&Err(format!("simulation {} faulted: {why}", e.id)));
            drop(h);
            let _ = out.send(vec![e]);
        } else {
            tracing::error!("usm-worker-{index} panicked, restarted: {why}");
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn run_worker(
    queue: &mut WorkerQueue,
    rx: &Receiver<Msg>,
    out: &Sender<Vec<Arc<Entry>>>,
    load: &AtomicUsize,
    busy_ns: &AtomicU64,
    inside: &Inside,
    stopping: &AtomicBool,
    pacing: Pacing,
) {
    let Pacing { quantum, coalesce, publish_inline } = pacing;
    let heap = &mut queue.heap;
    // Simulations with outputs queued in their outbox during this burst.
    let mut held: Vec<Arc<Entry>> = Vec::with_capacity(MAX_HELD);
    let mut last_wake = Instant::now();
    let mut burst_outputs = 0usize;
    let mut seq = 0u64;
    let mut push = |heap: &mut BinaryHeap<Due>, deadline: Instant, generation: u64, entry: Arc<Entry>| {
        seq += 1;
        heap.push(Due { deadline, seq, generation, entry });
    };
    loop {
        let now = Instant::now();
        let burst_over = heap.peek().is_none_or(|d| d.deadline > now + coalesce);
        if burst_over || held.len() >= MAX_HELD {
            hand_off(&mut held, out);
        }
        if burst_over {
            burst_outputs = 0;
        }
        // Drain the inbox without blocking when work is due; otherwise sleep on it until
        // the earliest deadline, but at least until one quantum after the last wake-up.
        let now = Instant::now();
        let msg = match heap.peek() {
            Some(d) if d.deadline <= now + coalesce => match rx.try_recv() {
                Ok(m) => Some(m),
                Err(TryRecvError::Empty) => None,
                Err(TryRecvError::Disconnected) => return,
            },
            Some(d) => match rx.recv_timeout(d.deadline.max(last_wake + quantum).saturating_duration_since(now)) {
                Ok(m) => Some(m),
                Err(RecvTimeoutError::Timeout) => {
                    last_wake = Instant::now();
                    None
                }
                Err(RecvTimeoutError::Disconnected) => return,
            },
            None => match rx.recv_timeout(Duration::from_millis(200)) {
                Ok(m) => Some(m),
                Err(RecvTimeoutError::Timeout) => None,
                Err(RecvTimeoutError::Disconnected) => return,
            },
        };
        match msg {
            Some(Msg::Stop) => {
                hand_off(&mut held, out);
                return;
            }
            Some(Msg::Schedule(e, generation)) => {
                load.fetch_add(1, Ordering::Relaxed);
                let now = Instant::now();
                {
                    // The window opens one period before the first deadline: the first step
                    // is computed at the start of the interval it simulates.
                    let mut h = e.hosted.lock();
                    if h.runs_on_clock() {
                        let period = h.period();
                        h.start_rtf_window_at(now.checked_sub(period).unwrap_or(now));
                    }
                }
                push(heap, now, generation, e);
                continue;
            }
            None => {}
        }
        if stopping.load(Ordering::Acquire) {
            hand_off(&mut held, out);
            return;
        }
        let now = Instant::now();
        let Some(top) = heap.peek() else { continue };
        if top.deadline > now + coalesce {
            continue;
        }
        let Some(Due { deadline, entry, generation, .. }) = heap.pop() else { continue };
        if generation != entry.generation.load(Ordering::Acquire) {
            // Superseded by a later Schedule of the same simulation.
            load.fetch_sub(1, Ordering::Relaxed);
            continue;
        }
        queue.current = Some(entry.clone());
        inside.enter();
        let Ticked { mut next, mut produced, started, mut done, mut late } = tick(&entry, deadline);
        // A late step means a stall (of this worker, of the process or of the whole VM):
        // step the same simulation again at once, while its data is in the caches, until
        // it is back on time or has had CATCH_UP_BATCH steps. Stepping every backlog in
        // deadline order instead costs a cold step each (14 against 8 us) and keeps all of
        // them late for longer (BENCHMARKS.md: late steps per emulated stall).
        let mut batch = 1;
        while late && batch < CATCH_UP_BATCH {
            let Some(n) = next else { break };
            let t = tick(&entry, n);
            (next, done, late) = (t.next, t.done, t.late);
            produced |= t.produced;
            batch += 1;
        }
        let mut busy_until = done;
        if produced {
            // The first few outputs of a burst go out at once (the lowest latency); the
            // rest wait for the burst's end and go through the publisher thread. So do all
            // outputs while this worker is behind: catching up after a stall sends bursts
            // that can fill Zenoh's transmit queue, and a put waiting for room there must
            // not slow the catching up (measured: one 13 ms stall then grew, with every put
            // inline, into a second of late steps).
            let behind = done > deadline + quantum + BEHIND_MARGIN;
            if burst_outputs < publish_inline && !behind {
                entry.flush();
                busy_until = Instant::now();
            } else {
                held.push(entry.clone());
            }
            burst_outputs += 1;
        }
        inside.leave();
        let busy = u64::try_from(busy_until.saturating_duration_since(started).as_nanos()).unwrap_or(u64::MAX);
        busy_ns.fetch_add(busy, Ordering::Relaxed);
        queue.current = None;
        match next {
            Some(next) => push(heap, next, generation, entry),
            None => {
                load.fetch_sub(1, Ordering::Relaxed);
            }
        }
    }
}

/// Give the held simulations to the publisher thread, so that a Zenoh put that blocks (a
/// full transmit queue) never holds up the steps of this worker's other simulations.
fn hand_off(held: &mut Vec<Arc<Entry>>, out: &Sender<Vec<Arc<Entry>>>) {
    if !held.is_empty() {
        let _ = out.send(std::mem::replace(held, Vec::with_capacity(MAX_HELD)));
    }
}

/// What [`tick`] did.
struct Ticked {
    /// The next deadline; None when the simulation leaves the queue (deleted, paused,
    /// faulted, lockstep).
    next: Option<Instant>,
    /// Whether the step queued something in the simulation's outbox.
    produced: bool,
    /// When the step started and ended (the same instant when there was none to take).
    started: Instant,
    done: Instant,
    /// The step ended after its next deadline (real-time clock only).
    late: bool,
}

impl Ticked {
    fn none() -> Self {
        let now = Instant::now();
        Self { next: None, produced: false, started: now, done: now, late: false }
    }
}

/// One step of a scheduled simulation: of its clock, or of a step request (as fast as
/// the worker's turns allow, one step per turn). A panic inside the step faults this
/// simulation only (status, event, `usm_sim_panics_total`); the worker goes on.
fn tick(entry: &Arc<Entry>, deadline: Instant) -> Ticked {
    if entry.deleted.load(Ordering::Acquire) {
        return Ticked::none();
    }
    let mut h = entry.hosted.lock();
    if !h.is_scheduled() {
        entry.queued.store(false, Ordering::Release);
        return Ticked::none();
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
            tracing::error!(sim = %entry.id, "panic in a step, the simulation is faulted: {why}");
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
            h.late_steps += 1;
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
        entry.queued.store(false, Ordering::Release);
    }
    let mut produced = !out.is_empty();
    entry.enqueue(out);
    if requested && h.steps_pending() == 0 {
        // The request's last step (or a fault ended it): answered after its state.
        let info = entry.info_of(&h);
        produced |= entry.answer_steps(&Ok(info));
    }
    drop(h);
    Ticked { next: keep.then_some(next), produced, started: start, done, late }
}

/// Panics caught in simulation steps since the start (`/metrics`).
static PANICS: AtomicU64 = AtomicU64::new(0);

/// Panics caught in simulation steps since the server started.
pub fn panics_caught() -> u64 {
    PANICS.load(Ordering::Relaxed)
}

/// The text of a panic's payload.
pub(crate) fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = panic.downcast_ref::<&str>() {
        (*s).to_owned()
    } else if let Some(s) = panic.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic without a message".to_owned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_thread_inside_a_step_is_reported_stuck_for_as_long_as_it_stays() {
        let inside = Inside::new(Instant::now());
        assert_eq!(inside.for_how_long(), Duration::ZERO);
        inside.enter();
        std::thread::sleep(Duration::from_millis(30));
        let d = inside.for_how_long();
        assert!(d >= Duration::from_millis(30) && d < Duration::from_secs(5), "{d:?}");
        inside.leave();
        assert_eq!(inside.for_how_long(), Duration::ZERO);
    }
}
