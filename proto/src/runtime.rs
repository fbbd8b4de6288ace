//! Zenoh's own runtime threads, which it reads once from the `ZENOH_RUNTIME` environment
//! variable (RON) when a process first uses Zenoh.
//!
//! By default Zenoh runs five tokio runtimes (app, acc, tx, rx, net; six threads). A socket
//! belongs to the runtime whose task opened it, and a link's reading task runs on the rx
//! runtime: so each batch that arrives at a Zenoh client wakes the app runtime's thread
//! (which opened the connection and polls the socket; profiled, it spends its time in
//! `epoll_wait` and in waking the rx threads) and then an rx thread, two wake-ups per batch
//! on a loaded machine. Handing the rx, acc and net runtimes over to the app runtime (two
//! threads) makes that one wake-up. Measured on the 2-core machine with 500 simulations and
//! a subscriber of all 25,000 states/s (docs/performance-notes.md): the subscriber's CPU falls by about a
//! third (0.24-0.30 to 0.16-0.20 cores) and the latency's p99 by a tenth to a fifth.
//!
//! The tx runtime stays apart: usmd's control callbacks block while they step and publish
//! (a lockstep `step N`), and a transmit task queued behind them on the same runtime would
//! never drain the queue they fill (with tx handed over too, two end-to-end lockstep tests
//! timed out).

/// The `ZENOH_RUNTIME` that usm-sim's processes use unless the environment sets one.
pub const RECOMMENDED_ZENOH_RUNTIME: &str =
    "(rx: (handover: app), net: (handover: app), acc: (handover: app), app: (worker_threads: 2))";

/// Set `ZENOH_RUNTIME` to [`RECOMMENDED_ZENOH_RUNTIME`] unless it is set already (a user's
/// own choice wins; `ZENOH_RUNTIME='()'` gives Zenoh's defaults).
///
/// Call it first thing in `main`, before any thread starts and before any Zenoh call: Zenoh
/// reads the variable once, and changing the environment while other threads read it is
/// not safe.
pub fn use_recommended_zenoh_runtime() {
    if std::env::var_os("ZENOH_RUNTIME").is_none() {
        std::env::set_var("ZENOH_RUNTIME", RECOMMENDED_ZENOH_RUNTIME);
    }
}
