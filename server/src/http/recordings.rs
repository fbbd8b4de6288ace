//! `/v1/recordings` and a simulation's `recording/start|stop`: the record directory's files,
//! streamed to a bounded number of concurrent downloads.

use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;

use super::common::{join_failed, ApiState, Problem};
use crate::registry::{Registry, RegistryError};

/// A recording file in the server's record directory.
#[derive(Debug, Serialize, ToSchema)]
pub struct RecordingView {
    pub name: String,
    pub size_bytes: u64,
    /// Last modification, Unix seconds.
    pub modified_unix_s: u64,
    /// Whether a simulation is still writing it.
    pub open: bool,
    /// Where to download it.
    pub url: String,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct RecordingList {
    pub recordings: Vec<RecordingView>,
}

/// A recording's file name as REST takes it: a plain `*.mcap` name in the record
/// directory, never a path. The error says why.
pub fn check_recording_name(name: &str) -> Result<(), String> {
    let plain = !name.is_empty()
        && !name.starts_with('.')
        && !name.contains("..")
        && name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '_'));
    if !plain {
        return Err(format!(
            "recording name {name:?} refused: a plain file name is expected (letters, digits, '.', '-', '_'; no paths)"
        ));
    }
    if !name.ends_with(".mcap") {
        return Err(format!("recording name {name:?}: not an .mcap file"));
    }
    Ok(())
}

pub(super) fn bad_name(field: &str, why: String) -> Response {
    Problem::new(StatusCode::BAD_REQUEST, why).field(field).into_response()
}

pub(super) fn open_recordings(reg: &Registry) -> std::collections::BTreeSet<String> {
    reg.list()
        .iter()
        .filter_map(|e| e.hosted.try_lock_for(crate::registry::VIEW_LOCK_WAIT)?.recording().map(|r| r.name()))
        .collect()
}

#[utoipa::path(get, path = "/v1/recordings", responses((status = 200, body = RecordingList)))]
pub(super) async fn list_recordings(State(st): State<ApiState>) -> Response {
    let reg = st.registry.clone();
    let open = open_recordings(&reg);
    let dir = reg.record_dir.clone();
    let listed = tokio::task::spawn_blocking(move || -> std::io::Result<Vec<RecordingView>> {
        let mut out = Vec::new();
        let rd = match std::fs::read_dir(&dir) {
            Ok(rd) => rd,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
            Err(e) => return Err(e),
        };
        for entry in rd.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if check_recording_name(&name).is_err() {
                continue;
            }
            // DirEntry::metadata does not follow links: a link is not listed.
            let Ok(meta) = entry.metadata() else { continue };
            if !meta.is_file() {
                continue;
            }
            let modified = meta
                .modified()
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_secs());
            out.push(RecordingView {
                url: format!("/v1/recordings/{name}"),
                open: open.contains(&name),
                name,
                size_bytes: meta.len(),
                modified_unix_s: modified,
            });
        }
        out.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(out)
    })
    .await;
    match listed {
        Ok(Ok(recordings)) => Json(RecordingList { recordings }).into_response(),
        Ok(Err(e)) => {
            tracing::error!("listing the record directory: {e}");
            Problem::new(StatusCode::INTERNAL_SERVER_ERROR, format!("listing recordings: {}", e.kind())).into_response()
        }
        Err(e) => join_failed("listing recordings", &e),
    }
}

/// Download a recording (an open one is readable up to its last flush).
#[utoipa::path(get, path = "/v1/recordings/{name}", params(("name" = String, Path, pattern = r"^[A-Za-z0-9_-]+(\.[A-Za-z0-9_-]+)*\.mcap$")),
    responses((status = 200, content_type = "application/octet-stream", description = "the MCAP file", headers(("Content-Disposition" = String))), (status = 400, description = "not a plain .mcap file name"), (status = 404, description = "no such recording"), (status = 429, description = "--max-downloads downloads are running")))]
