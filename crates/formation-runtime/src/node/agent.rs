//! An agent process, and its checkpoints.

use super::{
    age, decode, failure, feed, injector_of, joined, linger_until_plant_leaves, run_inline, Driven, Event, Inbound,
    Node, NodeError, NodeOptions, SetupSource, Wake, Wire,
};
use crate::codec;
use crate::keys::{self, Process, Topic};
use crate::output::DropCounters;
use formation_core::engine::EngineError;
use formation_core::messages::{
    AgentCheckpoint, AgentControl, AgentSetup, CatchUp, Clock, InputAgesAtUse, LeaderBroadcast, PlantStatus,
    SetupReply, StepControls, StepStates, Timing,
};
use formation_core::network::Link;
use formation_core::protocol::{AgentMachine, AgentOutput, FollowsPlant, Machine, CHECKPOINT_EVERY};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};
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

/// A process hosting several agents on one Zenoh session (`agent --ids`):
/// each is still its own machine with its own keys, its own liveliness token
/// and its own join; the process subscribes once to every state key any of
/// them takes and hands each message to exactly the agents that take it.
/// Returns the counters summed over the agents.
pub fn run_agents(agents: &[(u32, SetupSource<AgentSetup>)], opts: &NodeOptions) -> Result<DropCounters, NodeError> {
    if agents.len() > 1 && opts.restart.resume {
        return Err(NodeError::BadSetup {
            process: Process::Agent(agents[0].0),
            reason: "--resume restarts one agent: give one --id".into(),
        });
    }
    let mut node = Node::open(opts)?;
    let result = agents_session(&mut node, agents, opts);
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
    /// Controls of steps before this one are already applied (a catch-up).
    send_from: u64,
    /// A checkpoint of the start of this step is due; it is written when the
    /// plant's batch of the step arrives, which proves the plant has our
    /// control of the step before (a checkpoint ahead of the plant could not
    /// be resumed: nobody would have that control).
    checkpoint_due: Option<u64>,
    /// Real time: when the inputs held were published (`None` in lockstep).
    stamps: Option<Stamps>,
}

/// When the newest inputs an agent holds were published (real time).
#[derive(Debug, Default, Clone, Copy)]
struct Stamps {
    states: Option<SystemTime>,
    broadcast: Option<SystemTime>,
}

impl Agent {
    /// Publishes the control the machine has, if any, and checkpoints.
    fn poll(&mut self) -> Result<(), NodeError> {
        if let Some(c) = self.poll_control()? {
            self.wire.put(&self.publisher, &c)?;
        }
        Ok(())
    }

    /// The control the machine has for the plant, if any (checkpointing
    /// first when one is due).
    fn poll_control(&mut self) -> Result<Option<AgentControl>, NodeError> {
        let now = self.wire.clock.now();
        let Some(AgentOutput::Control(c)) = self.machine.poll(now).map_err(EngineError::from)? else {
            return Ok(None);
        };
        let mut c = (c.step >= self.send_from).then(|| c.clone());
        if let (Some(c), Some(st)) = (&mut c, &self.stamps) {
            // The ages of the inputs this control was computed from.
            let now = SystemTime::now();
            let since = |s: Option<SystemTime>| s.map_or(f64::NAN, |s| age(now, s));
            c.ages = Some(InputAgesAtUse { states: since(st.states), broadcast: since(st.broadcast) });
        }
        if self.checkpoint.is_some() && self.machine.step() % CHECKPOINT_EVERY == 0 {
            self.checkpoint_due = Some(self.machine.step());
        }
        Ok(c)
    }

    fn save(&self) -> Result<(), NodeError> {
        let Some(path) = &self.checkpoint else { return Ok(()) };
        let (step, controller) = self.machine.checkpoint();
        write_checkpoint(path, &AgentCheckpoint { setup: self.setup.clone(), step, controller })
    }

    /// Replays the inputs the plant kept for us, step by step, sending only
    /// the controls the plant does not have yet.
    /// Whether it was the plant's catch-up and was applied.
    fn catch_up(&mut self, msg: &Inbound, plant: &str) -> Result<bool, NodeError> {
        let v = self.machine.handle_from_plant(msg.sender.as_deref());
        if !v.accepted() {
            self.wire.note(self.machine.counters(), &msg.key, v);
            return Ok(false);
        }
        let Ok(c) = codec::decode_checked::<CatchUp>(&msg.encoding, &msg.payload) else {
            let v = self.machine.handle_malformed();
            self.wire.note(self.machine.counters(), &msg.key, v);
            return Ok(false);
        };
        self.send_from = c.at;
        tracing::info!(from = c.steps.first().map(|s| s.step), at = c.at, "agent: catching up");
        for step in &c.steps {
            for st in &step.states {
                self.machine.handle_state(st.agent, Some(plant), st);
            }
            if let Some(b) = &step.broadcast {
                self.machine.handle_broadcast(None, b);
            }
            self.poll()?;
        }
        Ok(true)
    }
}

