//! The plant's side of the protocol: the startup barrier, the lockstep
//! schedule "states → (broadcast, controls) → record → advance unless k = K",
//! and who may join the run.
//!
//! The driver feeds it (`handle_*`) and polls it: [`PlantMachine::poll`]
//! gives what to do next ([`PlantOutput`]: publish states, record a step,
//! catch a rejoined process up) until it returns `None`, and
//! [`Machine::poll_timeout`] when to poll next.
//!
//! In real-time mode ([`PlantMachine::realtime`]) the plant does not wait for
//! a step to complete: tick k is due [`REALTIME_SETTLE`] after the startup
//! barrier plus k control periods ([`PlantMachine::tick_due`], also its
//! [`Machine::poll_timeout`]), and a poll at or after that instant, however
//! late, publishes the states of step k and records it. Tick k records step k with the newest
//! control of each agent that arrived *before* the tick (zero until the
//! first), then integrates [t_k, t_{k+1}] with those controls held (zero-order
//! hold), so a control takes effect at the first tick after it arrives: the
//! rule of the in-process network model ([`crate::network`]), whose plant
//! uses a message from the first grid instant at or after its arrival. The
//! recorded broadcast is the true one (the plant's own [`Leader`] on the true
//! state of t_k), as there.

use super::slot::{same_id, Slots, StepMessage};
use super::{names, peers_of_plant, Failure, Ledger, Machine, Process, Timeouts, Verdict};
use crate::controller::NeighborChange;
use crate::events::Departure;
use crate::leader::{Leader, LeaderError};
use crate::messages::{AgentControl, AgentState, LeaderBroadcast, Phase};
use crate::messages::{AgentReschedule, Reschedule};
use crate::messages::{CatchUp, CatchUpStep};
use crate::metrics::Sample;
use crate::plant::{Plant, PlantError};
use crate::scenario::{RawEvent, Scenario};
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::time::Duration;

/// How long a granted join holds a process's place without its presence
/// showing: long enough for a process to declare its subscriptions, short
/// enough that a restarted process is not locked out by its dead first try.
const CLAIM_HOLD: Duration = Duration::from_secs(5);

/// What the plant answers a process that asks to join the run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum JoinVerdict {
    /// It may run as that process; its configuration is sent.
    Granted,
    /// It may not: the reason, for its error message.
    Refused(String),
}

/// What the plant has to do next ([`PlantMachine::poll`]).
#[derive(Debug)]
pub enum PlantOutput<'a> {
    /// Publish the states of the current step, in the batch that names
    /// `leader`, the leader's session as the plant knows it ("" before).
    States {
        /// The step's states, agent 1 first.
        states: &'a [AgentState],
        /// The leader's session.
        leader: &'a str,
        /// What changes from this step on (`--on-loss continue`), for the batch.
        reschedule: Option<&'a Reschedule>,
    },
    /// Publish the current step's batch again (not the single states): a
    /// rejoined process learns the leader's session from it. Its
    /// [`PlantOutput::CatchUp`] comes next.
    NameLeader {
        /// The step's states.
        states: &'a [AgentState],
        /// The leader's session.
        leader: &'a str,
    },
    /// Send a rejoined process the inputs it missed.
    CatchUp(Process, CatchUp),
    /// Record one step (k = 0..=K, in order); after step K the run is done.
    Record(Sample<'a>),
}

