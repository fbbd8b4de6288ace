//! `usmd serve` settings: command line, then environment (`USMD_*`), then a TOML file,
//! then the defaults below. Defaults bind to loopback only.

use std::net::SocketAddr;
use std::path::PathBuf;

use serde::Deserialize;

pub const DEFAULT_HTTP: &str = "127.0.0.1:8080";
pub const DEFAULT_ZENOH_LISTEN: &str = "tcp/127.0.0.1:7447";

/// Command-line / environment arguments of `usmd serve`. Every field is optional so that a
/// config file can fill what the command line leaves out.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ServeArgs {
    /// TOML config file (keys as the long options, with underscores).
    #[arg(long, env = "USMD_CONFIG")]
    pub config: Option<PathBuf>,
    /// REST API address.
    #[arg(long, env = "USMD_HTTP")]
    pub http: Option<SocketAddr>,
    /// Zenoh listen endpoint ("none" for no listener). Default tcp/127.0.0.1:7447, or with
    /// --zenoh-config the listen endpoints of that file.
    #[arg(long, env = "USMD_ZENOH_LISTEN")]
    pub zenoh_listen: Option<String>,
    /// Zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7448.
    #[arg(long = "zenoh-connect", env = "USMD_ZENOH_CONNECT", value_delimiter = ',')]
    pub zenoh_connect: Vec<String>,
    /// A Zenoh config file (json5), passed through: TLS, access control, client mode...
    #[arg(long, env = "USMD_ZENOH_CONFIG")]
    pub zenoh_config: Option<PathBuf>,
    /// Start the paper's four scenarios.
    #[arg(long)]
    pub demo: bool,
    /// Bearer token required by every mutating REST endpoint.
    #[arg(long, env = "USMD_API_TOKEN", hide_env_values = true)]
    pub api_token: Option<String>,
    /// A host name (or IP) the REST API answers to in `Host` and `Origin`, beside loopback
    /// and the --http address (repeatable; `*` for any). Requests naming another host are
    /// refused (403): a web page cannot drive the server, DNS rebinding cannot read it.
    #[arg(long = "allowed-host", env = "USMD_ALLOWED_HOSTS", value_delimiter = ',')]
    pub allowed_hosts: Vec<String>,
    /// Most simulations this server hosts.
    #[arg(long, env = "USMD_MAX_SIMS")]
    pub max_sims: Option<usize>,
    /// Most links per simulation.
    #[arg(long, env = "USMD_MAX_LINKS")]
    pub max_links: Option<usize>,
    /// Fastest step rate per simulation [Hz].
    #[arg(long, env = "USMD_MAX_STEP_HZ")]
    pub max_step_hz: Option<u32>,
    /// Largest REST request body [bytes].
    #[arg(long, env = "USMD_MAX_BODY_BYTES")]
    pub max_body_bytes: Option<usize>,
    /// Most HTTP connections at once (default: the descriptor limit, raised to its hard
    /// limit at start, less 1024 kept for the rest, at most 16384). At the cap, the connection
    /// idle longest (no request in progress) is closed to admit a new one; when every one is
    /// inside a request, a new one gets 503 at once.
    #[arg(long, env = "USMD_MAX_CONNECTIONS")]
    pub max_connections: Option<usize>,
    /// Seconds a keep-alive HTTP connection may wait for its next request, and a request's
    /// connection may make no progress (no byte read or written), before it is closed
    /// (default 30).
    #[arg(long, env = "USMD_HTTP_IDLE_TIMEOUT")]
    pub http_idle_timeout: Option<f64>,
    /// Seconds a request's headers may take from their first byte (a new connection's: from
    /// its accept), however slowly they come (default 5).
    #[arg(long, env = "USMD_HTTP_HEADER_TIMEOUT")]
    pub http_header_timeout: Option<f64>,
    /// Slowest average request body after the header timeout's grace [bytes/s] (default
    /// 1024; 0: no minimum): a slower one is answered 408.
    #[arg(long, env = "USMD_HTTP_MIN_BODY_RATE")]
    pub http_min_body_rate: Option<f64>,
    /// Budget of the running realtime simulations' step time [cores] (default: none): a
    /// simulation whose measured step cost would take the total past it is refused (429)
    /// instead of making every simulation late. Set it from a measurement of this machine
    /// (the estimates count a simulation's first, dearest steps too).
    #[arg(long, env = "USMD_MAX_LOAD")]
    pub max_load: Option<f64>,
    /// Most a scheduler worker may be busy, measured over the last second, with a new
    /// realtime simulation's estimated share added (default 0.9): past it the simulation is
    /// refused (429) instead of making that worker's simulations late.
    #[arg(long, env = "USMD_MAX_WORKER_UTILISATION")]
    pub max_worker_utilisation: Option<f64>,
    /// Most replays running at once (default 16).
    #[arg(long, env = "USMD_MAX_REPLAYS")]
    pub max_replays: Option<usize>,
    /// Most recording downloads at once (default 8).
    #[arg(long, env = "USMD_MAX_DOWNLOADS")]
    pub max_downloads: Option<usize>,
    /// Most browser pages streaming live states at once (`/v1/live`, default 32).
    #[arg(long, env = "USMD_MAX_LIVE_PAGES")]
    pub max_live_pages: Option<usize>,
    /// Serve Foxglove's live WebSocket protocol on this address (off by default): every
    /// simulation and replay on the bus, with a recording's channels and schemas. Read-only;
    /// with --api-token only on a loopback address (the protocol has no authentication).
    #[arg(long, env = "USMD_FOXGLOVE")]
    pub foxglove: Option<SocketAddr>,
    /// Most Foxglove clients at once, per Foxglove server (the main one and each replay's;
    /// default 64); more are refused at once (503, closed).
    #[arg(long, env = "USMD_MAX_FOXGLOVE_CLIENTS")]
    pub max_foxglove_clients: Option<usize>,
    /// Most bytes waiting for one Foxglove client (default 1 MiB): past it its oldest
    /// message data are dropped, and a control message waits for room.
    #[arg(long, env = "USMD_FOXGLOVE_BACKLOG_BYTES")]
    pub foxglove_backlog_bytes: Option<usize>,
    /// Seconds a Foxglove client with messages waiting may take none before it is closed
    /// (default 5).
    #[arg(long, env = "USMD_FOXGLOVE_CLIENT_TIMEOUT")]
    pub foxglove_client_timeout: Option<f64>,
    /// Largest recording [bytes of messages, before compression] (default 4 GiB); a
    /// recording that reaches it is closed with an event.
    #[arg(long, env = "USMD_MAX_RECORDING_BYTES")]
    pub max_recording_bytes: Option<u64>,
    /// Longest recording [simulated s] (default 86400); one that reaches it is closed with
    /// an event.
    #[arg(long, env = "USMD_MAX_RECORDING_S")]
    pub max_recording_s: Option<f64>,
    /// Largest recording file a replay reads [bytes] (default 1 GiB; replays hold the
    /// recording's messages in memory).
    #[arg(long, env = "USMD_MAX_REPLAY_FILE_BYTES")]
    pub max_replay_file_bytes: Option<u64>,
    /// Scheduler worker threads (default: the number of cores).
    #[arg(long, env = "USMD_WORKERS")]
    pub workers: Option<usize>,
    /// This server's id in keys and simulation ids (default: random).
    #[arg(long, env = "USMD_SERVER_ID")]
    pub server_id: Option<String>,
    /// Seconds to finish work on SIGINT/SIGTERM before exiting anyway.
    #[arg(long, env = "USMD_SHUTDOWN_TIMEOUT")]
    pub shutdown_timeout: Option<f64>,
    /// Where recordings are written and read (created when needed; default ./recordings).
    #[arg(long, env = "USMD_RECORD_DIR")]
    pub record_dir: Option<PathBuf>,
    /// Hold a Linux PM QoS CPU latency request of this many microseconds while serving
    /// (/dev/cpu_dma_latency, root by default): 0 keeps idle CPUs polling instead of halting,
    /// the lowest wake-up latency for real-time steps and publication, at the cost of idle
    /// power. Off by default.
    #[arg(long, env = "USMD_CPU_LATENCY_US")]
    pub cpu_latency_us: Option<u64>,
    /// How scheduler workers group wake-ups and publications: `coarse` (1 ms bursts, for
    /// CPUs that halt when idle) or `fine` (0.2 ms bursts, every state published at once).
    /// Default: fine with --cpu-latency-us, else coarse.
    #[arg(long, env = "USMD_PACING", value_enum)]
    pub pacing: Option<PacingChoice>,
}

