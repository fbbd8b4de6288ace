#![allow(clippy::expect_used)]
//! The `usm` binary as a user runs it: help, and clear errors for bad files (no server
//! needed). Also makes `cargo test` build the binary that the Python tests run.

use std::process::{Command, Output};

fn usm(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_usm")).args(args).output().expect("running usm")
}

#[test]
fn help_lists_the_commands() {
    let out = usm(&["--help"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    // The lines of the "Commands:" section: name, then what it does.
    let commands: Vec<(&str, &str)> = text
        .lines()
        .skip_while(|l| l.trim() != "Commands:")
        .skip(1)
        .take_while(|l| l.starts_with("  "))
        .filter_map(|l| l.trim().split_once(char::is_whitespace).map(|(c, d)| (c, d.trim())))
        .collect();
    for cmd in ["list", "watch", "create", "delete", "pause", "resume", "reset", "step", "dump", "control"] {
        let described = commands.iter().find(|(c, _)| *c == cmd).map(|(_, d)| *d);
        assert!(described.is_some_and(|d| !d.is_empty()), "{cmd} missing or undescribed in:\n{text}");
    }
}

#[test]
fn a_missing_recording_is_a_clear_error() {
    let out = usm(&["dump", "/nonexistent/usm-session.mcap"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/usm-session.mcap"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn a_missing_zenoh_config_is_a_clear_error() {
    let out = usm(&["--zenoh-config", "/nonexistent/client.json5", "list"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/client.json5"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}
