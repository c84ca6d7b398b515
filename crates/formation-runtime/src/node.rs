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

use crate::codec::{self, WireMessage};
use crate::keys::{self, Process, RunId, Topic};
use crate::output::{self, DropCounters, RunRecorder, SummaryFile};
use crate::session::{self, SessionError, ZenohError, ZenohOptions};
use formation_core::engine::EngineError;
use formation_core::messages::{
    AgentControl, AgentSetup, AgentState, JoinRequest, LeaderBroadcast, LeaderSetup, Phase, PlantStatus, SetupReply,
};
use formation_core::plant::Plant;
use formation_core::protocol::{
    AgentMachine, AgentOutput, Failure, JoinVerdict, LeaderMachine, LeaderOutput, Machine, PlantMachine, StepEnd,
    Timeouts, Verdict,
};
use formation_core::scenario::Scenario;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::pubsub::Publisher;
use zenoh::query::Query;
use zenoh::sample::SampleKind;
use zenoh::{Session, Wait};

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

/// What the callbacks forward to a process's thread.
enum Event {
    Data { topic: Topic, key: String, encoding: String, payload: Vec<u8> },
    Alive { process: Process, present: bool },
    Join { process: Process, query: Query },
}

/// Capacity of a process's inbox: far above the handful of messages a
/// lockstep step has in flight, small enough to bound memory under a flood.
const EVENT_QUEUE: usize = 4096;

/// The sending side of a process's inbox, held by its Zenoh callbacks. It
/// never blocks (Zenoh runs a session's own liveliness callbacks on the thread
/// that declares or drops a token, which may be the process's own thread).
/// Data and join messages are bounded: past [`EVENT_QUEUE`] waiting ones a
/// message is dropped and counted. Liveliness events, a handful per process
/// and each one decisive (a barrier, a death), always get through.
#[derive(Clone)]
struct InboxSender {
    tx: Sender<Event>,
    queued: Arc<AtomicUsize>,
    overflow: Arc<AtomicU64>,
}

impl InboxSender {
    fn deliver(&self, event: Event) {
        if !matches!(event, Event::Alive { .. }) {
            if self.queued.load(Ordering::Relaxed) >= EVENT_QUEUE {
                self.overflow.fetch_add(1, Ordering::Relaxed);
                return;
            }
            self.queued.fetch_add(1, Ordering::Relaxed);
        }
        let _ = self.tx.send(event);
    }
}

/// The receiving side, owned by the process's thread.
struct Inbox {
    rx: Receiver<Event>,
    queued: Arc<AtomicUsize>,
    overflow: Arc<AtomicU64>,
}

impl Inbox {
    fn new() -> (InboxSender, Inbox) {
        let (tx, rx) = mpsc::channel();
        let queued = Arc::new(AtomicUsize::new(0));
        let overflow = Arc::new(AtomicU64::new(0));
        (InboxSender { tx, queued: queued.clone(), overflow: overflow.clone() }, Inbox { rx, queued, overflow })
    }

    fn recv_timeout(&self, timeout: Duration) -> Result<Event, RecvTimeoutError> {
        let event = self.rx.recv_timeout(timeout)?;
        if !matches!(event, Event::Alive { .. }) {
            self.queued.fetch_sub(1, Ordering::Relaxed);
        }
        Ok(event)
    }

    /// Data messages dropped so far on a full inbox.
    fn overflow(&self) -> u64 {
        self.overflow.load(Ordering::Relaxed)
    }
}

