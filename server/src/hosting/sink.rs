//! Where a hosted simulation's messages are recorded. The hosting state machine only says
//! what to record and when; the recording room (`crate::recording`) implements this with
//! an MCAP file written by its own thread.

use std::time::Duration;

use usm_proto::vocab::Topic;

/// An open recording of one simulation.
pub trait RecordSink: Send + std::fmt::Debug {
    /// The recording's file name (what REST lists and serves).
    fn name(&self) -> String;
    /// Queue one message; never blocks (a full queue drops and counts it).
    fn record(&mut self, topic: Topic, log_time_ns: u64, wall_ns: u64, data: Vec<u8>);
    /// Messages dropped so far.
    fn lost(&self) -> u64;
    /// Why the recorder ended it (a write error, a size or duration limit), if it did.
    fn ended(&self) -> Option<String>;
    /// Finish the file (summary, index), waiting at most `timeout`.
    fn close(self: Box<Self>, timeout: Duration) -> Result<(), CloseError>;
    /// Drop the file (a create that failed after opening it).
    fn discard(self: Box<Self>);
}

/// Why closing a recording did not finish its file.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CloseError {
    /// Still being written after the timeout; the recorder finishes it later.
    #[error("recording {0} is still being written; it will be complete shortly")]
    Pending(String),
    #[error("{0}")]
    Failed(String),
}
