//! `usmd serve`: one entry point `run(config, shutdown)`. The binary passes SIGINT/SIGTERM,
//! tests pass a oneshot. Order on shutdown: stop accepting HTTP, stop the scheduler after
//! the current steps, finish every open recording, drop the simulations (their liveliness
//! tokens go), close Zenoh.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;

use crate::config::{PacingChoice, ServeConfig};
use crate::hosting::{AtDuration, HostingSpec};
use crate::http::{router, ApiState};
use crate::registry::Registry;
use crate::scheduler::{Pacing, Scheduler};

/// The paper's four cases, started by `--demo`.
pub const DEMO_SCENARIOS: [(&str, &str); 4] = {
    let s = crate::http::web::SHIPPED_SCENARIOS;
    [s[0], s[1], s[2], s[3]]
};

pub async fn run(
    config: ServeConfig,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    // Held until this function returns: the request ends with the server.
    let cpu_latency = match config.cpu_latency_us {
        Some(us) => {
            let req = crate::scheduler::cpu_latency::hold(us)?;
            tracing::info!(latency_us = req.latency_us, "holding a CPU latency request");
            Some(req)
        }
        None => None,
    };
    let mut zc = config.zenoh()?;
    // Zenoh reads the user file when the session opens; it is removed right after.
    let users = match &config.api_token {
        Some(token) => crate::config::protect_zenoh(&mut zc, token)?,
        None => None,
    };
    let mut limits = config.limits;
    if crate::config::is_lowlatency(&zc) {
        limits.max_message_bytes = Some(crate::config::LOWLATENCY_MAX_MESSAGE_BYTES);
        tracing::info!(
            "Zenoh's LowLatency transport: no simulation may have a state or info message over {} \
             bytes (no fragmentation); QoS is off",
            crate::config::LOWLATENCY_MAX_MESSAGE_BYTES
        );
    }
    let session = zenoh::open(zc).await.map_err(|e| anyhow::anyhow!("opening the zenoh session: {e}"))?;
    drop(users);
    // Idle CPUs that poll keep the caches warm: short bursts, every state published at once.
    let pacing = match (config.pacing, &cpu_latency) {
        (Some(PacingChoice::Fine), _) | (None, Some(_)) => Pacing::FINE,
        (Some(PacingChoice::Coarse), _) | (None, None) => Pacing::COARSE,
    };
    tracing::debug!(?pacing, "scheduler pacing");
    let scheduler = Arc::new(Scheduler::new(config.workers, pacing).context("starting the scheduler")?);
    let recorder = crate::recording::Recorder::start().context("starting the recorder")?;
    let mut registry = Registry::new(
        config.server_id.clone(),
        limits,
        session.clone(),
        scheduler.clone(),
        recorder.clone(),
        config.record_dir.clone(),
    );
    if let Ok(text) = std::env::var("USMD_FAILPOINTS") {
        registry.failpoints = crate::config::Failpoints::parse(&text).map_err(anyhow::Error::msg)?;
        tracing::warn!("failpoints set (USMD_FAILPOINTS={text}): faults will be injected on purpose");
    }
    let registry = Arc::new(registry);
    let bus = crate::bus::declare(&registry)?;
    let listener =
        tokio::net::TcpListener::bind(config.http).await.with_context(|| format!("binding {}", config.http))?;
    let http_addr = listener.local_addr()?;
    tracing::info!(server = %config.server_id, http = %http_addr, zenoh = ?config.zenoh_listen, "usmd serving");
    // One line on stdout that tests and scripts can wait for.
    println!("usmd serving http://{http_addr} server_id={}", config.server_id);
    if config.demo {
        for (name, json) in DEMO_SCENARIOS {
            let reg = registry.clone();
            // A demo runs until stopped, past the paper's 60 s.
            let demo = move || {
                let scenario = usm_core::Scenario::from_json(json)?;
                let spec = HostingSpec { at_duration: AtDuration::Continue, ..HostingSpec::of(&scenario)? };
                reg.create_from(scenario, spec)
            };
            match tokio::task::spawn_blocking(demo).await {
                Ok(Ok(e)) => tracing::info!(sim = %e.id, "demo {name}"),
                Ok(Err(e)) => tracing::error!("demo {name}: {e}"),
                Err(e) => tracing::error!("demo {name}: {e}"),
            }
        }
    }
    let foxglove = match config.foxglove {
        Some(addr) => {
            let bounds = crate::foxglove_live::Bounds {
                max_clients: limits.max_foxglove_clients,
                backlog_bytes: limits.foxglove_backlog_bytes,
                stall: crate::hosting::seconds(limits.foxglove_client_timeout_s),
            };
            let live =
                crate::foxglove_live::FoxgloveLive::start(session.clone(), addr, &config.server_id, bounds).await?;
            // One line that tests and scripts can wait for.
            println!("usmd foxglove ws://{}", live.addr);
            Some(Arc::new(live))
        }
        None => None,
    };
    let watch = tokio::spawn(watch_stuck(scheduler.clone()));
    let connections = http_connections(&limits);
    let app = router(ApiState {
        registry: registry.clone(),
        api_token: config.api_token.clone(),
        allowed_hosts: Arc::new(config.allowed_hosts.clone()),
        downloads: Arc::new(tokio::sync::Semaphore::new(limits.max_downloads)),
        live_pages: Arc::new(tokio::sync::Semaphore::new(limits.max_live_pages)),
        foxglove: foxglove.clone(),
        peers: Arc::default(),
        connections: connections.clone(),
    })
    .layer(axum::middleware::from_fn(crate::http::listener::track_requests))
    .into_make_service_with_connect_info::<crate::http::listener::ConnHandle>();
    let timeout = crate::hosting::seconds(config.shutdown_timeout_s);
    let listener = crate::http::listener::BoundedListener::new(listener, connections.clone());
    // Graceful, but bounded: after the signal, connections still open after the shutdown
    // timeout (a download nobody reads) do not hold the recordings' closing back.
    let (signalled_tx, signalled_rx) = tokio::sync::oneshot::channel::<()>();
    let shutdown = async move {
        shutdown.await;
        let _ = signalled_tx.send(());
    };
    let server = axum::serve(listener, app).with_graceful_shutdown(shutdown);
    let server = std::pin::pin!(std::future::IntoFuture::into_future(server));
    tokio::select! {
        r = server => r.context("http server")?,
        () = async {
            let _ = signalled_rx.await;
            tokio::time::sleep(timeout).await;
        } => tracing::warn!("HTTP connections still open {:.1} s after the signal: not waiting for them", timeout.as_secs_f64()),
    }
    tracing::info!("shutting down");
    watch.abort();
    if let Some(live) = foxglove {
        live.stop(timeout).await;
    }
    let workers = scheduler.clone();
    tokio::task::spawn_blocking(move || workers.stop(timeout)).await.ok();
    // Every open recording gets its summary and index before the process exits.
    let rec = recorder.clone();
    tokio::task::spawn_blocking(move || rec.stop(timeout)).await.ok();
    registry.clear();
    drop(bus);
    drop(registry);
    if tokio::time::timeout(timeout, session.close()).await.is_err() {
        tracing::warn!("zenoh session did not close in time");
    }
    Ok(())
}

