//! An agent process, and its checkpoints.

use super::{
    age, decode, failure, injector_of, joined, linger_until_plant_leaves, run_inline, Driven, Event, Inbound, Node,
    NodeError, NodeOptions, SetupSource, Wake, Wire,
};
use crate::codec;
use crate::keys::{self, Process, Topic};
use crate::output::DropCounters;
use formation_core::control_hook::ControlHook;
use formation_core::engine::EngineError;
use formation_core::messages::{
    AgentCheckpoint, AgentControl, AgentSetup, CatchUp, Clock, InputAgesAtUse, LeaderBroadcast, PlantStatus,
    SetupReply, StepControls, StepStates, Timing,
};
use formation_core::network::Link;
use formation_core::protocol::{AgentMachine, AgentOutput, FollowsPlant, Machine, Taken, TakenBroadcast};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use zenoh::pubsub::Publisher;

/// `DIR/agent-<i>.ckpt`: where agent `id` keeps its checkpoint.
pub fn checkpoint_path(dir: &Path, id: u32) -> PathBuf {
    dir.join(format!("agent-{id}.ckpt"))
}

/// Writes the checkpoint atomically: a temporary file, then a rename, so a
/// kill at any moment leaves the previous checkpoint or the new one whole.
fn write_checkpoint(path: &Path, checkpoint: &AgentCheckpoint) -> Result<(), NodeError> {
    let err = |e: std::io::Error| NodeError::Checkpoint { path: path.to_path_buf(), reason: e.to_string() };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(err)?;
    }
    let tmp = path.with_extension("ckpt.tmp");
    std::fs::write(&tmp, codec::encode(checkpoint)).map_err(err)?;
    std::fs::rename(&tmp, path).map_err(err)
}

