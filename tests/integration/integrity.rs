//! An open network: forged messages are never used and never pass unnoticed
//! (the run exits non-zero with `integrity: compromised`), and a flood of
//! garbage costs no genuine message.

use crate::distributed::{sim, spawn_launch, spawn_launch_with, targets, XorShift};
use crate::support::{self, assert_same_bytes};
use formation_core::messages::{AgentControl, AgentState, LeaderBroadcast};
use formation_runtime::codec;
use formation_runtime::keys::{self, Process, RunId};
use formation_runtime::session::ZenohOptions;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

/// Opens an intruder's session on the run's endpoint once the plant is up.
fn intruder(endpoint: &str, run: &RunId, launch: &support::Proc) -> zenoh::Session {
    let session = ZenohOptions::peer(vec![], vec![endpoint.to_string()]).open().expect("intruder session");
    await_plant(session, run, launch)
}

/// How long a flooder's blocked put waits for room on its link before Zenoh
/// gives the link up, µs (Zenoh's `wait_before_close`, 5 s by default): far
/// longer than a loaded plant takes to drain it.
const FLOODER_WAIT_BEFORE_CLOSE_US: u64 = 120_000_000;

/// [`intruder`] whose blocked puts wait [`FLOODER_WAIT_BEFORE_CLOSE_US`]:
/// with Zenoh's 5 s, a flooder whose link to a busy plant stays full that
/// long has its transport closed, and its further puts return `Ok` and go
/// nowhere (dropped on the disabled link, then for want of a route).
fn patient_intruder(endpoint: &str, run: &RunId, launch: &support::Proc) -> zenoh::Session {
    let mut config = ZenohOptions::peer(vec![], vec![endpoint.to_string()]).to_config().expect("intruder config");
    config
        .insert_json5(
            "transport/link/tx/queue/congestion_control/block/wait_before_close",
            &FLOODER_WAIT_BEFORE_CLOSE_US.to_string(),
        )
        .expect("wait_before_close");
    await_plant(zenoh::open(config).wait().expect("intruder session"), run, launch)
}

/// Returns `session` once it sees the plant's token (within 30 s).
fn await_plant(session: zenoh::Session, run: &RunId, launch: &support::Proc) -> zenoh::Session {
    let plant = session
        .liveliness()
        .declare_subscriber(keys::alive(run, Process::Plant))
        .history(true)
        .wait()
        .expect("liveliness subscriber");
    match plant.recv_timeout(Duration::from_secs(30)) {
        Ok(Some(_)) => {}
        other => panic!("no plant token within 30 s ({other:?}):\n{}", launch.stderr()),
    }
    session
}

/// Well-formed messages for a step that never comes, on every data key: not
/// one is used (the run is byte-identical to sim), and the run ends non-zero
/// with its integrity "compromised", naming counts and keys.
#[test]
fn messages_for_other_steps_are_forgeries_and_fail_the_run() {
    let support::LaunchRun { dir, scenario: scen, launch_out: d1, sim_out: d2, endpoint, run } =
        support::LaunchRun::new("paper-example2", "forged-steps");
    let run_id = RunId::new(run.clone()).unwrap();
    let mut launch = spawn_launch(&scen, &d1, "2", &endpoint, &run, dir.path());
    let session = intruder(&endpoint, &run_id, &launch);
    let targets = targets(&run_id, 4);
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut rounds = 0;
    while launch.try_wait().is_none() {
        assert!(Instant::now() < deadline, "launch still running after 60 s:\n{}", launch.stderr());
        for t in &targets {
            session.put(&t.key, t.future.clone()).encoding(t.encoding.clone()).wait().expect("put");
        }
        rounds += 1;
        std::thread::sleep(Duration::from_millis(20));
    }
    session.close().wait().expect("closing the session");
    let o = launch.finish(Duration::from_secs(10));
    o.assert_failure("a run that saw forged messages");
    assert!(o.stderr.contains("run compromised"), "{}", support::tail(&o.stderr, 4000));
    sim(&scen, &d2, "2", dir.path());
    assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));
    let summary = support::read_json(&d1.join("summary.json"));
    let integrity = &summary["integrity"];
    assert_eq!(integrity["status"], "compromised", "{summary:#}");
    assert!(integrity["forged"].as_u64().unwrap() > 0, "{rounds} rounds: {summary:#}");
    let named: Vec<&str> = integrity["keys"].as_array().unwrap().iter().filter_map(|k| k.as_str()).collect();
    assert!(named.iter().any(|k| k.ends_with("/control")), "{summary:#}");
    assert!(named.iter().any(|k| k.ends_with("/state")), "the plant sees forged states too: {summary:#}");
}

