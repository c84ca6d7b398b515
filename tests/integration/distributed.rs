//! `formation launch`: plant, leader and agents as processes over Zenoh on
//! 127.0.0.1, compared with the in-process `formation sim`; plus garbage on
//! the wire, a `kill -9` mid-run, and `formation tap` watching a run.
//!
//! Every test has its own endpoint (a free loopback port) and its own run id.

use crate::support::{self, alive, assert_same_bytes, Proc};
use formation_core::messages::{AgentControl, AgentState, LeaderBroadcast, StepControls, StepStates};
use formation_runtime::codec::{self, WireMessage};
use formation_runtime::keys::{self, Process, RunId};
use formation_runtime::session::ZenohOptions;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Starts `formation launch SCEN --out OUT --horizon H --endpoint EP --run RUN` in `cwd`.
pub(crate) fn spawn_launch(scenario: &Path, out: &Path, horizon: &str, endpoint: &str, run: &str, cwd: &Path) -> Proc {
    spawn_launch_with(scenario, out, horizon, endpoint, run, cwd, &[])
}

/// [`spawn_launch`] with further flags.
pub(crate) fn spawn_launch_with(
    scenario: &Path,
    out: &Path,
    horizon: &str,
    endpoint: &str,
    run: &str,
    cwd: &Path,
    extra: &[&str],
) -> Proc {
    let mut a = args!["launch", scenario, "--out", out, "--horizon", horizon, "--endpoint", endpoint, "--run", run];
    a.extend(extra.iter().map(|s| std::ffi::OsString::from(*s)));
    Proc::spawn(a, cwd)
}

/// `formation sim SCEN --out OUT --horizon H`, which must succeed.
pub(crate) fn sim(scenario: &Path, out: &Path, horizon: &str, cwd: &Path) {
    support::run(args!["sim", scenario, "--out", out, "--horizon", horizon], cwd, Duration::from_secs(60))
        .assert_success("formation sim");
}

fn launch_matches_sim(name: &str) {
    let support::LaunchRun { dir, scenario: scen, launch_out: d1, sim_out: d2, endpoint, run } =
        support::LaunchRun::new(name, name);
    let launch = spawn_launch(&scen, &d1, "2", &endpoint, &run, dir.path());
    sim(&scen, &d2, "2", dir.path());
    let o = launch.finish(Duration::from_secs(60));
    o.assert_success("formation launch");
    assert!(o.stdout.contains(&format!("launch: run {run:?} on {endpoint}")), "{}", o.stdout);
    assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));
    // Same horizon: 2 s at 1 ms is steps 0..=2000.
    assert_eq!(support::read_csv(&d1.join("timeseries.csv")).rows.len(), 2001);
    let summary = support::read_json(&d1.join("summary.json"));
    assert_eq!(summary["performance"]["engine"], "launch", "{summary:#}");
    assert!(summary.get("failure").is_none(), "{summary:#}");
    let drops = &summary["dropped_messages"];
    for field in ["malformed", "wrong_step", "duplicate", "mismatched_id"] {
        assert_eq!(drops[field], 0, "a clean run drops nothing: {summary:#}");
    }
}

#[test]
fn launch_matches_sim_paper_example2() {
    launch_matches_sim("paper-example2");
}

/// `formation plot` draws the figures of a directory written by `formation launch`.
#[test]
fn plot_works_on_a_launch_directory() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let out = dir.path().join("launch");
    let launch = spawn_launch(&scen, &out, "1", &support::free_endpoint(), &support::unique_run("plot"), dir.path());
    launch.finish(Duration::from_secs(60)).assert_success("formation launch");
    support::run(args!["plot", &out], dir.path(), Duration::from_secs(60)).assert_success("formation plot");
    for fig in ["fig2.png", "fig3.png", "fig4.png"] {
        let bytes = std::fs::read(out.join(fig)).unwrap_or_else(|e| panic!("{fig}: {e}"));
        assert!(
            bytes.starts_with(b"\x89PNG\r\n\x1a\n") && bytes.len() > 10_000,
            "{fig} is not a drawn PNG ({} bytes)",
            bytes.len()
        );
    }
}

#[test]
fn launch_matches_sim_hexagon_double_integrator() {
    launch_matches_sim("hexagon-double-integrator");
}

/// Small deterministic PRNG for garbage bytes.
pub(crate) struct XorShift(pub(crate) u64);

impl XorShift {
    pub(crate) fn next(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        self.0 = x;
        x
    }

