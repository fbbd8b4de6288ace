#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Physics truths checked by independent means.

mod common;

use common::*;
use nalgebra::{DMatrix, DVector};
use rand::Rng;
use usm_core::allocation::{allocate, allocation_matrix, symmetric_eigenvalues, wrench, AllocationMethod};
use usm_core::dynamics::{accelerations, DynamicsWorkspace, JointDrive};
use usm_core::hydro::HydroCoeffs;
use usm_core::kinematics::{positions_via_k, velocities_via_k, LinkFrames};
use usm_core::model::{Effector, Link, Model};
use usm_core::paper;

/// Maximal coordinates: each link a free rigid body (x, y, psi) with its own Newton-Euler
/// laws and force laws written out here from the paper's per-link statements ((8)-(13),
/// (16), (20)), the joints (3) as constraints with Lagrange multipliers, solved as one
/// dense KKT system by LU. Shares no code with the crate's dynamics.
fn kkt_accelerations(
    model: &Model,
    psi: &[f64],
    p_cm: [f64; 2],
    psi_dot: &[f64],
    p_cm_dot: [f64; 2],
    forces: &[f64],
    torques: &[f64],
) -> (Vec<f64>, [f64; 2]) {
    let n = model.links.len();
    let mt: f64 = model.links.iter().map(|l| l.mass_kg).sum();
    // Link centres and velocities: walk the joints from the tail, then shift to the CM.
    let mut pos = vec![[0.0f64; 2]; n];
    let mut vel = vec![[0.0f64; 2]; n];
    for i in 1..n {
        let (la, lb) = (model.links[i - 1].half_length_m, model.links[i].half_length_m);
        pos[i][0] = pos[i - 1][0] + la * psi[i - 1].cos() + lb * psi[i].cos();
        pos[i][1] = pos[i - 1][1] + la * psi[i - 1].sin() + lb * psi[i].sin();
        vel[i][0] = vel[i - 1][0] - la * psi[i - 1].sin() * psi_dot[i - 1] - lb * psi[i].sin() * psi_dot[i];
        vel[i][1] = vel[i - 1][1] + la * psi[i - 1].cos() * psi_dot[i - 1] + lb * psi[i].cos() * psi_dot[i];
    }
    let mut cm = [0.0; 2];
    let mut cmv = [0.0; 2];
    for i in 0..n {
        for d in 0..2 {
            cm[d] += model.links[i].mass_kg * pos[i][d] / mt;
            cmv[d] += model.links[i].mass_kg * vel[i][d] / mt;
        }
    }
    for i in 0..n {
        for d in 0..2 {
            pos[i][d] += p_cm[d] - cm[d];
            vel[i][d] += p_cm_dot[d] - cmv[d];
        }
    }
    let dim = 3 * n + 2 * (n - 1);
    let mut a = DMatrix::<f64>::zeros(dim, dim);
    let mut b = DVector::<f64>::zeros(dim);
    let [cx, cy] = model.current_mps;
    for i in 0..n {
        let link = &model.links[i];
        let h = &link.hydro;
        let (s, c) = psi[i].sin_cos();
        // Added mass (8): f_A = -mu [s^2, -sc; -sc, c^2] a - mu [-sc, -s^2; c^2, sc] V psi_dot.
        a[(3 * i, 3 * i)] = link.mass_kg + h.mu * s * s;
        a[(3 * i, 3 * i + 1)] = -h.mu * s * c;
        a[(3 * i + 1, 3 * i)] = -h.mu * s * c;
        a[(3 * i + 1, 3 * i + 1)] = link.mass_kg + h.mu * c * c;
        a[(3 * i + 2, 3 * i + 2)] = link.inertia_kgm2 + h.lambda1;
        let fa = [-h.mu * (-s * c * cx - s * s * cy) * psi_dot[i], -h.mu * (c * c * cx + s * c * cy) * psi_dot[i]];
        // Drag (9)-(11), link frame then R(psi).
        let vr = [vel[i][0] - cx, vel[i][1] - cy];
        let vrx = c * vr[0] + s * vr[1];
        let vry = -s * vr[0] + c * vr[1];
        let flx = -h.ct_lin * vrx - h.ct * vrx.abs() * vrx;
        let fly = -h.cn_lin * vry - h.cn * vry.abs() * vry;
        let fd = [c * flx - s * fly, s * flx + c * fly];
        b[3 * i] = fa[0] + fd[0];
        b[3 * i + 1] = fa[1] + fd[1];
        // (12) without lambda_1 (on the left), joint torques +u_i, -u_{i-1}.
        let mut tq = -h.lambda2 * psi_dot[i] - h.lambda3 * psi_dot[i] * psi_dot[i].abs();
        if i < n - 1 {
            tq += torques[i];
        }
        if i > 0 {
            tq -= torques[i - 1];
        }
        b[3 * i + 2] = tq;
    }
    for (e, f) in model.effectors.iter().zip(forces) {
        b[3 * e.link] += f * (psi[e.link] + e.angle_rad).cos();
        b[3 * e.link + 1] += f * (psi[e.link] + e.angle_rad).sin();
    }
    // Constraint g_j = x_j + l_j t_j + l_{j+1} t_{j+1} - x_{j+1} = 0: rows G, and
    // G qdd = l_j t_j psid_j^2 + l_{j+1} t_{j+1} psid_{j+1}^2. M qdd - G^T lambda = F.
    for j in 0..n - 1 {
        let row = 3 * n + 2 * j;
        let (la, lb) = (model.links[j].half_length_m, model.links[j + 1].half_length_m);
        let (sa, ca) = psi[j].sin_cos();
        let (sb, cb) = psi[j + 1].sin_cos();
        let g: [(usize, [f64; 2]); 4] = [
            (3 * j, [1.0, 0.0]),
            (3 * j + 1, [0.0, 1.0]),
            (3 * j + 2, [-la * sa, la * ca]),
            (3 * j + 5, [-lb * sb, lb * cb]),
        ];
        for (col, v) in g {
            for d in 0..2 {
                a[(row + d, col)] += v[d];
                a[(col, row + d)] -= v[d];
            }
        }
        for d in 0..2 {
            a[(row + d, 3 * (j + 1) + d)] -= 1.0;
            a[(3 * (j + 1) + d, row + d)] += 1.0;
        }
        let wa = la * psi_dot[j] * psi_dot[j];
        let wb = lb * psi_dot[j + 1] * psi_dot[j + 1];
        b[row] = wa * ca + wb * cb;
        b[row + 1] = wa * sa + wb * sb;
    }
    let x = a.lu().solve(&b).unwrap();
    let psi_ddot = (0..n).map(|i| x[3 * i + 2]).collect();
    let mut p_ddot = [0.0; 2];
    for i in 0..n {
        for d in 0..2 {
            p_ddot[d] += model.links[i].mass_kg * x[3 * i + d] / mt;
        }
    }
    (psi_ddot, p_ddot)
}

fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
    let den: f64 = b.iter().map(|y| y * y).sum::<f64>().sqrt();
    num / den.max(1e-300)
}

#[test]
fn three_formulations_agree_at_random_states() {
    let mut rng = rng(7);
    for trial in 0..40 {
        let n = [2, 3, 5, 9, 16, 31][trial % 6];
        let r = rng.random_range(0..6);
        let current = [rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5)];
        let model = random_model(&mut rng, n, r, current);
        let psi = random_vec(&mut rng, n, -3.0, 3.0);
        let psi_dot = random_vec(&mut rng, n, -2.0, 2.0);
        let p = [rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0)];
        let pd = [rng.random_range(-0.8..0.8), rng.random_range(-0.8..0.8)];
        let forces = random_vec(&mut rng, r, -5.0, 5.0);
        let torques = random_vec(&mut rng, n - 1, -0.5, 0.5);
        let drive = JointDrive::Torque(torques.clone());

        let mut ws = DynamicsWorkspace::new(&model);
        let mut fast = vec![0.0; n];
        let fast_p = accelerations(&model, 0.0, &psi, p, &psi_dot, pd, &forces, &drive, &mut ws, &mut fast).unwrap();
        let (kkt, kkt_p) = kkt_accelerations(&model, &psi, p, &psi_dot, pd, &forces, &torques);
        let (pap, pap_p) = paper::accelerations(&model, 0.0, &psi, &psi_dot, pd, &forces, &drive).unwrap();

        let all = |a: &[f64], p: [f64; 2]| {
            let mut v = a.to_vec();
            v.extend_from_slice(&p);
            v
        };
        let (f, k, pp) = (all(&fast, fast_p), all(&kkt, kkt_p), all(&pap, pap_p));
        assert!(rel_err(&f, &k) < 1e-9, "trial {trial} n={n}: O(n) vs KKT {}", rel_err(&f, &k));
        assert!(rel_err(&pp, &k) < 1e-9, "trial {trial} n={n}: paper (18)+(22) vs KKT {}", rel_err(&pp, &k));
    }
}