/// Why the plant cannot go on (the run fails).
#[derive(Debug, thiserror::Error)]
pub enum StepError {
    /// The integration failed (a non-finite state, …).
    #[error(transparent)]
    Plant(#[from] PlantError),
    /// The recorded (true) broadcast could not be computed.
    #[error(transparent)]
    Leader(#[from] LeaderError),
}

/// The plant's protocol state machine around a [`Plant`].
#[derive(Debug)]
pub struct PlantMachine {
    plant: Plant,
    steps: u64,
    dim: usize,
    peers: BTreeSet<Process>,
    present: BTreeSet<Process>,
    /// Granted joins: claimant and when.
    claims: BTreeMap<Process, (String, Duration)>,
    phase: Phase,
    states: Vec<AgentState>,
    states_due: bool,
    controls: Slots<AgentControl>,
    broadcast: Slots<LeaderBroadcast>,
    ledger: Ledger,
    /// How long to hold the step for a process that left (`None`: a death
    /// ends the run).
    rejoin: Option<Duration>,
    /// Processes that left the running run and may come back.
    absent: BTreeSet<Process>,
    /// Times each process came back.
    restarts: BTreeMap<Process, u64>,
    /// N_i of each agent, in order (for catch-ups).
    neighbors: Vec<Vec<u32>>,
    /// The agent the leader tracks through.
    leader_agent: u32,
    /// The step each rejoining process resumes from (its join request's).
    resume_from: BTreeMap<Process, u64>,
    /// Rejoined processes whose catch-up is due.
    catch_up_due: BTreeSet<Process>,
    /// The process whose [`PlantOutput::NameLeader`] went out; its catch-up is next.
    named_for: Option<Process>,
    /// A step was recorded: the next poll integrates to the next one.
    advance_due: bool,
    /// The last [`HISTORY`] steps' states and broadcasts, oldest first.
    history: VecDeque<(Vec<AgentState>, LeaderBroadcast)>,
    /// Real-time mode's state (`None`: lockstep).
    realtime: Option<Box<RealtimePlant>>,
    /// Scenario events ([`PlantMachine::with_events`]).
    events: PlantEvents,
}

/// What the plant does for a scenario's events: from step R an agent
/// removed is frozen, its control is the plant's zero (from R − 1 when it
/// died), and its process may leave; from a handover's step the leader's
/// agent is another one.
#[derive(Debug, Default)]
struct PlantEvents {
    /// Agent (1-based) → when it leaves.
    removals: BTreeMap<u32, Departure>,
    /// Agent (1-based) → the step it joins at.
    arrivals: BTreeMap<u32, u64>,
    /// Agents a live `join` added whose process has not asked for its
    /// setup yet (its first [`PlantMachine::handle_join`] is granted).
    joining: BTreeSet<u32>,
    /// From step `.0` on, the leader tracks agent `.1`.
    handovers: VecDeque<(u64, u32)>,
    /// Neighbour lists change during the run: a catch-up carries every
    /// agent's state, the resumed machine takes those it needs at each step.
    any: bool,
    /// Live events ([`PlantMachine::live_events`]).
    live: Option<Box<LiveEvents>>,
    /// `--on-loss continue` ([`PlantMachine::continue_on_loss`]).
    lost_agents_leave: bool,
    /// The leader reads the batch: the tracking agent may change live.
    leader_follows: bool,
    /// Per agent: computes nothing at the current step (removed, or
    /// joining later); real time holds its control at zero.
    silent: Vec<bool>,
}

/// `--on-loss continue`: the scenario as the run has changed it, to remove
/// an agent whose process dies.
#[derive(Debug)]
struct LiveEvents {
    /// The scenario with every event applied so far.
    scenario: Scenario,
    /// The scenario as of the last batch published: a reschedule is the
    /// difference between the two.
    published: Scenario,
    /// The scenario changed since the driver last asked.
    changed: bool,
    /// The reschedule the next batch carries.
    due: Option<Reschedule>,
    /// The last one a batch carried.
    sent: Option<Reschedule>,
}

/// Agent `id`'s neighbours at step `k` of `s`'s schedule.
fn neighbors_at(s: &Scenario, id: u32, k: u64) -> Option<Vec<crate::controller::Neighbor>> {
    let (changes, _) = s.agent_schedule(id);
    match changes.iter().rev().find(|c| c.step <= k) {
        Some(c) => Some(c.neighbors.clone()),
        None => s.agent_config(id).map(|c| c.neighbors),
    }
}

/// Agent `id`'s schedule of `s` after step `k`, and its removal.
fn schedule_after(s: &Scenario, id: u32, k: u64) -> (Vec<NeighborChange>, Option<u64>) {
    let (mut changes, removed_at) = s.agent_schedule(id);
    changes.retain(|c| c.step > k);
    (changes, removed_at)
}

/// The tracking agent of `s` at step `k`.
fn tracking_at(s: &Scenario, k: u64) -> u32 {
    s.leader_handovers().iter().rev().find(|h| h.0 <= k).map_or(s.leader_agent(), |h| h.1)
}

/// What changes from step `k` on between `old` and `new`: the agents whose
/// schedule differs (the first change at `k` when their neighbours there
/// do), and the leader's tracking at `k` and after.
fn reschedule(old: &Scenario, new: &Scenario, k: u64) -> Reschedule {
    let agents = (1..=new.agent_count() as u32)
        .filter_map(|id| {
            let (now_old, now_new) = (neighbors_at(old, id, k), neighbors_at(new, id, k));
            let (after_old, after_new) = (schedule_after(old, id, k), schedule_after(new, id, k));
            if now_old == now_new && after_old == after_new {
                return None;
            }
            let mut changes = Vec::new();
            if now_old != now_new {
                changes.push(NeighborChange { step: k, neighbors: now_new.unwrap_or_default() });
            }
            changes.extend(after_new.0);
            Some(AgentReschedule { agent: id, changes, removed_at: after_new.1 })
        })
        .collect();
    let mut handovers = vec![(k, tracking_at(new, k))];
    handovers.extend(new.leader_handovers().into_iter().filter(|h| h.0 > k));
    Reschedule { step: k, agents, handovers }
}

/// In real time, tick 0 is due this long after the startup barrier: the
/// processes' own start-up (the leader's presence and declarations
/// spreading through the routers, first allocations) is not charged to the
/// schedule.
pub const REALTIME_SETTLE: Duration = Duration::from_millis(200);

/// What the plant keeps in real-time mode.
#[derive(Debug)]
struct RealtimePlant {
    /// The control period on the driver's clock.
    period: Duration,
    /// When tick 0 is due (set when the barrier completes).
    t0: Option<Duration>,
    /// The true broadcast of each recorded step.
    truth: Leader,
    /// The true broadcast of the step recorded last.
    truth_out: LeaderBroadcast,
    /// The step of the last states published (inputs of later steps cannot
    /// exist yet: they are forgeries).
    published: Option<u64>,
    /// What step k records, and what is held over [t_k, t_{k+1}].
    recorded: Vec<AgentControl>,
    applied: Vec<AgentControl>,
    /// The step of the control held at the previous tick, per agent.
    last_held: Vec<Option<u64>>,
    /// Plant steps per control period (1 but in the network model, whose
    /// plant steps on a finer grid and switches to a newer control at any
    /// grid instant; [`PlantMachine::on_grid`]).
    grid: u64,
    /// The control period Δ, s (the states' time on a finer grid is k·Δ).
    control_period: f64,
    counts: RealtimeCounts,
}

impl RealtimePlant {
    /// Tick k: the true broadcast of the leader's agent's state `tracked`,
    /// what step k records of the controls held (`held`: newest per agent;
    /// the plant's zero for an agent `silent`, absent by an event, which
    /// the account leaves out), and the account.
    fn tick(
        &mut self,
        k: u64,
        tracked: &AgentState,
        held: &Slots<AgentControl>,
        silent: &[bool],
        dim: usize,
    ) -> Result<(), LeaderError> {
        self.truth_out = self.truth.broadcast(tracked)?;
        let c = &mut self.counts;
        c.ticks += 1;
        for (i, (rec, control)) in self.recorded.iter_mut().zip(held.values()).enumerate() {
            if silent.get(i) == Some(&true) {
                rec.clone_from(&AgentControl::zero(k, i as u32 + 1, dim));
                continue;
            }
            match held.step_of(i) {
                Some(step) => {
                    rec.clone_from(control);
                    if self.last_held[i] == Some(step) {
                        c.controls_missed[i] += 1;
                    }
                    self.last_held[i] = Some(step);
                    let bin = ((k.saturating_sub(step)) as usize).min(LOOP_BINS - 1);
                    if c.loop_periods.len() <= bin {
                        c.loop_periods.resize(bin + 1, 0);
                    }
                    c.loop_periods[bin] += 1;
                }
                None => c.zero_control[i] += 1,
            }
        }
        Ok(())
    }
}

/// Step `k` was just recorded: at K (`steps`) the run is done; whether it is.
fn end_at(phase: &mut Phase, ledger: &mut Ledger, k: u64, steps: u64) -> bool {
    let done = k >= steps;
    if done {
        *phase = Phase::Done;
        ledger.deadline.clear();
    }
    done
}

/// The plant's account of a real-time run (its part of `summary.json`'s
/// `realtime` object; wall-clock figures are the driver's).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RealtimeCounts {
    /// Ticks done (steps recorded).
    pub ticks: u64,
    /// Per agent: ticks at which the plant held u_i = 0, no control of the
    /// agent having arrived yet.
    pub zero_control: Vec<u64>,
    /// Per agent: ticks, after its first control, at which no control newer
    /// than the previous tick's had arrived (late or lost on the way).
    pub controls_missed: Vec<u64>,
    /// How many ticks applied a control computed from the state of that many
    /// periods before (index = k − the control's step): the loop delay from
    /// a state sampled to its control taking effect, in control periods.
    pub loop_periods: Vec<u64>,
}

impl RealtimeCounts {
    /// The `q`-quantile (0..=1) of the loop delay, in periods (`None` when
    /// nothing was applied).
    pub fn loop_quantile(&self, q: f64) -> Option<u64> {
        let total: u64 = self.loop_periods.iter().sum();
        if total == 0 {
            return None;
        }
        let rank = ((q * total as f64).ceil() as u64).clamp(1, total);
        let mut seen = 0;
        for (periods, n) in self.loop_periods.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return Some(periods as u64);
            }
        }
        None
    }
}

