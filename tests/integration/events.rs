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

/// In real time an event applies at its step's tick: the 5 ms square
/// (tests/integration/realtime.rs) loses agent 1, the tracking agent, at
/// t = 2 s. From that tick the plant holds agent 1 at zero and records no
/// row of it (nor counts its missing controls), agent 2 tracks the target,
/// the triangle forms, and agent 1's process leaves. Overruns are tolerated
/// (`--overrun-limit 1`): this checks the events, not the machine's clock;
/// the bounds are far from what the in-process run gives.
#[test]
fn a_real_time_launch_closes_ranks_and_hands_tracking_over_at_the_tick() {
    let dir = support::tempdir();
    let scen = support::edited_copy(&support::scenario("square-realtime"), dir.path(), "rt-drop.toml", |t| {
        format!("{t}\n[[events]]\nstep = 400\nkind = \"remove\"\nagent = 1\n")
    });
    let out = dir.path().join("rt");
    let run = support::unique_run("rt-events");
    let argv = args![
        "launch",
        &scen,
        "--out",
        &out,
        "--horizon",
        "5",
        "--clock",
        "realtime",
        "--overrun-limit",
        "1",
        "--no-plot",
        "--run",
        &run
    ];
    let o = support::run(argv, dir.path(), Duration::from_secs(120));
    o.assert_success("a real-time launch with a remove event");
    assert!(
        !o.stderr.contains("still here after the run"),
        "agent 1's process left: {}",
        support::tail(&o.stderr, 3000)
    );
    let summary = support::read_json(&out.join("summary.json"));
    let ev = &summary["events"][0];
    assert_eq!((ev["step"].as_u64(), ev["agent"].as_u64(), ev["tracking"].as_u64()), (Some(400), Some(1), Some(2)));
    let zero = summary["realtime"]["zero_control"][0].as_u64().unwrap();
    assert!(zero <= 50, "the 601 ticks after its removal are not missed controls: {zero}");
    let csv = support::read_csv(&out.join("timeseries.csv"));
    assert_eq!(csv.rows.len(), 1001);
    let col = |name: &str| csv.header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name}"));
    let (p1, e24, ade, sigma) = (col("p1_x"), col("e_2_4"), col("ade"), col("sigma_min"));
    assert!(!csv.rows[399][p1].is_empty() && csv.rows[399][e24].is_empty(), "before the event");
    assert!(csv.rows[400..].iter().all(|r| r[p1].is_empty() && !r[e24].is_empty()), "agent 1 absent, (2, 4) there");
    let last = &csv.rows[1000];
    let (ade, sigma): (f64, f64) = (last[ade].parse().unwrap(), last[sigma].parse().unwrap());
    assert!(ade <= 0.01, "final ADE {ade} (in process 2.2e-4)");
    assert!((sigma - 1.0).abs() <= 0.1, "the triangle's σ_min {sigma}, not the square's 0.77");
    let e_r = |row: &Vec<String>| -> f64 {
        let (x, y): (f64, f64) = (row[col("e_r_x")].parse().unwrap(), row[col("e_r_y")].parse().unwrap());
        x.hypot(y)
    };
    assert!(e_r(&csv.rows[400]) > 0.5, "e_r is agent 2's from the event: {}", e_r(&csv.rows[400]));
    assert!(e_r(last) < 0.3, "and agent 2 closes on the target: {}", e_r(last));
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

/// `launch --on-loss continue` of `name` over `horizon` s with `extra`
/// flags; `victim` (a launcher's child name: `agent 3`, `agents 3-4`) is
/// killed with SIGKILL after the plant's progress line of step 1000 (plus a
/// jitter: the step differs from run to run). Returns the run's directory,
/// its scenario and output, and the launch's outcome.
fn kill_under_continue(
    name: &str,
    horizon: &str,
    victim: &str,
    extra: &[&str],
) -> (support::TempDir, std::path::PathBuf, std::path::PathBuf, support::Output) {
    let support::LaunchRun { dir, scenario: scen, launch_out: d1, endpoint, run, .. } =
        support::LaunchRun::new(name, &format!("continue-{}", victim.replace(' ', "-")));
    let mut flags = vec!["--no-plot", "--on-loss", "continue"];
    flags.extend_from_slice(extra);
    let launch = spawn_launch_with(&scen, &d1, horizon, &endpoint, &run, dir.path(), &flags);
    past_step_1000(&launch);
    std::thread::sleep(Duration::from_millis(u64::from(std::process::id() % 100)));
    let pid = crate::restart::newest_pid(&launch, victim).expect("the victim's pid");
    assert!(support::signal(pid as i32, "KILL"), "kill -9 {victim}");
    let o = launch.finish(Duration::from_secs(120));
    (dir, scen, d1, o)
}

