//! Zenoh key expressions: part of the product (ARCHITECTURE.md lists them). One module
//! for the server and the clients, so that they cannot drift apart.

pub const ROOT: &str = "usm/v1";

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