/// Loop delays counted one by one up to this many periods; longer ones in the last bin.
const LOOP_BINS: usize = 1024;

/// Steps of inputs the plant keeps for a process that restarts (4 × an
/// agent's checkpoint interval): a restarted agent replays from its last
/// checkpoint, at most [`crate::protocol::CHECKPOINT_EVERY`] steps back.
pub const HISTORY: usize = 4 * super::CHECKPOINT_EVERY as usize;

impl PlantMachine {
    /// The machine of a plant that runs to step `steps` (K), with deadlines
    /// when `timeouts` is given. It waits for the leader and every agent.
    pub fn new(plant: Plant, steps: u64, timeouts: Option<Timeouts>) -> Self {
        let n = plant.n_agents();
        let dim = plant.dim();
        let mut states = Vec::with_capacity(n);
        plant.write_states(&mut states);
        Self {
            peers: peers_of_plant(n as u32),
            present: BTreeSet::new(),
            claims: BTreeMap::new(),
            phase: Phase::Waiting,
            states,
            states_due: false,
            controls: Slots::new(n),
            broadcast: Slots::new(1),
            ledger: Ledger::new(timeouts),
            rejoin: None,
            absent: BTreeSet::new(),
            restarts: BTreeMap::new(),
            neighbors: Vec::new(),
            leader_agent: 1,
            resume_from: BTreeMap::new(),
            catch_up_due: BTreeSet::new(),
            named_for: None,
            advance_due: false,
            history: VecDeque::new(),
            realtime: None,
            events: PlantEvents::default(),
            steps,
            dim,
            plant,
        }
    }

    /// The scenario's events: an agent removed leaves at the start of its
    /// event's step R (frozen, its control the plant's own zero, its
    /// process free to go); an agent that joins at step J is frozen at its
    /// initial state with a zero control until J, and integrated from J
    /// on; from each handover's step the leader tracks another agent. In
    /// real time (called after [`PlantMachine::realtime`] and
    /// [`PlantMachine::on_grid`]) the same at the tick of each step: the
    /// control held of an agent absent is zero whatever arrives.
    pub fn with_events(mut self, scenario: &Scenario) -> Self {
        self.set_events(scenario.removals(), scenario.leader_handovers(), scenario.arrivals());
        // A death during step 0 (an event at step 1 that `died`).
        self.apply_events();
        self
    }

    fn set_events(&mut self, removals: Vec<Departure>, handovers: Vec<(u64, u32)>, arrivals: Vec<(u32, u64)>) {
        self.events.any =
            !removals.is_empty() || !handovers.is_empty() || !arrivals.is_empty() || self.events.live.is_some();
        self.events.removals = removals.into_iter().map(|d| (d.agent, d)).collect();
        self.events.arrivals = arrivals.into_iter().collect();
        let k = self.plant.step();
        self.events.handovers = handovers.into_iter().filter(|h| h.0 > k).collect();
    }

    /// `launch --on-loss continue`: when an agent's process dies, the run
    /// goes on without it. Dying while the plant assembles step k, it is
    /// removed at step k + 1 as a scenario event of `scenario` would: its control of step k is its own if it
    /// reached the plant, else zero (the event `died`); the repair and any
    /// handover go to the others in the batch of step k + 1
    /// ([`Reschedule`]). A removal that leaves no rigid formation fails
    /// the run ([`Failure::CannotContinue`]). Lockstep only.
    pub fn continue_on_loss(mut self, scenario: Scenario) -> Self {
        self = self.live_events(scenario, true);
        self.events.lost_agents_leave = true;
        self
    }

    /// Takes operators' events during the run
    /// ([`PlantMachine::handle_event_request`]), against `scenario`; what changes reaches the others in the batch of
    /// the step it applies at ([`Reschedule`]). `leader_follows` says that
    /// the leader reads the batch (`LeaderSetup::from_batch`), so the
    /// tracking agent may be removed; else such a request is refused.
    /// Lockstep only.
    pub fn live_events(mut self, scenario: Scenario, leader_follows: bool) -> Self {
        self.events.leader_follows = leader_follows;
        self.events.live =
            Some(Box::new(LiveEvents { published: scenario.clone(), scenario, changed: false, due: None, sent: None }));
        self.events.any = true;
        self
    }

    /// The scenario as the run changed it, when it did since the last call
    /// (`--on-loss continue`): the driver records with it from now on.
    pub fn take_rescheduled(&mut self) -> Option<&Scenario> {
        let live = self.events.live.as_deref_mut()?;
        std::mem::take(&mut live.changed).then_some(&live.scenario)
    }

