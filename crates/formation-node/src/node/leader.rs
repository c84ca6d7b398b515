//! The leader process.

use super::{
    failure, feed, injector_of, joined, linger_until_plant_leaves, run_inline, Driven, Event, Node, NodeError,
    NodeOptions, SetupSource, Wake, Wire,
};
use crate::keys::{self, Process, Topic};
use crate::output::DropCounters;
use formation_core::engine::EngineError;
use formation_core::messages::{
    AgentState, CatchUp, Clock, LeaderBroadcast, LeaderSetup, PlantStatus, SetupReply, StepStates,
};
use formation_core::network::Link;
use formation_core::protocol::{FollowsPlant, LeaderMachine, LeaderOutput, Machine, Verdict};
use std::time::Duration;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Publisher;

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
    let resume_from = opts.restart.resume.then_some(0);
    let (plant, setup, timing) = joined(node, Process::Leader, opts, source, resume_from, |r| match r {
        SetupReply::Leader { plant, setup, timing } => Some((plant, setup, timing)),
        _ => None,
    })?;
    let realtime = timing.clock == Clock::Realtime;
    let mut injector = injector_of(&timing, Process::Leader)?;
    let mut machine = LeaderMachine::new(
        setup.leader(),
        setup.leader_agent,
        setup.agents,
        setup.dim as usize,
        setup.steps,
        Some(opts.timeouts()),
    )
    .with_handovers(setup.handovers.clone());
    if realtime {
        if opts.restart.resume {
            return Err(NodeError::BadSetup {
                process: Process::Leader,
                reason: "a real-time run takes no restarts".into(),
            });
        }
        machine = machine.realtime();
        node.stamped = true;
        node.subscribe(&keys::plant_status(&node.run))?;
        super::set_timer_slack(super::TICK_TIMER_SLACK);
    }
    machine.expect_sender(Process::Plant, &plant);
    if setup.from_batch {
        node.subscribe(&keys::step_states(&node.run))?;
    } else {
        node.subscribe(&keys::agent_state(&node.run, setup.leader_agent))?;
    }
    // A restarted leader learns from the plant which step the run is at.
    node.subscribe(&keys::catch_up(&node.run, Process::Leader))?;
    node.watch_alive()?;
    let publisher = node.data_publisher::<LeaderBroadcast>(keys::leader_broadcast(&node.run), realtime)?;
    machine.start(node.clock.now());
    tracing::info!(run = %node.run, "leader: waiting for the plant and {} agents", setup.agents);
    let mut leader = Leader { wire: node.wire.clone(), machine, publisher, token: None };
    // Lockstep once joined, live from the start: the tracking agent's state
    // is handled on the Zenoh thread that delivers it (a restart's catch-up
    // and a real-time run's held-back inputs keep to this thread).
    let inline = !realtime && !opts.restart.resume && injector.is_none();
    let result = loop {
        if leader.publish(node)? {
            if let Some(inj) = &injector {
                inj.log("leader");
            }
            if !realtime {
                linger_until_plant_leaves(node, Duration::from_secs(10));
            }
            break Ok(());
        }
        if inline && leader.token.is_some() {
            leader = run_inline(node, leader, Process::Leader)?;
            continue;
        }
        let now = node.clock.now();
        // [network] on real links: the tracking agent's state is instance N of plant_state.
        let link_of =
            |topic: &Topic| matches!(topic, Topic::State(_)).then_some((Link::PlantState, u64::from(setup.agents)));
        match node.wait_through(leader.machine.poll_timeout(), super::Spin::NONE, injector.as_mut(), link_of) {
            Wake::Deadline => {
                if let Err(f) = leader.machine.handle_timeout(now) {
                    break Err(failure(f, node));
                }
            }
            Wake::Event(e) => leader.handle(e)?,
        }
    };
    drop(leader.token.take());
    result?;
    node.integrity(Process::Leader, leader.machine.counters())?;
    Ok(leader.machine.counters().clone())
}

/// The leader once it runs: its machine, its publisher, its token.
struct Leader {
    wire: Wire,
    machine: LeaderMachine,
    publisher: Publisher<'static>,
    token: Option<LivelinessToken>,
}

impl Leader {
    /// Publishes the broadcasts the machine has and declares our token
    /// when it says so (never inline: `node` is the process's own);
    /// whether the run is over for us.
    fn publish(&mut self, node: &Node) -> Result<bool, NodeError> {
        while let Some(out) = self.machine.poll(node.clock.now()).map_err(EngineError::from)? {
            match out {
                // Our broadcast must reach every agent: our token only once they all hear us.
                LeaderOutput::Join => self.token = Some(node.token(Process::Leader)?),
                LeaderOutput::Broadcast(b) => node.put(&self.publisher, b)?,
            }
        }
        Ok(self.machine.finished())
    }

    fn handle(&mut self, event: Event) -> Result<(), NodeError> {
        let (machine, wire) = (&mut self.machine, &self.wire);
        match event {
            Event::Alive { process, present } => machine.handle_presence(process, present, wire.clock.now())?,
            Event::Data { topic: Topic::State(j), msg, .. } => {
                feed(wire, machine, &msg, |m, from, st: &AgentState| m.handle_state(j, from, st))
            }
            // The tracking agent can change (`from_batch`): its state, from
            // the batch that names every change first.
            Event::Data { topic: Topic::States, msg, .. } => feed(wire, machine, &msg, |m, from, b: &StepStates| {
                if let Some(r) = &b.reschedule {
                    m.reschedule(from, r);
                }
                let j = m.tracking_at(b.step);
                match b.states.get(j as usize - 1) {
                    Some(st) => m.handle_state(j, from, st),
                    None => Verdict::Malformed,
                }
            }),
            Event::Data { topic: Topic::CatchUp(_), msg, .. } => feed(wire, machine, &msg, |m, from, c: &CatchUp| {
                let v = m.handle_catch_up(from, c);
                if v.accepted() {
                    tracing::info!(at = c.at, "leader: rejoining the run");
                }
                v
            }),
            Event::Data { topic: Topic::Status, msg, .. } => {
                feed(wire, machine, &msg, |m, from, s: &PlantStatus| m.handle_status(from, s))
            }
            _ => {}
        }
        Ok(())
    }
}

impl Driven for Leader {
    fn handle_and_publish(&mut self, event: Event) -> Result<bool, NodeError> {
        self.handle(event)?;
        // Joined already: the machine only has broadcasts now.
        while let Some(out) = self.machine.poll(self.wire.clock.now()).map_err(EngineError::from)? {
            if let LeaderOutput::Broadcast(b) = out {
                self.wire.put(&self.publisher, b)?;
            }
        }
        Ok(self.machine.finished())
    }

    fn deadline(&self) -> Option<Duration> {
        self.machine.poll_timeout()
    }

    fn handle_timeouts(&mut self, now: Duration) -> Result<(), formation_core::protocol::Failure> {
        self.machine.handle_timeout(now)
    }
}
