//! Print the state of every simulation on the bus: `watch_state [ENDPOINT] [SECONDS]`.
//!
//! cargo run --release -p usm-server --example watch_state -- tcp/127.0.0.1:7447 5

use std::time::{Duration, Instant};

use usm_proto::{v1, Message};
use zenoh::Wait;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let endpoint = args.next().unwrap_or_else(|| "tcp/127.0.0.1:7447".to_owned());
    let seconds: f64 = args.next().map_or(Ok(5.0), |s| s.parse())?;
    let mut c = zenoh::Config::default();
    let zerr = |e: zenoh::Error| anyhow::anyhow!("{e}");
    c.insert_json5("mode", "\"client\"").map_err(zerr)?;
    c.insert_json5("scouting/multicast/enabled", "false").map_err(zerr)?;
    c.insert_json5("connect/endpoints", &serde_json::to_string(&[&endpoint])?).map_err(zerr)?;
    let session = zenoh::open(c).wait().map_err(|e| anyhow::anyhow!("connecting to {endpoint}: {e}"))?;
    let sub = session.declare_subscriber("usm/v1/sims/*/state").wait().map_err(zerr)?;
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    while Instant::now() < end {
        let Ok(Some(sample)) = sub.recv_timeout(Duration::from_millis(200)) else { continue };
        let s = v1::State::decode(&*sample.payload().to_bytes())?;
        let p = s.p_cm.unwrap_or_default();
        println!(
            "{:<14} step {:>7} t {:>8.2} s  p_CM ({:+.3}, {:+.3}) m  e {:+.4} m  f {:?}",
            s.sim_id, s.step, s.time_s, p.x, p.y, s.cross_track, s.effector_forces
        );
    }
    Ok(())
}