/// Returns once the plant of `launch` has logged its progress at step 1000.
fn past_step_1000(launch: &support::Proc) {
    launch
        .wait_stderr(Duration::from_secs(60), |l| l.contains("plant: progress step=1000 "))
        .unwrap_or_else(|| panic!("no step 1000:\n{}", support::tail(&launch.stderr(), 6000)));
}

/// A launch of `scen` over `horizon` s recording `dir/run.mcap`, past its
/// step 1000 (for live changes): the launch and the recording's path.
fn recorded_launch(
    scen: &std::path::Path,
    out: &std::path::Path,
    horizon: &str,
    endpoint: &str,
    run: &str,
    dir: &std::path::Path,
) -> (support::Proc, std::path::PathBuf) {
    let mcap = dir.join("run.mcap");
    let record = mcap.to_str().expect("a UTF-8 temp path");
    let launch = spawn_launch_with(scen, out, horizon, endpoint, run, dir, &["--no-plot", "--record", record]);
    past_step_1000(&launch);
    (launch, mcap)
}

/// The events of a `summary.json` as the `[[events]]` tables a user pastes
/// into the scenario: the keys a scenario takes (not the derived edges).
fn pasted_events(summary: &serde_json::Value) -> String {
    let mut toml = String::new();
    for ev in summary["events"].as_array().expect("events") {
        toml.push_str(&format!("\n[[events]]\nstep = {}\nkind = {}\n", ev["step"], ev["kind"]));
        let keys = ["agent", "tracking", "factor", "died", "p0", "v0", "delay", "upsilon", "position"];
        for key in keys {
            if let Some(v) = ev.get(key) {
                toml.push_str(&format!("{key} = {v}\n"));
            }
        }
        // A join's model: the JSON object as a TOML inline table.
        if let Some(model) = ev.get("model").and_then(|m| m.as_object()) {
            let fields: Vec<String> = model.iter().map(|(k, v)| format!("{k} = {v}")).collect();
            toml.push_str(&format!("model = {{ {} }}\n", fields.join(", ")));
        }
    }
    toml
}

/// `sim` of the scenario with the launch's events pasted in writes the
/// launch's bytes: the crash is a replayable experiment.
fn replay_matches(dir: &std::path::Path, scen: &std::path::Path, launched: &std::path::Path, horizon: &str) {
    let summary = support::read_json(&launched.join("summary.json"));
    let replay = support::edited_copy(scen, dir, "replay.toml", |t| format!("{t}{}", pasted_events(&summary)));
    let out = dir.join("replay");
    sim(&replay, &out, horizon, dir);
    assert_same_bytes(&launched.join("timeseries.csv"), &out.join("timeseries.csv"));
    assert_eq!(support::read_json(&out.join("summary.json"))["events"], summary["events"], "sim lists the same");
}

/// Agent 3 killed mid-run: the plant removes it at the next step, closes
/// ranks with edge (2, 4), the triangle holds, the run exits 0, and
/// `sim` with the summary's event is byte-identical to it.
#[test]
fn a_killed_agent_is_left_behind_and_sim_replays_the_run_byte_for_byte() {
    let (dir, scen, d1, o) = kill_under_continue("paper-example2", "8", "agent 3", &[]);
    o.assert_success("launch --on-loss continue with agent 3 killed");
    assert!(o.stderr.contains("the run goes on without it (--on-loss continue)"), "{}", o.stderr);
    let summary = support::read_json(&d1.join("summary.json"));
    let ev = &summary["events"][0];
    assert_eq!(summary["events"].as_array().map(Vec::len), Some(1), "{summary:#}");
    assert_eq!((ev["kind"].as_str(), ev["agent"].as_u64()), (Some("remove"), Some(3)), "{summary:#}");
    assert_eq!(ev["edges_added"], serde_json::json!([[2, 4]]), "{summary:#}");
    assert!(ev["step"].as_u64().is_some_and(|k| k > 1000 && k <= 8000), "{summary:#}");
    assert_eq!(summary["integrity"]["status"], "clean", "{summary:#}");
    let csv = support::read_csv(&d1.join("timeseries.csv"));
    assert_eq!(csv.rows.len(), 8001);
    // The triangle's error wanders with the target's turns (spikes of a few
    // cm); its mean over the last 2 s is ~2e-3 m wherever the loss falls.
    let ade = csv.header.iter().position(|h| h == "ade").unwrap();
    let tail: Vec<f64> = csv.rows[6000..].iter().map(|r| r[ade].parse().unwrap()).collect();
    let mean = tail.iter().sum::<f64>() / tail.len() as f64;
    assert!(mean <= 0.02, "the triangle holds: mean ADE over the last 2 s {mean}");
    replay_matches(dir.path(), &scen, &d1, "8");
}

