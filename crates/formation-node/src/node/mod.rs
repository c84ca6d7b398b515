//! The plant, leader and agent processes: the core's protocol machines
//! ([`formation_core::protocol`]) driven over Zenoh.
//!
//! This module is transport only: it decodes what arrives, feeds it to the
//! process's machine with the time since the process started, publishes what
//! the machine polls out, declares and watches liveliness tokens, and turns a
//! machine's [`Failure`] into the process's exit. The schedule, the neighbour
//! routing and the verdict ladder are the machines' (docs/wire.md).
//!
//! Startup: the plant declares its subscribers, publishers and its setup
//! queryable, then its liveliness token. A leader or agent first asks the
//! plant for its configuration on its setup key (the plant grants each id to
//! one process, which is how a second process with the same id is refused),
//! then declares its subscribers and publisher, and declares its token last
//! (the leader only once the plant and every agent are present). A token
//! therefore proves that its process hears everything the token's observer
//! will send.
//!
//! All processes use Zenoh's blocking API from plain threads: callbacks forward
//! samples into one bounded inbox per process, and the process's own thread
//! owns its machine. A callback never blocks: when the inbox is full (a flood)
//! the event is counted and dropped, so memory stays bounded and no Zenoh
//! thread waits on us; a genuine message lost that way makes the run fail on
//! its step timeout, never hang.
//!
//! One exception, for speed: a lockstep agent process (not resuming, so with
//! no catch-up to wait for) handles its data on the Zenoh thread that
//! delivers it ([`inbox::Inline`]): decode, machine, control, publish, with
//! no wake-up of its own thread, which keeps timeouts and presence. When
//! its state is busy the message goes through the inbox as before, and
//! nothing is handled inline while a message waits there, so the order holds.

use crate::codec::{self, WireMessage};
use crate::keys::{self, Process, RunId, Topic};
use crate::output::{self, DropCounters};
use crate::session::{self, SessionError, ZenohError, ZenohOptions};
use formation_core::engine::EngineError;
use formation_core::messages::{Clock, JoinRequest, SetupReply, Timing};
use formation_core::network::{Link, NetworkSpec};
use formation_core::protocol::{Failure, Machine, Timeouts, Verdict};
use impair::Injector;
use inbox::{Event, Inbound, Inbox, InboxSender};
use std::collections::BTreeSet;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};
use zenoh::pubsub::Publisher;
use zenoh::sample::{Locality, SampleKind};
use zenoh::{Session, Wait};

mod agent;
mod impair;
mod inbox;
mod leader;
mod plant;

pub use agent::{checkpoint_path, run_agent, run_agent_with, run_agents, run_joining_agent};
pub use leader::run_leader;
pub use plant::{run_plant, PlantOutcome};

/// Options shared by every process of a run.
#[derive(Debug, Clone)]
pub struct NodeOptions {
    /// How to reach the others.
    pub zenoh: ZenohOptions,
    /// Run id (the second chunk of every key).
    pub run: RunId,
    /// How long the startup barrier waits for the other processes.
    pub startup_timeout: Duration,
    /// How long the plant waits for one step's controls and broadcast.
    pub step_timeout: Duration,
    /// Restarts (see docs/design.md): for the plant, how long to hold the
    /// step for a process that left (`None`: a death ends the run); for an
    /// agent, where to write its checkpoints and whether to resume from them.
    pub restart: RestartOptions,
    /// The plant: how the run keeps time (the other processes follow the
    /// plant's, sent at their join).
    pub clock: Clock,
    /// The plant in real time: the share of ticks that may start more than a
    /// period late before the run counts as not held (`--overrun-limit`).
    pub overrun_limit: f64,
    /// The plant in real time: how its tick thread is scheduled
    /// (`--rt-priority`, `--cpu`).
    pub tick: TickThread,
}

/// How the real-time plant's tick thread runs: under SCHED_FIFO at
/// `rt_priority` with the process's memory locked (no page fault inside a
/// tick), pinned to CPU `cpu`, and spinning the last `spin` before each
/// tick instead of sleeping. The defaults change nothing.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TickThread {
    /// SCHED_FIFO priority, 1 to 99.
    pub rt_priority: Option<u8>,
    /// The CPU (0-based) the thread runs on.
    pub cpu: Option<usize>,
    /// Sleep until this long before each tick, spin the rest (`--spin`;
    /// docs/realtime.md measures what it buys and costs).
    pub spin: Option<Duration>,
}

impl TickThread {
    /// Whether anything is asked.
    pub fn any(&self) -> bool {
        self.rt_priority.is_some() || self.cpu.is_some() || self.spin.is_some()
    }

    /// What it asks, as `summary.json` says it.
    pub fn scheduling(&self) -> formation_output::TickScheduling {
        formation_output::TickScheduling {
            rt_priority: self.rt_priority,
            cpu: self.cpu,
            spin_us: self.spin.map(|s| s.as_micros() as u64),
        }
    }

    /// Whether this process may run a thread so, or why not: applies it to a
    /// scratch thread, then unlocks the process's memory again (the lock is
    /// the process's, not the thread's).
    pub fn check(&self) -> Result<(), String> {
        std::thread::scope(|s| s.spawn(|| self.apply()).join()).map_err(|_| "the check panicked".to_string())??;
        #[cfg(target_os = "linux")]
        if self.rt_priority.is_some() {
            if let Err(e) = nix::sys::mman::munlockall() {
                tracing::warn!("the process's memory stays locked: {e}");
            }
        }
        Ok(())
    }

    /// How long before each tick the thread stops sleeping (zero: it sleeps to the tick).
    pub fn spin(&self) -> Duration {
        self.spin.unwrap_or(Duration::ZERO)
    }

    /// The flags that ask for it again (a launch's plant command line).
    pub fn args(&self) -> Vec<String> {
        let mut v = Vec::new();
        if let Some(p) = self.rt_priority {
            v.extend(["--rt-priority".to_string(), p.to_string()]);
        }
        if let Some(c) = self.cpu {
            v.extend(["--cpu".to_string(), c.to_string()]);
        }
        if let Some(s) = self.spin {
            v.extend(["--spin".to_string(), s.as_micros().to_string()]);
        }
        v
    }