    /// The scenario with the events the run applied (`None`: not
    /// `--on-loss continue`); `summary.json` lists its events.
    pub fn live_scenario(&self) -> Option<&Scenario> {
        self.events.live.as_deref().map(|l| &l.scenario)
    }

    /// Agent `agent`'s process died while the plant assembles step k: it
    /// leaves at k + 1 (see [`PlantMachine::continue_on_loss`]).
    fn remove_lost(&mut self, agent: u32) -> Result<(), Failure> {
        let k = self.plant.step();
        let i = agent as usize - 1;
        let died = self.controls.step_of(i) != Some(k);
        let event = RawEvent { agent: Some(agent), died, ..RawEvent::new(k + 1, crate::events::EventKind::Remove) };
        let process = Process::Agent(agent);
        if let Err(e) = self.apply_live(event) {
            let reason = format!("{}: {}", e.field, e.message);
            return self.fail(Failure::CannotContinue { process, step: k, reason });
        }
        if died {
            self.controls.offer(i, &AgentControl::zero(k, agent, self.dim), k, self.dim);
        }
        self.present.remove(&process);
        self.claims.remove(&process);
        Ok(())
    }

    /// An operator's event (`formation event`), at the next step: the
    /// step it applies at, or why not (the run goes on either way).
    /// `event`'s own `step` is ignored. Refused before and after the run,
    /// at its last step, and in a plant without live events.
    pub fn handle_event_request(&mut self, mut event: RawEvent) -> Result<u64, String> {
        let k = self.plant.step();
        if self.events.live.is_none() || self.realtime.is_some() {
            return Err("this plant takes no live events: they run in lockstep".into());
        }
        if self.phase != Phase::Running {
            return Err(format!("the run is not running (it is {:?})", self.phase).to_lowercase());
        }
        if k >= self.steps {
            return Err(format!("the run is at its last step, {k}: there is no next step to change"));
        }
        event.step = k + 1;
        event.died = false;
        if event.kind == crate::events::EventKind::Join {
            let later = self.events.arrivals.values().any(|&j| j > k + 1);
            if later {
                return Err("the scenario has a planned join after the next step: a live join now would take \
                            its agent's id"
                    .into());
            }
            // Its id is the next one; what the operator wrote is checked against it.
        }
        if let (Some(live), Some(agent)) = (self.events.live.as_deref(), event.agent) {
            if !self.events.leader_follows && tracking_at(&live.scenario, k + 1) == agent {
                return Err(format!(
                    "agent {agent} tracks the target, and this run's leader reads agent {agent}'s state key: a live \
                     handover needs a run started with --on-loss continue (its leader follows the plant's batch)"
                ));
            }
        }
        self.apply_live(event).map_err(|e| format!("{}: {}", e.field, e.message))?;
        Ok(k + 1)
    }

    /// Re-resolves the live scenario with `event` (at the next step) and
    /// schedules what changes for the next batch.
    fn apply_live(&mut self, event: RawEvent) -> Result<(), crate::scenario::ScenarioError> {
        let k = self.plant.step();
        let live = self.events.live.as_deref_mut().expect("live events");
        // Its errors are told by field and message: the file is the run's own.
        let next = live.scenario.with_event(event, "the run's scenario")?;
        // A join: the plant, its control slots and the run's processes grow
        // by the agent, absent (its control zero) until the next step.
        let had = self.plant.n_agents();
        for a in next.plant_agents().into_iter().skip(had) {
            let id = self.plant.n_agents() as u32 + 1;
            self.plant.add_agent(a).map_err(|e| crate::scenario::ScenarioError {
                file: "the run's scenario".into(),
                field: "events".into(),
                message: e.to_string(),
            })?;
            self.controls.push();
            self.controls.offer(id as usize - 1, &AgentControl::zero(k, id, self.dim), k, self.dim);
            self.peers.insert(Process::Agent(id));
            self.events.joining.insert(id);
        }
        if self.plant.n_agents() > had {
            // The step's record has every agent, the new one at its p0, as
            // `sim` of the scenario with the join has (the others' states
            // are those already sent).
            self.plant.write_states(&mut self.states);
        }
        live.due = Some(reschedule(&live.published, &next, k + 1));
        live.scenario = next;
        live.changed = true;
        let (removals, handovers) = (live.scenario.removals(), live.scenario.leader_handovers());
        let arrivals = live.scenario.arrivals();
        self.set_events(removals, handovers, arrivals);
        Ok(())
    }

    /// Applies the events of the step just reached: freezes the agents that
    /// leave, gives every removed agent its zero control, switches the
    /// leader's agent.
    fn apply_events(&mut self) {
        let grid = self.grid();
        if !self.events.any || self.plant.step() % grid != 0 {
            return;
        }
        let k = self.plant.step() / grid;
        while let Some(&(_, agent)) = self.events.handovers.front().filter(|h| h.0 <= k) {
            self.events.handovers.pop_front();
            self.leader_agent = agent;
            if let Some(rt) = self.realtime.as_deref_mut() {
                rt.truth.track(agent);
            }
        }
        // Refilled in place: this runs at every step of a run with events.
        let mut silent = std::mem::take(&mut self.events.silent);
        silent.clear();
        silent.extend((1..=self.plant.n_agents() as u32).map(|a| self.removed_by(a, k)));
        self.events.silent = silent;
        // Lockstep: the plant's own control of every agent absent.
        let lockstep = self.realtime.is_none();
        for (&agent, d) in self.events.removals.iter().filter(|(_, d)| d.silent_from <= k) {
            let i = agent as usize - 1;
            if d.frozen_from == k {
                self.plant.freeze(i);
            }
            if lockstep {
                self.controls.offer(i, &AgentControl::zero(k, agent, self.dim), k, self.dim);
            }
        }
        for (&agent, &j) in &self.events.arrivals {
            let i = agent as usize - 1;
            if j == k {
                self.plant.admit(i);
            } else if j > k && lockstep {
                self.controls.offer(i, &AgentControl::zero(k, agent, self.dim), k, self.dim);
            }
        }
    }

