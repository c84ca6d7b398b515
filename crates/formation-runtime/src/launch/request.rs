//! What `formation launch` checks before it starts anyone, and what it does
//! around the children: clears an earlier run's files, writes the account of
//! a plant that died without one, and reads the plant's account back.

use super::{LaunchError, LaunchPlan, ZenohConfigs};
use crate::discovery::{self, ProcessEntry, Registration, RunInfo, WatchCommands};
use crate::keys::Process;
use crate::net::{self, NetFlags, Role, DEFAULT_ENDPOINT};
use crate::output::{self, RunRecorder, SummaryFile};
use crate::session::{ConfigFile, Mode};
use formation_core::messages::Clock;
use formation_core::scenario::Scenario;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Most processes `launch` starts on one host (plant, leader and agent
/// processes): beyond this a 2-core machine spends its time switching
/// between Zenoh thread pools (docs/performance.md).
pub const MAX_PROCESSES: u32 = 130;

/// How long the others may take to exit after the plant did.
const GRACE: Duration = Duration::from_secs(3);

/// What `formation launch` was asked, as plain fields (the CLI fills them
/// from its flags); [`LaunchRequest::plan`] checks it against the scenario.
#[derive(Debug, Clone)]
pub struct LaunchRequest {
    /// This binary: the children run it.
    pub exe: PathBuf,
    /// The scenario file.
    pub scenario: PathBuf,
    /// The output directory.
    pub out: PathBuf,
    /// A horizon override, in seconds.
    pub horizon: Option<f64>,
    /// `--set KEY=VALUE` settings over the scenario file.
    pub set: Vec<String>,
    /// Record the run's messages into this MCAP file.
    pub record: Option<PathBuf>,
    /// How the run keeps time.
    pub clock: Clock,
    /// `--overrun-limit` (real time only).
    pub overrun_limit: Option<f64>,
    /// The plant's tick thread (`--rt-priority`, `--cpu`, `--spin`; real time only).
    pub tick: crate::node::TickThread,
    /// The connection settings, the plant's endpoint among them.
    pub net: NetFlags,
    /// One Zenoh configuration per process in this directory.
    pub zenoh_config_dir: Option<PathBuf>,
    /// Startup barrier timeout, seconds.
    pub startup_timeout: f64,
    /// Step timeout, seconds.
    pub step_timeout: f64,
    /// Agents per agent process.
    pub agents_per_process: u32,
    /// Restart a leader or agent that dies, the plant holding the step this
    /// many seconds for it (`None`: no `--restart`).
    pub restart: Option<f64>,
    /// `--on-loss continue`: a dead agent is removed and the run goes on.
    pub continue_on_loss: bool,
}

/// `--on-loss continue` removes a dead agent as a scenario event would:
/// lockstep only, with a desired shape to repair on, and not together with
/// a restart (which waits for the agent instead).
pub fn check_continue(scenario: &Scenario, path: &Path, clock: Clock, on: bool) -> Result<(), LaunchError> {
    if !on {
        return Ok(());
    }
    if clock == Clock::Realtime {
        return Err(LaunchError::Refused(
            "--on-loss continue runs in lockstep only: `sim` with the summary's events reproduces the run byte for \
             byte only when every step waited for every control"
                .into(),
        ));
    }
    if scenario.raw.formation.shape.is_none() {
        return Err(LaunchError::Refused(format!(
            "{}: formation.shape: --on-loss continue needs the desired shape: the repair after a loss takes its \
             new distances, and checks rigidity, on it",
            path.display()
        )));
    }
    Ok(())
}

/// `--rt-priority`, `--cpu` and `--spin` shape the real-time plant's tick; a lockstep
/// run has no tick, so they are refused there rather than ignored.
pub fn check_tick(clock: Clock, tick: &crate::node::TickThread) -> Result<(), LaunchError> {
    if clock == Clock::Lockstep && tick.any() {
        return Err(LaunchError::Refused(
            "--rt-priority, --cpu and --spin apply to --clock realtime: a lockstep run waits for every message and \
             has no tick to schedule"
                .into(),
        ));
    }
    Ok(())
}

/// A modelled `[network]` is for `formation sim` and `sweep`, and for the
/// real-time runtime, which injects it on the real links; lockstep would
/// ignore it, so it is refused there rather than silently ignored. A
/// real-time run waits for no one, so it takes no restarts.
pub fn check_clock(
    scenario: &Scenario,
    path: &Path,
    clock: Clock,
    overrun_limit: Option<f64>,
    waits_for_loss: bool,
) -> Result<(), LaunchError> {
    if clock == Clock::Lockstep && overrun_limit.is_some() {
        return Err(LaunchError::Refused(
            "--overrun-limit applies to --clock realtime: a lockstep run waits for every message and has no \
             schedule to overrun"
                .into(),
        ));
    }
    if clock == Clock::Lockstep && scenario.network.is_some() {
        return Err(LaunchError::Refused(format!(
            "{}: network: lockstep runs over the real links as they are; the [network] model runs in \
             `formation sim`, `formation sweep --latency/--loss` and on real links with --clock realtime \
             (remove [network], or give --clock realtime)",
            path.display()
        )));
    }
    if clock == Clock::Realtime && waits_for_loss {
        return Err(LaunchError::Refused(
            "--clock realtime with --restart or --on-loss wait: a real-time run waits for no one".into(),
        ));
    }
    Ok(())
}

/// `Err(Refused(message))` unless `ok`.
fn ensure(ok: bool, message: impl FnOnce() -> String) -> Result<(), LaunchError> {
    if ok {
        Ok(())
    } else {
        Err(LaunchError::Refused(message()))
    }
}

impl LaunchRequest {
    /// The plan of this launch of `scenario`, or why there is none: every
    /// rule is checked, and every child's Zenoh settings tried, here rather
    /// than in the children.
    pub fn plan(&self, scenario: &Scenario) -> Result<LaunchPlan, LaunchError> {
        let (path, net, per) = (&self.scenario, &self.net, self.agents_per_process);
        check_clock(scenario, path, self.clock, self.overrun_limit, self.restart.is_some())?;
        check_tick(self.clock, &self.tick)?;
        ensure(per >= 1, || "--agents-per-process 0: at least one agent per process".into())?;
        let processes = (scenario.agent_count() as u32).div_ceil(per) + 2;
        ensure(processes <= MAX_PROCESSES, || {
            format!(
                "{}: {} agents at --agents-per-process {per} would be {processes} processes; launch starts at \
                 most {MAX_PROCESSES} (give --agents-per-process {} or more)",
                path.display(),
                scenario.agent_count(),
                (scenario.agent_count() as u32).div_ceil(MAX_PROCESSES - 2)
            )
        })?;
        check_continue(scenario, path, self.clock, self.continue_on_loss)?;
        ensure(!(self.restart.is_some() && self.continue_on_loss), || {
            "--restart with --on-loss continue: a dead agent is either restarted or left behind, not both".into()
        })?;
        ensure(!(self.restart.is_some() && per > 1), || {
            format!("--restart with --agents-per-process {per}: a restart resumes one agent per process")
        })?;
        let configs = match (&net.zenoh_config, &self.zenoh_config_dir) {
            (Some(file), _) => Some(ZenohConfigs::One(file.clone())),
            (None, Some(dir)) => Some(ZenohConfigs::PerProcess(dir.clone())),
            (None, None) => None,
        };
        ensure(!(matches!(configs, Some(ZenohConfigs::PerProcess(_))) && per > 1), || {
            format!(
                "--zenoh-config-dir with --agents-per-process {per}: a per-process configuration is one \
                 identity, and one process would hold several agents"
            )
        })?;
        // The plant's file decides the mode and whether launch picks an endpoint.
        let (plant_file, mode) =
            net::zenoh_base(configs.as_ref().map(|c| c.file(Process::Plant)).as_deref(), net.mode)?;
        let file_endpoints = plant_file.as_ref().and_then(ConfigFile::endpoints);
        if let (Some(ZenohConfigs::One(file)), Some((listen, _)), None) = (&configs, &file_endpoints, &net.endpoint) {
            ensure(listen.is_empty(), || {
                format!(
                    "{}: listen/endpoints {listen:?}: launch gives this one file to every child, and they \
                     cannot all listen there; give --endpoint (the plant listens there, the others connect), \
                     or one file per process with --zenoh-config-dir",
                    file.display()
                )
            })?;
        }
        let file_endpoints = file_endpoints.is_some();
        // In peer mode without --endpoint: the well-known endpoint when no
        // other launch holds it and it is free (observers find it without
        // one), else a free loopback port.
        let mut endpoint_claim = None;
        let endpoint = match (&net.endpoint, mode) {
            (Some(e), _) => Some(e.clone()),
            (None, _) if file_endpoints && net.connect.is_empty() => None,
            (None, Mode::Peer) => {
                let (e, claim) = crate::discovery::launch_endpoint()?;
                endpoint_claim = claim;
                Some(e)
            }
            (None, Mode::Client) => Some(DEFAULT_ENDPOINT.to_string()),
        };
        ensure(net.listen.is_empty(), || {
            format!(
                "--listen {:?}: launch starts several processes, which cannot share a listener; \
                 --endpoint sets the plant's, the others listen on free loopback ports",
                net.listen
            )
        })?;
        // Fail here, not in six children, on a bad run id, endpoint or configuration file.
        let run = net.run_id(Some(scenario))?;
        let agents = scenario.agent_count() as u32;
        let mut probes = vec![(Process::Plant, Role::Plant), (Process::Leader, Role::Other)];
        if matches!(configs, Some(ZenohConfigs::PerProcess(_))) {
            probes.extend((1..=agents).map(|i| (Process::Agent(i), Role::Other)));
        }
        for (process, role) in probes {
            let probe = NetFlags {
                endpoint: endpoint.clone(),
                mode: Some(mode),
                zenoh_config: configs.as_ref().map(|c| c.file(process)),
                ..net.clone()
            };
            probe.zenoh(role)?.to_config().map_err(LaunchError::Endpoints)?;
        }
        Ok(LaunchPlan {
            exe: self.exe.clone(),
            scenario: path.clone(),
            out: self.out.clone(),
            horizon: self.horizon,
            set: self.set.clone(),
            run,
            endpoint,
            mode,
            connect: net.connect.clone(),
            startup_timeout: self.startup_timeout,
            step_timeout: self.step_timeout,
            agents,
            grace: GRACE,
            restart: self.restart,
            continue_on_loss: self.continue_on_loss,
            agents_per_process: per,
            record: self.record.clone(),
            zenoh_config: configs,
            clock: self.clock,
            overrun_limit: self.overrun_limit,
            tick: self.tick,
            endpoint_claim,
        })
    }
}

/// Removes `path` (a directory with `dir`), if it is there.
fn remove_old(path: &Path, dir: bool, what: &'static str) -> Result<(), LaunchError> {
    let removed = if dir { std::fs::remove_dir_all(path) } else { std::fs::remove_file(path) };
    match removed {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            Err(LaunchError::Remove { path: path.to_path_buf(), what, cause: e })
        }
        _ => Ok(()),
    }
}

