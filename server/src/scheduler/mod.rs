//! The fixed-rate scheduler: a bounded pool of worker threads (not a thread per
//! simulation). Each simulation belongs to one worker; each worker keeps a min-heap of
//! absolute deadlines, sleeps until the earliest, steps that simulation and re-queues it
//! at `deadline + period`, so that time does not drift. A step that ends after its next
//! deadline counts as late; a simulation more than a second behind is resynchronised.
//!
//! Owns the worker threads, their queues and the publisher thread, and measures each
//! worker's utilisation. Knows a simulation only as a [`Job`] (it depends on nothing else
//! of the server): what a step does, how it is published and recorded is not its business.
//!
//! Bursts ([`Pacing`]): a worker sleeps at least a quantum between two wake-ups and then
//! steps every simulation due within a coalescing window, so that a step runs up to one
//! quantum after its deadline and never more than the window before it; the simulated
//! result depends on neither. Two presets (their measurements: docs/performance-notes.md):
//! - [`Pacing::COARSE`], when idle CPUs may halt (the default). Each wake-up after an idle
//!   sleep finds the caches cold, and back-to-back puts share Zenoh batches. The first
//!   outputs of a burst are published by the worker right after their step; the rest wait in
//!   their simulations' outboxes until the burst ends and go through one publisher thread
//!   (at most [`MAX_HELD`] per hand-off), so that a Zenoh put that blocks on a full transmit
//!   queue never holds up this worker's other steps.
//! - [`Pacing::FINE`], when usmd holds a CPU latency request (`--cpu-latency-us`; idle CPUs
//!   poll): a shorter quantum and window, every output published right after its step. The
//!   caches stay warm and the latency falls for the same late steps; with halting CPUs the
//!   same preset had more late steps.
//!
//! In both presets a worker that is catching up (a step starting more than a quantum plus
//! [`BEHIND_MARGIN`] after its deadline) hands every output to the publisher thread: the
//! catch-up bursts can fill Zenoh's transmit queue, and a put waiting for room there would
//! stretch one stall into many late steps.
//!
//! After a stall (this worker preempted, the process stopped, the VM paused, which happens
//! on shared machines) a worker steps each simulation it finds late up to
//! [`CATCH_UP_BATCH`] times in a row, while its data is in the caches, instead of going
//! round every backlog in deadline order.
//!
//! A worker stuck inside one step is replaced ([`Scheduler::replace_stuck`]); a worker that
//! panics outside a step is restarted with its queue.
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

use crate::threads::{join_until, panic_message};

pub mod cpu_latency;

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
    Schedule(Arc<dyn Job>, u64),
    Stop,
}

struct Due {
    deadline: Instant,
    seq: u64,
    /// The entry's schedule generation when queued: an older one is stale (the simulation
    /// was queued again, e.g. after a rate change moved its next deadline).
    generation: u64,
    entry: Arc<dyn Job>,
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
    seat: Arc<Seat>,
    /// Threads started in place of a stuck one.
    replacements: AtomicUsize,
}

/// What a worker's thread works from, shared so that a new thread can take it over from one
/// stuck inside a step: the queue, the inbox, the counters. Only its owner works it; a stuck
/// thread that comes back and finds another owner puts its simulation back and leaves.
struct Seat {
    queue: Mutex<WorkerQueue>,
    /// Locked only while waiting for a message (never during a step).
    rx: Mutex<Receiver<Msg>>,
    /// The id of the thread that may work this seat.
    owner: AtomicU64,
    /// The owner's "inside a step since" mark.
    inside: Mutex<Arc<Inside>>,
    load: AtomicUsize,
    busy_ns: AtomicU64,
}