    /// Random bytes whose length is 3 mod 8: no valid message has such a
    /// length (every layout is a multiple of 8 plus 0 or 4 bytes), so these
    /// can never decode, whatever the bytes.
    pub(crate) fn garbage(&mut self) -> Vec<u8> {
        let len = 3 + 8 * (self.next() % 14) as usize;
        (0..len).map(|_| self.next() as u8).collect()
    }
}

/// One injection target: a data key of the run, with a truncated valid
/// payload and a well-formed message for a step that never comes.
pub(crate) struct Target {
    pub(crate) key: String,
    pub(crate) encoding: zenoh::bytes::Encoding,
    pub(crate) truncated: Vec<u8>,
    pub(crate) future: Vec<u8>,
}

fn target<M: WireMessage>(key: String, valid: M, future: M) -> Target {
    let mut truncated = codec::encode(&valid);
    truncated.truncate(truncated.len() - 5);
    assert!(codec::decode::<M>(&truncated).is_err());
    Target { key, encoding: codec::zenoh_encoding::<M>(), truncated, future: codec::encode(&future) }
}

pub(crate) fn targets(run: &RunId, agents: u32) -> Vec<Target> {
    const FAR: u64 = 1_000_000_000;
    let mut v = Vec::new();
    for i in 1..=agents {
        let state = |step| AgentState { step, t: 0.0, agent: i, p: vec![0.5, -0.5], v: vec![0.0, 0.0] };
        v.push(target(keys::agent_state(run, i), state(1), state(FAR)));
        let control = |step| AgentControl {
            step,
            agent: i,
            u: vec![1.0, 2.0],
            s: vec![0.0, 0.0],
            c: 200.0,
            w_norm: 0.0,
            ages: None,
        };
        v.push(target(keys::agent_control(run, i), control(1), control(FAR)));
    }
    let broadcast =
        |step| LeaderBroadcast { step, t: 0.0, e_r: vec![0.0, 1.0], e_r_dot: vec![0.0, 0.0], v_r: vec![0.2, 0.5] };
    v.push(target(keys::leader_broadcast(run), broadcast(1), broadcast(FAR)));
    // The batches: the plant's states of a step, a multi-agent process's controls.
    let state = |step| AgentState { step, t: 0.0, agent: 1, p: vec![0.5, -0.5], v: vec![0.0, 0.0] };
    let states = |step| StepStates { step, leader: String::new(), states: vec![state(step)], reschedule: None };
    v.push(target(keys::step_states(run), states(1), states(FAR)));
    let control =
        |step| AgentControl { step, agent: 1, u: vec![1.0, 2.0], s: vec![0.0, 0.0], c: 200.0, w_norm: 0.0, ages: None };
    let controls = |step| StepControls { step, controls: vec![control(step)] };
    v.push(target(keys::step_controls(run, 1), controls(1), controls(FAR)));
    v
}

