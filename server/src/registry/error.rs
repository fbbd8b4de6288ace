//! Why an operation on the registry failed: one enum, mapped to HTTP statuses by the REST
//! layer and to error replies by the Zenoh control queryable.

/// Why an operation failed; the REST layer maps these to problem details.
#[derive(Debug, thiserror::Error)]
pub enum RegistryError {
    #[error("{0}")]
    Scenario(#[from] usm_core::ScenarioError),
    #[error("no simulation {0:?} on this server")]
    NotFound(String),
    #[error("limit reached: {what} (limit {limit})")]
    Limit { what: &'static str, field: &'static str, limit: String },
    #[error("{0}")]
    Conflict(String),
    #[error("{0}")]
    Forbidden(String),
    /// The simulation alone needs more CPU than a scheduler worker has (422, naming the
    /// field to lower).
    #[error("{1}")]
    TooHeavy(&'static str, String),
    /// The simulation's lock is held by a step that does not return (503: try again).
    #[error("{0}")]
    Busy(String),
    /// The server has no CPU left for this (429): its realtime simulations would get late.
    #[error("the server is full: {0}")]
    Full(String),
    #[error("zenoh: {0}")]
    Bus(String),
    #[error("recording: {0}")]
    Recording(String),
}
