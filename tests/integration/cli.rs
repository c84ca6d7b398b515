//! One-process commands: `sim`, `check`, `rigidity`, and `launch`'s scenario
//! validation (which must fail before any child process starts).

use crate::support::{self, edited_copy, replace_once, run};
use std::path::Path;
use std::time::Duration;

const T: Duration = Duration::from_secs(60);

#[test]
fn sim_writes_full_timeseries_and_summary() {
    let dir = support::tempdir();
    let out = dir.path().join("out");
    let o = run(args!["sim", &support::scenario("paper-example2"), "--out", &out], dir.path(), T);
    o.assert_success("formation sim");

    let csv = support::read_csv(&out.join("timeseries.csv"));
    assert!(csv.text.starts_with("step,t,p1_x"), "header: {:?}", csv.header);
    assert!(csv.text.ends_with('\n'));
    // Horizon 10 s at 1 ms, steps 0..=10000, record_every = 1.
    assert_eq!(csv.rows.len(), 10_001, "data rows");
    for (i, row) in csv.rows.iter().enumerate() {
        assert_eq!(row.len(), csv.header.len(), "row {i} has {} fields, header {}", row.len(), csv.header.len());
    }
    assert_eq!(csv.rows[0][0], "0");
    assert_eq!(csv.rows[10_000][0], "10000");
    assert_eq!(csv.rows[10_000][1], "10");

    let summary = support::read_json(&out.join("summary.json"));
    assert_eq!(summary["metrics"]["all_finite"], serde_json::Value::Bool(true), "{summary:#}");
    assert_eq!(summary["metrics"]["steps"], 10_001, "{summary:#}");
    assert_eq!(summary["performance"]["engine"], "sim");
    assert!(summary.get("failure").is_none(), "{summary:#}");

    // The paper's figures come with the run (as with launch), unless --no-plot.
    for fig in ["fig2.png", "fig3.png", "fig4.png"] {
        let bytes = std::fs::read(out.join(fig)).unwrap_or_else(|e| panic!("{fig}: {e}"));
        assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n"), "{fig} is not a PNG");
    }
    let bare = dir.path().join("bare");
    let o = run(
        args!["sim", &support::scenario("paper-example2"), "--out", &bare, "--horizon", "0.1", "--no-plot"],
        dir.path(),
        T,
    );
    o.assert_success("formation sim --no-plot");
    assert!(bare.join("timeseries.csv").exists() && !bare.join("fig2.png").exists());
}

#[test]
fn check_accepts_shipped_scenarios() {
    let dir = support::tempdir();
    for name in ["paper-example2", "hexagon-double-integrator", "square-realtime"] {
        let path = support::scenario(name);
        let o = run(args!["check", &path], dir.path(), T);
        o.assert_success(&format!("formation check {name}"));
        assert!(o.stdout.contains("ok"), "{name}: {}", o.stdout);
    }
}

/// A broken copy of the paper scenario, and what `check` must say about it.
struct Bad {
    file: &'static str,
    edit: fn(&str) -> String,
    field: &'static str,
}

const BAD: &[Bad] = &[
    // One run-id rule for scenarios and keys: what `launch` would refuse, `check` refuses.
    Bad {
        file: "dot-run.toml",
        edit: |t| replace_once(t, "name = \"paper-example2\"", "name = \"paper-example2\"\nrun = \"..\""),
        field: "run",
    },
    Bad {
        file: "space-name.toml",
        edit: |t| replace_once(t, "name = \"paper-example2\"", "name = \"my run\""),
        field: "name",
    },
    Bad { file: "neg-kv.toml", edit: |t| replace_once(t, "\nk_v = 15.0", "\nk_v = -1.0"), field: "controller.k_v" },
    Bad {
        file: "unknown-key.toml",
        edit: |t| replace_once(t, "\nk_v = 15.0", "\nk_v = 15.0\nfoo = 1"),
        field: "controller.foo",
    },
    // Agent 2 is agents[1]; tau_max is 0.2.
    Bad {
        file: "long-delay.toml",
        edit: |t| replace_once(t, "\ndelay = 0.18", "\ndelay = 0.5"),
        field: "agents[1].delay",
    },
];