    /// Whether agent `agent` computes nothing at step `k`: removed by an
    /// event, dead, or joining later.
    fn removed_by(&self, agent: u32, k: u64) -> bool {
        self.events.removals.get(&agent).is_some_and(|d| d.silent_from <= k)
            || self.events.arrivals.get(&agent).is_some_and(|&j| k < j)
    }

    /// Switches to real-time mode (see the module docs); `truth` gives the
    /// recorded broadcast. Restarts (`hold_on_loss`) are lockstep's only.
    pub fn realtime(mut self, truth: Leader) -> Self {
        let n = self.plant.n_agents();
        let zero = |agent: u32| AgentControl::zero(0, agent, self.dim);
        let period = Duration::from_secs_f64(self.plant.control_period());
        self.realtime = Some(Box::new(RealtimePlant {
            period,
            t0: None,
            truth,
            truth_out: LeaderBroadcast { step: 0, t: 0.0, e_r: Vec::new(), e_r_dot: Vec::new(), v_r: Vec::new() },
            published: None,
            recorded: (1..=n as u32).map(zero).collect(),
            applied: (1..=n as u32).map(zero).collect(),
            last_held: vec![None; n],
            grid: 1,
            control_period: self.plant.control_period(),
            counts: RealtimeCounts {
                zero_control: vec![0; n],
                controls_missed: vec![0; n],
                ..RealtimeCounts::default()
            },
        }));
        self
    }

    /// Real-time mode on a grid finer than the control period (the network
    /// model's plant, built with one integration step of Δ/`substeps` per
    /// plant step): a tick at every plant step switches in the newest
    /// control held, and every `substeps`-th records control step k, whose
    /// states are relabelled to step k and time k·`control_period`.
    pub fn on_grid(mut self, substeps: u64, control_period: f64) -> Self {
        if let Some(rt) = self.realtime.as_deref_mut() {
            rt.grid = substeps.max(1);
            rt.control_period = control_period;
        }
        self
    }

    /// Plant steps per recorded step (1 but [`PlantMachine::on_grid`]).
    fn grid(&self) -> u64 {
        self.realtime.as_deref().map_or(1, |rt| rt.grid)
    }

    /// Real-time mode's account so far (`None` in lockstep).
    pub fn realtime_counts(&self) -> Option<&RealtimeCounts> {
        self.realtime.as_ref().map(|r| &r.counts)
    }

    /// When a process of the running run leaves, hold the step for up to
    /// `rejoin` for it to come back (restarted), instead of failing.
    pub fn hold_on_loss(&mut self, rejoin: Duration) {
        self.rejoin = Some(rejoin);
    }

    /// How many times each process came back into the running run.
    pub fn restarts(&self) -> &BTreeMap<Process, u64> {
        &self.restarts
    }

    /// The inputs rejoined `process` missed: from the step it resumes from
    /// to the current step (see [`CatchUp`]).
    fn catch_up_of(&self, process: Process) -> CatchUp {
        let k = self.plant.step();
        let first_kept = k - self.history.len() as u64;
        let inputs = |step: u64| -> (&[AgentState], Option<&LeaderBroadcast>) {
            if step == k {
                (&self.states, self.broadcast.complete().then(|| &self.broadcast.values()[0]))
            } else {
                let (s, b) = &self.history[(step - first_kept) as usize];
                (s, Some(b))
            }
        };
        let from = match process {
            Process::Agent(_) => self.resume_from.get(&process).copied().unwrap_or(0).max(first_kept),
            _ => k,
        };
        let steps = (from..=k)
            .map(|step| {
                let (states, broadcast) = inputs(step);
                match process {
                    Process::Agent(_) if self.events.any => {
                        CatchUpStep { step, states: states.to_vec(), broadcast: broadcast.cloned() }
                    }
                    Process::Agent(i) => CatchUpStep {
                        step,
                        states: std::iter::once(i)
                            .chain(self.neighbors_of(i))
                            .map(|j| states[j as usize - 1].clone())
                            .collect(),
                        broadcast: broadcast.cloned(),
                    },
                    _ => CatchUpStep {
                        step,
                        states: vec![states[self.leader_agent as usize - 1].clone()],
                        broadcast: None,
                    },
                }
            })
            .collect();
        CatchUp { at: k, steps }
    }

    fn neighbors_of(&self, i: u32) -> Vec<u32> {
        self.neighbors.get(i as usize - 1).cloned().unwrap_or_default()
    }

    /// The agents whose states each agent takes (its N_i in order) and the
    /// leader's agent: what a catch-up sends to whom.
    pub fn set_routes(&mut self, neighbors: Vec<Vec<u32>>, leader_agent: u32) {
        self.neighbors = neighbors;
        self.leader_agent = leader_agent;
    }

    /// Starts the startup clock at `now`.
    pub fn start(&mut self, now: Duration) {
        self.ledger.deadline.set(now, self.ledger.timeouts.map(|t| t.startup));
    }

    /// The plant (read-only).
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// The step being assembled.
    pub fn step(&self) -> u64 {
        self.plant.step() / self.grid()
    }

    /// Last step index K.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Lifecycle phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The processes the plant waits for.
    pub fn peers(&self) -> &BTreeSet<Process> {
        &self.peers
    }

    /// The processes of the run present now (an agent an event removed
    /// may have left already).
    pub fn present(&self) -> &BTreeSet<Process> {
        &self.present
    }

    /// The current step's states.
    pub fn states(&self) -> &[AgentState] {
        &self.states
    }

    /// What the plant still waits for: the processes not yet present at
    /// startup; then the leader while its broadcast is missing (agents wait
    /// for it, so only the leader is to blame) or when every agent is silent
    /// (see below), else the agents whose control is missing.
    pub fn waiting_for(&self) -> Vec<Process> {
        match self.phase {
            Phase::Waiting => self.peers.difference(&self.present).copied().collect(),
            Phase::Running if self.realtime.is_some() => Vec::new(),
            Phase::Running if !self.absent.is_empty() => self.absent.iter().copied().collect(),
            Phase::Running if !self.broadcast.complete() => vec![Process::Leader],
            Phase::Running => {
                let silent: Vec<Process> = self.controls.empty().map(|i| Process::Agent(i as u32 + 1)).collect();
                // Every agent silent at once while the broadcast is here: the
                // one input they share is the leader's broadcast, which can
                // reach the plant and not them (a leader stopped mid-put).
                if silent.len() > 1 && silent.len() == self.plant.n_agents() {
                    vec![Process::Leader]
                } else {
                    silent
                }
            }
            Phase::Done | Phase::Failed => Vec::new(),
        }
    }

