//! The plant, leader and agent processes: the core's values wrapped in Zenoh
//! sessions, run in lockstep.
//!
//! Protocol (docs/wire.md):
//! * startup: every process declares its subscribers and publishers first and
//!   its liveliness token last; the leader declares its token only once it has
//!   seen the plant and every agent, and the plant publishes step 0 only once it
//!   has seen the leader and every agent. A token therefore proves that its
//!   process hears everything the token's observer will send.
//! * step k: plant → states k; leader → broadcast k; agent i → control k once
//!   it has its own, its neighbours' and the leader's step-k inputs; the plant
//!   records step k and integrates to k + 1 once all N controls and the
//!   broadcast for k are in.
//! * messages for another step, duplicates and malformed payloads are counted
//!   and dropped; a process whose token goes away, or silence past the step
//!   timeout, stops the plant, which keeps every complete row.
//!
//! All processes use Zenoh's blocking API from plain threads: callbacks forward
//! samples into one bounded inbox per process, and the process's own thread
//! owns all its state. A callback never blocks: when the inbox is full (a
//! flood) the event is counted and dropped, so memory stays bounded and no
//! Zenoh thread waits on us; a genuine message lost that way makes the run
//! fail on its step timeout, never hang.

use crate::codec::{self, WireMessage};
use crate::keys::{self, Process, RunId, Topic};
use crate::output::{self, DropCounters, RunRecorder, SummaryFile};
use crate::session::{SessionError, ZenohOptions};
use formation_core::controller::{AgentConfig, AgentController};
use formation_core::engine::{EngineError, Sink};
use formation_core::messages::{AgentControl, AgentState, LeaderBroadcast, Phase, PlantStatus};
use formation_core::metrics::Sample;
use formation_core::plant::Plant;
use formation_core::scenario::Scenario;
use std::collections::BTreeSet;
use std::path::Path;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::pubsub::Publisher;
use zenoh::qos::CongestionControl;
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

