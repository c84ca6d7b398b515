//! `formation launch`: spawns the plant, the leader and N agents as child
//! processes of this binary, forwards their logs with a prefix, and makes sure
//! none outlives the launch.
//!
//! No orphans: on Ctrl-C, SIGTERM or any child's failure every child is killed;
//! and each child watches its stdin, a pipe from this process, and exits when
//! it closes, so even a `kill -9` of the launcher ends the run.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::keys::{Process, RunId};
use crate::session::Mode;

mod request;
pub use request::{check_clock, check_continue, check_tick, run, LaunchRequest, MAX_PROCESSES};

/// What to launch. The children's command lines are built here, from
/// these fields, so that the launcher and the processes agree on one flag
/// set: the plant gets the scenario, the leader and the agents only the run
/// id and how to reach the plant (they get their configuration from it).
#[derive(Debug, Clone)]
pub struct LaunchPlan {
    /// This binary.
    pub exe: PathBuf,
    /// The scenario file (the plant's only).
    pub scenario: PathBuf,
    /// The plant's output directory.
    pub out: PathBuf,
    /// A horizon override for the plant, in seconds.
    pub horizon: Option<f64>,
    /// The plant's `--set KEY=VALUE` settings over the scenario file.
    pub set: Vec<String>,
    /// The run id.
    pub run: RunId,
    /// The plant's endpoint: it listens there, the others connect (`None`:
    /// the endpoints of the Zenoh configuration files).
    pub endpoint: Option<String>,
    /// Peer or client.
    pub mode: Mode,
    /// Further endpoints every child connects to (a router).
    pub connect: Vec<String>,
    /// Startup barrier timeout, seconds.
    pub startup_timeout: f64,
    /// Step timeout, seconds.
    pub step_timeout: f64,
    /// Number of agents.
    pub agents: u32,
    /// How long the others may take to exit after the plant did.
    pub grace: Duration,
    /// Restart a leader or agent that dies, the plant holding the step this
    /// many seconds for it (`None`: a death ends the run).
    pub restart: Option<f64>,
    /// `--on-loss continue`: a killed agent process is left behind, the plant goes on.
    pub continue_on_loss: bool,
    /// Agents per agent process (1: one process per agent).
    pub agents_per_process: u32,
    /// The plant records the run's messages into this MCAP file.
    pub record: Option<PathBuf>,
    /// Zenoh configuration files of the children.
    pub zenoh_config: Option<ZenohConfigs>,
    /// How the run keeps time (the plant's `--clock`; the others follow it).
    pub clock: formation_core::messages::Clock,
    /// The plant's `--overrun-limit` (real time only; `None`: its default).
    pub overrun_limit: Option<f64>,
    /// The plant's tick thread (`--rt-priority`, `--cpu`).
    pub tick: crate::node::TickThread,
    /// This launch's hold on the well-known endpoint, when `endpoint` is it
    /// by launch's choice (not by `--endpoint`): no other launch plans to
    /// listen there meanwhile (`crate::discovery`).
    pub endpoint_claim: Option<crate::discovery::EndpointClaim>,
}

/// Where the children's Zenoh configuration files are.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ZenohConfigs {
    /// One file for every process.
    One(PathBuf),
    /// One file per process, named by its identity: `DIR/plant.json5`,
    /// `DIR/leader.json5`, `DIR/agent-<i>.json5` (as `formation certs` writes).
    PerProcess(PathBuf),
}

impl ZenohConfigs {
    /// The file of `process`.
    pub fn file(&self, process: Process) -> PathBuf {
        match self {
            ZenohConfigs::One(file) => file.clone(),
            ZenohConfigs::PerProcess(dir) => dir.join(format!("{}.json5", crate::secure::identity(process))),
        }
    }
}

/// Restarts of one process a launch allows before it gives up.
pub const MAX_RESTARTS: u32 = 5;

