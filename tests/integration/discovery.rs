//! Runs found without an endpoint: `launch` writes `run.json`, prints the
//! command lines that watch the run and registers it on this host; `tap`,
//! `topics` and `record` given only `--run` find it, whichever port it got (7447 when
//! free; with tests in parallel another launch often holds it).

use crate::support::{self, Proc};
use std::time::Duration;

const T: Duration = Duration::from_secs(60);

#[test]
fn a_launched_run_is_found_by_its_id_alone() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let run = support::unique_run("found");
    let out = dir.path().join("l");
    // Long enough to be watched; stopped with Ctrl-C once it has been.
    let launch =
        Proc::spawn(args!["launch", &scen, "-o", &out, "--horizon", "60", "--no-plot", "--run", &run], dir.path());
    // The three command lines come in one write, `record` last; the lines
    // reach the test one by one, so wait for the last.
    launch
        .wait_stdout(T, |l| l.contains(" record --run "))
        .unwrap_or_else(|| panic!("no record command printed: {}\n{}", launch.stdout(), launch.stderr()));
    let stdout = launch.stdout();
    let tap_line =
        stdout.lines().find(|l| l.contains(" tap --run ")).unwrap_or_else(|| panic!("no tap line: {stdout}"));
    let endpoint = stdout
        .lines()
        .find_map(|l| Some(l.strip_prefix(&format!("launch: run {run:?} on "))?.split_once(": ")?.0.to_string()))
        .unwrap_or_else(|| panic!("no endpoint line: {stdout}"));
    assert!(endpoint.starts_with("tcp/127.0.0.1:"), "{endpoint}");
    // The printed commands name the run, its endpoint and its scenario, ready to paste.
    assert!(tap_line.trim().ends_with(&format!(" tap --run {run} -e {endpoint}")), "{tap_line}");
    let line = |what: &str| stdout.lines().find(|l| l.contains(what)).unwrap_or_else(|| panic!("{what}: {stdout}"));
    assert!(line(" view --run ").contains(&format!("--scenario {} -e {endpoint}", scen.display())), "{stdout}");
    assert!(line(" record --run ").contains(&format!("-o {run}.mcap -e {endpoint}")), "{stdout}");
    // run.json: the run, its endpoint and every process with its pid, alive.
    let info = support::read_json(&out.join("run.json"));
    assert_eq!((info["run"].as_str(), info["endpoint"].as_str()), (Some(run.as_str()), Some(endpoint.as_str())));
    let procs = info["processes"].as_array().expect("processes");
    let names: Vec<&str> = procs.iter().filter_map(|p| p["name"].as_str()).collect();
    assert_eq!(names, ["plant", "leader", "agent 1", "agent 2", "agent 3", "agent 4"], "{info:#}");
    let roles: Vec<&str> = procs.iter().filter_map(|p| p["role"].as_str()).collect();
    assert_eq!(roles, ["plant", "leader", "agent", "agent", "agent", "agent"], "{info:#}");
    for p in procs {
        assert!(support::alive(p["pid"].as_u64().expect("a pid") as u32), "{p} is not running");
    }
    let entry = formation_runtime::discovery::registry_dir().join(format!("{run}.json"));
    assert_eq!(support::read_json(&entry), info, "the registry entry is run.json");
    // No endpoint given: the run is found by its id.
    let o = support::run(args!["tap", "--run", &run, "--count", "5", "--connect-timeout", "30"], dir.path(), T);
    o.assert_success("tap --run alone");
    let data: Vec<&str> = o.stdout.lines().filter(|l| l.contains(&format!("formation/{run}/"))).collect();
    assert!(data.len() >= 5, "{}", o.stdout);
    let o = support::run(args!["topics", "--run", &run, "--duration", "1"], dir.path(), T);
    o.assert_success("topics --run alone");
    assert!(o.stdout.contains("plant") && o.stdout.contains("agent/4"), "{}", o.stdout);
    let file = dir.path().join("rec.mcap");
    let record = Proc::spawn(args!["record", "--run", &run, "-o", &file, "--connect-timeout", "30"], dir.path());
    std::thread::sleep(Duration::from_secs(2));
    // The entry lasts as long as the launch.
    assert!(support::signal(launch.pid() as i32, "INT"), "Ctrl-C to the launch");
    let o = launch.finish(T);
    assert!(!entry.exists(), "{} left after the launch: {}", entry.display(), o.stderr);
    // The recorder found the run too, and stopped when it ended.
    let o = record.finish(T);
    o.assert_success("record --run alone");
    let messages: u64 = o
        .stdout
        .split(&format!("record: run {run:?}: "))
        .nth(1)
        .and_then(|r| r.split(' ').next()?.parse().ok())
        .unwrap_or_else(|| panic!("{}", o.stdout));
    assert!(messages > 100, "{}", o.stdout);
    // A run nobody launched here: the well-known endpoint, as before (which
    // another test's launch may hold: then it connects and hears nothing).
    let nobody = support::unique_run("nobody");
    let o = support::run(
        args!["tap", "--run", &nobody, "--count", "1", "--duration", "2", "--connect-timeout", "1"],
        dir.path(),
        T,
    );
    if o.status.success() {
        assert!(!o.stdout.contains(&nobody), "{}", o.stdout);
    } else {
        assert!(o.stderr.contains("could not reach any of [\"tcp/127.0.0.1:7447\"]"), "{}", o.stderr);
    }
}