impl std::fmt::Debug for Seat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Seat").field("owner", &self.owner).field("load", &self.load).finish_non_exhaustive()
    }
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
    /// For the threads that replace stuck ones; dropped at stop (the publisher ends when
    /// every sender has gone).
    publish_tx: Mutex<Option<Sender<Batch>>>,
    stopping: Arc<AtomicBool>,
    epoch: Instant,
    pacing: Pacing,
    /// Each worker's busy fraction over the last sampled window (f64 bits), and the
    /// previous sample (when, busy_ns per worker) it was measured from.
    utilisation: Vec<AtomicU64>,
    last_sample: Mutex<Option<(Instant, Vec<u64>)>>,
}

/// The shortest window a worker's utilisation is measured over.
const UTILISATION_WINDOW: Duration = Duration::from_secs(1);

/// How long a worker thread may stay inside one step before a new thread takes over its
/// other simulations.
pub const REPLACE_STUCK_AFTER: Duration = Duration::from_secs(2);

/// Most threads started in place of stuck ones, per worker: each stuck thread stays until its
/// step returns, so this bounds the threads a step that never returns can leave behind.
pub const MAX_REPLACEMENTS: usize = 4;

/// Threads started in place of stuck workers since the server started (`/metrics`).
static REPLACED: AtomicU64 = AtomicU64::new(0);

/// How often a stuck worker thread was replaced since the server started.
pub fn worker_replacements() -> u64 {
    REPLACED.load(Ordering::Relaxed)
}