/// An intruder that reacts to every state of agent 2 with a well-formed
/// control for the very step, u = 10^4, racing the genuine agent: it never
/// gets in (the plant takes agent 2's control only from the session that
/// joined as agent 2), the run is byte-identical to sim, and it ends non-zero
/// with every forged control counted as an impostor's.
#[test]
fn an_impostor_racing_an_agent_never_gets_in() {
    let support::LaunchRun { dir, scenario: scen, launch_out: d1, sim_out: d2, endpoint, run } =
        support::LaunchRun::new("paper-example2", "impostor");
    let run_id = RunId::new(run.clone()).unwrap();
    let launch = spawn_launch(&scen, &d1, "2", &endpoint, &run, dir.path());
    let session = intruder(&endpoint, &run_id, &launch);
    let publisher = session
        .declare_publisher(keys::agent_control(&run_id, 2))
        .congestion_control(CongestionControl::Block)
        .express(true)
        .encoding(codec::zenoh_encoding::<AgentControl>())
        .wait()
        .expect("forger's publisher");
    let forged = Arc::new(AtomicU64::new(0));
    let count = forged.clone();
    let _sub = session
        .declare_subscriber(keys::agent_state(&run_id, 2))
        .callback(move |sample| {
            let Ok(st) = codec::decode::<AgentState>(&sample.payload().to_bytes()) else { return };
            let c = support::forged_control(st.step);
            if publisher.put(codec::encode(&c)).wait().is_ok() {
                count.fetch_add(1, Ordering::Relaxed);
            }
        })
        .wait()
        .expect("forger's subscriber");
    let o = launch.finish(Duration::from_secs(90));
    drop(_sub);
    session.close().wait().expect("closing the session");
    o.assert_failure("a run with an impostor");
    let sent = forged.load(Ordering::Relaxed);
    assert!(sent > 1000, "the forger answered {sent} states");
    sim(&scen, &d2, "2", dir.path());
    assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));
    let summary = support::read_json(&d1.join("summary.json"));
    assert_eq!(summary["integrity"]["status"], "compromised", "{summary:#}");
    let impostor = summary["dropped_messages"]["impostor"].as_u64().unwrap();
    // Every forged control that reached the plant before it finished (the
    // forger's last ones may still be in flight then).
    assert!(impostor >= sent * 9 / 10 && impostor <= sent, "{impostor} of {sent}: {summary:#}");
    assert_eq!(summary["integrity"]["keys"][0], keys::agent_control(&run_id, 2), "{summary:#}");
}

