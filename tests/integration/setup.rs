//! Start-up from the plant: leader and agents that have no scenario file get
//! their configuration over Zenoh, and one id is one process.

use crate::support::{self, assert_same_bytes, Proc};
use std::path::Path;
use std::time::Duration;

/// `formation sim SCEN --out OUT --horizon H --no-plot`, which must succeed.
fn sim(scenario: &Path, out: &Path, horizon: &str, cwd: &Path) {
    support::run(args!["sim", scenario, "--out", out, "--horizon", horizon, "--no-plot"], cwd, Duration::from_secs(60))
        .assert_success("formation sim");
}

/// Plant with the scenario; leader and agents in an empty directory, with
/// nothing but the run id and the endpoint.
fn start_run(
    dir: &Path,
    out: &Path,
    horizon: &str,
    endpoint: &str,
    run: &str,
) -> (Proc, Vec<Proc>, std::path::PathBuf) {
    let scen = support::scenario("paper-example2");
    let bare = dir.join("bare");
    std::fs::create_dir_all(&bare).unwrap();
    let plant = Proc::spawn(
        args!["plant", &scen, "--out", out, "--horizon", horizon, "--endpoint", endpoint, "--run", run],
        dir,
    );
    let mut others = vec![Proc::spawn(args!["leader", "--run", run, "--endpoint", endpoint], &bare)];
    for i in 1..=4 {
        others.push(Proc::spawn(args!["agent", "--id", i.to_string(), "--run", run, "--endpoint", endpoint], &bare));
    }
    (plant, others, bare)
}

#[test]
fn leader_and_agents_without_a_scenario_file_match_sim() {
    let dir = support::tempdir();
    let (d1, d2) = (dir.path().join("plant"), dir.path().join("sim"));
    let endpoint = support::free_endpoint();
    let run = support::unique_run("bare");
    let (plant, others, bare) = start_run(dir.path(), &d1, "1", &endpoint, &run);
    sim(&support::scenario("paper-example2"), &d2, "1", dir.path());
    plant.finish(Duration::from_secs(60)).assert_success("plant");
    for p in others {
        let o = p.finish(Duration::from_secs(30));
        o.assert_success("leader or agent without a scenario file");
        assert!(o.stderr.contains("asking the plant for its configuration"), "{}", o.stderr);
    }
    assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));
    assert_eq!(std::fs::read_dir(&bare).unwrap().count(), 0, "nothing read or written where they ran");
}

#[test]
fn a_second_process_with_a_running_id_is_refused_and_the_run_is_unaffected() {
    let dir = support::tempdir();
    let (d1, d2) = (dir.path().join("plant"), dir.path().join("sim"));
    let endpoint = support::free_endpoint();
    let run = support::unique_run("dup");
    let (plant, others, bare) = start_run(dir.path(), &d1, "4", &endpoint, &run);
    plant
        .wait_stderr(Duration::from_secs(30), |l| l.contains("everyone is here"))
        .unwrap_or_else(|| panic!("the run did not start:\n{}", plant.stderr()));
    let timeout = Duration::from_secs(20);
    let again = |a: Vec<std::ffi::OsString>| support::run(a, &bare, timeout);
    let o = again(args!["agent", "--id", "3", "--run", &run, "--endpoint", &endpoint, "--startup-timeout", "5"]);
    o.assert_failure("a second agent 3");
    assert!(o.stderr.contains("agent 3 is already running in this run"), "{}", o.stderr);
    assert!(o.elapsed < Duration::from_secs(5), "refused at once, not on a timeout: {:?}", o.elapsed);
    let o = again(args!["leader", "--run", &run, "--endpoint", &endpoint, "--startup-timeout", "5"]);
    o.assert_failure("a second leader");
    assert!(o.stderr.contains("leader is already running in this run"), "{}", o.stderr);
    let o = again(args!["agent", "--id", "9", "--run", &run, "--endpoint", &endpoint, "--startup-timeout", "5"]);
    o.assert_failure("an agent the run does not have");
    assert!(o.stderr.contains("the run has no agent 9"), "{}", o.stderr);
    let scen = support::scenario("paper-example2");
    let other_port = support::free_endpoint();
    let o = again(args![
        "plant",
        &scen,
        "--out",
        dir.path().join("second"),
        "--endpoint",
        &other_port,
        "--connect",
        &endpoint,
        "--run",
        &run,
        "--startup-timeout",
        "5"
    ]);
    o.assert_failure("a second plant");
    assert!(o.stderr.contains("plant of run") && o.stderr.contains("is already running"), "{}", o.stderr);
    sim(&scen, &d2, "4", dir.path());
    plant.finish(Duration::from_secs(90)).assert_success("plant");
    for p in others {
        p.finish(Duration::from_secs(30)).assert_success("the first leader and agents");
    }
    assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));
    let summary = support::read_json(&d1.join("summary.json"));
    assert_eq!(summary["dropped_messages"]["conflicting"], 0, "{summary:#}");
}

#[test]
fn an_agent_whose_scenario_disagrees_with_the_plant_is_refused() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let endpoint = support::free_endpoint();
    let run = support::unique_run("mismatch");
    let plant = Proc::spawn(
        args![
            "plant",
            &scen,
            "--out",
            dir.path().join("p"),
            "--horizon",
            "1",
            "--endpoint",
            &endpoint,
            "--run",
            &run,
            "--startup-timeout",
            "3"
        ],
        dir.path(),
    );
    let o = support::run(
        args!["agent", &scen, "--id", "2", "--horizon", "2", "--run", &run, "--endpoint", &endpoint],
        dir.path(),
        Duration::from_secs(30),
    );
    o.assert_failure("agent with another horizon");
    assert!(o.stderr.contains("agent 2: the plant's configuration differs from the scenario file's"), "{}", o.stderr);
    plant.finish(Duration::from_secs(30)).assert_failure("plant whose agents never came");
}
