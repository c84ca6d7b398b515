//! `formation record` and `formation replay`: a live `launch` recorded by a
//! standalone observer holds every step of every key, decodable; replaying
//! it under a new run id and recording again gives the same messages; bad
//! files are refused by name.

use crate::distributed::spawn_launch_with;
use crate::support::{self, Proc};
use formation_core::messages::{AgentControl, AgentState, LeaderBroadcast, Phase, PlantStatus, StepStates};
use formation_runtime::codec::{self, WireMessage};
use formation_runtime::keys::{self, Process, RunId, Topic};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

const T: Duration = Duration::from_secs(30);
/// Steps of the recorded run: 0.5 s at 1 ms.
const STEPS: u64 = 501;
const AGENTS: u32 = 4;

/// What a `formation record` file holds, read with the `mcap` crate alone.
#[derive(Debug, Default)]
struct Recording {
    /// Raw channels in file order: (key, encoding, attachment, payload).
    raw: Vec<(String, String, Option<String>, Vec<u8>)>,
    /// JSON channels in file order: (topic, log time, schema name, data).
    json: Vec<(String, u64, String, Vec<u8>)>,
    /// Liveliness events: (token key, present).
    alive: Vec<(String, bool)>,
}

fn read(path: &Path) -> Recording {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut r = Recording::default();
    for m in mcap::MessageStream::new(&bytes).expect("an MCAP file") {
        let m = m.expect("a whole message");
        let ch = &m.channel;
        if let Some(key) = ch.topic.strip_prefix("raw/") {
            assert_eq!(ch.metadata.get("key").map(String::as_str), Some(key), "{ch:?}");
            let encoding = ch.metadata.get("zenoh_encoding").expect("the encoding in the metadata").clone();
            assert_eq!(ch.message_encoding, encoding, "a raw channel's message encoding is the Zenoh encoding");
            r.raw.push((key.to_owned(), encoding, ch.metadata.get("attachment_hex").cloned(), m.data.to_vec()));
        } else {
            assert_eq!(ch.message_encoding, "json", "{}", ch.topic);
            let schema = ch.schema.as_ref().expect("every JSON channel has a schema");
            assert_eq!(schema.encoding, "jsonschema");
            serde_json::from_slice::<serde_json::Value>(&schema.data).expect("a JSON Schema");
            let value: serde_json::Value = serde_json::from_slice(&m.data).expect("JSON");
            if schema.name == "formation.Alive" {
                r.alive.push((ch.topic.clone(), value["alive"].as_bool().expect("alive: bool")));
            }
            r.json.push((ch.topic.clone(), m.log_time, schema.name.clone(), m.data.to_vec()));
        }
    }
    r
}