pub(super) async fn get_recording(State(st): State<ApiState>, Path(name): Path<String>) -> Response {
    if let Err(why) = check_recording_name(&name) {
        return bad_name("name", why);
    }
    let Ok(permit) = st.downloads.clone().try_acquire_owned() else {
        let max = st.registry.limits.max_downloads;
        let mut p = Problem::new(
            StatusCode::TOO_MANY_REQUESTS,
            format!("{max} recordings are being downloaded already; try again when one has finished"),
        );
        p.limit = Some(max.to_string());
        return p.into_response();
    };
    let path = st.registry.record_dir.join(&name);
    let n = name.clone();
    let opened = tokio::task::spawn_blocking(move || -> Result<std::fs::File, RegistryError> {
        let meta = crate::registry::recording_file(&path, &n)?;
        let file = std::fs::File::open(&path).map_err(|_| RegistryError::NotFound(format!("recording {n}")))?;
        // The file opened is the regular file looked at (not a link swapped in between).
        use std::os::unix::fs::MetadataExt as _;
        let opened = file.metadata().map_err(|_| RegistryError::NotFound(format!("recording {n}")))?;
        if (opened.dev(), opened.ino()) != (meta.dev(), meta.ino()) {
            return Err(RegistryError::Forbidden(format!("recording {n} changed while it was opened")));
        }
        Ok(file)
    })
    .await;
    let file = match opened {
        Ok(Ok(f)) => f,
        Ok(Err(e)) => return Problem::from(e).into_response(),
        Err(e) => return join_failed("download", &e),
    };
    // Streamed from disk in chunks: memory does not grow with the file. The permit goes with
    // the body, so it counts until the download ends (or its connection times out).
    let reader = Permitted { file: tokio::fs::File::from_std(file), _permit: permit };
    let body = Body::from_stream(tokio_util::io::ReaderStream::with_capacity(reader, 64 * 1024));
    (
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_owned()),
            (header::CONTENT_DISPOSITION, format!("attachment; filename=\"{name}\"")),
        ],
        body,
    )
        .into_response()
}

/// A download's file with its place among the concurrent downloads.
struct Permitted {
    file: tokio::fs::File,
    _permit: tokio::sync::OwnedSemaphorePermit,
}

impl tokio::io::AsyncRead for Permitted {
    fn poll_read(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.file).poll_read(cx, buf)
    }
}

/// The answer to a recording's start or stop.
#[derive(Debug, Serialize, ToSchema)]
pub struct RecordingStarted {
    pub sim: String,
    /// The file's name in the record directory.
    pub recording: String,
    /// Where to download it.
    pub url: String,
}

pub(super) fn recording_reply(status: StatusCode, id: &str, name: &str) -> Response {
    let r = RecordingStarted { sim: id.to_owned(), recording: name.to_owned(), url: format!("/v1/recordings/{name}") };
    (status, Json(r)).into_response()
}

/// Start recording a simulation to a new file in the record directory.
#[utoipa::path(post, path = "/v1/sims/{id}/recording/start", params(("id" = String, Path)),
    responses((status = 201, body = RecordingStarted), (status = 404, description = "no such simulation"), (status = 409, description = "already recording"), (status = 500, description = "the record directory cannot be written")))]
pub(super) async fn start_recording(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    let reg = st.registry.clone();
    let i = id.clone();
    match tokio::task::spawn_blocking(move || reg.start_recording(&i)).await {
        Ok(Ok(name)) => recording_reply(StatusCode::CREATED, &id, &name),
        Ok(Err(e)) => Problem::from(e).into_response(),
        Err(e) => join_failed("start recording", &e),
    }
}

/// Stop recording: the file is finished with its summary and index.
#[utoipa::path(post, path = "/v1/sims/{id}/recording/stop", params(("id" = String, Path)),
    responses((status = 200, body = RecordingStarted, description = "stopped, the file finished with its index"), (status = 202, body = RecordingStarted, description = "stopped; the file is still being written (its own backlog of messages) and is finished after it"), (status = 404, description = "no such simulation"), (status = 409, description = "not recording"), (status = 500, description = "the file could not be finished")))]
pub(super) async fn stop_recording(State(st): State<ApiState>, Path(id): Path<String>) -> Response {
    let reg = st.registry.clone();
    let i = id.clone();
    match tokio::task::spawn_blocking(move || reg.stop_recording(&i)).await {
        Ok(Ok((name, true))) => recording_reply(StatusCode::OK, &id, &name),
        // Another recording's backlog is not the cause (each has its own lane): this one's is.
        Ok(Ok((name, false))) => recording_reply(StatusCode::ACCEPTED, &id, &name),
        Ok(Err(e)) => Problem::from(e).into_response(),
        Err(e) => join_failed("stop recording", &e),
    }
}