#[test]
fn servo_drive_matches_equivalent_torques() {
    let mut rng = rng(11);
    let n = 12;
    let model = random_model(&mut rng, n, 3, [0.1, 0.0]);
    let psi = random_vec(&mut rng, n, -1.0, 1.0);
    let psi_dot = random_vec(&mut rng, n, -1.0, 1.0);
    let q_ref = random_vec(&mut rng, n - 1, -0.3, 0.3);
    let servo = JointDrive::Servo { q_ref: q_ref.clone(), kp: 20.0, kd: 10.0 };
    let u: Vec<f64> =
        (0..n - 1).map(|j| 20.0 * (q_ref[j] - (psi[j] - psi[j + 1])) - 10.0 * (psi_dot[j] - psi_dot[j + 1])).collect();
    let mut ws = DynamicsWorkspace::new(&model);
    let mut a1 = vec![0.0; n];
    let mut a2 = vec![0.0; n];
    let forces = [1.0, -0.5, 0.3];
    let p1 =
        accelerations(&model, 0.0, &psi, [0.0; 2], &psi_dot, [0.1, 0.0], &forces, &servo, &mut ws, &mut a1).unwrap();
    let p2 = accelerations(
        &model,
        0.0,
        &psi,
        [0.0; 2],
        &psi_dot,
        [0.1, 0.0],
        &forces,
        &JointDrive::Torque(u),
        &mut ws,
        &mut a2,
    )
    .unwrap();
    assert_eq!(a1, a2);
    assert_eq!(p1, p2);
}

#[test]
fn kinematics_match_the_k_form_and_the_constraints() {
    let mut rng = rng(3);
    for n in [2, 4, 16, 40] {
        let model = random_model(&mut rng, n, 0, [0.0; 2]);
        let psi = random_vec(&mut rng, n, -3.0, 3.0);
        let psi_dot = random_vec(&mut rng, n, -2.0, 2.0);
        let p = [1.5, -2.0];
        let pd = [0.3, 0.1];
        let mut frames = LinkFrames::with_links(n);
        frames.update(&model, &psi, p, &psi_dot, pd);
        let pos_k = positions_via_k(&model, &psi, p);
        let vel_k = velocities_via_k(&model, &psi, &psi_dot, pd);
        for i in 0..n {
            for d in 0..2 {
                assert!((frames.position_m[i][d] - pos_k[i][d]).abs() < 1e-12);
                assert!((frames.velocity_mps[i][d] - vel_k[i][d]).abs() < 1e-12);
            }
        }
        // (3): the head of link i is the tail of link i+1; (1): the CM is p.
        let mut cm = [0.0; 2];
        for i in 0..n {
            let l = &model.links[i];
            if i + 1 < n {
                let l2 = &model.links[i + 1];
                for (d, trig) in [(0usize, f64::cos as fn(f64) -> f64), (1, f64::sin)] {
                    let head = pos_k[i][d] + l.half_length_m * trig(psi[i]);
                    let tail = pos_k[i + 1][d] - l2.half_length_m * trig(psi[i + 1]);
                    assert!((head - tail).abs() < 1e-12);
                }
            }
            cm[0] += model.mass_fraction[i] * pos_k[i][0];
            cm[1] += model.mass_fraction[i] * pos_k[i][1];
        }
        assert!((cm[0] - p[0]).abs() < 1e-12 && (cm[1] - p[1]).abs() < 1e-12);
    }
}