/// Waits until something listens on the loopback endpoint `tcp/127.0.0.1:P`.
fn wait_listening(endpoint: &str, recorder: &Proc) {
    let addr = endpoint.trim_start_matches("tcp/");
    let deadline = Instant::now() + Duration::from_secs(30);
    while std::net::TcpStream::connect(addr).is_err() {
        assert!(Instant::now() < deadline, "the recorder never listened on {endpoint}:\n{}", recorder.stderr());
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `formation record` of a 0.5 s `formation launch` of the paper scenario,
/// the run connected to the recorder (so it hears step 0 for sure). Returns
/// the file and the run id.
pub(crate) fn record_a_launch(dir: &Path) -> (PathBuf, String) {
    let scen = support::scenario("paper-example2");
    let (endpoint, listen) = (support::free_endpoint(), support::free_endpoint());
    let run = support::unique_run("record");
    let file = dir.join("rec").join("run.mcap");
    let recorder = Proc::spawn(
        args!["record", "--run", &run, "--out", &file, "--listen", &listen, "--connect-timeout", "60"],
        dir,
    );
    wait_listening(&listen, &recorder);
    let launch = spawn_launch_with(
        &scen,
        &dir.join("launch"),
        "0.5",
        &endpoint,
        &run,
        dir,
        &["--connect", &listen, "--no-plot"],
    );
    launch.finish(T).assert_success("formation launch");
    let o = recorder.finish(T);
    o.assert_success("formation record");
    assert!(o.stdout.contains(&format!("record: run {run:?}")), "{}", o.stdout);
    assert!(o.stderr.contains("record: stopped"), "{}", support::tail(&o.stderr, 4000));
    (file, run)
}

/// Every message of `path` is in a chunk, and every chunk is zstd-compressed
/// (read from the chunk records themselves); returns the number of chunks.
pub(crate) fn assert_zstd_chunks(path: &Path) -> usize {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut chunks = 0;
    // The linear reader yields the chunks whole, as the file holds them.
    for record in mcap::read::LinearReader::new(&bytes).expect("a whole MCAP file") {
        match record.expect("a whole record") {
            mcap::records::Record::Chunk { header, .. } => {
                assert_eq!(header.compression, "zstd", "{}: chunk {chunks}", path.display());
                chunks += 1;
            }
            mcap::records::Record::Message { .. } => panic!("{}: a message outside any chunk", path.display()),
            _ => {}
        }
    }
    assert!(chunks > 0, "{}: no chunk", path.display());
    chunks
}

/// (encoding, attachment hex, payload) of each message of a key, in order, by key.
type PerKey = BTreeMap<String, Vec<(String, Option<String>, Vec<u8>)>>;

/// Every key's payloads in order, keys moved to run `to`.
fn per_key(r: &Recording, to: &RunId) -> PerKey {
    let mut m: BTreeMap<String, Vec<_>> = BTreeMap::new();
    for (key, enc, att, payload) in &r.raw {
        let k = keys::with_run(key, to).unwrap_or_else(|| panic!("not a formation key: {key}"));
        m.entry(k).or_default().push((enc.clone(), att.clone(), payload.clone()));
    }
    m
}

/// (a) Every step of every state, control and broadcast key is in the
/// recording, once, in order, its raw bytes decode with their encoding and
/// its JSON view is the decoded message; the plant's status ends `Done`; every
/// process's token came and went; and the channels `sim --record` also
/// writes hold the same JSON.
#[test]
fn record_of_a_launch_holds_every_step_of_every_key() {
    let dir = support::tempdir();
    let (file, run) = record_a_launch(dir.path());
    let run = RunId::new(run).unwrap();
    let r = read(&file);
    let raw = per_key(&r, &run);
    fn steps<M: WireMessage>(raw: &PerKey, key: &str, step: impl Fn(&M) -> u64) -> Vec<M> {
        let msgs = raw.get(key).unwrap_or_else(|| panic!("no raw channel for {key}: {:?}", raw.keys()));
        let decoded: Vec<M> = msgs
            .iter()
            .map(|(enc, att, bytes)| {
                assert!(att.is_some(), "{key}: the sender's attachment is kept");
                codec::decode_checked::<M>(enc, bytes).unwrap_or_else(|e| panic!("{key}: {e}"))
            })
            .collect();
        let got: Vec<u64> = decoded.iter().map(&step).collect();
        assert_eq!(got, (0..STEPS).collect::<Vec<_>>(), "{key}: every step once, in order");
        decoded
    }
    for i in 1..=AGENTS {
        let states = steps::<AgentState>(&raw, &keys::agent_state(&run, i), |m| m.step);
        assert!(states.iter().all(|s| s.agent == i && s.p.len() == 2));
        steps::<AgentControl>(&raw, &keys::agent_control(&run, i), |m| m.step);
    }
    steps::<LeaderBroadcast>(&raw, &keys::leader_broadcast(&run), |m| m.step);
    let batches = steps::<StepStates>(&raw, &keys::step_states(&run), |m| m.step);
    assert!(batches.iter().all(|b| b.states.len() == AGENTS as usize), "every batch holds every agent's state");
    let status = raw.get(&keys::plant_status(&run)).expect("plant status recorded");
    let last = status.last().unwrap();
    let last: PlantStatus = codec::decode_checked(&last.0, &last.2).unwrap();
    assert_eq!((last.phase, last.step), (Phase::Done, STEPS - 1));
    // Nothing but the run's keys.
    assert_eq!(raw.len(), 2 * AGENTS as usize + 3, "{:?}", raw.keys());

    // The JSON view of each raw message is written right before it, and is the decoded message.
    let json_data: Vec<_> = r.json.iter().filter(|j| j.2 != "formation.Alive").collect();
    assert_eq!(json_data.len(), r.raw.len(), "one JSON view per raw message");
    for (j, (key, enc, _, bytes)) in json_data.iter().zip(&r.raw) {
        assert_eq!(&j.0, key);
        let topic = keys::parse(key).unwrap().1;
        let expected = match topic {
            Topic::State(_) => serde_json::to_vec(&codec::decode_checked::<AgentState>(enc, bytes).unwrap()),
            Topic::Control(_) => serde_json::to_vec(&codec::decode_checked::<AgentControl>(enc, bytes).unwrap()),
            Topic::Broadcast => serde_json::to_vec(&codec::decode_checked::<LeaderBroadcast>(enc, bytes).unwrap()),
            Topic::Status => serde_json::to_vec(&codec::decode_checked::<PlantStatus>(enc, bytes).unwrap()),
            Topic::States => serde_json::to_vec(&codec::decode_checked::<StepStates>(enc, bytes).unwrap()),
            other => panic!("unexpected topic {other:?}"),
        }
        .unwrap();
        assert_eq!(j.3, expected, "{key}");
    }

    // Every process's token appeared and went away.
    let mut processes = vec![Process::Plant, Process::Leader];
    processes.extend((1..=AGENTS).map(Process::Agent));
    for p in processes {
        let key = keys::alive(&run, p);
        let events: Vec<bool> = r.alive.iter().filter(|a| a.0 == key).map(|a| a.1).collect();
        assert_eq!(events, [true, false], "{key}");
    }

    // `sim --record` of the same scenario: the shared channels hold the same JSON;
    // states and broadcasts carry the same log time (their own t).
    let sim_file = dir.path().join("sim.mcap");
    support::run(
        args![
            "sim",
            support::scenario("paper-example2"),
            "--out",
            dir.path().join("sim"),
            "--horizon",
            "0.5",
            "--no-plot",
            "--record",
            &sim_file
        ],
        dir.path(),
        T,
    )
    .assert_success("sim --record");
    let sim = read(&sim_file);
    assert!(sim.raw.is_empty(), "sim --record writes JSON views only");
    let channels = |rec: &Recording| {
        let mut m: BTreeMap<String, Vec<(u64, String, Vec<u8>)>> = BTreeMap::new();
        for (topic, t, schema, data) in &rec.json {
            if let Some(k) = keys::with_run(topic, &run) {
                m.entry(k).or_default().push((*t, schema.clone(), data.clone()));
            }
        }
        m
    };
    let (ours, sims) = (channels(&r), channels(&sim));
    let shared: BTreeSet<&String> = ours.keys().filter(|k| sims.contains_key(*k)).collect();
    assert_eq!(shared.len(), 2 * AGENTS as usize + 1, "states, controls and the broadcast: {shared:?}");
    for key in shared {
        let (a, b) = (&ours[key], &sims[key]);
        let data = |v: &[(u64, String, Vec<u8>)]| v.iter().map(|m| (m.1.clone(), m.2.clone())).collect::<Vec<_>>();
        assert_eq!(data(a), data(b), "{key}: the same schema and JSON, step by step");
        if !key.ends_with("/control") {
            let times = |v: &[(u64, String, Vec<u8>)]| v.iter().map(|m| m.0).collect::<Vec<_>>();
            assert_eq!(times(a), times(b), "{key}: the same log times");
        }
    }
}

/// (b) record → replay (as fast as possible, under a new run id) → record
/// again: the same keys (modulo the run id), the same bytes, encodings and
/// attachments in the same order per key, and the same processes' tokens.
#[test]
fn replay_of_a_recording_records_the_same_messages() {
    let dir = support::tempdir();
    let (first, _) = record_a_launch(dir.path());
    let new_run = support::unique_run("replayed");
    let endpoint = support::free_endpoint();
    let second = dir.path().join("second.mcap");
    let recorder = Proc::spawn(
        args!["record", "--run", &new_run, "--out", &second, "--endpoint", &endpoint, "--connect-timeout", "60"],
        dir.path(),
    );
    let replay = support::run(
        args!["replay", &first, "--speed", "0", "--run", &new_run, "--endpoint", &endpoint, "--wait-subscriber", "60"],
        dir.path(),
        T,
    );
    replay.assert_success("formation replay");
    assert!(replay.stderr.contains("a subscriber is there"), "{}", replay.stderr);
    recorder.finish(T).assert_success("formation record of the replay");
    let new_run = RunId::new(new_run).unwrap();
    let (a, b) = (read(&first), read(&second));
    assert!(a.raw.len() > (STEPS as usize) * 9, "{} raw messages", a.raw.len());
    let (ka, kb) = (per_key(&a, &new_run), per_key(&b, &new_run));
    assert_eq!(ka.keys().collect::<Vec<_>>(), kb.keys().collect::<Vec<_>>(), "the same keys");
    for (key, msgs) in &ka {
        assert!(
            kb[key] == *msgs,
            "{key}: {} messages recorded, {} after the replay, or different bytes",
            msgs.len(),
            kb[key].len()
        );
    }
    assert!(b.raw.iter().all(|m| keys::parse(&m.0).is_some_and(|(r, _)| r == new_run)), "every key in the new run");
    let appeared = |r: &Recording| {
        r.alive.iter().filter(|e| e.1).map(|e| keys::with_run(&e.0, &new_run).unwrap()).collect::<BTreeSet<_>>()
    };
    assert_eq!(appeared(&a), appeared(&b), "the same processes' tokens");
    assert_eq!(appeared(&b).len(), AGENTS as usize + 2);
}

/// (c) `replay` of a missing file, of a file that is not MCAP, and of a
/// `sim --record` file (JSON views only) exits non-zero naming the file;
/// `record` without --run or without anyone to record says so.
#[test]
fn bad_recordings_and_unreachable_runs_are_refused_by_name() {
    let dir = support::tempdir();
    let short = Duration::from_secs(30);
    let missing = dir.path().join("missing.mcap");
    let garbage = dir.path().join("garbage.mcap");
    std::fs::write(&garbage, b"formation recording? no").unwrap();
    // The MCAP magic, then junk: a corrupt file.
    let corrupt = dir.path().join("corrupt.mcap");
    std::fs::write(&corrupt, b"\x89MCAP0\r\n but not really").unwrap();
    let sim_file = dir.path().join("sim.mcap");
    support::run(
        args![
            "sim",
            support::scenario("paper-example2"),
            "--out",
            dir.path().join("sim"),
            "--horizon",
            "0.01",
            "--no-plot",
            "--record",
            &sim_file
        ],
        dir.path(),
        T,
    )
    .assert_success("sim --record");
    for (file, what) in [
        (&missing, "No such file"),
        (&garbage, "not a readable MCAP file"),
        (&corrupt, "MCAP"),
        (&sim_file, "no wire channels"),
    ] {
        let o = support::run(args!["replay", file, "--endpoint", support::free_endpoint()], dir.path(), short);
        o.assert_failure(&format!("replay {}", file.display()));
        let err = o.stderr.lines().find(|l| l.starts_with("error:")).unwrap_or_else(|| panic!("{}", o.stderr));
        assert!(err.contains(&file.display().to_string()) && err.contains(what), "{err}");
        assert!(!o.stderr.contains("panicked"), "{}", o.stderr);
    }
    let nobody = support::free_endpoint();
    let out = dir.path().join("never.mcap");
    let o = support::run(
        args!["record", "--run", "x", "--out", &out, "--endpoint", &nobody, "--connect-timeout", "1"],
        dir.path(),
        short,
    );
    o.assert_failure("record without a run to record");
    assert!(o.stderr.contains("could not reach any of") && o.stderr.contains(&nobody), "{}", o.stderr);
    assert!(!out.exists(), "no file is left behind when nothing was reachable");
    let o = support::run(args!["record", "--out", &out, "--endpoint", &nobody], dir.path(), short);
    o.assert_failure("record without --run");
    assert!(o.stderr.contains("--run"), "{}", o.stderr);
}

/// `formation plot FILE.mcap` rebuilds the run directory of a `sim --record`
/// recording: its timeseries.csv is the run's, byte for byte, and the
/// figures are drawn there; `--compare` takes a recording too. A `formation
/// record` file carries no scenario and is refused by name.
#[test]
fn plot_rebuilds_the_time_series_of_a_sim_recording() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let (out, file) = (dir.path().join("sim"), dir.path().join("rec").join("run.mcap"));
    support::run(args!["sim", &scen, "--out", &out, "--horizon", "0.5", "--no-plot", "--record", &file], dir.path(), T)
        .assert_success("sim --record");
    // zstd chunks, read back below to the run's own bytes.
    assert_zstd_chunks(&file);
    let o = support::run(args!["plot", &file, "--compare", &file], dir.path(), T);
    o.assert_success("plot FILE.mcap");
    let rebuilt = dir.path().join("rec").join("run-rebuilt");
    support::assert_same_bytes(&rebuilt.join("timeseries.csv"), &out.join("timeseries.csv"));
    for fig in ["fig2.png", "fig3.png", "fig4.png"] {
        assert!(rebuilt.join(fig).is_file(), "{fig} drawn: {}", o.stdout);
    }
    let summary = support::read_json(&rebuilt.join("summary.json"));
    let sim = support::read_json(&out.join("summary.json"));
    assert_eq!(summary["metrics"], sim["metrics"], "the same metrics as the run's");
    // --out elsewhere, and the sim's own directory untouched.
    let elsewhere = dir.path().join("elsewhere");
    support::run(args!["plot", &file, "--out", &elsewhere], dir.path(), T).assert_success("plot --out");
    support::assert_same_bytes(&elsewhere.join("timeseries.csv"), &out.join("timeseries.csv"));
    assert_eq!(support::read_json(&out.join("summary.json")), sim);

    let (wire, _) = record_a_launch(dir.path());
    assert_zstd_chunks(&wire);
    let o = support::run(args!["plot", &wire], dir.path(), T);
    o.assert_failure("plot of a formation record file");
    assert!(o.stderr.contains(&wire.display().to_string()) && o.stderr.contains("no scenario"), "{}", o.stderr);
}

/// SIGTERM mid-run: the recorder stops at once, exits 0 and leaves a whole
/// MCAP file (summary and index written) holding every state from step 0 up
/// to where it stopped, none missing; the run goes on without it.
#[test]
fn sigterm_finishes_the_file_with_every_step_heard() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let (endpoint, listen) = (support::free_endpoint(), support::free_endpoint());
    let run = support::unique_run("sigterm");
    let file = dir.path().join("cut.mcap");
    let recorder = Proc::spawn(
        args!["record", "--run", &run, "--out", &file, "--listen", &listen, "--connect-timeout", "60"],
        dir.path(),
    );
    wait_listening(&listen, &recorder);
    let launch = spawn_launch_with(
        &scen,
        &dir.path().join("launch"),
        "30",
        &endpoint,
        &run,
        dir.path(),
        &["--connect", &listen, "--no-plot"],
    );
    recorder
        .wait_stderr(T, |l| l.contains("messages so far") && !l.contains("record: 0 messages"))
        .unwrap_or_else(|| panic!("the recorder heard nothing:\n{}", recorder.stderr()));
    assert!(support::signal(recorder.pid() as i32, "TERM"));
    let o = recorder.finish(T);
    o.assert_success("record stopped by SIGTERM");
    assert!(o.stderr.contains("interrupted"), "{}", support::tail(&o.stderr, 4000));
    let mut launch = launch;
    assert!(launch.try_wait().is_none(), "the run goes on without its recorder:\n{}", launch.stderr());
    drop(launch); // kills the run: the rest of its 30 s is of no interest
    let bytes = std::fs::read(&file).unwrap();
    // A finished file: the reader that needs the summary section and end magic opens it.
    let summary = mcap::Summary::read(&bytes).expect("a readable summary").expect("a summary section");
    assert!(!summary.channels.is_empty());
    let r = read(&file);
    let run = RunId::new(run).unwrap();
    let per = per_key(&r, &run);
    let states = per.get(&keys::agent_state(&run, 1)).expect("agent 1's states");
    let steps: Vec<u64> =
        states.iter().map(|(enc, _, b)| codec::decode_checked::<AgentState>(enc, b).unwrap().step).collect();
    assert_eq!(steps, (0..steps.len() as u64).collect::<Vec<_>>(), "every step from 0 to where it stopped");
}
