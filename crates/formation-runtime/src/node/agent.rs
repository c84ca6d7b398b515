//! An agent process, and its checkpoints.

use super::{
    failure, feed, joined, linger_until_plant_leaves, Event, Inbound, Node, NodeError, NodeOptions, SetupSource, Wake,
};
use crate::codec;
use crate::keys::{self, Process, Topic};
use crate::output::DropCounters;
use formation_core::engine::EngineError;
use formation_core::messages::{
    AgentCheckpoint, AgentControl, AgentSetup, AgentState, CatchUp, LeaderBroadcast, SetupReply,
};
use formation_core::protocol::{AgentMachine, AgentOutput, Machine, CHECKPOINT_EVERY};
use std::path::{Path, PathBuf};
use std::time::Duration;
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

/// A running agent's session: its machine, its publisher, its checkpoints.
struct Agent<'a> {
    node: &'a Node,
    machine: AgentMachine,
    publisher: Publisher<'static>,
    setup: AgentSetup,
    checkpoint: Option<PathBuf>,
    /// Controls of steps before this one are already applied (a catch-up).
    send_from: u64,
}

impl Agent<'_> {
    /// Publishes the control the machine has, if any, and checkpoints.
    fn poll(&mut self) -> Result<(), NodeError> {
        let now = self.node.clock.now();
        if let Some(AgentOutput::Control(c)) = self.machine.poll(now).map_err(EngineError::from)? {
            if c.step >= self.send_from {
                self.node.put(&self.publisher, c)?;
            }
            if self.machine.step() % CHECKPOINT_EVERY == 0 {
                self.save()?;
            }
        }
        Ok(())
    }

    fn save(&self) -> Result<(), NodeError> {
        let Some(path) = &self.checkpoint else { return Ok(()) };
        let (step, controller) = self.machine.checkpoint();
        write_checkpoint(path, &AgentCheckpoint { setup: self.setup.clone(), step, controller })
    }

    /// Replays the inputs the plant kept for us, step by step, sending only
    /// the controls the plant does not have yet.
    fn catch_up(&mut self, msg: &Inbound, plant: &str) -> Result<(), NodeError> {
        if msg.sender.as_deref() != Some(plant) {
            self.machine.counters_mut().count(formation_core::protocol::Verdict::Impostor);
            return Ok(());
        }
        let Ok(c) = codec::decode_checked::<CatchUp>(&msg.encoding, &msg.payload) else {
            self.machine.handle_malformed();
            return Ok(());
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
        Ok(())
    }
}

fn agent_session(
    node: &mut Node,
    id: u32,
    source: &SetupSource<AgentSetup>,
    opts: &NodeOptions,
) -> Result<DropCounters, NodeError> {
    let process = Process::Agent(id);
    let checkpoint = opts.restart.checkpoint_dir.as_deref().map(|d| checkpoint_path(d, id));
    let saved = match (&checkpoint, opts.restart.resume) {
        (Some(path), true) => read_checkpoint(path)?,
        _ => None,
    };
    let resume_from = opts.restart.resume.then(|| saved.as_ref().map_or(0, |c| c.step));
    let (plant, setup) = joined(node, process, opts, source, resume_from, |r| match r {
        SetupReply::Agent { plant, setup } if setup.id == id => Some((plant, setup)),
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
    machine.expect_sender(Process::Plant, &plant);
    for &j in machine.state_sources() {
        node.subscribe(&keys::agent_state(&node.run, j))?;
    }
    node.subscribe(&keys::leader_broadcast(&node.run))?;
    node.subscribe(&keys::catch_up(&node.run, process))?;
    node.watch_alive()?;
    let publisher = node.publisher::<AgentControl>(keys::agent_control(&node.run, id))?;
    machine.start(node.clock.now());
    let mut agent = Agent { node, machine, publisher, setup, checkpoint, send_from: 0 };
    if !opts.restart.resume {
        agent.save()?;
    }
    let _token = node.token(process)?;
    tracing::info!(run = %node.run, agent = id, neighbours = ?&agent.machine.state_sources()[1..], "agent: ready");
    // A restarted agent is behind the run until its catch-up: live messages
    // wait for it (they are for a later step than its machine's).
    let mut waiting: Option<Vec<Event>> = opts.restart.resume.then(Vec::new);
    loop {
        agent.poll()?;
        let machine = &mut agent.machine;
        if machine.finished() {
            linger_until_plant_leaves(node, Duration::from_secs(10));
            node.integrity(process, machine.counters())?;
            return Ok(machine.counters().clone());
        }
        let now = node.clock.now();
        let event = match node.wait(machine.poll_timeout()) {
            Wake::Deadline => {
                machine.handle_timeout(now).map_err(|f| failure(f, node))?;
                continue;
            }
            Wake::Event(e) => e,
        };
        match event {
            Event::Data { topic: Topic::CatchUp(_), msg, .. } => {
                agent.catch_up(&msg, &plant)?;
                for e in waiting.take().unwrap_or_default() {
                    handle(&mut agent.machine, node, e)?;
                }
            }
            e @ Event::Data { .. } if waiting.is_some() => waiting.as_mut().expect("checked").push(e),
            e => handle(machine, node, e)?,
        }
    }
}

/// One event for the agent's machine.
fn handle(machine: &mut AgentMachine, node: &Node, event: Event) -> Result<(), NodeError> {
    match event {
        Event::Alive { process, present } => machine.handle_presence(process, present, node.clock.now())?,
        Event::Data { topic: Topic::State(j), msg, .. } => {
            feed(node, machine, &msg, |m, from, st: &AgentState| m.handle_state(j, from, st))
        }
        Event::Data { topic: Topic::Broadcast, msg, .. } => {
            feed(node, machine, &msg, |m, from, b: &LeaderBroadcast| m.handle_broadcast(from, b))
        }
        _ => {}
    }
    Ok(())
}