/// The scheduler's pacing preset ([`crate::scheduler::Pacing`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PacingChoice {
    Coarse,
    Fine,
}

/// The same settings in a TOML file.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileConfig {
    pub http: Option<SocketAddr>,
    pub zenoh_listen: Option<String>,
    pub zenoh_connect: Option<Vec<String>>,
    pub zenoh_config: Option<PathBuf>,
    pub demo: Option<bool>,
    pub api_token: Option<String>,
    pub allowed_hosts: Option<Vec<String>>,
    pub max_sims: Option<usize>,
    pub max_links: Option<usize>,
    pub max_step_hz: Option<u32>,
    pub max_body_bytes: Option<usize>,
    pub max_connections: Option<usize>,
    pub http_idle_timeout: Option<f64>,
    pub http_header_timeout: Option<f64>,
    pub http_min_body_rate: Option<f64>,
    pub max_load: Option<f64>,
    pub max_worker_utilisation: Option<f64>,
    pub max_replays: Option<usize>,
    pub max_downloads: Option<usize>,
    pub max_live_pages: Option<usize>,
    pub foxglove: Option<SocketAddr>,
    pub max_foxglove_clients: Option<usize>,
    pub foxglove_backlog_bytes: Option<usize>,
    pub foxglove_client_timeout: Option<f64>,
    pub max_recording_bytes: Option<u64>,
    pub max_recording_s: Option<f64>,
    pub max_replay_file_bytes: Option<u64>,
    pub workers: Option<usize>,
    pub server_id: Option<String>,
    pub shutdown_timeout: Option<f64>,
    pub record_dir: Option<PathBuf>,
    pub cpu_latency_us: Option<u64>,
    pub pacing: Option<PacingChoice>,
}

