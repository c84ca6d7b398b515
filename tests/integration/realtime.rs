//! `--clock realtime`: the plant ticks on the wall clock and waits for no
//! one; the other processes answer on arrival (docs/realtime.md). These runs
//! are not byte-reproducible (the operating system's timing decides which
//! input arrives before which tick), so the tests check what a user reads
//! off them: the run ends, its account in `summary.json` is there and adds
//! up, an injected delay shows in the input ages, and a period the machine
//! cannot hold is said, with a non-zero exit.
//!
//! None of them bets on the machine's timing or on a controller's thin
//! margin (docs/realtime.md, "What the real-time tests check"):
//! - they run `scenarios/square-realtime.toml`, Δ = 5 ms, whose delay margin
//!   by the in-process model is [`MODEL_MARGIN`] per link, more than ten
//!   times the [`INJECTED`] they inject (the paper scenario's is about 2 ms,
//!   and its 1 ms period overruns on an ordinary shared machine);
//! - a test of something other than the schedule gives `--overrun-limit 1`,
//!   so a slipped tick is counted in the account but does not fail the run;
//! - what they assert of times are bounds the mechanism guarantees (an
//!   injected hold makes an input at least that old) or medians at least
//!   twenty times away from their bound.
//!
//! How well the machine keeps time is `formation bench --clock realtime`'s
//! to measure, not a test's.

use crate::support::{self, Proc};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The scenario of the real-time tests: the paper's square with double
/// integrators and gains for a 5 ms period.
pub const SCENARIO: &str = "square-realtime";

/// Its control period, s.
pub const PERIOD: f64 = 0.005;

/// Its delay margin per link by the in-process network model
/// (`formation sweep scenarios/square-realtime.toml --latency … --runs 20`,
/// docs/realtime.md): every run holds up to here, s.
pub const MODEL_MARGIN: f64 = 0.050;

/// The delay the tests inject per link (the network model's latency, or the
/// delay proxy's hold), s: half a period, a tenth of the model's margin at
/// most.
pub const INJECTED: f64 = PERIOD / 2.0;

/// Horizon of the runs, s: 201 ticks.
pub const HORIZON: &str = "1.0";

/// Ticks of a run of [`HORIZON`].
pub const TICKS: u64 = 201;

// The tests stay ten times inside the model's margin (checked at compile time).
const _: () = assert!(INJECTED * 10.0 <= MODEL_MARGIN, "the tests must stay ten times inside the model's margin");

/// The tests' scenario file.
pub fn scenario() -> PathBuf {
    support::scenario(SCENARIO)
}

fn launch_realtime(scenario: &Path, out: &Path, horizon: &str, tag: &str, extra: &[&str]) -> support::Output {
    let run = support::unique_run(tag);
    let mut argv: Vec<std::ffi::OsString> = args![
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
    ];
    argv.extend(extra.iter().map(Into::into));
    Proc::spawn(argv, out.parent().unwrap()).finish(Duration::from_secs(120))
}

/// A run that checks something other than the schedule: every overrun is
/// tolerated (and counted).
const ANY_OVERRUN: &[&str] = &["--overrun-limit", "1"];

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn u(v: &Value) -> u64 {
    v.as_u64().unwrap_or_else(|| panic!("not a count: {v}"))
}