/// Garbage and truncated payloads on every data key while a run is going:
/// the run completes, its results do not change, and since nothing
/// well-formed was forged its integrity stays clean (messages for another
/// step are forgeries: `integrity.rs`).
#[test]
fn garbage_on_every_data_key_changes_nothing() {
    let support::LaunchRun { dir, scenario: scen, launch_out: d1, sim_out: d2, endpoint, run } =
        support::LaunchRun::new("paper-example2", "garbage");
    let run_id = RunId::new(run.clone()).unwrap();
    let mut launch = spawn_launch(&scen, &d1, "3", &endpoint, &run, dir.path());
    launch
        .wait_stdout(Duration::from_secs(30), |l| l.starts_with("launch: run"))
        .unwrap_or_else(|| panic!("launch did not start:\n{}", launch.stderr()));

    let session =
        ZenohOptions::peer(vec![], vec![endpoint.clone()]).open().expect("opening the injecting zenoh session");
    let plant_alive = session
        .liveliness()
        .declare_subscriber(keys::alive(&run_id, Process::Plant))
        .history(true)
        .wait()
        .expect("liveliness subscriber");
    match plant_alive.recv_timeout(Duration::from_secs(30)) {
        Ok(Some(_)) => {}
        other => panic!("no plant token within 30 s ({other:?}):\n{}", launch.stderr()),
    }

    let targets = targets(&run_id, 4);
    let mut rng = XorShift(0x9E37_79B9_7F4A_7C15);
    let mut rounds = 0u64;
    // A token that is not the run's (agent 99) comes and goes: not a death in the run.
    let mut stray =
        Some(session.liveliness().declare_token(keys::alive(&run_id, Process::Agent(99))).wait().expect("token"));
    let deadline = Instant::now() + Duration::from_secs(60);
    let status = loop {
        if let Some(s) = launch.try_wait() {
            break s;
        }
        assert!(
            Instant::now() < deadline,
            "launch still running after 60 s of injection:\n{}",
            support::tail(&launch.stderr(), 8000)
        );
        for t in &targets {
            for payload in [rng.garbage(), t.truncated.clone()] {
                session.put(&t.key, payload).encoding(t.encoding.clone()).wait().expect("put");
            }
        }
        rounds += 1;
        if let Some(token) = stray.take_if(|_| rounds == 10) {
            token.undeclare().wait().expect("undeclaring the stray token");
        }
        // Pace the flood (18 puts a round) so it does not starve a 2-core machine.
        std::thread::sleep(Duration::from_millis(20));
    };
    drop(plant_alive);
    session.close().wait().expect("closing the session");
    let o = launch.finish(Duration::from_secs(10));
    assert!(
        status.success(),
        "the run must survive the garbage ({status}, {rounds} rounds):\n{}",
        support::tail(&o.stderr, 8000)
    );

    sim(&scen, &d2, "3", dir.path());
    assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));

    let summary = support::read_json(&d1.join("summary.json"));
    let drops = &summary["dropped_messages"];
    let count = |f: &str| drops[f].as_u64().unwrap_or_else(|| panic!("dropped_messages.{f} missing: {summary:#}"));
    assert!(count("malformed") > 0, "plant counted no malformed message ({rounds} rounds): {summary:#}");
    assert_eq!(count("wrong_step"), 0, "{summary:#}");
    assert_eq!(count("mismatched_id"), 0, "{summary:#}");
    assert_eq!(summary["integrity"]["status"], "clean", "{summary:#}");
    // The agents and the leader (who hear the state keys) dropped theirs too.
    for who in ["[leader]", "[agent 1]", "[agent 4]"] {
        assert!(
            o.stderr.lines().any(|l| l.starts_with(who) && l.contains("dropped messages")),
            "{who} reported no dropped messages:\n{}",
            support::tail(&o.stderr, 8000)
        );
    }
}

/// The last `error: …` line a process printed (its account of a failure).
fn last_error_line(stderr: &str) -> &str {
    stderr
        .lines()
        .rev()
        .find(|l| l.starts_with("error:"))
        .unwrap_or_else(|| panic!("no error line:\n{}", support::tail(stderr, 8000)))
}

/// `launch: started agent 3 pid=123` (after the log prefix) → ("agent 3", 123).
fn started(line: &str) -> Option<(String, u32)> {
    let rest = &line[line.find("launch: started ")? + "launch: started ".len()..];
    let (name, pid) = rest.rsplit_once(" pid=")?;
    Some((name.to_string(), pid.trim().parse().ok()?))
}

