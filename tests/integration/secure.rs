//! The secure deployment of deploy/README.md against the real `zenohd`
//! 1.10.2: certificates from `formation certs`, the router from its
//! `router.json5` (mutual TLS, access control with `default_permission:
//! "deny"`), every process a client holding its own certificate.
//!
//! `.ci/run` installs zenohd and sets `FORMATION_REQUIRE_ZENOHD=1`, so there
//! these tests fail, not skip, without it. Elsewhere they skip, loudly.

use crate::distributed::sim;
use crate::support::{self, assert_same_bytes, Proc};
use formation_core::messages::{AgentControl, AgentState, LeaderBroadcast, StepStates};
use formation_runtime::codec;
use formation_runtime::keys::{self, Process, RunId};
use formation_runtime::session::{ConfigFile, ZenohOptions};
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// The `zenohd` 1.10.2 on PATH (the skip rule is in `support::zenohd`).
fn zenohd() -> Option<PathBuf> {
    support::zenohd()
}

/// A running `zenohd`, killed when dropped.
struct Router(Child);

impl Router {
    /// Starts `zenohd -c CONFIG` and waits until it accepts TCP on `port`.
    fn start(exe: &Path, config: &Path, port: u16, log: &Path) -> Router {
        let log = std::fs::File::create(log).expect("router log");
        let child = Command::new(exe)
            .arg("-c")
            .arg(config)
            .stdout(log.try_clone().expect("router log"))
            .stderr(log)
            .spawn()
            .expect("starting zenohd");
        let router = Router(child);
        let until = Instant::now() + Duration::from_secs(30);
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(Instant::now() < until, "zenohd did not listen on port {port} within 30 s");
            std::thread::sleep(Duration::from_millis(50));
        }
        router
    }
}