#[test]
fn allocation_matrix_equals_direct_wrench_and_eq_27() {
    let mut rng = rng(5);
    for _ in 0..20 {
        let n = rng.random_range(3..20);
        let r = rng.random_range(1..7);
        let model = random_model(&mut rng, n, r, [0.0; 2]);
        let psi = random_vec(&mut rng, n, -3.0, 3.0);
        let p = [rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0)];
        let f = random_vec(&mut rng, r, -4.0, 4.0);
        let mut frames = LinkFrames::with_links(n);
        frames.update(&model, &psi, p, &vec![0.0; n], [0.0; 2]);
        let mut t = vec![0.0; 3 * r];
        allocation_matrix(&model, &psi, &frames, p, &mut t);
        let w = wrench(&t, &f);
        // Directly: sum of forces and sum of r x f about the CM from positions by (4).
        let pos = positions_via_k(&model, &psi, p);
        let mut direct = [0.0; 3];
        for (e, &fk) in model.effectors.iter().zip(&f) {
            let dir = [(psi[e.link] + e.angle_rad).cos(), (psi[e.link] + e.angle_rad).sin()];
            let arm = [pos[e.link][0] - p[0], pos[e.link][1] - p[1]];
            direct[0] += fk * dir[0];
            direct[1] += fk * dir[1];
            direct[2] += arm[0] * fk * dir[1] - arm[1] * fk * dir[0];
        }
        // (27): third row e^T S K B_X^T - e^T C K B_Y^T.
        let mut row3 = 0.0;
        for (k, e) in model.effectors.iter().enumerate() {
            let (mut sk, mut ck) = (0.0, 0.0);
            for j in 0..n {
                sk += psi[j].sin() * model.k_at(j, e.link);
                ck += psi[j].cos() * model.k_at(j, e.link);
            }
            row3 += (sk * (psi[e.link] + e.angle_rad).cos() - ck * (psi[e.link] + e.angle_rad).sin()) * f[k];
        }
        for d in 0..3 {
            assert!((w[d] - direct[d]).abs() < 1e-12, "{w:?} vs {direct:?}");
        }
        assert!((w[2] - row3).abs() < 1e-12);
    }
}

#[test]
fn allocation_reproduces_the_wrench_and_is_minimum_norm() {
    let mut rng = rng(9);
    for _ in 0..50 {
        let n = 16;
        let r = rng.random_range(3..8);
        let model = random_model(&mut rng, n, r, [0.0; 2]);
        let psi = random_vec(&mut rng, n, -0.5, 0.5);
        let mut frames = LinkFrames::with_links(n);
        frames.update(&model, &psi, [0.0; 2], &vec![0.0; n], [0.0; 2]);
        let mut t = vec![0.0; 3 * r];
        allocation_matrix(&model, &psi, &frames, [0.0; 2], &mut t);
        let weights = random_vec(&mut rng, r, 0.5, 2.0);
        let tau = [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0), rng.random_range(-0.5..0.5)];
        let a = allocate(&model, &t, &weights, tau);
        if a.method != AllocationMethod::MinimumNorm {
            continue;
        }
        for d in 0..3 {
            assert!((a.achieved[d] - tau[d]).abs() < 1e-8 * (1.0 + a.condition), "{a:?}");
        }
        // Minimum weighted norm: any null-space perturbation increases f^T W f.
        // Null-space directions of T: d - T^T (T T^T)^-1 T d for random d.
        let tm = DMatrix::from_row_slice(3, r, &t);
        let ttt = (&tm * tm.transpose()).try_inverse().unwrap();
        let cost = |f: &[f64]| f.iter().zip(&weights).map(|(x, w)| w * x * x).sum::<f64>();
        let base = cost(&a.forces_n);
        for _ in 0..5 {
            let d = DVector::from_vec(random_vec(&mut rng, r, -1.0, 1.0));
            let null = &d - tm.transpose() * (&ttt * (&tm * &d));
            let dir: Vec<f64> = null.iter().copied().collect();
            let perturbed: Vec<f64> = a.forces_n.iter().zip(&dir).map(|(f, d)| f + 1e-3 * d).collect();
            let w2 = wrench(&t, &perturbed);
            assert!((w2[0] - a.achieved[0]).abs() < 1e-9);
            assert!(cost(&perturbed) >= base - 1e-12);
        }
    }
}

#[test]
fn allocation_stays_finite_when_singular() {
    // Three effectors all pushing along the same axis through links on a straight body:
    // T has rank 1 and T W^-1 T^T is singular.
    let fluid = paper_fluid();
    let links: Vec<Link> = (0..6)
        .map(|_| Link {
            half_length_m: 0.07,
            mass_kg: 0.66,
            inertia_kgm2: 1e-3,
            hydro: HydroCoeffs::for_link(0.07, 0.03, 0.05, &fluid),
        })
        .collect();
    let effectors = (0..3).map(|k| Effector { link: k * 2, angle_rad: 0.0, max_force_n: Some(2.0) }).collect();
    let model = Model::new(links, effectors, [0.0; 2]);
    let psi = vec![0.0; 6];
    let mut frames = LinkFrames::with_links(6);
    frames.update(&model, &psi, [0.0; 2], &[0.0; 6], [0.0; 2]);
    let mut t = vec![0.0; 9];
    allocation_matrix(&model, &psi, &frames, [0.0; 2], &mut t);
    let a = allocate(&model, &t, &[1.0; 3], [1.0, 1.0, 0.3]);
    assert_eq!(a.method, AllocationMethod::Damped);
    assert!(a.condition > 1e8);
    assert!(a.forces_n.iter().all(|f| f.is_finite() && f.abs() <= 2.0));
    // The achievable part (F_x) is still delivered.
    assert!((a.achieved[0] - 1.0).abs() < 1e-6, "{a:?}");
    assert!(a.achieved.iter().all(|x| x.is_finite()));
    // All-zero T: zero forces, no NaN.
    let z = allocate(&model, &[0.0; 9], &[1.0; 3], [1.0, 1.0, 1.0]);
    assert!(z.forces_n.iter().all(|f| *f == 0.0));
}