/// What every real-time account must say, however the machine kept time:
/// a row and a lateness per tick, late ticks counted consistently, and the
/// schedule held exactly when the overruns are within the limit.
fn assert_account_adds_up(out: &Path, summary: &Value) {
    let rt = &summary["realtime"];
    let ticks = u(&rt["ticks"]);
    let csv = support::read_csv(&out.join("timeseries.csv"));
    assert_eq!(csv.rows.len() as u64, ticks, "one row per tick: {rt}");
    assert_eq!(u(&rt["tick_lateness"]["count"]), ticks, "{rt}");
    let (late, overrun) = (u(&rt["ticks_late"]), u(&rt["ticks_overrun"]));
    // Late is later than `late_limit`, overrun later than a period: the
    // smaller bound counts every tick the larger one does.
    if f(&rt["control_period"]) >= f(&rt["late_limit"]) {
        assert!(overrun <= late && late <= ticks, "an overrun tick is a late one: {rt}");
    } else {
        assert!(late <= overrun && overrun <= ticks, "a late tick overran a period shorter than late_limit: {rt}");
    }
    let limit = f(&rt["overrun_limit"]);
    let held = overrun as f64 <= limit * ticks as f64;
    assert_eq!(rt["schedule_held"].as_bool(), Some(held), "{rt}");
    let lateness = &rt["tick_lateness"];
    assert!(f(&lateness["p50"]) >= 0.0 && f(&lateness["p50"]) <= f(&lateness["max"]), "{lateness}");
    // The host's part: Linux reports its CPU steal, a share of the run's CPU time.
    assert!(rt["cpu_steal"].as_f64().is_some_and(|s| (0.0..=1.0).contains(&s)), "{rt}");
    // Who was late: the slowest input is the largest p99 of any agent's.
    let by_agent = rt["input_age_by_agent"].as_array().unwrap();
    assert_eq!(by_agent.len(), rt["zero_control"].as_array().unwrap().len(), "one entry per agent: {rt}");
    let mut slowest: Option<(u64, &str, f64)> = None;
    for (agent, ages) in (1..).zip(by_agent) {
        for input in ["states", "broadcast", "control"] {
            if let Some(p99) = ages[input]["p99"].as_f64() {
                if slowest.is_none_or(|(_, _, s)| p99 > s) {
                    slowest = Some((agent, input, p99));
                }
            }
        }
    }
    match slowest {
        None => assert!(rt["slowest_input"].is_null(), "{rt}"),
        Some((agent, input, p99)) => {
            let s = &rt["slowest_input"];
            assert_eq!((u(&s["agent"]), s["input"].as_str().unwrap(), f(&s["p99"])), (agent, input, p99), "{rt}");
        }
    }
}

#[test]
fn a_realtime_launch_ticks_every_step_and_accounts_for_its_clock() {
    let dir = support::tempdir();
    let out = dir.path().join("rt");
    let o = launch_realtime(&scenario(), &out, HORIZON, "rt", ANY_OVERRUN);
    o.assert_success("launch --clock realtime --overrun-limit 1");
    let summary = support::read_json(&out.join("summary.json"));
    assert!(summary.get("failure").is_none(), "{summary}");
    let rt = &summary["realtime"];
    assert_eq!(u(&rt["ticks"]), TICKS, "ticks 0..=200: {rt}");
    assert_eq!(f(&rt["control_period"]), PERIOD);
    assert_eq!(f(&rt["overrun_limit"]), 1.0, "{rt}");
    assert!(rt["schedule_held"].as_bool().unwrap(), "any overrun is tolerated: {rt}");
    assert_account_adds_up(&out, &summary);
    // Every agent's controls reached the plant and carried their inputs' ages.
    let ages = &rt["input_age"];
    for input in ["states", "broadcast", "control"] {
        let a = &ages[input];
        assert!(u(&a["count"]) > TICKS / 2 * 4, "{input}: {a}");
        assert!(f(&a["p50"]) > 0.0, "{input}: an age is never zero on a real link: {a}");
    }
    // The broadcast an agent holds when the states arrive is the leader's
    // answer to the step before (about a period older than the states).
    assert!(f(&ages["broadcast"]["p50"]) > f(&ages["states"]["p50"]), "{ages}");
    // A control takes effect at the first tick after it arrives: one period
    // after the state it answers (a loopback round trip is a few hundred µs
    // of the 5 ms), unless it was late.
    assert_eq!(f(&rt["loop_periods"]["p50"]), 1.0, "{rt}");
    // Tick 0 cannot have a control yet (it answers tick 0's states); from
    // then on the agents answer.
    let zero: Vec<u64> = rt["zero_control"].as_array().unwrap().iter().map(u).collect();
    assert_eq!(zero.len(), 4);
    assert!(zero.iter().all(|&z| (1..=TICKS / 2).contains(&z)), "u = 0 only until the first control: {zero:?}");
    assert!(rt["injected"].is_null(), "no [network], nothing injected: {rt}");
    assert_eq!(summary["integrity"]["status"], "clean", "{summary}");
}

