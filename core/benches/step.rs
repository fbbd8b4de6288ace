//! One 10 ms step (servo and allocation included) of paper case 1, and of the same robot
//! scaled to n = 8 ... 128 links.
//!
//! cargo bench -p usm-core --bench step

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use usm_core::{Scenario, Simulation};

fn paper_case_1() -> Scenario {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/paper-case-1.json");
    let text = std::fs::read_to_string(path).unwrap_or_default();
    Scenario::from_json(&text).unwrap_or_else(|e| panic!("paper-case-1.json: {e}"))
}

/// Paper case 1 with n links: effectors at the same relative places, lookahead 2 l n.
fn scaled(n: usize) -> Scenario {
    let mut s = paper_case_1();
    if let usm_core::scenario::LinksSpec::Uniform(u) = &mut s.links {
        u.count = n;
    }
    let at = |frac: f64| ((frac * n as f64).round() as usize).clamp(1, n);
    s.effectors[1].link = at(3.0 / 16.0);
    s.effectors[2].link = at(14.0 / 16.0);
    if let Some(g) = &mut s.control.guidance {
        g.lookahead = 0.14 * n as f64;
    }
    s
}

fn bench(c: &mut Criterion) {
    let s = paper_case_1();
    let mut sim = Simulation::new(&s).unwrap_or_else(|e| panic!("{e}"));
    // Warm up into the turning phase, where the servo transient is busiest.
    for _ in 0..200 {
        let _ = sim.step();
    }
    let start = sim.clone();
    {
        let mut probe = start.clone();
        let rhs0 = probe.rhs_evaluations();
        for _ in 0..100 {
            let _ = probe.step();
        }
        println!("rhs evaluations per step: {:.2}", (probe.rhs_evaluations() - rhs0) as f64 / 100.0);
    }
    c.bench_function("paper_case_1_step_n16", |b| {
        b.iter(|| {
            if sim.step().is_err() || sim.state().step > 5000 {
                sim = start.clone();
            }
        })
    });

    let mut group = c.benchmark_group("step_vs_links");
    for n in [8usize, 16, 32, 64, 128] {
        let s = scaled(n);
        let mut sim = Simulation::new(&s).unwrap_or_else(|e| panic!("n = {n}: {e}"));
        for _ in 0..100 {
            let _ = sim.step();
        }
        let start = sim.clone();
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| {
                if sim.step().is_err() || sim.state().step > 3000 {
                    sim = start.clone();
                }
            })
        });
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(50).measurement_time(std::time::Duration::from_secs(4));
    targets = bench
}
criterion_main!(benches);