#[test]
fn jacobi_eigenvalues() {
    let e = symmetric_eigenvalues([[2.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 5.0]]);
    assert!((e[0] - 1.0).abs() < 1e-14 && (e[1] - 3.0).abs() < 1e-14 && (e[2] - 5.0).abs() < 1e-14);
}

#[test]
fn hydrodynamic_coefficients_of_the_paper_link() {
    let h = HydroCoeffs::for_link(0.07, 0.03, 0.05, &paper_fluid());
    let close = |x: f64, y: f64| (x - y).abs() <= 5e-5 * y.abs();
    assert!(close(h.ct, 0.26389), "ct {}", h.ct);
    assert!(close(h.cn, 8.4), "cn {}", h.cn);
    assert!(close(h.mu, 0.39584), "mu {}", h.mu);
    assert!(close(h.lambda1, 2.2988e-7), "lambda1 {}", h.lambda1);
    assert!(close(h.lambda2, 4.3103e-4), "lambda2 {}", h.lambda2);
    assert!(close(h.lambda3, 2.2629e-5), "lambda3 {}", h.lambda3);
    let s = load_scenario("paper-case-1.json");
    let m = Model::from_scenario(&s);
    assert!(close(m.links[0].inertia_kgm2, 1.0775e-3));
    assert!(close(m.total_mass_kg, 10.555));
    // Neutral buoyancy: rho pi a b 2l = m.
    assert!((1000.0 * std::f64::consts::PI * 0.03 * 0.05 * 0.14 - 0.6597).abs() < 1e-4);
}

fn dry_model(rng: &mut rand::rngs::SmallRng, n: usize, r: usize) -> Model {
    let mut m = random_model(rng, n, r, [0.0; 2]);
    for l in &mut m.links {
        l.hydro = HydroCoeffs {
            ct: 0.0,
            cn: 0.0,
            ct_lin: 0.0,
            cn_lin: 0.0,
            mu: 0.0,
            lambda1: 0.0,
            lambda2: 0.0,
            lambda3: 0.0,
        };
    }
    m
}

#[test]
fn without_fluid_and_effectors_momentum_is_conserved() {
    // Internal joint torques (a servo tracking a moving gait) never move the CM and
    // conserve the total linear momentum; the angular momentum about the CM is conserved
    // too when the torques are internal.
    let mut rng = rng(21);
    let n = 10;
    let model = std::sync::Arc::new(dry_model(&mut rng, n, 0));
    let controller = usm_core::Controller {
        guidance: None,
        effectors: usm_core::control::EffectorSource::Zero,
        joints: usm_core::control::JointSource::Gait(usm_core::dynamics::Gait {
            amplitude_rad: 0.5,
            frequency_hz: 1.0,
            phase_offset_rad: 0.6,
            offset_rad: 0.0,
        }),
        servo: Some(usm_core::control::ServoGains { kp: 2.0, kd: 0.5 }),
    };
    let state = usm_core::State {
        step: 0,
        psi: random_vec(&mut rng, n, -0.5, 0.5),
        p_cm: [1.0, 2.0],
        psi_dot: vec![0.0; n],
        p_cm_dot: [0.2, -0.1],
    };
    let mut frames = LinkFrames::with_links(n);
    let angular_momentum = |s: &usm_core::State, frames: &mut LinkFrames| {
        frames.update(&model, &s.psi, s.p_cm, &s.psi_dot, s.p_cm_dot);
        (0..n)
            .map(|i| {
                let l = &model.links[i];
                let r = [frames.position_m[i][0] - s.p_cm[0], frames.position_m[i][1] - s.p_cm[1]];
                let v = [frames.velocity_mps[i][0] - s.p_cm_dot[0], frames.velocity_mps[i][1] - s.p_cm_dot[1]];
                l.mass_kg * (r[0] * v[1] - r[1] * v[0]) + l.inertia_kgm2 * s.psi_dot[i]
            })
            .sum::<f64>()
    };
    let l0 = angular_momentum(&state, &mut frames);
    let mut sim = usm_core::Simulation::from_parts(model.clone(), controller, 100, state);
    // Angular momentum is conserved only up to the integration error (order 3): a fine
    // step makes the check about the physics, not the step size.
    sim.set_substeps(16);
    let mut moved = 0.0f64;
    for _ in 0..300 {
        sim.step().unwrap();
        let s = sim.state();
        let t = sim.time_s();
        assert!((s.p_cm_dot[0] - 0.2).abs() < 1e-12 && (s.p_cm_dot[1] + 0.1).abs() < 1e-12);
        assert!((s.p_cm[0] - (1.0 + 0.2 * t)).abs() < 1e-10);
        assert!((s.p_cm[1] - (2.0 - 0.1 * t)).abs() < 1e-10);
        moved = moved.max(s.psi_dot.iter().fold(0.0f64, |a, b| a.max(b.abs())));
    }
    assert!(moved > 0.1, "the joints really moved");
    let l1 = angular_momentum(sim.state(), &mut frames);
    assert!((l1 - l0).abs() < 1e-6, "angular momentum {l0} -> {l1}");
}