/// An intruder that forges broadcasts of step 0 while the run is starting,
/// then answers agent 1's state (the leader's input) at once with a forged
/// broadcast for that very step, racing the leader to every agent: the
/// agents take broadcasts only from the session the plant names as the
/// leader's (in its `StepStates`; one heard earlier waits for that), so not
/// one forged broadcast is used (byte-identical to sim), and the run ends
/// non-zero, compromised.
#[test]
fn a_forged_broadcast_racing_the_leader_is_never_used() {
    let support::LaunchRun { dir, scenario: scen, launch_out: d1, sim_out: d2, endpoint, run } =
        support::LaunchRun::new("paper-example2", "forged-broadcast");
    let run_id = RunId::new(run.clone()).unwrap();
    // The intruder listens, and the run's processes connect to it (as to a
    // recorder), so its forgeries reach every agent from the moment it subscribes.
    let lair = support::free_endpoint();
    let session = ZenohOptions::peer(vec![lair.clone()], vec![]).open().expect("intruder session");
    let forged = Arc::new(AtomicU64::new(0));
    let count = forged.clone();
    // Before the run starts (while the plant waits for everyone), forged
    // broadcasts of step 0: an agent must not take one before the plant has
    // named the leader.
    let started = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let early_sent = Arc::new(AtomicU64::new(0));
    let early = {
        let (session, run_id, started, count) = (session.clone(), run_id.clone(), started.clone(), early_sent.clone());
        std::thread::spawn(move || {
            let b =
                LeaderBroadcast { step: 0, t: 0.0, e_r: vec![4.0, 4.0], e_r_dot: vec![0.0, 0.0], v_r: vec![1.0, 0.0] };
            let key = keys::leader_broadcast(&run_id);
            while !started.load(Ordering::Relaxed) {
                let put = session.put(&key, codec::encode(&b)).encoding(codec::zenoh_encoding::<LeaderBroadcast>());
                if put.wait().is_ok() {
                    count.fetch_add(1, Ordering::Relaxed);
                }
                std::thread::sleep(Duration::from_millis(2));
            }
        })
    };
    let launch = spawn_launch_with(&scen, &d1, "2", &endpoint, &run, dir.path(), &["--connect", &lair]);
    let publisher = formation_runtime::session::publisher(
        &session,
        keys::leader_broadcast(&run_id),
        codec::zenoh_encoding::<LeaderBroadcast>(),
    )
    .expect("forger's publisher");
    let first_state = started.clone();
    let _sub = session
        .declare_subscriber(keys::agent_state(&run_id, 1))
        .callback(move |sample| {
            let Ok(st) = codec::decode::<AgentState>(&sample.payload().to_bytes()) else { return };
            if st.step > 0 {
                first_state.store(true, Ordering::Relaxed);
            }
            let b = LeaderBroadcast {
                step: st.step,
                t: st.t,
                e_r: vec![3.0, -3.0],
                e_r_dot: vec![1.0, 1.0],
                v_r: vec![2.0, 2.0],
            };
            if publisher.put(codec::encode(&b)).wait().is_ok() {
                count.fetch_add(1, Ordering::Relaxed);
            }
        })
        .wait()
        .expect("forger's subscriber");
    let o = launch.finish(Duration::from_secs(90));
    started.store(true, Ordering::Relaxed);
    early.join().expect("the early forger");
    drop(_sub);
    session.close().wait().expect("closing the session");
    o.assert_failure("a run with a forged leader");
    let sent = forged.load(Ordering::Relaxed);
    assert!(sent > 1000, "the forger answered {sent} states");
    assert!(early_sent.load(Ordering::Relaxed) > 0, "no broadcast forged before the start");
    sim(&scen, &d2, "2", dir.path());
    assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));
    assert!(o.stderr.contains("run compromised"), "{}", support::tail(&o.stderr, 4000));
    let summary = support::read_json(&d1.join("summary.json"));
    assert_eq!(summary["integrity"]["status"], "compromised", "{summary:#}");
    assert!(summary["dropped_messages"]["impostor"].as_u64().unwrap() > 0, "{summary:#}");
}