/// `kill -9` of agent 3 mid-run: launch stops everything within 2 s, names
/// the agent and the step, and keeps every complete row.
#[test]
fn kill_9_of_an_agent_stops_the_run_cleanly() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let out = dir.path().join("launch");
    let endpoint = support::free_endpoint();
    let run = support::unique_run("kill");
    let mut launch = spawn_launch(&scen, &out, "30", &endpoint, &run, dir.path());

    launch
        .wait_stderr(Duration::from_secs(30), |l| started(l).is_some_and(|(n, _)| n == "agent 4"))
        .unwrap_or_else(|| panic!("agent 4 was not started:\n{}", launch.stderr()));
    let pids: BTreeMap<String, u32> = launch.stderr_lines().iter().filter_map(|l| started(l)).collect();
    let names: BTreeSet<&str> = pids.keys().map(String::as_str).collect();
    assert_eq!(names, BTreeSet::from(["plant", "leader", "agent 1", "agent 2", "agent 3", "agent 4"]), "{pids:?}");

    launch
        .wait_stderr(Duration::from_secs(60), |l| l.starts_with("[plant]") && l.contains("plant: progress step=1000 "))
        .unwrap_or_else(|| panic!("the plant never reached step 1000:\n{}", support::tail(&launch.stderr(), 8000)));
    assert!(launch.try_wait().is_none(), "launch ended before the kill:\n{}", launch.stderr());

    let victim = pids["agent 3"];
    let killed_at = Instant::now();
    assert!(support::signal(victim as i32, "KILL"), "kill -9 {victim} failed");
    let status = launch.wait_timeout(Duration::from_secs(10));
    let took = killed_at.elapsed();
    let status = status.unwrap_or_else(|| {
        panic!("launch still running 10 s after kill -9 of agent 3:\n{}", support::tail(&launch.stderr(), 8000))
    });
    let o = launch.finish(Duration::from_secs(5));
    eprintln!("kill -9 of agent 3 (pid {victim}): launch exited ({status}) {took:?} later");
    assert!(!status.success(), "launch must fail when an agent dies:\n{}", support::tail(&o.stderr, 8000));
    assert!(
        took <= Duration::from_secs(2),
        "launch took {took:?} (> 2 s) to exit after the kill:\n{}",
        support::tail(&o.stderr, 8000)
    );

    let error = last_error_line(&o.stderr);
    assert!(error.contains("agent 3") && error.contains("step "), "the error must name agent 3 and the step: {error}");

    // Only complete rows, a prefix of the same run in one process.
    let ts = out.join("timeseries.csv");
    let csv = support::read_csv(&ts);
    assert!(csv.text.ends_with('\n'), "the partial timeseries ends mid-row");
    assert!(csv.rows.len() > 1, "only {} data rows", csv.rows.len());
    for (i, row) in csv.rows.iter().enumerate() {
        assert_eq!(row.len(), csv.header.len(), "row {i} is incomplete: {}", row.join(","));
        assert_eq!(row[0], i.to_string(), "rows must be the consecutive steps");
    }
    let full = dir.path().join("sim");
    sim(&scen, &full, "30", dir.path());
    let reference = std::fs::read_to_string(full.join("timeseries.csv")).unwrap();
    assert!(
        reference.starts_with(&csv.text),
        "the partial timeseries ({} rows) is not a prefix of the in-process run",
        csv.rows.len()
    );

    let summary = support::read_json(&out.join("summary.json"));
    let failure = summary["failure"].as_str().unwrap_or_else(|| panic!("summary.json has no failure: {summary:#}"));
    assert!(failure.contains("agent 3"), "failure must name agent 3: {failure}");

    // No process of the run outlives the launch (allow 1 s for reaping).
    let deadline = Instant::now() + Duration::from_secs(1);
    loop {
        let left: Vec<(&String, &u32)> = pids.iter().filter(|(_, &p)| alive(p)).collect();
        if left.is_empty() {
            break;
        }
        assert!(Instant::now() < deadline, "still alive after launch exited: {left:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Fields of each message type in `formation tap` output (docs/wire.md), sorted.
fn documented_fields(ty: &str) -> &'static [&'static str] {
    match ty {
        "AgentState" => &["agent", "p", "step", "t", "type", "v"],
        "StepStates" => &["leader", "reschedule", "states", "step", "type"],
        "AgentControl" => &["agent", "ages", "c", "s", "step", "type", "u", "w_norm"],
        "LeaderBroadcast" => &["e_r", "e_r_dot", "step", "t", "type", "v_r"],
        "PlantStatus" => &["ade", "phase", "sigma_min", "step", "t", "type"],
        "Alive" => &["process", "type"],
        other => panic!("unexpected message type {other:?}"),
    }
}

/// The text of `"field":VALUE` in a tap line (inside the brackets for an
/// array). Numbers are compared from their text: serde_json's default float
/// parser (no `float_roundtrip` feature) can be one ulp off, so
/// `Value::as_f64` cannot be compared exactly with the CSV.
fn raw_value<'a>(line: &'a str, field: &str) -> &'a str {
    let tag = format!("\"{field}\":");
    assert_eq!(line.matches(&tag).count(), 1, "{tag} in {line}");
    let rest = &line[line.find(&tag).unwrap() + tag.len()..];
    match rest.strip_prefix('[') {
        Some(arr) => &arr[..arr.find(']').expect("closing bracket")],
        None => &rest[..rest.find([',', '}']).expect("end of value")],
    }
}

fn parse_f64(s: &str) -> f64 {
    s.trim().parse().unwrap_or_else(|e| panic!("{s:?}: {e}"))
}