#[test]
fn effector_force_accelerates_the_cm_by_newton() {
    // Dry robot: m_t p_ddot = sum of effector forces (17), whatever the joints do.
    let mut rng = rng(4);
    let n = 7;
    let model = dry_model(&mut rng, n, 3);
    let psi = random_vec(&mut rng, n, -1.0, 1.0);
    let psi_dot = random_vec(&mut rng, n, -1.0, 1.0);
    let forces = [1.0, -2.0, 0.5];
    let mut ws = DynamicsWorkspace::new(&model);
    let mut a = vec![0.0; n];
    let drive = JointDrive::Torque(random_vec(&mut rng, n - 1, -0.2, 0.2));
    let p = accelerations(&model, 0.0, &psi, [0.0; 2], &psi_dot, [0.0; 2], &forces, &drive, &mut ws, &mut a).unwrap();
    let mut sum = [0.0; 2];
    for (e, f) in model.effectors.iter().zip(forces) {
        sum[0] += f * (psi[e.link] + e.angle_rad).cos();
        sum[1] += f * (psi[e.link] + e.angle_rad).sin();
    }
    assert!((p[0] * model.total_mass_kg - sum[0]).abs() < 1e-12);
    assert!((p[1] * model.total_mass_kg - sum[1]).abs() < 1e-12);
}

#[test]
fn sideways_motion_is_damped_by_drag() {
    // Correction 2 of `docs/model.md`: drag opposes the relative velocity in every direction.
    let mut rng = rng(8);
    let model = random_model(&mut rng, 6, 0, [0.0; 2]);
    let mut ws = DynamicsWorkspace::new(&model);
    let mut a = vec![0.0; 6];
    for dir in [[0.0, 1.0], [1.0, 0.0], [-0.6, 0.8]] {
        let pd = [0.5 * dir[0], 0.5 * dir[1]];
        let p = accelerations(&model, 0.0, &[0.3; 6], [0.0; 2], &[0.0; 6], pd, &[], &JointDrive::Free, &mut ws, &mut a)
            .unwrap();
        assert!(p[0] * pd[0] + p[1] * pd[1] < 0.0, "drag must decelerate: {p:?} for {pd:?}");
    }
    // A current pushes a still robot along with it.
    let model = random_model(&mut rng, 6, 0, [0.3, 0.0]);
    let p =
        accelerations(&model, 0.0, &[1.2; 6], [0.0; 2], &[0.0; 6], [0.0; 2], &[], &JointDrive::Free, &mut ws, &mut a)
            .unwrap();
    assert!(p[0] > 0.0);
}

#[test]
fn constant_forces_saturate_like_allocated_ones() {
    let mut s = load_scenario("open-loop-current.json");
    s.control.effector_forces = Some(vec![5.0, 0.2, 0.15]);
    let sim = usm_core::Simulation::new(&s).unwrap();
    // Effector 1 has max_force 3 N.
    assert_eq!(sim.control().actuation.effector_forces_n, vec![3.0, 0.2, 0.15]);
}