    /// The calling thread's scheduling before [`TickThread::apply`], for
    /// the threads the tick thread starts to go back to.
    pub fn unticked(&self) -> Unticked {
        Unticked {
            tick: *self,
            #[cfg(target_os = "linux")]
            cpus: nix::sched::sched_getaffinity(nix::unistd::Pid::from_raw(0)).ok(),
        }
    }

    /// Applies it to the calling thread and locks the process's memory;
    /// what was done (for the log), or why it cannot be, naming the flag
    /// and what the process lacks.
    pub fn apply(&self) -> Result<Vec<String>, String> {
        let mut done = self.apply_to_thread()?;
        #[cfg(target_os = "linux")]
        if let Some(p) = self.rt_priority {
            use nix::sys::mman::{mlockall, MlockAllFlags};
            mlockall(MlockAllFlags::MCL_CURRENT | MlockAllFlags::MCL_FUTURE).map_err(|e| {
                format!(
                    "--rt-priority {p}: the process's memory cannot be locked ({e}): it needs CAP_IPC_LOCK or an \
                     RLIMIT_MEMLOCK above its size (`ulimit -l`)"
                )
            })?;
            if let Some(last) = done.last_mut() {
                last.push_str(", memory locked");
            }
        }
        Ok(done)
    }

    /// [`TickThread::apply`] without the memory lock: the calling thread's
    /// CPU and policy only.
    pub fn apply_to_thread(&self) -> Result<Vec<String>, String> {
        let mut done = Vec::new();
        #[cfg(target_os = "linux")]
        {
            use thread_priority::unix::{
                set_thread_priority_and_policy, thread_native_id, RealtimeThreadSchedulePolicy, ThreadSchedulePolicy,
            };
            use thread_priority::{ThreadPriority, ThreadPriorityValue};
            if let Some(cpu) = self.cpu {
                let mut set = nix::sched::CpuSet::new();
                set.set(cpu).map_err(|e| format!("--cpu {cpu}: no such CPU ({e})"))?;
                nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(0), &set)
                    .map_err(|e| format!("--cpu {cpu}: this machine does not let the thread run there ({e})"))?;
                done.push(format!("pinned to CPU {cpu}"));
            }
            if let Some(p) = self.rt_priority {
                let value = ThreadPriorityValue::try_from(p).map_err(|e| format!("--rt-priority {p}: {e}"))?;
                let policy = ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo);
                set_thread_priority_and_policy(thread_native_id(), ThreadPriority::Crossplatform(value), policy)
                    .map_err(|e| {
                        let e = match e {
                            thread_priority::Error::OS(code) => nix::errno::Errno::from_raw(code).desc().to_string(),
                            other => other.to_string(),
                        };
                        format!(
                            "--rt-priority {p}: this process may not use SCHED_FIFO ({e}): it needs CAP_SYS_NICE \
                             (root, or `setcap cap_sys_nice+ep` on the binary) or an RLIMIT_RTPRIO of at least {p} \
                             (`ulimit -r`, /etc/security/limits.conf); docs/realtime.md"
                        )
                    })?;
                done.push(format!("SCHED_FIFO priority {p}"));
            }
        }
        #[cfg(not(target_os = "linux"))]
        if self.rt_priority.is_some() || self.cpu.is_some() {
            return Err("--rt-priority and --cpu are for Linux".into());
        }
        Ok(done)
    }
}

/// A thread's scheduling before [`TickThread::apply`]. Threads inherit
/// their creator's policy and CPUs (Zenoh's, started after it, run as the
/// tick thread does); a helper of the tick's that does not decide a
/// control (the plant's recording) goes back to this with
/// [`Unticked::restore`], so that it is neither on the tick's CPU nor at
/// its SCHED_FIFO priority, where it would hold a tick up until it blocks.
#[derive(Debug, Clone)]
pub struct Unticked {
    tick: TickThread,
    #[cfg(target_os = "linux")]
    cpus: Option<nix::sched::CpuSet>,
}

impl Unticked {
    /// Puts the calling thread back (normal policy at nice 0, the CPUs
    /// from before); what cannot be is logged, and the thread runs on.
    pub fn restore(&self) {
        #[cfg(target_os = "linux")]
        {
            use thread_priority::unix::{
                set_thread_priority_and_policy, thread_native_id, NormalThreadSchedulePolicy, ThreadSchedulePolicy,
            };
            if let (Some(_), Some(cpus)) = (self.tick.cpu, &self.cpus) {
                if let Err(e) = nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(0), cpus) {
                    tracing::warn!("a helper of the tick thread stays on its CPU: {e}");
                }
            }
            if self.tick.rt_priority.is_some() {
                let normal = ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Other);
                let nice_0 = thread_priority::ThreadPriority::Os(Default::default());
                if let Err(e) = set_thread_priority_and_policy(thread_native_id(), nice_0, normal) {
                    tracing::warn!("a helper of the tick thread stays under SCHED_FIFO: {e}");
                }
            }
        }
    }
}

/// What a process does about restarts.
#[derive(Debug, Clone, Default)]
pub struct RestartOptions {
    /// Plant: hold the step up to this long for a process that left.
    pub rejoin: Option<Duration>,
    /// Agent: write a checkpoint every [`formation_core::protocol::CHECKPOINT_EVERY`] steps here.
    pub checkpoint_dir: Option<std::path::PathBuf>,
    /// Agent or leader: this is a restart into a running run.
    pub resume: bool,
    /// Plant: an agent whose process dies is removed at the next step, and
    /// the run goes on without it (`--on-loss continue`).
    pub continue_on_loss: bool,
}

impl NodeOptions {
    fn timeouts(&self) -> Timeouts {
        Timeouts { startup: self.startup_timeout, step: self.step_timeout }
    }
}