impl Scheduler {
    pub fn new(workers: usize, pacing: Pacing) -> std::io::Result<Self> {
        let stopping = Arc::new(AtomicBool::new(false));
        let epoch = Instant::now();
        let mut ws = Vec::new();
        let mut threads = Vec::new();
        let (publish_tx, publish_rx) = channel::<Vec<Arc<dyn Job>>>();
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
            let inside = Arc::new(Inside::new(epoch));
            let seat = Arc::new(Seat {
                queue: Mutex::new(WorkerQueue::default()),
                rx: Mutex::new(rx),
                owner: AtomicU64::new(0),
                inside: Mutex::new(inside.clone()),
                load: AtomicUsize::new(0),
                busy_ns: AtomicU64::new(0),
            });
            threads.push(spawn_worker(i, seat.clone(), 0, inside, publish_tx.clone(), stopping.clone(), pacing)?);
            ws.push(Worker { tx, seat, replacements: AtomicUsize::new(0) });
        }
        Ok(Self {
            workers: ws,
            threads: Mutex::new(threads),
            publisher: Mutex::new(Some(publisher)),
            publisher_inside,
            publish_tx: Mutex::new(Some(publish_tx)),
            utilisation: (0..workers.max(1)).map(|_| AtomicU64::new(0f64.to_bits())).collect(),
            last_sample: Mutex::new(None),
            stopping,
            epoch,
            pacing,
        })
    }

    /// Measure each worker's busy fraction since the previous call (at least
    /// [`UTILISATION_WINDOW`] ago; sooner calls change nothing). `now` is the caller's clock.
    pub fn sample_utilisation(&self, now: Instant) {
        let busy: Vec<u64> = self.workers.iter().map(|w| w.seat.busy_ns.load(Ordering::Relaxed)).collect();
        let mut last = self.last_sample.lock();
        if let Some((t0, b0)) = last.as_ref() {
            let dt = now.saturating_duration_since(*t0);
            if dt < UTILISATION_WINDOW {
                return;
            }
            for ((u, b), b0) in self.utilisation.iter().zip(&busy).zip(b0) {
                let fraction = b.saturating_sub(*b0) as f64 / dt.as_nanos() as f64;
                u.store(fraction.to_bits(), Ordering::Relaxed);
            }
        }
        *last = Some((now, busy));
    }

    /// Each worker's busy fraction over the last measured window (0 before the first).
    pub fn utilisation(&self) -> Vec<f64> {
        self.utilisation.iter().map(|u| f64::from_bits(u.load(Ordering::Relaxed))).collect()
    }

    /// Start a new thread on every worker whose thread has been inside one step for at least
    /// `at_least` (at most [`MAX_REPLACEMENTS`] per worker): it takes over the queue and the
    /// inbox, so that the worker's other simulations step on; the stuck thread leaves when its
    /// step returns. Returns, per replaced worker, its name, how long it was stuck and how
    /// many simulations it carries.
    pub fn replace_stuck(&self, at_least: Duration) -> Vec<(String, Duration, usize)> {
        let mut out = Vec::new();
        if self.stopping.load(Ordering::Acquire) {
            return out;
        }
        for (i, w) in self.workers.iter().enumerate() {
            let stuck_for = w.seat.inside.lock().for_how_long();
            if stuck_for < at_least || stuck_for.is_zero() {
                continue;
            }
            if w.replacements.load(Ordering::Relaxed) >= MAX_REPLACEMENTS {
                continue;
            }
            let Some(publish_tx) = self.publish_tx.lock().clone() else { continue };
            let inside = Arc::new(Inside::new(self.epoch));
            let id = w.seat.owner.fetch_add(1, Ordering::AcqRel) + 1;
            *w.seat.inside.lock() = inside.clone();
            match spawn_worker(i, w.seat.clone(), id, inside, publish_tx, self.stopping.clone(), self.pacing) {
                Ok(t) => {
                    self.threads.lock().push(t);
                    w.replacements.fetch_add(1, Ordering::Relaxed);
                    REPLACED.fetch_add(1, Ordering::Relaxed);
                    out.push((format!("usm-worker-{i}"), stuck_for, w.seat.load.load(Ordering::Relaxed)));
                }
                Err(e) => tracing::error!("usm-worker-{i} is stuck and no thread could be started in its place: {e}"),
            }
        }
        out
    }

    /// Per worker, in order.
    pub fn stats(&self) -> Vec<WorkerStats> {
        self.workers
            .iter()
            .map(|w| WorkerStats {
                sims: w.seat.load.load(Ordering::Relaxed),
                busy_ns: w.seat.busy_ns.load(Ordering::Relaxed),
                stuck: w.seat.inside.lock().for_how_long(),
            })
            .collect()
    }

    /// The threads (workers, then the publisher) that have been inside one step or
    /// publication for at least `at_least`, with how long. A step takes microseconds; what
    /// holds a thread for seconds is a Zenoh put that cannot go out, above all with the
    /// LowLatency transport, where a subscriber that stops reading blocks every put to it.
    pub fn stuck(&self, at_least: Duration) -> Vec<(String, Duration)> {
        let workers =
            self.workers.iter().enumerate().map(|(i, w)| (format!("usm-worker-{i}"), w.seat.inside.lock().clone()));
        workers
            .chain(std::iter::once(("usm-publisher".to_owned(), self.publisher_inside.clone())))
            .map(|(name, inside)| (name, inside.for_how_long()))
            .filter(|(_, d)| *d >= at_least && !d.is_zero())
            .collect()
    }

    /// The least loaded worker, for a new simulation.
    pub fn pick_worker(&self) -> usize {
        self.workers.iter().enumerate().min_by_key(|(_, w)| w.seat.load.load(Ordering::Relaxed)).map_or(0, |(i, _)| i)
    }

    pub fn schedule(&self, job: Arc<dyn Job>) {
        if let Some(w) = self.workers.get(job.worker()) {
            let generation = job.generation();
            let _ = w.tx.send(Msg::Schedule(job, generation));
        }
    }

    /// Stop every worker after its current step; wait at most `timeout`.
    pub fn stop(&self, timeout: Duration) {
        self.stopping.store(true, Ordering::Release);
        for w in &self.workers {
            let _ = w.tx.send(Msg::Stop);
        }
        self.publish_tx.lock().take();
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

/// A worker's queue, kept across a restart and handed to a replacement thread.
#[derive(Default)]
struct WorkerQueue {
    heap: BinaryHeap<Due>,
    seq: u64,
}

impl WorkerQueue {
    fn push(&mut self, deadline: Instant, generation: u64, entry: Arc<dyn Job>) {
        self.seq += 1;
        self.heap.push(Due { deadline, seq: self.seq, generation, entry });
    }
}

fn spawn_worker(
    index: usize,
    seat: Arc<Seat>,
    id: u64,
    inside: Arc<Inside>,
    out: Sender<Vec<Arc<dyn Job>>>,
    stopping: Arc<AtomicBool>,
    pacing: Pacing,
) -> std::io::Result<JoinHandle<()>> {
    std::thread::Builder::new()
        .name(format!("usm-worker-{index}"))
        .spawn(move || supervise(index, &seat, id, &out, &inside, &stopping, pacing))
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
fn supervise(
    index: usize,
    seat: &Seat,
    id: u64,
    out: &Sender<Vec<Arc<dyn Job>>>,
    inside: &Inside,
    stopping: &AtomicBool,
    pacing: Pacing,
) {
    // The simulation popped from the queue and not yet pushed back: if the worker panics,
    // this is the one it was working on.
    let mut current: Option<Arc<dyn Job>> = None;
    loop {
        let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            run_worker(seat, id, &mut current, out, inside, stopping, pacing);
        }));
        let Err(panic) = run else { return };
        inside.leave();
        RESTARTS.fetch_add(1, Ordering::Relaxed);
        let why = panic_message(panic.as_ref());
        if let Some(e) = current.take() {
            tracing::error!(sim = %e.name(), "usm-worker-{index} panicked working on it, restarted; the simulation is faulted: {why}");
            e.fault(&format!("panic in its worker: {why}"));
            seat.load.fetch_sub(1, Ordering::Relaxed);
            let _ = out.send(vec![e]);
        } else {
            tracing::error!("usm-worker-{index} panicked, restarted: {why}");
        }
    }
}