fn assert_names_file_and_field(o: &support::Output, path: &Path, field: &str) {
    o.assert_failure(&format!("{field} in {}", path.display()));
    let err = &o.stderr;
    assert!(err.contains(&path.display().to_string()), "stderr must name the file {}:\n{err}", path.display());
    assert!(err.contains(field), "stderr must name the field {field}:\n{err}");
    assert!(!err.contains("panicked"), "a bad scenario must not panic:\n{err}");
}

#[test]
fn check_rejects_bad_scenarios_naming_file_and_field() {
    let dir = support::tempdir();
    let src = support::scenario("paper-example2");
    for bad in BAD {
        let path = edited_copy(&src, dir.path(), bad.file, bad.edit);
        let o = run(args!["check", &path], dir.path(), T);
        assert_names_file_and_field(&o, &path, bad.field);
    }
}

#[test]
fn launch_rejects_bad_scenario_before_starting_processes() {
    let dir = support::tempdir();
    let src = support::scenario("paper-example2");
    let bad = &BAD[0];
    let path = edited_copy(&src, dir.path(), bad.file, bad.edit);
    let out = dir.path().join("out");
    let endpoint = support::free_endpoint();
    let run_id = support::unique_run("badlaunch");
    let o = run(
        args!["launch", &path, "--out", &out, "--endpoint", &endpoint, "--run", &run_id],
        dir.path(),
        Duration::from_secs(20),
    );
    assert_names_file_and_field(&o, &path, bad.field);
    // Refused before any child starts, so long before the startup barrier's
    // 30 s would have run out (a bound with room for a busy machine, not a
    // speed target).
    assert!(
        o.elapsed < Duration::from_secs(15),
        "a bad scenario must fail before any startup wait, took {:?}",
        o.elapsed
    );
    assert!(!o.stderr.contains("launch: started"), "no child may be started:\n{}", o.stderr);
    assert!(!o.stdout.contains("launch: run"), "no run may be announced:\n{}", o.stdout);
    assert!(!out.join("timeseries.csv").exists(), "no results may be written");
}

#[test]
fn rigidity_reports_paper_square() {
    let dir = support::tempdir();
    let o = run(args!["rigidity", &support::scenario("paper-example2")], dir.path(), T);
    o.assert_success("formation rigidity");
    let expected = (2.0 - 2f64.sqrt()).sqrt();
    assert_eq!(format!("{expected:.6}"), "0.765367");
    let line_of = |start: &str| {
        o.stdout.lines().find(|l| l.starts_with(start)).unwrap_or_else(|| panic!("no {start} line:\n{}", o.stdout))
    };
    let line = line_of("sigma_min");
    assert!(line.contains("0.765367"), "{line}");
    let rigid = line_of("rigid");
    assert!(rigid.trim_end().ends_with("true"), "{rigid}");
    let inf = line_of("infinitesimally rigid");
    assert!(inf.contains(": true"), "{inf}");
    // Agents 1 and 3 carry the diagonal: three neighbours each, the first named.
    let hub = line_of("neighbours per agent");
    assert!(hub.starts_with("neighbours per agent: at most 3 (agent 1), mean 2.50"), "{hub}");

    // The JSON report carries the same numbers.
    let o = run(args!["rigidity", &support::scenario("paper-example2"), "--json"], dir.path(), T);
    o.assert_success("formation rigidity --json");
    let v: serde_json::Value = serde_json::from_str(&o.stdout).unwrap_or_else(|e| panic!("{e}: {}", o.stdout));
    let sigma = v["sigma_min"].as_f64().expect("sigma_min");
    assert!((sigma - expected).abs() < 1e-9, "sigma_min {sigma} vs {expected}");
    assert_eq!(v["infinitesimally_rigid"], true);
    assert_eq!((v["max_neighbours"].as_u64(), v["max_neighbours_agent"].as_u64()), (Some(3), Some(1)), "{v:#}");
    assert_eq!(v["mean_neighbours"].as_f64(), Some(2.5));
}

