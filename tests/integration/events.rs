//! Scenario `[[events]]` on real processes: the plant, leader and agents
//! switch at the event's step exactly, so a launch is byte-identical to
//! `formation sim` and `summary.json` lists what was applied.

use crate::distributed::{sim, spawn_launch_with};
use crate::support::{self, assert_same_bytes};
use std::time::Duration;

/// `scenarios/paper-dropout.toml` over 5 s (agent 3 leaves at step 4000),
/// launched with `extra` flags: byte-identical to `sim`, agent 3's columns
/// empty from the event on, edge (2, 4) filled from it, the event listed.
fn dropout_launch_matches_sim(tag: &str, extra: &[&str]) {
    let support::LaunchRun { dir, scenario: scen, launch_out: d1, sim_out: d2, endpoint, run } =
        support::LaunchRun::new("paper-dropout", tag);
    let mut flags = vec!["--no-plot"];
    flags.extend_from_slice(extra);
    let launch = spawn_launch_with(&scen, &d1, "5", &endpoint, &run, dir.path(), &flags);
    sim(&scen, &d2, "5", dir.path());
    launch.finish(Duration::from_secs(120)).assert_success("formation launch of the dropout");
    assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));
    let csv = support::read_csv(&d1.join("timeseries.csv"));
    assert_eq!(csv.rows.len(), 5001);
    let col = |name: &str| csv.header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name}"));
    let (p3, e24, c3, p4) = (col("p3_x"), col("e_2_4"), col("c3"), col("p4_x"));
    assert!(!csv.rows[3999][p3].is_empty() && csv.rows[3999][e24].is_empty(), "before the event");
    for row in &csv.rows[4000..] {
        assert!(row[p3].is_empty() && row[c3].is_empty(), "agent 3 absent from step 4000: {row:?}");
        assert!(!row[e24].is_empty() && !row[p4].is_empty(), "the repair edge and the others are there");
    }
    let ade: f64 = csv.rows[5000][col("ade")].parse().unwrap();
    assert!(ade <= 0.01, "the triangle holds: final ADE {ade}");
    let summary = support::read_json(&d1.join("summary.json"));
    let events = &summary["events"];
    assert_eq!(
        events,
        &serde_json::json!([{
            "step": 4000, "kind": "remove", "agent": 3,
            "edges_added": [[2, 4]], "edges_removed": [[2, 3], [3, 4], [1, 3]]
        }]),
        "{summary:#}"
    );
    assert_eq!(support::read_json(&d2.join("summary.json"))["events"], *events, "sim lists the same");
    assert!(summary.get("failure").is_none(), "{summary:#}");
}

#[test]
fn a_launch_with_an_agent_removed_matches_sim_byte_for_byte() {
    dropout_launch_matches_sim("dropout", &[]);
}

/// Agents 3 and 4 share a process: the process goes on for agent 4 after
/// agent 3's part ended.
#[test]
fn a_removed_agent_sharing_its_process_leaves_the_other_running() {
    dropout_launch_matches_sim("dropout-shared", &["--agents-per-process", "2"]);
}

/// `check` prints each event with the repair it needs; a run that ends
/// before an event warns that it does not apply and lists no event.
#[test]
fn check_prints_the_repair_and_a_short_run_skips_a_later_event() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-dropout");
    let o = support::run(args!["check", &scen], dir.path(), Duration::from_secs(30));
    o.assert_success("check");
    assert!(
        o.stdout.contains("event at step 4000 (t = 4.000 s): remove agent 3: edges removed (2, 3) (3, 4) (1, 3), repair adds (2, 4); then 3 agents, 3 edges"),
        "{}",
        o.stdout
    );
    let out = dir.path().join("short");
    let o = support::run(
        args!["sim", &scen, "--out", &out, "--horizon", "1", "--no-plot"],
        dir.path(),
        Duration::from_secs(30),
    );
    o.assert_success("a 1 s sim of the dropout");
    assert!(o.stderr.contains("does not apply") || o.stdout.contains("does not apply"), "{}{}", o.stdout, o.stderr);
    let summary = support::read_json(&out.join("summary.json"));
    assert!(summary.get("events").is_none(), "{summary:#}");
    let base = dir.path().join("base");
    support::run(
        args!["sim", support::scenario("paper-example2"), "--out", &base, "--horizon", "1", "--no-plot"],
        dir.path(),
        Duration::from_secs(30),
    )
    .assert_success("sim");
    assert_same_bytes(&out.join("timeseries.csv"), &base.join("timeseries.csv"));
}

/// Events run in lockstep only for now: a real-time launch of a scenario
/// with events is refused before anything starts, naming the file.
#[test]
fn a_real_time_launch_with_events_is_refused_up_front() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-dropout");
    let out = dir.path().join("rt");
    let o =
        support::run(args!["launch", &scen, "--out", &out, "--clock", "realtime"], dir.path(), Duration::from_secs(30));
    o.assert_failure("a real-time launch with events");
    assert!(o.stderr.contains("paper-dropout.toml: events: [[events]] run in lockstep only"), "{}", o.stderr);
    assert!(!out.join("timeseries.csv").exists(), "refused before anything ran");
}

/// The 16-agent polygon and the 3-D octahedron of the gallery lose an agent
/// on real processes (the repair closes ranks with degree − d edges, as
/// the engine tests check): byte-identical to `sim`.
#[test]
fn a_polygon_and_an_octahedron_losing_an_agent_launch_as_they_simulate() {
    for (name, agent) in [("polygon-16-double-integrator", 9), ("octahedron-3d", 6)] {
        let dir = support::tempdir();
        let scen = support::edited_copy(&support::scenario(name), dir.path(), "lose.toml", |t| {
            format!("{t}\n[[events]]\nstep = 400\nkind = \"remove\"\nagent = {agent}\n")
        });
        let (d1, d2) = (dir.path().join("launch"), dir.path().join("sim"));
        let run = support::unique_run(&format!("lose-{agent}"));
        let launch = spawn_launch_with(&scen, &d1, "0.8", &support::free_endpoint(), &run, dir.path(), &["--no-plot"]);
        sim(&scen, &d2, "0.8", dir.path());
        launch.finish(Duration::from_secs(120)).assert_success(&format!("launch of {name} losing agent {agent}"));
        assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));
        let summary = support::read_json(&d1.join("summary.json"));
        let ev = &summary["events"][0];
        assert_eq!((ev["step"].as_u64(), ev["agent"].as_u64()), (Some(400), Some(agent)), "{summary:#}");
        assert!(!ev["edges_removed"].as_array().unwrap().is_empty(), "{summary:#}");
    }
}