/// Runs `plan` of `scenario` to its end and returns how long it took: the
/// files of an earlier run go first; a plant that wrote no account gets one
/// written here; forgeries the plant saw fail the launch, conflicting
/// messages are logged. Once the children are started (and again after a
/// restart), `run.json` is written into the output directory and the run
/// registered for observers (`crate::discovery`) until it ends, and
/// `started` gets what they hold. Should the well-known endpoint launch chose
/// be taken between its check and the plant's bind, the run starts again on
/// a free loopback port.
pub fn run(plan: &LaunchPlan, scenario: &Scenario, started: &mut dyn FnMut(&RunInfo)) -> Result<Duration, LaunchError> {
    let start = Instant::now();
    let out = &plan.out;
    // Checkpoints of an earlier run must not be resumed into this one.
    if plan.restart.is_some() {
        remove_old(&plan.checkpoint_dir(), true, "cannot remove old checkpoints")?;
    }
    // A summary left by an earlier run must not be taken for this run's account.
    remove_old(&out.join(output::SUMMARY_FILE), false, "cannot remove the old summary")?;
    // The plant's summary.json, if it wrote one (leniently: the plant may be
    // half-way through writing it).
    let summary = || output::read_summary(out).ok().flatten();
    let mut plan = std::borrow::Cow::Borrowed(plan);
    let mut registration = None;
    let result = loop {
        let mut on_start = |processes: &[ProcessEntry]| {
            let info = run_info(&plan, processes);
            if let Err(e) = discovery::write_run_file(&info) {
                tracing::warn!("launch: {e}");
            }
            match Registration::write(&info) {
                Ok(r) => registration = Some(r),
                Err(e) => tracing::warn!("launch: the run is not registered for observers: {e}"),
            }
            started(&info);
        };
        let result = super::launch(&plan, &|| summary()?.failure, &mut on_start);
        match &result {
            Err(LaunchError::Failed(why)) if plan.endpoint_claim.is_some() && bind_lost(why) => {
                let endpoint = net::free_loopback_endpoint()?;
                tracing::warn!(
                    "launch: {} was taken before the plant could listen there; starting again on {endpoint}",
                    DEFAULT_ENDPOINT
                );
                remove_old(&out.join(output::SUMMARY_FILE), false, "cannot remove the old summary")?;
                plan = std::borrow::Cow::Owned(LaunchPlan {
                    endpoint: Some(endpoint),
                    endpoint_claim: None,
                    ..plan.into_owned()
                });
            }
            _ => break result,
        }
    };
    drop(registration);
    if let Err(e) = result {
        // A plant killed outright (kill -9) wrote no account: write it here.
        if summary().is_none() {
            write_launch_summary(scenario, out, &e.to_string(), start.elapsed().as_secs_f64());
        }
        return Err(e);
    }
    // The plant's exit status says it too; this is the backstop.
    if let Some(i) = summary().and_then(|s| s.integrity).filter(|i| !i.is_clean()) {
        return Err(LaunchError::Compromised { forged: i.forged, keys: i.keys });
    }
    // Two publishers on one key leave the run's inputs ambiguous: say so.
    if let Some(n) = summary().and_then(|s| s.dropped_messages).map(|d| d.conflicting).filter(|&n| n > 0) {
        tracing::error!(
            "launch: the plant saw {n} conflicting messages (two publishers on one key); \
             the first of each was used, so this run may differ from `formation sim`"
        );
    }
    Ok(start.elapsed())
}