/// A scenario with a modelled `[network]`: `sim` runs the asynchronous
/// engine and writes `network.json`; `launch`, whose processes run over the
/// real links, refuses it naming the section instead of ignoring it.
#[test]
fn a_modelled_network_runs_in_sim_and_is_refused_by_launch() {
    let dir = support::tempdir();
    let src = support::scenario("paper-example2");
    let path = edited_copy(&src, dir.path(), "net.toml", |t| {
        format!("{t}\n[network]\nlatency = 0.001\nloss = 0.05\nseed = 3\n")
    });
    let out = dir.path().join("sim");
    run(args!["sim", &path, "--out", &out, "--horizon", "1", "--no-plot"], dir.path(), T).assert_success("sim");
    let stats = support::read_json(&out.join("network.json"));
    let control = &stats["links"]["agent_control"];
    assert!(control["lost"].as_u64().unwrap() > 0 && control["delivered"].as_u64().unwrap() > 0, "{stats:#}");
    let o = run(args!["launch", &path, "--out", dir.path().join("l")], dir.path(), T);
    assert_names_file_and_field(&o, &path, "network");
}

/// (topic, log time, JSON) of every message of an MCAP recording.
fn recorded(path: &Path) -> Vec<(String, u64, serde_json::Value)> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    mcap::MessageStream::new(&bytes)
        .expect("an MCAP file")
        .map(|m| {
            let m = m.expect("a whole message");
            assert_eq!(m.channel.message_encoding, "json");
            let schema = m.channel.schema.as_ref().expect("every channel has a schema");
            assert_eq!(schema.encoding, "jsonschema");
            (m.channel.topic.clone(), m.log_time, serde_json::from_slice(&m.data).expect("JSON"))
        })
        .collect()
}

/// `sim --record` and `launch --record` of the same scenario hold the same
/// messages (one channel per key, JSON with a JSON Schema, simulated time as
/// log time), every step of every key, and the states are the CSV's.
#[test]
fn sim_and_launch_recordings_hold_the_same_messages() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let (a, b) = (dir.path().join("sim.mcap"), dir.path().join("launch.mcap"));
    let out = dir.path().join("sim");
    run(args!["sim", &scen, "--out", &out, "--horizon", "0.5", "--no-plot", "--record", &a], dir.path(), T)
        .assert_success("sim --record");
    let endpoint = support::free_endpoint();
    let l = dir.path().join("launch");
    run(
        args!["launch", &scen, "--out", &l, "--horizon", "0.5", "--no-plot", "--record", &b, "--endpoint", &endpoint],
        dir.path(),
        Duration::from_secs(60),
    )
    .assert_success("launch --record");
    let (ra, rb) = (recorded(&a), recorded(&b));
    assert_eq!(ra, rb, "the same messages in the same order");
    // 501 steps × (4 states + 4 controls + broadcast + metrics), and the
    // scene at steps 0, 40, …, 480 (every 40 ms) and the last, 500.
    let scene_topic = "formation/paper-example2/scene";
    let scenes: Vec<_> = ra.iter().filter(|m| m.0 == scene_topic).collect();
    assert_eq!(ra.len() - scenes.len(), 501 * 10);
    let times: Vec<u64> = scenes.iter().map(|m| m.1).collect();
    let want: Vec<u64> = (0..=12).map(|k| k * 40_000_000).chain([500_000_000]).collect();
    assert_eq!(times, want, "the scene every 40 ms of simulated time and at the end");
    for (_, _, scene) in &scenes {
        let entities = scene["entities"].as_array().expect("entities");
        for i in 1..=4 {
            let agent = entities.iter().find(|e| e["id"] == format!("agent/{i}")).expect("each agent");
            assert_eq!(agent["spheres"].as_array().map(Vec::len), Some(1), "{agent}");
        }
        let edges = entities.iter().find(|e| e["id"] == "edges").expect("the edges");
        assert_eq!(edges["lines"][0]["points"].as_array().map(Vec::len), Some(10), "5 edges");
        assert!(entities.iter().any(|e| e["id"] == "target"), "the target");
    }
    let bytes = std::fs::read(&a).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
    let channel = summary.channels.values().find(|c| c.topic == scene_topic).expect("the scene channel");
    let schema = channel.schema.as_ref().expect("its schema");
    assert_eq!((schema.name.as_str(), schema.encoding.as_str()), ("foxglove.SceneUpdate", "jsonschema"));
    let foxglove: serde_json::Value = serde_json::from_slice(&schema.data).expect("Foxglove's JSON Schema");
    assert_eq!(foxglove["title"], "foxglove.SceneUpdate");
    let state_1: Vec<_> = ra.iter().filter(|m| m.0 == "formation/paper-example2/agent/1/state").collect();
    assert_eq!(state_1.len(), 501);
    assert_eq!(state_1[500].1, 500_000_000, "log time is the simulated time in ns");
    let csv = support::read_csv(&out.join("timeseries.csv"));
    let px = csv.header.iter().position(|h| h == "p1_x").expect("a p1_x column");
    let last = &state_1[500].2;
    assert_eq!(last["p"][0].as_f64().unwrap().to_string(), csv.rows[500][px].parse::<f64>().unwrap().to_string());
    let metrics: Vec<_> = ra.iter().filter(|m| m.0.ends_with("/plant/metrics")).collect();
    assert!(metrics.iter().all(|m| m.2["ade"].is_number() && m.2["sigma_min"].is_number()), "ADE and σ_min charted");
}

