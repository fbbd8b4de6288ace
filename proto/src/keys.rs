//! Zenoh key expressions: part of the product (ARCHITECTURE.md lists them). One module
//! for the server and the clients, so that they cannot drift apart.

pub const ROOT: &str = "usm/v1";

/// The Zenoh user name of usm-sim's user/password authentication: a server started with
/// `--api-token T` accepts Zenoh peers that present user `usm` and password `T` (and
/// presents them itself, so that a second server with the same token can join).
pub const ZENOH_AUTH_USER: &str = "usm";

/// The Zenoh config entries (key, json5 value) that present the token as credentials.
pub fn zenoh_credentials(token: &str) -> [(&'static str, String); 2] {
    let json = |s: &str| serde_json::to_string(s).unwrap_or_default();
    [("transport/auth/usrpwd/user", json(ZENOH_AUTH_USER)), ("transport/auth/usrpwd/password", json(token))]
}

pub fn sim_root(id: &str) -> String {
    format!("{ROOT}/sims/{id}")
}
pub fn state(id: &str) -> String {
    format!("{ROOT}/sims/{id}/state")
}
pub fn events(id: &str) -> String {
    format!("{ROOT}/sims/{id}/events")
}
pub fn cmd(id: &str, kind: &str) -> String {
    format!("{ROOT}/sims/{id}/cmd/{kind}")
}
pub fn info(id: &str) -> String {
    format!("{ROOT}/sims/{id}/info")
}
pub fn control(id: &str) -> String {
    format!("{ROOT}/sims/{id}/control")
}
pub fn server(id: &str) -> String {
    format!("{ROOT}/servers/{id}")
}

pub const ALL_COMMANDS: &str = "usm/v1/sims/*/cmd/*";
pub const ALL_INFO: &str = "usm/v1/sims/*/info";
pub const ALL_CONTROL: &str = "usm/v1/sims/*/control";
pub const ALL_SERVERS: &str = "usm/v1/servers/*";
pub const ALL_SIMS: &str = "usm/v1/sims/*";

/// `usm/v1/sims/{id}/{rest}` -> (id, rest).
pub fn parse_sim_key(key: &str) -> Option<(&str, &str)> {
    let rest = key.strip_prefix("usm/v1/sims/")?;
    rest.split_once('/')
}

/// The server id a simulation id was issued by (`{server}-{n}`).
pub fn issuing_server(sim_id: &str) -> Option<&str> {
    sim_id.rsplit_once('-').map(|(s, _)| s)
}

/// A Zenoh error's text without the source location Zenoh appends to it
/// (" at /root/.cargo/registry/.../lib.rs:1484."), which tells a user nothing.
pub fn zenoh_error_text(text: &str) -> &str {
    if let Some(i) = text.rfind(" at ") {
        let tail = text[i + 4..].trim_end_matches('.');
        if tail
            .rsplit_once(".rs:")
            .is_some_and(|(_, line)| !line.is_empty() && line.bytes().all(|b| b.is_ascii_digit()))
        {
            return &text[..i];
        }
    }
    text
}

#[cfg(test)]
mod error_text_tests {
    use super::zenoh_error_text;

    #[test]
    fn strips_only_a_trailing_source_location() {
        assert_eq!(
            zenoh_error_text("No such file (os error 2) at /root/.cargo/x/src/lib.rs:1507."),
            "No such file (os error 2)"
        );
        assert_eq!(zenoh_error_text("bad value at line 3"), "bad value at line 3");
        assert_eq!(zenoh_error_text("plain"), "plain");
    }
}