/// Joins as agent `id` and builds its machine (from its checkpoint when resuming).
fn join_agent(
    node: &Node,
    id: u32,
    source: &SetupSource<AgentSetup>,
    opts: &NodeOptions,
) -> Result<(String, Joined), NodeError> {
    let process = Process::Agent(id);
    let checkpoint = opts.restart.checkpoint_dir.as_deref().map(|d| checkpoint_path(d, id));
    let saved = match (&checkpoint, opts.restart.resume) {
        (Some(path), true) => read_checkpoint(path)?,
        _ => None,
    };
    let resume_from = opts.restart.resume.then(|| saved.as_ref().map_or(0, |c| c.step));
    let (plant, setup, timing) = joined(node, process, opts, source, resume_from, |r| match r {
        SetupReply::Agent { plant, setup, timing } if setup.id == id => Some((plant, setup, timing)),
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
            AgentMachine::resume(setup.config(), setup.steps, &c.controller, c.step, timeouts)
                .ok_or(NodeError::Checkpoint { path, reason: "does not fit the configuration".into() })?
        }
        None => AgentMachine::new(setup.config(), setup.steps, timeouts),
    };
    if timing.clock == Clock::Realtime {
        if opts.restart.resume {
            return Err(NodeError::BadSetup { process, reason: "a real-time run takes no restarts".into() });
        }
        machine = machine.realtime();
    }
    machine.expect_sender(Process::Plant, &plant);
    let realtime = timing.clock == Clock::Realtime;
    let publisher = node.data_publisher::<AgentControl>(keys::agent_control(&node.run, id), realtime)?;
    Ok((plant, Joined { machine, publisher, setup, checkpoint, timing }))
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
    opts: &NodeOptions,
) -> Result<DropCounters, NodeError> {
    // Every agent joins first; then one subscription per key any of them takes.
    let mut joined_agents = Vec::new();
    for (id, source) in hosted {
        joined_agents.push(join_agent(node, *id, source, opts)?);
    }
    let plant = joined_agents[0].0.clone();
    let first = hosted[0].0;
    let timing = joined_agents[0].1.timing;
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
    node.subscribe(&keys::step_states(&node.run))?;
    node.subscribe(&keys::leader_broadcast(&node.run))?;
    if opts.restart.resume {
        node.subscribe(&keys::catch_up(&node.run, Process::Agent(hosted[0].0)))?;
    }
    node.watch_alive()?;
    let node: &Node = node;
    let agents: Vec<Agent> = joined_agents
        .into_iter()
        .map(|(_, j)| Agent {
            wire: node.wire.clone(),
            machine: j.machine,
            publisher: j.publisher,
            setup: j.setup,
            checkpoint: j.checkpoint,
            send_from: 0,
            checkpoint_due: None,
            stamps: realtime.then(Stamps::default),
        })
        .collect();
    let mut hosted = Hosted {
        wire: node.wire.clone(),
        agents,
        intake: Intake { plant: plant.clone(), last_batch: None, held: Vec::new() },
        batch: None,
        pending: Vec::new(),
        realtime,
    };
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
    // A restarted agent is behind the run until its catch-up: live messages
    // wait for it (they are for a later step than its machine's).
    let mut waiting: Option<Vec<Event>> = opts.restart.resume.then(Vec::new);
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
        let event = match node.wait_through(deadline, injector.as_mut(), link_of) {
            Wake::Deadline => {
                hosted.handle_timeouts(now).map_err(|f| failure(f, node))?;
                continue;
            }
            Wake::Event(e) => e,
        };
        match event {
            Event::Data { topic: Topic::CatchUp(_), msg, .. } => {
                if hosted.agents[0].catch_up(&msg, &plant)? {
                    // The catch-up held the states of its last step: the
                    // plant's batch of that step (naming the leader) is not new.
                    hosted.intake.last_batch = Some(hosted.agents[0].send_from);
                    for e in waiting.take().unwrap_or_default() {
                        hosted.handle(e)?;
                    }
                }
            }
            e @ Event::Data { .. } if waiting.is_some() => waiting.as_mut().expect("checked").push(e),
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
    let dim = hosted.agents[0].setup.config().dim;
    hosted.agents.len() * (45 + 16 * dim) <= INLINE_BATCH_MAX
}

/// The hosted agents once they joined: what both of the process's loops
/// (its own thread's and the inline one) work on.
struct Hosted {
    wire: Wire,
    agents: Vec<Agent>,
    intake: Intake,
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
                } else if pending.len() == self.agents.len() {
                    let step = pending[0].step;
                    debug_assert!(pending.iter().all(|c| c.step == step), "hosted agents out of step");
                    self.wire.put(publisher, &StepControls { step, controls: std::mem::take(pending) })?;
                }
            }
        }
        Ok(self.agents.iter().all(|a| a.machine.finished()))
    }

    fn handle(&mut self, event: Event) -> Result<(), NodeError> {
        handle(&mut self.agents, &self.wire, event, &mut self.intake)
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

/// A broadcast for every hosted agent, checked against the leader's session.
fn offer_broadcast(agents: &mut [Agent], node: &Wire, msg: &Inbound) {
    for a in agents {
        let mut used = false;
        feed(node, &mut a.machine, msg, |m, from, b: &LeaderBroadcast| {
            let v = m.handle_broadcast(from, b);
            used = v.accepted();
            v
        });
        if let (true, Some(st)) = (used, &mut a.stamps) {
            st.broadcast = msg.stamp;
        }
    }
}

/// Broadcasts held until the plant's next batch names their sender, at most.
const HELD_BROADCASTS: usize = 1024;

/// What the hosted agents' intake keeps between events.
struct Intake {
    /// The plant's session.
    plant: String,
    /// The step of the plant's last batch: a batch of the same step again is
    /// the plant naming the leader anew (a restart), not new states.
    last_batch: Option<u64>,
    /// Broadcasts from a session other than the leader the plant named
    /// (none named yet, or a restarted leader's new one): held until the
    /// plant's next batch, then checked against the leader it names (a
    /// broadcast is never taken unchecked).
    held: Vec<Inbound>,
}

/// One event for the hosted agents: a state goes to those that take it, a
/// broadcast and a presence to all.
fn handle(agents: &mut [Agent], node: &Wire, event: Event, intake: &mut Intake) -> Result<(), NodeError> {
    let plant = intake.plant.as_str();
    match event {
        Event::Alive { process, present } => {
            for a in agents {
                a.machine.handle_presence(process, present, node.clock.now())?;
            }
        }
        Event::Data { topic: Topic::States, msg, .. } => {
            // A batch whose states are not all of its step does not decode.
            let batch = decode::<StepStates>(&msg.key, &msg.encoding, &msg.payload)
                .filter(|b| b.states.iter().all(|st| st.step == b.step));
            let Some(batch) = batch else {
                let v = agents[0].machine.handle_malformed();
                node.note(agents[0].machine.counters(), &msg.key, v);
                return Ok(());
            };
            if msg.sender.as_deref() == Some(plant) {
                for a in agents.iter_mut() {
                    if a.checkpoint_due.is_some_and(|d| batch.step >= d) && a.machine.step() == batch.step {
                        a.save()?;
                        a.checkpoint_due = None;
                    }
                }
                // The plant vouches for the leader's session.
                let known = agents[0].machine.sender_of(Process::Leader);
                if !batch.leader.is_empty() && known != Some(batch.leader.as_str()) {
                    // Its broadcasts then travel in the trusted lane too.
                    node.trust(&batch.leader);
                    for a in agents.iter_mut() {
                        a.machine.expect_sender(Process::Leader, &batch.leader);
                    }
                }
                // Broadcasts held since the last batch are checked against
                // the leader this one names (a forger's are impostors now).
                for msg in std::mem::take(&mut intake.held) {
                    offer_broadcast(agents, node, &msg);
                }
                if intake.last_batch == Some(batch.step) {
                    return Ok(());
                }
                intake.last_batch = Some(batch.step);
            }
            for st in &batch.states {
                for a in agents.iter_mut().filter(|a| a.machine.state_sources().contains(&st.agent)) {
                    let v = a.machine.handle_state(st.agent, msg.sender.as_deref(), st);
                    if let (true, Some(stamps)) = (v.accepted() && st.agent == a.machine.id(), &mut a.stamps) {
                        stamps.states = msg.stamp;
                    }
                    node.note(a.machine.counters(), &msg.key, v);
                }
            }
        }
        Event::Data { topic: Topic::Status, msg, .. } => {
            // Real time: the plant's last tick is done (the machines take its own status only).
            let Some(status) = decode::<PlantStatus>(&msg.key, &msg.encoding, &msg.payload) else {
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
            // From the leader the plant named: used. From any other session
            // (before the plant named one, or a restarted leader whose new
            // session the plant's next batch will name): held until that batch.
            if msg.sender.is_some() && agents[0].machine.sender_of(Process::Leader) == msg.sender.as_deref() {
                offer_broadcast(agents, node, &msg);
            } else if intake.held.len() < HELD_BROADCASTS {
                intake.held.push(msg);
            } else {
                tracing::warn!(
                    key = msg.key,
                    "agent: too many broadcasts from a session the plant has not named; dropped"
                );
            }
        }
        _ => {}
    }
    Ok(())
}