/// `formation tap` on a live run prints one JSON object per message, with
/// the documented fields and the values the run records.
#[test]
fn tap_prints_decoded_messages_of_a_live_run() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let out = dir.path().join("launch");
    let endpoint = support::free_endpoint();
    let run = support::unique_run("tap");
    let launch = spawn_launch(&scen, &out, "5", &endpoint, &run, dir.path());
    launch
        .wait_stdout(Duration::from_secs(30), |l| l.starts_with("launch: run"))
        .unwrap_or_else(|| panic!("launch did not start:\n{}", launch.stderr()));
    let tap = Proc::spawn(
        args!["tap", format!("formation/{run}/**"), "--connect", &endpoint, "--count", "200", "--duration", "30"],
        dir.path(),
    );
    let t = tap.finish(Duration::from_secs(45));
    t.assert_success("formation tap");
    let o = launch.finish(Duration::from_secs(60));
    o.assert_success("formation launch");

    let csv = support::read_csv(&out.join("timeseries.csv"));
    let col = |name: &str| csv.header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name}"));
    let lines: Vec<&str> = t.stdout.lines().collect();
    let data_lines = lines.iter().filter(|l| !l.contains("\"alive\":")).count();
    assert_eq!(data_lines, 200, "--count 200 prints 200 data lines (and the liveliness lines):\n{}", t.stdout);
    let mut seen: BTreeMap<String, usize> = BTreeMap::new();
    for line in &lines {
        let v: serde_json::Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("not JSON ({e}): {line}"));
        let obj = v.as_object().unwrap_or_else(|| panic!("not an object: {line}"));
        assert_eq!(obj["run"], run.as_str(), "{line}");
        let key = obj["key"].as_str().unwrap_or_else(|| panic!("no key: {line}"));
        let msg = obj["message"].as_object().unwrap_or_else(|| panic!("no message: {line}"));
        let ty = msg["type"].as_str().unwrap_or_else(|| panic!("no type: {line}"));
        let mut fields: Vec<&str> = msg.keys().map(String::as_str).collect();
        fields.sort_unstable();
        assert_eq!(fields, documented_fields(ty), "{line}");
        let (_, topic) = keys::parse(key).unwrap_or_else(|| panic!("not a formation key: {line}"));
        assert_eq!(obj.get("encoding").and_then(|e| e.as_str()), codec::encoding_for(&topic), "{line}");
        if ty == "Alive" {
            assert!(obj["alive"].is_boolean(), "a liveliness line says whether the process is there: {line}");
        } else if let Some(i) = topic.agent() {
            assert_eq!(msg["agent"], i, "{line}");
        }
        if ty == "AgentState" {
            // The very state the plant recorded at that step.
            let step = msg["step"].as_u64().unwrap() as usize;
            let i = msg["agent"].as_u64().unwrap();
            let row = &csv.rows[step];
            for field in ["p", "v"] {
                let got: Vec<f64> = raw_value(line, field).split(',').map(parse_f64).collect();
                let want: Vec<f64> =
                    ["x", "y"].iter().map(|a| parse_f64(&row[col(&format!("{field}{i}_{a}"))])).collect();
                assert_eq!(got, want, "{field} of {line}");
            }
            assert_eq!(parse_f64(raw_value(line, "t")), parse_f64(&row[1]), "t of {line}");
        }
        *seen.entry(ty.to_string()).or_default() += 1;
    }
    for ty in ["AgentState", "AgentControl", "LeaderBroadcast", "Alive"] {
        assert!(seen.contains_key(ty), "no {ty} among 200 tapped messages: {seen:?}");
    }
}

/// A 30 s launch of the paper scenario that has reached step 1000, with the
/// pids of its six children.
fn launch_past_step_1000(dir: &Path, out: &Path, tag: &str) -> (Proc, BTreeMap<String, u32>) {
    let scen = support::scenario("paper-example2");
    let launch = spawn_launch(&scen, out, "30", &support::free_endpoint(), &support::unique_run(tag), dir);
    launch
        .wait_stderr(Duration::from_secs(60), |l| l.starts_with("[plant]") && l.contains("plant: progress step=1000 "))
        .unwrap_or_else(|| panic!("the plant never reached step 1000:\n{}", support::tail(&launch.stderr(), 8000)));
    let pids: BTreeMap<String, u32> = launch.stderr_lines().iter().filter_map(|l| started(l)).collect();
    assert_eq!(pids.len(), 6, "{pids:?}");
    (launch, pids)
}

