//! The plant process.

use super::impair::Injector;
use super::{age, decode, failure, feed, Event, Inbound, Node, NodeError, NodeOptions, Wake, Wire};
use crate::codec;
use crate::keys::{self, Process, Topic};
use crate::output::{self, DropCounters, RunRecorder, SummaryFile};
use formation_core::engine::{EngineError, Sink, SinkError};
use formation_core::events::EventKind;
use formation_core::messages::{
    AgentControl, AgentState, CatchUp, Clock, EventReply, EventRequest, JoinRequest, LeaderBroadcast, Phase,
    PlantStatus, Reschedule, SetupReply, StepControls, StepStates, Timing,
};
use formation_core::metrics::Sample;
use formation_core::network::Link;
use formation_core::protocol::{JoinVerdict, Machine, PlantMachine, PlantOutput, Verdict};
use formation_core::scenario::Scenario;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::mpsc;
use std::time::{Duration, Instant, SystemTime};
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

fn status(node: &Wire, publisher: &Publisher<'_>, step: u64, t: f64, ade: f64, sigma_min: f64, phase: Phase) {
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
    let plant = scenario.plant().map_err(EngineError::from)?;
    let mut machine = PlantMachine::new(plant, scenario.steps, Some(opts.timeouts()));
    let realtime = opts.clock == Clock::Realtime;
    // How this thread runs before the tick's scheduling: the recording thread's.
    let unticked = opts.tick.unticked();
    if realtime {
        if opts.restart.rejoin.is_some() {
            return Err(NodeError::BadSetup {
                process: Process::Plant,
                reason: "--clock realtime does not wait for a lost process (no --on-loss wait)".into(),
            });
        }
        machine = machine.realtime(scenario.leader());
        // This thread ticks: scheduled as asked before anything else runs,
        // so a refusal comes before the run starts.
        match opts.tick.apply() {
            Ok(done) if !done.is_empty() => tracing::info!("plant: tick thread {}", done.join(", ")),
            Ok(_) => {}
            Err(reason) => return Err(NodeError::TickThread(reason)),
        }
    }
    // After the mode: real time applies them at the ticks.
    machine = machine.with_events(scenario);
    let timing = Timing {
        clock: opts.clock,
        network: if realtime { scenario.network.as_ref().map(|n| n.to_setup()) } else { None },
    };
    if opts.restart.continue_on_loss {
        if realtime {
            return Err(NodeError::BadSetup {
                process: Process::Plant,
                reason:
                    "--on-loss continue runs in lockstep only: `sim` with the summary's events reproduces the run byte \
                         for byte only when every step waited for every control"
                        .into(),
            });
        }
        machine = machine.continue_on_loss(scenario.clone());
    } else if !realtime {
        let leader_follows = !scenario.leader_handovers().is_empty();
        machine = machine.live_events(scenario.clone(), leader_follows);
    }
    if let Some(wait) = opts.restart.rejoin {
        machine.hold_on_loss(wait);
        let neighbors =
            scenario.agent_configs().iter().map(|config| config.neighbors.iter().map(|n| n.id).collect()).collect();
        machine.set_routes(neighbors, scenario.leader_agent());
    }
    // The output directory first: whatever fails from here on (a port in use,
    // a process that never shows up) is written down in summary.json.
    let mut recorder = RunRecorder::create(scenario, out)?;
    if let Some(file) = record {
        // The run id in use, so the channels are the keys of this run.
        recorder.record_mcap(file, opts.run.as_str(), scenario)?;
    }
    let mut wall = 0.0;
    let mut trace = RealtimeTrace::new(scenario.agent_count());
    let (conn, result) = match PlantConnection::open(scenario, opts, timing) {
        Err(e) => (None, Err(e)),
        Ok(c) => {
            machine.start(c.node.clock.now());
            // Its own states come back on its state subscription: not forgeries.
            machine.expect_sender(Process::Plant, &c.node.zid);
            let start = Instant::now();
            let r = if realtime {
                // The tick waits on this thread: the kernel must not batch its wake-up.
                super::set_timer_slack(super::TICK_TIMER_SLACK);
                let mut injector = scenario.network.map(Injector::new);
                let period = Duration::from_secs_f64(scenario.control_period());
                let spin = super::Spin { margin: opts.tick.spin(), yields: opts.tick.rt_priority.is_some() };
                let tick = Tick { period, spin, unticked: &unticked };
                let r = realtime_loop(&mut machine, &c, &mut recorder, tick, injector.as_mut(), &mut trace);
                trace.injected = injector.map(|i| i.counts().clone());
                if r.is_ok() {
                    c.see_off(&machine);
                }
                r
            } else {
                plant_loop(&mut machine, &c, &mut recorder)
            };
            wall = start.elapsed().as_secs_f64();
            (Some(c), r)
        }
    };
    let realtime_summary = machine.realtime_counts().map(|counts| output::Realtime {
        tick_thread: opts.tick.scheduling(),
        ..trace.summary(counts, scenario.control_period(), opts.overrun_limit)
    });
    // A run that did not keep to the wall clock is not a real-time run.
    let result = match (result, &realtime_summary) {
        (Ok(()), Some(rt)) if !rt.schedule_held => Err(NodeError::ScheduleNotHeld {
            overrun: rt.ticks_overrun,
            ticks: rt.ticks,
            limit: rt.overrun_limit,
            slowest: rt.slowest_input.as_ref().map_or_else(|| "no input was used".into(), |s| s.to_string()),
            p99: rt.tick_lateness.p99.unwrap_or(f64::NAN),
            steal: rt.cpu_steal,
        }),
        // An agent none of whose controls ever reached the plant was not in
        // the loop at all: the run is not the run it claims to be.
        (Ok(()), Some(rt)) if rt.ticks > 0 && rt.zero_control.contains(&rt.ticks) => Err(NodeError::NoControl {
            agents: (1..).zip(&rt.zero_control).filter(|(_, &z)| z == rt.ticks).map(|(i, _)| i).collect(),
            ticks: rt.ticks,
        }),
        (r, _) => r,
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
    let keys = conn.as_ref().map(|c| c.node.suspicious_keys()).unwrap_or_default();
    let integrity = output::Integrity::of(&drops, keys);
    let failure = result.as_ref().err().map(|e| {
        if crate::lifecycle::launcher_gone(Duration::from_millis(300)) {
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
    // `--on-loss continue`: the events the run applied, as a scenario would give them.
    let scenario = machine.live_scenario().unwrap_or(scenario);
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
            realtime: realtime_summary,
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
    /// `agent/<i>/state`, one per agent (an agent a live join adds gets
    /// its own at its first state).
    state_pubs: std::cell::RefCell<Vec<Publisher<'static>>>,
    /// How the run keeps time (a live joiner's setup carries it).
    timing: Timing,
    /// `plant/states`: the step's states in one message.
    batch_pub: Publisher<'static>,
    status_pub: Publisher<'static>,
    token: zenoh::liveliness::LivelinessToken,
    /// The encoded setup reply of every process but the plant.
    setups: BTreeMap<Process, Vec<u8>>,
    /// Index of the agent the leader tracks through.
    leader_agent: usize,
}

impl PlantConnection {
    fn open(scenario: &Scenario, opts: &NodeOptions, timing: Timing) -> Result<Self, NodeError> {
        let n = scenario.agent_count() as u32;
        let mut node = Node::open(opts)?;
        // Real time: stamped puts (input ages), data publishers that never block.
        node.stamped = timing.clock == Clock::Realtime;
        let plant = node.zid.clone();
        let mut setups = BTreeMap::new();
        for id in 1..=n {
            let setup = scenario.agent_setup(id).expect("ids come from the agent list");
            setups
                .insert(Process::Agent(id), codec::encode(&SetupReply::Agent { plant: plant.clone(), setup, timing }));
        }
        let mut setup = scenario.leader_setup();
        // `--on-loss continue`: the tracking agent may die. (Its own
        // key is faster to read: the plant puts it first, and it is one
        // state, so a run that cannot change the tracking agent keeps it.)
        setup.from_batch |= opts.restart.continue_on_loss;
        setups.insert(Process::Leader, codec::encode(&SetupReply::Leader { plant: plant.clone(), setup, timing }));
        node.trust(&plant);
        node.refuse_if_running(Process::Plant)?;
        node.subscribe(&keys::all_controls(&node.run))?;
        node.subscribe(&keys::all_step_controls(&node.run))?;
        // Its own state keys too: a state from any other session is forged
        // (remote only: its own puts need no look).
        node.watch_others(&keys::all_states(&node.run))?;
        node.watch_others(&keys::step_states(&node.run))?;
        node.subscribe(&keys::leader_broadcast(&node.run))?;
        node.watch_alive()?;
        if timing.clock == Clock::Realtime {
            tracing::info!(period = scenario.control_period(), network = timing.network.is_some(), "plant: real time");
        }
        node.serve_setup()?;
        if timing.clock == Clock::Lockstep {
            node.serve_events()?;
        }
        let state_pubs: Vec<Publisher<'static>> = (1..=n)
            .map(|i| node.data_publisher::<AgentState>(keys::agent_state(&node.run, i), node.stamped))
            .collect::<Result<_, _>>()?;
        let batch_pub = node.data_publisher::<StepStates>(keys::step_states(&node.run), node.stamped)?;
        let status_pub = node.publisher::<PlantStatus>(keys::plant_status(&node.run))?;
        let token = node.token(Process::Plant)?;
        status(&node, &status_pub, 0, 0.0, f64::NAN, f64::NAN, Phase::Waiting);
        tracing::info!(run = %node.run, agents = n, "plant: waiting for leader and {n} agents");
        let leader_agent = scenario.leader_agent() as usize - 1;
        let state_pubs = std::cell::RefCell::new(state_pubs);
        Ok(Self { node, state_pubs, timing, batch_pub, status_pub, token, setups, leader_agent })
    }

    /// Carries out what the machine says, but a record (each loop records
    /// its own way). The batch again before a catch-up names the leader's
    /// session: for the agents to take the leader's broadcasts from the
    /// right session (so before a restarted leader's first broadcast), and
    /// for a restarted agent, which knows no leader yet, to learn it.
    fn carry_out(&self, out: &PlantOutput<'_>) -> Result<(), NodeError> {
        match out {
            PlantOutput::States { states, leader, reschedule } => self.publish_states(leader, states, *reschedule),
            PlantOutput::NameLeader { states, leader } => {
                if let Err(e) = self.put_batch(leader, states, None) {
                    tracing::warn!("plant: naming the leader again: {e}");
                }
                Ok(())
            }
            PlantOutput::CatchUp(who, catch_up) => {
                tracing::info!(from = catch_up.steps.first().map(|s| s.step), at = catch_up.at, "plant: {who} is back");
                let publisher = self.node.publisher::<CatchUp>(keys::catch_up(&self.node.run, *who))?;
                self.node.put(&publisher, catch_up)
            }
            PlantOutput::Record(_) => Ok(()),
        }
    }

    /// A step's states: the leader's agent's first (the leader's broadcast is
    /// the longest path of a step: plant → leader → agents), then the batch
    /// for the agent processes, then every other state on its own key (for
    /// observers; a key nobody subscribes to costs no delivery).
    fn publish_states(
        &self,
        leader: &str,
        states: &[AgentState],
        reschedule: Option<&Reschedule>,
    ) -> Result<(), NodeError> {
        let first = self.leader_agent;
        let mut pubs = self.state_pubs.borrow_mut();
        while pubs.len() < states.len() {
            let id = pubs.len() as u32 + 1;
            pubs.push(
                self.node.data_publisher::<AgentState>(keys::agent_state(&self.node.run, id), self.node.stamped)?,
            );
        }
        self.node.put(&pubs[first], &states[first])?;
        self.put_batch(leader, states, reschedule)?;
        for (i, (publisher, st)) in pubs.iter().zip(states).enumerate() {
            if i != first {
                self.node.put(publisher, st)?;
            }
        }
        Ok(())
    }

    /// `plant/states`: the step's states in one message, naming the leader's session.
    fn put_batch(&self, leader: &str, states: &[AgentState], reschedule: Option<&Reschedule>) -> Result<(), NodeError> {
        let step = states.first().map_or(0, |s| s.step);
        self.node.put_encoded(&self.batch_pub, codec::encode_step_states(step, leader, states, reschedule))
    }

    /// The end of a real-time run: the others may never see the last
    /// step's state (nothing waits for them), so the plant tells them it is
    /// done and keeps its presence until they have left (or a few seconds
    /// passed), so that they end on "done", not on "the plant went away".
    fn see_off(&self, machine: &PlantMachine) {
        let p = machine.plant();
        status(&self.node, &self.status_pub, p.step(), p.time(), f64::NAN, f64::NAN, Phase::Done);
        let mut present = machine.present().clone();
        let until = self.node.clock.now() + Duration::from_secs(5);
        while !present.is_empty() {
            match self.node.wait(Some(until)) {
                Wake::Deadline => {
                    tracing::warn!("plant: {} still here after the run", formation_core::protocol::names(&present));
                    return;
                }
                Wake::Event(Event::Alive { process, present: false }) => {
                    present.remove(&process);
                }
                Wake::Event(_) => {}
            }
        }
    }

    /// Answers an operator's event request (`formation event`): applied at
    /// the next step, or refused with the reason; the run goes on either way.
    fn answer_event(&self, machine: &mut PlantMachine, query: Query) {
        let request = query_payload::<EventRequest>(&query);
        let reply = match request {
            None => {
                machine.handle_malformed();
                EventReply::Refused("malformed event request".into())
            }
            Some(r) => match formation_core::scenario::RawEvent::parse_live(&r.event)
                .and_then(|raw| machine.handle_event_request(raw))
            {
                Ok(step) => {
                    let applied = machine.live_scenario().and_then(|s| s.timeline.as_ref()).map(|t| t.applied());
                    let event = applied.and_then(|a| a.into_iter().rev().find(|e| e.step == step));
                    let json = event.as_ref().and_then(|e| serde_json::to_string(e).ok()).unwrap_or_default();
                    tracing::warn!(step, event = %json, "plant: an operator's event applies from step {step}");
                    EventReply::Applied { step, event: json }
                }
                Err(reason) => {
                    tracing::warn!("plant: an operator's event refused: {reason}");
                    EventReply::Refused(reason)
                }
            },
        };
        let sent = query
            .reply(query.key_expr().clone(), codec::encode(&reply))
            .encoding(codec::zenoh_encoding::<EventReply>())
            .wait();
        if let Err(e) = sent {
            tracing::warn!("plant: replying to an event request: {e}");
        }
    }

    /// Answers a join request with the machine's verdict.
    fn answer_join(&self, machine: &mut PlantMachine, process: Process, query: Query) {
        let request = query_payload::<JoinRequest>(&query);
        let reply = match request {
            None => {
                machine.handle_malformed();
                codec::encode(&SetupReply::Refused("malformed join request".into()))
            }
            Some(r) => match machine.handle_rejoin(process, &r.claimant, r.resume_from, self.node.clock.now()) {
                JoinVerdict::Granted => {
                    tracing::info!(claimant = r.claimant, "plant: {process} joins");
                    self.node.trust(&r.claimant);
                    match self.setups.get(&process) {
                        Some(setup) => setup.clone(),
                        // An agent an operator's live join added.
                        None => {
                            let id = match process {
                                Process::Agent(id) => id,
                                _ => 0,
                            };
                            let setup = machine.live_scenario().and_then(|s| s.agent_setup(id));
                            match setup {
                                Some(setup) => codec::encode(&SetupReply::Agent {
                                    plant: self.node.zid.clone(),
                                    setup,
                                    timing: self.timing,
                                }),
                                None => codec::encode(&SetupReply::Refused(format!("the run has no {process}"))),
                            }
                        }
                    }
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

/// A query's payload as an `M` (`None`: absent, or not an `M`).
fn query_payload<M: codec::WireMessage>(query: &Query) -> Option<M> {
    let bytes = query.payload()?.to_bytes().into_owned();
    let encoding = query.encoding().map(|e| e.to_string()).unwrap_or_default();
    codec::decode_checked::<M>(&encoding, &bytes).ok()
}

/// How often the plant flushes its rows to disk: a `kill -9` loses at most
/// the rows of the last interval (docs/performance.md measures the cost).
const FLUSH_EVERY: Duration = Duration::from_millis(50);

fn plant_loop(machine: &mut PlantMachine, c: &PlantConnection, recorder: &mut RunRecorder) -> Result<(), NodeError> {
    let node = &c.node;
    let steps = machine.steps();
    let mut announced = false;
    let mut pace = Pace::new(node);
    // Step k's row is written after step k + 1's states are out: the others
    // compute while the plant formats (a row at N = 1 000 is ~10⁴ floats).
    let mut row = DeferredRow::default();
    // `--on-loss continue`: the agents whose loss was logged.
    let mut logged = Vec::new();
    loop {
        pace.tend(node, recorder)?;
        while let Some(out) = machine.poll(node.clock.now()).map_err(EngineError::from)? {
            match &out {
                PlantOutput::Record(sample) => row.record(sample).map_err(EngineError::from)?,
                PlantOutput::States { .. } if !announced => {
                    announced = true;
                    tracing::info!(steps, "plant: everyone is here, stepping");
                }
                _ => {}
            }
            c.carry_out(&out)?;
        }
        if let Some((k, t)) = row.record_into(recorder)? {
            if machine.finished() {
                return Ok(());
            }
            pace.recorded((&c.node, &c.status_pub), recorder, k, t, steps);
        }
        match node.wait([machine.poll_timeout(), pace.flush_at()].into_iter().flatten().min()) {
            Wake::Deadline => machine.handle_timeout(node.clock.now()).map_err(|f| failure(f, node))?,
            Wake::Event(e) => handle_event(machine, c, e, &mut |_, _, _| {})?,
        }
        let next = machine.step() + 1;
        if let Some(scenario) = machine.take_rescheduled() {
            // `--on-loss continue` removed a dead agent: the rows from here
            // on follow the new epoch (the earlier ones get its new columns).
            let applied = scenario.timeline.as_ref().map(|t| t.applied()).unwrap_or_default();
            let new =
                applied.iter().filter(|e| e.step == next && e.kind == EventKind::Remove && !logged.contains(&e.agent));
            for ev in new.collect::<Vec<_>>() {
                logged.push(ev.agent);
                let added: Vec<String> = ev.edges_added.iter().map(|[i, j]| format!("({i}, {j})")).collect();
                tracing::warn!(
                    step = ev.step,
                    died = ev.died,
                    "plant: agent {} is out of the run from step {next} on{}",
                    ev.agent.unwrap_or_default(),
                    if added.is_empty() { String::new() } else { format!("; the repair adds {}", added.join(" ")) }
                );
            }
            recorder.reschedule(scenario)?;
        }
    }
}

/// A [`Sink`] that keeps one step's sample (its own copy, allocations
/// reused from step to step) until [`DeferredRow::record_into`] hands it to
/// the recorder: the lockstep plant publishes the next states in between.
#[derive(Default)]
struct DeferredRow {
    due: bool,
    step: u64,
    t: f64,
    states: Vec<AgentState>,
    broadcast: Option<LeaderBroadcast>,
    controls: Vec<AgentControl>,
}

impl Sink for DeferredRow {
    fn record(&mut self, sample: &Sample<'_>) -> Result<(), SinkError> {
        debug_assert!(!self.due, "a row recorded before the previous one was written");
        self.due = true;
        (self.step, self.t) = (sample.step, sample.t);
        // `clone_into` reuses the vectors of the elements already there.
        sample.states.clone_into(&mut self.states);
        sample.controls.clone_into(&mut self.controls);
        match &mut self.broadcast {
            Some(b) => b.clone_from(sample.broadcast),
            None => self.broadcast = Some(sample.broadcast.clone()),
        }
        Ok(())
    }
}

impl DeferredRow {
    /// Writes the kept row, if one is due; returns its step and time.
    fn record_into(&mut self, recorder: &mut RunRecorder) -> Result<Option<(u64, f64)>, NodeError> {
        let Some(broadcast) = self.broadcast.as_ref().filter(|_| self.due) else { return Ok(None) };
        self.due = false;
        let sample = Sample { step: self.step, t: self.t, states: &self.states, broadcast, controls: &self.controls };
        recorder.record(&sample).map_err(EngineError::from)?;
        Ok(Some((self.step, self.t)))
    }
}

/// What both plant loops keep between events: the rows waiting to be flushed.
struct Pace {
    flushed: Duration,
    dirty: bool,
}

impl Pace {
    fn new(node: &Wire) -> Self {
        Self { flushed: node.clock.now(), dirty: false }
    }

    /// Flushes the rows when due.
    fn tend(&mut self, node: &Wire, recorder: &mut RunRecorder) -> Result<(), NodeError> {
        if self.dirty && node.clock.now().saturating_sub(self.flushed) >= FLUSH_EVERY {
            recorder.flush()?;
            self.flushed = node.clock.now();
            self.dirty = false;
        }
        Ok(())
    }

    /// When rows waiting in the buffer are due on disk, even while the run stalls.
    fn flush_at(&self) -> Option<Duration> {
        self.dirty.then(|| self.flushed + FLUSH_EVERY)
    }

    /// Step `k` (at time `t`, of `steps`) was recorded: a status every 100
    /// steps, a progress line every 1000.
    fn recorded(&mut self, c: (&Wire, &Publisher<'_>), recorder: &RunRecorder, k: u64, t: f64, steps: u64) {
        self.dirty = true;
        if k % 100 == 0 {
            let (ade, sigma) = recorder.last_ade_sigma().unwrap_or((f64::NAN, f64::NAN));
            status(c.0, c.1, k, t, ade, sigma, Phase::Running);
        }
        if k % 1000 == 0 && k > 0 {
            tracing::info!(step = k, of = steps, "plant: progress");
        }
    }
}

/// What the plant does with one event, in either clock; `on_control` sees
/// every control with its verdict and the message it came in.
fn handle_event(
    machine: &mut PlantMachine,
    c: &PlantConnection,
    event: Event,
    on_control: &mut dyn FnMut(&AgentControl, Verdict, &Inbound),
) -> Result<(), NodeError> {
    let node = &c.node;
    let now = || node.clock.now();
    match event {
        Event::Alive { process, present } => {
            machine.handle_presence(process, present, now()).map_err(|f| failure(f, node))?;
            if !present && machine.waiting_for().contains(&process) && machine.phase() == Phase::Running {
                tracing::warn!(step = machine.step(), "plant: {process} went away; holding the step for it");
            }
        }
        Event::Join { process, query } => c.answer_join(machine, process, query),
        Event::Operator { query } => c.answer_event(machine, query),
        Event::Wake => {}
        Event::Data { topic: Topic::Control(id), msg, .. } => {
            feed(node, &mut *machine, &msg, |m, from, control: &AgentControl| {
                let v = m.handle_control(id, from, control);
                on_control(control, v, &msg);
                v
            })
        }
        Event::Data { topic: Topic::Controls(_), msg, .. } => {
            // A batch whose controls are not all of its step does not decode.
            let batch = decode::<StepControls>(&msg.key, &msg.encoding, &msg.bytes())
                .filter(|b| b.controls.iter().all(|c| c.step == b.step));
            match batch {
                Some(batch) => {
                    for control in &batch.controls {
                        let v = machine.handle_control(control.agent, msg.sender.as_deref(), control);
                        on_control(control, v, &msg);
                        node.note(machine.counters(), &msg.key, v);
                    }
                }
                None => {
                    let v = machine.handle_malformed();
                    node.note(machine.counters(), &msg.key, v);
                }
            }
        }
        Event::Data { topic: Topic::Broadcast, msg, .. } => {
            feed(node, &mut *machine, &msg, |m, from, b: &LeaderBroadcast| m.handle_broadcast(from, b))
        }
        Event::Data { topic: Topic::State(_), msg, .. } => {
            feed(node, &mut *machine, &msg, |m, from, _: &AgentState| m.handle_state_seen(from))
        }
        Event::Data { topic: Topic::States, msg, .. } => {
            feed(node, &mut *machine, &msg, |m, from, _: &StepStates| m.handle_state_seen(from))
        }
        Event::Data { msg, .. } => tracing::debug!(key = msg.key, "plant: ignored"),
    }
    Ok(())
}

/// A tick that starts later than this after its instant is late (the
/// real-time target of docs/performance.md).
const LATE_LIMIT: Duration = Duration::from_micros(200);

/// What the plant's driver measures of a real-time run on the wall clock.
#[derive(Debug)]
struct RealtimeTrace {
    /// Per tick: how late it started, s.
    lateness: Vec<f64>,
    /// Ticks later than [`LATE_LIMIT`], and later than a whole period.
    late: u64,
    overrun: u64,
    /// Per agent: when the newest control not applied yet was published.
    pending: Vec<Option<SystemTime>>,
    /// Per agent: its input ages (the run's are all agents' together).
    by_agent: Vec<AgentAges>,
    injected: Option<crate::output::Injected>,
    /// The machine's CPU steal over the ticking, where known.
    steal: Option<f64>,
}

/// One agent's input ages of a real-time run, s.
#[derive(Debug, Default, Clone)]
struct AgentAges {
    /// The plant's batch and the leader's broadcast when the agent computed
    /// a control (reported with the control).
    states: Vec<f64>,
    broadcast: Vec<f64>,
    /// The agent's controls when a tick first applied them.
    control: Vec<f64>,
}

impl AgentAges {
    fn quantiles(&mut self) -> output::InputAges {
        use output::Quantiles;
        output::InputAges {
            states: Quantiles::of(&mut self.states),
            broadcast: Quantiles::of(&mut self.broadcast),
            control: Quantiles::of(&mut self.control),
        }
    }
}

impl RealtimeTrace {
    fn new(agents: usize) -> Self {
        Self {
            lateness: Vec::new(),
            late: 0,
            overrun: 0,
            pending: vec![None; agents],
            by_agent: vec![AgentAges::default(); agents],
            injected: None,
            steal: None,
        }
    }

    /// A control and its verdict: an accepted one waits for the next tick,
    /// and brings the ages of the agent's inputs.
    fn control(&mut self, control: &AgentControl, verdict: Verdict, msg: &Inbound) {
        if !verdict.accepted() {
            return;
        }
        let index = control.agent as usize - 1;
        if let Some(slot) = self.pending.get_mut(index) {
            *slot = msg.stamp;
        }
        if let Some(a) = control.ages {
            if let Some(mine) = self.by_agent.get_mut(index) {
                mine.states.push(a.states);
                mine.broadcast.push(a.broadcast);
            }
        }
    }

    /// A tick `late` after its instant, with `period` the control period.
    fn tick(&mut self, late: Duration, period: Duration) {
        self.lateness.push(late.as_secs_f64());
        if late > LATE_LIMIT {
            self.late += 1;
        }
        if late > period {
            self.overrun += 1;
            if self.overrun == 1 || self.overrun % 100 == 0 {
                tracing::warn!(
                    tick = self.lateness.len() - 1,
                    late_ms = late.as_secs_f64() * 1e3,
                    overruns = self.overrun,
                    "plant: a tick started more than one control period late: this machine is not holding the period"
                );
            }
        }
        let now = SystemTime::now();
        for (p, mine) in self.pending.iter_mut().zip(&mut self.by_agent) {
            if let Some(stamp) = p.take() {
                mine.control.push(age(now, stamp));
            }
        }
    }

    /// The run's account; `overrun_limit` is the share of ticks that may
    /// overrun a period with the schedule still held.
    fn summary(
        &mut self,
        counts: &formation_core::protocol::RealtimeCounts,
        period: f64,
        overrun_limit: f64,
    ) -> output::Realtime {
        use output::Quantiles;
        let ticks = counts.ticks;
        // From the histogram (its quantiles are Quantiles::of's nearest rank).
        let hist = &counts.loop_periods;
        let count: u64 = hist.iter().sum();
        let loops = Quantiles {
            count,
            p50: counts.loop_quantile(0.5).map(|p| p as f64),
            p99: counts.loop_quantile(0.99).map(|p| p as f64),
            max: hist.iter().rposition(|&n| n > 0).map(|p| p as f64),
            mean: (count > 0)
                .then(|| hist.iter().enumerate().map(|(p, &n)| p as f64 * n as f64).sum::<f64>() / count as f64),
        };
        let by_agent: Vec<output::InputAges> = self.by_agent.iter_mut().map(AgentAges::quantiles).collect();
        // The run's ages: every agent's together.
        let mut all = AgentAges::default();
        for a in &self.by_agent {
            all.states.extend(&a.states);
            all.broadcast.extend(&a.broadcast);
            all.control.extend(&a.control);
        }
        output::Realtime {
            control_period: period,
            ticks,
            ticks_late: self.late,
            late_limit: LATE_LIMIT.as_secs_f64(),
            ticks_overrun: self.overrun,
            overrun_limit,
            schedule_held: self.overrun as f64 <= overrun_limit * ticks as f64,
            tick_lateness: Quantiles::of(&mut self.lateness),
            input_age: all.quantiles(),
            loop_periods: loops,
            controls_missed: counts.controls_missed.clone(),
            zero_control: counts.zero_control.clone(),
            injected: self.injected.clone(),
            slowest_input: output::SlowestInput::of(&by_agent),
            input_age_by_agent: by_agent,
            cpu_steal: self.steal,
            tick_thread: Default::default(),
        }
    }
}

/// The real-time plant's schedule: the control period, and how long
/// before each tick its thread stops sleeping and spins (`--spin`).
#[derive(Debug, Clone, Copy)]
struct Tick<'a> {
    period: Duration,
    spin: super::Spin,
    /// What the recording thread goes back to.
    unticked: &'a super::Unticked,
}

/// How the tick thread spent a real-time run: what tells a late tick whose
/// thread was in its wait at the instant from one whose thread had woken
/// before it (for a message) and was not back in time, and what the
/// thread's CPU time was (the cost of `--spin`).
#[derive(Debug, Default)]
struct TickAccount {
    /// Late ticks whose thread was in its wait (asleep or spinning) at
    /// their instant: the OS ran it late.
    late_asleep: u64,
    /// Late ticks whose thread had woken before their instant and was not
    /// back in its wait by then: handling a message takes microseconds, so
    /// it was mostly preempted meanwhile.
    late_awake: u64,
}

/// User + system CPU time of the calling thread, s (Linux; elsewhere `None`).
fn thread_cpu() -> Option<f64> {
    #[cfg(target_os = "linux")]
    {
        use nix::sys::resource::{getrusage, UsageWho};
        let u = getrusage(UsageWho::RUSAGE_THREAD).ok()?;
        let s = |t: nix::sys::time::TimeVal| t.tv_sec() as f64 + t.tv_usec() as f64 * 1e-6;
        Some(s(u.user_time()) + s(u.system_time()))
    }
    #[cfg(not(target_os = "linux"))]
    None
}

/// How often the real-time plant's recording thread takes the rows
/// waiting for it: woken per row it would add a thousand wake-ups a second
/// at Δ = 1 ms to the cores the tick shares; the status it publishes every
/// 100 steps comes up to this much later.
const RECORD_EVERY: Duration = Duration::from_millis(10);

/// The real-time plant's recording thread: the metrics (σ_min among
/// them), the CSV row, the MCAP record, the flush and the status every 100
/// steps decide no control, so the tick thread only hands each step over
/// (`rows`) and gets the buffers back (`spare`, no allocation per tick).
/// It runs as the process did before `--rt-priority` and `--cpu` (see
/// [`super::Unticked`]). Ends once `rows`
/// closed and is drained, or on the first error (the tick thread then
/// stops on its next step).
fn record_rows(
    rows: mpsc::Receiver<DeferredRow>,
    spare: mpsc::Sender<DeferredRow>,
    recorder: &mut RunRecorder,
    status: (&Wire, &Publisher<'_>),
    steps: u64,
) -> Result<(), NodeError> {
    let node = status.0;
    let mut pace = Pace::new(node);
    loop {
        let mut row = match rows.try_recv() {
            Ok(row) => row,
            Err(mpsc::TryRecvError::Empty) => {
                pace.tend(node, recorder)?;
                std::thread::sleep(RECORD_EVERY);
                continue;
            }
            Err(mpsc::TryRecvError::Disconnected) => return Ok(()),
        };
        if let Some((k, t)) = row.record_into(recorder)? {
            pace.recorded(status, recorder, k, t, steps);
        }
        let _ = spare.send(row);
    }
}

/// The plant on the wall clock: when the machine's tick is due
/// ([`PlantMachine::tick_due`], t0 + k·Δ, in its `poll_timeout`) its poll
/// gives the states of step k to publish and the step to record (then
/// integrates with the controls held); between ticks it takes what
/// arrives. It never waits for anyone, and a tick that comes late is done
/// at once (the run catches up, and the lateness is counted). Recording
/// runs on a thread of its own ([`record_rows`]); this one publishes,
/// integrates and takes controls.
fn realtime_loop(
    machine: &mut PlantMachine,
    c: &PlantConnection,
    recorder: &mut RunRecorder,
    tick: Tick<'_>,
    injector: Option<&mut Injector>,
    trace: &mut RealtimeTrace,
) -> Result<(), NodeError> {
    let (rows_tx, rows) = mpsc::channel();
    let (spare, spare_rx) = mpsc::channel();
    let steps = machine.steps();
    let cpu_before = thread_cpu();
    let machine_before = super::CpuTicks::read();
    let start = Instant::now();
    let mut account = TickAccount::default();
    let status: (&Wire, &Publisher<'_>) = (&c.node, &c.status_pub);
    let result = std::thread::scope(|scope| {
        let writer = std::thread::Builder::new()
            .name("plant-record".into())
            .spawn_scoped(scope, move || {
                tick.unticked.restore();
                record_rows(rows, spare, recorder, status, steps)
            })
            .map_err(|e| NodeError::TickThread(format!("the recording thread did not start: {e}")))?;
        let ticked = tick_loop(machine, c, tick, injector, trace, (rows_tx, spare_rx), &mut account);
        // The rows' channel closed: the writer records what it holds and ends.
        let recorded = writer.join().unwrap_or(Err(NodeError::HandlerPanicked { process: Process::Plant }));
        // A writer that failed stopped the ticks: its error is the run's.
        ticked.and(recorded)
    });
    let wall = start.elapsed().as_secs_f64();
    trace.steal = machine_before.zip(super::CpuTicks::read()).and_then(|(a, b)| a.steal_share_until(&b));
    if let Some(steal) = trace.steal {
        tracing::info!(steal, "plant: the machine's CPU steal over the ticks (the host's, not this run's)");
    }
    if let (Some(a), Some(b)) = (cpu_before, thread_cpu()) {
        tracing::info!(
            cpu_s = b - a,
            share = (b - a) / wall.max(1e-9),
            spin_us = tick.spin.margin.as_micros() as u64,
            late_asleep = account.late_asleep,
            late_awake = account.late_awake,
            "plant: tick thread CPU time over the run; late ticks whose thread was in its wait at their instant \
             (the OS woke it late) and whose thread had woken before it, for a message, and was not back"
        );
    }
    result
}

/// [`realtime_loop`]'s ticks, on the calling thread; each step's sample
/// goes to the recording thread through `rows` (with its buffers back on
/// the second channel).
fn tick_loop(
    machine: &mut PlantMachine,
    c: &PlantConnection,
    tick: Tick<'_>,
    mut injector: Option<&mut Injector>,
    trace: &mut RealtimeTrace,
    (rows, spare): (mpsc::Sender<DeferredRow>, mpsc::Receiver<DeferredRow>),
    account: &mut TickAccount,
) -> Result<(), NodeError> {
    let node = &c.node;
    let steps = machine.steps();
    let mut announced = false;
    // [network] on real links: each agent's control is its instance of agent_control.
    let link_of = |topic: &Topic| match topic {
        Topic::Control(i) | Topic::Controls(i) => Some((Link::AgentControl, u64::from(*i).saturating_sub(1))),
        _ => None,
    };
    // When the thread last went to wait and came back from it: a late tick
    // whose instant fell in between found it waiting; any other, busy.
    let (mut waiting_since, mut woke) = (Duration::ZERO, Duration::ZERO);
    loop {
        let now = node.clock.now();
        let due = machine.tick_due();
        if !announced && due.is_some() {
            announced = true;
            tracing::info!(
                steps,
                period_ms = tick.period.as_secs_f64() * 1e3,
                spin_us = tick.spin.margin.as_micros() as u64,
                "plant: everyone is here, ticking on the wall clock"
            );
        }
        let mut recorded = false;
        while let Some(out) = machine.poll(now).map_err(EngineError::from)? {
            match &out {
                PlantOutput::Record(sample) => {
                    let mut row = spare.try_recv().unwrap_or_default();
                    row.record(sample).map_err(EngineError::from)?;
                    if rows.send(row).is_err() {
                        // The writer failed: its error ends the run.
                        return Ok(());
                    }
                    recorded = true;
                }
                // A tick starts with its states.
                PlantOutput::States { .. } => {
                    let due = due.unwrap_or(now);
                    let late = now.saturating_sub(due);
                    if late > LATE_LIMIT {
                        if waiting_since <= due && due <= woke {
                            account.late_asleep += 1;
                        } else {
                            account.late_awake += 1;
                        }
                    }
                    trace.tick(late, tick.period)
                }
                _ => {}
            }
            c.carry_out(&out)?;
        }
        if machine.finished() {
            return Ok(());
        }
        if recorded {
            continue;
        }
        // The machine's deadline includes its next tick; only the tick is spun for.
        let deadline = machine.poll_timeout();
        let spin = if deadline.is_some() && deadline == machine.tick_due() { tick.spin } else { super::Spin::NONE };
        waiting_since = node.clock.now();
        let wake = node.wait_through(deadline, spin, injector.as_deref_mut(), link_of);
        woke = node.clock.now();
        match wake {
            Wake::Deadline => machine.handle_timeout(node.clock.now()).map_err(|f| failure(f, node))?,
            Wake::Event(e) => handle_event(machine, c, e, &mut |control, v, msg| trace.control(control, v, msg))?,
        }
    }
}
