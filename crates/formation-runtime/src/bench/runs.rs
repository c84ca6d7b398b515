//! `formation bench` end to end: the ping-pong and one `launch` per
//! workload (lockstep), or the bare timers and one real-time `launch` per
//! (N, Δ) (realtime). The launches are children running this binary; each
//! result is handed to the caller as it comes, and all of them written as
//! JSON at the end when asked.

use super::{lockstep_scenario, ping, polygon_scenario_at, tick_lateness};
use super::{BenchError, RoundTrip, TickTimer, POLYGON_MAX_AGENTS};
use crate::keys::RunId;
use crate::net::free_loopback_endpoint;
use crate::node::{CpuTicks, TickThread};
use crate::output::{self, Quantiles, Realtime};
use crate::session::{ConfigFile, Mode, ZenohOptions};
use formation_core::messages::Clock;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

/// What `formation bench` was asked, as plain fields (the CLI fills them
/// from its flags; `None`: not given, so that a flag of the other clock is
/// refused rather than ignored).
#[derive(Debug, Clone)]
pub struct BenchRequest {
    /// This binary: the launches and the pong process run it.
    pub exe: PathBuf,
    /// Agent counts to measure.
    pub agents: Vec<usize>,
    /// Control steps (lockstep) or ticks (realtime) per run.
    pub steps: u64,
    /// Which benchmark.
    pub clock: Clock,
    /// Lockstep: ping-pong round trips to time (default 2000).
    pub iterations: Option<usize>,
    /// Write the results as JSON here too.
    pub json: Option<PathBuf>,
    /// Lockstep: agents per agent process (default 1).
    pub agents_per_process: Option<u32>,
    /// Lockstep: a Zenoh configuration file for every session.
    pub zenoh_config: Option<PathBuf>,
    /// Lockstep: peer (default) or client.
    pub mode: Option<Mode>,
    /// Lockstep: the router of `--mode client`.
    pub connect: Option<String>,
    /// Realtime: the control period of each agent count, s (default 1 ms, 5 ms).
    pub periods: Option<Vec<f64>>,
    /// Realtime: launch this scenario (at its own period and horizon)
    /// instead of the polygon workloads.
    pub scenario: Option<PathBuf>,
    /// Realtime: launches of each workload, each after its own timer anchor (default 1).
    pub repeat: Option<u32>,
    /// Realtime: how the launches' plant runs its tick thread (`--rt-priority`,
    /// `--cpu`, `--spin`); the plant-timer anchor's thread is scheduled the
    /// same way (it does not spin), so that the run is compared with what
    /// its own tick thread could do.
    pub tick: TickThread,
}

/// One lockstep launch, measured.
#[derive(Debug, Clone)]
pub struct LockstepRun {
    /// Agents.
    pub agents: usize,
    /// Agents per agent process.
    pub agents_per_process: u32,
    /// Control steps the run made.
    pub steps: u64,
    /// Wall time per step, µs.
    pub step_us: f64,
    /// Steps per second.
    pub steps_per_second: f64,
    /// The step time in ping-pong round trips (p50).
    pub round_trips: f64,
}

/// A result of `formation bench`, as it comes.
#[derive(Debug)]
pub enum Measured<'a> {
    /// The ping-pong, between peers or between clients of `router`.
    PingPong {
        /// The round trips.
        round_trip: &'a RoundTrip,
        /// The router both went through (`None`: peers).
        router: Option<&'a str>,
    },
    /// One lockstep launch.
    Lockstep(&'a LockstepRun),
    /// A bare timer at a period: the anchor of a real-time run.
    Timer {
        /// `thread`, `plant` or `tokio`.
        name: &'static str,
        /// The period, s.
        period: f64,
        /// The share of ticks woken within 200 µs.
        within_200us: f64,
        /// How late the ticks woke, s.
        lateness: &'a Quantiles,
        /// The machine's CPU steal meanwhile, where known.
        steal: Option<f64>,
    },
    /// One real-time launch.
    Realtime {
        /// The workload: `polygon` or the scenario's name.
        workload: &'a str,
        /// Agents.
        agents: usize,
        /// The control period, s.
        period: f64,
        /// The share of ticks started within 200 µs.
        within_200us: f64,
        /// The anchor: the share of the bare timer thread with the plant's
        /// timer slack, measured just before this launch.
        timer_within_200us: f64,
        /// The plant's account.
        realtime: &'a Realtime,
        /// Why the run failed, if it did.
        failure: Option<String>,
    },
}