/// After a stopped run: no child runs past `within`, the plant's summary says
/// a process went away, and the timeseries holds only complete rows.
fn assert_stopped_cleanly(out: &Path, pids: &BTreeMap<String, u32>, within: Duration) {
    let deadline = Instant::now() + within;
    while pids.values().any(|&p| support::running(p)) {
        assert!(
            Instant::now() < deadline,
            "children still running: {:?}",
            pids.iter().filter(|(_, &p)| support::running(p)).collect::<Vec<_>>()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let summary = support::read_json(&out.join("summary.json"));
    let failure = summary["failure"].as_str().unwrap_or_else(|| panic!("summary.json has no failure: {summary:#}"));
    assert!(failure.contains("went away"), "{failure}");
    let csv = support::read_csv(&out.join("timeseries.csv"));
    assert!(csv.text.ends_with('\n') && csv.rows.len() > 1000, "{} rows", csv.rows.len());
    assert!(csv.rows.iter().all(|r| r.len() == csv.header.len()), "incomplete row");
}

/// `kill -9` of the launcher itself: its children see their stdin pipe close,
/// the agents and the leader leave, the plant records why and keeps every
/// complete row, and nothing of the run keeps running.
#[test]
fn kill_9_of_the_launcher_leaves_no_orphans_and_keeps_the_rows() {
    let dir = support::tempdir();
    let out = dir.path().join("launch");
    let (mut launch, pids) = launch_past_step_1000(dir.path(), &out, "orphans");
    assert!(support::signal(launch.pid() as i32, "KILL"), "kill -9 of the launcher failed");
    assert!(launch.wait_timeout(Duration::from_secs(5)).is_some(), "the launcher survived kill -9");
    // The plant waits up to 5 s for the others to leave; give it 8 s in all.
    assert_stopped_cleanly(&out, &pids, Duration::from_secs(8));
    let failure = support::read_json(&out.join("summary.json"))["failure"].as_str().unwrap_or_default().to_string();
    assert!(failure.starts_with("the launcher went away"), "the launcher's death, not an agent's: {failure}");
}

/// Ctrl-C (SIGINT) to the launcher: it stops the children in order, the plant
/// records why and keeps every complete row, and launch exits non-zero.
#[test]
fn ctrl_c_stops_every_child_and_keeps_the_rows() {
    let dir = support::tempdir();
    let out = dir.path().join("launch");
    let (mut launch, pids) = launch_past_step_1000(dir.path(), &out, "sigint");
    assert!(support::signal(launch.pid() as i32, "INT"), "kill -INT of the launcher failed");
    let status = launch.wait_timeout(Duration::from_secs(15)).expect("launch still running 15 s after Ctrl-C");
    assert!(!status.success(), "an interrupted launch must fail");
    assert!(launch.stderr().contains("interrupted"), "{}", support::tail(&launch.stderr(), 4000));
    // Launch itself waited for its children, so none may be left now.
    assert_stopped_cleanly(&out, &pids, Duration::ZERO);
}

/// A process that stops answering (SIGSTOP) while its token stays: the plant
/// gives up after the step timeout, names that process alone and the step,
/// and keeps every complete row; launch fails with the plant's account.
fn silent_process_is_named(victim: &str, blamed: &str) {
    assert!(silent_process_named_once(victim, blamed, false));
}

/// One try of [`silent_process_is_named`]. With `mid_put_retry`, a run in
/// which the stop caught the leader in the middle of its broadcast's fan-out
/// (some agents had it and answered, the others wait: the plant, which got it
/// too, cannot tell this from those agents stalling, and names them) returns
/// `false` instead of failing, so the caller can try once more.
fn silent_process_named_once(victim: &str, blamed: &str, mid_put_retry: bool) -> bool {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let out = dir.path().join("launch");
    let run = support::unique_run("silent");
    let mut launch =
        spawn_launch_with(&scen, &out, "30", &support::free_endpoint(), &run, dir.path(), &["--step-timeout", "1"]);
    launch
        .wait_stderr(Duration::from_secs(60), |l| l.starts_with("[plant]") && l.contains("plant: progress step=1000 "))
        .unwrap_or_else(|| panic!("the plant never reached step 1000:\n{}", support::tail(&launch.stderr(), 8000)));
    let pids: BTreeMap<String, u32> = launch.stderr_lines().iter().filter_map(|l| started(l)).collect();
    let pid = pids[victim] as i32;
    assert!(support::signal(pid, "STOP"), "kill -STOP {victim}");
    let said = launch.wait_stderr(Duration::from_secs(10), |l| l.contains("no message from"));
    // Let it run again so that it sees the plant leave, as a process that was
    // only stalled would.
    assert!(support::signal(pid, "CONT"), "kill -CONT {victim}");
    let said = said.unwrap_or_else(|| panic!("no step timeout:\n{}", support::tail(&launch.stderr(), 8000)));
    let status = launch.wait_timeout(Duration::from_secs(15)).expect("launch still running 15 s after the timeout");
    let o = launch.finish(Duration::from_secs(5));
    assert!(!status.success(), "a stalled {victim} must fail the run");
    let error = last_error_line(&o.stderr);
    let expected = format!("no message from {blamed} within 1s");
    if mid_put_retry && !error.contains(&expected) && error.contains("no message from agent") {
        eprintln!("the stop caught the leader mid-put ({error}); trying once more");
        return false;
    }
    assert!(error.contains(&expected) && error.contains("step "), "{error} should say {expected:?}\n{said}");
    let summary = support::read_json(&out.join("summary.json"));
    assert!(summary["failure"].as_str().is_some_and(|f| f.contains(&expected)), "{summary:#}");
    let csv = support::read_csv(&out.join("timeseries.csv"));
    assert!(csv.text.ends_with('\n') && csv.rows.len() > 1000, "{} rows", csv.rows.len());
    assert!(csv.rows.iter().all(|r| r.len() == csv.header.len()), "incomplete row");
    assert!(pids.values().all(|&p| !support::running(p)), "children left: {pids:?}");
    true
}

#[test]
fn a_stalled_agent_is_named_after_the_step_timeout() {
    silent_process_is_named("agent 2", "agent 2");
}

/// The agents wait for the broadcast, so a stalled leader is named alone.
#[test]
fn a_stalled_leader_is_named_alone() {
    if !silent_process_named_once("leader", "leader", true) {
        assert!(silent_process_named_once("leader", "leader", false));
    }
}

/// `kill -9` of the plant: the leader and every agent see its token go and
/// exit on their own (the launcher does not have to kill them).
#[test]
fn kill_9_of_the_plant_ends_every_other_process() {
    let dir = support::tempdir();
    let out = dir.path().join("launch");
    let (mut launch, pids) = launch_past_step_1000(dir.path(), &out, "plantkill");
    assert!(support::signal(pids["plant"] as i32, "KILL"), "kill -9 of the plant");
    let status = launch.wait_timeout(Duration::from_secs(10)).expect("launch still running 10 s after the plant died");
    let o = launch.finish(Duration::from_secs(5));
    assert!(!status.success());
    let error = last_error_line(&o.stderr);
    assert!(error.contains("plant was killed by signal 9"), "{error}");
    assert!(!error.contains("did not exit"), "the others had to be killed: {error}");
    for who in ["leader", "agent 1", "agent 2", "agent 3", "agent 4"] {
        let prefix = format!("[{who}] error: plant went away at step ");
        assert!(o.stderr.lines().any(|l| l.starts_with(&prefix)), "{who} did not say why it left:\n{}", o.stderr);
    }
    assert!(pids.values().all(|&p| !support::running(p)), "children left: {pids:?}");
    // Launch wrote the account the plant could not; the rows it flushed on
    // its 50 ms timer are on disk, up to about where it died.
    let summary = support::read_json(&out.join("summary.json"));
    let failure = summary["failure"].as_str().unwrap_or_else(|| panic!("no failure: {summary:#}"));
    assert!(failure.contains("plant was killed by signal 9") && failure.contains("complete rows on disk"), "{failure}");
    let csv = support::read_csv(&out.join("timeseries.csv"));
    // It was killed just after logging step 1000; at ~1 step/ms, the rows of
    // its last flush interval (50 ms) may be missing, not more.
    assert!(csv.rows.len() > 800, "{} rows", csv.rows.len());
    assert!(csv.rows.iter().all(|r| r.len() == csv.header.len()), "incomplete row");
    assert!(failure.contains(&format!("{} complete rows on disk", csv.rows.len())), "{failure}");
}

/// The plant cannot listen (its port is taken): launch fails saying why, and
/// the plant's summary.json records it.
#[test]
fn a_plant_that_cannot_listen_is_explained() {
    let dir = support::tempdir();
    let out = dir.path().join("launch");
    let taken = std::net::TcpListener::bind("127.0.0.1:0").expect("binding a loopback port");
    let endpoint = format!("tcp/{}", taken.local_addr().unwrap());
    let scen = support::scenario("paper-example2");
    let run = support::unique_run("taken");
    let launch = spawn_launch_with(&scen, &out, "1", &endpoint, &run, dir.path(), &["--startup-timeout", "2"]);
    let o = launch.finish(Duration::from_secs(30));
    o.assert_failure("launch on a taken port");
    let error = last_error_line(&o.stderr);
    assert!(
        error.contains("plant exited with status 1") && error.contains("opening the zenoh session failed"),
        "{error}"
    );
    let summary = support::read_json(&out.join("summary.json"));
    assert!(summary["failure"].as_str().is_some_and(|f| f.contains("opening the zenoh session failed")), "{summary:#}");
    drop(taken);
}

/// An agent whose plant never appears gives up after the startup timeout.
#[test]
fn an_agent_without_a_plant_gives_up() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let endpoint = support::free_endpoint();
    let o = support::run(
        args!["agent", &scen, "--id", "2", "--endpoint", &endpoint, "--startup-timeout", "1"],
        dir.path(),
        Duration::from_secs(20),
    );
    o.assert_failure("agent without a plant");
    assert!(o.stderr.contains("error: startup: no sign of plant after 1s"), "{}", o.stderr);
}

/// `launch` of the lockstep benchmark's workload for `n` agents
/// (`bench::lockstep_scenario`) with `per_process` agents in each agent
/// process is byte-identical to `formation sim`.
fn workload_launch_matches_sim(n: usize, per_process: usize, horizon: &str) {
    let dir = support::tempdir();
    let scen = dir.path().join(format!("workload-{n}.toml"));
    let text = formation_runtime::bench::lockstep_scenario(n, horizon.parse().unwrap()).unwrap();
    std::fs::write(&scen, text).unwrap();
    let (d1, d2) = (dir.path().join("launch"), dir.path().join("sim"));
    let run = support::unique_run(&format!("n{n}k{per_process}"));
    let launch = spawn_launch_with(
        &scen,
        &d1,
        horizon,
        &support::free_endpoint(),
        &run,
        dir.path(),
        &["--agents-per-process", &per_process.to_string(), "--no-plot"],
    );
    let o = launch.finish(Duration::from_secs(180));
    o.assert_success(&format!("launch of {n} agents, {per_process} per process"));
    let processes = n.div_ceil(per_process);
    let started = if per_process == 1 { "launch: started agent " } else { "launch: started agents " };
    assert_eq!(o.stderr.matches(started).count(), processes, "{}", support::tail(&o.stderr, 4000));
    support::run(args!["sim", &scen, "--out", &d2, "--no-plot"], dir.path(), Duration::from_secs(60))
        .assert_success("sim");
    assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));
}

