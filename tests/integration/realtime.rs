//! `--clock realtime`: the plant ticks on the wall clock and waits for no
//! one; the other processes answer on arrival (docs/realtime.md). These runs
//! are not byte-reproducible (the operating system's timing decides which
//! input arrives before which tick), so the tests check what a user reads
//! off them: the run ends, its account in `summary.json` is there and adds
//! up, an injected delay shows in the input ages, and a period the machine
//! cannot hold is said, with a non-zero exit.

use crate::support::{self, Proc};
use serde_json::Value;
use std::path::Path;
use std::time::Duration;

fn launch_realtime(scenario: &Path, out: &Path, horizon: &str, tag: &str) -> support::Output {
    let run = support::unique_run(tag);
    Proc::spawn(
        args![
            "launch",
            scenario,
            "--out",
            out,
            "--horizon",
            horizon,
            "--clock",
            "realtime",
            "--no-plot",
            "--run",
            &run
        ],
        out.parent().unwrap(),
    )
    .finish(Duration::from_secs(120))
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn u(v: &Value) -> u64 {
    v.as_u64().unwrap_or_else(|| panic!("not a count: {v}"))
}

#[test]
fn a_realtime_launch_ticks_every_step_and_accounts_for_its_clock() {
    let dir = support::tempdir();
    let out = dir.path().join("rt");
    let scen = support::scenario("paper-example2");
    let o = launch_realtime(&scen, &out, "0.5", "rt");
    o.assert_success("launch --clock realtime");
    let csv = support::read_csv(&out.join("timeseries.csv"));
    assert_eq!(csv.rows.len(), 501, "one row per tick, steps 0..=500");
    let summary = support::read_json(&out.join("summary.json"));
    assert!(summary.get("failure").is_none(), "{summary}");
    let rt = &summary["realtime"];
    assert_eq!(u(&rt["ticks"]), 501, "{rt}");
    assert_eq!(f(&rt["control_period"]), 0.001);
    assert!(rt["schedule_held"].as_bool().unwrap(), "{rt}");
    let lateness = &rt["tick_lateness"];
    assert_eq!(u(&lateness["count"]), 501);
    assert!(f(&lateness["p50"]) >= 0.0 && f(&lateness["p50"]) <= f(&lateness["max"]), "{lateness}");
    // Every agent's controls reached the plant and carried their inputs' ages.
    let ages = &rt["input_age"];
    for input in ["states", "broadcast", "control"] {
        let a = &ages[input];
        assert!(u(&a["count"]) > 400 * 4, "{input}: {a}");
        assert!(f(&a["p50"]) > 0.0, "{input}: an age is never zero on a real link: {a}");
    }
    // The broadcast an agent holds when the states arrive is the leader's
    // answer to the step before (about a period older than the states).
    assert!(f(&ages["broadcast"]["p50"]) > f(&ages["states"]["p50"]), "{ages}");
    // A control takes effect at the first tick after it arrives: one period
    // after the state it answers, unless it was late.
    assert_eq!(f(&rt["loop_periods"]["p50"]), 1.0, "{rt}");
    let zero: Vec<u64> = rt["zero_control"].as_array().unwrap().iter().map(u).collect();
    assert_eq!(zero.len(), 4);
    assert!(zero.iter().all(|&z| (1..=50).contains(&z)), "u = 0 only until the first control: {zero:?}");
    assert!(rt["injected"].is_null(), "no [network], nothing injected: {rt}");
    assert_eq!(summary["integrity"]["status"], "clean", "{summary}");
}

#[test]
fn an_injected_network_delays_the_inputs_and_drops_what_it_draws() {
    let dir = support::tempdir();
    // 0.5 ms on every link the runtime has, 20 % of the controls lost at the
    // plant; no neighbour hop (neighbour states come in the plant's batch).
    // (Well inside the real delay margin of about 1.25 ms: docs/realtime.md.)
    let scen = support::edited_copy(&support::scenario("paper-example2"), dir.path(), "net.toml", |t| {
        t.to_string()
            + "\n[network]\nlatency = 0.0005\nseed = 7\n\n[network.links.agent_control]\nlatency = 0.0005\nloss = 0.2\n"
    });
    let out = dir.path().join("rt");
    let o = launch_realtime(&scen, &out, "0.5", "rt-net");
    o.assert_success("launch --clock realtime with [network]");
    let summary = support::read_json(&out.join("summary.json"));
    let rt = &summary["realtime"];
    let ages = &rt["input_age"];
    // Each input is at least the injected latency old when it is used (ages
    // run from the input's own publication: one injected link each).
    for input in ["states", "broadcast", "control"] {
        let p50 = f(&ages[input]["p50"]);
        assert!(p50 >= 0.0005, "{input}: injected 0.5 ms, p50 age {p50}: {ages}");
    }
    let injected = &rt["injected"];
    let (arrived, dropped) = (u(&injected["arrived"]), u(&injected["dropped"]));
    assert!(arrived > 1500, "{injected}");
    // 20 % drawn: far from 0 and from all (binomial, n > 1500).
    assert!(dropped * 100 > arrived * 14 && dropped * 100 < arrived * 26, "{injected}");
    let missed: u64 = rt["controls_missed"].as_array().unwrap().iter().map(u).sum();
    assert!(missed > 0, "lost controls show as ticks without a new one: {rt}");
    // Loop: own state 0.5 ms + control 0.5 ms + the links' own latency, then
    // the wait for the tick: 2 periods (3 when a control was lost).
    let loop_p50 = f(&rt["loop_periods"]["p50"]);
    assert!((2.0..=3.0).contains(&loop_p50), "{rt}");
}

#[test]
fn a_control_period_the_machine_cannot_hold_fails_the_run_and_says_so() {
    let dir = support::tempdir();
    // 20 µs ticks: below what a thread wakes up in on this kind of machine.
    let scen = support::edited_copy(&support::scenario("paper-example2"), dir.path(), "fast.toml", |t| {
        support::replace_once(t, "control_period = 0.001 ", "control_period = 0.00002 ")
    });
    let out = dir.path().join("rt");
    let o = launch_realtime(&scen, &out, "0.06", "rt-fast");
    o.assert_failure("launch --clock realtime at 20 µs");
    assert!(o.stderr.contains("real time not held"), "{}", support::tail(&o.stderr, 4000));
    let summary = support::read_json(&out.join("summary.json"));
    let rt = &summary["realtime"];
    assert!(!rt["schedule_held"].as_bool().unwrap(), "{rt}");
    assert!(u(&rt["ticks_overrun"]) * 100 > u(&rt["ticks"]), "{rt}");
    assert!(summary["failure"].as_str().unwrap().contains("real time not held"), "{summary}");
    // Nothing recorded is lost: every tick's row is there.
    let csv = support::read_csv(&out.join("timeseries.csv"));
    assert_eq!(csv.rows.len() as u64, u(&rt["ticks"]));
}

#[test]
fn clock_combinations_that_cannot_work_are_refused_up_front() {
    let dir = support::tempdir();
    let net = support::edited_copy(&support::scenario("paper-example2"), dir.path(), "net.toml", |t| {
        t.to_string() + "\n[network]\nlatency = 0.001\n"
    });
    let out = dir.path().join("x");
    // `check` says what the section does and where.
    let o = support::run(args!["check", &net], dir.path(), Duration::from_secs(60));
    o.assert_success("check of a scenario with [network]");
    assert!(o.stdout.contains("network: plant_state 0.001 s") && o.stdout.contains("--clock realtime"), "{}", o.stdout);
    let o = support::run(args!["launch", &net, "--out", &out, "--horizon", "0.1"], dir.path(), Duration::from_secs(60));
    o.assert_failure("lockstep launch with [network]");
    assert!(o.stderr.contains("net.toml: network:") && o.stderr.contains("--clock realtime"), "{}", o.stderr);
    let o = support::run(
        args!["plant", &net, "--out", &out, "--horizon", "0.1", "--startup-timeout", "1"],
        dir.path(),
        Duration::from_secs(60),
    );
    o.assert_failure("lockstep plant with [network]");
    assert!(o.stderr.contains("net.toml: network:"), "{}", o.stderr);
    let scen = support::scenario("paper-example2");
    let o = support::run(
        args!["launch", &scen, "--out", &out, "--clock", "realtime", "--restart"],
        dir.path(),
        Duration::from_secs(60),
    );
    o.assert_failure("realtime with --restart");
    assert!(o.stderr.contains("waits for no one"), "{}", o.stderr);
    let o = support::run(
        args!["plant", &scen, "--out", &out, "--clock", "realtime", "--on-loss", "wait", "--startup-timeout", "1"],
        dir.path(),
        Duration::from_secs(60),
    );
    o.assert_failure("realtime plant with --on-loss wait");
    assert!(o.stderr.contains("waits for no one"), "{}", o.stderr);
    assert!(!out.join("timeseries.csv").exists(), "refused before anything ran");
}

#[test]
fn agents_sharing_a_process_answer_in_real_time_too() {
    let dir = support::tempdir();
    let out = dir.path().join("rt");
    let scen = support::scenario("paper-example2");
    let run = support::unique_run("rt-k2");
    let o = Proc::spawn(
        args![
            "launch",
            &scen,
            "--out",
            &out,
            "--horizon",
            "0.5",
            "--clock",
            "realtime",
            "--agents-per-process",
            "2",
            "--no-plot",
            "--run",
            &run
        ],
        dir.path(),
    )
    .finish(Duration::from_secs(120));
    o.assert_success("launch --clock realtime --agents-per-process 2");
    let summary = support::read_json(&out.join("summary.json"));
    let rt = &summary["realtime"];
    // Two processes of two agents each: every agent's controls reached the
    // plant in their batches, from the second tick on.
    let zero: Vec<u64> = rt["zero_control"].as_array().unwrap().iter().map(u).collect();
    assert!(zero.iter().all(|&z| (1..=50).contains(&z)), "{rt}");
    assert!(u(&rt["input_age"]["control"]["count"]) > 4 * 250, "{rt}");
    assert_eq!(summary["integrity"]["status"], "clean", "{summary}");
    assert_eq!(u(&summary["dropped_messages"]["malformed"]), 0, "a batch of mixed steps would be malformed: {summary}");
}
