//! Create a simulation over REST, watch its state, pause, step and resume it over Zenoh.
//!
//! With `usmd serve` running (defaults: REST 127.0.0.1:8080, Zenoh tcp/127.0.0.1:7447):
//! cargo run --release -p usm-client --example watch_and_steer

use std::time::Duration;

use usm_client::Client;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let client = Client::connect(&["tcp/127.0.0.1:7447"]).await?.with_http("http://127.0.0.1:8080");
    let scenario = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../scenarios/paper-case-1.json"))?;
    let id = client.create(&scenario).await?.id;
    println!("created {id}; simulations on the bus: {:?}", client.list_sims().await?);
    let mut states = client.subscribe_state(&id).await?;
    for _ in 0..5 {
        if let Some(s) = states.recv_timeout(Duration::from_secs(5)).await {
            let p = s.p_cm.unwrap_or_default();
            println!(
                "step {:>5}  t {:.2} s  p_CM ({:+.3}, {:+.3}) m  e {:+.4} m",
                s.step, s.time_s, p.x, p.y, s.cross_track
            );
        }
    }
    let info = client.pause(&id).await?;
    println!("paused at step {}", info.step);
    let info = client.step(&id, 10).await?;
    println!("stepped to {}", info.step);
    client.resume(&id).await?;
    client.delete(&id).await?;
    println!("deleted {id}");
    client.close().await;
    Ok(())
}
