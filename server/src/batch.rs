//! `usmd run`: a batch run of one scenario, its CSV and its summary.

use std::io::{self, IsTerminal, Write};
use std::time::{Duration, Instant};

use usm_core::{Scenario, Simulation, StepError};

use crate::hosting::{Hosted, HostingSpec, Status};

/// Per-run figures printed after a batch run.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    pub name: String,
    pub links: usize,
    pub effectors: usize,
    pub steps: u64,
    pub sim_time_s: f64,
    pub final_cross_track_m: f64,
    /// The time after which |cross-track error| stays below 0.1 m (None: never).
    pub settle_time_s: Option<f64>,
    /// The first time |e| fell below 0.1 m.
    pub first_below_s: Option<f64>,
    pub final_heading_error_rad: f64,
    /// The time after which |psi_ref - psi_n| stays below 0.05 rad (None: never).
    pub heading_settle_time_s: Option<f64>,
    /// max |f_k| over the run, per effector [N].
    pub max_force_n: Vec<f64>,
    /// Integral of f_k^2 over the first 20 s, per effector [N^2 s].
    pub effort_20s: Vec<f64>,
    pub wall_time: Duration,
    pub rhs_evaluations: u64,
}

impl Summary {
    pub fn real_time_factor(&self) -> f64 {
        self.sim_time_s / self.wall_time.as_secs_f64().max(1e-12)
    }
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let fmt_opt = |t: Option<f64>| t.map_or_else(|| "never".to_owned(), |t| format!("{t:.2} s"));
        writeln!(f, "scenario            {} ({} links, {} effectors)", self.name, self.links, self.effectors)?;
        writeln!(f, "simulated           {:.2} s in {} steps", self.sim_time_s, self.steps)?;
        writeln!(f, "final cross-track   {:+.6} m", self.final_cross_track_m)?;
        writeln!(
            f,
            "final heading error {:+.6} rad (|error| < 0.05 rad for good from {})",
            self.final_heading_error_rad,
            fmt_opt(self.heading_settle_time_s)
        )?;
        writeln!(
            f,
            "|e| < 0.1 m         first at {}, for good from {}",
            fmt_opt(self.first_below_s),
            fmt_opt(self.settle_time_s)
        )?;
        for (k, (m, e)) in self.max_force_n.iter().zip(&self.effort_20s).enumerate() {
            writeln!(f, "effector {:<3}        max |f| {:.4} N, effort int f^2 dt (0-20 s) {:.4} N^2 s", k + 1, m, e)?;
        }
        writeln!(f, "total effort 0-20 s {:.4} N^2 s", self.effort_20s.iter().sum::<f64>())?;
        write!(
            f,
            "wall time           {:.3} s, real-time factor {:.0}x, {:.1} rhs evaluations per step",
            self.wall_time.as_secs_f64(),
            self.real_time_factor(),
            self.rhs_evaluations as f64 / self.steps.max(1) as f64
        )
    }
}