/// A process hosting the tracking agent and three others dies (the
/// 16-agent polygon, four agents per process): all four leave at the same
/// step in id order, tracking passes down to agent 5, and the replay is
/// byte-identical.
#[test]
fn losing_the_tracking_agent_and_its_process_mates_hands_tracking_over() {
    let (dir, scen, d1, o) =
        kill_under_continue("polygon-16-double-integrator", "3", "agents 1-4", &["--agents-per-process", "4"]);
    o.assert_success("launch --on-loss continue with agents 1-4 killed");
    let summary = support::read_json(&d1.join("summary.json"));
    let events = summary["events"].as_array().expect("events");
    let agents: Vec<_> = events.iter().map(|e| e["agent"].as_u64()).collect();
    assert_eq!(agents, [Some(1), Some(2), Some(3), Some(4)], "{summary:#}");
    assert!(events.iter().all(|e| e["step"] == events[0]["step"]), "one step for the process: {summary:#}");
    let tracking: Vec<_> = events.iter().map(|e| e["tracking"].as_u64()).collect();
    assert_eq!(tracking, [Some(2), Some(3), Some(4), Some(5)], "{summary:#}");
    replay_matches(dir.path(), &scen, &d1, "3");
}

/// Two of the square's four agents lost at once leave two: no 2-D
/// formation. The run stops with the reason and every row it recorded.
#[test]
fn a_loss_that_leaves_too_few_agents_stops_the_run_with_its_rows() {
    let (_dir, _scen, d1, o) = kill_under_continue("paper-example2", "8", "agents 3-4", &["--agents-per-process", "2"]);
    assert!(!o.status.success(), "{}", o.stderr);
    let summary = support::read_json(&d1.join("summary.json"));
    let failure = summary["failure"].as_str().unwrap_or_default();
    assert!(
        failure.contains("went away at step") && failure.contains("leaves 2 agents; a 2-D formation needs at least 3"),
        "{summary:#}"
    );
    let csv = support::read_csv(&d1.join("timeseries.csv"));
    assert!(csv.rows.len() > 1000, "{} rows", csv.rows.len());
    for (k, row) in csv.rows.iter().enumerate() {
        assert_eq!(row[0], k.to_string(), "rows in order, none lost");
    }
}

/// The octahedron losing ±x (agents 1 and 2, one process) leaves four
/// coplanar agents, which no set of edges makes rigid in 3-D: the run stops
/// with that reason.
#[test]
fn a_loss_that_no_repair_can_make_rigid_stops_the_run() {
    let (_dir, _scen, d1, o) = kill_under_continue("octahedron-3d", "4", "agents 1-2", &["--agents-per-process", "2"]);
    assert!(!o.status.success(), "{}", o.stderr);
    let failure = support::read_json(&d1.join("summary.json"))["failure"].as_str().unwrap_or_default().to_string();
    assert!(
        failure.contains("went away at step")
            && failure.contains("no set of new edges makes the 4 agents left infinitesimally rigid"),
        "{failure}"
    );
}

/// A planned removal of the tracking agent through `launch`: the leader
/// reads the batch (`from_batch`), follows the handover to agent 2 at the
/// event's step, and the run is byte-identical to `sim`.
#[test]
fn a_planned_handover_launches_as_it_simulates() {
    let dir = support::tempdir();
    let scen = support::edited_copy(&support::scenario("paper-dropout"), dir.path(), "handover.toml", |t| {
        t.replace("step = 4000", "step = 300").replace("agent = 3", "agent = 1")
    });
    let (d1, d2) = (dir.path().join("launch"), dir.path().join("sim"));
    let run = support::unique_run("handover");
    let launch = spawn_launch_with(&scen, &d1, "0.6", &support::free_endpoint(), &run, dir.path(), &["--no-plot"]);
    sim(&scen, &d2, "0.6", dir.path());
    launch.finish(Duration::from_secs(120)).assert_success("launch handing tracking over");
    assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));
    let summary = support::read_json(&d1.join("summary.json"));
    assert_eq!(summary["events"][0]["tracking"].as_u64(), Some(2), "{summary:#}");
}

