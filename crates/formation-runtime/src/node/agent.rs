//! An agent process.

use super::{failure, feed, joined, linger_until_plant_leaves, Event, Node, NodeError, NodeOptions, SetupSource, Wake};
use crate::keys::{self, Process, Topic};
use crate::output::DropCounters;
use formation_core::engine::EngineError;
use formation_core::messages::{AgentControl, AgentSetup, AgentState, LeaderBroadcast, SetupReply};
use formation_core::protocol::{AgentMachine, AgentOutput, Machine};
use std::time::Duration;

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
    let (plant, setup) = joined(node, process, opts, source, |r| match r {
        SetupReply::Agent { plant, setup } if setup.id == id => Some((plant, setup)),
        _ => None,
    })?;
    let mut machine = AgentMachine::new(setup.config(), setup.steps, Some(opts.timeouts()));
    machine.expect_sender(Process::Plant, &plant);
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
            node.put(&publisher, c)?;
        }
        if machine.finished() {
            linger_until_plant_leaves(node, Duration::from_secs(10));
            node.integrity(process, machine.counters())?;
            return Ok(machine.counters().clone());
        }
        let now = node.clock.now();
        match node.wait(machine.poll_timeout()) {
            Wake::Deadline => machine.handle_timeout(now).map_err(|f| failure(f, node))?,
            Wake::Event(Event::Alive { process, present }) => {
                machine.handle_presence(process, present, node.clock.now())?
            }
            Wake::Event(Event::Data { topic: Topic::State(j), msg, .. }) => {
                feed(node, &mut machine, &msg, |m, from, st: &AgentState| m.handle_state(j, from, st))
            }
            Wake::Event(Event::Data { topic: Topic::Broadcast, msg, .. }) => {
                feed(node, &mut machine, &msg, |m, from, b: &LeaderBroadcast| m.handle_broadcast(from, b))
            }
            Wake::Event(_) => {}
        }
    }
}