/// The plant could not listen on its endpoint: it was taken (the failure
/// names the plant first, with Zenoh's "Address already in use").
fn bind_lost(failure: &str) -> bool {
    failure.starts_with("plant ") && failure.contains("Address already in use")
}

/// What `run.json` and the registry hold of `plan` and its processes.
fn run_info(plan: &LaunchPlan, processes: &[ProcessEntry]) -> RunInfo {
    let mode = plan.mode.as_str();
    let exe = plan.exe.display().to_string();
    // An observer of a run on configuration files needs one too: the run's
    // own, or the observer's of a `formation certs` directory.
    let observer_config = plan.zenoh_config.as_ref().map(|c| match c {
        ZenohConfigs::One(file) => file.clone(),
        ZenohConfigs::PerProcess(dir) => dir.join("observer.json5"),
    });
    RunInfo {
        run: plan.run.to_string(),
        endpoint: plan.endpoint.clone(),
        mode: mode.to_string(),
        connect: plan.connect.clone(),
        launcher_pid: std::process::id(),
        scenario: plan.scenario.clone(),
        out: plan.out.clone(),
        processes: processes.to_vec(),
        commands: WatchCommands::new(
            &exe,
            plan.run.as_str(),
            plan.endpoint.as_deref().or(plan.connect.first().map(String::as_str)),
            mode,
            observer_config.as_deref(),
            &plan.scenario,
            &plan.set,
        ),
    }
}