/// docs/foxglove-layout.json charts what a `sim --record` of the paper
/// scenario holds: every path's topic is a channel of the file, and its field
/// (with its index) is a number in that channel's messages.
#[test]
fn the_foxglove_layout_charts_fields_the_recording_has() {
    let dir = support::tempdir();
    let file = dir.path().join("paper.mcap");
    let scen = support::scenario("paper-example2");
    let out = dir.path().join("sim");
    run(args!["sim", &scen, "--out", &out, "--horizon", "0.2", "--no-plot", "--record", &file], dir.path(), T)
        .assert_success("sim --record");
    let messages = recorded(&file);
    let layout = support::read_json(&support::workspace_root().join("docs/foxglove-layout.json"));
    let panels = layout["configById"].as_object().expect("configById");
    assert!(panels.len() >= 4, "{layout:#}");
    let mut checked = 0;
    for (id, panel) in panels {
        for path in panel["paths"].as_array().unwrap_or_else(|| panic!("{id}: paths")) {
            let value = path["value"].as_str().expect("a message path");
            // Foxglove's `topic.field[index]`: our topics have no dots.
            let (topic, field) = value.split_once('.').unwrap_or_else(|| panic!("{value}: no field"));
            let (name, index) = match field.split_once('[') {
                Some((n, i)) => (n, Some(i.trim_end_matches(']').parse::<usize>().expect("an index"))),
                None => (field, None),
            };
            let on_topic: Vec<_> = messages.iter().filter(|m| m.0 == topic).collect();
            assert!(!on_topic.is_empty(), "{value}: no channel {topic} in the recording");
            for m in on_topic {
                let v = &m.2[name];
                let v = index.map_or(v, |i| &v[i]);
                assert!(v.is_number(), "{value}: {v} in {}", m.2);
            }
            checked += 1;
        }
    }
    assert!(checked >= 10, "{checked} paths");
}

/// `sim --threads 2` writes the same bytes as one thread.
#[test]
fn sim_on_two_threads_gives_the_same_bytes() {
    let dir = support::tempdir();
    let scen = support::scenario("hexagon-double-integrator");
    let (a, b) = (dir.path().join("t1"), dir.path().join("t2"));
    for (out, t) in [(&a, "1"), (&b, "2")] {
        run(args!["sim", &scen, "--out", out, "--horizon", "2", "--no-plot", "--threads", t], dir.path(), T)
            .assert_success("sim --threads");
    }
    support::assert_same_bytes(&a.join("timeseries.csv"), &b.join("timeseries.csv"));
}