/// Limits reported in errors when hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    pub max_sims: usize,
    pub max_links: usize,
    pub max_step_hz: u32,
    pub max_body_bytes: usize,
    /// The largest state or info message a simulation may have; set when the Zenoh
    /// transport cannot fragment (LowLatency), not configured directly.
    pub max_message_bytes: Option<usize>,
    /// HTTP connections at once; `None`: from the descriptor limit at start
    /// (`http::listener::default_max_connections`).
    pub max_connections: Option<usize>,
    pub http_idle_s: f64,
    pub http_header_timeout_s: f64,
    /// [bytes/s]; 0: no minimum.
    pub http_min_body_rate: f64,
    /// CPU budget of running realtime simulations [cores].
    pub max_load: f64,
    /// Busy fraction a scheduler worker may reach with a new realtime simulation.
    pub max_worker_utilisation: f64,
    pub max_replays: usize,
    pub max_downloads: usize,
    pub max_live_pages: usize,
    /// Most clients of one Foxglove server.
    pub max_foxglove_clients: usize,
    /// Most bytes waiting for one Foxglove client.
    pub foxglove_backlog_bytes: usize,
    /// Longest a Foxglove client may take no byte with some waiting [s].
    pub foxglove_client_timeout_s: f64,
    pub max_recording_bytes: u64,
    pub max_recording_s: f64,
    pub max_replay_file_bytes: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_sims: 2000,
            max_links: 256,
            max_step_hz: 2000,
            max_body_bytes: 1 << 20,
            max_message_bytes: None,
            max_connections: None,
            http_idle_s: 30.0,
            http_header_timeout_s: 5.0,
            http_min_body_rate: 1024.0,
            max_load: f64::INFINITY,
            max_worker_utilisation: 0.9,
            max_replays: 16,
            max_downloads: 8,
            max_live_pages: 32,
            max_foxglove_clients: 64,
            foxglove_backlog_bytes: 1 << 20,
            foxglove_client_timeout_s: 5.0,
            max_recording_bytes: 4 << 30,
            max_recording_s: 86_400.0,
            max_replay_file_bytes: 1 << 30,
        }
    }
}