/// `formation event` on a running launch: a scale and a removal apply at
/// the plant's next step, a removal of an agent the run lacks and one of
/// the tracking agent (whose key this leader reads) are refused with the
/// reason while the run goes on; `sim` with the summary's events pasted is
/// byte-identical.
#[test]
fn live_events_from_formation_event_apply_at_the_next_step_and_replay() {
    let support::LaunchRun { dir, scenario: scen, launch_out: d1, endpoint, run, .. } =
        support::LaunchRun::new("paper-example2", "live-events");
    let (launch, mcap) = recorded_launch(&scen, &d1, "8", &endpoint, &run, dir.path());
    let event = |change: &[&str]| {
        let mut a = args!["event", "--run", &run, "--endpoint", &endpoint];
        a.extend(change.iter().map(std::ffi::OsString::from));
        support::run(a, dir.path(), Duration::from_secs(30))
    };
    let scaled = event(&["--scale", "1.5"]);
    scaled.assert_success("formation event --scale 1.5");
    assert!(scaled.stdout.starts_with("event applied from step "), "{}", scaled.stdout);
    let missing = event(&["--remove", "9"]);
    assert!(!missing.status.success() && missing.stderr.contains("agent 9 does not exist"), "{}", missing.stderr);
    let tracker = event(&["--remove", "1"]);
    assert!(!tracker.status.success() && tracker.stderr.contains("a live handover needs"), "{}", tracker.stderr);
    event(&["--remove", "3"]).assert_success("formation event --remove 3");
    launch.finish(Duration::from_secs(120)).assert_success("the launch changed live");
    let summary = support::read_json(&d1.join("summary.json"));
    let kinds: Vec<_> = summary["events"].as_array().expect("events").iter().map(|e| e["kind"].clone()).collect();
    assert_eq!(kinds, [serde_json::json!("scale"), serde_json::json!("remove")], "{summary:#}");
    assert_eq!(summary["events"][1]["edges_added"], serde_json::json!([[2, 4]]), "{summary:#}");
    replay_matches(dir.path(), &scen, &d1, "8");
    // The recording carries the changed scenario: rebuilt from it, the run's bytes.
    let rebuilt = dir.path().join("rebuilt");
    support::run(args!["plot", &mcap, "--out", &rebuilt], dir.path(), Duration::from_secs(60))
        .assert_success("plot FILE.mcap of a run changed live");
    assert_same_bytes(&d1.join("timeseries.csv"), &rebuilt.join("timeseries.csv"));
}

/// The 3-D octahedron losing agent 6 (−z) on real processes: the square
/// pyramid left is repaired as the engine repairs it, and the replay is
/// byte-identical.
#[test]
fn an_octahedron_losing_an_agent_at_run_time_replays_byte_for_byte() {
    let (dir, scen, d1, o) = kill_under_continue("octahedron-3d", "4", "agent 6", &[]);
    o.assert_success("launch --on-loss continue with agent 6 killed");
    let summary = support::read_json(&d1.join("summary.json"));
    assert_eq!(summary["events"][0]["agent"].as_u64(), Some(6), "{summary:#}");
    assert!(!summary["events"][0]["edges_removed"].as_array().unwrap().is_empty(), "{summary:#}");
    replay_matches(dir.path(), &scen, &d1, "4");
}

/// `scenarios/paper-join.toml` over 5 s: agent 5's process idles until
/// step 3000, then the plant integrates it from its p0 and it computes
/// with its two new neighbours; byte-identical to `sim`, its columns empty
/// before the join, and `sim` with the summary's event pasted in
/// reproduces the run.
#[test]
fn an_agent_that_joins_launches_as_it_simulates_and_replays_from_the_summary() {
    let support::LaunchRun { dir, scenario: scen, launch_out: d1, sim_out: d2, endpoint, run } =
        support::LaunchRun::new("paper-join", "join");
    let launch = spawn_launch_with(&scen, &d1, "5", &endpoint, &run, dir.path(), &["--no-plot"]);
    sim(&scen, &d2, "5", dir.path());
    launch.finish(Duration::from_secs(120)).assert_success("formation launch of the join");
    assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));
    let csv = support::read_csv(&d1.join("timeseries.csv"));
    let col = |name: &str| csv.header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name}"));
    let (p5, u5, e35, e45) = (col("p5_x"), col("u5_x"), col("e_3_5"), col("e_4_5"));
    for row in &csv.rows[..3000] {
        assert!(row[p5].is_empty() && row[u5].is_empty() && row[e35].is_empty(), "absent before: {row:?}");
    }
    assert_eq!(csv.rows[3000][p5], "1.8", "it enters at its p0");
    for row in &csv.rows[3000..] {
        assert!(!row[p5].is_empty() && !row[e35].is_empty() && !row[e45].is_empty(), "there from the join: {row:?}");
    }
    let ade: f64 = csv.rows[5000][col("ade")].parse().unwrap();
    assert!(ade <= 0.02, "the house forms within 2 s of the join: ADE {ade}");
    let summary = support::read_json(&d1.join("summary.json"));
    let ev = &summary["events"][0];
    assert_eq!((ev["kind"].as_str(), ev["agent"].as_u64()), (Some("join"), Some(5)), "{summary:#}");
    assert_eq!(ev["edges_added"], serde_json::json!([[3, 5], [4, 5]]), "{summary:#}");
    assert!(summary.get("failure").is_none(), "{summary:#}");
    // Pasted back with everything it lists: the same run.
    let bare = support::edited_copy(&scen, dir.path(), "bare.toml", |t| {
        t.split("\n[[events]]").next().expect("the text before the event").to_string()
    });
    replay_matches(dir.path(), &bare, &d1, "5");
}

