#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The paper's section 4, case by case, and the CSV format of `usmd run`.

use usm_core::Scenario;
use usm_server::batch::{csv_header, run, Summary};

fn scenario(name: &str) -> Scenario {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios").join(name);
    Scenario::from_json(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn case(k: u32) -> Summary {
    let s = run(&scenario(&format!("paper-case-{k}.json")), None, None, false, None).unwrap();
    eprintln!("{s}\n");
    s
}

/// Lateral effectors are all but the tail one (effector 1).
fn max_lateral(s: &Summary) -> f64 {
    s.max_force_n[1..].iter().copied().fold(0.0, f64::max)
}

#[test]
fn section_4_claims() {
    let c: Vec<Summary> = (1..=4).map(case).collect();
    let (c1, c2, c3, c4) = (&c[0], &c[1], &c[2], &c[3]);
    // With joint heading control (cases 1, 3): the heading follows its reference and the
    // cross-track error falls below 0.05 m within the 60 s.
    for s in [c1, c3] {
        assert!(s.final_cross_track_m.abs() < 0.05, "{}: e(60) = {}", s.name, s.final_cross_track_m);
        assert!(s.final_heading_error_rad.abs() < 0.01, "{}", s.name);
        assert!(s.heading_settle_time_s.unwrap() < 10.0, "{}", s.name);
        assert!(s.settle_time_s.unwrap() < 45.0, "{}", s.name);
    }
    // Joint heading control converges faster (cases 1, 3 against 2, 4): in 2 and 4 the
    // error has not settled below 0.1 m within 60 s at all.
    let settle = |s: &Summary| s.settle_time_s.unwrap_or(f64::INFINITY);
    assert!(settle(c1) < settle(c2));
    assert!(settle(c3) < settle(c4));
    assert!(c2.final_cross_track_m.abs() > 0.1 && c4.final_cross_track_m.abs() > 0.1);
    // Configuration 2 (five effectors) needs smaller lateral effector forces than
    // configuration 1, with and without joint heading control.
    assert!(max_lateral(c3) < 0.7 * max_lateral(c1), "{} vs {}", max_lateral(c3), max_lateral(c1));
    assert!(max_lateral(c4) < 0.7 * max_lateral(c2), "{} vs {}", max_lateral(c4), max_lateral(c2));
    // The paper's remark on effort in the initial turn is NOT reproduced (docs/validation.md): over the
    // first 20 s the cases without joint heading control spend slightly less.
    let effort = |s: &Summary| s.effort_20s.iter().sum::<f64>();
    assert!(effort(c2) < effort(c1) && effort(c4) < effort(c3));
}

#[test]
fn csv_has_the_documented_columns_and_rows() {
    let s = scenario("paper-case-1.json");
    let mut out = Vec::new();
    let summary = run(&s, Some(0.5), Some(&mut out), false, None).unwrap();
    let text = String::from_utf8(out).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap();
    assert_eq!(header, csv_header(16, 3));
    assert!(header.starts_with("t,px,py,vx,vy,psi_1,"));
    assert!(header.ends_with(
        ",f_1,f_2,f_3,u_1,u_2,u_3,u_4,u_5,u_6,u_7,u_8,u_9,u_10,u_11,u_12,u_13,u_14,u_15,cross_track,heading_ref"
    ));
    let rows: Vec<Vec<f64>> = lines.map(|l| l.split(',').map(|x| x.parse().unwrap()).collect()).collect();
    // One row per step including t = 0: 50 steps -> 51 rows.
    assert_eq!(rows.len(), 51);
    assert_eq!(summary.steps, 50);
    let cols = 5 + 16 + 16 + 3 + 15 + 2;
    assert!(rows.iter().all(|r| r.len() == cols));
    for (k, r) in rows.iter().enumerate() {
        assert_eq!(r[0], k as f64 / 100.0);
    }
    // Row 0: the initial state and the first held command.
    assert_eq!(&rows[0][1..5], &[0.0, 3.0, 0.0, 0.0]);
    assert_eq!(rows[0][cols - 2], 3.0);
    assert!((rows[0][cols - 1] - (-(3.0f64 / 2.24).atan())).abs() < 1e-15);
    // Every number is written with 17 significant digits (exact round trip).
    let first_value = text.lines().nth(1).unwrap().split(',').nth(2).unwrap();
    assert_eq!(first_value, "3.0000000000000000e0");
}
