#![allow(clippy::unwrap_used)]
//! The commented example config parses and resolves; precedence of the command line.

use usm_server::config::{ServeArgs, ServeConfig};

fn example() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("usmd.example.toml")
}

#[test]
fn example_config_parses() {
    let c = ServeConfig::resolve(ServeArgs { config: Some(example()), ..Default::default() }).unwrap();
    assert_eq!(c.http.to_string(), "127.0.0.1:8080");
    assert_eq!(c.zenoh_listen.as_deref(), Some("tcp/127.0.0.1:7447"));
    assert_eq!(c.limits.max_sims, 2000);
    assert!(!c.demo);
    assert_eq!(c.cpu_latency_us, None);
    assert!(c.zenoh().is_ok());
    assert_eq!(c.limits, usm_server::config::Limits::default(), "the example shows the defaults");
    assert_eq!(c.allowed_hosts, ["127.0.0.1", "::1", "localhost"]);
}

#[test]
fn failpoints_parse_or_name_what_is_wrong() {
    use usm_server::config::Failpoints;
    let f = Failpoints::parse("step-panic=boom@30").unwrap();
    assert_eq!(f.step_panic_of("boom"), Some(30));
    assert_eq!(f.step_panic_of("other"), None);
    assert!(Failpoints::parse("").unwrap().step_panic.is_none());
    assert!(Failpoints::parse("step-panic=boom").unwrap_err().contains("step-panic=NAME@STEP"));
    assert!(Failpoints::parse("crash").unwrap_err().contains("unknown failpoint"));
    let f = Failpoints::parse("step-panic=a@1, step-hang=b@2").unwrap();
    assert_eq!((f.step_panic_of("a"), f.step_hang_of("b"), f.step_hang_of("a")), (Some(1), Some(2), None));
    assert!(Failpoints::parse("step-hang=b").unwrap_err().contains("step-hang=NAME@STEP"));
}

#[test]
fn command_line_wins_over_the_file_and_unknown_keys_fail() {
    let args = ServeArgs {
        config: Some(example()),
        http: Some("127.0.0.1:9999".parse().unwrap()),
        max_sims: Some(7),
        server_id: Some("lab1".into()),
        ..Default::default()
    };
    let c = ServeConfig::resolve(args).unwrap();
    assert_eq!(c.http.port(), 9999);
    assert_eq!(c.limits.max_sims, 7);
    assert_eq!(c.server_id, "lab1");
    let c = ServeConfig::resolve(ServeArgs { cpu_latency_us: Some(0), ..Default::default() }).unwrap();
    assert_eq!(c.cpu_latency_us, Some(0));

    let dir = std::env::temp_dir().join(format!("usmd-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "htpp = \"127.0.0.1:1\"\n").unwrap();
    let err = ServeConfig::resolve(ServeArgs { config: Some(bad), ..Default::default() }).unwrap_err();
    assert!(err.to_string().contains("htpp"), "{err}");
    let bad_id = ServeConfig::resolve(ServeArgs { server_id: Some("a/b".into()), ..Default::default() });
    assert!(bad_id.is_err());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_zenoh_config_file_is_passed_through_and_explicit_endpoints_override_it() {
    let dir = std::env::temp_dir().join(format!("usmd-zcfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("zenoh.json5");
    std::fs::write(&file, "{ mode: \"client\", connect: { endpoints: [\"tcp/127.0.0.1:7999\"] }, scouting: { multicast: { enabled: false } } }").unwrap();
    let c = ServeConfig::resolve(ServeArgs {
        zenoh_config: Some(file.clone()),
        zenoh_listen: Some("none".into()),
        ..Default::default()
    })
    .unwrap();
    let z = c.zenoh().unwrap();
    let mode = z.get_json("mode").unwrap();
    assert!(mode.contains("client"), "{mode}");
    let connect = z.get_json("connect/endpoints").unwrap();
    assert!(connect.contains("7999"), "{connect}");
    let c = ServeConfig::resolve(ServeArgs {
        zenoh_config: Some(file),
        zenoh_connect: vec!["tcp/127.0.0.1:7000".into()],
        ..Default::default()
    })
    .unwrap();
    let connect = c.zenoh().unwrap().get_json("connect/endpoints").unwrap();
    assert!(connect.contains("7000") && !connect.contains("7999"), "{connect}");
    // The file's own listen endpoints stay unless --zenoh-listen is given (TLS listeners
    // live in such files).
    let listening = dir.join("listen.json5");
    std::fs::write(&listening, "{ mode: \"peer\", listen: { endpoints: [\"tls/127.0.0.1:7998\"] } }").unwrap();
    let c = ServeConfig::resolve(ServeArgs { zenoh_config: Some(listening.clone()), ..Default::default() }).unwrap();
    let listen = c.zenoh().unwrap().get_json("listen/endpoints").unwrap();
    assert!(listen.contains("tls/127.0.0.1:7998") && !listen.contains("7447"), "{listen}");
    let c = ServeConfig::resolve(ServeArgs {
        zenoh_config: Some(listening),
        zenoh_listen: Some("tcp/127.0.0.1:7997".into()),
        ..Default::default()
    })
    .unwrap();
    let listen = c.zenoh().unwrap().get_json("listen/endpoints").unwrap();
    assert!(listen.contains("7997") && !listen.contains("7998"), "{listen}");
    // A broken file names itself and the reason, without Zenoh's source location.
    let broken = dir.join("broken.json5");
    std::fs::write(&broken, "{ mode: \"sideways\" }").unwrap();
    let c = ServeConfig::resolve(ServeArgs { zenoh_config: Some(broken), ..Default::default() }).unwrap();
    let err = c.zenoh().unwrap_err().to_string();
    assert!(err.contains("broken.json5") && err.contains("sideways") && !err.contains(".rs:"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
