//! Small helpers for the server's own threads: bounded joins and panic payloads.
//!
//! Owns nothing; depends on nothing else in the crate (every room may use it).

use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Join a thread that was asked to stop, waiting at most until `deadline`.
pub fn join_until(t: JoinHandle<()>, deadline: Instant, what: &str) {
    while !t.is_finished() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(2));
    }
    if t.is_finished() {
        let _ = t.join();
    } else {
        tracing::warn!("{what} did not stop in time");
    }
}

/// The text of a panic's payload.
pub fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = panic.downcast_ref::<&str>() {
        (*s).to_owned()
    } else if let Some(s) = panic.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic without a message".to_owned()
    }
}
