//! Run paper case 1 for 60 s with the core alone.
//!
//! cargo run --release -p usm-core --example paper_case

use usm_core::{Scenario, Simulation};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../scenarios/paper-case-1.json");
    let text = std::fs::read_to_string(path)?;
    let scenario = Scenario::from_json(&text)?; // errors name the field: "effectors[2].link: ..."
    let mut sim = Simulation::new(&scenario)?;
    for _ in 0..6000 {
        sim.step()?; // guidance -> CM PD -> allocation -> joint law, held; integrate 10 ms
    }
    let c = sim.control();
    println!(
        "t = {:.2} s, cross-track {:.4} m, forces {:?} N",
        sim.time_s(),
        c.guidance.cross_track_m,
        c.actuation.effector_forces_n
    );
    Ok(())
}