/// Reads agent `id`'s checkpoint; `None` when there is none yet.
fn read_checkpoint(path: &Path) -> Result<Option<AgentCheckpoint>, NodeError> {
    match std::fs::read(path) {
        Ok(bytes) => codec::decode::<AgentCheckpoint>(&bytes)
            .map(Some)
            .map_err(|e| NodeError::Checkpoint { path: path.to_path_buf(), reason: e.to_string() }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(NodeError::Checkpoint { path: path.to_path_buf(), reason: e.to_string() }),
    }
}

/// An agent process: agent `id`'s controller and NN tuner, configured by
/// the plant (an [`formation_core::controller::AgentConfig`], which cannot
/// carry the plant's model or delays).
pub fn run_agent(id: u32, source: &SetupSource<AgentSetup>, opts: &NodeOptions) -> Result<DropCounters, NodeError> {
    run_agents(&[(id, source.clone())], opts)
}

/// [`run_agent`] with a control law of your own after the project's
/// ([`formation_core::control_hook`]): the same join, barrier and wire, and
/// every control goes through `hook` before it is sent. A hook that leaves
/// u_i as it is gives the run `formation agent` gives.
pub fn run_agent_with(
    id: u32,
    source: &SetupSource<AgentSetup>,
    opts: &NodeOptions,
    hook: Box<dyn ControlHook>,
) -> Result<DropCounters, NodeError> {
    hosted_agents(&[(id, source.clone())], vec![Some(hook)], opts)
}

/// A process hosting several agents on one Zenoh session (`agent --ids`):
/// each is still its own machine with its own keys, its own liveliness token
/// and its own join; the process subscribes once to every state key any of
/// them takes and hands each message to exactly the agents that take it.
/// Returns the counters summed over the agents.
pub fn run_agents(agents: &[(u32, SetupSource<AgentSetup>)], opts: &NodeOptions) -> Result<DropCounters, NodeError> {
    hosted_agents(agents, agents.iter().map(|_| None).collect(), opts)
}

/// A new agent for a running lockstep run (`formation agent --run ID
/// --join TOML`): asks the plant to add it with `join` (a `join` event's
/// keys without `step`, TOML), which it applies at its next step, then runs
/// as that agent (its id, N + 1, is the plant's). It subscribes before it
/// asks, so the first batch it computes from cannot pass it by.
pub fn run_joining_agent(join: &str, opts: &NodeOptions) -> Result<(u32, DropCounters), NodeError> {
    let mut node = Node::open(opts)?;
    let result = (|| {
        node.subscribe(&keys::step_states(&node.run))?;
        node.subscribe(&keys::leader_broadcast(&node.run))?;
        let (step, event) = node.request_join(join, opts.timeouts().startup)?;
        let applied: serde_json::Value = serde_json::from_str(&event).unwrap_or_default();
        let Some(id) = applied["agent"].as_u64().and_then(|a| u32::try_from(a).ok()) else {
            return Err(NodeError::BadSetup {
                process: Process::Plant,
                reason: format!("the plant applied the join without naming its agent: {event}"),
            });
        };
        tracing::info!(agent = id, step, "agent: the plant adds this agent as agent {id} from step {step}");
        agents_session(&mut node, &[(id, SetupSource::Plant)], vec![None], opts, true).map(|d| (id, d))
    })();
    let overflow = node.events.overflow();
    node.close();
    let (id, mut drops) = result?;
    drops.inbox_overflow = overflow;
    Ok((id, drops))
}

/// [`run_agents`], each agent with its hook, if any.
fn hosted_agents(
    agents: &[(u32, SetupSource<AgentSetup>)],
    hooks: Vec<Option<Box<dyn ControlHook>>>,
    opts: &NodeOptions,
) -> Result<DropCounters, NodeError> {
    if agents.len() > 1 && opts.restart.resume {
        return Err(NodeError::BadSetup {
            process: Process::Agent(agents[0].0),
            reason: "--resume restarts one agent: give one --id".into(),
        });
    }
    let mut node = Node::open(opts)?;
    let result = agents_session(&mut node, agents, hooks, opts, false);
    let overflow = node.events.overflow();
    node.close();
    let mut drops = result?;
    drops.inbox_overflow = overflow;
    if drops.total() > 0 {
        tracing::warn!(?drops, "agent: dropped messages");
    }
    Ok(drops)
}

/// A running agent's session: its machine, its publisher, its checkpoints.
struct Agent {
    wire: Wire,
    machine: AgentMachine,
    publisher: Publisher<'static>,
    setup: AgentSetup,
    checkpoint: Option<PathBuf>,
    /// Real time: when the inputs held were published (`None` in lockstep).
    stamps: Option<Stamps>,
    /// The leader's session as this process trusts it (its lane).
    trusted_leader: Option<String>,
}

/// When the newest inputs an agent holds were published (real time).
#[derive(Debug, Default, Clone, Copy)]
struct Stamps {
    states: Option<SystemTime>,
    broadcast: Option<SystemTime>,
}

impl Agent {
    /// Publishes the controls the machine has, if any, checkpointing when due.
    fn poll(&mut self) -> Result<(), NodeError> {
        while let Some(c) = self.poll_control()? {
            self.wire.put(&self.publisher, &c)?;
        }
        Ok(())
    }

    /// The next control the machine has for the plant, if any (writing the
    /// checkpoints it says are due on the way).
    fn poll_control(&mut self) -> Result<Option<AgentControl>, NodeError> {
        loop {
            let now = self.wire.clock.now();
            match self.machine.poll(now).map_err(EngineError::from)? {
                None => return Ok(None),
                Some(AgentOutput::Checkpoint) => self.save()?,
                Some(AgentOutput::Control(c)) => {
                    let mut c = c.clone();
                    if let Some(st) = &self.stamps {
                        // The ages of the inputs this control was computed from.
                        let now = SystemTime::now();
                        let since = |s: Option<SystemTime>| s.map_or(f64::NAN, |s| age(now, s));
                        c.ages = Some(InputAgesAtUse { states: since(st.states), broadcast: since(st.broadcast) });
                    }
                    return Ok(Some(c));
                }
            }
        }
    }

    fn save(&self) -> Result<(), NodeError> {
        let Some(path) = &self.checkpoint else { return Ok(()) };
        let (step, controller) = self.machine.checkpoint();
        write_checkpoint(path, &AgentCheckpoint { setup: self.setup.clone(), step, controller })
    }

    /// The plant's catch-up: the machine replays it in its polls.
    fn catch_up(&mut self, msg: &Inbound) {
        let v = match codec::decode_checked::<CatchUp>(&msg.encoding, &msg.bytes()) {
            Ok(c) => {
                let v = self.machine.handle_catch_up(msg.sender.as_deref(), &c);
                if v.accepted() {
                    tracing::info!(from = c.steps.first().map(|s| s.step), at = c.at, "agent: catching up");
                }
                v
            }
            Err(_) => self.machine.handle_malformed(),
        };
        self.wire.note(self.machine.counters(), &msg.key, v);
    }
}

/// Joins as agent `id` and builds its machine (from its checkpoint when resuming).
fn join_agent(
    node: &Node,
    id: u32,
    source: &SetupSource<AgentSetup>,
    opts: &NodeOptions,
    hook: Option<Box<dyn ControlHook>>,
) -> Result<Joined, NodeError> {
    let process = Process::Agent(id);
    let checkpoint = opts.restart.checkpoint_dir.as_deref().map(|d| checkpoint_path(d, id));
    let saved = match (&checkpoint, opts.restart.resume) {
        (Some(path), true) => read_checkpoint(path)?,
        _ => None,
    };
    let resume_from = opts.restart.resume.then(|| saved.as_ref().map_or(0, |c| c.step));
    let (plant, setup, timing) = joined(node, process, opts, source, resume_from, |r| match r {
        SetupReply::Agent { plant, setup, timing } if setup.config.id == id => Some((plant, setup, timing)),
        _ => None,
    })?;
    let timeouts = Some(opts.timeouts());
    let mut machine = match &saved {
        Some(c) => {
            let path = checkpoint.clone().unwrap_or_default();
            if c.setup != setup {
                let reason = "written with another configuration than the plant's".to_string();
                return Err(NodeError::Checkpoint { path, reason });
            }
            tracing::info!(step = c.step, "agent: resuming from its checkpoint, with its learned weights");
            AgentMachine::resume(setup.config.clone(), setup.steps, &c.controller, c.step, timeouts)
                .ok_or(NodeError::Checkpoint { path, reason: "does not fit the configuration".into() })?
                .with_changes(setup.changes.clone(), setup.removed_at)
                .joining_at(setup.joins_at)
        }
        None => AgentMachine::new(setup.config.clone(), setup.steps, timeouts)
            .with_changes(setup.changes.clone(), setup.removed_at)
            .joining_at(setup.joins_at),
    };
    if timing.clock == Clock::Realtime {
        if opts.restart.resume {
            return Err(NodeError::BadSetup { process, reason: "a real-time run takes no restarts".into() });
        }
        machine = machine.realtime();
    }
    if checkpoint.is_some() {
        machine = machine.with_checkpoints();
    }
    if let Some(hook) = hook {
        machine = machine.with_control_hook(hook);
    }
    machine.expect_sender(Process::Plant, &plant);
    let realtime = timing.clock == Clock::Realtime;
    let publisher = node.data_publisher::<AgentControl>(keys::agent_control(&node.run, id), realtime)?;
    Ok(Joined { machine, publisher, setup, checkpoint, timing })
}

/// An agent that joined, before its session runs.
struct Joined {
    machine: AgentMachine,
    publisher: Publisher<'static>,
    setup: AgentSetup,
    checkpoint: Option<PathBuf>,
    timing: Timing,
}

fn agents_session(
    node: &mut Node,
    hosted: &[(u32, SetupSource<AgentSetup>)],
    hooks: Vec<Option<Box<dyn ControlHook>>>,
    opts: &NodeOptions,
    subscribed: bool,
) -> Result<DropCounters, NodeError> {
    // Every agent joins first; then one subscription per key any of them
    // takes (`subscribed`: the batch and the broadcast already are).
    let mut joined_agents = Vec::new();
    for ((id, source), hook) in hosted.iter().zip(hooks) {
        joined_agents.push(join_agent(node, *id, source, opts, hook)?);
    }
    let first = hosted[0].0;
    let timing = joined_agents[0].timing;
    let realtime = timing.clock == Clock::Realtime;
    let mut injector = injector_of(&timing, Process::Agent(first))?;
    if realtime {
        // Input ages need the publication instants; the end comes as the
        // plant's status (the last state may never arrive).
        node.stamped = true;
        node.subscribe(&keys::plant_status(&node.run))?;
        // Held-back ([network]) inputs come out on a timed wait: on time.
        super::set_timer_slack(super::TICK_TIMER_SLACK);
    }
    // Every state we take comes in the plant's one batch per step.
    if !subscribed {
        node.subscribe(&keys::step_states(&node.run))?;
        node.subscribe(&keys::leader_broadcast(&node.run))?;
    }
    if opts.restart.resume {
        node.subscribe(&keys::catch_up(&node.run, Process::Agent(hosted[0].0)))?;
    }
    node.watch_alive()?;
    let node: &Node = node;
    let agents: Vec<Agent> = joined_agents
        .into_iter()
        .map(|j| Agent {
            wire: node.wire.clone(),
            machine: j.machine,
            publisher: j.publisher,
            setup: j.setup,
            checkpoint: j.checkpoint,
            trusted_leader: None,
            stamps: realtime.then(Stamps::default),
        })
        .collect();
    let mut hosted = Hosted { wire: node.wire.clone(), agents, batch: None, pending: Vec::new(), realtime };
    for a in &mut hosted.agents {
        a.machine.start(node.clock.now());
        if !opts.restart.resume {
            a.save()?;
        }
    }
    let _tokens =
        hosted.agents.iter().map(|a| node.token(Process::Agent(a.machine.id()))).collect::<Result<Vec<_>, _>>()?;
    for a in &hosted.agents {
        let id = a.machine.id();
        tracing::info!(run = %node.run, agent = id, neighbours = ?&a.machine.state_sources()[1..], "agent: ready");
    }
    // Several agents send their controls of a step in one message.
    if hosted.agents.len() > 1 {
        let key = keys::step_controls(&node.run, hosted.agents[0].machine.id());
        hosted.batch = Some(node.data_publisher::<StepControls>(key, realtime)?);
    }
    hosted.pending.reserve(hosted.agents.len());
    // Lockstep, live from the start: the data is handled on the Zenoh thread
    // that delivers it. A restart's catch-up and a real-time run's held-back
    // inputs keep to this process's thread.
    let inline = !realtime && !opts.restart.resume && injector.is_none() && small_batches(&hosted);
    let mut hosted = if inline && !hosted.publish()? {
        let process = Process::Agent(hosted.agents[0].machine.id());
        run_inline(node, hosted, process)?
    } else {
        hosted
    };
    loop {
        if hosted.publish()? {
            break;
        }
        let now = node.clock.now();
        let deadline = hosted.deadline();
        // [network] on real links: the plant's batch and the broadcast, per
        // receiving process (the instance of its first agent).
        let link_of = |topic: &Topic| match topic {
            Topic::States => Some((Link::PlantState, u64::from(first) - 1)),
            Topic::Broadcast => Some((Link::LeaderBroadcast, u64::from(first) - 1)),
            _ => None,
        };
        let event = match node.wait_through(deadline, super::Spin::NONE, injector.as_mut(), link_of) {
            Wake::Deadline => {
                hosted.handle_timeouts(now).map_err(|f| failure(f, node))?;
                continue;
            }
            Wake::Event(e) => e,
        };
        match event {
            Event::Data { topic: Topic::CatchUp(_), msg, .. } => hosted.agents[0].catch_up(&msg),
            e => hosted.handle(e)?,
        }
    }
    if let Some(inj) = &injector {
        inj.log("agent");
    }
    for a in hosted.agents.iter().filter(|a| a.machine.idle() > 0) {
        // Real time: own states that came before every input had (start-up).
        tracing::info!(agent = a.machine.id(), idle = a.machine.idle(), "agent: states not answered");
    }
    // Lockstep: stay until the plant has our last control (it leaves
    // after recording it). Real time: the plant said it is done.
    if !realtime {
        linger_until_plant_leaves(node, Duration::from_secs(10));
    }
    let mut total = DropCounters::default();
    for a in &hosted.agents {
        node.integrity(Process::Agent(a.machine.id()), a.machine.counters())?;
        total.add(a.machine.counters());
    }
    Ok(total)
}

/// The largest control batch sent from Zenoh's thread, bytes: one Zenoh
/// batch (64 KiB) with room to spare. A larger message travels in
/// fragments, and past the link queue's two batches a fragment waits for
/// the very thread that would send it (`CongestionControl::Block`).
const INLINE_BATCH_MAX: usize = 32 * 1024;

/// Whether the hosted agents' batch of controls (wire.md: 45 + 16·dim bytes
/// a control in lockstep) stays under [`INLINE_BATCH_MAX`] (up to ~400
/// agents in a process at dim 2).
fn small_batches(hosted: &Hosted) -> bool {
    let dim = hosted.agents[0].setup.config.dim;
    hosted.agents.len() * (45 + 16 * dim) <= INLINE_BATCH_MAX
}

/// The hosted agents once they joined: what both of the process's loops
/// (its own thread's and the inline one) work on.
struct Hosted {
    wire: Wire,
    agents: Vec<Agent>,
    /// Several agents send their controls of a step in one message.
    batch: Option<Publisher<'static>>,
    pending: Vec<AgentControl>,
    realtime: bool,
}

impl Hosted {
    /// Publishes the controls the machines have; whether every hosted
    /// agent has finished.
    fn publish(&mut self) -> Result<bool, NodeError> {
        match &self.batch {
            None => self.agents[0].poll()?,
            Some(publisher) => {
                for a in &mut self.agents {
                    self.pending.extend(a.poll_control()?);
                }
                let pending = &mut self.pending;
                // Every hosted agent answers the same inputs: in lockstep the
                // batch is whole once each has its control of the step. In
                // real time nothing waits: what this event produced goes out
                // now, one batch per step (an agent that never heard the
                // leader yet answers nothing).
                if self.realtime && !pending.is_empty() {
                    pending.sort_by_key(|c| c.step);
                    while !pending.is_empty() {
                        let step = pending[0].step;
                        let cut = pending.iter().position(|c| c.step != step).unwrap_or(pending.len());
                        let controls: Vec<AgentControl> = pending.drain(..cut).collect();
                        self.wire.put(publisher, &StepControls { step, controls })?;
                    }
                } else if !pending.is_empty()
                    && self.agents.iter().all(|a| {
                        // A machine done (removed by a scenario event) sends no more.
                        a.machine.finished() || pending.iter().any(|c| c.agent == a.machine.id())
                    })
                {
                    let step = pending[0].step;
                    debug_assert!(pending.iter().all(|c| c.step == step), "hosted agents out of step");
                    self.wire.put(publisher, &StepControls { step, controls: std::mem::take(pending) })?;
                }
            }
        }
        Ok(self.agents.iter().all(|a| a.machine.finished()))
    }

    fn handle(&mut self, event: Event) -> Result<(), NodeError> {
        handle(&mut self.agents, &self.wire, event)
    }
}

impl Driven for Hosted {
    fn handle_and_publish(&mut self, event: Event) -> Result<bool, NodeError> {
        self.handle(event)?;
        self.publish()
    }

    /// The earliest deadline of the hosted machines.
    fn deadline(&self) -> Option<Duration> {
        self.agents.iter().filter_map(|a| a.machine.poll_timeout()).min()
    }

    fn handle_timeouts(&mut self, now: Duration) -> Result<(), formation_core::protocol::Failure> {
        self.agents.iter_mut().try_for_each(|a| a.machine.handle_timeout(now))
    }
}

/// A publication instant as a machine's tag (nanoseconds since the epoch), and back.
fn tag_of(stamp: Option<SystemTime>) -> Option<u64> {
    stamp.and_then(|s| s.duration_since(UNIX_EPOCH).ok()).and_then(|d| u64::try_from(d.as_nanos()).ok())
}

fn stamp_of(tag: Option<u64>) -> Option<SystemTime> {
    tag.map(|t| UNIX_EPOCH + Duration::from_nanos(t))
}

/// What a hosted agent's machine took: its verdicts noted (the held
/// broadcasts' under the broadcast key), the real-time stamps kept, and the
/// leader's session the plant named trusted.
fn took(node: &Wire, a: &mut Agent, key: &str, taken: Taken, stamp: Option<SystemTime>) {
    node.note(a.machine.counters(), key, taken.verdict);
    if let Some(v) = taken.held {
        node.note(a.machine.counters(), &keys::leader_broadcast(&node.run), v);
    }
    if let Some(named) = a.machine.sender_of(Process::Leader) {
        if a.trusted_leader.as_deref() != Some(named) {
            // Its broadcasts then travel in the trusted lane too.
            node.trust(named);
            a.trusted_leader = Some(named.to_owned());
        }
    }
    if let Some(st) = &mut a.stamps {
        if taken.own_state {
            st.states = stamp;
            if let Some(s) = stamp {
                a.machine.handle_own_age(age(SystemTime::now(), s));
            }
        }
        if let Some(TakenBroadcast { tag }) = taken.broadcast {
            st.broadcast = stamp_of(tag);
        }
    }
}

/// One event for the hosted agents: the plant's batch and a broadcast to
/// each machine's intake, a presence and the plant's status to all.
fn handle(agents: &mut [Agent], node: &Wire, event: Event) -> Result<(), NodeError> {
    match event {
        Event::Alive { process, present } => {
            for a in agents {
                a.machine.handle_presence(process, present, node.clock.now())?;
            }
        }
        Event::Data { topic: Topic::States, msg, .. } => {
            // A batch whose states are not all of its step does not decode.
            let batch = decode::<StepStates>(&msg.key, &msg.encoding, &msg.bytes())
                .filter(|b| b.states.iter().all(|st| st.step == b.step));
            let Some(batch) = batch else {
                let v = agents[0].machine.handle_malformed();
                node.note(agents[0].machine.counters(), &msg.key, v);
                return Ok(());
            };
            for a in agents.iter_mut() {
                let taken = a.machine.receive_batch(msg.sender.as_deref(), &batch);
                took(node, a, &msg.key, taken, msg.stamp);
            }
        }
        Event::Data { topic: Topic::Status, msg, .. } => {
            // Real time: the plant's last tick is done (the machines take its own status only).
            let Some(status) = decode::<PlantStatus>(&msg.key, &msg.encoding, &msg.bytes()) else {
                let v = agents[0].machine.handle_malformed();
                node.note(agents[0].machine.counters(), &msg.key, v);
                return Ok(());
            };
            for a in agents.iter_mut() {
                let v = a.machine.handle_status(msg.sender.as_deref(), &status);
                node.note(a.machine.counters(), &msg.key, v);
            }
        }
        Event::Data { topic: Topic::Broadcast, msg, .. } => {
            let Some(b) = decode::<LeaderBroadcast>(&msg.key, &msg.encoding, &msg.bytes()) else {
                for a in agents.iter_mut() {
                    let v = a.machine.handle_malformed();
                    node.note(a.machine.counters(), &msg.key, v);
                }
                return Ok(());
            };
            for a in agents.iter_mut() {
                let taken = a.machine.receive_broadcast(msg.sender.as_deref(), &b, tag_of(msg.stamp));
                took(node, a, &msg.key, taken, msg.stamp);
            }
        }
        _ => {}
    }
    Ok(())
}