impl LaunchPlan {
    /// Where agents keep their checkpoints under `--restart`.
    pub fn checkpoint_dir(&self) -> PathBuf {
        self.out.join("checkpoints")
    }
    fn net_args(&self, process: Process) -> Vec<String> {
        let mut v = vec!["--run".into(), self.run.to_string()];
        if let Some(endpoint) = &self.endpoint {
            v.extend(["--endpoint".into(), endpoint.clone()]);
        }
        if let Some(configs) = &self.zenoh_config {
            v.extend(["--zenoh-config".into(), configs.file(process).display().to_string()]);
        }
        v.extend([
            "--mode".into(),
            self.mode.as_str().into(),
            "--startup-timeout".into(),
            self.startup_timeout.to_string(),
            "--step-timeout".into(),
            self.step_timeout.to_string(),
        ]);
        for c in &self.connect {
            v.extend(["--connect".into(), c.clone()]);
        }
        v.push("--exit-with-parent".into());
        v
    }

    /// `plant SCENARIO --out DIR [--horizon H] [--set K=V …] <net>`.
    pub fn plant_argv(&self) -> Vec<String> {
        let mut v =
            vec!["plant".into(), self.scenario.display().to_string(), "--out".into(), self.out.display().to_string()];
        if let Some(h) = self.horizon {
            v.extend(["--horizon".into(), h.to_string()]);
        }
        for set in &self.set {
            v.extend(["--set".into(), set.clone()]);
        }
        if let Some(wait) = self.restart {
            v.extend(["--on-loss".into(), "wait".into(), "--rejoin-timeout".into(), wait.to_string()]);
        }
        if self.continue_on_loss {
            v.extend(["--on-loss".into(), "continue".into()]);
        }
        if let Some(file) = &self.record {
            v.extend(["--record".into(), file.display().to_string()]);
        }
        if self.clock == formation_core::messages::Clock::Realtime {
            v.extend(["--clock".into(), "realtime".into()]);
        }
        if let Some(limit) = self.overrun_limit {
            v.extend(["--overrun-limit".into(), limit.to_string()]);
        }
        v.extend(self.tick.args());
        v.extend(self.net_args(Process::Plant));
        v
    }

    /// `leader <net>`: no scenario, the plant sends the configuration.
    pub fn leader_argv(&self) -> Vec<String> {
        let mut v = vec!["leader".to_string()];
        v.extend(self.net_args(Process::Leader));
        v
    }

    /// `agent --id I <net>`: no scenario, the plant sends the configuration.
    pub fn agent_argv(&self, id: u32) -> Vec<String> {
        let mut v = vec!["agent".to_string(), "--id".into(), id.to_string()];
        if self.restart.is_some() {
            v.extend(["--checkpoint-dir".into(), self.checkpoint_dir().display().to_string()]);
        }
        v.extend(self.net_args(Process::Agent(id)));
        v
    }

    /// The agent processes: (name, first id, last id), `agents_per_process` ids each.
    pub fn agent_groups(&self) -> Vec<(String, u32, u32)> {
        let k = self.agents_per_process.max(1);
        (0..self.agents.div_ceil(k))
            .map(|g| {
                let (a, b) = (g * k + 1, ((g + 1) * k).min(self.agents));
                let name = if a == b { format!("agent {a}") } else { format!("agents {a}-{b}") };
                (name, a, b)
            })
            .collect()
    }

    /// `agent --ids A-B <net>`.
    pub fn agents_argv(&self, first: u32, last: u32) -> Vec<String> {
        if first == last {
            return self.agent_argv(first);
        }
        let mut v = vec!["agent".to_string(), "--ids".into(), format!("{first}-{last}")];
        // One identity per process: a per-process file is the first agent's.
        v.extend(self.net_args(Process::Agent(first)));
        v
    }

    /// The command line that restarts a dead leader or agent `name` ("agent 3").
    fn restart_argv(&self, name: &str) -> Option<Vec<String>> {
        let mut v = match name.strip_prefix("agent ") {
            Some(id) => self.agent_argv(id.parse().ok()?),
            None if name == "leader" => self.leader_argv(),
            None => return None,
        };
        v.push("--resume".into());
        Some(v)
    }
}

