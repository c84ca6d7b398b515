//! Client mode through Zenoh routers, as deploy/README.md describes for
//! several hosts: here each router is a Zenoh session in router mode inside the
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

/// A router from the shipped `deploy/zenohd.json5`, with only its endpoints
/// replaced (the file listens on every interface; tests use loopback only).
fn shipped_router(listen: &str, connect: &[&str]) -> zenoh::Session {
    let path = support::workspace_root().join("deploy/zenohd.json5");
    let mut config = zenoh::Config::from_file(&path)
        .unwrap_or_else(|e| panic!("{}: not a zenoh 1.10 configuration: {e}", path.display()));
    config.insert_json5("listen/endpoints", &format!(r#"["{listen}"]"#)).unwrap();
    let connect: Vec<String> = connect.iter().map(|c| format!(r#""{c}""#)).collect();
    config.insert_json5("connect/endpoints", &format!("[{}]", connect.join(","))).unwrap();
    zenoh::open(config).wait().expect("opening a router from deploy/zenohd.json5")
}

/// deploy/README.md's two-site layout on one machine: routers A and B (from
/// the shipped config, B connected to A), plant and leader clients of A, the
/// four agents clients of B, each started by hand as the guide says. The run
/// crosses the router overlay and gives the same bytes as `formation sim`.
#[test]
fn processes_on_two_routers_match_sim() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let (a, b) = (support::free_endpoint(), support::free_endpoint());
    let router_a = shipped_router(&a, &[]);
    let router_b = shipped_router(&b, &[&a]);
    let run = support::unique_run("routers");
    let (d1, d2) = (dir.path().join("routers"), dir.path().join("sim"));
    let client = |router: &str| args!["--mode", "client", "--connect", router, "--run", &run];
    let mut plant_args = args!["plant", &scen, "--out", &d1, "--horizon", "1"];
    plant_args.extend(client(&a));
    let plant = Proc::spawn(plant_args, dir.path());
    // As the guide says: no scenario file for the leader and the agents.
    let mut others = Vec::new();
    let mut leader_args = args!["leader"];
    leader_args.extend(client(&a));
    others.push(Proc::spawn(leader_args, dir.path()));
    for i in 1..=4 {
        let mut agent_args = args!["agent", "--id", i.to_string()];
        agent_args.extend(client(&b));
        others.push(Proc::spawn(agent_args, dir.path()));
    }
    support::run(args!["sim", &scen, "--out", &d2, "--horizon", "1", "--no-plot"], dir.path(), Duration::from_secs(60))
        .assert_success("formation sim");
    plant.finish(Duration::from_secs(90)).assert_success("formation plant through router A");
    for p in others {
        p.finish(Duration::from_secs(30)).assert_success("leader or agent through the routers");
    }
    assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));
    router_b.close().wait().expect("closing router B");
    router_a.close().wait().expect("closing router A");
}
