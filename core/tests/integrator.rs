#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The integrator: accuracy against an independent explicit integrator and against itself
//! on a much finer step, convergence order, determinism.

mod common;

use common::*;
use usm_core::dynamics::{accelerations, DynamicsWorkspace};
use usm_core::{Scenario, Simulation, State};

/// Max position and angle difference between two runs of `steps` steps.
fn compare(a: &mut Simulation, b: &mut Simulation, steps: usize) -> (f64, f64) {
    let (mut dp, mut da) = (0.0f64, 0.0f64);
    for _ in 0..steps {
        a.step().unwrap();
        b.step().unwrap();
        let (sa, sb) = (a.state(), b.state());
        dp = dp.max((sa.p_cm[0] - sb.p_cm[0]).hypot(sa.p_cm[1] - sb.p_cm[1]));
        for (x, y) in sa.psi.iter().zip(&sb.psi) {
            da = da.max((x - y).abs());
        }
    }
    (dp, da)
}

fn sim_with_substeps(s: &Scenario, substeps: u32) -> Simulation {
    let mut sim = Simulation::new(s).unwrap();
    sim.set_substeps(substeps);
    sim
}

#[test]
fn production_step_agrees_with_a_32x_finer_step_over_60_s() {
    // The trajectories will be compared with an independent implementation within 1e-3 m
    // and 1e-3 rad over 60 s; our own integration error must be far below that.
    let mut fast_gait: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(scenario_path("eel-gait.json")).unwrap()).unwrap();
    fast_gait["links"]["count"] = 16.into();
    fast_gait["control"]["gait"]["amplitude"] = 0.8.into();
    fast_gait["control"]["gait"]["frequency_hz"] = 2.0.into();
    let fast_gait = Scenario::from_json(&fast_gait.to_string()).unwrap();
    let cases = ["paper-case-1.json", "paper-case-4.json", "eel-gait.json", "open-loop-current.json"]
        .into_iter()
        .map(|n| (n, load_scenario(n)))
        .chain([("fast gait (16 links, 0.8 rad, 2 Hz)", fast_gait)]);
    for (name, s) in cases {
        let mut prod = Simulation::new(&s).unwrap();
        let mut fine = sim_with_substeps(&s, 32 * prod.substeps());
        let (dp, da) = compare(&mut prod, &mut fine, 6000);
        eprintln!("{name}: max |dp| {dp:.3e} m, max |dpsi| {da:.3e} rad");
        assert!(dp < 5e-5 && da < 5e-5, "{name}: {dp:e} m, {da:e} rad");
    }
}

