//! The plant process.

use super::{decode, failure, feed, Event, Node, NodeError, NodeOptions, Wake};
use crate::codec;
use crate::keys::{self, Process, Topic};
use crate::output::{self, DropCounters, RunRecorder, SummaryFile};
use formation_core::engine::EngineError;
use formation_core::messages::{
    AgentControl, AgentState, CatchUp, JoinRequest, LeaderBroadcast, Phase, PlantStatus, SetupReply, StepControls,
    StepStates,
};
use formation_core::plant::Plant;
use formation_core::protocol::{JoinVerdict, Machine, PlantMachine, StepEnd};
use formation_core::scenario::Scenario;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};
use zenoh::pubsub::Publisher;
use zenoh::query::Query;
use zenoh::Wait;

/// What the plant reports when it stops.
#[derive(Debug)]
pub struct PlantOutcome {
    /// Rows written.
    pub rows: u64,
    /// Messages dropped.
    pub drops: DropCounters,
}

fn status(node: &Node, publisher: &Publisher<'_>, step: u64, t: f64, ade: f64, sigma_min: f64, phase: Phase) {
    if let Err(e) = node.put(publisher, &PlantStatus { step, t, ade, sigma_min, phase }) {
        tracing::warn!("status: {e}");
    }
}

/// The plant process: owns simulated time, integrates eq. (1) for every agent,
/// hands every other process its configuration, records `timeseries.csv` and
/// `summary.json` in `out`.
pub fn run_plant(
    scenario: &Scenario,
    opts: &NodeOptions,
    out: &Path,
    record: Option<&Path>,
) -> Result<PlantOutcome, NodeError> {
    let t = &scenario.raw.time;
    let plant =
        Plant::new(scenario.plant_agents(), t.control_period, t.substeps, t.method).map_err(EngineError::from)?;
    let mut machine = PlantMachine::new(plant, scenario.steps, Some(opts.timeouts()));
    if let Some(wait) = opts.restart.rejoin {
        machine.hold_on_loss(wait);
        let neighbors = (1..=scenario.agent_count() as u32)
            .map(|i| {
                let config = scenario.agent_config(i).expect("ids come from the agent list");
                config.neighbors.iter().map(|n| n.id).collect()
            })
            .collect();
        machine.set_routes(neighbors, scenario.leader_agent());
    }
    // The output directory first: whatever fails from here on (a port in use,
    // a process that never shows up) is written down in summary.json.
    let mut recorder = RunRecorder::create(scenario, out)?;
    if let Some(file) = record {
        // The run id in use, so the channels are the keys of this run.
        recorder.record_mcap(file, opts.run.as_str(), scenario.agent_count())?;
    }
    let mut wall = 0.0;
    let (conn, result) = match PlantConnection::open(scenario, opts) {
        Err(e) => (None, Err(e)),
        Ok(c) => {
            machine.start(c.node.clock.now());
            // Its own states come back on its state subscription: not forgeries.
            machine.expect_sender(Process::Plant, &c.node.zid);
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
        let lost = c.node.events.trusted_overflow();
        if lost > 0 {
            tracing::error!(lost, "plant: messages from the run's own sessions were dropped on a full inbox");
        }
    }
    let keys = conn.as_ref().map(|c| c.node.suspicious.borrow().iter().cloned().collect()).unwrap_or_default();
    let integrity = output::Integrity::of(&drops, keys);
    let failure = result.as_ref().err().map(|e| {
        if crate::launch::launcher_gone(Duration::from_millis(300)) {
            format!("the launcher went away, and the other processes with it ({e})")
        } else {
            e.to_string()
        }
    });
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
            integrity: Some(integrity.clone()),
            restarts: (opts.restart.rejoin.is_some())
                .then(|| machine.restarts().iter().map(|(p, n)| (p.to_string(), *n)).collect()),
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
        status(&c.node, &c.status_pub, p.step(), p.time(), summary.final_ade, summary.final_sigma_min, phase);
        drop(c.token);
        c.node.close();
    }
    result?;
    if !integrity.is_clean() {
        return Err(NodeError::Compromised { process: Process::Plant, counts: drops, keys: integrity.keys });
    }
    tracing::info!(rows, "plant: done");
    Ok(PlantOutcome { rows, drops })
}