impl Limits {
    /// The recording limits as the recorder takes them.
    pub fn recording(&self) -> crate::recording::RecordingLimits {
        crate::recording::RecordingLimits {
            max_bytes: self.max_recording_bytes,
            max_span_ns: crate::hosting::seconds(self.max_recording_s).as_nanos().try_into().unwrap_or(u64::MAX),
        }
    }
}

/// Faults injected on purpose, for the tests that show what a fault does to the others:
/// `USMD_FAILPOINTS=step-panic=NAME@STEP` makes every simulation whose scenario is named
/// NAME panic in its step from step STEP on; `step-hang=NAME@STEP` makes its step STEP take
/// [`HANG`] (a step that does not end, as a put to a peer that stops reading once did).
/// Comma-separated. Unset in normal use.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Failpoints {
    pub step_panic: Option<(String, u64)>,
    pub step_hang: Option<(String, u64)>,
}

/// How long the `step-hang` failpoint holds its step.
pub const HANG: std::time::Duration = std::time::Duration::from_secs(8);

impl Failpoints {
    /// Parse `USMD_FAILPOINTS`' value; the error names what is wrong.
    pub fn parse(text: &str) -> Result<Self, String> {
        let mut f = Self::default();
        for item in text.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let (slot, spec) = if let Some(spec) = item.strip_prefix("step-panic=") {
                (&mut f.step_panic, spec)
            } else if let Some(spec) = item.strip_prefix("step-hang=") {
                (&mut f.step_hang, spec)
            } else {
                return Err(format!(
                    "USMD_FAILPOINTS: unknown failpoint {item:?} (known: step-panic=NAME@STEP, step-hang=NAME@STEP)"
                ));
            };
            let (name, step) = spec
                .rsplit_once('@')
                .and_then(|(n, k)| Some((n.to_owned(), k.parse::<u64>().ok()?)))
                .ok_or_else(|| {
                    let kind = item.split('=').next().unwrap_or("KIND");
                    format!("USMD_FAILPOINTS: {item:?} is not {kind}=NAME@STEP")
                })?;
            *slot = Some((name, step));
        }
        Ok(f)
    }

    /// The step of a simulation of this scenario name that hangs, if any.
    pub fn step_hang_of(&self, scenario_name: &str) -> Option<u64> {
        self.step_hang.as_ref().filter(|(n, _)| n == scenario_name).map(|(_, k)| *k)
    }

    /// The step from which a simulation of this scenario name panics, if any.
    pub fn step_panic_of(&self, scenario_name: &str) -> Option<u64> {
        self.step_panic.as_ref().filter(|(n, _)| n == scenario_name).map(|(_, k)| *k)
    }
}

/// Zenoh's LowLatency transport does not fragment: a message must fit into one batch (64
/// KiB with Zenoh's headers), and larger ones closed the link or were lost when we tried
/// (docs/performance-notes.md, the LowLatency section); this keeps a margin below them.
pub const LOWLATENCY_MAX_MESSAGE_BYTES: usize = 32 * 1024;