/// `--set KEY=VALUE` runs as the edited file would, in `sim` and in
/// `launch` (whose plant child gets the same settings), and a bad one is
/// refused naming it.
#[test]
fn a_set_key_runs_as_the_edited_file_would() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let edited = edited_copy(&scen, dir.path(), "edited.toml", |t| {
        replace_once(&replace_once(t, "k_c = 200.0", "k_c = 80.0"), "delay = 0.18", "delay = 0.05")
    });
    let sets = ["--set", "controller.k_c=80", "--set", "agents.1.delay=0.05"];
    let (by_file, by_set, launched) = (dir.path().join("file"), dir.path().join("set"), dir.path().join("launch"));
    run(args!["sim", &edited, "--out", &by_file, "--horizon", "0.5", "--no-plot"], dir.path(), T)
        .assert_success("sim of the edited file");
    let mut a = args!["sim", &scen, "--out", &by_set, "--horizon", "0.5", "--no-plot"];
    a.extend(sets.iter().map(std::ffi::OsString::from));
    run(a, dir.path(), T).assert_success("sim --set");
    support::assert_same_bytes(&by_file.join("timeseries.csv"), &by_set.join("timeseries.csv"));
    let untouched = dir.path().join("untouched");
    run(args!["sim", &scen, "--out", &untouched, "--horizon", "0.5", "--no-plot"], dir.path(), T).assert_success("sim");
    assert_ne!(
        std::fs::read(untouched.join("timeseries.csv")).unwrap(),
        std::fs::read(by_set.join("timeseries.csv")).unwrap(),
        "the settings changed the run"
    );
    let mut a = args!["launch", &scen, "--out", &launched, "--horizon", "0.5", "--no-plot"];
    a.extend(sets.iter().map(std::ffi::OsString::from));
    run(a, dir.path(), T).assert_success("launch --set");
    support::assert_same_bytes(&by_file.join("timeseries.csv"), &launched.join("timeseries.csv"));
    let o = run(args!["check", &scen, "--set", "agents.9.delay=0.1"], dir.path(), T);
    o.assert_failure("a --set past the agents");
    assert!(o.stderr.contains("--set agents.9.delay=0.1") && o.stderr.contains("4 entries"), "{}", o.stderr);
    let o = run(args!["check", &scen, "--set", "controller.k_c=-1"], dir.path(), T);
    o.assert_failure("a --set the file would be refused for");
    assert!(o.stderr.contains("with --set") && o.stderr.contains("controller.k_c"), "{}", o.stderr);
}

/// `sweep --param KEY=V1,V2`: one row per value and run, the value in a
/// first column named by the key, and the figure; a bad key or value is
/// refused, naming the key and what it expected, before anything is written.
#[test]
fn sweep_param_runs_each_value_and_refuses_bad_ones() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let out = dir.path().join("sweep");
    let o = run(
        args!["sweep", &scen, "--param", "controller.k_c=80,20", "--runs", "2", "--horizon", "0.3", "-o", &out],
        dir.path(),
        T,
    );
    o.assert_success("sweep --param");
    assert!(o.stdout.contains("controller.k_c = 20: ") && o.stdout.contains("controller.k_c = 80: "), "{}", o.stdout);
    let csv = support::read_csv(&out.join("sweep.csv"));
    assert_eq!(&csv.header[..2], ["controller.k_c", "run"]);
    let keys: Vec<(&str, &str)> = csv.rows.iter().map(|r| (r[0].as_str(), r[1].as_str())).collect();
    assert_eq!(keys, [("20", "0"), ("20", "1"), ("80", "0"), ("80", "1")]);
    assert!(std::fs::read(out.join("sweep.png")).unwrap().starts_with(b"\x89PNG"));
    let bad = dir.path().join("bad");
    for (param, want) in [
        ("controller.k_cc=1,2", &["--param controller.k_cc=1", "unknown field `k_cc`"][..]),
        ("controller.k_c=1,fast", &["controller.k_c", "\"fast\" is not a number"]),
        ("name=1,2", &["--param name=1", "expected a string"]),
        ("controller.k_c=-1,2", &["--param controller.k_c=-1", "must be positive"]),
        ("agents.1.delay=0,0.1", &["agents.1.delay", "--keep-delays"]),
    ] {
        let o = run(args!["sweep", &scen, "--param", param, "--runs", "1", "--out", &bad], dir.path(), T);
        o.assert_failure(param);
        assert!(want.iter().all(|w| o.stderr.contains(w)), "{param}: {}", o.stderr);
        assert!(!bad.exists(), "{param}: wrote {}", bad.display());
    }
    let o = run(args!["sweep", &scen, "--param", "controller.k_c=1,2", "--latency", "0", "--runs", "1"], dir.path(), T);
    o.assert_failure("--param with the network grid");
    assert!(o.stderr.contains("not the network grid"), "{}", o.stderr);
}

/// `launch` refuses more processes than one host can run, naming the way out.
#[test]
fn launch_refuses_too_many_processes() {
    let dir = support::tempdir();
    let scen = dir.path().join("polygon-200.toml");
    std::fs::write(&scen, formation_runtime::bench::polygon_scenario(200, 0.01)).unwrap();
    let o = run(args!["launch", &scen, "--out", dir.path().join("l")], dir.path(), T);
    o.assert_failure("launch of 202 processes");
    assert!(o.stderr.contains("202 processes") && o.stderr.contains("--agents-per-process 2"), "{}", o.stderr);
}

