//! Zenoh key expressions: part of the product (ARCHITECTURE.md lists them). One module
//! for the server and the clients, so that they cannot drift apart. The names in them
//! come from [`crate::vocab`].

use crate::vocab::{CommandKind, Topic, CONTROL_SUFFIX, INFO_SUFFIX};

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
    Topic::State.key(id)
}
pub fn events(id: &str) -> String {
    Topic::Events.key(id)
}
pub fn cmd(id: &str, kind: CommandKind) -> String {
    kind.topic().key(id)
}
pub fn info(id: &str) -> String {
    format!("{ROOT}/sims/{id}/{INFO_SUFFIX}")
}
pub fn control(id: &str) -> String {
    format!("{ROOT}/sims/{id}/{CONTROL_SUFFIX}")
}
pub fn server(id: &str) -> String {
    format!("{ROOT}/servers/{id}")
}

pub const ALL_COMMANDS: &str = "usm/v1/sims/*/cmd/*";
pub const ALL_INFO: &str = "usm/v1/sims/*/info";
pub const ALL_CONTROL: &str = "usm/v1/sims/*/control";
pub const ALL_SERVERS: &str = "usm/v1/servers/*";
pub const ALL_SIMS: &str = "usm/v1/sims/*";
/// What precedes a simulation id in its keys (and its liveliness token).
pub const SIMS_PREFIX: &str = "usm/v1/sims/";
/// What precedes a server id in its liveliness token.
pub const SERVERS_PREFIX: &str = "usm/v1/servers/";

/// `usm/v1/sims/{id}/{rest}` -> (id, rest).
pub fn parse_sim_key(key: &str) -> Option<(&str, &str)> {
    let rest = key.strip_prefix(SIMS_PREFIX)?;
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
mod prefix_tests {
    use super::*;

    #[test]
    fn the_written_out_keys_agree_with_the_built_ones() {
        assert_eq!(format!("{SIMS_PREFIX}x-1"), sim_root("x-1"));
        assert_eq!(format!("{SERVERS_PREFIX}x"), server("x"));
        for all in [ALL_COMMANDS, ALL_INFO, ALL_CONTROL, ALL_SIMS] {
            assert!(all.starts_with(SIMS_PREFIX), "{all}");
        }
        assert_eq!(ALL_INFO, info("*"));
        assert_eq!(ALL_CONTROL, control("*"));
        assert_eq!(ALL_SIMS, sim_root("*"));
        assert_eq!(ALL_SERVERS, server("*"));
        assert_eq!(ALL_COMMANDS, format!("{SIMS_PREFIX}*/cmd/*"));
        for k in crate::vocab::CommandKind::ALL {
            assert!(cmd("a", k).starts_with(&ALL_COMMANDS.replace('*', "a")[..ALL_COMMANDS.len() - 1]));
        }
    }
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