/// Why a process stopped.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    /// Zenoh configuration or open failed.
    #[error(transparent)]
    Session(#[from] SessionError),
    /// A Zenoh call failed.
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
    /// The protocol stopped the run: a process left, or a deadline passed.
    #[error(transparent)]
    Protocol(#[from] Failure),
    /// A deadline passed while the inbox overflowed: a flood.
    #[error("{failure} ({overflow} messages were dropped on a full inbox: a flood)")]
    Flooded {
        /// What the protocol saw.
        failure: Failure,
        /// Messages dropped on the full inbox.
        overflow: u64,
    },
    /// The plant refused to let this process join.
    #[error("{process} of run {run:?}: refused by the plant: {reason}")]
    Refused {
        /// The process we tried to be.
        process: Process,
        /// The run.
        run: String,
        /// The plant's reason.
        reason: String,
    },
    /// The running plant refused to add this agent (`agent --join`).
    #[error("a new agent of run {run:?}: the plant refused the join: {reason}")]
    JoinRefused {
        /// The run.
        run: String,
        /// The plant's reason.
        reason: String,
    },
    /// Another process already runs as this one.
    #[error("{process} of run {run:?} is already running (its liveliness token is live)")]
    AlreadyRunning {
        /// The process.
        process: Process,
        /// The run.
        run: String,
    },
    /// The configuration the plant sent disagrees with the local scenario file.
    #[error("{process}: the plant's configuration differs from the scenario file's ({what}); run the plant and this process with the same scenario and --horizon, or start this process without a scenario")]
    SetupMismatch {
        /// The process.
        process: Process,
        /// What differs.
        what: &'static str,
    },
    /// The plant sent a reply that is not this process's setup.
    #[error("{process}: the plant's setup reply is unusable: {reason}")]
    BadSetup {
        /// The process.
        process: Process,
        /// Why.
        reason: String,
    },
    /// Messages that only a forger sends reached this process: the run's
    /// inputs may have been tampered with (what was used is in the counts).
    #[error("{process}: run compromised: {} forged message(s) (conflicting {}, wrong step {}, mismatched id {}, wrong sender {}, impostor {}) on {}", counts.compromising(), counts.conflicting, counts.wrong_step, counts.mismatched_id, counts.wrong_sender, counts.impostor, keys.join(", "))]
    Compromised {
        /// The process that saw them.
        process: Process,
        /// Its counters.
        counts: DropCounters,
        /// Keys they came on (at most a few).
        keys: Vec<String>,
    },
    /// A real-time run whose plant could not keep to the wall clock.
    #[error("real time not held: the plant's own ticks were late: {overrun} of {ticks} ticks started more than one control period late, more than --overrun-limit {limit} allows (tick lateness p99 {:.3} ms; the slowest input: {slowest}{}); use a longer control period or a less loaded machine", p99 * 1e3, steal.map_or_else(String::new, steal_said))]
    ScheduleNotHeld {
        /// The share of the machine's CPU time the hypervisor took over the
        /// ticking, where known.
        steal: Option<f64>,
        /// The input with the largest p99 age, said.
        slowest: String,
        /// Ticks more than a period late.
        overrun: u64,
        /// Ticks done.
        ticks: u64,
        /// The share of ticks allowed to overrun.
        limit: f64,
        /// 99th percentile of the tick lateness, s.
        p99: f64,
    },
    /// A real-time run in which no control of some agents ever reached the plant.
    #[error("real time: no control of agent(s) {agents:?} reached the plant in {ticks} ticks (u = 0 held throughout)")]
    NoControl {
        /// The agents, 1-based.
        agents: Vec<u32>,
        /// Ticks done.
        ticks: u64,
    },
    /// A checkpoint could not be read or written, or does not fit.
    #[error("{path}: checkpoint: {reason}")]
    Checkpoint {
        /// The checkpoint file.
        path: std::path::PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// `--rt-priority` or `--cpu` cannot be served (the reason names the flag).
    #[error("plant: {0}")]
    TickThread(String),
    /// Handling a message panicked on Zenoh's thread (a bug): the process
    /// stops rather than go on with a state it cannot trust.
    #[error("{process}: a message handler panicked (a bug; see the log above)")]
    HandlerPanicked {
        /// The process (its first agent).
        process: Process,
    },
    /// The core refused a step.
    #[error(transparent)]
    Engine(#[from] EngineError),
    /// Writing results failed.
    #[error(transparent)]
    Output(#[from] output::OutputError),
}

fn zerr(e: impl std::fmt::Display) -> NodeError {
    NodeError::Zenoh(session::zerr(e))
}

/// Logs a message the machine did not use, with its key: the first few of
/// each process and then every 1000th, so a flood cannot drown the log (the
/// machine's counters count all). Forgeries are errors: they leave the run's
/// integrity compromised.
fn log_verdict(drops: &DropCounters, key: &str, verdict: Verdict) {
    match verdict {
        // Held: decided later, and noted then.
        Verdict::Accepted | Verdict::Held => {}
        v if v.compromising() => {
            let n = drops.compromising();
            if n <= 20 || n % 1000 == 0 {
                tracing::error!(key, forged_so_far = n, "{verdict}");
            }
        }
        _ => {
            let n = drops.total();
            if n <= 20 || n % 1000 == 0 {
                tracing::warn!(key, dropped_so_far = n, "dropped: {verdict}");
            }
        }
    }
}

/// Time since the process started: the `now` its machine is fed.
#[derive(Debug, Clone, Copy)]
struct ProcessClock(Instant);

impl ProcessClock {
    fn start() -> Self {
        Self(Instant::now())
    }

    fn now(&self) -> Duration {
        self.0.elapsed()
    }
}

/// How the end of a real-time tick's wait is spent ([`Node::wait_spinning`]).
#[derive(Debug, Clone, Copy, Default)]
struct Spin {
    /// Awake and spinning this long before the deadline (zero: asleep to it).
    margin: Duration,
    /// Spin with `sched_yield`: under SCHED_FIFO a busy loop would keep
    /// Zenoh's threads of the same priority (they inherit the tick
    /// thread's) off its CPU, so a control arriving in the margin would
    /// wait for the tick; a normal thread only spins (a yield would hand
    /// the CPU to another process for its slice).
    yields: bool,
}

impl Spin {
    /// Asleep to the deadline.
    const NONE: Spin = Spin { margin: Duration::ZERO, yields: false };
}

/// What waiting for the next event gave.
enum Wake {
    Event(Event),
    /// The machine's deadline passed.
    Deadline,
}

/// How many keys of forged messages a process names in its account.
const SUSPICIOUS_KEYS: usize = 16;

/// What a process sends and judges messages with: its session, its sender
/// attachment, its clock, the keys forgeries came on and the sessions it
/// trusts. Cheap to clone and `Send`, so Zenoh's callback thread can hold
/// one (agent processes handle their data there in lockstep).
#[derive(Clone)]
struct Wire {
    session: Session,
    /// This session's Zenoh id as the attachment's bytes, built once (a
    /// clone shares them).
    attachment: zenoh::bytes::ZBytes,
    clock: ProcessClock,
    /// Keys on which forged messages arrived (the first few).
    suspicious: Arc<Mutex<BTreeSet<String>>>,
    /// The sessions whose data goes in the inbox's trusted lane.
    trusted: inbox::Trusted,
    run: RunId,
    /// Real time: every put carries a timestamp, for input ages.
    stamped: bool,
}

/// An open session with its inbox; keeps subscribers alive. Dereferences
/// to its [`Wire`] (`node.put`, `node.note`, `node.clock`).
struct Node {
    wire: Wire,
    /// This session's Zenoh id: attached to every message it publishes.
    zid: String,
    events: Inbox,
    tx: InboxSender,
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    queryables: Vec<zenoh::query::Queryable<()>>,
}

impl std::ops::Deref for Node {
    type Target = Wire;
    fn deref(&self) -> &Wire {
        &self.wire
    }
}

impl std::ops::DerefMut for Node {
    fn deref_mut(&mut self) -> &mut Wire {
        &mut self.wire
    }
}

impl Node {
    fn open(opts: &NodeOptions) -> Result<Self, NodeError> {
        let z = &opts.zenoh;
        let clock = ProcessClock::start();
        let session = z.open()?;
        let zid = session.info().zid().wait().to_string();
        tracing::info!(run = %opts.run, zid, mode = %z.mode, listen = ?z.listen, connect = ?z.connect, "zenoh session open");
        let (tx, events) = Inbox::new();
        let wire = Wire {
            session,
            attachment: zenoh::bytes::ZBytes::from(zid.as_bytes().to_vec()),
            clock,
            suspicious: Arc::default(),
            trusted: events.trusted(),
            run: opts.run.clone(),
            stamped: false,
        };
        Ok(Self { wire, zid, events, tx, subscribers: Vec::new(), queryables: Vec::new() })
    }

    /// The keys forged messages came on (the first few).
    fn suspicious_keys(&self) -> Vec<String> {
        self.suspicious.lock().map(|k| k.iter().cloned().collect()).unwrap_or_default()
    }

    /// `Err(Compromised)` when this process saw forged messages.
    fn integrity(&self, process: Process, counts: &DropCounters) -> Result<(), NodeError> {
        if counts.compromising() == 0 {
            return Ok(());
        }
        Err(NodeError::Compromised { process, counts: counts.clone(), keys: self.suspicious_keys() })
    }
}

impl Wire {
    /// Publishes `msg`, with this session's id attached.
    fn put<M: WireMessage>(&self, publisher: &Publisher<'_>, msg: &M) -> Result<(), NodeError> {
        self.put_encoded(publisher, codec::encode(msg))
    }

    /// Publishes a payload encoded already, with our sender attachment.
    fn put_encoded(&self, publisher: &Publisher<'_>, payload: Vec<u8>) -> Result<(), NodeError> {
        let put = publisher.put(payload).attachment(self.attachment.clone());
        let put = if self.stamped { put.timestamp(self.session.new_timestamp()) } else { put };
        put.wait().map_err(zerr)
    }

    /// Logs a verdict and remembers the key of a forgery.
    fn note(&self, drops: &DropCounters, key: &str, verdict: Verdict) {
        if verdict.compromising() {
            if let Ok(mut keys) = self.suspicious.lock() {
                if keys.len() < SUSPICIOUS_KEYS {
                    keys.insert(key.to_string());
                }
            }
        }
        log_verdict(drops, key, verdict);
    }

    /// From now on, data from session `zid` goes in the trusted lane.
    fn trust(&self, zid: &str) {
        if let Ok(mut t) = self.trusted.write() {
            t.insert(zid.to_string());
        }
    }
}

impl Node {
    /// Subscribes to `key`, forwarding samples of our run's topics.
    fn subscribe(&mut self, key: &str) -> Result<(), NodeError> {
        self.subscribe_from(key, Locality::Any)
    }

    /// Subscribes to `key` for what other sessions publish there only: the
    /// plant's watch on its own keys, which would otherwise wake it for
    /// every one of its own puts.
    fn watch_others(&mut self, key: &str) -> Result<(), NodeError> {
        self.subscribe_from(key, Locality::Remote)
    }

    fn subscribe_from(&mut self, key: &str, origin: Locality) -> Result<(), NodeError> {
        let tx = self.tx.clone();
        let run = self.run.clone();
        let sub = self
            .session
            .declare_subscriber(key)
            .allowed_origin(origin)
            .callback(move |sample| {
                let Some(topic) = keys::parse_in(sample.key_expr().as_str(), &run) else { return };
                let key = sample.key_expr().as_str().to_string();
                let sender = sample.attachment().map(|a| String::from_utf8_lossy(&a.to_bytes()).into_owned());
                let msg = Inbound {
                    key,
                    encoding: sample.encoding().to_string(),
                    payload: sample.payload().clone(),
                    sender,
                    stamp: sample.timestamp().map(|t| t.get_time().to_system_time()),
                };
                let event = Event::Data { topic, msg, trusted: false };
                tx.deliver(event);
            })
            .wait()
            .map_err(zerr)?;
        self.subscribers.push(sub);
        Ok(())
    }

    /// Watches liveliness tokens under `alive/**` of our run (with history).
    fn watch_alive(&mut self) -> Result<(), NodeError> {
        let tx = self.tx.clone();
        let sub = self
            .session
            .liveliness()
            .declare_subscriber(keys::alive_all(&self.run))
            .history(true)
            .callback(move |sample| {
                if let Some((_, Topic::Alive(process))) = keys::parse(sample.key_expr().as_str()) {
                    let present = sample.kind() == SampleKind::Put;
                    tx.deliver(Event::Alive { process, present });
                }
            })
            .wait()
            .map_err(zerr)?;
        self.subscribers.push(sub);
        Ok(())
    }

    /// Serves `setup/**` of our run: join requests go to the process's thread.
    fn serve_setup(&mut self) -> Result<(), NodeError> {
        let tx = self.tx.clone();
        let run = self.run.clone();
        let queryable = self
            .session
            .declare_queryable(keys::setup_all(&self.run))
            .callback(move |query| {
                if let Some((r, Topic::Setup(process))) = keys::parse(query.key_expr().as_str()) {
                    if r == run {
                        tx.deliver(Event::Join { process, query });
                    }
                }
            })
            .wait()
            .map_err(zerr)?;
        self.queryables.push(queryable);
        Ok(())
    }

    /// Serves `plant/event` of our run: an operator's event request goes
    /// to the plant's thread.
    fn serve_events(&mut self) -> Result<(), NodeError> {
        let tx = self.tx.clone();
        let queryable = self
            .session
            .declare_queryable(keys::plant_event(&self.run))
            .callback(move |query| tx.deliver(Event::Operator { query }))
            .wait()
            .map_err(zerr)?;
        self.queryables.push(queryable);
        Ok(())
    }

    fn publisher<M: WireMessage>(&self, key: String) -> Result<Publisher<'static>, NodeError> {
        publisher::<M>(&self.session, key)
    }

    /// A publisher of the run's data (states, broadcast, controls): in real
    /// time one that drops on congestion rather than block.
    fn data_publisher<M: WireMessage>(&self, key: String, realtime: bool) -> Result<Publisher<'static>, NodeError> {
        if realtime {
            Ok(session::realtime_publisher(&self.session, key, codec::zenoh_encoding::<M>())?)
        } else {
            self.publisher::<M>(key)
        }
    }

    fn token(&self, process: Process) -> Result<zenoh::liveliness::LivelinessToken, NodeError> {
        self.session.liveliness().declare_token(keys::alive(&self.run, process)).wait().map_err(zerr)
    }

    /// Fails when `process` already has a live token in our run.
    fn refuse_if_running(&self, process: Process) -> Result<(), NodeError> {
        let replies = self
            .session
            .liveliness()
            .get(keys::alive(&self.run, process))
            .timeout(Duration::from_millis(500))
            .wait()
            .map_err(zerr)?;
        if replies.recv().is_ok_and(|r| r.result().is_ok()) {
            return Err(NodeError::AlreadyRunning { process, run: self.run.to_string() });
        }
        Ok(())
    }

    /// Waits for the next event, or for `deadline` (the machine's).
    fn wait(&self, deadline: Option<Duration>) -> Wake {
        // Without a deadline (a finished machine) wait in long slices.
        let left = deadline.map_or(Duration::from_secs(3600), |d| d.saturating_sub(self.clock.now()));
        match self.events.recv_timeout(left) {
            Ok(e) => Wake::Event(e),
            Err(_) => Wake::Deadline,
        }
    }

    /// [`Node::wait`] that sleeps only until `spin.margin` before
    /// `deadline` and spins the rest, looking at the inbox without
    /// blocking: a timed wake-up comes as late as the scheduler makes it, a
    /// thread already running sees its instant at once. A zero margin:
    /// [`Node::wait`].
    fn wait_spinning(&self, deadline: Option<Duration>, spin: Spin) -> Wake {
        let Some(until) = deadline.filter(|_| !spin.margin.is_zero()) else { return self.wait(deadline) };
        let left = until.saturating_sub(self.clock.now());
        if left > spin.margin {
            if let Ok(e) = self.events.recv_timeout(left - spin.margin) {
                return Wake::Event(e);
            }
        }
        loop {
            if let Some(e) = self.events.try_recv() {
                return Wake::Event(e);
            }
            if self.clock.now() >= until {
                return Wake::Deadline;
            }
            if spin.yields {
                std::thread::yield_now();
            } else {
                std::hint::spin_loop();
            }
        }
    }

    /// [`Node::wait_spinning`] through the `[network]` injection of a
    /// real-time run: the data messages `link_of` names a link instance for
    /// are dropped or held back by `injector`'s draws, and come out when
    /// due. `spin` applies to `deadline` only (a held message's release is
    /// not a tick).
    fn wait_through(
        &self,
        deadline: Option<Duration>,
        spin: Spin,
        injector: Option<&mut Injector>,
        link_of: impl Fn(&Topic) -> Option<(Link, u64)>,
    ) -> Wake {
        let Some(injector) = injector else { return self.wait_spinning(deadline, spin) };
        loop {
            let now = self.clock.now();
            if let Some(e) = injector.pop_due(now) {
                return Wake::Event(e);
            }
            let next = injector.next_due();
            let until = [deadline, next].into_iter().flatten().min();
            let spin = if next.is_some_and(|n| deadline.is_none_or(|d| n < d)) { Spin::NONE } else { spin };
            match self.wait_spinning(until, spin) {
                Wake::Deadline if deadline.is_some_and(|d| self.clock.now() >= d) => return Wake::Deadline,
                Wake::Deadline => {}
                Wake::Event(e) => {
                    let link = match &e {
                        Event::Data { topic, .. } => link_of(topic),
                        _ => None,
                    };
                    match link {
                        Some((link, instance)) => {
                            if let Some(e) = injector.admit(link, instance, e, self.clock.now()) {
                                return Wake::Event(e);
                            }
                        }
                        None => return Wake::Event(e),
                    }
                }
            }
        }
    }

    /// Queries the plant at `key` with `request` (a `Q`) until a reply
    /// `answer` takes (`Some`: the result; `None`: a reply it cannot use,
    /// logged) or `startup` passes (the plant may start after us).
    fn ask_plant<Q: WireMessage, T>(
        &self,
        key: &str,
        request: &Q,
        startup: Duration,
        mut answer: impl FnMut(&str, &[u8]) -> Option<Result<T, NodeError>>,
    ) -> Result<T, NodeError> {
        let payload = codec::encode(request);
        let until = self.clock.now() + startup;
        loop {
            let replies = self
                .session
                .get(key)
                .payload(payload.clone())
                .encoding(codec::zenoh_encoding::<Q>())
                .timeout(Duration::from_secs(2))
                .wait()
                .map_err(zerr)?;
            while let Ok(reply) = replies.recv() {
                match reply.result() {
                    Ok(sample) => {
                        let bytes = sample.payload().to_bytes();
                        if let Some(result) = answer(&sample.encoding().to_string(), &bytes) {
                            return result;
                        }
                    }
                    Err(e) => tracing::warn!(key, "query: error reply: {e:?}"),
                }
            }
            if self.clock.now() >= until {
                return Err(Failure::Startup { missing: vec![Process::Plant], waited: startup }.into());
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Asks the running plant to add an agent (`event`: a `join` event's
    /// table, TOML) at its next step, until it answers or `startup` passes:
    /// the step and the event as applied (JSON, as `summary.json` lists it).
    fn request_join(&self, event: &str, startup: Duration) -> Result<(u64, String), NodeError> {
        use formation_core::messages::{EventReply, EventRequest};
        let key = keys::plant_event(&self.run);
        tracing::info!(key, "agent: asking the plant to join its run");
        let request = EventRequest { event: event.to_string() };
        self.ask_plant(&key, &request, startup, |encoding, payload| {
            match codec::decode_checked::<EventReply>(encoding, payload) {
                Ok(reply) => Some(
                    reply
                        .into_result()
                        .map_err(|reason| NodeError::JoinRefused { run: self.run.as_str().to_string(), reason }),
                ),
                Err(e) => {
                    tracing::warn!("join: a reply that does not decode: {e}");
                    None
                }
            }
        })
    }

    /// Asks the plant for `process`'s configuration until it answers or the
    /// startup timeout passes (the plant may start after us).
    fn join(&self, process: Process, startup: Duration, resume_from: Option<u64>) -> Result<SetupReply, NodeError> {
        let key = keys::setup(&self.run, process);
        tracing::info!(key, "{process}: asking the plant for its configuration");
        let request = JoinRequest { claimant: self.zid.clone(), resume_from };
        self.ask_plant(&key, &request, startup, |encoding, payload| {
            Some(
                codec::decode_checked::<SetupReply>(encoding, payload)
                    .map_err(|e| NodeError::BadSetup { process, reason: e.to_string() }),
            )
        })
    }

    fn close(self) {
        drop(self.subscribers);
        drop(self.queryables);
        if let Err(e) = self.wire.session.close().wait() {
            tracing::warn!("closing the zenoh session: {e}");
        }
    }
}

/// A publisher of `M` (the one QoS of [`session::publisher`], `M`'s encoding).
fn publisher<M: WireMessage>(session: &Session, key: String) -> Result<Publisher<'static>, NodeError> {
    Ok(session::publisher(session, key, codec::zenoh_encoding::<M>())?)
}

/// Decodes a payload, checking its encoding string; `None` when it does not
/// decode (the caller hands that to its machine as malformed).
fn decode<M: WireMessage>(key: &str, encoding: &str, payload: &[u8]) -> Option<M> {
    match codec::decode_checked::<M>(encoding, payload) {
        Ok(m) => Some(m),
        Err(e) => {
            tracing::debug!(key, "undecodable: {e}");
            None
        }
    }
}

/// Decodes a payload of type `M` and hands it, with its sender, to
/// `machine` (or reports it malformed), noting the verdict.
fn feed<X: Machine, M: WireMessage>(
    node: &Wire,
    machine: &mut X,
    m: &Inbound,
    handle: impl FnOnce(&mut X, Option<&str>, &M) -> Verdict,
) {
    let verdict = match decode::<M>(&m.key, &m.encoding, &m.bytes()) {
        Some(msg) => handle(machine, m.sender.as_deref(), &msg),
        None => machine.handle_malformed(),
    };
    node.note(machine.counters(), &m.key, verdict);
}

/// A protocol failure, with the flood that may explain it.
fn failure(f: Failure, node: &Node) -> NodeError {
    failure_with(f, node.events.overflow())
}

/// [`failure`], with `overflow` the inbox's drops so far.
fn failure_with(f: Failure, overflow: u64) -> NodeError {
    match f {
        Failure::StepTimeout { .. } | Failure::PlantSilent { .. } if overflow > 0 => {
            NodeError::Flooded { failure: f, overflow }
        }
        f => NodeError::Protocol(f),
    }
}

/// A process's state once it runs, as [`run_inline`] drives it.
trait Driven: Send + 'static {
    /// Handles one event and publishes what it produced; whether the
    /// process's work is done.
    fn handle_and_publish(&mut self, event: Event) -> Result<bool, NodeError>;
    /// The earliest deadline of its machines.
    fn deadline(&self) -> Option<Duration>;
    /// The machines' step deadlines at `now`.
    fn handle_timeouts(&mut self, now: Duration) -> Result<(), Failure>;
}

/// The state behind the lock that the Zenoh thread (inline) and the
/// process's thread (timeouts, presence, whatever found it busy) share.
struct Shared<D> {
    state: D,
    /// Set once the state finished or failed, on either side; nothing is
    /// handled after it.
    end: Option<Result<(), NodeError>>,
    /// The deadline the process's thread sleeps until: an inline handling
    /// that brings the state's deadline earlier wakes it.
    sleeps_until: Option<Duration>,
}

/// [`inbox::Inline`] for a [`Driven`] state: an event and what it
/// produces, handled and published from the delivering thread.
struct InlineState<D> {
    shared: Mutex<Shared<D>>,
    wake: InboxSender,
    process: Process,
}

impl<D: Driven> inbox::Inline for InlineState<D> {
    fn try_handle(&self, event: Event) -> Option<Event> {
        // Busy (the process's thread has it, or this thread itself does: a
        // callback run from inside a Zenoh call) or over: the inbox takes it.
        let Ok(mut s) = self.shared.try_lock() else { return Some(event) };
        if s.end.is_some() {
            return Some(event);
        }
        // A panic must not unwind into Zenoh's receive task: it ends the state.
        let handled = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| s.state.handle_and_publish(event)));
        match handled {
            Ok(Ok(false)) => {
                let sooner = s.state.deadline().is_some_and(|d| s.sleeps_until.is_none_or(|w| d < w));
                if sooner {
                    self.wake.wake();
                }
            }
            Ok(Ok(true)) => {
                s.end = Some(Ok(()));
                self.wake.wake();
            }
            Ok(Err(e)) => {
                s.end = Some(Err(e));
                self.wake.wake();
            }
            Err(_) => {
                s.end = Some(Err(NodeError::HandlerPanicked { process: self.process }));
                self.wake.wake();
            }
        }
        None
    }
}

/// Runs `state` with its data handled inline (on the Zenoh thread that
/// delivers it) until it is done, fails or times out; what comes through
/// the inbox (presence, and data that found the state busy) is handled
/// here, in order. Returns the state, done.
fn run_inline<D: Driven>(node: &Node, state: D, process: Process) -> Result<D, NodeError> {
    drive_inline(&node.events, node.tx.clone(), node.clock, state, process)
}

/// [`run_inline`] on an inbox, the sender that wakes it and a clock: the
/// lock the delivering threads and this one share, and the wake-ups that
/// make this one look again (an inline handling that ended the state, or
/// brought its deadline before the one this thread sleeps until).
fn drive_inline<D: Driven>(
    events: &Inbox,
    wake: InboxSender,
    clock: ProcessClock,
    state: D,
    process: Process,
) -> Result<D, NodeError> {
    let panicked = || NodeError::HandlerPanicked { process };
    let shared = Mutex::new(Shared { state, end: None, sleeps_until: None });
    let inline = Arc::new(InlineState { shared, wake, process });
    events.set_inline(Some(inline.clone()));
    let lock = || inline.shared.lock().map_err(|_| panicked());
    let result = (|| loop {
        let deadline = {
            let mut s = lock()?;
            if let Some(end) = s.end.take() {
                return end;
            }
            s.sleeps_until = s.state.deadline();
            s.sleeps_until
        };
        let left = deadline.map_or(Duration::from_secs(3600), |d| d.saturating_sub(clock.now()));
        let event = events.recv_held(left);
        let mut s = lock()?;
        if let Ok(e) = &event {
            events.release(e);
        }
        // Ended while this thread slept: nothing more is handled.
        if s.end.is_some() {
            continue;
        }
        // Whatever ends the state here ends it under the lock, so no
        // inline handling follows it.
        let outcome = match event {
            Err(_) => {
                s.state.handle_timeouts(clock.now()).map(|()| false).map_err(|f| failure_with(f, events.overflow()))
            }
            Ok(Event::Wake) => Ok(false),
            Ok(event) => s.state.handle_and_publish(event),
        };
        match outcome {
            Ok(false) => {}
            Ok(true) => s.end = Some(Ok(())),
            Err(e) => s.end = Some(Err(e)),
        }
    })();
    // The callbacks hand everything to the inbox again (and, once a
    // handling in progress is over, hold no reference to the state).
    events.set_inline(None);
    result?;
    let inline = Arc::try_unwrap(inline).map_err(|_| panicked())?;
    Ok(inline.shared.into_inner().map_err(|_| panicked())?.state)
}

/// Where a leader or agent gets its configuration.
#[derive(Debug, Clone)]
pub enum SetupSource<T> {
    /// From the plant only (no scenario file on this host).
    Plant,
    /// From a local scenario file, checked against the plant's.
    Local(T),
}

/// Joins as `process`, returning the plant's setup checked against `local`
/// (`pick` takes this process's setup out of the reply); from then on the
/// plant's session is the only one whose states this process takes.
fn joined<T: PartialEq>(
    node: &Node,
    process: Process,
    opts: &NodeOptions,
    local: &SetupSource<T>,
    resume_from: Option<u64>,
    pick: impl Fn(SetupReply) -> Option<(String, T, Timing)>,
) -> Result<(String, T, Timing), NodeError> {
    let run = node.run.to_string();
    let reply = node.join(process, opts.startup_timeout, resume_from)?;
    if let SetupReply::Refused(reason) = reply {
        return Err(NodeError::Refused { process, run, reason });
    }
    let (plant, setup, timing) =
        pick(reply).ok_or_else(|| NodeError::BadSetup { process, reason: "a setup for another process".into() })?;
    if let SetupSource::Local(mine) = local {
        if mine != &setup {
            return Err(NodeError::SetupMismatch { process, what: "configuration or horizon" });
        }
    }
    node.trust(&plant);
    Ok((plant, setup, timing))
}

/// Waits for the plant's token to go (it leaves after writing results), up to `timeout`.
fn linger_until_plant_leaves(node: &Node, timeout: Duration) {
    let deadline = Instant::now() + timeout;
    while let Ok(e) = node.events.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
        if let Event::Alive { process: Process::Plant, present: false } = e {
            return;
        }
    }
}

/// Seconds from `stamp` (a publication, on the sender's clock) to `now` (on
/// ours); 0 when the clocks disagree the other way.
fn age(now: SystemTime, stamp: SystemTime) -> f64 {
    now.duration_since(stamp).map_or(0.0, |d| d.as_secs_f64())
}

/// The `[network]` a real-time run injects, from the plant's timing.
fn injector_of(timing: &Timing, process: Process) -> Result<Option<Injector>, NodeError> {
    match (&timing.clock, &timing.network) {
        (Clock::Realtime, Some(setup)) => NetworkSpec::from_setup(setup)
            .map(|n| Some(Injector::new(n)))
            .map_err(|e| NodeError::BadSetup { process, reason: format!("network: {e}") }),
        _ => Ok(None),
    }
}

/// The timer slack of the real-time plant's thread, ns: Linux lets a timed
/// wait of a normal thread end up to 50 µs late by default (to batch
/// wake-ups), a quarter of the 200 µs a tick may be late.
pub const TICK_TIMER_SLACK: u64 = 1_000;

/// Sets this thread's timer slack to `ns` (Linux; elsewhere, and on error, nothing).
pub fn set_timer_slack(ns: u64) {
    #[cfg(target_os = "linux")]
    if let Err(e) = nix::sys::prctl::set_timerslack(ns) {
        tracing::warn!("timer slack {ns} ns: {e}");
    }
    #[cfg(not(target_os = "linux"))]
    let _ = ns;
}

/// The "not held" message's word on the host's part.
fn steal_said(steal: f64) -> String {
    if steal < 0.0005 {
        "; no CPU steal: the host took none of this machine's CPU time, the late ticks were the machine's own".into()
    } else {
        format!(
            "; CPU steal {:.1} %: for that share of the run the host ran something else while this machine's CPUs \
             were ready (an average over all of them)",
            steal * 100.0
        )
    }
}

/// The machine's CPU time so far, in ticks, from `/proc/stat`'s `cpu` line:
/// all of it and the part the hypervisor ran something else while this
/// machine's CPUs were ready to run (steal). Two readings give the share
/// stolen between them, which says whether a late tick was the host's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CpuTicks {
    steal: u64,
    total: u64,
}