/// A Zenoh configuration file that cannot be used stops every process
/// command at once, naming the file and what is wrong; a per-process
/// directory missing one process's file stops `launch` before it starts any.
#[test]
fn a_bad_zenoh_config_is_refused_naming_the_file() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let bad = dir.path().join("bad.json5");
    std::fs::write(&bad, "{ transport: { link: { tx: { no_such_field: 1 } } } }").unwrap();
    let missing = dir.path().join("missing.json5");
    let out = dir.path().join("out");
    let cases = [
        (args!["tap", "--zenoh-config", &bad, "--count", "1"], &bad, "not a zenoh 1.10 configuration"),
        (args!["topics", "--zenoh-config", &missing], &missing, "No such file"),
        (args!["agent", "--id", "1", "--run", "r", "--zenoh-config", &bad], &bad, "not a zenoh"),
        (args!["launch", &scen, "--out", &out, "--zenoh-config", &bad], &bad, "not a zenoh"),
    ];
    for (argv, file, why) in cases {
        let o = run(argv, dir.path(), T);
        o.assert_failure("a bad --zenoh-config");
        let shown = file.display().to_string();
        assert!(o.stderr.contains(&shown) && o.stderr.contains(why), "{shown}: {}", o.stderr);
        assert!(!o.stderr.contains("panicked"), "{}", o.stderr);
    }
    // One file for every child cannot name where they listen.
    let listening = dir.path().join("listening.json5");
    std::fs::write(&listening, r#"{ listen: { endpoints: ["tcp/127.0.0.1:7"] } }"#).unwrap();
    let o = run(args!["launch", &scen, "--out", &out, "--zenoh-config", &listening], dir.path(), T);
    o.assert_failure("launch with one listening configuration for every child");
    assert!(o.stderr.contains("listening.json5") && o.stderr.contains("cannot all"), "{}", o.stderr);
    // `formation certs` writes a set; launch needs every process's file.
    let certs = dir.path().join("certs");
    run(args!["certs", "--out", &certs, "--agents", "4"], dir.path(), T).assert_success("formation certs");
    std::fs::remove_file(certs.join("agent-3.json5")).unwrap();
    let o = run(args!["launch", &scen, "--out", &out, "--zenoh-config-dir", &certs], dir.path(), T);
    o.assert_failure("launch with a per-process file missing");
    assert!(o.stderr.contains("agent-3.json5"), "{}", o.stderr);
    assert!(!o.stdout.contains("launch: run"), "no run may be announced:\n{}", o.stdout);
    assert!(!out.join("timeseries.csv").exists());
}