/// Whether a Zenoh config turns the LowLatency transport on.
pub fn is_lowlatency(c: &zenoh::Config) -> bool {
    c.get_json("transport/unicast/lowlatency").is_ok_and(|v| v.trim() == "true")
}

/// Resolved settings.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    pub http: SocketAddr,
    pub zenoh_listen: Option<String>,
    pub zenoh_connect: Vec<String>,
    pub zenoh_config: Option<PathBuf>,
    pub demo: bool,
    pub api_token: Option<String>,
    /// Host names the REST API answers to (loopback, the --http address, the user's).
    pub allowed_hosts: Vec<String>,
    pub limits: Limits,
    pub workers: usize,
    pub server_id: String,
    pub shutdown_timeout_s: f64,
    pub record_dir: PathBuf,
    pub cpu_latency_us: Option<u64>,
    /// None: chosen from `cpu_latency_us`.
    pub pacing: Option<PacingChoice>,
    /// Foxglove live's address, when on.
    pub foxglove: Option<SocketAddr>,
}

impl ServeConfig {
    pub fn resolve(args: ServeArgs) -> anyhow::Result<Self> {
        let file = match &args.config {
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|e| anyhow::anyhow!("reading {}: {e}", p.display()))?;
                toml::from_str::<FileConfig>(&text).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?
            }
            None => FileConfig::default(),
        };
        let d = Limits::default();
        let zenoh_config = args.zenoh_config.or(file.zenoh_config);
        // A user's Zenoh config keeps its own listen endpoints unless --zenoh-listen is given.
        let listen = args
            .zenoh_listen
            .or(file.zenoh_listen)
            .unwrap_or_else(|| if zenoh_config.is_some() { "none" } else { DEFAULT_ZENOH_LISTEN }.to_owned());
        let server_id = args.server_id.or(file.server_id).unwrap_or_else(random_id);
        anyhow::ensure!(
            !server_id.is_empty() && server_id.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'),
            "server id {server_id:?}: use letters, digits and '_' only"
        );
        let workers = args
            .workers
            .or(file.workers)
            .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2))
            .clamp(1, 256);
        let default_http: SocketAddr = DEFAULT_HTTP.parse().map_err(|e| anyhow::anyhow!("default address: {e}"))?;
        let http = args.http.or(file.http).unwrap_or(default_http);
        let mut allowed_hosts: Vec<String> = ["localhost", "127.0.0.1", "::1"].map(str::to_owned).to_vec();
        if !http.ip().is_unspecified() {
            allowed_hosts.push(http.ip().to_string());
        }
        let extra =
            if args.allowed_hosts.is_empty() { file.allowed_hosts.unwrap_or_default() } else { args.allowed_hosts };
        allowed_hosts.extend(extra.into_iter().map(|h| h.trim().trim_matches(['[', ']']).to_ascii_lowercase()));
        allowed_hosts.retain(|h| !h.is_empty());
        allowed_hosts.sort();
        allowed_hosts.dedup();
        let api_token = match args.api_token.or(file.api_token).filter(|t| !t.is_empty()) {
            Some(t) if t.chars().any(|c| c.is_control() || c.is_whitespace()) => {
                anyhow::bail!("api_token: must not contain spaces or control characters")
            }
            t => t,
        };
        let foxglove = args.foxglove.or(file.foxglove);
        if let Some(a) = foxglove {
            // Foxglove's protocol has no authentication: a protected server shows its
            // simulations only to its own machine.
            anyhow::ensure!(
                api_token.is_none() || a.ip().is_loopback(),
                "foxglove: {a} is not a loopback address, and this server has an api_token                  (Foxglove's protocol cannot check it); use 127.0.0.1, or a TLS proxy with its own authentication"
            );
        }
        Ok(Self {
            http,
            allowed_hosts,
            zenoh_listen: (listen != "none").then_some(listen),
            zenoh_connect: if args.zenoh_connect.is_empty() {
                file.zenoh_connect.unwrap_or_default()
            } else {
                args.zenoh_connect
            },
            zenoh_config,
            demo: args.demo || file.demo.unwrap_or(false),
            api_token,
            limits: Limits {
                max_sims: args.max_sims.or(file.max_sims).unwrap_or(d.max_sims),
                max_links: args.max_links.or(file.max_links).unwrap_or(d.max_links),
                max_step_hz: args.max_step_hz.or(file.max_step_hz).unwrap_or(d.max_step_hz),
                max_body_bytes: args.max_body_bytes.or(file.max_body_bytes).unwrap_or(d.max_body_bytes),
                max_message_bytes: None,
                max_connections: args.max_connections.or(file.max_connections).map(|n| n.max(1)),
                http_idle_s: args.http_idle_timeout.or(file.http_idle_timeout).unwrap_or(d.http_idle_s),
                http_header_timeout_s: args
                    .http_header_timeout
                    .or(file.http_header_timeout)
                    .unwrap_or(d.http_header_timeout_s),
                http_min_body_rate: args
                    .http_min_body_rate
                    .or(file.http_min_body_rate)
                    .filter(|r| r.is_finite() && *r >= 0.0)
                    .unwrap_or(d.http_min_body_rate),
                max_load: args.max_load.or(file.max_load).filter(|x| *x > 0.0).unwrap_or(d.max_load),
                max_worker_utilisation: args
                    .max_worker_utilisation
                    .or(file.max_worker_utilisation)
                    .filter(|x| *x > 0.0)
                    .unwrap_or(d.max_worker_utilisation),
                max_replays: args.max_replays.or(file.max_replays).unwrap_or(d.max_replays),
                max_downloads: args.max_downloads.or(file.max_downloads).unwrap_or(d.max_downloads).max(1),
                max_live_pages: args.max_live_pages.or(file.max_live_pages).unwrap_or(d.max_live_pages).max(1),
                max_foxglove_clients: args
                    .max_foxglove_clients
                    .or(file.max_foxglove_clients)
                    .unwrap_or(d.max_foxglove_clients)
                    .max(1),
                // Below 64 KiB the channels' advertisement at connection (one message per
                // 100 channels, schemas included) would not fit.
                foxglove_backlog_bytes: args
                    .foxglove_backlog_bytes
                    .or(file.foxglove_backlog_bytes)
                    .unwrap_or(d.foxglove_backlog_bytes)
                    .max(64 << 10),
                foxglove_client_timeout_s: args
                    .foxglove_client_timeout
                    .or(file.foxglove_client_timeout)
                    .filter(|x| x.is_finite() && *x > 0.0)
                    .unwrap_or(d.foxglove_client_timeout_s)
                    .clamp(0.1, 3600.0),
                max_recording_bytes: args
                    .max_recording_bytes
                    .or(file.max_recording_bytes)
                    .unwrap_or(d.max_recording_bytes),
                max_recording_s: args.max_recording_s.or(file.max_recording_s).unwrap_or(d.max_recording_s),
                max_replay_file_bytes: args
                    .max_replay_file_bytes
                    .or(file.max_replay_file_bytes)
                    .unwrap_or(d.max_replay_file_bytes),
            },
            workers,
            server_id,
            shutdown_timeout_s: args.shutdown_timeout.or(file.shutdown_timeout).unwrap_or(5.0).clamp(0.1, 600.0),
            record_dir: args.record_dir.or(file.record_dir).unwrap_or_else(|| PathBuf::from("recordings")),
            cpu_latency_us: args.cpu_latency_us.or(file.cpu_latency_us),
            pacing: args.pacing.or(file.pacing),
            foxglove,
        })
    }

    /// The Zenoh configuration: the user's file as given, else peer mode with our endpoints
    /// and multicast scouting off. Explicit endpoints override the file's.
    pub fn zenoh(&self) -> anyhow::Result<zenoh::Config> {
        zenoh_config(self.zenoh_config.as_deref(), self.zenoh_listen.as_deref(), &self.zenoh_connect)
    }
}