/// Why a process stopped.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    /// Zenoh configuration or open failed.
    #[error(transparent)]
    Session(#[from] SessionError),
    /// A Zenoh call failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The startup barrier timed out.
    #[error("startup: no sign of {missing} after {waited:?}")]
    Startup {
        /// The processes still missing, e.g. "leader, agent 3".
        missing: String,
        /// How long we waited.
        waited: Duration,
    },
    /// A process left the run.
    #[error("{process} went away at step {step}")]
    ProcessDied {
        /// Which.
        process: Process,
        /// The step the plant was waiting on.
        step: u64,
    },
    /// A process stayed silent past the step timeout.
    #[error("step {step}: no message from {missing} within {waited:?}")]
    StepTimeout {
        /// The silent processes.
        missing: String,
        /// The step.
        step: u64,
        /// The timeout.
        waited: Duration,
    },
    /// A leader or agent heard nothing from the plant for too long (a frozen
    /// plant keeps its liveliness token until Zenoh's lease runs out).
    #[error("no input from the plant for step {step} within {waited:?}")]
    PlantSilent {
        /// The step waited for.
        step: u64,
        /// How long.
        waited: Duration,
    },
    /// The core refused a step.
    #[error(transparent)]
    Engine(#[from] EngineError),
    /// Writing results failed.
    #[error(transparent)]
    Output(#[from] output::OutputError),
}

fn zerr(e: impl std::fmt::Display) -> NodeError {
    NodeError::Zenoh(e.to_string())
}

/// What the callbacks forward to a process's thread.
enum Event {
    Data { topic: Topic, key: String, encoding: String, payload: Vec<u8> },
    Alive { process: Process, present: bool },
}

/// Capacity of a process's inbox: far above the handful of messages a
/// lockstep step has in flight, small enough to bound memory under a flood.
const EVENT_QUEUE: usize = 4096;

/// The sending side of a process's inbox, held by its Zenoh callbacks. It
/// never blocks (Zenoh runs a session's own liveliness callbacks on the thread
/// that declares or drops a token, which may be the process's own thread).
/// Data messages are bounded: past [`EVENT_QUEUE`] waiting ones a message is
/// dropped and counted. Liveliness events, a handful per process and each one
/// decisive (a barrier, a death), always get through.
#[derive(Clone)]
struct InboxSender {
    tx: Sender<Event>,
    queued: Arc<AtomicUsize>,
    overflow: Arc<AtomicU64>,
}

impl InboxSender {
    fn deliver(&self, event: Event) {
        if matches!(event, Event::Data { .. }) {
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
        if matches!(event, Event::Data { .. }) {
            self.queued.fetch_sub(1, Ordering::Relaxed);
        }
        Ok(event)
    }

    /// Data messages dropped so far on a full inbox.
    fn overflow(&self) -> u64 {
        self.overflow.load(Ordering::Relaxed)
    }
}

/// Logs a dropped message with its key for the first few of each process and
/// then every 1000th, so a flood cannot drown the log (the counters count all).
/// `what` is formatted only when the line is logged (no allocation per
/// dropped message under a flood).
fn warn_drop(drops: &DropCounters, key: &str, what: std::fmt::Arguments<'_>) {
    let n = drops.total();
    if n <= 20 || n % 1000 == 0 {
        tracing::warn!(key, dropped_so_far = n, "dropped {what}");
    }
}

/// A second message for step `k` on `key`: a harmless repeat when `same`,
/// else a conflict (two publishers on one key, e.g. two agents started with
/// the same id, or a rogue tool), which the first message won; logged loudly.
fn count_duplicate(drops: &mut DropCounters, key: &str, same: bool, k: u64) {
    if same {
        drops.duplicate += 1;
        warn_drop(drops, key, format_args!("duplicate message for step {k}"));
    } else {
        drops.conflicting += 1;
        if drops.conflicting <= 20 || drops.conflicting % 1000 == 0 {
            tracing::error!(
                key,
                step = k,
                conflicting = drops.conflicting,
                "a second, different message for this step: two publishers on one key; the first was used"
            );
        }
    }
}

/// An open session with its inbox; keeps subscribers alive.
struct Node {
    session: Session,
    events: Inbox,
    tx: InboxSender,
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    run: RunId,
}

impl Node {
    fn open(opts: &NodeOptions) -> Result<Self, NodeError> {
        let z = &opts.zenoh;
        let session = z.open()?;
        tracing::info!(run = %opts.run, mode = %z.mode, listen = ?z.listen, connect = ?z.connect, "zenoh session open");
        let (tx, events) = Inbox::new();
        Ok(Self { session, events, tx, subscribers: Vec::new(), run: opts.run.clone() })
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

    fn publisher<M: WireMessage>(&self, key: String) -> Result<Publisher<'static>, NodeError> {
        self.session
            .declare_publisher(key)
            .congestion_control(CongestionControl::Block)
            .express(true)
            .encoding(codec::zenoh_encoding::<M>())
            .wait()
            .map_err(zerr)
    }

    fn token(&self, process: Process) -> Result<zenoh::liveliness::LivelinessToken, NodeError> {
        self.session.liveliness().declare_token(keys::alive(&self.run, process)).wait().map_err(zerr)
    }

    fn close(self) {
        drop(self.subscribers);
        if let Err(e) = self.session.close().wait() {
            tracing::warn!("closing the zenoh session: {e}");
        }
    }
}

fn put<M: WireMessage>(publisher: &Publisher<'_>, msg: &M) -> Result<(), NodeError> {
    publisher.put(codec::encode(msg)).wait().map_err(zerr)
}

/// Decodes a payload, checking its encoding string, or logs and counts it.
fn decode_or_count<M: WireMessage>(key: &str, encoding: &str, payload: &[u8], drops: &mut DropCounters) -> Option<M> {
    match codec::decode_checked::<M>(encoding, payload) {
        Ok(m) => Some(m),
        Err(e) => {
            drops.malformed += 1;
            warn_drop(drops, key, format_args!("malformed message: {e}"));
            None
        }
    }
}

fn names(set: impl IntoIterator<Item = Process>) -> String {
    set.into_iter().map(|p| p.to_string()).collect::<Vec<_>>().join(", ")
}

/// The processes of a scenario other than the plant.
fn peers_of(scenario: &Scenario) -> BTreeSet<Process> {
    let mut set: BTreeSet<Process> = (1..=scenario.agent_count() as u32).map(Process::Agent).collect();
    set.insert(Process::Leader);
    set
}

/// Waits until every process in `want` has a live token.
fn barrier(node: &Node, want: &BTreeSet<Process>, timeout: Duration, who: &str) -> Result<(), NodeError> {
    let start = Instant::now();
    let mut seen = BTreeSet::new();
    while !want.is_subset(&seen) {
        let left = timeout.saturating_sub(start.elapsed());
        match node.events.recv_timeout(left) {
            Ok(Event::Alive { process, present }) => {
                if present {
                    seen.insert(process);
                } else {
                    seen.remove(&process);
                }
            }
            Ok(Event::Data { key, .. }) => tracing::debug!(key, "{who}: message before startup ignored"),
            Err(_) => {
                let missing = want.difference(&seen).copied();
                return Err(NodeError::Startup { missing: names(missing), waited: timeout });
            }
        }
    }
    Ok(())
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
/// records `timeseries.csv` and `summary.json` in `out`.
pub fn run_plant(scenario: &Scenario, opts: &NodeOptions, out: &Path) -> Result<PlantOutcome, NodeError> {
    let t = &scenario.raw.time;
    let mut plant =
        Plant::new(scenario.plant_agents(), t.control_period, t.substeps, t.method).map_err(EngineError::from)?;
    // The output directory first: whatever fails from here on (a port in use,
    // a process that never shows up) is written down in summary.json.
    let mut recorder = RunRecorder::create(scenario, out)?;
    let mut drops = DropCounters::default();
    let mut wall = 0.0;
    let (conn, result) = match PlantConnection::open(scenario, opts) {
        Err(e) => (None, Err(e)),
        Ok(c) => {
            let result = barrier(&c.node, &peers_of(scenario), opts.startup_timeout, "plant").and_then(|()| {
                tracing::info!(steps = scenario.steps, "plant: everyone is here, stepping");
                let start = Instant::now();
                let r = plant_loop(
                    scenario,
                    opts,
                    &c.node,
                    &mut plant,
                    &c.state_pubs,
                    &c.status_pub,
                    &mut recorder,
                    &mut drops,
                );
                wall = start.elapsed().as_secs_f64();
                r
            });
            (Some(c), result)
        }
    };
    let rows = recorder.rows();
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
        status(&c.status_pub, plant.step(), plant.time(), summary.final_ade, summary.final_sigma_min, phase);
        drop(c.token);
        c.node.close();
    }
    result?;
    tracing::info!(rows, "plant: done");
    Ok(PlantOutcome { rows, drops })
}

/// The plant's session: subscribers, publishers and, declared last, its token.
struct PlantConnection {
    node: Node,
    state_pubs: Vec<Publisher<'static>>,
    status_pub: Publisher<'static>,
    token: zenoh::liveliness::LivelinessToken,
}

impl PlantConnection {
    fn open(scenario: &Scenario, opts: &NodeOptions) -> Result<Self, NodeError> {
        let n = scenario.agent_count();
        let mut node = Node::open(opts)?;
        node.subscribe(&keys::all_controls(&node.run))?;
        node.subscribe(&keys::leader_broadcast(&node.run))?;
        node.watch_alive()?;
        let state_pubs: Vec<Publisher<'static>> = (1..=n as u32)
            .map(|i| node.publisher::<AgentState>(keys::agent_state(&node.run, i)))
            .collect::<Result<_, _>>()?;
        let status_pub = node.publisher::<PlantStatus>(keys::plant_status(&node.run))?;
        let token = node.token(Process::Plant)?;
        status(&status_pub, 0, 0.0, f64::NAN, f64::NAN, Phase::Waiting);
        tracing::info!(run = %node.run, agents = n, "plant: waiting for leader and {n} agents");
        Ok(Self { node, state_pubs, status_pub, token })
    }
}

#[allow(clippy::too_many_arguments)]
fn plant_loop(
    scenario: &Scenario,
    opts: &NodeOptions,
    node: &Node,
    plant: &mut Plant,
    state_pubs: &[Publisher<'static>],
    status_pub: &Publisher<'static>,
    recorder: &mut RunRecorder,
    drops: &mut DropCounters,
) -> Result<(), NodeError> {
    let n = scenario.agent_count();
    let dim = scenario.dim();
    let peers = peers_of(scenario);
    let mut states = Vec::with_capacity(n);
    let mut controls: Vec<Option<AgentControl>> = vec![None; n];
    loop {
        let k = plant.step();
        plant.write_states(&mut states);
        for (publisher, st) in state_pubs.iter().zip(&states) {
            put(publisher, st)?;
        }
        controls.iter_mut().for_each(|c| *c = None);
        let mut broadcast: Option<LeaderBroadcast> = None;
        let mut missing = n + 1;
        let deadline = Instant::now() + opts.step_timeout;
        while missing > 0 {
            let event = match node.events.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(e) => e,
                Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => {
                    // Agents wait for the broadcast: without it, only the leader is to blame.
                    let silent: Vec<Process> = if broadcast.is_none() {
                        vec![Process::Leader]
                    } else {
                        controls
                            .iter()
                            .enumerate()
                            .filter(|(_, c)| c.is_none())
                            .map(|(i, _)| Process::Agent(i as u32 + 1))
                            .collect()
                    };
                    let mut missing = names(silent);
                    let overflow = node.events.overflow();
                    if overflow > 0 {
                        missing.push_str(&format!(" ({overflow} messages were dropped on a full inbox: a flood)"));
                    }
                    return Err(NodeError::StepTimeout { missing, step: k, waited: opts.step_timeout });
                }
            };
            match event {
                // Only this run's processes count: a stray token under our
                // `alive/**` (another tool, agent 99) must not stop the run.
                Event::Alive { process, present: false } if peers.contains(&process) => {
                    return Err(NodeError::ProcessDied { process, step: k });
                }
                Event::Alive { .. } => {}
                Event::Data { topic: Topic::Control(id), key, encoding, payload } => {
                    let Some(c) = decode_or_count::<AgentControl>(&key, &encoding, &payload, drops) else { continue };
                    if c.agent != id || id as usize > n {
                        drops.mismatched_id += 1;
                        warn_drop(
                            drops,
                            &key,
                            format_args!("control whose agent id {} disagrees with its key", c.agent),
                        );
                    } else if c.step != k {
                        drops.wrong_step += 1;
                        warn_drop(drops, &key, format_args!("control for step {}, want {k}", c.step));
                    } else if c.u.len() != dim || c.s.len() != dim {
                        drops.malformed += 1;
                        warn_drop(drops, &key, format_args!("control of the wrong dimension"));
                    } else if let Some(first) = &controls[id as usize - 1] {
                        count_duplicate(drops, &key, first == &c, k);
                    } else {
                        controls[id as usize - 1] = Some(c);
                        missing -= 1;
                    }
                }
                Event::Data { topic: Topic::Broadcast, key, encoding, payload } => {
                    let Some(b) = decode_or_count::<LeaderBroadcast>(&key, &encoding, &payload, drops) else {
                        continue;
                    };
                    if b.step != k {
                        drops.wrong_step += 1;
                        warn_drop(drops, &key, format_args!("broadcast for step {}, want {k}", b.step));
                    } else if b.e_r.len() != dim || b.e_r_dot.len() != dim || b.v_r.len() != dim {
                        drops.malformed += 1;
                        warn_drop(drops, &key, format_args!("broadcast of the wrong dimension"));
                    } else if let Some(first) = &broadcast {
                        count_duplicate(drops, &key, first == &b, k);
                    } else {
                        broadcast = Some(b);
                        missing -= 1;
                    }
                }
                Event::Data { key, .. } => tracing::debug!(key, "plant: ignored"),
            }
        }
        let controls_now: Vec<AgentControl> = controls.iter_mut().map(|c| c.take().expect("all present")).collect();
        let broadcast = broadcast.expect("present");
        let t = states[0].t;
        recorder
            .record(&Sample { step: k, t, states: &states, broadcast: &broadcast, controls: &controls_now })
            .map_err(EngineError::from)?;
        if k % 100 == 0 {
            let (ade, sigma) = recorder.last_ade_sigma().unwrap_or((f64::NAN, f64::NAN));
            status(status_pub, k, t, ade, sigma, Phase::Running);
            tracing::debug!(step = k, t, ade, "plant: progress");
        }
        if k % 1000 == 0 && k > 0 {
            tracing::info!(step = k, of = scenario.steps, t, "plant: progress");
        }
        if k >= scenario.steps {
            return Ok(());
        }
        plant.advance(&controls_now).map_err(EngineError::from)?;
    }
}

/// How long a leader or agent waits for its next message before it calls the
/// plant gone: through the plant's startup barrier before step 0, then twice
/// the plant's own step timeout (the plant gives up on a silent process after
/// one and leaves, which its token's deletion reports much sooner).
fn plant_silence_bound(opts: &NodeOptions, step: u64) -> Duration {
    if step == 0 {
        opts.startup_timeout + opts.step_timeout
    } else {
        opts.step_timeout * 2
    }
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

/// The leader process: reads agent `leader`'s state and publishes the
/// Assumption 5 broadcast for every step.
pub fn run_leader(scenario: &Scenario, opts: &NodeOptions) -> Result<DropCounters, NodeError> {
    let leader = scenario.leader();
    let leader_agent = scenario.leader_agent();
    let mut node = Node::open(opts)?;
    node.subscribe(&keys::agent_state(&node.run, leader_agent))?;
    node.watch_alive()?;
    let publisher = node.publisher::<LeaderBroadcast>(keys::leader_broadcast(&node.run))?;
    // Our broadcast must reach every agent: declare our token only once they all hear us.
    let mut want = peers_of(scenario);
    want.remove(&Process::Leader);
    want.insert(Process::Plant);
    tracing::info!(run = %node.run, "leader: waiting for the plant and {} agents", scenario.agent_count());
    barrier(&node, &want, opts.startup_timeout, "leader")?;
    let _token = node.token(Process::Leader)?;
    let mut drops = DropCounters::default();
    let mut next: u64 = 0;
    let dim = scenario.dim();
    // Only progress (a broadcast sent) moves the deadline: a flood of stray
    // messages must not keep a leader waiting on a frozen plant.
    let mut waited = plant_silence_bound(opts, next);
    let mut deadline = Instant::now() + waited;
    let result = loop {
        let event = match node.events.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
            Ok(e) => e,
            Err(RecvTimeoutError::Timeout) => break Err(NodeError::PlantSilent { step: next, waited }),
            Err(RecvTimeoutError::Disconnected) => break Ok(()),
        };
        match event {
            Event::Alive { process: Process::Plant, present: false } => {
                break if next > scenario.steps {
                    Ok(())
                } else {
                    Err(NodeError::ProcessDied { process: Process::Plant, step: next })
                };
            }
            Event::Alive { .. } => {}
            Event::Data { key, encoding, payload, .. } => {
                let Some(st) = decode_or_count::<AgentState>(&key, &encoding, &payload, &mut drops) else { continue };
                if st.agent != leader_agent {
                    drops.mismatched_id += 1;
                    warn_drop(&drops, &key, format_args!("state of agent {} on agent {leader_agent}'s key", st.agent));
                } else if st.step != next {
                    drops.wrong_step += 1;
                    warn_drop(&drops, &key, format_args!("state for step {}, want {next}", st.step));
                } else if st.p.len() != dim || st.v.len() != dim {
                    drops.malformed += 1;
                    warn_drop(&drops, &key, format_args!("state of the wrong dimension"));
                } else {
                    match leader.broadcast(&st) {
                        Ok(b) => put(&publisher, &b)?,
                        Err(e) => break Err(NodeError::Engine(e.into())),
                    }
                    next += 1;
                    waited = plant_silence_bound(opts, next);
                    deadline = Instant::now() + waited;
                    if next > scenario.steps {
                        linger_until_plant_leaves(&node, Duration::from_secs(10));
                        break Ok(());
                    }
                }
            }
        }
    };
    drops.inbox_overflow = node.events.overflow();
    if drops.total() > 0 {
        tracing::warn!(?drops, "leader: dropped messages");
    }
    node.close();
    result.map(|()| drops)
}

/// Step-k inputs of one agent, assembled from whatever arrives.
struct StepInputs {
    own: Option<AgentState>,
    neighbors: Vec<Option<AgentState>>,
    broadcast: Option<LeaderBroadcast>,
}

/// The agent process: agent `config.id`'s controller and NN tuner. It is given
/// an [`AgentConfig`], which cannot carry the plant's model or delays.
pub fn run_agent(config: AgentConfig, steps: u64, opts: &NodeOptions) -> Result<DropCounters, NodeError> {
    let id = config.id;
    let dim = config.dim;
    let neighbor_ids: Vec<u32> = config.neighbors.iter().map(|n| n.id).collect();
    let mut controller = AgentController::new(config);
    let mut node = Node::open(opts)?;
    node.subscribe(&keys::agent_state(&node.run, id))?;
    for &j in &neighbor_ids {
        node.subscribe(&keys::agent_state(&node.run, j))?;
    }
    node.subscribe(&keys::leader_broadcast(&node.run))?;
    node.watch_alive()?;
    let publisher = node.publisher::<AgentControl>(keys::agent_control(&node.run, id))?;
    let _token = node.token(Process::Agent(id))?;
    tracing::info!(run = %node.run, agent = id, neighbours = ?neighbor_ids, "agent: ready");
    let mut drops = DropCounters::default();
    let mut k: u64 = 0;
    let mut inbox = StepInputs { own: None, neighbors: vec![None; neighbor_ids.len()], broadcast: None };
    // Until the plant shows up, wait at most the startup timeout: an agent
    // started without a plant must not wait forever. Once the plant is here,
    // it leaves on failure (its token goes), and a frozen plant is caught by
    // `plant_silence_bound`.
    let started = Instant::now();
    let mut plant_seen = false;
    // Only progress (a control sent) moves the deadline, see run_leader.
    let mut waited = plant_silence_bound(opts, k);
    let mut deadline = Instant::now() + waited;
    let result = loop {
        let event = if plant_seen {
            match node.events.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(e) => e,
                Err(RecvTimeoutError::Timeout) => break Err(NodeError::PlantSilent { step: k, waited }),
                Err(RecvTimeoutError::Disconnected) => break Ok(()),
            }
        } else {
            match node.events.recv_timeout(opts.startup_timeout.saturating_sub(started.elapsed())) {
                Ok(e) => e,
                Err(_) => {
                    break Err(NodeError::Startup { missing: Process::Plant.to_string(), waited: opts.startup_timeout })
                }
            }
        };
        match event {
            Event::Alive { process: Process::Plant, present: true } if !plant_seen => {
                plant_seen = true;
                deadline = Instant::now() + waited;
            }
            Event::Alive { process: Process::Plant, present: false } => {
                break if k > steps {
                    Ok(())
                } else {
                    Err(NodeError::ProcessDied { process: Process::Plant, step: k })
                };
            }
            Event::Alive { .. } => {}
            Event::Data { topic: Topic::State(j), key, encoding, payload } => {
                let Some(st) = decode_or_count::<AgentState>(&key, &encoding, &payload, &mut drops) else { continue };
                let slot = if j == id {
                    Some(&mut inbox.own)
                } else {
                    neighbor_ids.iter().position(|&n| n == j).map(|p| &mut inbox.neighbors[p])
                };
                let Some(slot) = slot else { continue };
                if st.agent != j {
                    drops.mismatched_id += 1;
                    warn_drop(&drops, &key, format_args!("state of agent {} on agent {j}'s key", st.agent));
                } else if st.step != k {
                    drops.wrong_step += 1;
                    warn_drop(&drops, &key, format_args!("state for step {}, want {k}", st.step));
                } else if st.p.len() != dim || st.v.len() != dim {
                    drops.malformed += 1;
                    warn_drop(&drops, &key, format_args!("state of the wrong dimension"));
                } else if let Some(first) = slot.as_ref() {
                    count_duplicate(&mut drops, &key, first == &st, k);
                } else {
                    *slot = Some(st);
                }
            }
            Event::Data { topic: Topic::Broadcast, key, encoding, payload } => {
                let Some(b) = decode_or_count::<LeaderBroadcast>(&key, &encoding, &payload, &mut drops) else {
                    continue;
                };
                if b.step != k {
                    drops.wrong_step += 1;
                    warn_drop(&drops, &key, format_args!("broadcast for step {}, want {k}", b.step));
                } else if b.e_r.len() != dim || b.e_r_dot.len() != dim || b.v_r.len() != dim {
                    drops.malformed += 1;
                    warn_drop(&drops, &key, format_args!("broadcast of the wrong dimension"));
                } else if let Some(first) = &inbox.broadcast {
                    count_duplicate(&mut drops, &key, first == &b, k);
                } else {
                    inbox.broadcast = Some(b);
                }
            }
            Event::Data { .. } => {}
        }
        let ready = inbox.own.is_some() && inbox.broadcast.is_some() && inbox.neighbors.iter().all(Option::is_some);
        if !ready {
            continue;
        }
        // The inbox holds the neighbours in the controller's order (N_i as configured).
        let own = inbox.own.take().expect("ready");
        let broadcast = inbox.broadcast.take().expect("ready");
        let neighbor_states: Vec<AgentState> = inbox.neighbors.iter_mut().map(|s| s.take().expect("ready")).collect();
        let refs: Vec<&AgentState> = neighbor_states.iter().collect();
        let control = match controller.step(&own, &refs, &broadcast) {
            Ok(c) => c,
            Err(e) => break Err(NodeError::Engine(e.into())),
        };
        put(&publisher, &control)?;
        k += 1;
        waited = plant_silence_bound(opts, k);
        deadline = Instant::now() + waited;
        if k > steps {
            linger_until_plant_leaves(&node, Duration::from_secs(10));
            break Ok(());
        }
    };
    drops.inbox_overflow = node.events.overflow();
    if drops.total() > 0 {
        tracing::warn!(agent = id, ?drops, "agent: dropped messages");
    }
    node.close();
    result.map(|()| drops)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_repeat_is_a_duplicate_and_a_different_message_a_conflict() {
        let mut drops = DropCounters::default();
        count_duplicate(&mut drops, "formation/r/agent/3/control", true, 7);
        assert_eq!((drops.duplicate, drops.conflicting), (1, 0));
        count_duplicate(&mut drops, "formation/r/agent/3/control", false, 7);
        assert_eq!((drops.duplicate, drops.conflicting), (1, 1));
        assert_eq!(drops.total(), 2);
    }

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