    /// A process asks to join as `process`; `claimant` names the asking
    /// session (its Zenoh id), so a retry by the same session is granted again.
    ///
    /// Refused: a process the run does not have; one whose presence is
    /// already seen; one granted to another session less than a few seconds
    /// ago (two processes started with the same id at once).
    pub fn handle_join(&mut self, process: Process, claimant: &str, now: Duration) -> JoinVerdict {
        self.handle_rejoin(process, claimant, None, now)
    }

    /// [`PlantMachine::handle_join`] of a restarted process that resumes
    /// from step `resume_from` (its checkpoint): refused when the plant no
    /// longer keeps the inputs from there on.
    pub fn handle_rejoin(
        &mut self,
        process: Process,
        claimant: &str,
        resume_from: Option<u64>,
        now: Duration,
    ) -> JoinVerdict {
        if let Process::Agent(a) = process {
            if resume_from.is_none() && self.phase == Phase::Running && self.events.joining.remove(&a) {
                // An agent an operator's live `join` added: its first setup.
                self.claims.insert(process, (claimant.to_string(), now));
                self.expect_sender(process, claimant);
                self.present.insert(process);
                return JoinVerdict::Granted;
            }
        }
        if self.phase == Phase::Waiting && resume_from.is_some() {
            // A process restarted before the run started: nothing to catch up
            // on, but a checkpoint past step 0 belongs to another run.
            if resume_from != Some(0) {
                return JoinVerdict::Refused(format!(
                    "{process} resumes from step {}, but this run has not started: a checkpoint of another run?",
                    resume_from.unwrap_or(0)
                ));
            }
            self.resume_from.insert(process, 0);
        } else if self.phase == Phase::Running && self.absent.contains(&process) {
            let first_kept = self.plant.step() - self.history.len() as u64;
            let Some(from) = resume_from else {
                return JoinVerdict::Refused(format!(
                    "{process} left the running run: start it again with --resume (and its --checkpoint-dir)"
                ));
            };
            if matches!(process, Process::Agent(_)) && from < first_kept {
                return JoinVerdict::Refused(format!(
                    "{process} resumes from step {from}, but the plant keeps the inputs from step {first_kept} on \
                     (checkpoints come every {} steps)",
                    super::CHECKPOINT_EVERY
                ));
            }
            if matches!(process, Process::Agent(_)) && from > self.plant.step() {
                return JoinVerdict::Refused(format!(
                    "{process} resumes from step {from}, after the run's step {}",
                    self.plant.step()
                ));
            }
            self.resume_from.insert(process, from);
        } else if self.phase == Phase::Running && !self.present.contains(&process) && self.peers.contains(&process) {
            return JoinVerdict::Refused(format!(
                "{process} left the run, which does not wait for it (no --on-loss wait)"
            ));
        }
        if !self.peers.contains(&process) {
            let n = self.plant.n_agents();
            return JoinVerdict::Refused(format!("the run has no {process} (it has a leader and agents 1..={n})"));
        }
        if self.present.contains(&process) {
            return JoinVerdict::Refused(format!("{process} is already running in this run"));
        }
        if matches!(self.phase, Phase::Done | Phase::Failed) {
            return JoinVerdict::Refused("the run is over".into());
        }
        if let Some((other, at)) = self.claims.get(&process) {
            if other != claimant && now.saturating_sub(*at) < CLAIM_HOLD {
                return JoinVerdict::Refused(format!("{process} is already running in this run (starting up)"));
            }
        }
        self.claims.insert(process, (claimant.to_string(), now));
        self.expect_sender(process, claimant);
        JoinVerdict::Granted
    }

    /// A process of the run appeared (`present`) or went away.
    pub fn handle_presence(&mut self, process: Process, present: bool, now: Duration) -> Result<(), Failure> {
        // Only this run's processes count: a stray presence (another tool,
        // agent 99) must not stop the run.
        if !self.peers.contains(&process) {
            return Ok(());
        }
        match self.phase {
            Phase::Waiting => {
                if present {
                    self.present.insert(process);
                    if self.resume_from.contains_key(&process) {
                        self.catch_up_due.insert(process);
                    }
                } else {
                    self.present.remove(&process);
                    self.claims.remove(&process);
                }
                if self.present.len() == self.peers.len() {
                    self.phase = Phase::Running;
                    self.states_due = true;
                    if let Some(rt) = &mut self.realtime {
                        // Nothing waits: no step deadline (a death still ends
                        // the run); the ticks start after the settle.
                        self.ledger.deadline.clear();
                        rt.t0 = Some(now.saturating_add(REALTIME_SETTLE));
                    } else {
                        self.ledger.deadline.set(now, self.ledger.timeouts.map(|t| t.step));
                    }
                }
                Ok(())
            }
            Phase::Running if !present && matches!(process, Process::Agent(a) if self.removed_by(a, self.step())) => {
                // A removed agent's process goes once its part is done.
                self.present.remove(&process);
                Ok(())
            }
            Phase::Running if !present && self.events.lost_agents_leave => match process {
                Process::Agent(agent) => self.remove_lost(agent),
                _ => self.fail(Failure::ProcessDied { process, step: self.plant.step() }),
            },
            Phase::Running if !present => match self.rejoin {
                Some(wait) => {
                    // Hold the step: its new session will join again.
                    self.absent.insert(process);
                    self.present.remove(&process);
                    self.claims.remove(&process);
                    self.ledger.senders.remove(&process);
                    self.ledger.deadline.set(now, Some(wait));
                    Ok(())
                }
                None => self.fail(Failure::ProcessDied { process, step: self.plant.step() }),
            },
            Phase::Running if self.absent.remove(&process) => {
                self.present.insert(process);
                *self.restarts.entry(process).or_default() += 1;
                self.catch_up_due.insert(process);
                if self.absent.is_empty() {
                    self.ledger.deadline.set(now, self.ledger.timeouts.map(|t| t.step));
                }
                Ok(())
            }
            _ => Ok(()),
        }
    }

