//! Who may send a request: the `Host` and `Origin` rules (DNS rebinding, cross-site
//! forms), the bearer token on mutating requests, the body size limit with a JSON answer.

use axum::extract::{Request, State};
use axum::http::{header, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::common::{too_large, ApiState, Problem};

/// The host part of a `Host` header value or of an origin's authority: no port, no
/// brackets, lower case.
pub(super) fn host_part(authority: &str) -> String {
    let a = authority.trim();
    let host = if let Some(rest) = a.strip_prefix('[') {
        rest.split(']').next().unwrap_or("")
    } else if a.matches(':').count() > 1 {
        a // a bare IPv6 address
    } else {
        a.split(':').next().unwrap_or("")
    };
    host.to_ascii_lowercase()
}

pub(super) fn host_allowed(st: &ApiState, host: &str) -> bool {
    st.allowed_hosts.iter().any(|h| h == "*" || h == host)
}

pub(super) fn forbidden(detail: String, field: &str) -> Response {
    Problem::new(StatusCode::FORBIDDEN, detail).field(field).into_response()
}

/// Who may send this request: the `Host` it names must be one of ours (a DNS-rebinding
/// page names its own), and a mutating request from a browser must come from one of our
/// origins and be JSON (a cross-site form or `text/plain` post is a "simple" request that
/// no CORS preflight stops).
pub(super) fn check_origin(st: &ApiState, req: &Request, mutating: bool) -> Result<(), Response> {
    let headers = req.headers();
    if let Some(host) = headers.get(header::HOST) {
        let host = host_part(host.to_str().unwrap_or("\u{fffd}"));
        if !host_allowed(st, &host) {
            return Err(forbidden(
                format!("Host {host:?} is not one this server answers to; start usmd with --allowed-host {host} to allow it"),
                "Host",
            ));
        }
    }
    if !mutating {
        return Ok(());
    }
    if let Some(origin) = headers.get(header::ORIGIN) {
        let origin = origin.to_str().unwrap_or("null");
        let authority = origin.strip_prefix("http://").or_else(|| origin.strip_prefix("https://"));
        let ok = authority.is_some_and(|a| host_allowed(st, &host_part(a.split('/').next().unwrap_or(""))));
        if !ok {
            return Err(forbidden(
                format!(
                    "Origin {origin:?} may not change anything on this server (allowed hosts: {})",
                    st.allowed_hosts.join(", ")
                ),
                "Origin",
            ));
        }
    }
    if let Some(ct) = headers.get(header::CONTENT_TYPE) {
        let ct = ct.to_str().unwrap_or("");
        let essence = ct.split(';').next().unwrap_or("").trim().to_ascii_lowercase();
        if essence != "application/json" {
            return Err(Problem::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                format!("content type {ct:?}: this endpoint takes application/json (curl: -H 'Content-Type: application/json')"),
            )
            .field("Content-Type")
            .into_response());
        }
    }
    Ok(())
}

/// Host and origin rules, bearer token on mutating requests, body size limit with a JSON
/// answer.
pub(super) async fn guard(State(st): State<ApiState>, req: Request, next: Next) -> Response {
    // A refusal leaves the request's body unread, and hyper then closes the connection:
    // the answer must say so, or a client's next request on it is lost.
    let has_body = req.headers().contains_key(header::TRANSFER_ENCODING)
        || req.headers().get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).is_some_and(|v| v.trim() != "0");
    let refuse = |mut r: Response| {
        if has_body {
            r.headers_mut().insert(header::CONNECTION, header::HeaderValue::from_static("close"));
        }
        r
    };
    let mutating = !matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    if let Err(r) = check_origin(&st, &req, mutating) {
        return refuse(r);
    }
    if mutating {
        if let Some(token) = &st.api_token {
            let ok = req
                .headers()
                .get(header::AUTHORIZATION)
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.strip_prefix("Bearer "))
                .is_some_and(|t| constant_time_eq(t.as_bytes(), token.as_bytes()));
            if !ok {
                let mut r =
                    Problem::new(StatusCode::UNAUTHORIZED, "this endpoint needs 'Authorization: Bearer <token>'")
                        .into_response();
                r.headers_mut().insert(header::WWW_AUTHENTICATE, header::HeaderValue::from_static("Bearer"));
                return refuse(r);
            }
        }
    }
    let limit = st.registry.limits.max_body_bytes;
    if let Some(len) =
        req.headers().get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<usize>().ok())
    {
        if len > limit {
            return refuse(too_large(limit));
        }
    }
    if !has_body {
        return next.run(req).await;
    }
    // Read the body here (within the limit; the listener's timeouts bound the wait), so that
    // a handler that answers without reading it (an unknown id, an endpoint that takes no
    // body) leaves nothing unread on the connection.
    let (parts, body) = req.into_parts();
    match axum::body::to_bytes(body, limit).await {
        Ok(bytes) => next.run(Request::from_parts(parts, axum::body::Body::from(bytes))).await,
        Err(e) => refuse(super::common::body_refused(&e, limit)),
    }
}

pub(super) fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}