/// `formation delay-proxy` rejects bad input naming the flag (never a
/// panic); a good one announces its address, forwards a connection to an
/// echo server both ways with its delay, and on SIGTERM prints its counters
/// and exits 0.
#[test]
fn delay_proxy_checks_its_flags_forwards_and_stops_on_sigterm() {
    use std::io::{Read, Write};
    let dir = support::tempdir();
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let taken = taken.local_addr().unwrap().to_string();
    let base = |listen: &str, connect: &str, delay: &str| {
        args!["delay-proxy", "--listen", listen, "--connect", connect, "--delay", delay]
    };
    let cases = [
        (base("127.0.0.1:0", "127.0.0.1:9", "-0.001"), "--delay"),
        (base("127.0.0.1:0", "127.0.0.1:9", "inf"), "--delay"),
        (base("127.0.0.1:0", "127.0.0.1:9", "soon"), "--delay"),
        (base("localhost", "127.0.0.1:9", "0.001"), "--listen"),
        (base("127.0.0.1:0", "127.0.0.1:70000", "0.001"), "--connect"),
        (base(&taken, "127.0.0.1:9", "0.001"), "--listen"),
    ];
    for (argv, flag) in cases {
        let o = run(argv, dir.path(), T);
        o.assert_failure(flag);
        assert!(o.stderr.contains(flag) && !o.stderr.contains("panicked"), "{flag}: {}", o.stderr);
    }
    let mut jitter = base("127.0.0.1:0", "127.0.0.1:9", "0.001");
    jitter.extend(args!["--jitter", "-1"]);
    let o = run(jitter, dir.path(), T);
    o.assert_failure("--jitter -1");
    assert!(o.stderr.contains("--jitter"), "{}", o.stderr);

    // An echo server behind a 5 ms proxy.
    let echo = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let upstream = echo.local_addr().unwrap().to_string();
    std::thread::spawn(move || {
        if let Ok((mut s, _)) = echo.accept() {
            let mut buf = [0u8; 4096];
            while let Ok(n) = s.read(&mut buf) {
                if n == 0 || s.write_all(&buf[..n]).is_err() {
                    break;
                }
            }
        }
    });
    let proxy = support::Proc::spawn(base("127.0.0.1:0", &upstream, "0.005"), dir.path());
    let line = proxy
        .wait_stdout(Duration::from_secs(30), |l| l.starts_with("delay-proxy: listening on "))
        .unwrap_or_else(|| panic!("no listening line:\n{}", proxy.stderr()));
    let addr = line.trim_start_matches("delay-proxy: listening on ").split(',').next().unwrap().to_string();
    let mut s = std::net::TcpStream::connect(&addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let t = std::time::Instant::now();
    s.write_all(b"hello through the proxy").unwrap();
    let mut got = [0u8; 23];
    s.read_exact(&mut got).unwrap();
    assert!(t.elapsed() >= Duration::from_millis(10), "a round trip through 5 ms each way took {:?}", t.elapsed());
    assert_eq!(&got, b"hello through the proxy");
    drop(s);
    assert!(support::signal(proxy.pid() as i32, "TERM"));
    let o = proxy.finish(T);
    o.assert_success("delay-proxy after SIGTERM");
    assert!(o.stdout.contains("1 connections") && o.stdout.contains("up 23 bytes"), "{}", o.stdout);
    assert!(o.stdout.contains("down 23 bytes"), "{}", o.stdout);
}

/// `delay-proxy --udp`: a datagram goes to a UDP echo server and back, no
/// sooner than the delay each way, and the counters on exit say so.
#[test]
fn delay_proxy_udp_forwards_datagrams_and_counts_them() {
    let dir = support::tempdir();
    let echo = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let upstream = echo.local_addr().unwrap().to_string();
    std::thread::spawn(move || {
        let mut buf = [0u8; 2048];
        while let Ok((n, from)) = echo.recv_from(&mut buf) {
            let _ = echo.send_to(&buf[..n], from);
        }
    });
    let argv = args!["delay-proxy", "--udp", "--listen", "127.0.0.1:0", "--connect", &upstream, "--delay", "0.005"];
    let proxy = support::Proc::spawn(argv, dir.path());
    let line = proxy
        .wait_stdout(Duration::from_secs(30), |l| l.starts_with("delay-proxy: listening on "))
        .unwrap_or_else(|| panic!("no listening line:\n{}", proxy.stderr()));
    assert!(line.contains("forwarding UDP datagrams to"), "{line}");
    let addr = line.trim_start_matches("delay-proxy: listening on ").split(',').next().unwrap().to_string();
    let s = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    s.connect(&addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let t = std::time::Instant::now();
    s.send(b"hello through the proxy").unwrap();
    let mut got = [0u8; 64];
    let n = s.recv(&mut got).unwrap();
    assert!(t.elapsed() >= Duration::from_millis(10), "a round trip through 5 ms each way took {:?}", t.elapsed());
    assert_eq!(&got[..n], b"hello through the proxy");
    assert!(support::signal(proxy.pid() as i32, "TERM"));
    let o = proxy.finish(T);
    o.assert_success("delay-proxy --udp after SIGTERM");
    for want in ["1 connections", "up 23 bytes in 1 datagrams", "down 23 bytes in 1 datagrams", "0 datagrams dropped"] {
        assert!(o.stdout.contains(want), "{want}: {}", o.stdout);
    }
}

/// A flag a command cannot use is refused, never accepted and ignored: an
/// `agent --zenoh-config-dir deploy/secure` that ran without TLS would be a
/// trap for exactly the user who asked for security. Flags of another
/// command are unknown to the parser; flags of another mode of the same
/// command are refused with the reason. All before any network or file.
#[test]
fn flags_a_command_cannot_use_are_refused_not_ignored() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let out = dir.path().join("out");
    let unknown = |argv: Vec<std::ffi::OsString>, flag: &str| {
        let o = run(argv, dir.path(), T);
        o.assert_failure(flag);
        assert!(o.stderr.contains(&format!("unexpected argument '{flag}'")), "{flag}: {}", o.stderr);
    };
    unknown(args!["agent", "--id", "1", "--run", "r", "--zenoh-config-dir", "deploy/secure"], "--zenoh-config-dir");
    unknown(args!["agent", "--id", "1", "--run", "r", "--agents-per-process", "2"], "--agents-per-process");
    unknown(args!["agent", "--id", "1", "--run", "r", "--restart"], "--restart");
    unknown(args!["agent", "--id", "1", "--run", "r", "--on-loss", "wait"], "--on-loss");
    unknown(args!["leader", "--run", "r", "--checkpoint-dir", "ck"], "--checkpoint-dir");
    unknown(args!["leader", "--run", "r", "--zenoh-config-dir", "deploy/secure"], "--zenoh-config-dir");
    unknown(args!["plant", &scen, "--agents-per-process", "2"], "--agents-per-process");
    unknown(args!["plant", &scen, "--restart"], "--restart");
    unknown(args!["plant", &scen, "--resume"], "--resume");
    unknown(args!["launch", &scen, "--resume"], "--resume");
    unknown(args!["launch", &scen, "--checkpoint-dir", "ck"], "--checkpoint-dir");
    unknown(args!["replay", "x.mcap", "--step-timeout", "3"], "--step-timeout");
    unknown(args!["bench-pong", "--startup-timeout", "3"], "--startup-timeout");
    let refused = |argv: Vec<std::ffi::OsString>, what: &str, says: &str| {
        let o = run(argv, dir.path(), T);
        o.assert_failure(what);
        assert!(o.stderr.contains(says), "{what}: {}", o.stderr);
    };
    refused(args!["launch", &scen, "--out", &out, "--rejoin-timeout", "3"], "launch --rejoin-timeout", "--restart");
    refused(
        args!["launch", &scen, "--out", &out, "--on-loss", "wait"],
        "launch --on-loss wait",
        "a launch waits for a lost process with --restart",
    );
    refused(
        args!["launch", &scen, "--out", &out, "--on-loss", "continue", "--restart"],
        "launch --on-loss continue --restart",
        "--restart with --on-loss continue",
    );
    refused(
        args!["plant", &scen, "--out", &out, "--rejoin-timeout", "3"],
        "plant --rejoin-timeout with --on-loss fail",
        "--rejoin-timeout applies with --on-loss wait",
    );
    for (flag, value) in [("--iterations", "5"), ("--agents-per-process", "2"), ("--zenoh-config", "x.json5")] {
        refused(
            args!["bench", "--clock", "realtime", flag, value],
            flag,
            &format!("{flag} applies to the lockstep bench"),
        );
    }
    refused(
        args!["bench", "--clock", "realtime", "--mode", "client", "--connect", "tcp/127.0.0.1:9"],
        "bench --clock realtime --mode client",
        "--mode applies to the lockstep bench",
    );
    refused(
        args!["bench", "--periods", "0.001"],
        "lockstep bench --periods",
        "--periods applies to `bench --clock realtime`",
    );
    for (flag, value) in
        [("--spin", "100"), ("--rt-priority", "10"), ("--cpu", "0"), ("--repeat", "3"), ("--scenario", "s.toml")]
    {
        refused(args!["bench", flag, value], flag, &format!("{flag} applies to `bench --clock realtime`"));
    }
    refused(
        args!["bench", "--connect", "tcp/127.0.0.1:9"],
        "bench --connect in peer mode",
        "--connect applies with --mode client",
    );
    // The two sweeps: each refuses the other's flags.
    for (flag, value) in [("--pos-range", "0.1"), ("--success-ade", "0.2"), ("--keep-delays", "")] {
        let mut argv = args!["sweep", &scen, "--runs", "1", "--out", &out, "--latency", "0", flag];
        if !value.is_empty() {
            argv.push(value.into());
        }
        refused(argv, flag, &format!("{flag} belongs to the robustness sweep"));
    }
    for (flag, value) in [("--jitter", "0.001"), ("--hold-ade", "0.2")] {
        refused(
            args!["sweep", &scen, "--runs", "1", "--out", &out, flag, value],
            flag,
            &format!("{flag} belongs to the network grid"),
        );
    }
    assert!(!out.exists(), "nothing ran");
}