impl Drop for Router {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A Zenoh client of the router with `config` as its base.
fn client(config: &Path) -> Result<zenoh::Session, String> {
    let base = ConfigFile::load(config).map_err(|e| e.to_string())?;
    let connect = base.endpoints().expect("the configuration names the router").1;
    ZenohOptions::client(connect).with_base(Some(base)).open().map_err(|e| e.to_string())
}

/// `config` with its certificate and key replaced (an intruder's configuration).
fn with_identity(config: &Path, cert: Option<&Path>, key: Option<&Path>, out: &Path) -> PathBuf {
    let text = std::fs::read_to_string(config).unwrap();
    let mut tree: serde_json::Value = json5_value(&text);
    let tls = &mut tree["transport"]["link"]["tls"];
    match (cert, key) {
        (Some(c), Some(k)) => {
            tls["connect_certificate"] = c.display().to_string().into();
            tls["connect_private_key"] = k.display().to_string().into();
        }
        _ => {
            let tls = tls.as_object_mut().unwrap();
            tls.remove("connect_certificate");
            tls.remove("connect_private_key");
            tls.insert("enable_mtls".into(), false.into());
        }
    }
    std::fs::write(out, tree.to_string()).unwrap();
    out.to_path_buf()
}

/// The generated configurations are JSON after a `//` comment line.
/// A certificate set for four agents in a temporary directory and a zenohd
/// serving it over mutual TLS (`None` without zenohd: the test is skipped).
fn secure_router() -> Option<(support::TempDir, PathBuf, Router)> {
    let zenohd = zenohd()?;
    let dir = support::tempdir();
    let certs = dir.path().join("certs");
    let port = support::free_port();
    let router_endpoint = format!("tls/127.0.0.1:{port}");
    support::run(
        args!["certs", "--out", &certs, "--agents", "4", "--router", &router_endpoint],
        dir.path(),
        Duration::from_secs(30),
    )
    .assert_success("formation certs");
    let router = Router::start(&zenohd, &certs.join("router.json5"), port, &dir.path().join("zenohd.log"));
    Some((dir, certs, router))
}

fn json5_value(text: &str) -> serde_json::Value {
    let body: String = text.lines().filter(|l| !l.trim_start().starts_with("//")).collect::<Vec<_>>().join("\n");
    serde_json::from_str(&body).expect("generated configurations are JSON after their comment")
}

/// Waits for the plant's liveliness token through `session`.
fn wait_for_plant(session: &zenoh::Session, run: &RunId, launch: &Proc) {
    let plant =
        session.liveliness().declare_subscriber(keys::alive(run, Process::Plant)).history(true).wait().expect("watch");
    match plant.recv_timeout(Duration::from_secs(30)) {
        Ok(Some(_)) => {}
        other => panic!("no plant token within 30 s ({other:?}):\n{}", launch.stderr()),
    }
}

/// The paper scenario with every process a client of a real zenohd over
/// mutual TLS: byte-identical to `sim`. Meanwhile intruders try to steer it:
/// without a certificate and with a self-signed one they cannot even connect;
/// with agent 3's certificate, forging agent 2's control (racing it at every
/// step), a state and the broadcast, not one message reaches the plant (its
/// counters are all zero, integrity clean, exit 0); an observer's
/// certificate may watch (tap sees the run) and put nothing.
#[test]
fn a_secure_run_through_zenohd_admits_no_intruder() {
    let Some((dir, certs, _router)) = secure_router() else { return };

    // Intruders that cannot connect: no certificate, a self-signed one.
    let agent3 = certs.join("agent-3.json5");
    let anonymous = with_identity(&agent3, None, None, &dir.path().join("anonymous.json5"));
    assert!(client(&anonymous).is_err(), "a client without a certificate connected to the mTLS router");
    let rogue = rcgen::generate_simple_self_signed(vec!["agent-2".to_string()]).unwrap();
    let (rogue_cert, rogue_key) = (dir.path().join("rogue.pem"), dir.path().join("rogue.key"));
    std::fs::write(&rogue_cert, rogue.cert.pem()).unwrap();
    std::fs::write(&rogue_key, rogue.signing_key.serialize_pem()).unwrap();
    let self_signed = with_identity(&agent3, Some(&rogue_cert), Some(&rogue_key), &dir.path().join("rogue.json5"));
    assert!(client(&self_signed).is_err(), "a client with a self-signed certificate connected");

    let scen = support::scenario("paper-example2");
    let (d1, d2) = (dir.path().join("secure"), dir.path().join("sim"));
    let run = support::unique_run("secure");
    let run_id = RunId::new(run.clone()).unwrap();
    let launch = Proc::spawn(
        args!["launch", &scen, "--out", &d1, "--horizon", "2", "--run", &run, "--zenoh-config-dir", &certs],
        dir.path(),
    );
    // Agent 3's certificate, used by someone else: forge agent 2's control
    // for the very step of every state of agent 2, and a state and a
    // broadcast for the next step.
    let intruder = client(&agent3).expect("agent 3's certificate is valid");
    wait_for_plant(&intruder, &run_id, &launch);
    let forged = Arc::new(AtomicU64::new(0));
    let count = forged.clone();
    let (control_key, state_key, broadcast_key) =
        (keys::agent_control(&run_id, 2), keys::agent_state(&run_id, 1), keys::leader_broadcast(&run_id));
    let forger = intruder.clone();
    let _sub = intruder
        .declare_subscriber(keys::step_states(&run_id))
        .callback(move |sample| {
            let Ok(batch) = codec::decode::<StepStates>(&sample.payload().to_bytes()) else { return };
            let Some(st) = batch.states.iter().find(|s| s.agent == 2) else { return };
            let control = support::forged_control(st.step);
            let state = AgentState { step: st.step + 1, t: st.t, agent: 1, p: vec![9.0, 9.0], v: vec![0.0, 0.0] };
            let broadcast = LeaderBroadcast {
                step: st.step + 1,
                t: st.t,
                e_r: vec![5.0, 5.0],
                e_r_dot: vec![0.0, 0.0],
                v_r: vec![1.0, 1.0],
            };
            let puts = [
                forger.put(&control_key, codec::encode(&control)).encoding(codec::zenoh_encoding::<AgentControl>()),
                forger.put(&state_key, codec::encode(&state)).encoding(codec::zenoh_encoding::<AgentState>()),
                forger
                    .put(&broadcast_key, codec::encode(&broadcast))
                    .encoding(codec::zenoh_encoding::<LeaderBroadcast>()),
            ];
            for put in puts {
                if put.wait().is_ok() {
                    count.fetch_add(1, Ordering::Relaxed);
                }
            }
        })
        .wait()
        .expect("agent 3 may subscribe to the step's states");
    // An observer watches with its own certificate, and tries to put too.
    let tap = Proc::spawn(
        args![
            "tap",
            "--run",
            &run,
            "--zenoh-config",
            certs.join("observer.json5"),
            "--count",
            "50",
            "--duration",
            "60"
        ],
        dir.path(),
    );
    let observer = client(&certs.join("observer.json5")).expect("the observer's certificate is valid");
    for step in 0..200 {
        let c = AgentControl { step, agent: 1, u: vec![1e4, 1e4], s: vec![0.0, 0.0], c: 1.0, w_norm: 0.0, ages: None };
        let key = keys::agent_control(&run_id, 1);
        observer.put(&key, codec::encode(&c)).encoding(codec::zenoh_encoding::<AgentControl>()).wait().unwrap();
    }

    let o = launch.finish(Duration::from_secs(120));
    drop(_sub);
    intruder.close().wait().expect("closing the intruder");
    observer.close().wait().expect("closing the observer");
    o.assert_success("a secure launch with intruders kept out");
    let sent = forged.load(Ordering::Relaxed);
    assert!(sent > 3000, "the intruder with agent 3's certificate forged only {sent} messages");
    sim(&scen, &d2, "2", dir.path());
    assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));
    let summary = support::read_json(&d1.join("summary.json"));
    assert_eq!(summary["integrity"]["status"], "clean", "{summary:#}");
    for (counter, value) in summary["dropped_messages"].as_object().expect("dropped_messages") {
        assert_eq!(value.as_u64(), Some(0), "the plant counted {counter} = {value}: {summary:#}");
    }
    let t = tap.finish(Duration::from_secs(60));
    t.assert_success("tap with the observer's certificate");
    let states = t.stdout.lines().filter(|l| l.contains("/state\"")).count();
    assert!(states > 0, "the observer saw no states:\n{}", support::tail(&t.stdout, 2000));
}