/// Classical RK4 on the same right-hand side with a step small enough for the stiff
/// servo (|lambda h| < 1): an integrator that shares nothing with ROS34PW2.
fn rk4_run(s: &Scenario, seconds: f64, h: f64) -> State {
    let mut sim = Simulation::new(s).unwrap();
    let model = sim.model().clone();
    let n = model.link_count();
    let mut ws = DynamicsWorkspace::new(&model);
    let per_step = (1.0 / (f64::from(s.rates.step_hz) * h)).round() as usize;
    let steps = (seconds * f64::from(s.rates.step_hz)).round() as usize;
    let dim = 2 * (n + 2);
    let mut y = vec![0.0; dim];
    let deriv = |t: f64, y: &[f64], out: &mut [f64], ws: &mut DynamicsWorkspace, act: &usm_core::Actuation| {
        let (x, v) = y.split_at(n + 2);
        let (ox, ov) = out.split_at_mut(n + 2);
        ox.copy_from_slice(v);
        let pdd = accelerations(
            &model,
            t,
            &x[..n],
            [x[n], x[n + 1]],
            &v[..n],
            [v[n], v[n + 1]],
            &act.effector_forces_n,
            &act.joints,
            ws,
            &mut ov[..n],
        )
        .unwrap();
        ov[n] = pdd[0];
        ov[n + 1] = pdd[1];
    };
    let (mut k1, mut k2, mut k3, mut k4, mut tmp) =
        (vec![0.0; dim], vec![0.0; dim], vec![0.0; dim], vec![0.0; dim], vec![0.0; dim]);
    for step in 0..steps {
        let st = sim.state().clone();
        y[..n].copy_from_slice(&st.psi);
        y[n..n + 2].copy_from_slice(&st.p_cm);
        y[n + 2..2 * n + 2].copy_from_slice(&st.psi_dot);
        y[2 * n + 2..].copy_from_slice(&st.p_cm_dot);
        let act = sim.control().actuation.clone();
        let t0 = step as f64 / f64::from(s.rates.step_hz);
        for k in 0..per_step {
            let t = t0 + k as f64 * h;
            deriv(t, &y, &mut k1, &mut ws, &act);
            for d in 0..dim {
                tmp[d] = y[d] + 0.5 * h * k1[d];
            }
            deriv(t + 0.5 * h, &tmp, &mut k2, &mut ws, &act);
            for d in 0..dim {
                tmp[d] = y[d] + 0.5 * h * k2[d];
            }
            deriv(t + 0.5 * h, &tmp, &mut k3, &mut ws, &act);
            for d in 0..dim {
                tmp[d] = y[d] + h * k3[d];
            }
            deriv(t + h, &tmp, &mut k4, &mut ws, &act);
            for d in 0..dim {
                y[d] += h / 6.0 * (k1[d] + 2.0 * k2[d] + 2.0 * k3[d] + k4[d]);
            }
        }
        let new = State {
            step: st.step + 1,
            psi: y[..n].to_vec(),
            p_cm: [y[n], y[n + 1]],
            psi_dot: y[n + 2..2 * n + 2].to_vec(),
            p_cm_dot: [y[2 * n + 2], y[2 * n + 3]],
        };
        sim.set_state(new);
    }
    sim.state().clone()
}

#[test]
fn production_step_agrees_with_explicit_rk4_at_microsecond_steps() {
    for (name, seconds) in [("paper-case-1.json", 4.0), ("eel-gait.json", 4.0), ("open-loop-current.json", 4.0)] {
        let s = load_scenario(name);
        let reference = rk4_run(&s, seconds, 1e-5);
        let mut sim = Simulation::new(&s).unwrap();
        for _ in 0..(seconds * 100.0) as usize {
            sim.step().unwrap();
        }
        let st = sim.state();
        let dp = (st.p_cm[0] - reference.p_cm[0]).hypot(st.p_cm[1] - reference.p_cm[1]);
        let da = st.psi.iter().zip(&reference.psi).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        eprintln!("{name}: vs RK4 |dp| {dp:.3e} m, |dpsi| {da:.3e} rad");
        assert!(dp < 1e-5 && da < 1e-5, "{name}: {dp:e} m, {da:e} rad");
    }
}

#[test]
fn convergence_is_third_order() {
    // Error against a very fine solution after 2 s of the gait (smooth, time-dependent,
    // stiff servo): halving the step must cut it by about 2^3.
    let s = load_scenario("eel-gait.json");
    let run = |sub: u32| {
        let mut sim = sim_with_substeps(&s, sub);
        for _ in 0..200 {
            sim.step().unwrap();
        }
        sim.state().clone()
    };
    let reference = run(256);
    let err = |st: &State| st.psi.iter().zip(&reference.psi).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    let e: Vec<f64> = [1u32, 2, 4, 8].iter().map(|&k| err(&run(k))).collect();
    eprintln!("errors for 1, 2, 4, 8 substeps: {e:?}");
    for w in e.windows(2) {
        let order = (w[0] / w[1]).log2();
        assert!(order > 2.4, "observed order {order} ({e:?})");
    }
}