#[test]
fn an_injected_network_delays_the_inputs_and_drops_what_it_draws() {
    let dir = support::tempdir();
    // Half a period on every link the runtime has, 20 % of the controls lost
    // at the plant; no neighbour hop (neighbour states come in the plant's
    // batch). A twentieth of the scenario's model margin (MODEL_MARGIN).
    let net = format!(
        "\n[network]\nlatency = {INJECTED}\nseed = 7\n\n[network.links.agent_control]\nlatency = {INJECTED}\nloss = 0.2\n"
    );
    let scen = support::edited_copy(&scenario(), dir.path(), "net.toml", |t| t.to_string() + &net);
    let out = dir.path().join("rt");
    let o = launch_realtime(&scen, &out, HORIZON, "rt-net", ANY_OVERRUN);
    o.assert_success("launch --clock realtime with [network]");
    let summary = support::read_json(&out.join("summary.json"));
    assert_account_adds_up(&out, &summary);
    let rt = &summary["realtime"];
    let ages = &rt["input_age"];
    // Each input is at least the injected latency old when it is used (ages
    // run from the input's own publication: one injected link each; the
    // runtime holds a message at least its drawn latency).
    for input in ["states", "broadcast", "control"] {
        let p50 = f(&ages[input]["p50"]);
        assert!(p50 >= INJECTED, "{input}: injected {INJECTED} s, p50 age {p50}: {ages}");
        for (agent, mine) in (1..).zip(rt["input_age_by_agent"].as_array().unwrap()) {
            let p50 = f(&mine[input]["p50"]);
            assert!(p50 >= INJECTED, "agent {agent}'s {input}: injected {INJECTED} s, p50 age {p50}: {mine}");
        }
    }
    let injected = &rt["injected"];
    let (arrived, dropped) = (u(&injected["arrived"]), u(&injected["dropped"]));
    assert!(arrived > TICKS * 2, "{injected}");
    // 20 % drawn from the seeded stream: far from 0 and from all.
    assert!(dropped * 100 > arrived * 10 && dropped * 100 < arrived * 30, "{injected}");
    let missed: u64 = rt["controls_missed"].as_array().unwrap().iter().map(u).sum();
    assert!(missed > 0, "lost controls show as ticks without a new one: {rt}");
    // Loop: own state Δ/2 + control Δ/2 + the links' own latency is more
    // than a period, so the control takes effect two ticks after the state
    // (three when it was lost).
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
    let o = launch_realtime(&scen, &out, "0.06", "rt-fast", &[]);
    o.assert_failure("launch --clock realtime at 20 µs");
    assert!(
        o.stderr.contains("real time not held: the plant's own ticks were late"),
        "{}",
        support::tail(&o.stderr, 4000)
    );
    let summary = support::read_json(&out.join("summary.json"));
    let rt = &summary["realtime"];
    assert!(!rt["schedule_held"].as_bool().unwrap(), "{rt}");
    assert_eq!(f(&rt["overrun_limit"]), 0.01, "the default limit: {rt}");
    assert!(u(&rt["ticks_overrun"]) * 100 > u(&rt["ticks"]), "{rt}");
    let failure = summary["failure"].as_str().unwrap();
    assert!(failure.contains("real time not held"), "{summary}");
    // And whether the host took its part, which Linux counts.
    assert!(failure.contains("CPU steal"), "{failure}");
    // Nothing recorded is lost: every tick's row is there.
    assert_account_adds_up(&out, &summary);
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
    // The overrun limit is the real-time schedule's; lockstep has none.
    let o = support::run(
        args!["launch", &scen, "--out", &out, "--overrun-limit", "0.5"],
        dir.path(),
        Duration::from_secs(60),
    );
    o.assert_failure("lockstep launch with --overrun-limit");
    assert!(o.stderr.contains("--overrun-limit applies to --clock realtime"), "{}", o.stderr);
    let o = support::run(
        args!["plant", &scen, "--out", &out, "--clock", "realtime", "--overrun-limit", "2"],
        dir.path(),
        Duration::from_secs(60),
    );
    o.assert_failure("--overrun-limit above 1");
    assert!(o.stderr.contains("is not a share"), "{}", o.stderr);
    // The tick thread's scheduling is real time's too.
    let o =
        support::run(args!["launch", &scen, "--out", &out, "--rt-priority", "10"], dir.path(), Duration::from_secs(60));
    o.assert_failure("lockstep launch with --rt-priority");
    assert!(o.stderr.contains("--rt-priority, --cpu and --spin apply to --clock realtime"), "{}", o.stderr);
    let o = support::run(
        args!["plant", &scen, "--out", &out, "--clock", "realtime", "--rt-priority", "100"],
        dir.path(),
        Duration::from_secs(60),
    );
    o.assert_failure("--rt-priority above 99");
    assert!(o.stderr.contains("--rt-priority") && o.stderr.contains("1..=99"), "{}", o.stderr);
    assert!(!out.join("timeseries.csv").exists(), "refused before anything ran");
}

