#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]
//! Test helpers: random non-uniform robots and the scenario files.

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use usm_core::hydro::{FluidConstants, HydroCoeffs};
use usm_core::model::{Effector, Link, Model};
use usm_core::Scenario;

pub fn rng(seed: u64) -> SmallRng {
    SmallRng::seed_from_u64(seed)
}

pub fn paper_fluid() -> FluidConstants {
    FluidConstants { density_kg_m3: 1000.0, cf: 0.03, cd: 2.0, ca: 1.0, cm: 1.0 }
}

/// A robot whose links all differ, with effectors in random places and a current.
pub fn random_model(rng: &mut SmallRng, n: usize, r: usize, current: [f64; 2]) -> Model {
    let fluid = paper_fluid();
    let links = (0..n)
        .map(|_| {
            let l = rng.random_range(0.04..0.12);
            let a = rng.random_range(0.02..0.05);
            let b = rng.random_range(0.03..0.07);
            let mut hydro = HydroCoeffs::for_link(l, a, b, &fluid);
            // Linear drag different from the nonlinear one, as a scenario may set it.
            hydro.ct_lin = rng.random_range(0.0..1.0);
            hydro.cn_lin = rng.random_range(0.0..5.0);
            let m = rng.random_range(0.3..1.5);
            Link { half_length_m: l, mass_kg: m, inertia_kgm2: m * l * l / 3.0 * rng.random_range(0.8..1.2), hydro }
        })
        .collect();
    let effectors = (0..r)
        .map(|_| Effector { link: rng.random_range(0..n), angle_rad: rng.random_range(-3.0..3.0), max_force_n: None })
        .collect();
    Model::new(links, effectors, current)
}

pub fn random_vec(rng: &mut SmallRng, len: usize, lo: f64, hi: f64) -> Vec<f64> {
    (0..len).map(|_| rng.random_range(lo..hi)).collect()
}

pub fn scenario_path(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("scenarios").join(name)
}

pub fn load_scenario(name: &str) -> Scenario {
    let text = std::fs::read_to_string(scenario_path(name)).unwrap();
    Scenario::from_json(&text).unwrap()
}