/// Why a launch failed.
#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    /// A child could not be started.
    #[error("cannot start {name}: {cause}")]
    Spawn {
        /// Which child.
        name: String,
        /// Cause (in the message, not a `source`: printed once).
        cause: std::io::Error,
    },
    /// Some child failed.
    #[error("{0}")]
    Failed(String),
    /// Interrupted by a signal.
    #[error("interrupted; all children stopped")]
    Interrupted,
    /// The request breaks one of launch's rules (the message says which).
    #[error("{0}")]
    Refused(String),
    /// A child's connection settings: its file, its run id.
    #[error(transparent)]
    Net(#[from] crate::net::NetError),
    /// A child's Zenoh configuration file.
    #[error(transparent)]
    Session(#[from] crate::session::SessionError),
    /// Zenoh refuses the endpoints a child would get.
    #[error("--endpoint/--connect/--listen: {0}")]
    Endpoints(crate::session::SessionError),
    /// A file of an earlier run that must go could not be removed.
    #[error("{}: {what}: {cause}", path.display())]
    Remove {
        /// The file or directory.
        path: PathBuf,
        /// What could not be done.
        what: &'static str,
        /// Cause (in the message, not a `source`: printed once).
        cause: std::io::Error,
    },
    /// The plant saw forged messages (its summary.json says so).
    #[error("run compromised: {forged} forged message(s) on {} (summary.json)", keys.join(", "))]
    Compromised {
        /// Forged messages.
        forged: u64,
        /// The keys they came on.
        keys: Vec<String>,
    },
}

struct Kid {
    name: String,
    child: Child,
    status: Option<ExitStatus>,
    /// Times this process was started again.
    restarts: u32,
    /// Its log forwarders, joined at the end so no last line is lost.
    forwarders: Vec<std::thread::JoinHandle<()>>,
    /// The last `error: …` line it printed (its own account of a failure).
    last_error: Arc<Mutex<Option<String>>>,
}

/// The process was killed by a signal (not an exit with an error).
fn killed(status: &ExitStatus) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        status.signal().is_some()
    }
    #[cfg(not(unix))]
    {
        let _ = status;
        false
    }
}

fn describe(status: &ExitStatus) -> String {
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = status.signal() {
            return format!("was killed by signal {sig}");
        }
    }
    match status.code() {
        Some(c) => format!("exited with status {c}"),
        None => "exited abnormally".to_string(),
    }
}

fn forward(
    name: String,
    stream: impl Read + Send + 'static,
    last_error: Arc<Mutex<Option<String>>>,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        for line in BufReader::new(stream).lines() {
            match line {
                // A closed stderr (e.g. `| head`) must not kill the forwarder.
                Ok(l) => {
                    if let Some(e) = l.strip_prefix("error: ") {
                        *last_error.lock().unwrap_or_else(|p| p.into_inner()) = Some(e.to_string());
                    }
                    let _ = writeln!(std::io::stderr(), "[{name}] {l}");
                }
                Err(_) => break,
            }
        }
    })
}

fn spawn(plan: &LaunchPlan, name: &str, argv: &[String]) -> Result<Kid, LaunchError> {
    let mut cmd = Command::new(&plan.exe);
    // Its own process group: a terminal's Ctrl-C reaches only the launcher,
    // which then stops the children in order (the plant flushes its rows).
    #[cfg(unix)]
    std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
    cmd.args(argv).stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::piped());
    let mut child = cmd.spawn().map_err(|cause| LaunchError::Spawn { name: name.to_string(), cause })?;
    let mut forwarders = Vec::new();
    let last_error = Arc::new(Mutex::new(None));
    if let Some(out) = child.stdout.take() {
        forwarders.push(forward(name.to_string(), out, last_error.clone()));
    }
    if let Some(err) = child.stderr.take() {
        forwarders.push(forward(name.to_string(), err, last_error.clone()));
    }
    tracing::info!(pid = child.id(), "launch: started {name}");
    Ok(Kid { name: name.to_string(), child, status: None, restarts: 0, forwarders, last_error })
}