/// Under the secure deployment only the `operator` identity may change a
/// running run: the observer's `formation event` gets no answer (the
/// router's rules drop the query), the operator's is applied. The run goes
/// on through `--on-loss continue` too (its leader reads `plant/states`,
/// which the rules allow it), and replays byte for byte.
#[test]
fn only_the_operator_may_change_a_secure_run() {
    let Some((dir, certs, _router)) = secure_router() else { return };
    let scen = support::scenario("paper-example2");
    let d1 = dir.path().join("secure");
    let run = support::unique_run("operator");
    let launch = Proc::spawn(
        args![
            "launch",
            &scen,
            "--out",
            &d1,
            "--horizon",
            "8",
            "--run",
            &run,
            "--zenoh-config-dir",
            &certs,
            "--on-loss",
            "continue",
            "--no-plot"
        ],
        dir.path(),
    );
    launch
        .wait_stderr(Duration::from_secs(60), |l| l.contains("plant: progress step=1000 "))
        .unwrap_or_else(|| panic!("no step 1000:\n{}", support::tail(&launch.stderr(), 6000)));
    let event = |who: &str| {
        let config = certs.join(format!("{who}.json5"));
        support::run(
            args!["event", "--run", &run, "--zenoh-config", config, "--scale", "1.5", "--timeout", "2"],
            dir.path(),
            Duration::from_secs(30),
        )
    };
    let refused = event("observer");
    assert!(!refused.status.success() && refused.stderr.contains("no plant of run"), "{}", refused.stderr);
    event("operator").assert_success("formation event with the operator's certificate");
    let pid = crate::restart::newest_pid(&launch, "agent 3").expect("agent 3's pid");
    assert!(support::signal(pid as i32, "KILL"), "kill -9 agent 3");
    let o = launch.finish(Duration::from_secs(120));
    o.assert_success("a secure launch changed by its operator and losing agent 3");
    let summary = support::read_json(&d1.join("summary.json"));
    let kinds: Vec<_> = summary["events"].as_array().expect("events").iter().map(|e| e["kind"].clone()).collect();
    assert_eq!(kinds, [serde_json::json!("scale"), serde_json::json!("remove")], "{summary:#}");
    assert_eq!(summary["integrity"]["status"], "clean", "{summary:#}");
}