/// The largest message usmd's default Zenoh config reassembles [bytes].
pub const MAX_ZENOH_MESSAGE_BYTES: usize = 16 << 20;

/// A user's Zenoh config file as it is, else peer mode with no listener and multicast
/// scouting off; then the explicit listen and connect endpoints, which override the file's.
pub fn zenoh_config(
    file: Option<&std::path::Path>,
    listen: Option<&str>,
    connect: &[String],
) -> anyhow::Result<zenoh::Config> {
    let zerr = |e: zenoh::Error| anyhow::anyhow!("zenoh config: {e}");
    let mut c = match file {
        Some(p) => zenoh::Config::from_file(p).map_err(|e| {
            anyhow::anyhow!("zenoh config {}: {}", p.display(), usm_proto::keys::zenoh_error_text(&e.to_string()))
        })?,
        None => {
            let mut c = zenoh::Config::default();
            c.insert_json5("mode", "\"peer\"").map_err(zerr)?;
            c.insert_json5("scouting/multicast/enabled", "false").map_err(zerr)?;
            c.insert_json5("listen/endpoints", "[]").map_err(zerr)?;
            // Zenoh reassembles messages of up to 1 GiB by default: a peer could make usmd
            // hold that much per message. No usm-sim message comes near 16 MiB.
            c.insert_json5("transport/link/rx/max_message_size", &MAX_ZENOH_MESSAGE_BYTES.to_string()).map_err(zerr)?;
            c
        }
    };
    if let Some(l) = listen {
        c.insert_json5("listen/endpoints", &serde_json::to_string(&[l]).unwrap_or_default()).map_err(zerr)?;
    }
    if !connect.is_empty() {
        c.insert_json5("connect/endpoints", &serde_json::to_string(connect).unwrap_or_default()).map_err(zerr)?;
    }
    Ok(c)
}

