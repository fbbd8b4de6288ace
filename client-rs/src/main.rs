//! `usm`: the usm-sim command-line client.

/// println! that ends the program quietly when stdout is gone (`... | head`).
macro_rules! out {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        if writeln!(std::io::stdout(), $($t)*).is_err() {
            std::process::exit(0);
        }
    }};
}

use std::io::Write as _;
use std::time::Duration;

use clap::{Parser, Subcommand};
use usm_client::{remote, Client};

#[derive(Parser, Debug)]
#[command(name = "usm", version, about = "usm-sim client: list, watch, create, steer and control simulations")]
struct Cli {
    /// Zenoh endpoint of a usmd server (client mode; no router needed). Default
    /// tcp/127.0.0.1:7447, or with --zenoh-config the file's endpoints.
    #[arg(long, global = true, env = "USM_CONNECT")]
    connect: Vec<String>,
    /// A Zenoh config file (json5) used as it is (TLS, credentials, a router); --connect
    /// replaces its endpoints. TLS needs the `zenoh-tls` feature of usm-client.
    #[arg(long, global = true, env = "USM_ZENOH_CONFIG")]
    zenoh_config: Option<std::path::PathBuf>,
    /// REST address of a usmd server (for create and delete).
    #[arg(long, global = true, env = "USM_HTTP", default_value = "http://127.0.0.1:8080")]
    http: String,
    /// The token of a server started with --api-token: Zenoh credentials, and the REST bearer
    /// token (for create and delete).
    #[arg(long, global = true, env = "USM_API_TOKEN", hide_env_values = true)]
    api_token: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Simulations and servers alive on the bus.
    List,
    /// Live state of a simulation in the terminal.
    Watch {
        sim: String,
        /// Stop after this many seconds (default: until Ctrl-C).
        #[arg(long)]
        seconds: Option<f64>,
    },
    /// Create a simulation from a scenario file (REST).
    Create { scenario: std::path::PathBuf },
    /// Delete a simulation (REST).
    Delete { sim: String },
    /// Pause a simulation (Zenoh control).
    Pause { sim: String },
    /// Resume a paused simulation (Zenoh control).
    Resume { sim: String },
    /// Back to the initial state, commands cleared (Zenoh control).
    Reset { sim: String },
    /// Step a paused or lockstep simulation (Zenoh control).
    Step {
        sim: String,
        #[arg(default_value_t = 1)]
        steps: u32,
    },
    /// Print the states of a recording (MCAP) as JSON lines (exact numbers).
    Dump { recording: std::path::PathBuf },
    /// Run the paper's control stack here against a direct- or wrench-mode simulation.
    Control {
        sim: String,
        /// Control cycles to run.
        #[arg(long, default_value_t = 6000)]
        steps: u64,
    },
}

fn main() -> std::process::ExitCode {
    // Before any thread starts (see the function's documentation).
    usm_client::use_recommended_zenoh_runtime();
    let rt = match tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: {e}");
            return std::process::ExitCode::from(2);
        }
    };
    match rt.block_on(run(Cli::parse())) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