/// 64 agents in 8 processes (`--agents-per-process 8`, each process one
/// Zenoh session hosting 8 agents with their own keys and tokens): the run
/// is byte-identical to `formation sim`.
#[test]
fn sixty_four_agents_in_eight_processes_match_sim() {
    workload_launch_matches_sim(64, 8, "0.2");
}

/// 64 agent processes, one agent each (66 processes with plant and leader).
#[test]
fn sixty_four_agent_processes_match_sim() {
    workload_launch_matches_sim(64, 1, "0.1");
}

/// 1 000 agents (a 25 × 40 grid) in 8 processes of 125.
#[test]
fn a_thousand_agents_in_eight_processes_match_sim() {
    workload_launch_matches_sim(1000, 125, "0.05");
}

/// `topics` and `tap` that cannot reach their endpoint say so and exit 1.
#[test]
fn inspection_without_a_reachable_endpoint_fails_clearly() {
    let dir = support::tempdir();
    let nobody = support::free_endpoint();
    for cmd in ["topics", "tap"] {
        let o = support::run(
            args![cmd, "--endpoint", &nobody, "--connect-timeout", "1"],
            dir.path(),
            Duration::from_secs(20),
        );
        o.assert_failure(&format!("{cmd} without an endpoint"));
        assert!(o.stderr.contains("could not reach any of") && o.stderr.contains(&nobody), "{cmd}: {}", o.stderr);
    }
}

