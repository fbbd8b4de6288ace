//! The measured real-time factor of a simulation: simulated seconds per wall second, over
//! two spans. `since_start` covers everything since the last (re)start, resume, reset or
//! rate change, so over a long run it becomes exact but stops showing what happens now (a
//! minute at half speed after a day barely moves it); `recent` covers about the last
//! [`RECENT_SPAN_S`], what an operator watching a status display wants.
//!
//! Both ends of each span are step completions, so the simulated time is an exact number
//! of steps and the error is one step's wake-up jitter over the span. The step path only
//! notes the completion (and keeps a sample about once a second); the factors are derived
//! when read, which is rare (info, REST, metrics) next to 100 steps a second.

use std::collections::VecDeque;
use std::time::Instant;

/// Shortest span over which a real-time factor is reported [s].
pub const MIN_SPAN_S: f64 = 1.0;

/// The recent factor spans between this and this plus [`SAMPLE_EVERY_S`] [s].
pub const RECENT_SPAN_S: f64 = 10.0;

/// How often a (wall, sim time) sample is kept for the recent span [s].
pub const SAMPLE_EVERY_S: f64 = 1.0;

#[derive(Debug, Clone)]
pub struct RtfMeter {
    /// (wall, sim time) at the start of the current window.
    start: (Instant, f64),
    /// The last step completion of the current window (None: no step since it started).
    last: Option<(Instant, f64)>,
    /// Start a new window at the next step completion (so that it spans whole periods).
    restart: bool,
    /// One sample about every [`SAMPLE_EVERY_S`], oldest first, covering the recent span.
    samples: VecDeque<(Instant, f64)>,
    /// (since start, recent) of the window before, reported until the current one spans
    /// [`MIN_SPAN_S`]: a pause or a rate change does not blank the figures.
    before: (f64, f64),
}

impl RtfMeter {
    /// A meter whose window starts at the first step completion.
    pub fn new(now: Instant) -> Self {
        let capacity = (RECENT_SPAN_S / SAMPLE_EVERY_S) as usize + 2;
        Self {
            start: (now, 0.0),
            last: None,
            restart: true,
            samples: VecDeque::with_capacity(capacity),
            before: (0.0, 0.0),
        }
    }

    /// Start the window at `start` (the scheduler: one period before the first deadline),
    /// so that a late first step counts against the factor instead of the catch-up after
    /// it counting for it.
    pub fn start_at(&mut self, start: Instant, sim_s: f64) {
        self.start = (start, sim_s);
        self.last = None;
        self.restart = false;
        self.samples.clear();
        self.samples.push_back(self.start);
    }

    /// Start a new window at the next step completion (after a pause, reset or rate
    /// change); the figures keep their last values until the new window is long enough.
    pub fn restart(&mut self) {
        self.before = (self.since_start(), self.recent());
        self.last = None;
        self.restart = true;
        self.samples.clear();
    }

    /// A step completed at `now`, the simulation being at `sim_s`.
    pub fn step_done(&mut self, now: Instant, sim_s: f64) {
        if std::mem::take(&mut self.restart) {
            self.start_at(now, sim_s);
            return;
        }
        self.last = Some((now, sim_s));
        let age = |t: Instant| now.saturating_duration_since(t).as_secs_f64();
        if self.samples.back().is_none_or(|&(t, _)| age(t) >= SAMPLE_EVERY_S) {
            self.samples.push_back((now, sim_s));
        }
        // Keep the newest sample at least RECENT_SPAN_S old as the start of the span.
        while self.samples.get(1).is_some_and(|&(t, _)| age(t) >= RECENT_SPAN_S) {
            self.samples.pop_front();
        }
    }

    /// Simulated over wall time from `from` to the last completion, once that spans
    /// [`MIN_SPAN_S`].
    fn factor_from(&self, (t0, s0): (Instant, f64)) -> Option<f64> {
        let (t1, s1) = self.last?;
        let wall = t1.saturating_duration_since(t0).as_secs_f64();
        (wall >= MIN_SPAN_S).then(|| (s1 - s0) / wall)
    }

    /// Over the whole window; 0 until the first window spans [`MIN_SPAN_S`].
    pub fn since_start(&self) -> f64 {
        self.factor_from(self.start).unwrap_or(self.before.0)
    }

