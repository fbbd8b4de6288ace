//! The measured real-time factor of a simulation: simulated seconds per wall second, over
//! two spans. `since_start` covers everything since the last (re)start, resume, reset or
//! rate change, so over a long run it becomes exact but stops showing what happens now (a
//! minute at half speed after a day barely moves it); `recent` covers about the last
//! [`RECENT_SPAN_S`], what an operator watching a status display wants.
//!
//! Both ends of each span are step completions, so the simulated time is an exact number
//! of steps and the error is one step's wake-up jitter over the span.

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
    /// Start a new window at the next step completion (so that it spans whole periods).
    restart: bool,
    /// One sample about every [`SAMPLE_EVERY_S`], oldest first, covering the recent span.
    samples: VecDeque<(Instant, f64)>,
    /// Over the whole window; 0 until it spans [`MIN_SPAN_S`].
    pub since_start: f64,
    /// Over about the last [`RECENT_SPAN_S`]; 0 until it spans [`MIN_SPAN_S`].
    pub recent: f64,
}

impl RtfMeter {
    /// A meter whose window starts at the first step completion.
    pub fn new(now: Instant) -> Self {
        let capacity = (RECENT_SPAN_S / SAMPLE_EVERY_S) as usize + 2;
        Self {
            start: (now, 0.0),
            restart: true,
            samples: VecDeque::with_capacity(capacity),
            since_start: 0.0,
            recent: 0.0,
        }
    }

    /// Start the window at `start` (the scheduler: one period before the first deadline),
    /// so that a late first step counts against the factor instead of the catch-up after
    /// it counting for it.
    pub fn start_at(&mut self, start: Instant, sim_s: f64) {
        self.start = (start, sim_s);
        self.restart = false;
        self.samples.clear();
        self.samples.push_back(self.start);
    }

    /// Start a new window at the next step completion (after a pause, reset or rate
    /// change); the figures keep their last values until the new window is long enough.
    pub fn restart(&mut self, now: Instant, sim_s: f64) {
        self.start = (now, sim_s);
        self.restart = true;
        self.samples.clear();
    }

    /// A step completed at `now`, the simulation being at `sim_s`.
    pub fn step_done(&mut self, now: Instant, sim_s: f64) {
        if std::mem::take(&mut self.restart) {
            self.start_at(now, sim_s);
            return;
        }
        let factor = |(t0, s0): (Instant, f64)| {
            let wall = now.saturating_duration_since(t0).as_secs_f64();
            (wall >= MIN_SPAN_S).then(|| (sim_s - s0) / wall)
        };
        if let Some(f) = factor(self.start) {
            self.since_start = f;
        }
        let age = |t: Instant| now.saturating_duration_since(t).as_secs_f64();
        if self.samples.back().is_none_or(|&(t, _)| age(t) >= SAMPLE_EVERY_S) {
            self.samples.push_back((now, sim_s));
        }
        // Keep the newest sample at least RECENT_SPAN_S old as the start of the span.
        while self.samples.get(1).is_some_and(|&(t, _)| age(t) >= RECENT_SPAN_S) {
            self.samples.pop_front();
        }
        if let Some(f) = self.samples.front().copied().and_then(factor) {
            self.recent = f;
        }
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    /// Steps of 10 ms simulated time completing every `wall_ms`, from `t` on.
    fn run(m: &mut RtfMeter, t: &mut Instant, sim_s: &mut f64, steps: usize, wall_ms: u64) {
        for _ in 0..steps {
            *t += Duration::from_millis(wall_ms);
            *sim_s += 0.01;
            m.step_done(*t, *sim_s);
        }
    }

    #[test]
    fn recent_shows_a_slowdown_that_since_start_hides() {
        let mut t = Instant::now();
        let mut m = RtfMeter::new(t);
        m.start_at(t, 0.0);
        let mut sim_s = 0.0;
        assert_eq!((m.since_start, m.recent), (0.0, 0.0));
        // 100 s at real time, then 20 s at half speed (20 ms per 10 ms step).
        run(&mut m, &mut t, &mut sim_s, 10_000, 10);
        assert!((m.since_start - 1.0).abs() < 1e-9 && (m.recent - 1.0).abs() < 1e-9, "{m:?}");
        run(&mut m, &mut t, &mut sim_s, 1000, 20);
        // Since the start: 110 simulated s in 120 wall s.
        assert!((m.since_start - 110.0 / 120.0).abs() < 1e-9, "{}", m.since_start);
        // The recent span is entirely in the slow part.
        assert!((m.recent - 0.5).abs() < 1e-9, "{}", m.recent);
        assert!(m.samples.len() <= m.samples.capacity() && m.samples.len() <= 12, "{}", m.samples.len());
        // Back to real time: after one recent span the recent factor is 1 again.
        run(&mut m, &mut t, &mut sim_s, 1100, 10);
        assert!((m.recent - 1.0).abs() < 1e-9, "{}", m.recent);
        assert!(m.since_start < 0.95);
    }

    #[test]
    fn the_recent_span_is_between_10_and_11_seconds() {
        let mut t = Instant::now();
        let mut m = RtfMeter::new(t);
        m.start_at(t, 0.0);
        let mut sim_s = 0.0;
        run(&mut m, &mut t, &mut sim_s, 5000, 10);
        let &(t0, _) = m.samples.front().unwrap();
        let span = t.duration_since(t0).as_secs_f64();
        assert!((RECENT_SPAN_S..RECENT_SPAN_S + SAMPLE_EVERY_S + 0.011).contains(&span), "{span}");
    }

    #[test]
    fn a_restart_opens_a_new_window_at_the_next_step_and_keeps_the_last_figures_meanwhile() {
        let mut t = Instant::now();
        let mut m = RtfMeter::new(t);
        let mut sim_s = 0.0;
        run(&mut m, &mut t, &mut sim_s, 300, 10);
        assert!((m.since_start - 1.0).abs() < 1e-9);
        // Paused for 5 s: not counted.
        t += Duration::from_secs(5);
        m.restart(t, sim_s);
        run(&mut m, &mut t, &mut sim_s, 50, 10);
        assert!((m.since_start - 1.0).abs() < 1e-9 && (m.recent - 1.0).abs() < 1e-9, "{m:?}");
        // Now at twice real time (rate changed).
        m.restart(t, sim_s);
        run(&mut m, &mut t, &mut sim_s, 300, 5);
        assert!((m.since_start - 2.0).abs() < 1e-9 && (m.recent - 2.0).abs() < 1e-9, "{m:?}");
    }

    #[test]
    fn a_late_first_step_counts_against_the_factor() {
        let t = Instant::now();
        let mut m = RtfMeter::new(t);
        m.start_at(t, 0.0);
        // The first step ends 0.5 s late, then the simulation keeps pace again.
        let mut t1 = t + Duration::from_millis(500);
        let mut sim_s = 0.01;
        m.step_done(t1, sim_s);
        run(&mut m, &mut t1, &mut sim_s, 199, 10);
        assert!((m.since_start - 2.0 / 2.49).abs() < 1e-9, "{}", m.since_start);
    }
}
