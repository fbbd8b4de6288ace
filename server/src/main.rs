//! `usmd`: the usm-sim service and batch runner.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "usmd", version, about = "usm-sim: underwater swimming manipulator simulation service")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Serve simulations over Zenoh and REST until SIGINT/SIGTERM.
    Serve(Box<usm_server::config::ServeArgs>),
    /// Run one scenario as a batch job and print a summary.
    Run {
        /// The scenario file (JSON, docs/scenario.md).
        scenario: PathBuf,
        /// Simulated seconds (default: the scenario's duration).
        #[arg(long)]
        duration: Option<f64>,
        /// Write the trajectory CSV here.
        #[arg(long)]
        csv: Option<PathBuf>,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Serve(args) => {
            tracing_subscriber::fmt()
                .with_env_filter(
                    tracing_subscriber::EnvFilter::try_from_default_env()
                        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn")),
                )
                .with_writer(std::io::stderr)
                .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
                .init();
            let config = usm_server::config::ServeConfig::resolve(*args)?;
            let rt = tokio::runtime::Builder::new_multi_thread().enable_all().worker_threads(2).build()?;
            rt.block_on(usm_server::serve::run(config, usm_server::serve::signal()))?;
            // Zenoh's runtime threads may linger; everything is flushed and closed by now.
            rt.shutdown_timeout(std::time::Duration::from_secs(2));
        }
        Command::Run { scenario, duration, csv, quiet } => {
            let text = std::fs::read_to_string(&scenario).with_context(|| format!("reading {}", scenario.display()))?;
            let scen = usm_core::Scenario::from_json(&text)
                .with_context(|| format!("invalid scenario {}", scenario.display()))?;
            if let Some(d) = duration {
                anyhow::ensure!(
                    d.is_finite() && d >= 0.0,
                    "--duration must be a finite number of seconds >= 0, got {d}"
                );
            }
            let mut writer = match &csv {
                Some(p) => Some(BufWriter::new(File::create(p).with_context(|| format!("creating {}", p.display()))?)),
                None => None,
            };
            let summary =
                usm_server::batch::run(&scen, duration, writer.as_mut().map(|w| w as &mut dyn Write), !quiet)?;
            if let Some(mut w) = writer {
                w.flush().context("writing the CSV")?;
            }
            println!("{summary}");
            if let Some(p) = csv {
                println!("csv                 {}", p.display());
            }
        }
    }
    Ok(())
}
