//! `launch --restart`: an agent or the leader killed mid-run is started
//! again, resumes (an agent from its checkpoint, with its learned weights),
//! catches up on the steps it missed from the plant, and the finished run is
//! byte-identical to an uninterrupted `formation sim`.

use crate::distributed::{sim, spawn_launch_with};
use crate::support::{self, assert_same_bytes, Proc};
use std::time::{Duration, Instant};

/// The pid of the newest `name` the launcher started (`launch: started agent 3 pid=…`).
pub(crate) fn newest_pid(launch: &Proc, name: &str) -> Option<u32> {
    let tag = format!("started {name} pid=");
    launch.stderr_lines().iter().rev().find_map(|l| l.split(&tag).nth(1)?.trim().parse().ok())
}

/// Waits until the launcher has started `name` `times` times in all.
fn wait_started(launch: &Proc, name: &str, times: usize) {
    let tag = format!("started {name} pid=");
    let deadline = Instant::now() + Duration::from_secs(20);
    while launch.stderr_lines().iter().filter(|l| l.contains(&tag)).count() < times {
        assert!(
            Instant::now() < deadline,
            "{name} not started {times} times:\n{}",
            support::tail(&launch.stderr(), 6000)
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn killed_agents_and_leader_resume_and_the_run_matches_sim() {
    let support::LaunchRun { dir, scenario: scen, launch_out: d1, sim_out: d2, endpoint, run } =
        support::LaunchRun::new("paper-example2", "restart");
    let mut launch = spawn_launch_with(&scen, &d1, "8", &endpoint, &run, dir.path(), &["--restart"]);
    launch
        .wait_stderr(Duration::from_secs(60), |l| l.contains("everyone is here"))
        .unwrap_or_else(|| panic!("the run did not start:\n{}", launch.stderr()));
    // Kill after the plant's progress lines of steps 1000, 3000 and 5000 (of
    // 8000) plus a jitter on the test's own clock: steps that differ from
    // run to run, wherever the run's speed lies.
    let jitter = u64::from(std::process::id() % 100);
    for (victim, times, past) in [("agent 3", 1, 1000), ("agent 3", 2, 3000), ("leader", 1, 5000)] {
        let line = format!("plant: progress step={past} ");
        launch
            .wait_stderr(Duration::from_secs(60), |l| l.contains(&line))
            .unwrap_or_else(|| panic!("no step {past}:\n{}", support::tail(&launch.stderr(), 6000)));
        std::thread::sleep(Duration::from_millis(jitter));
        wait_started(&launch, victim, times);
        let pid = newest_pid(&launch, victim).expect("a pid");
        assert!(support::signal(pid as i32, "KILL"), "kill -9 {victim}");
        wait_started(&launch, victim, times + 1);
    }
    let status = launch.wait_timeout(Duration::from_secs(90)).expect("launch still running");
    let o = launch.finish(Duration::from_secs(5));
    assert!(status.success(), "launch --restart: {status}\n{}", support::tail(&o.stderr, 8000));
    assert!(o.stderr.contains("resuming from its checkpoint, with its learned weights"), "{}", o.stderr);
    sim(&scen, &d2, "8", dir.path());
    assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));
    let summary = support::read_json(&d1.join("summary.json"));
    assert_eq!(summary["restarts"]["agent 3"], 2, "{summary:#}");
    assert_eq!(summary["restarts"]["leader"], 1, "{summary:#}");
    assert_eq!(summary["integrity"]["status"], "clean", "a restart is not a forgery: {summary:#}");
    assert!(d1.join("checkpoints/agent-3.ckpt").is_file(), "agent 3's checkpoint");
}

#[test]
fn an_agent_that_never_comes_back_fails_the_run_after_the_rejoin_timeout() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let out = dir.path().join("plant");
    let endpoint = support::free_endpoint();
    let run = support::unique_run("no-rejoin");
    let plant = Proc::spawn(
        args![
            "plant",
            &scen,
            "--out",
            &out,
            "--horizon",
            "20",
            "--endpoint",
            &endpoint,
            "--run",
            &run,
            "--on-loss",
            "wait",
            "--rejoin-timeout",
            "1"
        ],
        dir.path(),
    );
    let mut others = vec![Proc::spawn(args!["leader", "--run", &run, "--endpoint", &endpoint], dir.path())];
    for i in 1..=4 {
        others.push(Proc::spawn(
            args!["agent", "--id", i.to_string(), "--run", &run, "--endpoint", &endpoint],
            dir.path(),
        ));
    }
    plant.wait_stderr(Duration::from_secs(30), |l| l.contains("progress step=1000")).expect("the run got going");
    assert!(support::signal(others[2].pid() as i32, "KILL"), "kill -9 agent 2");
    let o = plant.finish(Duration::from_secs(30));
    o.assert_failure("a plant whose agent never came back");
    assert!(
        o.stderr.contains("agent 2 went away at step") && o.stderr.contains("did not come back within 1s"),
        "{}",
        o.stderr
    );
    let summary = support::read_json(&out.join("summary.json"));
    assert!(summary["failure"].as_str().is_some_and(|f| f.contains("did not come back")), "{summary:#}");
}