/// The plant's session: subscribers, setup queryable, publishers and,
/// declared last, its token.
struct PlantConnection {
    node: Node,
    state_pubs: Vec<Publisher<'static>>,
    /// `plant/states`: the step's states in one message.
    batch_pub: Publisher<'static>,
    status_pub: Publisher<'static>,
    token: zenoh::liveliness::LivelinessToken,
    /// The encoded setup reply of every process but the plant.
    setups: BTreeMap<Process, Vec<u8>>,
}

impl PlantConnection {
    fn open(scenario: &Scenario, opts: &NodeOptions) -> Result<Self, NodeError> {
        let n = scenario.agent_count() as u32;
        let mut node = Node::open(opts)?;
        let plant = node.zid.clone();
        let mut setups = BTreeMap::new();
        for id in 1..=n {
            let setup = scenario.agent_setup(id).expect("ids come from the agent list");
            setups.insert(Process::Agent(id), codec::encode(&SetupReply::Agent { plant: plant.clone(), setup }));
        }
        let setup = scenario.leader_setup();
        setups.insert(Process::Leader, codec::encode(&SetupReply::Leader { plant: plant.clone(), setup }));
        node.events.trust(&plant);
        node.refuse_if_running(Process::Plant)?;
        node.subscribe(&keys::all_controls(&node.run))?;
        node.subscribe(&keys::all_step_controls(&node.run))?;
        // Its own state keys too: a state from any other session is forged
        // (remote only: its own puts need no look).
        node.watch_others(&keys::all_states(&node.run))?;
        node.watch_others(&keys::step_states(&node.run))?;
        node.subscribe(&keys::leader_broadcast(&node.run))?;
        node.watch_alive()?;
        node.serve_setup()?;
        let state_pubs: Vec<Publisher<'static>> =
            (1..=n).map(|i| node.publisher::<AgentState>(keys::agent_state(&node.run, i))).collect::<Result<_, _>>()?;
        let batch_pub = node.publisher::<StepStates>(keys::step_states(&node.run))?;
        let status_pub = node.publisher::<PlantStatus>(keys::plant_status(&node.run))?;
        let token = node.token(Process::Plant)?;
        status(&node, &status_pub, 0, 0.0, f64::NAN, f64::NAN, Phase::Waiting);
        tracing::info!(run = %node.run, agents = n, "plant: waiting for leader and {n} agents");
        Ok(Self { node, state_pubs, batch_pub, status_pub, token, setups })
    }

    /// The current step's batch again, naming the leader's session: sent to
    /// a restarted process before its catch-up (so before a restarted
    /// leader's first broadcast), for the agents to take the leader's
    /// broadcasts from the right session, and for a restarted agent, which
    /// knows no leader yet, to learn it.
    fn announce_leader(&self, machine: &PlantMachine) {
        let leader = machine.sender_of(Process::Leader).unwrap_or_default();
        if let Err(e) = self.put_batch(leader, machine.states()) {
            tracing::warn!("plant: announcing the leader again: {e}");
        }
    }