fn refused(message: String) -> BenchError {
    BenchError::Refused(message)
}

fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> BenchError {
    let what = what.into();
    move |cause| BenchError::Io { what, cause }
}

/// Runs the benchmark `request` asks for, handing each result to `report`.
pub fn run(request: &BenchRequest, report: &mut dyn FnMut(Measured<'_>)) -> Result<(), BenchError> {
    if request.clock == Clock::Realtime {
        let lockstep_only = [
            ("--iterations", request.iterations.is_some()),
            ("--agents-per-process", request.agents_per_process.is_some()),
            ("--zenoh-config", request.zenoh_config.is_some()),
            ("--mode", request.mode.is_some()),
            ("--connect", request.connect.is_some()),
        ];
        if request.scenario.is_some() && request.periods.is_some() {
            return Err(refused(
                "--periods applies to the polygon workloads: --scenario runs at its own control period".into(),
            ));
        }
        if let Some((flag, _)) = lockstep_only.iter().find(|(_, given)| *given) {
            return Err(refused(format!(
                "{flag} applies to the lockstep bench: `bench --clock realtime` launches its runs on loopback \
                 peers, one process per agent, and measures no round trip"
            )));
        }
        let periods = request.periods.clone().unwrap_or_else(|| vec![0.001, 0.005]);
        return realtime(request, &periods, report);
    }
    let realtime_only = [
        ("--scenario", request.scenario.is_some()),
        ("--repeat", request.repeat.is_some()),
        ("--rt-priority", request.tick.rt_priority.is_some()),
        ("--cpu", request.tick.cpu.is_some()),
        ("--spin", request.tick.spin.is_some()),
    ];
    if let Some((flag, _)) = realtime_only.iter().find(|(_, given)| *given) {
        return Err(refused(format!("{flag} applies to `bench --clock realtime`: a lockstep step has no tick")));
    }
    if request.periods.is_some() {
        return Err(refused(
            "--periods applies to `bench --clock realtime`: a lockstep step waits for every message and has no \
             period"
                .into(),
        ));
    }
    let router = match request.mode.unwrap_or_default() {
        Mode::Client => request.connect.as_deref(),
        Mode::Peer if request.connect.is_some() => {
            return Err(refused("--connect applies with --mode client (the router to go through)".into()));
        }
        Mode::Peer => None,
    };
    lockstep(request, router, report)
}

/// Writes `doc` to `path`, pretty, with a final newline.
fn write_json(path: &Path, doc: &serde_json::Value) -> Result<(), BenchError> {
    std::fs::write(path, serde_json::to_string_pretty(doc)? + "\n")
        .map_err(io(format!("{}: cannot write", path.display())))
}

/// The lockstep step time of each workload next to a ping-pong round trip.
fn lockstep(
    request: &BenchRequest,
    router: Option<&str>,
    report: &mut dyn FnMut(Measured<'_>),
) -> Result<(), BenchError> {
    let (exe, steps) = (&request.exe, request.steps);
    let per_process = request.agents_per_process.unwrap_or(1);
    // Every workload before anything runs: a bad --agents fails at once.
    let mut workloads = std::collections::BTreeMap::new();
    for &n in &request.agents {
        let text = lockstep_scenario(n, steps as f64 * 0.001).ok_or_else(|| {
            refused(format!(
                "--agents {n}: above {POLYGON_MAX_AGENTS} agents the benchmark runs a rows × cols grid, and {n} has \
                 no factors"
            ))
        })?;
        workloads.insert(n, text);
    }
    let base = request.zenoh_config.as_deref().map(ConfigFile::load).transpose()?;
    let mut net_args: Vec<String> = request
        .zenoh_config
        .as_deref()
        .map(|f| vec!["--zenoh-config".into(), f.display().to_string()])
        .unwrap_or_default();
    if let Some(router) = router {
        net_args.extend(["--mode".into(), "client".into(), "--connect".into(), router.into()]);
    } else {
        net_args.extend(["--mode".into(), "peer".into()]);
    }
    let endpoint = free_loopback_endpoint()?;
    let run = format!("bench-{}", std::process::id());
    // Ping-pong between this process (listening) and a child (connecting), same settings as a run.
    let mut child = Command::new(exe)
        .args(["bench-pong", "--run", &run, "--endpoint", &endpoint, "--exit-with-parent"])
        .args(&net_args)
        .stdin(Stdio::piped())
        .spawn()
        .map_err(io("starting the pong process"))?;
    let ping_opts = match router {
        Some(router) => ZenohOptions::client(vec![router.to_string()]),
        None => ZenohOptions::peer(vec![endpoint.clone()], Vec::new()),
    };
    let iterations = request.iterations.unwrap_or(2000);
    let rtt = ping(&ping_opts.with_base(base), &RunId::new(run.clone())?, 64, 200, iterations);
    let _ = child.kill();
    let _ = child.wait();
    let rtt = rtt?;
    report(Measured::PingPong { round_trip: &rtt, router });
    let dir = std::env::temp_dir().join(format!("formation-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(io(format!("{}: cannot create", dir.display())))?;
    let mut results = Vec::new();
    for &n in &request.agents {
        let path = dir.join(format!("workload-{n}.toml"));
        std::fs::write(&path, &workloads[&n]).map_err(io(format!("{}: cannot write", path.display())))?;
        let out = dir.join(format!("run-{n}"));
        let log = dir.join(format!("launch-{n}.log"));
        let status = Command::new(exe)
            .args([
                "launch",
                &path.display().to_string(),
                "--out",
                &out.display().to_string(),
                "--run",
                &format!("{run}-{n}"),
                "--agents-per-process",
                &per_process.to_string(),
                "--endpoint",
                &free_loopback_endpoint()?,
                "--no-plot",
            ])
            .args(&net_args)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).map_err(io(format!("{}: cannot create", log.display())))?)
            .status()
            .map_err(io("running launch"))?;
        // The log stays (with the scenario) when the launch failed.
        if !status.success() {
            return Err(BenchError::Failed(format!(
                "bench: launch with {n} agents failed ({status}); its log: {}",
                log.display()
            )));
        }
        let sps = output::read_summary(&out)?
            .ok_or_else(|| BenchError::Failed(format!("{}: no summary.json", out.display())))?
            .performance
            .steps_per_second;
        let step_us = 1e6 / sps;
        let measured = LockstepRun {
            agents: n,
            agents_per_process: per_process,
            steps: steps + 1,
            step_us,
            steps_per_second: sps,
            round_trips: step_us / rtt.p50_us,
        };
        report(Measured::Lockstep(&measured));
        results.push(serde_json::json!({
            "agents": n,
            "agents_per_process": per_process,
            "mode": if router.is_some() { "client" } else { "peer" },
            "step_us": step_us,
            "steps_per_second": sps,
            "round_trips": measured.round_trips
        }));
    }
    let _ = std::fs::remove_dir_all(&dir);
    if let Some(path) = &request.json {
        write_json(path, &serde_json::json!({ "ping_pong": rtt, "lockstep": results }))?;
    }
    Ok(())
}

/// A real-time benchmark's workload: a scenario file to launch.
struct Workload {
    name: String,
    agents: usize,
    period: f64,
    path: PathBuf,
}

/// For each (N, Δ), a real-time launch of the polygon workload for `steps`
/// ticks (or of `--scenario` at its own period and horizon), read back
/// from its summary.json, `--repeat` times; before each launch, as its
/// anchor in the same minutes, the lateness of a bare thread timer with
/// the default slack and with the plant's (what the plant's loop waits
/// with), and before the first a tokio timer at Δ.
fn realtime(request: &BenchRequest, periods: &[f64], report: &mut dyn FnMut(Measured<'_>)) -> Result<(), BenchError> {
    let (agents, ticks) = (&request.agents, request.steps);
    if request.scenario.is_none() && !(periods.len() == 1 || periods.len() == agents.len()) {
        return Err(refused(format!(
            "--periods: give one period, or one per --agents entry ({} given for {} agent counts)",
            periods.len(),
            agents.len()
        )));
    }
    if let Some(p) = periods.iter().find(|p| !(p.is_finite() && **p > 0.0)) {
        return Err(refused(format!("--periods: {p} is not a positive number of seconds")));
    }
    let repeat = request.repeat.unwrap_or(1);
    if repeat == 0 {
        return Err(refused("--repeat: at least 1".into()));
    }
    // The plant timer's thread as the plant's tick thread, without the spin
    // and without locking this process's memory; a scheduling this process
    // may not use (nor, then, the plant) is refused before anything runs.
    let anchor_sched = TickThread { spin: None, ..request.tick };
    if anchor_sched.any() {
        anchor_sched.check().map_err(refused)?;
    }
    let ticks32 = u32::try_from(ticks).map_err(|e| refused(format!("--steps: too many ticks: {e}")))?;
    let dir = std::env::temp_dir().join(format!("formation-bench-rt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(io(format!("{}: cannot create", dir.display())))?;
    let workloads = match &request.scenario {
        Some(path) => {
            let text =
                std::fs::read_to_string(path).map_err(io(format!("--scenario {}: cannot read", path.display())))?;
            let s = formation_core::scenario::Scenario::from_toml(&text, &path.display().to_string())
                .map_err(|e| refused(format!("--scenario: {e}")))?;
            vec![Workload {
                name: s.raw.name.clone(),
                agents: s.agent_count(),
                period: s.control_period(),
                path: path.clone(),
            }]
        }
        None => {
            let mut w = Vec::new();
            for (i, &n) in agents.iter().enumerate() {
                let period = periods[if periods.len() == 1 { 0 } else { i }];
                let path = dir.join(format!("polygon-{n}.toml"));
                std::fs::write(&path, polygon_scenario_at(n, ticks as f64 * period, period))
                    .map_err(io(format!("{}: cannot write", path.display())))?;
                w.push(Workload { name: "polygon".into(), agents: n, period, path });
            }
            w
        }
    };
    let on_time = |rt: &Realtime| 1.0 - rt.ticks_late as f64 / rt.ticks.max(1) as f64;
    let mut results = Vec::new();
    for w in &workloads {
        let dt = Duration::from_secs_f64(w.period);
        for r in 0..repeat {
            let mut anchors = serde_json::Map::new();
            let mut timers = vec![("thread", TickTimer::Thread), ("plant", TickTimer::ThreadLowSlack)];
            if r == 0 {
                timers.push(("tokio", TickTimer::Tokio));
            }
            let mut anchor = f64::NAN;
            for (name, timer) in timers {
                let before = CpuTicks::read();
                let mut late = tick_lateness(timer, dt, ticks32.min(2000), anchor_sched)?;
                let steal = before.zip(CpuTicks::read()).and_then(|(a, b)| a.steal_share_until(&b));
                let within = late.iter().filter(|&&l| l <= 200e-6).count() as f64 / late.len().max(1) as f64;
                if timer == TickTimer::ThreadLowSlack {
                    anchor = within;
                }
                let q = Quantiles::of(&mut late);
                report(Measured::Timer { name, period: w.period, within_200us: within, lateness: &q, steal });
                anchors.insert(
                    name.into(),
                    serde_json::json!({ "within_200us": within, "lateness": q, "cpu_steal": steal }),
                );
            }
            let out = dir.join(format!("run-{}-{r}", w.agents));
            let mut launch = Command::new(&request.exe);
            launch
                .args(["launch", &w.path.display().to_string(), "--out", &out.display().to_string()])
                .args(["--run", &format!("bench-rt-{}-{}-{r}", std::process::id(), w.agents), "--clock", "realtime"])
                .args(["--endpoint", &free_loopback_endpoint()?, "--no-plot"]);
            launch.args(request.tick.args());
            let status = launch.stdout(Stdio::null()).stderr(Stdio::null()).status().map_err(io("running launch"))?;
            let summary = output::read_summary(&out)?
                .ok_or_else(|| BenchError::Failed(format!("{}: no summary.json", out.display())))?;
            let rt = summary
                .realtime
                .ok_or_else(|| BenchError::Failed(format!("{}: no realtime account", out.display())))?;
            let failure = match (summary.failure, status.success()) {
                (_, true) => None,
                (Some(f), false) => Some(f),
                (None, false) => Some(status.to_string()),
            };
            let within = on_time(&rt);
            report(Measured::Realtime {
                workload: &w.name,
                agents: w.agents,
                period: w.period,
                within_200us: within,
                timer_within_200us: anchor,
                realtime: &rt,
                failure,
            });
            results.push(serde_json::json!({
                "workload": w.name,
                "agents": w.agents,
                "period": w.period,
                "within_200us": within,
                "timer_within_200us": anchor,
                "points_behind_timer": (anchor - within) * 100.0,
                "realtime": rt,
                "anchors": anchors,
                "run_succeeded": status.success(),
            }));
            let _ = std::fs::remove_dir_all(&out);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    if let Some(path) = &request.json {
        write_json(path, &serde_json::json!({ "realtime": results }))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(clock: Clock) -> BenchRequest {
        BenchRequest {
            exe: "formation-not-run".into(),
            agents: vec![4, 16],
            steps: 100,
            clock,
            iterations: None,
            json: None,
            agents_per_process: None,
            zenoh_config: None,
            mode: None,
            connect: None,
            periods: None,
            scenario: None,
            repeat: None,
            tick: TickThread::default(),
        }
    }

    /// The refusal of `r`, which comes before any process is started.
    fn refusal(r: &BenchRequest) -> String {
        match run(r, &mut |m| panic!("measured {m:?}")) {
            Err(BenchError::Refused(m)) => m,
            other => panic!("not refused: {other:?}"),
        }
    }

    #[test]
    fn a_flag_of_the_other_clock_is_refused_not_ignored() {
        let rt = request(Clock::Realtime);
        let m = refusal(&BenchRequest { agents_per_process: Some(2), ..rt.clone() });
        assert!(m.starts_with("--agents-per-process applies to the lockstep bench:"), "{m}");
        let m = refusal(&BenchRequest { periods: Some(vec![0.001]), ..request(Clock::Lockstep) });
        assert!(m.starts_with("--periods applies to `bench --clock realtime`"), "{m}");
        let m = refusal(&BenchRequest { connect: Some("tcp/127.0.0.1:7447".into()), ..request(Clock::Lockstep) });
        assert_eq!(m, "--connect applies with --mode client (the router to go through)");
        let m = refusal(&BenchRequest { periods: Some(vec![0.001, 0.002, 0.005]), ..rt.clone() });
        assert_eq!(m, "--periods: give one period, or one per --agents entry (3 given for 2 agent counts)");
        let m = refusal(&BenchRequest { periods: Some(vec![0.001, -1.0]), ..rt });
        assert_eq!(m, "--periods: -1 is not a positive number of seconds");
        for (tick, flag) in [
            (TickThread { rt_priority: Some(10), ..Default::default() }, "--rt-priority"),
            (TickThread { cpu: Some(0), ..Default::default() }, "--cpu"),
            (TickThread { spin: Some(Duration::from_micros(100)), ..Default::default() }, "--spin"),
        ] {
            let m = refusal(&BenchRequest { tick, ..request(Clock::Lockstep) });
            assert!(m.starts_with(&format!("{flag} applies to `bench --clock realtime`")), "{m}");
        }
        let m = refusal(&BenchRequest { repeat: Some(0), ..request(Clock::Realtime) });
        assert_eq!(m, "--repeat: at least 1");
        let m = refusal(&BenchRequest {
            scenario: Some("s.toml".into()),
            periods: Some(vec![0.001]),
            ..request(Clock::Realtime)
        });
        assert!(m.starts_with("--periods applies to the polygon workloads"), "{m}");
        let m = refusal(&BenchRequest { agents: vec![4, 101], ..request(Clock::Lockstep) });
        assert!(m.starts_with("--agents 101: above 100 agents"), "{m}");
    }
}
