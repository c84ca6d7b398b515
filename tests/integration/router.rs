//! Client mode through a Zenoh router, as deploy/README.md describes for
//! several hosts: here the router is a Zenoh session in router mode inside the
//! test (the same routing code as `zenohd`), on 127.0.0.1.

use crate::support::{self, assert_same_bytes, Proc};
use std::time::Duration;
use zenoh::Wait;

/// A Zenoh router listening on `endpoint`, no multicast scouting.
fn router(endpoint: &str) -> zenoh::Session {
    let mut config = zenoh::Config::default();
    config.insert_json5("mode", r#""router""#).unwrap();
    config.insert_json5("listen/endpoints", &format!(r#"["{endpoint}"]"#)).unwrap();
    config.insert_json5("scouting/multicast/enabled", "false").unwrap();
    zenoh::open(config).wait().expect("opening the router session")
}

#[test]
fn launch_in_client_mode_through_a_router_matches_sim() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let endpoint = support::free_endpoint();
    let router = router(&endpoint);
    let (d1, d2) = (dir.path().join("client"), dir.path().join("sim"));
    let run = support::unique_run("router");
    let launch = Proc::spawn(
        args![
            "launch",
            &scen,
            "--out",
            &d1,
            "--horizon",
            "1",
            "--mode",
            "client",
            "--connect",
            &endpoint,
            "--run",
            &run
        ],
        dir.path(),
    );
    support::run(args!["sim", &scen, "--out", &d2, "--horizon", "1"], dir.path(), Duration::from_secs(60))
        .assert_success("formation sim");
    launch.finish(Duration::from_secs(90)).assert_success("formation launch --mode client");
    assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));
    router.close().wait().expect("closing the router");
}