#[test]
fn agents_sharing_a_process_answer_in_real_time_too() {
    let dir = support::tempdir();
    let out = dir.path().join("rt");
    let extra = ["--agents-per-process", "2", "--overrun-limit", "1"];
    let o = launch_realtime(&scenario(), &out, HORIZON, "rt-k2", &extra);
    o.assert_success("launch --clock realtime --agents-per-process 2");
    let summary = support::read_json(&out.join("summary.json"));
    assert_account_adds_up(&out, &summary);
    let rt = &summary["realtime"];
    // Two processes of two agents each: every agent's controls reached the
    // plant in their batches, from the second tick on.
    let zero: Vec<u64> = rt["zero_control"].as_array().unwrap().iter().map(u).collect();
    assert!(zero.iter().all(|&z| (1..=TICKS / 2).contains(&z)), "{rt}");
    assert!(u(&rt["input_age"]["control"]["count"]) > 4 * TICKS / 2, "{rt}");
    assert_eq!(summary["integrity"]["status"], "clean", "{summary}");
    assert_eq!(u(&summary["dropped_messages"]["malformed"]), 0, "a batch of mixed steps would be malformed: {summary}");
}

/// The paper's Example 2 at its own 1 ms period, in real time: a
/// demonstration, not a test of the machine. A shared 2-core machine
/// overruns a 1 ms period by a few per cent on an ordinary day, and the
/// paper law holds only up to about four periods of loop delay
/// (docs/realtime.md), so whether this run holds is the machine's luck.
/// What it must do whatever happens: end, write a row for every tick it
/// did, and have its exit status, its `failure` and its account agree.
#[test]
fn the_paper_run_at_1_ms_says_what_happened_whatever_the_machine() {
    let dir = support::tempdir();
    let out = dir.path().join("rt");
    let o = launch_realtime(&support::scenario("paper-example2"), &out, "0.5", "rt-paper", &[]);
    let summary = support::read_json(&out.join("summary.json"));
    assert_account_adds_up(&out, &summary);
    let rt = &summary["realtime"];
    let (ticks, held) = (u(&rt["ticks"]), rt["schedule_held"].as_bool().unwrap());
    match summary["failure"].as_str() {
        None => {
            o.assert_success("a real-time run without a failure");
            assert!(held && ticks == 501, "a run that succeeded held its schedule to the end: {rt}");
        }
        Some(failure) => {
            o.assert_failure("a real-time run with a failure");
            assert!(o.stderr.contains(failure), "the failure is said: {failure}\n{}", support::tail(&o.stderr, 4000));
            // A run that went to the end and failed did so for its schedule.
            assert!(ticks < 501 || (!held && failure.contains("real time not held")), "{failure}: {rt}");
        }
    }
    eprintln!("the paper at 1 ms: {} ({ticks} ticks, {} overrun)", summary["failure"], rt["ticks_overrun"]);
}

#[test]
fn the_delay_robust_variant_holds_the_paper_formation_over_20_ms_links_in_real_time() {
    // scenarios/paper-robust-realtime.toml: Example 2 at Δ = 5 ms with
    // [controller.robust] and 20 ms, 2 ms jitter, 5 % loss injected on every
    // real link. Measured on 3 s runs: max ADE after the transient
    // 0.011–0.024 m idle, up to 0.037 m with two CPU hogs beside it; the run
    // must hold to 0.1 m.
    let dir = support::tempdir();
    let scen = support::scenario("paper-robust-realtime");
    let out = dir.path().join("robust");
    let o = launch_realtime(&scen, &out, "3", "rt-robust", ANY_OVERRUN);
    o.assert_success("launch --clock realtime of the robust scenario");
    let summary = support::read_json(&out.join("summary.json"));
    assert_account_adds_up(&out, &summary);
    assert_eq!(summary["controller"]["robust"], "predict", "{}", summary["controller"]);
    let m = &summary["metrics"];
    let worst = f(&m["max_ade_after_transient"]);
    assert!(worst <= 0.1, "the formation must hold over 20 ms links: max ADE after the transient {worst} m: {m}");
    // The injected latency is really there: the inputs are that old.
    let ages = &summary["realtime"]["input_age"];
    assert!(f(&ages["states"]["p50"]) >= 0.02, "{ages}");
    // The same run with the paper's law loses the formation (at Δ = 5 ms it
    // diverges even without latency): the variant is what holds it.
    let paper_out = dir.path().join("paper");
    let mut extra = ANY_OVERRUN.to_vec();
    extra.extend(["--set", "controller.robust.enabled=false"]);
    let o = launch_realtime(&scen, &paper_out, "3", "rt-paper", &extra);
    let held = o.status.success()
        && support::read_json(&paper_out.join("summary.json"))["metrics"]["max_ade_after_transient"]
            .as_f64()
            .is_some_and(|m| m <= 0.1);
    assert!(!held, "the paper's law was expected to lose this formation: {}", o.stderr);
}