/// `summary.json` for a run whose plant died without writing one: the
/// failure, and how far the rows on disk go. The metrics are those of no
/// recorded step (`null`): they are the plant's to compute.
fn write_launch_summary(scenario: &Scenario, out: &Path, failure: &str, wall: f64) {
    let (rows, last) = rows_on_disk(&out.join(output::TIMESERIES_FILE));
    let near = last.map_or("before step 0".to_string(), |k| format!("after step {k}"));
    let failure = format!("{failure}; the plant wrote no summary; {rows} complete rows on disk, the last {near}");
    let metrics = match RunRecorder::summary_only(scenario).finish() {
        Ok(m) => m,
        Err(e) => return tracing::error!("launch: {e}"),
    };
    let file = SummaryFile { failure: Some(failure), ..SummaryFile::new(scenario, &metrics, "launch", wall) };
    match output::write_summary(out, &file) {
        Ok(()) => tracing::warn!("launch: the plant left no summary.json; wrote one with the failure"),
        Err(e) => tracing::error!("launch: writing summary.json: {e}"),
    }
}

/// Complete rows of a `timeseries.csv` and the step of the last one.
fn rows_on_disk(path: &Path) -> (u64, Option<u64>) {
    let Ok(text) = std::fs::read_to_string(path) else { return (0, None) };
    // Only newline-terminated lines are complete; the first is the header.
    let complete = &text[..text.rfind('\n').map_or(0, |i| i + 1)];
    let rows: Vec<&str> = complete.lines().skip(1).collect();
    let last = rows.last().and_then(|l| l.split(',').next()).and_then(|k| k.parse().ok());
    (rows.len() as u64, last)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenario(agents: usize, sets: &[&str]) -> Scenario {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        let text = crate::bench::lockstep_scenario(agents, 0.1).unwrap();
        Scenario::from_toml_with(&text, "s.toml", &sets).unwrap()
    }

    fn request() -> LaunchRequest {
        LaunchRequest {
            exe: "formation".into(),
            scenario: "s.toml".into(),
            out: "out".into(),
            horizon: None,
            set: Vec::new(),
            record: None,
            clock: Clock::Lockstep,
            overrun_limit: None,
            tick: Default::default(),
            net: NetFlags::default(),
            zenoh_config_dir: None,
            startup_timeout: 30.0,
            step_timeout: 10.0,
            agents_per_process: 1,
            restart: None,
            continue_on_loss: false,
        }
    }

    fn refusal(r: &LaunchRequest, s: &Scenario) -> String {
        match r.plan(s) {
            Err(LaunchError::Refused(m)) => m,
            other => panic!("not refused: {other:?}"),
        }
    }

    #[test]
    fn a_plant_that_could_not_listen_is_told_from_other_failures() {
        let lost = "plant exited with status 1: opening the zenoh session failed: Can not create a new TCP \
                    listener bound to tcp/127.0.0.1:7447: [127.0.0.1:7447: Address already in use (os error 98)]";
        assert!(bind_lost(lost));
        assert!(!bind_lost("agent 3 exited with status 1: Address already in use"));
        assert!(!bind_lost("plant exited with status 1: agent 2 is silent at step 14"));
    }

    #[test]
    fn a_plain_request_plans_peers_on_a_free_loopback_port() {
        let s = scenario(4, &[]);
        let plan = request().plan(&s).unwrap();
        assert!(plan.endpoint.as_deref().is_some_and(|e| e.starts_with("tcp/127.0.0.1:")));
        // The well-known endpoint exactly when this launch holds it; a second
        // plan meanwhile (another launch) gets a port of its own.
        assert_eq!(plan.endpoint_claim.is_some(), plan.endpoint.as_deref() == Some(DEFAULT_ENDPOINT));
        let second = request().plan(&s).unwrap();
        assert!(second.endpoint_claim.is_none() && second.endpoint.as_deref() != Some(DEFAULT_ENDPOINT));
        // An explicit endpoint is used as given, unclaimed.
        let given = LaunchRequest {
            net: NetFlags { endpoint: Some(DEFAULT_ENDPOINT.into()), ..NetFlags::default() },
            ..request()
        };
        let given = given.plan(&s).unwrap();
        assert_eq!((given.endpoint.as_deref(), given.endpoint_claim.is_none()), (Some(DEFAULT_ENDPOINT), true));
        assert_eq!((plan.mode, plan.agents, plan.run.as_str()), (Mode::Peer, 4, s.run.as_str()));
        assert_eq!((plan.grace, plan.restart), (GRACE, None));
        let client = LaunchRequest {
            net: NetFlags { mode: Some(Mode::Client), ..NetFlags::default() },
            restart: Some(15.0),
            ..request()
        };
        let plan = client.plan(&s).unwrap();
        assert_eq!((plan.endpoint.as_deref(), plan.restart), (Some(DEFAULT_ENDPOINT), Some(15.0)));
    }

    #[test]
    fn requests_against_the_rules_are_refused_with_the_reason() {
        let s = scenario(4, &[]);
        let r = request();
        let m = refusal(&LaunchRequest { agents_per_process: 0, ..r.clone() }, &s);
        assert_eq!(m, "--agents-per-process 0: at least one agent per process");
        let m = refusal(&r, &scenario(200, &[]));
        assert_eq!(
            m,
            "s.toml: 200 agents at --agents-per-process 1 would be 202 processes; launch starts at most 130 \
             (give --agents-per-process 2 or more)"
        );
        let m = refusal(&LaunchRequest { agents_per_process: 2, restart: Some(15.0), ..r.clone() }, &s);
        assert!(m.starts_with("--restart with --agents-per-process 2:"), "{m}");
        let dir = LaunchRequest { agents_per_process: 2, zenoh_config_dir: Some("d".into()), ..r.clone() };
        assert!(refusal(&dir, &s).starts_with("--zenoh-config-dir with --agents-per-process 2:"));
        let listen = NetFlags { listen: vec!["tcp/127.0.0.1:0".into()], ..NetFlags::default() };
        assert!(refusal(&LaunchRequest { net: listen, ..r.clone() }, &s).starts_with("--listen [\"tcp/127.0.0.1:0\"]:"));
        let m = refusal(&LaunchRequest { overrun_limit: Some(0.5), ..r.clone() }, &s);
        assert!(m.starts_with("--overrun-limit applies to --clock realtime"), "{m}");
        let m = refusal(&r, &scenario(4, &["network.latency=0.001"]));
        assert!(m.starts_with("s.toml: network: lockstep runs over the real links"), "{m}");
        let realtime = LaunchRequest { clock: Clock::Realtime, restart: Some(15.0), ..r.clone() };
        assert!(refusal(&realtime, &s).starts_with("--clock realtime with --restart"));
        let go_on = LaunchRequest { continue_on_loss: true, ..r.clone() };
        assert!(go_on.plan(&s).is_ok_and(|p| p.plant_argv().join(" ").contains("--on-loss continue")));
        let m = refusal(&LaunchRequest { restart: Some(15.0), ..go_on.clone() }, &s);
        assert!(m.starts_with("--restart with --on-loss continue:"), "{m}");
        let m = refusal(&LaunchRequest { clock: Clock::Realtime, ..go_on.clone() }, &s);
        assert!(m.starts_with("--on-loss continue runs in lockstep only"), "{m}");
        // The delay-robust variant takes events as the paper's law does.
        assert!(go_on.plan(&scenario(4, &["controller.robust.enabled=true"])).is_ok());
        let bad = LaunchRequest { net: NetFlags { endpoint: Some("udp/x".into()), ..NetFlags::default() }, ..r };
        let e = bad.plan(&s).unwrap_err();
        assert!(matches!(e, LaunchError::Endpoints(_)), "{e:?}");
        assert!(e.to_string().starts_with("--endpoint/--connect/--listen: "), "{e}");
    }

    #[test]
    fn only_complete_rows_count_as_on_disk() {
        let dir = std::env::temp_dir().join(format!("formation-rows-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("timeseries.csv");
        assert_eq!(rows_on_disk(&file), (0, None));
        std::fs::write(&file, "k,t\n0,0\n1,0.001\n2,0.0").unwrap();
        assert_eq!(rows_on_disk(&file), (2, Some(1)));
        std::fs::write(&file, "k,t\n").unwrap();
        assert_eq!(rows_on_disk(&file), (0, None));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