    /// Over about the last [`RECENT_SPAN_S`]; 0 until the first window spans
    /// [`MIN_SPAN_S`].
    pub fn recent(&self) -> f64 {
        self.samples.front().and_then(|&s| self.factor_from(s)).unwrap_or(self.before.1)
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    /// A meter driven by steps of 10 ms simulated time.
    struct Drive {
        m: RtfMeter,
        t: Instant,
        sim_s: f64,
    }

    impl Drive {
        /// A meter whose window starts now (as the scheduler starts it), or at the first
        /// step completion.
        fn new(started: bool) -> Self {
            let t = Instant::now();
            let mut m = RtfMeter::new(t);
            if started {
                m.start_at(t, 0.0);
            }
            Self { m, t, sim_s: 0.0 }
        }

        /// `steps` steps, each completing `wall_ms` after the one before.
        fn run(&mut self, steps: usize, wall_ms: u64) {
            for _ in 0..steps {
                self.t += Duration::from_millis(wall_ms);
                self.sim_s += 0.01;
                self.m.step_done(self.t, self.sim_s);
            }
        }

        fn figures(&self) -> (f64, f64) {
            (self.m.since_start(), self.m.recent())
        }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn recent_shows_a_slowdown_that_since_start_hides() {
        let mut d = Drive::new(true);
        assert_eq!(d.figures(), (0.0, 0.0));
        // 100 s at real time, then 20 s at half speed (20 ms per 10 ms step).
        d.run(10_000, 10);
        assert!(close(d.m.since_start(), 1.0) && close(d.m.recent(), 1.0), "{:?}", d.m);
        d.run(1000, 20);
        // Since the start: 110 simulated s in 120 wall s.
        assert!(close(d.m.since_start(), 110.0 / 120.0), "{:?}", d.figures());
        // The recent span is entirely in the slow part.
        assert!(close(d.m.recent(), 0.5), "{:?}", d.figures());
        assert!(d.m.samples.len() <= d.m.samples.capacity() && d.m.samples.len() <= 12, "{}", d.m.samples.len());
        // Back to real time: after one recent span the recent factor is 1 again.
        d.run(1100, 10);
        assert!(close(d.m.recent(), 1.0), "{:?}", d.figures());
        assert!(d.m.since_start() < 0.95);
    }

    #[test]
    fn the_recent_span_is_between_10_and_11_seconds() {
        let mut d = Drive::new(true);
        // Every end of step from 11 s on (a sample is taken once a second).
        for _ in 0..1100 {
            d.run(1, 10);
            let &(t0, _) = d.m.samples.front().expect("a sample");
            let span = d.t.duration_since(t0).as_secs_f64();
            if d.sim_s > 11.0 {
                assert!((RECENT_SPAN_S..RECENT_SPAN_S + SAMPLE_EVERY_S + 0.011).contains(&span), "{span}");
            }
        }
    }

    #[test]
    fn a_restart_opens_a_new_window_at_the_next_step_and_keeps_the_last_figures_meanwhile() {
        let mut d = Drive::new(false);
        d.run(300, 10);
        assert!(close(d.m.since_start(), 1.0));
        // Paused for 5 s: not counted.
        d.t += Duration::from_secs(5);
        d.m.restart();
        assert!(close(d.m.since_start(), 1.0) && close(d.m.recent(), 1.0), "{:?}", d.m);
        d.run(50, 10);
        assert!(close(d.m.since_start(), 1.0) && close(d.m.recent(), 1.0), "{:?}", d.m);
        // Now at twice real time (rate changed); until the new window spans a second the
        // figures of the old one stay.
        d.m.restart();
        d.run(150, 5);
        assert!(close(d.m.since_start(), 1.0), "{:?}", d.figures());
        d.run(150, 5);
        assert!(close(d.m.since_start(), 2.0) && close(d.m.recent(), 2.0), "{:?}", d.m);
    }

    #[test]
    fn a_late_first_step_counts_against_the_factor() {
        let mut d = Drive::new(true);
        // The first step ends 0.5 s late, then the simulation keeps pace again.
        d.run(1, 500);
        d.run(199, 10);
        assert!(close(d.m.since_start(), 2.0 / 2.49), "{}", d.m.since_start());
    }
}