/// `check` prints the join with the edges its vertex addition adds, and
/// `rigidity` reports the formation the run starts with.
#[test]
fn check_prints_a_join_and_rigidity_reports_the_starting_formation() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-join");
    let o = support::run(args!["check", &scen], dir.path(), Duration::from_secs(30));
    o.assert_success("check");
    assert!(
        o.stdout.contains(
            "event at step 3000 (t = 3.000 s): agent 5 joins at desired point [0.5, 1.5]: edges added (3, 5) (4, 5); \
             then 5 agents, 7 edges"
        ),
        "{}",
        o.stdout
    );
    let o = support::run(args!["rigidity", &scen], dir.path(), Duration::from_secs(30));
    o.assert_success("rigidity");
    assert!(o.stdout.contains("graph: 4 agents, 5 edges"), "{}", o.stdout);
    assert!(o.stdout.contains("infinitesimally rigid at the shape: true"), "{}", o.stdout);
}

/// `formation agent --run ID --join '{…}'` during a lockstep launch of the
/// paper square: the plant admits it at its next step as agent 5, attached
/// to agents 3 and 4; the launch and the joiner exit 0, the rows before
/// have empty agent-5 columns, and `sim` with the summary's event pasted
/// in is byte-identical (the `--record` MCAP rebuilds it too).
#[test]
fn a_live_join_is_admitted_at_the_next_step_and_replays_from_the_summary() {
    let support::LaunchRun { dir, scenario: scen, launch_out: d1, endpoint, run, .. } =
        support::LaunchRun::new("paper-example2", "live-join");
    let (launch, mcap) = recorded_launch(&scen, &d1, "20", &endpoint, &run, dir.path());
    let join = "{ p0 = [1.8, -1.2], v0 = [0.2, 0.0], model = { kind = \"double_integrator\" }, position = [0.5, 1.5] }";
    let joiner =
        support::Proc::spawn(args!["agent", "--run", &run, "--endpoint", &endpoint, "--join", join], dir.path());
    let joined = joiner.finish(Duration::from_secs(120));
    joined.assert_success("formation agent --join");
    assert!(joined.stderr.contains("the plant adds this agent as agent 5"), "{}", support::tail(&joined.stderr, 3000));
    launch.finish(Duration::from_secs(120)).assert_success("the launch an agent joined");
    let summary = support::read_json(&d1.join("summary.json"));
    let ev = &summary["events"][0];
    assert_eq!((ev["kind"].as_str(), ev["agent"].as_u64()), (Some("join"), Some(5)), "{summary:#}");
    assert_eq!(ev["edges_added"], serde_json::json!([[3, 5], [4, 5]]), "{summary:#}");
    let k = ev["step"].as_u64().expect("its step") as usize;
    let csv = support::read_csv(&d1.join("timeseries.csv"));
    let col = |name: &str| csv.header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name}"));
    let p5 = col("p5_x");
    assert!(csv.rows[..k].iter().all(|r| r[p5].is_empty()), "absent before step {k}");
    assert_eq!(csv.rows[k][p5], "1.8", "it enters at its p0 at step {k}");
    replay_matches(dir.path(), &scen, &d1, "20");
    let rebuilt = dir.path().join("rebuilt");
    support::run(args!["plot", &mcap, "--out", &rebuilt], dir.path(), Duration::from_secs(60))
        .assert_success("plot FILE.mcap of a run an agent joined live");
    assert_same_bytes(&d1.join("timeseries.csv"), &rebuilt.join("timeseries.csv"));
}