/// A user/password dictionary file for Zenoh, removed when dropped (Zenoh reads it once,
/// when the session opens).
#[derive(Debug)]
pub struct DictionaryFile(PathBuf);

impl Drop for DictionaryFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// Protect the Zenoh side with the API token: Zenoh's user/password authentication, the
/// token as the password of user [`usm_proto::keys::ZENOH_AUTH_USER`]. Peers without it
/// cannot open a session with this server (Zenoh refuses the link), and this server
/// presents it to the servers it connects to. A config that sets its own
/// `transport/auth/usrpwd` is left as it is.
pub fn protect_zenoh(c: &mut zenoh::Config, token: &str) -> anyhow::Result<Option<DictionaryFile>> {
    let zerr = |e: zenoh::Error| anyhow::anyhow!("zenoh config: {e}");
    let set = c.get_json("transport/auth/usrpwd/user").is_ok_and(|v| v.trim() != "null");
    if set {
        return Ok(None);
    }
    for (k, v) in usm_proto::keys::zenoh_credentials(token) {
        c.insert_json5(k, &v).map_err(zerr)?;
    }
    let path = std::env::temp_dir().join(format!("usmd-{}-{}.zenoh-users", std::process::id(), random_id()));
    {
        use std::io::Write as _;
        use std::os::unix::fs::OpenOptionsExt as _;
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(&path)
            .map_err(|e| anyhow::anyhow!("writing the Zenoh user file {}: {e}", path.display()))?;
        writeln!(f, "{}:{token}", usm_proto::keys::ZENOH_AUTH_USER)?;
    }
    let dict = DictionaryFile(path);
    let file = serde_json::to_string(&dict.0.display().to_string()).unwrap_or_default();
    c.insert_json5("transport/auth/usrpwd/dictionary_file", &file).map_err(zerr)?;
    Ok(Some(dict))
}

fn random_id() -> String {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::from_os_rng();
    (0..8).map(|_| char::from(b"0123456789abcdef"[rng.random_range(0..16)])).collect()
}