    fn fail(&mut self, failure: Failure) -> Result<(), Failure> {
        self.phase = Phase::Failed;
        self.ledger.deadline.clear();
        Err(failure)
    }

    /// A control arrived on agent `key_agent`'s control key from session
    /// `sender` (`None`: unknown).
    pub fn handle_control(&mut self, key_agent: u32, sender: Option<&str>, control: &AgentControl) -> Verdict {
        let verdict = self.admit_control(key_agent, sender, control);
        self.ledger.counters.count(verdict);
        verdict
    }

    fn admit_control(&mut self, key_agent: u32, sender: Option<&str>, c: &AgentControl) -> Verdict {
        let n = self.plant.n_agents();
        if key_agent == 0 || key_agent as usize > n {
            return Verdict::WrongSender;
        }
        if let Err(v) = self.ledger.check_sender(Process::Agent(key_agent), sender) {
            return v;
        }
        if !self.taking_inputs() {
            return Verdict::Early;
        }
        if let Err(v) = same_id(key_agent, c.agent) {
            return v;
        }
        if self.removed_by(key_agent, self.plant.step()) {
            // Sent before its process died, after the plant gave it up: late.
            return Verdict::Stale;
        }
        if let Some(rt) = &self.realtime {
            // An answer to a state not published yet cannot be genuine.
            return match rt.published {
                Some(p) if c.step <= p => self.controls.offer_newest(key_agent as usize - 1, c, self.dim),
                _ => Verdict::WrongStep { got: c.step, want: rt.published.unwrap_or(0) },
            };
        }
        self.controls.offer(key_agent as usize - 1, c, self.plant.step(), self.dim)
    }

    /// The in-process engine's intake of a whole step's controls, agent
    /// j's at index j − 1: when every one is what [`PlantMachine::handle_control`]
    /// would accept into an empty slot (no slot filled yet, lockstep, none
    /// from an agent that has left or not joined), they are swapped in —
    /// `controls` gets the slots' old values back, to refill — and this is
    /// true; otherwise nothing changes, and the driver hands them over one by
    /// one, where the verdicts are told. The same controls either way; this
    /// way the engine's one serial part per agent is a few compares.
    pub fn take_controls(&mut self, controls: &mut Vec<AgentControl>) -> bool {
        let (n, step, dim) = (self.plant.n_agents(), self.plant.step(), self.dim);
        let fits = |(i, c): (usize, &AgentControl)| {
            c.agent as usize == i + 1
                && c.step == step
                && c.dims_ok(dim)
                && self.ledger.check_sender(Process::Agent(c.agent), None).is_ok()
                && !self.removed_by(c.agent, step)
        };
        if controls.len() != n
            || self.realtime.is_some()
            || !self.taking_inputs()
            || !self.controls.untouched()
            || !controls.iter().enumerate().all(fits)
        {
            return false;
        }
        self.controls.swap_in(controls);
        true
    }

    /// Inputs are due: the run is running, or (real time) it has just
    /// finished and answers to the last states are still on their way.
    fn taking_inputs(&self) -> bool {
        self.phase == Phase::Running || (self.realtime.is_some() && self.phase == Phase::Done)
    }

    /// The leader's broadcast arrived from session `sender`.
    pub fn handle_broadcast(&mut self, sender: Option<&str>, broadcast: &LeaderBroadcast) -> Verdict {
        let verdict = if let Err(v) = self.ledger.check_sender(Process::Leader, sender) {
            v
        } else if !self.taking_inputs() {
            Verdict::Early
        } else if let Some(rt) = &self.realtime {
            match rt.published {
                Some(p) if broadcast.step <= p => self.broadcast.offer_newest(0, broadcast, self.dim),
                _ => Verdict::WrongStep { got: broadcast.step, want: rt.published.unwrap_or(0) },
            }
        } else {
            self.broadcast.offer(0, broadcast, self.plant.step(), self.dim)
        };
        self.ledger.counters.count(verdict);
        verdict
    }

    /// A state was seen on a state key (the plant listens to its own keys to
    /// catch forged states): its own are fine and not counted, anyone
    /// else's is an impostor's.
    pub fn handle_state_seen(&mut self, sender: Option<&str>) -> Verdict {
        self.handle_from_plant(sender)
    }

    /// Time passed: fails the run when the barrier or the step waited too long.
    pub fn handle_timeout(&mut self, now: Duration) -> Result<(), Failure> {
        if !self.ledger.deadline.passed(now) {
            return Ok(());
        }
        let waited = self.ledger.deadline.waited;
        let missing = self.waiting_for();
        match self.phase {
            Phase::Waiting => self.fail(Failure::Startup { missing, waited }),
            Phase::Running if !self.absent.is_empty() => {
                self.fail(Failure::NoRejoin { missing, step: self.plant.step(), waited })
            }
            Phase::Running => self.fail(Failure::StepTimeout { missing, step: self.plant.step(), waited }),
            _ => Ok(()),
        }
    }