/// A `tap` started before a run sees it from its first steps (observers are
/// not part of the startup barrier, so step 0 itself is likely, not certain).
#[test]
fn a_tap_started_before_the_run_sees_step_zero() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let endpoint = support::free_endpoint();
    let run = support::unique_run("early-tap");
    let tap = Proc::spawn(args!["tap", "--run", &run, "--endpoint", &endpoint, "--count", "20"], dir.path());
    std::thread::sleep(Duration::from_millis(300));
    let launch = spawn_launch(&scen, &dir.path().join("l"), "0.5", &endpoint, &run, dir.path());
    launch.finish(Duration::from_secs(60)).assert_success("launch");
    let o = tap.finish(Duration::from_secs(20));
    o.assert_success("tap");
    let first = o.stdout.lines().find(|l| l.contains("\"AgentState\"")).unwrap_or_else(|| panic!("{}", o.stdout));
    let step: u64 = first.split("\"step\":").nth(1).and_then(|r| r.split(',').next()?.parse().ok()).expect("a step");
    // Before session 3 a tap started early first saw step 189 or 231. The
    // run may start before the tap's next connect retry (50 ms): on a loaded
    // machine the first state seen was step 36 or 44 (0.05 s of run).
    assert!(step < 100, "the first state seen: {first}");
}