/// Whether this process runs as root; without root (and without
/// `FORMATION_REQUIRE_NETNS`, which CI sets as root) prints `SKIPPED`.
fn root_or_skip(what: &str) -> bool {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let uid = status.lines().find_map(|l| l.strip_prefix("Uid:")).and_then(|l| l.split_whitespace().next());
    if uid == Some("0") {
        return true;
    }
    assert!(std::env::var_os("FORMATION_REQUIRE_NETNS").is_none(), "{what} needs root, and CI runs as root");
    eprintln!("SKIPPED: {what} needs root");
    false
}

/// `--spin` (the tick thread spins the last microseconds before each tick
/// instead of sleeping) runs the same run: every tick, every row written
/// by the recording thread, the plant saying what it did; lockstep and a
/// margin outside 1 to 1000 µs are refused.
#[test]
fn a_spinning_tick_thread_runs_every_tick_and_spin_is_refused_where_it_means_nothing() {
    let dir = support::tempdir();
    let out = dir.path().join("spin");
    let mut extra = vec!["--spin", "200"];
    extra.extend(ANY_OVERRUN);
    let o = launch_realtime(&scenario(), &out, "0.5", "spin", &extra);
    o.assert_success("a real-time launch with --spin 200");
    assert!(o.stderr.contains("spin_us=200"), "{}", support::tail(&o.stderr, 4000));
    let summary = support::read_json(&out.join("summary.json"));
    assert_eq!(u(&summary["realtime"]["ticks"]), 101, "every tick of 0.5 s at 5 ms: {summary:#}");
    let rows = std::fs::read_to_string(out.join("timeseries.csv")).unwrap().lines().count();
    assert_eq!(rows, 1 + 101, "a header and every tick's row");
    let scen = scenario();
    let o = support::run(args!["launch", &scen, "--out", &out, "--spin", "100"], dir.path(), Duration::from_secs(60));
    o.assert_failure("lockstep launch with --spin");
    assert!(o.stderr.contains("--rt-priority, --cpu and --spin apply to --clock realtime"), "{}", o.stderr);
    for bad in ["0", "1001"] {
        let o = support::run(
            args!["plant", &scen, "--out", &out, "--clock", "realtime", "--spin", bad],
            dir.path(),
            Duration::from_secs(60),
        );
        o.assert_failure("--spin outside 1..=1000");
        assert!(o.stderr.contains("--spin") && o.stderr.contains("1..=1000"), "{}", o.stderr);
    }
}

/// `--rt-priority` and `--cpu` put the plant's tick thread under SCHED_FIFO,
/// lock its memory and pin it, and the run goes on as without them (spinning
/// too); a plant
/// that lacks CAP_SYS_NICE (root with it dropped from its bounding set, by
/// util-linux's `setpriv`) is refused before it starts, saying what it needs.
#[test]
fn the_tick_thread_runs_under_sched_fifo_where_allowed_and_is_refused_clearly_where_not() {
    if !root_or_skip("SCHED_FIFO for the tick thread") {
        return;
    }
    let dir = support::tempdir();
    let out = dir.path().join("fifo");
    // Spinning under SCHED_FIFO yields to Zenoh's threads of the same priority on that CPU.
    let o = launch_realtime(&scenario(), &out, "0.5", "fifo", &["--rt-priority", "10", "--cpu", "0", "--spin", "100"]);
    o.assert_success("a real-time launch with --rt-priority 10 --cpu 0 --spin 100");
    assert!(
        o.stderr.contains("plant: tick thread pinned to CPU 0, SCHED_FIFO priority 10, memory locked"),
        "{}",
        support::tail(&o.stderr, 4000)
    );
    let summary = support::read_json(&out.join("summary.json"));
    assert_eq!(u(&summary["realtime"]["ticks"]), 101, "every tick of 0.5 s at 5 ms: {summary:#}");
    let tick = &summary["realtime"]["tick_thread"];
    assert_eq!((u(&tick["rt_priority"]), u(&tick["cpu"]), u(&tick["spin_us"])), (10, 0, 100), "{summary:#}");
    let refused = dir.path().join("refused");
    let o = Proc::spawn_program(
        "setpriv",
        args![
            "--bounding-set=-sys_nice",
            support::bin(),
            "plant",
            scenario(),
            "--out",
            &refused,
            "--clock",
            "realtime",
            "--rt-priority",
            "10",
            "--endpoint",
            support::free_endpoint()
        ],
        dir.path(),
    )
    .finish(Duration::from_secs(30));
    o.assert_failure("a plant without CAP_SYS_NICE asking for SCHED_FIFO");
    assert!(
        o.stderr.contains("--rt-priority 10: this process may not use SCHED_FIFO") && o.stderr.contains("CAP_SYS_NICE"),
        "{}",
        o.stderr
    );
    assert!(!refused.join("timeseries.csv").exists(), "refused before the run");
}

