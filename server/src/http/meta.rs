//! What is not a resource: `/healthz`, `/metrics` (Prometheus text) and the answers to an
//! unknown path or method.

use std::sync::atomic::Ordering::Relaxed;

use axum::extract::State;
use axum::http::{header, Method, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;

use super::common::{ApiState, Problem};

#[utoipa::path(get, path = "/healthz", responses((status = 200, description = "the server is up")))]
pub(super) async fn healthz(State(st): State<ApiState>) -> Json<serde_json::Value> {
    Json(serde_json::json!({"status": "ok", "server_id": st.registry.server_id, "sims": st.registry.len()}))
}

/// Prometheus text format.
pub(super) async fn metrics(State(st): State<ApiState>) -> Response {
    use std::fmt::Write as _;
    let reg = &st.registry;
    let mut out = String::new();
    let _ = writeln!(out, "# HELP usm_sims Simulations hosted.\n# TYPE usm_sims gauge\nusm_sims {}", reg.len());
    let _ = writeln!(
        out,
        "# HELP usm_uptime_seconds Server uptime.\n# TYPE usm_uptime_seconds gauge\nusm_uptime_seconds {}",
        reg.started.elapsed().as_secs_f64()
    );
    struct Row {
        sim: String,
        steps: u64,
        rtf_since_start: f64,
        rtf_recent: f64,
        late_steps: u64,
        commands_rejected: u64,
        sim_time_s: f64,
        load_cores: f64,
    }
    type Series = (&'static str, &'static str, &'static str, fn(&Row) -> String);
    let rows: Vec<Row> = reg
        .list()
        .iter()
        .filter_map(|e| {
            // A simulation inside a step that does not return has no row until it does.
            let h = e.hosted.try_lock_for(crate::registry::VIEW_LOCK_WAIT)?;
            Some(Row {
                sim: e.id.clone(),
                steps: h.steps_taken,
                rtf_since_start: h.rtf.since_start(),
                rtf_recent: h.rtf.recent(),
                late_steps: h.late_steps,
                commands_rejected: h.commands_rejected,
                sim_time_s: h.sim().time_s(),
                load_cores: h.load_cores(),
            })
        })
        .collect();
    let series: [Series; 6] = [
        ("usm_sim_steps_total", "counter", "Steps taken.", |r| r.steps.to_string()),
        ("usm_sim_real_time_factor", "gauge", "Measured real-time factor since the last (re)start.", |r| {
            r.rtf_since_start.to_string()
        }),
        ("usm_sim_recent_real_time_factor", "gauge", "Measured real-time factor over about the last 10 s.", |r| {
            r.rtf_recent.to_string()
        }),
        ("usm_sim_late_steps_total", "counter", "Steps that ended after their next deadline.", |r| {
            r.late_steps.to_string()
        }),
        ("usm_sim_commands_rejected_total", "counter", "Commands rejected.", |r| r.commands_rejected.to_string()),
        ("usm_sim_time_seconds", "gauge", "Simulated time.", |r| r.sim_time_s.to_string()),
    ];
    for (name, kind, help, f) in series {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
        for r in &rows {
            let _ = writeln!(out, "{name}{{sim=\"{}\"}} {}", r.sim, f(r));
        }
    }
    let workers = reg.worker_stats();
    let _ = writeln!(
        out,
        "# HELP usm_worker_busy_seconds_total Wall time a scheduler worker spent stepping and publishing (its rate is the worker's utilisation).\n# TYPE usm_worker_busy_seconds_total counter"
    );
    for (i, w) in workers.iter().enumerate() {
        let _ = writeln!(out, "usm_worker_busy_seconds_total{{worker=\"{i}\"}} {}", w.busy_ns as f64 * 1e-9);
    }
    // Admission's own figures, so that a refused client (or a bench) sees what it was
    // measured against: the workers' busy fraction over the last second and the estimated
    // cores of the running realtime simulations (--max-worker-utilisation, --max-load).
    let _ = writeln!(
        out,
        "# HELP usm_worker_utilisation A scheduler worker's busy fraction over the last second, as admission measures it (--max-worker-utilisation).\n# TYPE usm_worker_utilisation gauge"
    );
    for (i, u) in reg.worker_utilisation().iter().enumerate() {
        let _ = writeln!(out, "usm_worker_utilisation{{worker=\"{i}\"}} {u}");
    }
    let _ = writeln!(
        out,
        "# HELP usm_load_cores Estimated cores taken by the running realtime simulations, as admission sums them (--max-load).\n# TYPE usm_load_cores gauge\nusm_load_cores {}",
        rows.iter().fold(0.0, |sum, r| sum + r.load_cores)
    );
    let _ = writeln!(
        out,
        "# HELP usm_worker_sims Simulations in a scheduler worker's queue (paused ones are in none).\n# TYPE usm_worker_sims gauge"
    );
    for (i, w) in workers.iter().enumerate() {
        let _ = writeln!(out, "usm_worker_sims{{worker=\"{i}\"}} {}", w.sims);
    }
    let _ = writeln!(
        out,
        "# HELP usm_worker_stuck_seconds How long a scheduler worker has been inside its current step and publication (microseconds normally; seconds mean a Zenoh put that cannot go out).\n# TYPE usm_worker_stuck_seconds gauge"
    );
    for (i, w) in workers.iter().enumerate() {
        let _ = writeln!(out, "usm_worker_stuck_seconds{{worker=\"{i}\"}} {}", w.stuck.as_secs_f64());
    }
    let http = &st.connections.stats;
    for (name, help, value) in [
        (
            "usm_sim_panics_total",
            "Panics caught in simulation steps (each faulted its simulation only).",
            crate::registry::panics_caught(),
        ),
        (
            "usm_worker_restarts_total",
            "Scheduler workers restarted after a panic outside a step.",
            crate::scheduler::worker_restarts(),
        ),
        (
            "usm_worker_replacements_total",
            "Scheduler worker threads replaced after staying inside one step for 2 s (a new thread took over their queue).",
            crate::scheduler::worker_replacements(),
        ),
        (
            "usm_recording_failures_total",
            "Recordings ended by a write error (a full disk, an I/O error).",
            crate::recording::writer::recording_failures(),
        ),
        ("usm_http_connections_accepted_total", "HTTP connections accepted.", http.accepted.load(Relaxed)),
        (
            "usm_http_connections_evicted_total",
            "HTTP connections closed at the cap to admit a new one (idle ones, else the oldest body still coming).",
            http.evicted.load(Relaxed),
        ),
        (
            "usm_http_connections_refused_total",
            "HTTP connections refused (503) at the cap with every connection inside a request.",
            http.refused.load(Relaxed),
        ),
        (
            "usm_http_header_timeouts_total",
            "HTTP connections closed for headers not complete in time (or too large).",
            http.header_timeouts.load(Relaxed),
        ),
        (
            "usm_http_slow_bodies_total",
            "Request bodies refused (408) for coming slower than the minimum rate.",
            http.slow_bodies.load(Relaxed),
        ),
        (
            "usm_http_idle_timeouts_total",
            "HTTP connections closed idle: no next request on a keep-alive, or no progress inside a request.",
            http.idle_timeouts.load(Relaxed),
        ),
    ] {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {value}");
    }
    let conns = &st.connections;
    let _ = writeln!(
        out,
        "# HELP usm_http_connections HTTP connections open.\n# TYPE usm_http_connections gauge\nusm_http_connections {}\n\
         # HELP usm_http_connections_max The HTTP connection cap.\n# TYPE usm_http_connections_max gauge\nusm_http_connections_max {}",
        conns.len(),
        conns.policy.max_connections
    );
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out).into_response()
}

pub(super) async fn not_found(uri: axum::http::Uri) -> Problem {
    Problem::new(StatusCode::NOT_FOUND, format!("no endpoint {uri}"))
}

pub(super) async fn method_not_allowed(method: Method, uri: axum::http::Uri) -> Problem {
    Problem::new(StatusCode::METHOD_NOT_ALLOWED, format!("{method} is not allowed on {uri}"))
}