fn run_worker(
    seat: &Seat,
    id: u64,
    current: &mut Option<Arc<dyn Job>>,
    out: &Sender<Vec<Arc<dyn Job>>>,
    inside: &Inside,
    stopping: &AtomicBool,
    pacing: Pacing,
) {
    let Pacing { quantum, coalesce, publish_inline } = pacing;
    let load = &seat.load;
    // Simulations with outputs queued in their outbox during this burst.
    let mut held: Vec<Arc<dyn Job>> = Vec::with_capacity(MAX_HELD);
    let mut last_wake = Instant::now();
    let mut burst_outputs = 0usize;
    let next_deadline = || seat.queue.lock().heap.peek().map(|d| d.deadline);
    loop {
        if seat.owner.load(Ordering::Acquire) != id {
            // Replaced while stuck: the new thread works this seat now.
            hand_off(&mut held, out);
            return;
        }
        let now = Instant::now();
        let burst_over = next_deadline().is_none_or(|d| d > now + coalesce);
        if burst_over || held.len() >= MAX_HELD {
            hand_off(&mut held, out);
        }
        if burst_over {
            burst_outputs = 0;
        }
        // Drain the inbox without blocking when work is due; otherwise sleep on it until
        // the earliest deadline, but at least until one quantum after the last wake-up.
        let now = Instant::now();
        let msg = {
            let rx = seat.rx.lock();
            match next_deadline() {
                Some(d) if d <= now + coalesce => match rx.try_recv() {
                    Ok(m) => Some(m),
                    Err(TryRecvError::Empty) => None,
                    Err(TryRecvError::Disconnected) => return,
                },
                Some(d) => match rx.recv_timeout(d.max(last_wake + quantum).saturating_duration_since(now)) {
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
            }
        };
        match msg {
            Some(Msg::Stop) => {
                hand_off(&mut held, out);
                return;
            }
            Some(Msg::Schedule(e, generation)) => {
                load.fetch_add(1, Ordering::Relaxed);
                let now = Instant::now();
                e.queued_at(now);
                seat.queue.lock().push(now, generation, e);
                continue;
            }
            None => {}
        }
        if stopping.load(Ordering::Acquire) {
            hand_off(&mut held, out);
            return;
        }
        let now = Instant::now();
        let popped = {
            let mut q = seat.queue.lock();
            match q.heap.peek() {
                Some(top) if top.deadline <= now + coalesce => q.heap.pop(),
                _ => None,
            }
        };
        let Some(Due { deadline, entry, generation, .. }) = popped else { continue };
        if generation != entry.generation() {
            // Superseded by a later Schedule of the same simulation.
            load.fetch_sub(1, Ordering::Relaxed);
            continue;
        }
        *current = Some(entry.clone());
        inside.enter();
        let Ticked { mut next, mut produced, started, mut done, mut late } = entry.tick(deadline);
        // A late step means a stall (of this worker, of the process or of the whole VM):
        // step the same simulation again at once, while its data is in the caches, until
        // it is back on time or has had CATCH_UP_BATCH steps. Stepping every backlog in
        // deadline order instead costs a cold step each and keeps all of them late for
        // longer (docs/performance-notes.md: late steps per emulated stall).
        let mut batch = 1;
        while late && batch < CATCH_UP_BATCH {
            let Some(n) = next else { break };
            let t = entry.tick(n);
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
            // not slow the catching up (one stall then grew, with every put inline, into a
            // second of late steps: docs/performance-notes.md).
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
        seat.busy_ns.fetch_add(busy, Ordering::Relaxed);
        *current = None;
        match next {
            // Back into the seat's queue, whichever thread works it now.
            Some(next) => seat.queue.lock().push(next, generation, entry),
            None => {
                load.fetch_sub(1, Ordering::Relaxed);
            }
        }
    }
}

/// Give the held simulations to the publisher thread, so that a Zenoh put that blocks (a
/// full transmit queue) never holds up the steps of this worker's other simulations.
fn hand_off(held: &mut Vec<Arc<dyn Job>>, out: &Sender<Vec<Arc<dyn Job>>>) {
    if !held.is_empty() {
        let _ = out.send(std::mem::replace(held, Vec::with_capacity(MAX_HELD)));
    }
}

/// Simulations handed to the publisher thread at once.
type Batch = Vec<Arc<dyn Job>>;

/// What the scheduler needs of a simulation: where it runs, which schedule is current, one
/// step, and its outputs. The registry's simulations implement it; the scheduler knows
/// nothing else of them.
pub trait Job: Send + Sync + 'static {
    /// For logs.
    fn name(&self) -> &str;
    /// The worker it belongs to.
    fn worker(&self) -> usize;
    /// Its schedule generation: a queued turn of an older one is stale.
    fn generation(&self) -> u64;
    /// It just entered its worker's queue at `now` (its first deadline).
    fn queued_at(&self, now: Instant);
    /// One turn: a step of its clock or of a step request, due at `deadline`. A panic
    /// inside the step must fault the job, not unwind into the worker.
    fn tick(&self, deadline: Instant) -> Ticked;
    /// Publish what its steps queued (on the worker or on the publisher thread).
    fn flush(&self);
    /// Its worker panicked while working on it: fault it, answer its waiters.
    fn fault(&self, why: &str);
}

/// What a [`Job::tick`] did.
#[derive(Debug, Clone, Copy)]
pub struct Ticked {
    /// The next deadline; None when the simulation leaves the queue (deleted, paused,
    /// faulted, lockstep).
    pub next: Option<Instant>,
    /// Whether the step queued something in the simulation's outbox.
    pub produced: bool,
    /// When the step started and ended (the same instant when there was none to take).
    pub started: Instant,
    pub done: Instant,
    /// The step ended after its next deadline (real-time clock only).
    pub late: bool,
}

impl Ticked {
    /// A turn that took no step.
    pub fn none() -> Self {
        let now = Instant::now();
        Self { next: None, produced: false, started: now, done: now, late: false }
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