    /// `plant/states`: the step's states in one message, naming the leader's session.
    fn put_batch(&self, leader: &str, states: &[AgentState]) -> Result<(), NodeError> {
        let step = states.first().map_or(0, |s| s.step);
        self.node.put_encoded(&self.batch_pub, codec::encode_step_states(step, leader, states))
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
            Some(r) => match machine.handle_rejoin(process, &r.claimant, r.resume_from, self.node.clock.now()) {
                JoinVerdict::Granted => {
                    tracing::info!(claimant = r.claimant, "plant: {process} joins");
                    self.node.events.trust(&r.claimant);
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

/// How often the plant flushes its rows to disk: a `kill -9` loses at most
/// the rows of the last interval (docs/performance.md measures the cost).
const FLUSH_EVERY: Duration = Duration::from_millis(50);

fn plant_loop(machine: &mut PlantMachine, c: &PlantConnection, recorder: &mut RunRecorder) -> Result<(), NodeError> {
    let node = &c.node;
    let steps = machine.steps();
    let mut announced = false;
    let mut flushed = node.clock.now();
    let mut dirty = false;
    let mut leader = String::new();
    loop {
        if dirty && node.clock.now().saturating_sub(flushed) >= FLUSH_EVERY {
            recorder.flush()?;
            flushed = node.clock.now();
            dirty = false;
        }
        // The leader's session, as the batch names it (copied only when it changes).
        if let Some(now_leader) = machine.sender_of(Process::Leader) {
            if now_leader != leader {
                leader = now_leader.to_owned();
            }
        }
        if let Some(states) = machine.poll_states() {
            if !announced {
                announced = true;
                tracing::info!(steps, "plant: everyone is here, stepping");
            }
            // One batch for the agent processes, and each state on its own
            // key (the leader's one state, observers; a key nobody
            // subscribes to costs no delivery).
            c.put_batch(&leader, states)?;
            for (publisher, st) in c.state_pubs.iter().zip(states) {
                node.put(publisher, st)?;
            }
        }
        let t = machine.states().first().map_or(0.0, |s| s.t);
        match machine.finish_step(recorder, node.clock.now())? {
            Some(StepEnd::Finished { .. }) => return Ok(()),
            Some(StepEnd::Next { recorded: k }) => {
                dirty = true;
                if k % 100 == 0 {
                    let (ade, sigma) = recorder.last_ade_sigma().unwrap_or((f64::NAN, f64::NAN));
                    status(node, &c.status_pub, k, t, ade, sigma, Phase::Running);
                }
                if k % 1000 == 0 && k > 0 {
                    tracing::info!(step = k, of = steps, "plant: progress");
                }
                continue;
            }
            None => {}
        }
        let now = || node.clock.now();
        // Rows waiting in the buffer are flushed on time even while the run stalls.
        let flush_at = dirty.then(|| flushed + FLUSH_EVERY);
        match node.wait([machine.poll_timeout(), flush_at].into_iter().flatten().min()) {
            Wake::Deadline => machine.handle_timeout(now()).map_err(|f| failure(f, node))?,
            Wake::Event(Event::Alive { process, present }) => {
                machine.handle_presence(process, present, now()).map_err(|f| failure(f, node))?;
                if !present && machine.waiting_for().contains(&process) && machine.phase() == Phase::Running {
                    tracing::warn!(step = machine.step(), "plant: {process} went away; holding the step for it");
                }
                while let Some((who, catch_up)) = machine.poll_catch_up() {
                    tracing::info!(
                        from = catch_up.steps.first().map(|s| s.step),
                        at = catch_up.at,
                        "plant: {who} is back"
                    );
                    c.announce_leader(machine);
                    let publisher = node.publisher::<CatchUp>(keys::catch_up(&node.run, who))?;
                    node.put(&publisher, &catch_up)?;
                }
            }
            Wake::Event(Event::Join { process, query }) => c.answer_join(machine, process, query),
            Wake::Event(Event::Data { topic: Topic::Control(id), msg, .. }) => {
                feed(node, &mut *machine, &msg, |m, from, c: &AgentControl| m.handle_control(id, from, c))
            }
            Wake::Event(Event::Data { topic: Topic::Controls(_), msg, .. }) => {
                // A batch whose controls are not all of its step does not decode.
                let batch = decode::<StepControls>(&msg.key, &msg.encoding, &msg.payload)
                    .filter(|b| b.controls.iter().all(|c| c.step == b.step));
                match batch {
                    Some(batch) => {
                        for c in &batch.controls {
                            let v = machine.handle_control(c.agent, msg.sender.as_deref(), c);
                            node.note(machine.counters(), &msg.key, v);
                        }
                    }
                    None => {
                        let v = machine.handle_malformed();
                        node.note(machine.counters(), &msg.key, v);
                    }
                }
            }
            Wake::Event(Event::Data { topic: Topic::Broadcast, msg, .. }) => {
                feed(node, &mut *machine, &msg, |m, from, b: &LeaderBroadcast| m.handle_broadcast(from, b))
            }
            Wake::Event(Event::Data { topic: Topic::State(_), msg, .. }) => {
                feed(node, &mut *machine, &msg, |m, from, _: &AgentState| m.handle_state_seen(from))
            }
            Wake::Event(Event::Data { topic: Topic::States, msg, .. }) => {
                feed(node, &mut *machine, &msg, |m, from, _: &StepStates| m.handle_state_seen(from))
            }
            Wake::Event(Event::Data { msg, .. }) => tracing::debug!(key = msg.key, "plant: ignored"),
        }
    }
}