/// Logs a message the machine did not use, with its key: the first few of
/// each process and then every 1000th, so a flood cannot drown the log (the
/// machine's counters count all). Conflicts are errors: two publishers on one
/// key leave the run's inputs ambiguous.
fn log_verdict(drops: &DropCounters, key: &str, verdict: Verdict) {
    match verdict {
        Verdict::Accepted => {}
        Verdict::Conflicting => {
            let n = drops.conflicting;
            if n <= 20 || n % 1000 == 0 {
                tracing::error!(key, conflicting = n, "{verdict}");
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
struct Clock(Instant);

impl Clock {
    fn start() -> Self {
        Self(Instant::now())
    }

    fn now(&self) -> Duration {
        self.0.elapsed()
    }
}

/// What waiting for the next event gave.
enum Wake {
    Event(Event),
    /// The machine's deadline passed.
    Deadline,
}

/// An open session with its inbox; keeps subscribers alive.
struct Node {
    session: Session,
    events: Inbox,
    tx: InboxSender,
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    queryables: Vec<zenoh::query::Queryable<()>>,
    run: RunId,
    clock: Clock,
}

impl Node {
    fn open(opts: &NodeOptions) -> Result<Self, NodeError> {
        let z = &opts.zenoh;
        let clock = Clock::start();
        let session = z.open()?;
        tracing::info!(run = %opts.run, mode = %z.mode, listen = ?z.listen, connect = ?z.connect, "zenoh session open");
        let (tx, events) = Inbox::new();
        Ok(Self { session, events, tx, subscribers: Vec::new(), queryables: Vec::new(), run: opts.run.clone(), clock })
    }

    /// Subscribes to `key`, forwarding samples of our run's topics.
    fn subscribe(&mut self, key: &str) -> Result<(), NodeError> {
        let tx = self.tx.clone();
        let run = self.run.clone();
        let sub = self
            .session
            .declare_subscriber(key)
            .callback(move |sample| {
                let key = sample.key_expr().as_str().to_string();
                let Some((r, topic)) = keys::parse(&key) else { return };
                if r != run {
                    return;
                }
                let event = Event::Data {
                    topic,
                    key,
                    encoding: sample.encoding().to_string(),
                    payload: sample.payload().to_bytes().into_owned(),
                };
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

    fn publisher<M: WireMessage>(&self, key: String) -> Result<Publisher<'static>, NodeError> {
        publisher::<M>(&self.session, key)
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

    /// Asks the plant for `process`'s configuration until it answers or the
    /// startup timeout passes (the plant may start after us).
    fn join(&self, process: Process, startup: Duration) -> Result<SetupReply, NodeError> {
        let zid = self.session.info().zid().wait().to_string();
        let request = codec::encode(&JoinRequest { claimant: zid });
        let key = keys::setup(&self.run, process);
        let until = self.clock.now() + startup;
        tracing::info!(key, "{process}: asking the plant for its configuration");
        loop {
            let replies = self
                .session
                .get(&key)
                .payload(request.clone())
                .encoding(codec::zenoh_encoding::<JoinRequest>())
                .timeout(Duration::from_secs(2))
                .wait()
                .map_err(zerr)?;
            while let Ok(reply) = replies.recv() {
                match reply.result() {
                    Ok(sample) => {
                        let payload = sample.payload().to_bytes();
                        let encoding = sample.encoding().to_string();
                        return codec::decode_checked::<SetupReply>(&encoding, &payload)
                            .map_err(|e| NodeError::BadSetup { process, reason: e.to_string() });
                    }
                    Err(e) => tracing::warn!(key, "setup query: error reply: {e:?}"),
                }
            }
            if self.clock.now() >= until {
                return Err(Failure::Startup { missing: vec![Process::Plant], waited: startup }.into());
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn close(self) {
        drop(self.subscribers);
        drop(self.queryables);
        if let Err(e) = self.session.close().wait() {
            tracing::warn!("closing the zenoh session: {e}");
        }
    }
}

/// A publisher of `M` (the one QoS of [`session::publisher`], `M`'s encoding).
fn publisher<M: WireMessage>(session: &Session, key: String) -> Result<Publisher<'static>, NodeError> {
    Ok(session::publisher(session, key, codec::zenoh_encoding::<M>())?)
}

fn put<M: WireMessage>(publisher: &Publisher<'_>, msg: &M) -> Result<(), NodeError> {
    publisher.put(codec::encode(msg)).wait().map_err(zerr)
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

/// Decodes a payload of type `M` and hands it to `machine` (or reports it
/// malformed), logging the verdict.
fn feed<X: Machine, M: WireMessage>(
    machine: &mut X,
    key: &str,
    encoding: &str,
    payload: &[u8],
    handle: impl FnOnce(&mut X, &M) -> Verdict,
) {
    let verdict = match decode::<M>(key, encoding, payload) {
        Some(msg) => handle(machine, &msg),
        None => machine.handle_malformed(),
    };
    log_verdict(machine.counters(), key, verdict);
}

/// A protocol failure, with the flood that may explain it.
fn failure(f: Failure, node: &Node) -> NodeError {
    let overflow = node.events.overflow();
    match f {
        Failure::StepTimeout { .. } | Failure::PlantSilent { .. } if overflow > 0 => {
            NodeError::Flooded { failure: f, overflow }
        }
        f => NodeError::Protocol(f),
    }
}

/// What the plant reports when it stops.
#[derive(Debug)]
pub struct PlantOutcome {
    /// Rows written.
    pub rows: u64,
    /// Messages dropped.
    pub drops: DropCounters,
}

fn status(publisher: &Publisher<'_>, step: u64, t: f64, ade: f64, sigma_min: f64, phase: Phase) {
    if let Err(e) = put(publisher, &PlantStatus { step, t, ade, sigma_min, phase }) {
        tracing::warn!("status: {e}");
    }
}

/// The plant process: owns simulated time, integrates eq. (1) for every agent,
/// hands every other process its configuration, records `timeseries.csv` and
/// `summary.json` in `out`.
pub fn run_plant(scenario: &Scenario, opts: &NodeOptions, out: &Path) -> Result<PlantOutcome, NodeError> {
    let t = &scenario.raw.time;
    let plant =
        Plant::new(scenario.plant_agents(), t.control_period, t.substeps, t.method).map_err(EngineError::from)?;
    let mut machine = PlantMachine::new(plant, scenario.steps, Some(opts.timeouts()));
    // The output directory first: whatever fails from here on (a port in use,
    // a process that never shows up) is written down in summary.json.
    let mut recorder = RunRecorder::create(scenario, out)?;
    let mut wall = 0.0;
    let (conn, result) = match PlantConnection::open(scenario, opts) {
        Err(e) => (None, Err(e)),
        Ok(c) => {
            machine.start(c.node.clock.now());
            let start = Instant::now();
            let r = plant_loop(&mut machine, &c, &mut recorder);
            wall = start.elapsed().as_secs_f64();
            (Some(c), r)
        }
    };
    let rows = recorder.rows();
    let mut drops = machine.counters().clone();
    if let Some(c) = &conn {
        drops.inbox_overflow = c.node.events.overflow();
    }
    let failure = result.as_ref().err().map(|e| e.to_string());
    // Should writing the results fail too, the run's own failure must not be
    // lost behind the output error.
    let log_failure = |what: &str| {
        if let Some(f) = &failure {
            tracing::error!("plant: {f} (and then {what} failed)");
        }
    };
    let summary = recorder.finish().inspect_err(|_| log_failure("flushing timeseries.csv"))?;
    output::write_summary(
        out,
        &SummaryFile {
            failure: failure.clone(),
            dropped_messages: Some(drops.clone()),
            // The run id in use (a --run override), not only the scenario's.
            run: opts.run.as_str(),
            ..SummaryFile::new(scenario, &summary, "launch", wall)
        },
    )
    .inspect_err(|_| log_failure("writing summary.json"))?;
    if drops.total() > 0 {
        tracing::warn!(?drops, "plant: dropped messages");
    }
    if let Some(c) = conn {
        let phase = if failure.is_some() { Phase::Failed } else { Phase::Done };
        let p = machine.plant();
        status(&c.status_pub, p.step(), p.time(), summary.final_ade, summary.final_sigma_min, phase);
        drop(c.token);
        c.node.close();
    }
    result?;
    tracing::info!(rows, "plant: done");
    Ok(PlantOutcome { rows, drops })
}

/// The plant's session: subscribers, setup queryable, publishers and,
/// declared last, its token.
struct PlantConnection {
    node: Node,
    state_pubs: Vec<Publisher<'static>>,
    status_pub: Publisher<'static>,
    token: zenoh::liveliness::LivelinessToken,
    /// The encoded setup reply of every process but the plant.
    setups: BTreeMap<Process, Vec<u8>>,
}

impl PlantConnection {
    fn open(scenario: &Scenario, opts: &NodeOptions) -> Result<Self, NodeError> {
        let n = scenario.agent_count() as u32;
        let mut setups = BTreeMap::new();
        for id in 1..=n {
            let config = scenario.agent_config(id).expect("ids come from the agent list");
            setups.insert(
                Process::Agent(id),
                codec::encode(&SetupReply::Agent(AgentSetup::new(&config, scenario.steps))),
            );
        }
        setups.insert(Process::Leader, codec::encode(&SetupReply::Leader(leader_setup(scenario))));
        let mut node = Node::open(opts)?;
        node.refuse_if_running(Process::Plant)?;
        node.subscribe(&keys::all_controls(&node.run))?;
        node.subscribe(&keys::leader_broadcast(&node.run))?;
        node.watch_alive()?;
        node.serve_setup()?;
        let state_pubs: Vec<Publisher<'static>> =
            (1..=n).map(|i| node.publisher::<AgentState>(keys::agent_state(&node.run, i))).collect::<Result<_, _>>()?;
        let status_pub = node.publisher::<PlantStatus>(keys::plant_status(&node.run))?;
        let token = node.token(Process::Plant)?;
        status(&status_pub, 0, 0.0, f64::NAN, f64::NAN, Phase::Waiting);
        tracing::info!(run = %node.run, agents = n, "plant: waiting for leader and {n} agents");
        Ok(Self { node, state_pubs, status_pub, token, setups })
    }

    /// Answers a join request with the machine's verdict.
    fn answer_join(&self, machine: &mut PlantMachine, process: Process, query: Query) {
        let request = query.payload().map(|p| p.to_bytes().into_owned()).and_then(|bytes| {
            let encoding = query.encoding().map(|e| e.to_string()).unwrap_or_default();
            codec::decode_checked::<JoinRequest>(&encoding, &bytes).ok()
        });
        let reply = match request {
            None => {
                machine.handle_malformed();
                codec::encode(&SetupReply::Refused("malformed join request".into()))
            }
            Some(r) => match machine.handle_join(process, &r.claimant, self.node.clock.now()) {
                JoinVerdict::Granted => {
                    tracing::info!(claimant = r.claimant, "plant: {process} joins");
                    self.setups[&process].clone()
                }
                JoinVerdict::Refused(reason) => {
                    tracing::warn!(claimant = r.claimant, "plant: {process} refused: {reason}");
                    codec::encode(&SetupReply::Refused(reason))
                }
            },
        };
        let sent = query.reply(query.key_expr().clone(), reply).encoding(codec::zenoh_encoding::<SetupReply>()).wait();
        if let Err(e) = sent {
            tracing::warn!("plant: replying to {process}'s setup query: {e}");
        }
    }
}

/// The leader's setup of a scenario.
pub fn leader_setup(scenario: &Scenario) -> LeaderSetup {
    LeaderSetup {
        steps: scenario.steps,
        dim: scenario.dim() as u64,
        leader_agent: scenario.leader_agent(),
        agents: scenario.agent_count() as u32,
        target: (&scenario.raw.target).into(),
    }
}

fn plant_loop(machine: &mut PlantMachine, c: &PlantConnection, recorder: &mut RunRecorder) -> Result<(), NodeError> {
    let node = &c.node;
    let steps = machine.steps();
    let mut announced = false;
    loop {
        if let Some(states) = machine.poll_states() {
            if !announced {
                announced = true;
                tracing::info!(steps, "plant: everyone is here, stepping");
            }
            for (publisher, st) in c.state_pubs.iter().zip(states) {
                put(publisher, st)?;
            }
        }
        let t = machine.states().first().map_or(0.0, |s| s.t);
        match machine.finish_step(recorder, node.clock.now())? {
            Some(StepEnd::Finished { .. }) => return Ok(()),
            Some(StepEnd::Next { recorded: k }) => {
                if k % 100 == 0 {
                    let (ade, sigma) = recorder.last_ade_sigma().unwrap_or((f64::NAN, f64::NAN));
                    status(&c.status_pub, k, t, ade, sigma, Phase::Running);
                }
                if k % 1000 == 0 && k > 0 {
                    tracing::info!(step = k, of = steps, "plant: progress");
                }
                continue;
            }
            None => {}
        }
        let now = || node.clock.now();
        match node.wait(machine.poll_timeout()) {
            Wake::Deadline => machine.handle_timeout(now()).map_err(|f| failure(f, node))?,
            Wake::Event(Event::Alive { process, present }) => {
                machine.handle_presence(process, present, now()).map_err(|f| failure(f, node))?
            }
            Wake::Event(Event::Join { process, query }) => c.answer_join(machine, process, query),
            Wake::Event(Event::Data { topic: Topic::Control(id), key, encoding, payload }) => {
                feed(&mut *machine, &key, &encoding, &payload, |m, c: &AgentControl| m.handle_control(id, c))
            }
            Wake::Event(Event::Data { topic: Topic::Broadcast, key, encoding, payload }) => {
                feed(&mut *machine, &key, &encoding, &payload, |m, b: &LeaderBroadcast| m.handle_broadcast(b))
            }
            Wake::Event(Event::Data { key, .. }) => tracing::debug!(key, "plant: ignored"),
        }
    }
}

/// Where a leader or agent gets its configuration.
#[derive(Debug, Clone)]
pub enum SetupSource<T> {
    /// From the plant only (no scenario file on this host).
    Plant,
    /// From a local scenario file, checked against the plant's.
    Local(T),
}

/// Joins as `process`, returning the plant's reply checked against `local`.
fn joined<T: PartialEq>(
    node: &Node,
    process: Process,
    opts: &NodeOptions,
    local: &SetupSource<T>,
    pick: impl Fn(SetupReply) -> Option<T>,
) -> Result<T, NodeError> {
    let run = node.run.to_string();
    let reply = node.join(process, opts.startup_timeout)?;
    if let SetupReply::Refused(reason) = reply {
        return Err(NodeError::Refused { process, run, reason });
    }
    let setup =
        pick(reply).ok_or_else(|| NodeError::BadSetup { process, reason: "a setup for another process".into() })?;
    if let SetupSource::Local(mine) = local {
        if mine != &setup {
            return Err(NodeError::SetupMismatch { process, what: "configuration or horizon" });
        }
    }
    Ok(setup)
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

/// The leader process: reads its tracking agent's state and publishes the
/// Assumption 5 broadcast for every step.
pub fn run_leader(source: &SetupSource<LeaderSetup>, opts: &NodeOptions) -> Result<DropCounters, NodeError> {
    let mut node = Node::open(opts)?;
    let result = leader_session(&mut node, source, opts);
    let overflow = node.events.overflow();
    node.close();
    let mut drops = result?;
    drops.inbox_overflow = overflow;
    if drops.total() > 0 {
        tracing::warn!(?drops, "leader: dropped messages");
    }
    Ok(drops)
}

fn leader_session(
    node: &mut Node,
    source: &SetupSource<LeaderSetup>,
    opts: &NodeOptions,
) -> Result<DropCounters, NodeError> {
    let setup = joined(node, Process::Leader, opts, source, |r| match r {
        SetupReply::Leader(s) => Some(s),
        _ => None,
    })?;
    let mut machine = LeaderMachine::new(
        setup.leader(),
        setup.leader_agent,
        setup.agents,
        setup.dim as usize,
        setup.steps,
        Some(opts.timeouts()),
    );
    node.subscribe(&keys::agent_state(&node.run, setup.leader_agent))?;
    node.watch_alive()?;
    let publisher = node.publisher::<LeaderBroadcast>(keys::leader_broadcast(&node.run))?;
    machine.start(node.clock.now());
    tracing::info!(run = %node.run, "leader: waiting for the plant and {} agents", setup.agents);
    let mut token = None;
    let result = loop {
        while let Some(out) = machine.poll(node.clock.now()).map_err(EngineError::from)? {
            match out {
                // Our broadcast must reach every agent: our token only once they all hear us.
                LeaderOutput::Join => token = Some(node.token(Process::Leader)?),
                LeaderOutput::Broadcast(b) => put(&publisher, b)?,
            }
        }
        if machine.finished() {
            linger_until_plant_leaves(node, Duration::from_secs(10));
            break Ok(());
        }
        let now = node.clock.now();
        match node.wait(machine.poll_timeout()) {
            Wake::Deadline => {
                if let Err(f) = machine.handle_timeout(now) {
                    break Err(failure(f, node));
                }
            }
            Wake::Event(Event::Alive { process, present }) => {
                if let Err(f) = machine.handle_presence(process, present, node.clock.now()) {
                    break Err(f.into());
                }
            }
            Wake::Event(Event::Data { topic: Topic::State(j), key, encoding, payload }) => {
                feed(&mut machine, &key, &encoding, &payload, |m, st: &AgentState| m.handle_state(j, st))
            }
            Wake::Event(_) => {}
        }
    };
    drop(token);
    result.map(|()| machine.counters().clone())
}

/// The agent process: agent `id`'s controller and NN tuner, configured by
/// the plant (an [`formation_core::controller::AgentConfig`], which cannot
/// carry the plant's model or delays).
pub fn run_agent(id: u32, source: &SetupSource<AgentSetup>, opts: &NodeOptions) -> Result<DropCounters, NodeError> {
    let mut node = Node::open(opts)?;
    let result = agent_session(&mut node, id, source, opts);
    let overflow = node.events.overflow();
    node.close();
    let mut drops = result?;
    drops.inbox_overflow = overflow;
    if drops.total() > 0 {
        tracing::warn!(agent = id, ?drops, "agent: dropped messages");
    }
    Ok(drops)
}

fn agent_session(
    node: &mut Node,
    id: u32,
    source: &SetupSource<AgentSetup>,
    opts: &NodeOptions,
) -> Result<DropCounters, NodeError> {
    let process = Process::Agent(id);
    let setup = joined(node, process, opts, source, |r| match r {
        SetupReply::Agent(s) if s.id == id => Some(s),
        _ => None,
    })?;
    let mut machine = AgentMachine::new(setup.config(), setup.steps, Some(opts.timeouts()));
    for &j in machine.state_sources() {
        node.subscribe(&keys::agent_state(&node.run, j))?;
    }
    node.subscribe(&keys::leader_broadcast(&node.run))?;
    node.watch_alive()?;
    let publisher = node.publisher::<AgentControl>(keys::agent_control(&node.run, id))?;
    machine.start(node.clock.now());
    let _token = node.token(process)?;
    tracing::info!(run = %node.run, agent = id, neighbours = ?&machine.state_sources()[1..], "agent: ready");
    loop {
        if let Some(AgentOutput::Control(c)) = machine.poll(node.clock.now()).map_err(EngineError::from)? {
            put(&publisher, c)?;
        }
        if machine.finished() {
            linger_until_plant_leaves(node, Duration::from_secs(10));
            return Ok(machine.counters().clone());
        }
        let now = node.clock.now();
        match node.wait(machine.poll_timeout()) {
            Wake::Deadline => machine.handle_timeout(now).map_err(|f| failure(f, node))?,
            Wake::Event(Event::Alive { process, present }) => {
                machine.handle_presence(process, present, node.clock.now())?
            }
            Wake::Event(Event::Data { topic: Topic::State(j), key, encoding, payload }) => {
                feed(&mut machine, &key, &encoding, &payload, |m, st: &AgentState| m.handle_state(j, st))
            }
            Wake::Event(Event::Data { topic: Topic::Broadcast, key, encoding, payload }) => {
                feed(&mut machine, &key, &encoding, &payload, |m, b: &LeaderBroadcast| m.handle_broadcast(b))
            }
            Wake::Event(_) => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_inbox_drops_data_but_never_liveliness() {
        let (tx, inbox) = Inbox::new();
        let data =
            || Event::Data { topic: Topic::Broadcast, key: "k".into(), encoding: String::new(), payload: vec![] };
        for _ in 0..EVENT_QUEUE + 3 {
            tx.deliver(data());
        }
        assert_eq!(inbox.overflow(), 3, "data past the bound is counted and dropped");
        tx.deliver(Event::Alive { process: Process::Leader, present: false });
        let mut alive = 0;
        let mut received = 0;
        while let Ok(e) = inbox.recv_timeout(Duration::ZERO) {
            received += 1;
            alive += matches!(e, Event::Alive { .. }) as usize;
        }
        assert_eq!((received, alive), (EVENT_QUEUE + 1, 1), "the liveliness event got through a full inbox");
        tx.deliver(data());
        assert_eq!(inbox.overflow(), 3, "draining makes room again");
    }
}