/// The HTTP connections' bounds: the cap from the descriptor limit (raised to the hard one)
/// unless given, and the deadlines.
fn http_connections(limits: &crate::config::Limits) -> Arc<crate::http::listener::Connections> {
    use crate::http::listener::{default_max_connections, raise_descriptor_limit, Connections, Policy};
    let descriptors = raise_descriptor_limit();
    let max_connections = limits.max_connections.unwrap_or_else(|| default_max_connections(descriptors));
    if u64::try_from(max_connections).unwrap_or(u64::MAX) > descriptors {
        tracing::warn!(
            "max_connections {max_connections} is above the descriptor limit {descriptors}: accepts will fail first"
        );
    }
    tracing::info!(max_connections, descriptors, "HTTP connections");
    Connections::new(Policy {
        max_connections,
        header_timeout: crate::hosting::seconds(limits.http_header_timeout_s).max(Duration::from_millis(100)),
        idle: crate::hosting::seconds(limits.http_idle_s).max(Duration::from_millis(100)),
        min_body_rate: limits.http_min_body_rate,
    })
}

/// Every 250 ms: samples the workers' utilisation (admission), replaces a worker thread stuck
/// for 2 s, warns when a scheduler thread stays inside one step or publication for a second
/// or more (every simulation it carries is frozen meanwhile), and says when it goes on.
async fn watch_stuck(scheduler: Arc<Scheduler>) {
    const STUCK: Duration = Duration::from_secs(1);
    // Thread name -> when it got stuck.
    let mut warned: BTreeMap<String, Instant> = BTreeMap::new();
    let mut every = tokio::time::interval(Duration::from_millis(250));
    loop {
        every.tick().await;
        scheduler.sample_utilisation(Instant::now());
        for (thread, d, sims) in scheduler.replace_stuck(crate::scheduler::REPLACE_STUCK_AFTER) {
            tracing::error!(
                thread = %thread,
                "stuck for {:.1} s in one step or publication: a new thread takes over its {sims} simulation(s); \
                 the stuck one leaves when its step returns",
                d.as_secs_f64()
            );
            warned.remove(&thread);
        }
        let stuck = scheduler.stuck(STUCK);
        for (thread, d) in &stuck {
            if !warned.contains_key(thread) {
                warned.insert(thread.clone(), Instant::now().checked_sub(*d).unwrap_or_else(Instant::now));
                tracing::warn!(
                    thread = %thread,
                    "stuck for {:.1} s in one step or publication, its simulations frozen (a Zenoh \
                     put that cannot go out, or a step that does not end)",
                    d.as_secs_f64()
                );
            }
        }
        warned.retain(|thread, since| {
            let still = stuck.iter().any(|(t, _)| t == thread);
            if !still {
                tracing::warn!(thread = %thread, "went on after {:.1} s stuck", since.elapsed().as_secs_f64());
            }
            still
        });
    }
}

/// Resolves on SIGINT or SIGTERM.
pub async fn signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {},
        () = term => {},
    }
}