impl CpuTicks {
    /// Now; `None` where there is no `/proc/stat` or it has no steal field
    /// (not Linux, or a kernel before 2.6.11).
    pub fn read() -> Option<Self> {
        std::fs::File::open("/proc/stat").ok().and_then(Self::parse)
    }

    /// From a `/proc/stat`'s text.
    fn parse(r: impl std::io::Read) -> Option<Self> {
        use procfs_core::FromReadSI;
        // The share is a ratio of ticks: the tick rate, boot time and page
        // size the parser asks for are not used.
        let info = procfs_core::ExplicitSystemInfo {
            boot_time_secs: 0,
            ticks_per_second: 100,
            page_size: 4096,
            is_little_endian: cfg!(target_endian = "little"),
        };
        let t = procfs_core::KernelStats::from_read(r, &info).ok()?.total;
        let steal = t.steal?;
        // guest and guest_nice are counted in user and nice already.
        let rest = [t.iowait, t.irq, t.softirq].iter().map(|v| v.unwrap_or(0)).sum::<u64>();
        Some(Self { steal, total: t.user + t.nice + t.system + t.idle + rest + steal })
    }

    /// The share of the CPU time from `self` to `later` that was stolen
    /// (`None` when no tick passed).
    pub fn steal_share_until(&self, later: &Self) -> Option<f64> {
        let total = later.total.checked_sub(self.total).filter(|&t| t > 0)?;
        Some(later.steal.saturating_sub(self.steal) as f64 / total as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::inbox::Inbox;
    use super::*;
    use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
    use std::thread::ThreadId;

    #[test]
    fn cpu_steal_is_the_stolen_share_of_all_ticks_between_two_readings() {
        let stat = |user: u64, idle: u64, steal: u64| {
            format!(
                "cpu  {user} 5 20 {idle} 3 0 2 {steal} 7 0\ncpu0 1 0 0 1 0 0 0 0 0 0\nctxt 10\nbtime 1\nprocesses 2\n"
            )
        };
        let a = CpuTicks::parse(stat(100, 800, 10).as_bytes()).expect("a /proc/stat with steal");
        assert_eq!(a, CpuTicks { steal: 10, total: 100 + 5 + 20 + 800 + 3 + 2 + 10 });
        let b = CpuTicks::parse(stat(130, 860, 20).as_bytes()).unwrap();
        assert_eq!(a.steal_share_until(&b), Some(0.1), "10 of 100 ticks stolen");
        assert_eq!(a.steal_share_until(&a), None, "no tick passed");
        assert_eq!(CpuTicks::parse("cpu  1 2 3 4\nctxt 1\nbtime 1\nprocesses 1\n".as_bytes()), None, "no steal field");
        assert_eq!(CpuTicks::parse("garbage".as_bytes()), None);
        if std::path::Path::new("/proc/stat").exists() {
            assert!(CpuTicks::read().is_some(), "this Linux has a steal field");
        }
    }

    /// What the test sees of the state the driver runs.
    #[derive(Default)]
    struct Seen {
        /// Times the driver asked for the deadline (it then sleeps).
        asked: AtomicU32,
        /// A message was handled on a delivering thread (inline).
        inline: AtomicBool,
        /// The new deadline passed and the driver's thread saw it.
        timed_out: AtomicBool,
    }

    /// A state asleep until an hour from now; a message handled inline
    /// brings its deadline to 20 ms from then; once that deadline was seen,
    /// the next message ends it.
    struct Soon {
        clock: ProcessClock,
        driver: Option<ThreadId>,
        deadline: Option<Duration>,
        seen: Arc<Seen>,
    }

    impl Driven for Soon {
        fn handle_and_publish(&mut self, _event: Event) -> Result<bool, NodeError> {
            if self.seen.timed_out.load(Ordering::Acquire) {
                return Ok(true);
            }
            if self.driver != Some(std::thread::current().id()) {
                self.deadline = Some(self.clock.now() + Duration::from_millis(20));
                self.seen.inline.store(true, Ordering::Release);
            }
            Ok(false)
        }

        fn deadline(&self) -> Option<Duration> {
            self.seen.asked.fetch_add(1, Ordering::AcqRel);
            self.deadline
        }

        fn handle_timeouts(&mut self, now: Duration) -> Result<(), Failure> {
            if self.deadline.is_some_and(|d| now >= d && d < Duration::from_secs(3600)) {
                self.deadline = None;
                self.seen.timed_out.store(true, Ordering::Release);
            }
            Ok(())
        }
    }

    fn data() -> Event {
        let msg = Inbound {
            key: "k".into(),
            encoding: String::new(),
            payload: zenoh::bytes::ZBytes::new(),
            sender: None,
            stamp: None,
        };
        Event::Data { topic: Topic::Broadcast, msg, trusted: false }
    }

    fn wait_for(what: impl Fn() -> bool, within: Duration) -> bool {
        let until = Instant::now() + within;
        while !what() {
            if Instant::now() > until {
                return false;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        true
    }

    /// A message handled inline (on the delivering thread) that brings the
    /// state's deadline sooner must wake the process's thread, asleep until
    /// the old deadline an hour away: without the wake-up the new deadline
    /// would be seen an hour late. The bound waited for is 250 times the
    /// 20 ms; a message that found the state busy (it then went through the
    /// inbox, to the driver's own thread) is sent again.
    #[test]
    fn an_inline_message_that_brings_the_deadline_sooner_wakes_the_process_thread() {
        let (tx, inbox) = Inbox::new();
        let clock = ProcessClock::start();
        let seen = Arc::new(Seen::default());
        let driver = {
            let (tx, seen) = (tx.clone(), seen.clone());
            std::thread::spawn(move || {
                let state = Soon {
                    clock,
                    driver: Some(std::thread::current().id()),
                    deadline: Some(Duration::from_secs(3600)),
                    seen,
                };
                drive_inline(&inbox, tx, clock, state, Process::Agent(1))
            })
        };
        assert!(wait_for(|| seen.asked.load(Ordering::Acquire) > 0, Duration::from_secs(5)), "the driver never ran");
        for _ in 0..100 {
            tx.deliver(data());
            if wait_for(|| seen.inline.load(Ordering::Acquire), Duration::from_millis(50)) {
                break;
            }
        }
        assert!(seen.inline.load(Ordering::Acquire), "no message was ever handled inline");
        assert!(
            wait_for(|| seen.timed_out.load(Ordering::Acquire), Duration::from_secs(5)),
            "the process thread slept through the deadline an inline message brought sooner"
        );
        tx.deliver(data());
        let end = driver.join().expect("the driver thread");
        assert!(end.is_ok(), "the state ends on the message after its deadline");
    }
}
