//! The clocks a hosted simulation reads, injected so that its state machine can be tested
//! without waiting: a monotonic instant (watchdog, real-time factor) and the wall clock
//! (stamps of events and states). The server uses [`SystemClock`]; tests use
//! [`ManualClock`] and move it by hand.

use std::sync::Arc;
use std::time::{Duration, Instant};

use parking_lot::Mutex;

pub trait Clock: Send + Sync + std::fmt::Debug {
    fn now(&self) -> Instant;
    /// Nanoseconds since the Unix epoch.
    fn wall_ns(&self) -> u64;
}

/// The process's clocks.
#[derive(Debug, Clone, Copy, Default)]
pub struct SystemClock;

impl Clock for SystemClock {
    fn now(&self) -> Instant {
        Instant::now()
    }

    fn wall_ns(&self) -> u64 {
        wall_ns()
    }
}

/// The wall clock now, in nanoseconds since the Unix epoch (0 before it).
pub fn wall_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
        .unwrap_or(0)
}

/// Simulation time of a step in nanoseconds (exact for integer step rates): the log time of
/// everything recorded at that step.
pub fn log_time_ns(step: u64, step_hz: u32) -> u64 {
    let ns = u128::from(step) * 1_000_000_000 / u128::from(step_hz.max(1));
    u64::try_from(ns).unwrap_or(u64::MAX)
}

/// A clock that moves only when told to (tests).
#[derive(Debug, Clone)]
pub struct ManualClock {
    inner: Arc<Mutex<(Instant, u64)>>,
}

impl ManualClock {
    pub fn new() -> Self {
        Self { inner: Arc::new(Mutex::new((Instant::now(), 1_700_000_000_000_000_000))) }
    }

    pub fn advance(&self, d: Duration) {
        let mut t = self.inner.lock();
        t.0 += d;
        t.1 = t.1.saturating_add(u64::try_from(d.as_nanos()).unwrap_or(u64::MAX));
    }
}

impl Default for ManualClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for ManualClock {
    fn now(&self) -> Instant {
        self.inner.lock().0
    }

    fn wall_ns(&self) -> u64 {
        self.inner.lock().1
    }
}