/// Errors of a batch run.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Scenario(#[from] usm_core::ScenarioError),
    #[error("simulation failed: {0}")]
    Step(#[from] StepError),
    #[error("{0}")]
    Fault(String),
    #[error(transparent)]
    Record(#[from] crate::recording::RecordError),
    #[error("recording: {0}")]
    Close(String),
    #[error("writing the CSV: {0}")]
    Io(#[from] io::Error),
}

/// The CSV header of `docs/scenario.md`.
pub fn csv_header(n: usize, r: usize) -> String {
    let mut cols = vec!["t".to_owned(), "px".into(), "py".into(), "vx".into(), "vy".into()];
    cols.extend((1..=n).map(|i| format!("psi_{i}")));
    cols.extend((1..=n).map(|i| format!("dpsi_{i}")));
    cols.extend((1..=r).map(|k| format!("f_{k}")));
    cols.extend((1..n).map(|j| format!("u_{j}")));
    cols.push("cross_track".into());
    cols.push("heading_ref".into());
    cols.join(",")
}

/// Shortest form is not enough for "at least 10 significant digits"; 17 significant
/// digits round-trip every f64 exactly, so the CSV is lossless.
fn num(out: &mut String, x: f64) {
    use std::fmt::Write as _;
    let _ = write!(out, "{x:.16e}");
}

/// One CSV row: the state at t_k, the forces held over [t_k, t_k+1), u at t_k.
pub fn csv_row(sim: &Simulation, out: &mut String) {
    out.clear();
    let s = sim.state();
    let c = sim.control();
    let u = sim.joint_torques(&c.actuation);
    let mut first = true;
    let mut push = |out: &mut String, x: f64| {
        if !first {
            out.push(',');
        }
        first = false;
        num(out, x);
    };
    push(out, sim.time_s());
    for x in s.p_cm.iter().chain(&s.p_cm_dot).chain(&s.psi).chain(&s.psi_dot) {
        push(out, *x);
    }
    for x in c.actuation.effector_forces_n.iter().chain(&u) {
        push(out, *x);
    }
    push(out, c.guidance.cross_track_m);
    push(out, c.guidance.heading_ref_rad);
}

/// The simulation id of a batch run (in recorded keys).
pub const BATCH_SIM_ID: &str = "run-1";

/// Run a scenario for `duration_s` (default: the scenario's), writing CSV rows to `csv` and,
/// with `record`, the session to that MCAP file. The run goes through the same hosting code
/// as `usmd serve` (server mode: the scenario's whole control stack), so a recording of it
/// re-simulates like a served one.
pub fn run(
    scenario: &Scenario,
    duration_s: Option<f64>,
    mut csv: Option<&mut dyn Write>,
    progress: bool,
    record: Option<&std::path::Path>,
) -> Result<Summary, RunError> {
    // The run's length is its own (`--duration`), and the file's hosting fields are not for
    // a batch run: it hosts every scenario the same way.
    let mut host = Hosted::new(BATCH_SIM_ID.to_owned(), scenario.clone(), HostingSpec::batch())?;
    let recorder = match record {
        Some(path) => {
            let info = crate::recording::SessionInfo {
                sim_id: BATCH_SIM_ID.to_owned(),
                server_id: "run".into(),
                scenario_json: host.scenario.to_json(),
                step_hz: host.sim().step_hz(),
            };
            let file = crate::recording::SessionFile::create(path, &info, host.sim().model().clone())?;
            let recorder = crate::recording::Recorder::start().map_err(RunError::Io)?;
            // Batch runs wait for the recorder instead of dropping messages.
            host.start_recording(Box::new(recorder.attach_blocking(file)?));
            let ev = host.event(usm_proto::v1::EventKind::Created, format!("batch run of {:?}", scenario.name), "");
            host.record_event(&ev);
            Some(recorder)
        }
        None => None,
    };
    let n = host.sim().model().link_count();
    let r = host.sim().model().effector_count();
    let duration = duration_s.unwrap_or(scenario.duration);
    let hz = f64::from(host.sim().step_hz());
    let steps = (duration * hz).round() as u64;
    let has_guidance = host.sim().controller().guidance.is_some();
    let mut max_force = vec![0.0f64; r];
    let mut effort = vec![0.0f64; r];
    let mut settle: Option<f64> = Some(0.0);
    let mut first_below: Option<f64> = None;
    let mut heading_settle: Option<f64> = Some(0.0);
    let mut line = String::new();
    if let Some(w) = csv.as_deref_mut() {
        writeln!(w, "{}", csv_header(n, r))?;
    }
    let show_progress = progress && io::stderr().is_terminal() && steps > 0;
    let mut last_draw = Instant::now();
    let start = Instant::now();
    let rhs0 = host.sim().rhs_evaluations();
    let dt = 1.0 / hz;
    for k in 0..=steps {
        let sim = host.sim();
        let t = sim.time_s();
        let c = sim.control();
        let e = c.guidance.cross_track_m.abs();
        if has_guidance {
            if e < 0.1 {
                first_below.get_or_insert(t);
            } else {
                settle = None;
            }
            if e < 0.1 && settle.is_none() {
                settle = Some(t);
            }
            let heading_err = usm_core::wrap_angle(c.guidance.heading_ref_rad - sim.state().psi[n - 1]).abs();
            if heading_err >= 0.05 {
                heading_settle = None;
            } else if heading_settle.is_none() {
                heading_settle = Some(t);
            }
        }
        if k < steps {
            for (i, f) in c.actuation.effector_forces_n.iter().enumerate() {
                max_force[i] = max_force[i].max(f.abs());
                if t < 20.0 - 1e-9 {
                    effort[i] += f * f * dt;
                }
            }
        }
        if let Some(w) = csv.as_deref_mut() {
            csv_row(sim, &mut line);
            w.write_all(line.as_bytes())?;
            w.write_all(b"\n")?;
        }
        if k == steps {
            break;
        }
        host.step(Instant::now());
        if host.status == Status::Faulted {
            return Err(RunError::Fault(host.fault.clone().unwrap_or_else(|| "simulation faulted".into())));
        }
        if show_progress && last_draw.elapsed() > Duration::from_millis(100) {
            last_draw = Instant::now();
            draw_progress(k + 1, steps, host.sim().time_s(), start.elapsed());
        }
    }
    let wall_time = start.elapsed();
    if let Some(recorder) = recorder {
        if let Some(rec) = host.take_recording() {
            rec.close(Duration::from_secs(60)).map_err(|e| RunError::Close(e.to_string()))?;
        }
        recorder.stop(Duration::from_secs(10));
    }
    let sim = host.sim();
    if show_progress {
        draw_progress(steps, steps, sim.time_s(), wall_time);
        eprintln!();
    }
    let c = sim.control();
    let heading = sim.state().psi[n - 1];
    Ok(Summary {
        name: scenario.name.clone(),
        links: n,
        effectors: r,
        steps,
        sim_time_s: sim.time_s(),
        final_cross_track_m: c.guidance.cross_track_m,
        settle_time_s: if has_guidance { settle } else { None },
        first_below_s: first_below,
        heading_settle_time_s: if has_guidance { heading_settle } else { None },
        final_heading_error_rad: if has_guidance {
            usm_core::wrap_angle(c.guidance.heading_ref_rad - heading)
        } else {
            0.0
        },
        max_force_n: max_force,
        effort_20s: effort,
        wall_time,
        rhs_evaluations: sim.rhs_evaluations() - rhs0,
    })
}

fn draw_progress(done: u64, total: u64, sim_t: f64, wall: Duration) {
    let frac = done as f64 / total as f64;
    let width = 30;
    let filled = (frac * width as f64) as usize;
    let rtf = sim_t / wall.as_secs_f64().max(1e-9);
    eprint!(
        "\r[{}{}] {:5.1}%  t = {:.1} s  {:.0}x real time ",
        "=".repeat(filled),
        " ".repeat(width - filled),
        100.0 * frac,
        sim_t,
        rtf
    );
    let _ = io::stderr().flush();
}