/// A million garbage messages from three flooders on the plant's keys
/// during a launch: no genuine message is lost (the run completes,
/// byte-identical to sim, integrity clean), and garbage is counted only as
/// malformed or as dropped on the suspect lane, never more than was sent.
/// Every put is counted, exactly, unless one cannot have reached the plant:
/// a flooder lost the plant's token before the plant wrote its results (a
/// link went down: its puts meanwhile returned `Ok` and went nowhere), or
/// the flood ended too late for the plant to drain it (it had logged step
/// 8000 already). The flooders' blocked puts wait up to 120 s for room:
/// with Zenoh's default of 5 s, 5 of 17 runs had one flooder's link to the
/// busy plant taken down and that flooder's remaining puts lost (68-70 %
/// counted), the token's removal coming 0.3-2.5 s after the link stopped
/// taking puts, in 4 of the 5 after that flooder's last put: the counts
/// once put down to no cause, "every link up".
#[test]
fn a_million_garbage_messages_cost_no_genuine_one() {
    const PER_FLOODER: u64 = 333_334;
    let support::LaunchRun { dir, scenario: scen, launch_out: d1, sim_out: d2, endpoint, run } =
        support::LaunchRun::new("paper-example2", "flood");
    let run_id = RunId::new(run.clone()).unwrap();
    let launch = spawn_launch(&scen, &d1, "10", &endpoint, &run, dir.path());
    let mut flooders = Vec::new();
    let link_lost = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let summary_path = d1.join("summary.json");
    for f in 0..3u64 {
        let session = patient_intruder(&endpoint, &run_id, &launch);
        // The plant's token going away for this flooder before the plant
        // wrote summary.json (it drops its token only after): the link is
        // down, and puts may have gone nowhere. Watched until the launch
        // ends: the removal comes when Zenoh has torn the link down, which
        // can be seconds after it stopped taking puts, after the flood.
        let (lost, written) = (link_lost.clone(), summary_path.clone());
        let watch = session
            .liveliness()
            .declare_subscriber(keys::alive(&run_id, Process::Plant))
            .callback(move |sample| {
                if sample.kind() == zenoh::sample::SampleKind::Delete && !written.exists() {
                    lost.store(true, Ordering::Relaxed);
                }
            })
            .wait()
            .expect("watching the plant's token");
        let keys: Vec<String> = (1..=4).map(|i| keys::agent_control(&run_id, i)).collect();
        let encoding = codec::zenoh_encoding::<AgentControl>();
        flooders.push(std::thread::spawn(move || {
            let publishers: Vec<_> = keys
                .iter()
                .map(|k| {
                    session
                        .declare_publisher(k.clone())
                        .congestion_control(CongestionControl::Block)
                        .encoding(encoding.clone())
                        .wait()
                        .expect("flood publisher")
                })
                .collect();
            let mut rng = XorShift(0x9E37_79B9_7F4A_7C15 ^ (f + 1));
            for n in 0..PER_FLOODER {
                publishers[(n % 4) as usize].put(rng.garbage()).wait().expect("flood put");
            }
            drop(publishers);
            (session, watch)
        }));
    }
    let sessions: Vec<_> = flooders.into_iter().map(|t| t.join().expect("flooder")).collect();
    // The plant logs every 1000th step: one that had logged at most 7000 of
    // 10 000 when the last put returned had at least 2000 steps to go,
    // seconds in which what the flooders queued last is delivered and counted.
    let last_logged = launch
        .stderr_lines()
        .iter()
        .filter_map(|l| l.split("plant: progress step=").nth(1))
        .filter_map(|rest| rest.split(|c: char| !c.is_ascii_digit()).next()?.parse::<u64>().ok())
        .max()
        .unwrap_or(0);
    let o = launch.finish(Duration::from_secs(180));
    for (session, watch) in sessions {
        drop(watch);
        session.close().wait().expect("closing a flooder");
    }
    let links_held = !link_lost.load(Ordering::Relaxed);
    o.assert_success("a launch under a flood of garbage");
    sim(&scen, &d2, "10", dir.path());
    assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));
    let summary = support::read_json(&d1.join("summary.json"));
    assert_eq!(summary["integrity"]["status"], "clean", "{summary:#}");
    let drops = &summary["dropped_messages"];
    let seen = drops["malformed"].as_u64().unwrap() + drops["inbox_overflow"].as_u64().unwrap();
    // Garbage is counted as what it is, and at most once: no other counter moves.
    for key in ["conflicting", "duplicate", "impostor", "mismatched_id", "stale", "wrong_sender", "wrong_step"] {
        assert_eq!(drops[key].as_u64(), Some(0), "{key}: {summary:#}");
    }
    assert!(seen > 0 && seen <= 3 * PER_FLOODER, "{seen} counted: {summary:#}");
    if links_held && last_logged <= 7000 {
        assert_eq!(seen, 3 * PER_FLOODER, "every put reached the plant, so every one is counted: {summary:#}");
    }
    eprintln!(
        "flood: {seen} of {} counted; the plant had logged step {last_logged} when the flood ended; links held: {links_held}",
        3 * PER_FLOODER
    );
}
