#![allow(clippy::unwrap_used, clippy::expect_used)]

//! The server's rooms and what each may use (ARCHITECTURE.md, "The server's rooms"): this
//! test reads `server/src`, builds the graph of `crate::`, `super::` and `self::` references
//! between modules (test code excluded), and fails on an import cycle, between modules or
//! between rooms (top-level modules), on a module that does not say what it owns in its
//! first lines, and on I/O in the hosting room. Run it alone with
//! `cargo test -p usm-server --test layering`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

type Graph = BTreeMap<String, BTreeSet<String>>;

fn src_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

/// Every module file of the crate with its module path (`registry::entry`); `lib` and
/// `main` are the crate roots.
fn modules() -> BTreeMap<String, String> {
    fn walk(dir: &Path, prefix: &[String], out: &mut BTreeMap<String, String>) {
        let mut entries: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
        entries.sort();
        for p in entries {
            let name = p.file_stem().unwrap().to_string_lossy().into_owned();
            if p.is_dir() {
                let mut pre = prefix.to_vec();
                pre.push(name);
                walk(&p, &pre, out);
            } else if p.extension().is_some_and(|e| e == "rs") {
                let mut path = prefix.to_vec();
                if name != "mod" {
                    path.push(name);
                }
                let module = if path.is_empty() { "crate".to_owned() } else { path.join("::") };
                out.insert(module, std::fs::read_to_string(&p).unwrap());
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(&src_dir(), &[], &mut out);
    out
}

/// The source without its test module (from the first `#[cfg(test)]` on).
fn without_tests(text: &str) -> &str {
    text.find("#[cfg(test)]").map_or(text, |i| &text[..i])
}

/// The module paths a file refers to, resolved against `module` and cut to modules that
/// exist (`crate::registry::Entry` is a reference to `registry`).
fn references(module: &str, text: &str, known: &BTreeSet<String>) -> BTreeSet<String> {
    let code: String =
        without_tests(text).lines().filter(|l| !l.trim_start().starts_with("//")).collect::<Vec<_>>().join("\n");
    let parent = |m: &str| m.rsplit_once("::").map_or(String::new(), |(p, _)| p.to_owned());
    let mut out = BTreeSet::new();
    for (anchor, base) in [("crate::", String::new()), ("super::", parent(module)), ("self::", module.to_owned())] {
        let mut rest = code.as_str();
        while let Some(i) = rest.find(anchor) {
            let before = rest[..i].chars().last();
            rest = &rest[i + anchor.len()..];
            if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':') {
                continue; // `usm_server::crate::` does not occur; `x::super::` is not ours
            }
            // `a::b::C`, or a group `{a, b::c}` (one level).
            let paths: Vec<String> = if let Some(group) = rest.strip_prefix('{') {
                let end = group.find('}').unwrap_or(0);
                group[..end].split(',').map(|p| p.trim().to_owned()).filter(|p| !p.is_empty()).collect()
            } else {
                let end = rest.find(|c: char| !(c.is_alphanumeric() || c == '_' || c == ':')).unwrap_or(rest.len());
                vec![rest[..end].to_owned()]
            };
            for p in paths {
                let mut full: Vec<String> = if base.is_empty() { Vec::new() } else { vec![base.clone()] };
                full.extend(p.split("::").filter(|s| !s.is_empty() && *s != "self").map(str::to_owned));
                // The longest prefix that is a module.
                let target = (1..=full.len())
                    .rev()
                    .map(|k| full[..k].join("::"))
                    .find(|m| known.contains(m))
                    .unwrap_or_else(|| if base.is_empty() { "crate".to_owned() } else { base.clone() });
                if target != module && target != "crate" {
                    out.insert(target);
                }
            }
        }
    }
    out
}

fn graph() -> (BTreeMap<String, String>, Graph) {
    let mods = modules();
    let known: BTreeSet<String> = mods.keys().cloned().collect();
    let g = mods.iter().map(|(m, text)| (m.clone(), references(m, text, &known))).collect();
    (mods, g)
}

/// A cycle of `g`, if it has one (as the path that closes it).
fn find_cycle(g: &Graph) -> Option<Vec<String>> {
    fn visit(n: &str, g: &Graph, state: &mut BTreeMap<String, u8>, stack: &mut Vec<String>) -> Option<Vec<String>> {
        match state.get(n) {
            Some(1) => {
                let i = stack.iter().position(|s| s == n).unwrap_or(0);
                let mut c = stack[i..].to_vec();
                c.push(n.to_owned());
                return Some(c);
            }
            Some(_) => return None,
            None => {}
        }
        state.insert(n.to_owned(), 1);
        stack.push(n.to_owned());
        for m in g.get(n).into_iter().flatten() {
            if let Some(c) = visit(m, g, state, stack) {
                return Some(c);
            }
        }
        stack.pop();
        state.insert(n.to_owned(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for n in g.keys() {
        if let Some(c) = visit(n, g, &mut state, &mut Vec::new()) {
            return Some(c);
        }
    }
    None
}

fn room(m: &str) -> String {
    m.split("::").next().unwrap_or(m).to_owned()
}

#[test]
fn no_module_of_the_server_imports_in_a_cycle() {
    let (_, g) = graph();
    assert!(g.len() > 20, "found only {} modules", g.len());
    if let Some(c) = find_cycle(&g) {
        panic!("import cycle between modules: {}", c.join(" -> "));
    }
}

#[test]
fn no_room_of_the_server_imports_in_a_cycle() {
    let (_, g) = graph();
    let mut rooms = Graph::new();
    for (m, targets) in &g {
        let entry = rooms.entry(room(m)).or_default();
        for t in targets {
            if room(t) != room(m) {
                entry.insert(room(t));
            }
        }
    }
    if let Some(c) = find_cycle(&rooms) {
        panic!("import cycle between rooms: {}", c.join(" -> "));
    }
    // The rooms' order as ARCHITECTURE.md draws it: lower rooms never use higher ones.
    let order = [
        "threads",
        "directory",
        "hosting",
        "recording",
        "scheduler",
        "config",
        "replay",
        "foxglove_live",
        "registry",
        "bus",
        "http",
        "batch",
        "serve",
    ];
    for (r, uses) in rooms.iter().filter(|(r, _)| *r != "lib" && *r != "main") {
        let Some(i) = order.iter().position(|o| o == r) else { panic!("room {r} is not in the drawn order") };
        for u in uses {
            let j = order.iter().position(|o| o == u).unwrap_or(usize::MAX);
            assert!(j < i, "{r} uses {u}, which is drawn above it");
        }
    }
}

#[test]
fn every_module_says_what_it_is_in_its_first_lines() {
    for (m, text) in modules() {
        if m == "main" {
            continue;
        }
        assert!(text.trim_start().starts_with("//!"), "module {m} does not start with a `//!` comment");
    }
}

/// The hosting room is the state machine only: no bus, HTTP, files, threads or clocks of
/// its own (its clocks are injected; `clock.rs` is where the real ones are read).
#[test]
fn the_hosting_room_does_no_io() {
    for (m, text) in modules() {
        if room(&m) != "hosting" {
            continue;
        }
        let code = without_tests(&text);
        for banned in ["zenoh", "axum", "mcap", "tokio", "std::thread", "std::fs", "std::net"] {
            assert!(!code.contains(banned), "{m} uses {banned}");
        }
        if m != "hosting::clock" {
            for banned in ["Instant::now()", "SystemTime::now()"] {
                assert!(!code.contains(banned), "{m} reads the clock itself ({banned}); use its injected Clock");
            }
        }
    }
}

#[test]
fn the_scheduler_knows_simulations_only_as_jobs() {
    let (_, g) = graph();
    for (m, targets) in &g {
        if room(m) == "scheduler" {
            let outside: Vec<&String> = targets.iter().filter(|t| room(t) != "scheduler" && *t != "threads").collect();
            assert!(outside.is_empty(), "{m} uses {outside:?}");
        }
    }
}