/// `bench --clock realtime` runs its anchors and a real launch and writes
/// what it measured, with how the plant said its tick thread ran; with
/// `--rt-priority` and `--cpu` the launch's plant and the plant timer's
/// thread run under SCHED_FIFO, and a process that may not use it is
/// refused before anything is measured. Shares of ticks on time are the
/// bench's to report, not asserted here.
#[test]
fn the_real_time_bench_measures_a_launch_next_to_its_anchors_scheduled_as_asked() {
    let dir = support::tempdir();
    let bench = |json: &Path, extra: &[&str]| {
        let mut argv: Vec<std::ffi::OsString> = args![
            "bench",
            "--clock",
            "realtime",
            "--agents",
            "4",
            "--periods",
            "0.005",
            "--steps",
            "200",
            "--json",
            json
        ];
        argv.extend(extra.iter().map(Into::into));
        support::run(argv, dir.path(), Duration::from_secs(120))
    };
    let result = |json: &Path| {
        let doc = support::read_json(json);
        let runs = doc["realtime"].as_array().unwrap_or_else(|| panic!("no realtime results: {doc:#}")).clone();
        assert_eq!(runs.len(), 1, "one (N, period), launched once: {doc:#}");
        let run = runs[0].clone();
        assert_eq!((u(&run["agents"]), run["period"].as_f64()), (4, Some(0.005)), "{run:#}");
        assert_eq!(u(&run["realtime"]["ticks"]), 201, "the launch ran its 200 ticks and the first: {run:#}");
        for anchor in ["thread", "plant", "tokio"] {
            for share in ["within_200us", "cpu_steal"] {
                let v = run["anchors"][anchor][share].as_f64();
                assert!(v.is_some_and(|v| (0.0..=1.0).contains(&v)), "the {anchor} anchor's {share}: {run:#}");
            }
        }
        run
    };
    let plain = dir.path().join("plain.json");
    let o = bench(&plain, &[]);
    o.assert_success("bench --clock realtime");
    assert!(o.stdout.contains("realtime polygon N =   4 at 5.000 ms:"), "{}", o.stdout);
    let run = result(&plain);
    let tick = &run["realtime"]["tick_thread"];
    assert!(tick["rt_priority"].is_null() && tick["cpu"].is_null() && tick["spin_us"].is_null(), "{run:#}");
    if !root_or_skip("the bench under SCHED_FIFO") {
        return;
    }
    let fifo = dir.path().join("fifo.json");
    bench(&fifo, &["--rt-priority", "10", "--cpu", "0"])
        .assert_success("bench --clock realtime --rt-priority 10 --cpu 0");
    let run = result(&fifo);
    let tick = &run["realtime"]["tick_thread"];
    assert_eq!((u(&tick["rt_priority"]), u(&tick["cpu"])), (10, 0), "the launch's plant ran so: {run:#}");
    let refused = dir.path().join("refused.json");
    let mut argv = args!["--bounding-set=-sys_nice", support::bin(), "bench", "--clock", "realtime", "--agents", "4"];
    argv.extend(args!["--periods", "0.005", "--steps", "200", "--rt-priority", "10", "--json", &refused]);
    let o = Proc::spawn_program("setpriv", argv, dir.path()).finish(Duration::from_secs(30));
    o.assert_failure("a bench without CAP_SYS_NICE asking for SCHED_FIFO");
    assert!(o.stderr.contains("--rt-priority 10: this process may not use SCHED_FIFO"), "{}", o.stderr);
    assert!(!o.stdout.contains("timer"), "refused before any timer ran: {}", o.stdout);
    assert!(!refused.exists(), "and before any result was written");
}