fn kill_all(kids: &mut [Kid]) {
    for k in kids.iter_mut().filter(|k| k.status.is_none()) {
        let _ = k.child.kill();
        k.status = k.child.wait().ok();
    }
}

/// Stops the children in order: closing their stdin makes agents and leader
/// leave at once and the plant record why and flush; whoever is still running
/// after `grace` is killed.
fn stop_all(kids: &mut [Kid], grace: Duration) {
    for k in kids.iter_mut() {
        drop(k.child.stdin.take());
    }
    let deadline = Instant::now() + grace;
    while Instant::now() < deadline && kids.iter_mut().any(|k| k.status.is_none()) {
        for k in kids.iter_mut().filter(|k| k.status.is_none()) {
            if let Ok(Some(status)) = k.child.try_wait() {
                k.status = Some(status);
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    kill_all(kids);
}

fn join_forwarders(kids: &mut [Kid]) {
    for k in kids.iter_mut() {
        for f in k.forwarders.drain(..) {
            let _ = f.join();
        }
    }
}

/// Runs the plan to completion. `plant_failure` reads the plant's own account
/// of a failure (from its summary.json) to name the culprit and the step.
/// `started` gets the children (name, role, pid) once they are all started,
/// and again after each restart.
pub fn launch(
    plan: &LaunchPlan,
    plant_failure: &dyn Fn() -> Option<String>,
    started: &mut dyn FnMut(&[crate::discovery::ProcessEntry]),
) -> Result<(), LaunchError> {
    // One handler per process (a second `set_handler` fails): a launch
    // started again on another endpoint keeps the first one's flag.
    static INTERRUPTED: std::sync::OnceLock<Arc<AtomicBool>> = std::sync::OnceLock::new();
    let interrupted = INTERRUPTED
        .get_or_init(|| {
            let flag = Arc::new(AtomicBool::new(false));
            let set = flag.clone();
            if let Err(e) = ctrlc::set_handler(move || set.store(true, Ordering::SeqCst)) {
                tracing::warn!("cannot install the Ctrl-C handler: {e}");
            }
            flag
        })
        .clone();
    let mut kids = Vec::new();
    let start = |kids: &mut Vec<Kid>, name: &str, argv: Vec<String>| -> Result<(), LaunchError> {
        match spawn(plan, name, &argv) {
            Ok(k) => {
                kids.push(k);
                Ok(())
            }
            Err(e) => {
                kill_all(kids);
                Err(e)
            }
        }
    };
    start(&mut kids, "plant", plan.plant_argv())?;
    start(&mut kids, "leader", plan.leader_argv())?;
    for (name, first, last) in plan.agent_groups() {
        start(&mut kids, &name, plan.agents_argv(first, last))?;
    }
    let entries = |kids: &[Kid]| -> Vec<crate::discovery::ProcessEntry> {
        kids.iter()
            .map(|k| crate::discovery::ProcessEntry {
                name: k.name.clone(),
                role: k.name.split(' ').next().unwrap_or_default().trim_end_matches('s').to_string(),
                pid: k.child.id(),
            })
            .collect()
    };
    started(&entries(&kids));

    // Children to start again (index, command line), under --restart.
    let mut restart_due: Vec<(usize, Vec<String>)> = Vec::new();
    // (description, index of the child whose own error line explains it)
    let mut first_failure: Option<(String, Option<usize>)> = None;
    let mut plant_done_at: Option<Instant> = None;
    let mut failure_seen_at: Option<Instant> = None;
    loop {
        if interrupted.load(Ordering::SeqCst) {
            tracing::warn!("launch: interrupted; stopping every child");
            stop_all(&mut kids, Duration::from_secs(8));
            join_forwarders(&mut kids);
            return Err(LaunchError::Interrupted);
        }
        for (idx, k) in kids.iter_mut().enumerate().filter(|(_, k)| k.status.is_none()) {
            if let Ok(Some(status)) = k.child.try_wait() {
                k.status = Some(status);
                // Only a death (a signal: kill -9, a crash) is restarted: a
                // process that exits with an error (the plant went away, it
                // was refused, it saw forgeries) has said why, and that stands.
                let restart =
                    (plan.restart.is_some() && plant_done_at.is_none() && killed(&status) && k.restarts < MAX_RESTARTS)
                        .then(|| plan.restart_argv(&k.name))
                        .flatten();
                let left_behind =
                    plan.continue_on_loss && plant_done_at.is_none() && killed(&status) && k.name.starts_with("agent");
                if status.success() {
                    tracing::info!("launch: {} finished", k.name);
                } else if left_behind {
                    // The plant removes its agents and goes on; if it cannot,
                    // it fails and says why.
                    tracing::warn!(
                        "launch: {} {}; the run goes on without it (--on-loss continue)",
                        k.name,
                        describe(&status)
                    );
                } else if let Some(argv) = restart {
                    tracing::warn!("launch: {} {}; restarting it", k.name, describe(&status));
                    restart_due.push((idx, argv));
                    continue;
                } else {
                    let what = format!("{} {}", k.name, describe(&status));
                    tracing::error!("launch: {what}");
                    first_failure.get_or_insert((what, Some(idx)));
                    failure_seen_at.get_or_insert_with(Instant::now);
                }
                if k.name == "plant" {
                    plant_done_at = Some(Instant::now());
                }
            }
        }
        let restarted = !restart_due.is_empty();
        for (idx, argv) in restart_due.drain(..) {
            let name = kids[idx].name.clone();
            let mut kid = match spawn(plan, &name, &argv) {
                Ok(k) => k,
                Err(e) => {
                    kill_all(&mut kids);
                    return Err(e);
                }
            };
            kid.restarts = kids[idx].restarts + 1;
            let old = std::mem::replace(&mut kids[idx], kid);
            for f in old.forwarders {
                let _ = f.join();
            }
        }
        if restarted {
            started(&entries(&kids));
        }
        if kids.iter().all(|k| k.status.is_some()) {
            break;
        }
        // Once the plant is gone, or a failure is known, the rest must follow
        // within the grace period (they watch the plant's liveliness token).
        let since = [plant_done_at, failure_seen_at].into_iter().flatten().min();
        if let Some(t0) = since {
            let grace = if plant_done_at.is_some() { plan.grace } else { plan.grace * 2 };
            if t0.elapsed() > grace {
                let stuck: Vec<String> = kids.iter().filter(|k| k.status.is_none()).map(|k| k.name.clone()).collect();
                tracing::warn!("launch: stopping {} after the grace period", stuck.join(", "));
                first_failure
                    .get_or_insert_with(|| (format!("{} did not exit after the plant", stuck.join(", ")), None));
                stop_all(&mut kids, Duration::from_secs(8));
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    join_forwarders(&mut kids);
    match first_failure {
        None => Ok(()),
        Some((what, culprit)) => {
            // The plant's recorded account (what it waited for, which step)
            // is the headline; then who exited first, with its own last
            // error line, unless the plant's account already says it.
            let own = culprit.and_then(|i| kids[i].last_error.lock().unwrap_or_else(|p| p.into_inner()).clone());
            let first = match &own {
                Some(e) => format!("{what}: {e}"),
                None => what,
            };
            match plant_failure() {
                Some(p) if own.as_ref().is_some_and(|o| o.contains(&p)) => Err(LaunchError::Failed(first)),
                Some(p) => Err(LaunchError::Failed(format!("plant: {p} (first to exit: {first})"))),
                None => Err(LaunchError::Failed(first)),
            }
        }
    }
}

pub use formation_node::lifecycle::{exit_with_parent, launcher_gone};