    /// Per agent, the step of the control the plant holds (`None` before
    /// its first; real time: the newest that arrived).
    pub fn held_control_steps(&self) -> impl Iterator<Item = Option<u64>> + '_ {
        (0..self.plant.n_agents()).map(|i| self.controls.step_of(i))
    }

    /// Whether step K was recorded: the run is complete.
    pub fn finished(&self) -> bool {
        self.phase == Phase::Done
    }

    /// The next thing to do at `now`, or `None` until the machine is fed or
    /// its [`Machine::poll_timeout`] passes; call it until it returns `None`.
    /// Each step gives [`PlantOutput::States`] once, then (lockstep: once
    /// every control and the broadcast are in; real time: at its tick)
    /// [`PlantOutput::Record`]; the poll after a record integrates to the
    /// next step. An error fails the run.
    pub fn poll(&mut self, now: Duration) -> Result<Option<PlantOutput<'_>>, StepError> {
        if std::mem::take(&mut self.advance_due) {
            self.advance(now)?;
        }
        // On a finer grid, the instants inside a period only switch in the
        // newest controls held.
        while self.phase == Phase::Running
            && self.plant.step() % self.grid() != 0
            && self.tick_due().is_some_and(|due| now >= due)
        {
            self.advance(now)?;
        }
        let tick_is_due = self.tick_due().is_some_and(|due| now >= due);
        if self.states_due && (self.realtime.is_none() || tick_is_due) {
            self.states_due = false;
            if let Some(rt) = &mut self.realtime {
                rt.published = self.states.first().map(|s| s.step);
            }
            let leader = self.ledger.senders.get(&Process::Leader).map_or("", String::as_str);
            let k = self.plant.step();
            let reschedule = match self.events.live.as_deref_mut() {
                Some(live) if live.due.as_ref().is_some_and(|r| r.step == k) => {
                    live.published = live.scenario.clone();
                    live.sent = live.due.take();
                    live.sent.as_ref()
                }
                _ => None,
            };
            return Ok(Some(PlantOutput::States { states: &self.states, leader, reschedule }));
        }
        if let Some(&process) = self.catch_up_due.iter().next() {
            let leader = self.ledger.senders.get(&Process::Leader).map_or("", String::as_str);
            if self.named_for != Some(process) {
                self.named_for = Some(process);
                return Ok(Some(PlantOutput::NameLeader { states: &self.states, leader }));
            }
            self.named_for = None;
            self.catch_up_due.remove(&process);
            return Ok(Some(PlantOutput::CatchUp(process, self.catch_up_of(process))));
        }
        let k = self.step();
        let t = self.states.first().map_or(0.0, |s| s.t);
        if let Some(rt) = self.realtime.as_deref_mut() {
            // Real time: step k at its instant, with the controls held now.
            if !(tick_is_due && self.phase == Phase::Running) {
                return Ok(None);
            }
            let tracked = &self.states[self.leader_agent as usize - 1];
            if let Err(e) = rt.tick(k, tracked, &self.controls, &self.events.silent, self.dim) {
                self.phase = Phase::Failed;
                return Err(e.into());
            }
            self.advance_due = !end_at(&mut self.phase, &mut self.ledger, k, self.steps);
            let (broadcast, controls) = (&rt.truth_out, &rt.recorded[..]);
            return Ok(Some(PlantOutput::Record(Sample { step: k, t, states: &self.states, broadcast, controls })));
        }
        if !(self.phase == Phase::Running && self.controls.complete() && self.broadcast.complete()) {
            return Ok(None);
        }
        self.advance_due = !end_at(&mut self.phase, &mut self.ledger, k, self.steps);
        let (broadcast, controls) = (&self.broadcast.values()[0], self.controls.values());
        Ok(Some(PlantOutput::Record(Sample { step: k, t, states: &self.states, broadcast, controls })))
    }

    /// Integrates the recorded step to the next one, whose states are then
    /// due: lockstep with the step's controls, real time with the newest
    /// control held of each agent (zero until its first), held over the
    /// period (on a finer grid, over one plant step).
    fn advance(&mut self, now: Duration) -> Result<(), StepError> {
        let advanced = match self.realtime.as_deref_mut() {
            Some(rt) => {
                let g = self.plant.step();
                for (i, ap) in rt.applied.iter_mut().enumerate() {
                    ap.step = g;
                    if self.events.silent.get(i) == Some(&true) {
                        ap.u.fill(0.0);
                    } else if self.controls.step_of(i).is_some() {
                        ap.u.clone_from(&self.controls.values()[i].u);
                    }
                }
                self.plant.advance(&rt.applied)
            }
            None => self.plant.advance(self.controls.values()),
        };
        if let Err(e) = advanced {
            self.phase = Phase::Failed;
            return Err(e.into());
        }
        if self.realtime.is_none() {
            if self.rejoin.is_some() {
                if self.history.len() == HISTORY {
                    self.history.pop_front();
                }
                self.history.push_back((self.states.clone(), self.broadcast.values()[0].clone()));
            }
            self.controls.clear();
            self.broadcast.clear();
        }
        // The events of the step reached (in real time, at its tick's grid step).
        self.apply_events();
        if self.realtime.is_none() {
            // While a process is away, its rejoin deadline stands.
            if self.absent.is_empty() {
                self.ledger.deadline.set(now, self.ledger.timeouts.map(|t| t.step));
            }
        }
        let grid = self.grid();
        if self.plant.step() % grid == 0 {
            self.plant.write_states(&mut self.states);
            if let Some(rt) = self.realtime.as_deref().filter(|_| grid > 1) {
                let k = self.plant.step() / grid;
                let t = k as f64 * rt.control_period;
                for st in &mut self.states {
                    (st.step, st.t) = (k, t);
                }
            }
            self.states_due = true;
        }
        Ok(())
    }

    /// Real-time mode: when the next tick (of the current step k) is due on
    /// the driver's clock, t0 + k·Δ; `None` in lockstep, before the barrier
    /// and after the run.
    pub fn tick_due(&self) -> Option<Duration> {
        let rt = self.realtime.as_deref()?;
        let t0 = rt.t0.filter(|_| self.phase == Phase::Running)?;
        let offset = rt.period.as_nanos().saturating_mul(u128::from(self.plant.step()));
        Some(t0.saturating_add(Duration::from_nanos(u64::try_from(offset).unwrap_or(u64::MAX))))
    }

    /// Human-readable list of what the plant waits for (logs).
    pub fn waiting_for_names(&self) -> String {
        names(&self.waiting_for())
    }
}

impl Machine for PlantMachine {
    fn ledger(&self) -> &Ledger {
        &self.ledger
    }

    fn ledger_mut(&mut self) -> &mut Ledger {
        &mut self.ledger
    }

    /// The deadline, or in real time the next tick if that comes first.
    fn poll_timeout(&self) -> Option<Duration> {
        [self.ledger.deadline.at, self.tick_due()].into_iter().flatten().min()
    }
}
