//! Run the paper's control stack in this process against a direct-mode, lockstep
//! simulation: LOS guidance, CM PD, allocation with T(psi), joint heading law, with the same
//! usm-core code the server runs. The states equal those of server mode bit for bit.
//!
//! With `usmd serve` running: cargo run --release -p usm-client --example remote_control

use usm_client::{remote, Client};

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let client = Client::connect(&["tcp/127.0.0.1:7447"]).await?.with_http("http://127.0.0.1:8080");
    let mut scenario: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../scenarios/paper-case-1.json"
    ))?)?;
    scenario["mode"] = "direct".into();
    scenario["clock"] = "lockstep".into();
    let id = client.create(&scenario.to_string()).await?.id;
    let report = remote::run(&client, &id, 1000, true).await?;
    let last = report.states.last().map(|s| (s.time_s, s.cross_track)).unwrap_or_default();
    println!(
        "{} steps under remote control: t = {:.2} s, cross-track {:+.4} m; command round trip p50 {:.0} us, p99 {:.0} us",
        report.steps,
        last.0,
        last.1,
        report.percentile_s(0.5) * 1e6,
        report.percentile_s(0.99) * 1e6
    );
    client.delete(&id).await?;
    client.close().await;
    Ok(())
}