#[test]
fn same_scenario_gives_bit_identical_states() {
    for name in ["paper-case-1.json", "open-loop-current.json"] {
        let s = load_scenario(name);
        let mut a = Simulation::new(&s).unwrap();
        let mut b = Simulation::new(&s).unwrap();
        for _ in 0..1000 {
            a.step().unwrap();
            b.step().unwrap();
            assert_eq!(a.state(), b.state());
            assert_eq!(a.control(), b.control());
        }
        // Bitwise, not just ==: (-0.0 == 0.0).
        let bits = |st: &State| st.psi.iter().chain(&st.psi_dot).map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(a.state()), bits(b.state()));
    }
}

#[test]
fn a_diverging_state_is_reported_not_unwound() {
    let s = load_scenario("paper-case-1.json");
    let mut sim = Simulation::new(&s).unwrap();
    let mut st = sim.state().clone();
    st.psi_dot[3] = f64::NAN;
    sim.set_state(st.clone());
    let err = sim.step();
    assert!(err.is_err(), "{err:?}");
    // The state is untouched by the failed step.
    assert_eq!(sim.state().step, 0);
    let mut st2 = st;
    st2.psi_dot[3] = 1e300;
    sim.set_state(st2);
    assert!(sim.step().is_err());
}

#[test]
fn the_embedded_error_estimate_is_of_the_embedded_methods_order() {
    // The estimate is y3 - y2 of one substep: the local error of the second-order embedded
    // solution, O(h^3). From the same mid-gait state, halving h must cut it by about 8.
    let s = load_scenario("eel-gait.json");
    let mut sim = Simulation::new(&s).unwrap();
    for _ in 0..100 {
        sim.step().unwrap();
    }
    let model = sim.model().clone();
    let st = sim.state().clone();
    let y0: Vec<f64> = st.psi.iter().chain(&st.p_cm).chain(&st.psi_dot).chain(&st.p_cm_dot).copied().collect();
    let a = sim.control().actuation.clone();
    let estimate = |h: f64| {
        let mut integ = usm_core::integrator::Integrator::new(&model);
        let mut y = y0.clone();
        integ.advance(&model, &mut y, sim.time_s(), h, 1, &a.effector_forces_n, &a.joints).unwrap()
    };
    let e: Vec<f64> = [4e-3, 2e-3, 1e-3].iter().map(|&h| estimate(h)).collect();
    for w in e.windows(2) {
        let order = (w[0] / w[1]).log2();
        assert!((2.5..3.6).contains(&order), "estimate order {order} ({e:?})");
    }
}

#[test]
fn steps_are_refined_where_the_error_estimate_asks_and_only_there() {
    // Paper case 1 starts with a sharp turn (large joint setpoint jumps): the first steps
    // are refined; the calm cruise later takes one 10 ms substep.
    let s = load_scenario("paper-case-1.json");
    let mut sim = Simulation::new(&s).unwrap();
    let mut fine = sim_with_substeps(&s, 64);
    sim.step().unwrap();
    fine.step().unwrap();
    assert!(sim.last_substeps() >= 2, "first step took {}", sim.last_substeps());
    let mut counts = [0u32; 4];
    let mut dpsi = 0.0f64;
    for _ in 1..6000 {
        sim.step().unwrap();
        fine.step().unwrap();
        counts[sim.last_substeps().trailing_zeros().min(3) as usize] += 1;
        for (x, y) in sim.state().psi.iter().zip(&fine.state().psi) {
            dpsi = dpsi.max((x - y).abs());
        }
    }
    eprintln!("steps with 1, 2, 4, 8 substeps: {counts:?}; max |dpsi| {dpsi:.3e} rad");
    assert!(counts[0] > 5000, "{counts:?}");
    assert!(dpsi < 5e-6, "{dpsi:e}");
    // A fixed substep count switches the refinement off.
    let mut fixed = sim_with_substeps(&s, 1);
    fixed.step().unwrap();
    assert_eq!(fixed.last_substeps(), 1);
}