async fn run(cli: Cli) -> anyhow::Result<()> {
    if let Command::Dump { recording } = &cli.command {
        let (states, cut) = usm_client::recording::read_states(recording)?;
        let mut out = std::io::BufWriter::new(std::io::stdout().lock());
        for s in &states {
            let p = s.p_cm.unwrap_or_default();
            let v = s.p_cm_dot.unwrap_or_default();
            let line = serde_json::json!({
                "step": s.step, "time_s": s.time_s, "p_cm": [p.x, p.y], "p_cm_dot": [v.x, v.y],
                "psi": s.psi, "psi_dot": s.psi_dot, "effector_forces": s.effector_forces,
                "cross_track": s.cross_track, "heading_ref": s.heading_ref,
            });
            // A closed pipe (`| head`) ends the output quietly.
            if writeln!(out, "{line}").is_err() {
                return Ok(());
            }
        }
        let _ = out.flush();
        if cut {
            eprintln!("note: {} is cut short; its states up to the damage were printed", recording.display());
        }
        return Ok(());
    }
    let endpoints: Vec<&str> = cli.connect.iter().map(String::as_str).collect();
    let token = cli.api_token.as_deref().filter(|t| !t.is_empty());
    let endpoints =
        if endpoints.is_empty() && cli.zenoh_config.is_none() { vec!["tcp/127.0.0.1:7447"] } else { endpoints };
    let client = match (&cli.zenoh_config, token) {
        (Some(path), Some(t)) => {
            let mut c = zenoh::Config::from_file(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            if !endpoints.is_empty() {
                c.insert_json5("connect/endpoints", &serde_json::to_string(&endpoints)?)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            }
            Client::authenticate(&mut c, t)?;
            Client::connect_with_config(c).await?
        }
        (Some(path), None) => Client::connect_with_config_file(path, &endpoints).await?,
        (None, Some(t)) => Client::connect_with_token(&endpoints, t).await?,
        (None, None) => Client::connect(&endpoints).await?,
    }
    .with_http(&cli.http)
    .with_api_token(cli.api_token.as_deref().unwrap_or_default());
    match cli.command {
        Command::List => {
            for s in client.list_servers().await? {
                out!("server {s}");
            }
            for id in client.list_sims().await? {
                match client.info(&id).await {
                    Ok(i) => out!(
                        "{id:<24} {:<16} {:<8} {:<8} t = {:>9.2} s  steps {:>8}  rtf {:.3} (last 10 s {:.3})",
                        i.name,
                        i.mode,
                        i.clock,
                        i.time_s,
                        i.step,
                        i.measured_real_time_factor,
                        i.recent_real_time_factor
                    ),
                    Err(e) => out!("{id:<24} ({e})"),
                }
            }
        }
        Command::Watch { sim, seconds } => {
            // An unknown id is an error now, not a silent wait.
            client.info(&sim).await?;
            let mut states = client.subscribe_state(&sim).await?;
            // At most a day: `Instant + Duration` must not overflow on any number typed.
            let end = seconds.map(|s| {
                tokio::time::Instant::now() + Duration::try_from_secs_f64(s.min(86_400.0)).unwrap_or_default()
            });
            loop {
                let left =
                    end.map_or(Duration::from_secs(3600), |e| e.saturating_duration_since(tokio::time::Instant::now()));
                if left.is_zero() {
                    break;
                }
                let Some(s) = states.recv_timeout(left.min(Duration::from_secs(5))).await else {
                    if end.is_none_or(|e| tokio::time::Instant::now() < e) {
                        eprintln!("(no state from {sim} for 5 s)");
                        continue;
                    }
                    break;
                };
                let p = s.p_cm.unwrap_or_default();
                out!(
                    "step {:>7}  t {:>8.2} s  p_CM ({:+.3}, {:+.3}) m  heading {:+.3} rad  e {:+.4} m  f {:?}",
                    s.step,
                    s.time_s,
                    p.x,
                    p.y,
                    s.psi.last().copied().unwrap_or_default(),
                    s.cross_track,
                    s.effector_forces.iter().map(|f| (f * 1000.0).round() / 1000.0).collect::<Vec<_>>()
                );
            }
        }
        Command::Create { scenario } => {
            let text =
                std::fs::read_to_string(&scenario).map_err(|e| anyhow::anyhow!("{}: {e}", scenario.display()))?;
            let c = client.create(&text).await?;
            out!("{}", c.id);
        }
        Command::Delete { sim } => client.delete(&sim).await?,
        Command::Dump { .. } => {}
        Command::Pause { sim } => print_info(&client.pause(&sim).await?),
        Command::Resume { sim } => print_info(&client.resume(&sim).await?),
        Command::Reset { sim } => print_info(&client.reset(&sim).await?),
        Command::Step { sim, steps } => print_info(&client.step(&sim, steps).await?),
        Command::Control { sim, steps } => {
            let r = remote::run(&client, &sim, steps, false).await?;
            out!(
                "{} control cycles, {} steps; command to next state p50 {:.0} us, p99 {:.0} us; state age when its command left p50 {:.0} us, p99 {:.0} us",
                r.round_trips_s.len(),
                r.steps,
                r.percentile_s(0.5) * 1e6,
                r.percentile_s(0.99) * 1e6,
                remote::quantile(&r.state_age_s, 0.5) * 1e6,
                remote::quantile(&r.state_age_s, 0.99) * 1e6
            );
        }
    }
    client.close().await;
    Ok(())
}

fn print_info(i: &usm_client::SimInfo) {
    out!("{} step {} t {:.2} s status {}", i.sim_id, i.step, i.time_s, usm_proto::vocab::status_name_of(i.status));
}
