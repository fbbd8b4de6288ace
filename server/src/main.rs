//! `usmd`: the usm-sim service and batch runner.

/// println! that ends the program quietly when stdout is gone (`... | head`).
macro_rules! out {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        if writeln!(std::io::stdout(), $($t)*).is_err() {
            std::process::exit(0);
        }
    }};
}

/// jemalloc, with its background thread, gives freed pages back to the system within
/// seconds, so that the memory a burst of connections or requests took is returned after it
/// (glibc's allocator keeps a fragmented heap for good).
#[global_allocator]
static ALLOCATOR: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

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
    /// Run one scenario as a batch job and print a summary; or re-simulate a recording.
    Run {
        /// The scenario file (JSON, docs/scenario.md).
        #[arg(required_unless_present = "from")]
        scenario: Option<PathBuf>,
        /// Simulated seconds (default: the scenario's duration).
        #[arg(long)]
        duration: Option<f64>,
        /// Write the trajectory CSV here.
        #[arg(long)]
        csv: Option<PathBuf>,
        /// Record the session to this MCAP file.
        #[arg(long)]
        record: Option<PathBuf>,
        /// Re-simulate this recording with its recorded commands and check, step for step,
        /// that the states match it bit for bit (exit status 1 if not).
        #[arg(long, conflicts_with_all = ["scenario", "csv", "record", "duration"])]
        from: Option<PathBuf>,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Rewrite a recording cut short by a crash into a complete, indexed MCAP file.
    Recover {
        /// The damaged recording.
        file: PathBuf,
        /// Where to write the repaired file (default: FILE with `.recovered.mcap`).
        #[arg(long, short)]
        output: Option<PathBuf>,
    },
    /// Replay a recording over Zenoh with its recorded timing.
    Replay {
        file: PathBuf,
        /// Speed relative to the recording.
        #[arg(long, default_value_t = 1.0)]
        rate: f64,
        /// Start again at the end, until stopped.
        #[arg(long = "loop")]
        looped: bool,
        /// Simulated time to start at [s].
        #[arg(long)]
        start: Option<f64>,
        /// Simulated time to end at [s].
        #[arg(long)]
        end: Option<f64>,
        /// Key suffixes to replay (default: state,events; also cmd/effectors, cmd/joints,
        /// cmd/wrench, foxglove/scene, foxglove/tf).
        #[arg(long, value_delimiter = ',')]
        topics: Vec<String>,
        /// Zenoh endpoint to connect to (default: a local usmd serve).
        #[arg(long, default_value = "tcp/127.0.0.1:7447")]
        zenoh_connect: Vec<String>,
        /// Zenoh endpoint to listen on as well (default: none).
        #[arg(long)]
        zenoh_listen: Option<String>,
        /// A Zenoh configuration file (json5), used as it is.
        #[arg(long)]
        zenoh_config: Option<PathBuf>,
    },
}

fn init_logs() {
    // The foxglove crate logs an error for every client that resets; its clients are our own
    // bounded front's relays, which log what they drop (throttled), so a client reconnecting
    // in a loop cannot fill the log.
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn,foxglove=off")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}

fn main() -> std::process::ExitCode {
    // Before any thread starts (see the function's documentation).
    usm_proto::runtime::use_recommended_zenoh_runtime();
    match real_main() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // The chain of causes, without a backtrace: these are user-facing errors.
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

fn real_main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Serve(args) => {
            init_logs();
            let config = usm_server::config::ServeConfig::resolve(*args)?;
            let rt = tokio::runtime::Builder::new_multi_thread().enable_all().worker_threads(2).build()?;
            rt.block_on(usm_server::serve::run(config, usm_server::serve::signal()))?;
            // Zenoh's runtime threads may linger; everything is flushed and closed by now.
            rt.shutdown_timeout(std::time::Duration::from_secs(2));
        }
        Command::Run { from: Some(file), .. } => {
            let rec = usm_server::recording::reader::RecordedSession::read(&file)?;
            let report = usm_server::recording::resim::resimulate(&rec)?;
            out!("{report}");
            if !report.matches() {
                std::process::exit(1);
            }
        }
        Command::Recover { file, output } => {
            let output = output.unwrap_or_else(|| file.with_extension("recovered.mcap"));
            anyhow::ensure!(output != file, "--output must differ from the input file");
            let r = usm_server::recording::reader::recover(&file, &output)?;
            out!("recovered {} messages into {}", r.messages, output.display());
            match r.damage {
                Some(d) => out!("the input ended with damage after them: {d}"),
                None => out!("the input was complete"),
            }
        }
        Command::Replay { file, rate, looped, start, end, topics, zenoh_connect, zenoh_listen, zenoh_config } => {
            init_logs();
            let zc =
                usm_server::config::zenoh_config(zenoh_config.as_deref(), zenoh_listen.as_deref(), &zenoh_connect)?;
            let max_message_bytes =
                usm_server::config::is_lowlatency(&zc).then_some(usm_server::config::LOWLATENCY_MAX_MESSAGE_BYTES);
            let session = zenoh::Wait::wait(zenoh::open(zc)).map_err(|e| anyhow::anyhow!("opening zenoh: {e}"))?;
            let opts = usm_server::replay::ReplayOptions {
                rate,
                looped,
                start_s: start,
                end_s: end,
                topics,
                max_message_bytes,
            };
            let replay = usm_server::replay::Replay::start(&session, &file, opts)?;
            if let Some(d) = &replay.truncated {
                eprintln!("note: {} is cut short ({d}); replaying what is readable", file.display());
            }
            out!(
                "replaying {} as {} (replay id {}): {} messages",
                file.display(),
                replay.sim_id,
                replay.replay_id,
                replay.messages
            );
            let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
            let s2 = stop.clone();
            let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
            std::thread::spawn(move || {
                rt.block_on(usm_server::serve::signal());
                s2.store(true, std::sync::atomic::Ordering::Release);
            });
            while !stop.load(std::sync::atomic::Ordering::Acquire)
                && !replay.wait(std::time::Duration::from_millis(100))
            {}
            // stdout may be gone by now (a closed pipe): that is no reason to fail.
            let _ = writeln!(std::io::stdout(), "replayed {} messages", replay.published());
            drop(replay);
            let _ = zenoh::Wait::wait(session.close());
        }
        Command::Run { scenario, duration, csv, record, quiet, .. } => {
            let scenario = scenario.ok_or_else(|| anyhow::anyhow!("a scenario file is needed"))?;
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
            let summary = usm_server::batch::run(
                &scen,
                duration,
                writer.as_mut().map(|w| w as &mut dyn Write),
                !quiet,
                record.as_deref(),
            )?;
            if let Some(mut w) = writer {
                w.flush().context("writing the CSV")?;
            }
            out!("{summary}");
            if let Some(p) = csv {
                out!("csv                 {}", p.display());
            }
            if let Some(p) = record {
                out!("recording           {}", p.display());
            }
        }
    }
    Ok(())
}
