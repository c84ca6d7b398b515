//! An agent's side of the protocol: gather its own state, its neighbours'
//! states and the leader's broadcast of step k, then one control.
//!
//! The neighbour routing lives here once: [`AgentMachine::state_sources`] is
//! what the agent listens to (the runtime subscribes to exactly those keys,
//! the engine delivers exactly those states), and an inbound state lands in
//! the slot of its sender, in the order of [`AgentConfig::neighbors`].
//!
//! On real links the plant vouches for the leader: [`AgentMachine::receive_batch`]
//! and [`AgentMachine::receive_broadcast`] are the intake of an agent
//! process (a broadcast is taken only from the session the plant's batch
//! names; a resumed agent keeps live inputs until its catch-up, which
//! [`AgentMachine::handle_catch_up`] replays; checkpoints are due as
//! [`AgentOutput::Checkpoint`]). The tests feed the slots directly with
//! `handle_state` and `handle_broadcast`; the in-process engine hands a
//! step's states over where they are ([`AgentMachine::step_in_place`]), and
//! through the slots only what that path declines.

use super::slot::{same_id, Slots, StepMessage};
use super::{Failure, FollowsPlant, Ledger, Machine, Process, Timeouts, Verdict, CHECKPOINT_EVERY};
use crate::controller::{AgentConfig, AgentController, ControllerError, ControllerState, NeighborChange};
use crate::messages::{AgentControl, AgentState, CatchUp, CatchUpStep, LeaderBroadcast, StepStates};
use std::collections::VecDeque;
use std::time::Duration;

/// What the agent has to do.
#[derive(Debug)]
pub enum AgentOutput<'a> {
    /// Send the control of one step.
    Control(&'a AgentControl),
    /// Write a checkpoint now ([`AgentMachine::checkpoint`]): the plant's
    /// batch of its step proves the plant has the control of the step
    /// before (a checkpoint ahead of the plant could not be resumed).
    Checkpoint,
}

/// What an input did, for the driver's bookkeeping ([`AgentMachine::receive_batch`],
/// [`AgentMachine::receive_broadcast`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Taken {
    /// The verdict to report for the message: its first compromising part,
    /// else its first part not accepted, else accepted.
    pub verdict: Verdict,
    /// Held broadcasts decided now: the most severe of their verdicts.
    pub held: Option<Verdict>,
    /// The agent's own state was taken.
    pub own_state: bool,
    /// A broadcast was taken, with the tag it came with.
    pub broadcast: Option<TakenBroadcast>,
}

/// A broadcast an input made the agent take.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TakenBroadcast {
    /// The driver's tag given with it (e.g. its publication instant; `None`
    /// for none).
    pub tag: Option<u64>,
}

impl Taken {
    fn of(verdict: Verdict) -> Self {
        Taken { verdict, held: None, own_state: false, broadcast: None }
    }

    /// Folds a part's verdict in (see [`Taken::verdict`]).
    fn note(&mut self, v: Verdict) {
        if self.verdict.compromising() || (!self.verdict.accepted() && !v.compromising()) {
            return;
        }
        if !v.accepted() {
            self.verdict = v;
        }
    }
}

/// A broadcast from a session the plant has not named yet, with its tag.
#[derive(Debug)]
struct Held {
    sender: Option<String>,
    broadcast: LeaderBroadcast,
    tag: Option<u64>,
}

/// A resumed agent's live input, kept until its catch-up.
#[derive(Debug)]
enum Kept {
    Batch(Option<String>, StepStates),
    Broadcast(Option<String>, LeaderBroadcast, Option<u64>),
}

/// Broadcasts held until the plant's next batch names their sender, at most
/// (more are dropped as held; a flood of them must not fill the memory).
const HELD_BROADCASTS: usize = 1024;

/// Live inputs a resumed agent keeps until its catch-up, at most.
const KEPT_BEFORE_CATCH_UP: usize = 4096;

/// An agent process's intake on real links (see the module docs).
#[derive(Debug, Default)]
struct Intake {
    /// The step of the plant's last batch: a batch of the same step again is
    /// the plant naming the leader anew (before a catch-up), not new states.
    last_batch: Option<u64>,
    /// Broadcasts from a session other than the leader the plant named.
    held: Vec<Held>,
    /// A resumed agent's live inputs until its catch-up (`None`: not waiting).
    kept: Option<Vec<Kept>>,
    /// The catch-up came: once it is replayed, so are the inputs kept.
    caught_up: bool,
    /// The catch-up's steps not replayed yet.
    replay: VecDeque<CatchUpStep>,
    /// Controls of steps before this one are applied already (a catch-up).
    send_from: u64,
    /// Checkpoints are written (every [`CHECKPOINT_EVERY`] steps).
    checkpoints: bool,
    /// The step whose checkpoint is due once the plant's batch of it comes.
    checkpoint_due: Option<u64>,
    /// A checkpoint is to be written before anything else.
    checkpoint_now: bool,
}

/// The agent's protocol state machine around its [`AgentController`].
#[derive(Debug)]
pub struct AgentMachine {
    controller: AgentController,
    steps: u64,
    k: u64,
    /// Own id first, then N_i in configuration order.
    sources: Vec<u32>,
    own: Slots<AgentState>,
    neighbors: Slots<AgentState>,
    broadcast: Slots<LeaderBroadcast>,
    out: AgentControl,
    plant_seen: bool,
    ledger: Ledger,
    schedule: Schedule,
    intake: Intake,
    /// Scenario events: the neighbour lists still to come, in step order.
    changes: VecDeque<NeighborChange>,
    /// Scenario events: the step this agent leaves the formation at.
    removed_at: Option<u64>,
    /// Scenario events: the step this agent joins the formation at; it
    /// takes nothing of the steps before.
    joins_at: Option<u64>,
    /// A batch came while waiting to join: the next poll moves the
    /// plant-silence deadline (the agent computes nothing to do it).
    heard_while_waiting: bool,
}

/// The agent's schedule.
#[derive(Debug)]
enum Schedule {
    /// One control per step, from that step's inputs.
    Lockstep,
    /// Every fresh own state answered from the newest inputs held.
    Realtime(Box<RealtimeInputs>),
}

/// What real-time mode keeps besides the slots.
#[derive(Debug)]
struct RealtimeInputs {
    /// What the agent answers.
    trigger: Trigger,
    own: AgentState,
    neighbors: Vec<AgentState>,
    broadcast: LeaderBroadcast,
    /// Own states not answered because an input had never arrived.
    idle: u64,
    /// The steps of the inputs last answered: own, the neighbours', the broadcast.
    used: Vec<u64>,
    /// Real time: how old the newest own state was when it arrived (s, the
    /// driver's measurement), so that the delay-robust variant knows the
    /// plant time it answers at.
    own_age: f64,
}

/// What a real-time agent answers.
#[derive(Debug, Clone, Copy)]
enum Trigger {
    /// Every fresh own state (`true`: the held one is not answered yet).
    Fresh(bool),
    /// The network model's: every sampling instant k of the shared clock
    /// (`Some(k)`: due), from the newest inputs held, fresh or not.
    Sample(Option<u64>),
}

impl AgentMachine {
    /// The machine of agent `config.id`, running to step `steps` (K).
    pub fn new(config: AgentConfig, steps: u64, timeouts: Option<Timeouts>) -> Self {
        let sources = std::iter::once(config.id).chain(config.neighbors.iter().map(|n| n.id)).collect();
        let degree = config.neighbors.len();
        Self {
            controller: AgentController::new(config),
            steps,
            k: 0,
            sources,
            own: Slots::new(1),
            neighbors: Slots::new(degree),
            broadcast: Slots::new(1),
            out: AgentControl { step: 0, agent: 0, u: Vec::new(), s: Vec::new(), c: 0.0, w_norm: 0.0, ages: None },
            plant_seen: false,
            ledger: Ledger::new(timeouts),
            schedule: Schedule::Lockstep,
            intake: Intake::default(),
            changes: VecDeque::new(),
            removed_at: None,
            joins_at: None,
            heard_while_waiting: false,
        }
    }

    /// An agent that joins the formation at step `joins_at` (a scenario's
    /// `join` event, [`AgentSetup`]'s `joins_at`): its first control is of
    /// that step, and what the run sends before is not for it.
    ///
    /// [`AgentSetup`]: crate::messages::AgentSetup
    pub fn joining_at(mut self, joins_at: Option<u64>) -> Self {
        if let Some(k) = joins_at {
            self.joins_at = Some(k);
            self.k = self.k.max(k);
            self.apply_changes();
        }
        self
    }

    /// Whether step `step` of the run comes before this agent joins.
    pub fn waiting_to_join(&self, step: u64) -> bool {
        self.joins_at.is_some_and(|j| step < j)
    }

    /// The neighbour changes the scenario's events make ([`AgentSetup`]'s
    /// `changes`): from each one's step on, the agent takes and uses those
    /// neighbours' states; from `removed_at` on it has left the formation
    /// (it computes nothing more, and ignores what the run goes on sending).
    /// A machine resumed at a later step applies those due.
    ///
    /// [`AgentSetup`]: crate::messages::AgentSetup
    pub fn with_changes(mut self, changes: Vec<NeighborChange>, removed_at: Option<u64>) -> Self {
        self.changes = changes.into();
        self.removed_at = removed_at;
        self.apply_changes();
        self
    }

    /// The plant changed the run from the current step on (a loss under
    /// `--on-loss continue`, an operator's `formation event`): this agent's
    /// part replaces what it was told before.
    fn reschedule(&mut self, r: &crate::messages::Reschedule) {
        if let Some(mine) = r.agents.iter().find(|a| a.agent == self.id()) {
            self.changes = mine.changes.clone().into();
            self.removed_at = mine.removed_at;
            self.apply_changes();
        }
    }

    /// Switches to the last neighbour list due at the current step. Newest
    /// wins (real time, the network model): the states held of the
    /// neighbours kept stay held, a new neighbour's is awaited.
    fn apply_changes(&mut self) {
        let mut due = None;
        while self.changes.front().is_some_and(|c| c.step <= self.k) {
            due = self.changes.pop_front();
        }
        if let Some(change) = due {
            let id = self.id();
            let sources: Vec<u32> = std::iter::once(id).chain(change.neighbors.iter().map(|n| n.id)).collect();
            let mut neighbors = Slots::new(change.neighbors.len());
            if let Schedule::Realtime(rt) = &mut self.schedule {
                let dim = self.controller.config().dim;
                for (q, j) in sources[1..].iter().enumerate() {
                    let old = self.sources[1..].iter().position(|o| o == j);
                    if let Some(p) = old.filter(|&p| self.neighbors.step_of(p).is_some()) {
                        neighbors.offer_newest(q, &self.neighbors.values()[p], dim);
                    }
                }
                rt.neighbors.resize_with(change.neighbors.len(), AgentState::blank);
            }
            self.sources = sources;
            self.neighbors = neighbors;
            self.controller.set_neighbors(change.neighbors);
        }
    }

    /// Newest wins: the step the pending trigger answers (a fresh own
    /// state's, or the sampling instant's) is reached, and the events due
    /// there apply. Whether the answer is to be given: not before this
    /// agent joins (the trigger is spent), not once it has left.
    fn reach_pending_step(&mut self) -> bool {
        let Schedule::Realtime(rt) = &mut self.schedule else { return true };
        let pending = match rt.trigger {
            Trigger::Fresh(true) => self.own.step_of(0),
            Trigger::Sample(due) => due,
            Trigger::Fresh(false) => None,
        };
        let Some(at) = pending else { return true };
        if self.joins_at.is_some_and(|j| at < j) {
            rt.trigger = match rt.trigger {
                Trigger::Fresh(_) => Trigger::Fresh(false),
                Trigger::Sample(_) => Trigger::Sample(None),
            };
            return false;
        }
        if at > self.k {
            self.k = at;
            self.apply_changes();
        }
        !self.removed()
    }

    /// Checkpoints are written: [`AgentMachine::poll`] says when.
    pub fn with_checkpoints(mut self) -> Self {
        self.intake.checkpoints = true;
        self
    }

    /// Switches to real-time mode (see the module docs): newest input wins,
    /// every new own state is answered at once.
    pub fn realtime(self) -> Self {
        self.newest_wins(Trigger::Fresh(false))
    }

    /// Switches to the network model's sampled schedule: newest input wins,
    /// and at every instant k ([`AgentMachine::handle_sample`]) the control
    /// of step k from the newest inputs held, fresh or not, relabelled to k
    /// (idle while one never came).
    pub fn sampled(self) -> Self {
        self.newest_wins(Trigger::Sample(None))
    }

    fn newest_wins(mut self, trigger: Trigger) -> Self {
        let blank = || AgentState { step: 0, t: 0.0, agent: 0, p: Vec::new(), v: Vec::new() };
        self.schedule = Schedule::Realtime(Box::new(RealtimeInputs {
            trigger,
            own: blank(),
            neighbors: (0..self.sources.len() - 1).map(|_| blank()).collect(),
            broadcast: LeaderBroadcast { step: 0, t: 0.0, e_r: Vec::new(), e_r_dot: Vec::new(), v_r: Vec::new() },
            idle: 0,
            used: Vec::with_capacity(self.sources.len() + 1),
            own_age: 0.0,
        }));
        self
    }

    /// Real time: the newest own state taken was `age` seconds old on
    /// arrival (from its publication stamp); the answer to it is for plant
    /// time t + `age`, which the delay-robust variant predicts from (the
    /// paper's law does not use it). Ignored in lockstep and when sampled.
    pub fn handle_own_age(&mut self, age: f64) {
        if let Schedule::Realtime(rt) = &mut self.schedule {
            if matches!(rt.trigger, Trigger::Fresh(_)) && age.is_finite() {
                rt.own_age = age.max(0.0);
            }
        }
    }

    /// Sampling instant k of the shared clock came (sampled schedule only):
    /// the events due at k apply now, before any input of k arrives (a new
    /// neighbour's state is taken, a removed agent takes nothing more).
    pub fn handle_sample(&mut self, k: u64) {
        if let Schedule::Realtime(rt) = &mut self.schedule {
            if let Trigger::Sample(due) = &mut rt.trigger {
                *due = Some(k);
                if k > self.k && !self.waiting_to_join(k) {
                    self.k = k;
                    self.apply_changes();
                }
            }
        }
    }

    /// Real time: the steps of the inputs the last control was computed
    /// from (own, the neighbours' in configuration order, the broadcast);
    /// empty in lockstep, where they are the control's step.
    pub fn used_steps(&self) -> &[u64] {
        match &self.schedule {
            Schedule::Realtime(rt) => &rt.used,
            Schedule::Lockstep => &[],
        }
    }

    /// Real-time mode: own states not answered because a neighbour's state
    /// or the broadcast had never arrived (0 in lockstep).
    pub fn idle(&self) -> u64 {
        match &self.schedule {
            Schedule::Realtime(rt) => rt.idle,
            Schedule::Lockstep => 0,
        }
    }

    /// The machine of an agent restarted from a checkpoint: its controller
    /// in `state` at the start of step `step`. `None` when the state does not
    /// fit the configuration.
    pub fn resume(
        config: AgentConfig,
        steps: u64,
        state: &ControllerState,
        step: u64,
        timeouts: Option<Timeouts>,
    ) -> Option<Self> {
        let mut m = Self::new(config.clone(), steps, timeouts);
        m.controller = AgentController::restore(config, state)?;
        m.k = step;
        // Behind the run until the catch-up: live inputs are for later steps.
        m.intake.kept = Some(Vec::new());
        Some(m)
    }

    /// What a checkpoint holds: the next step and the controller's state.
    pub fn checkpoint(&self) -> (u64, ControllerState) {
        (self.k, self.controller.state())
    }

    /// Starts the clock at `now`: an agent without a plant waits at most the
    /// startup timeout.
    pub fn start(&mut self, now: Duration) {
        self.ledger.deadline.set(now, self.ledger.timeouts.map(|t| t.startup));
    }

    /// This agent's id.
    pub fn id(&self) -> u32 {
        self.controller.config().id
    }

    /// Plugs a control law in after the project's ([`crate::control_hook`]):
    /// every control this machine sends goes through `hook` first.
    pub fn with_control_hook(mut self, hook: Box<dyn crate::control_hook::ControlHook>) -> Self {
        self.controller.set_hook(hook);
        self
    }

    /// The controller (read-only: its weights, its configuration).
    pub fn controller(&self) -> &AgentController {
        &self.controller
    }

    /// The agents whose states this agent takes: itself, then N_i.
    pub fn state_sources(&self) -> &[u32] {
        &self.sources
    }

    /// The step whose inputs are being gathered.
    pub fn step(&self) -> u64 {
        self.k
    }

    /// Sent the control of step K, or of the step before its removal by a
    /// scenario event: nothing more to do.
    pub fn finished(&self) -> bool {
        self.k > self.steps || self.removed()
    }

    /// Removed from the formation by a scenario event (from its step on).
    pub fn removed(&self) -> bool {
        self.removed_at.is_some_and(|r| self.k >= r)
    }

    /// The plant, or nothing once finished.
    pub fn waiting_for(&self) -> Vec<Process> {
        if self.finished() {
            Vec::new()
        } else {
            vec![Process::Plant]
        }
    }

    /// A process of the run appeared or went away; only the plant matters
    /// to an agent (the plant watches the others).
    pub fn handle_presence(&mut self, process: Process, present: bool, now: Duration) -> Result<(), Failure> {
        if process != Process::Plant {
            return Ok(());
        }
        if present && !self.plant_seen {
            self.plant_seen = true;
            self.ledger.deadline.set(now, self.ledger.timeouts.map(|t| t.plant_silence(self.k)));
        } else if !present && !self.finished() {
            self.ledger.deadline.clear();
            return Err(Failure::ProcessDied { process, step: self.k });
        }
        Ok(())
    }

    /// A state arrived on agent `key_agent`'s state key from session `sender`.
    pub fn handle_state(&mut self, key_agent: u32, sender: Option<&str>, state: &AgentState) -> Verdict {
        let verdict = self.admit_state(key_agent, sender, state);
        self.ledger.counters.count(verdict);
        verdict
    }

    fn admit_state(&mut self, key_agent: u32, sender: Option<&str>, st: &AgentState) -> Verdict {
        if let Err(v) = self.ledger.check_sender(Process::Plant, sender) {
            return v;
        }
        let Some(index) = self.sources.iter().position(|&j| j == key_agent) else {
            return Verdict::WrongSender;
        };
        if let Err(v) = same_id(key_agent, st.agent) {
            return v;
        }
        let dim = self.controller.config().dim;
        match (&mut self.schedule, index) {
            (Schedule::Realtime(rt), 0) => {
                let v = self.own.offer_newest(0, st, dim);
                if let (true, Trigger::Fresh(fresh)) = (v.accepted() && st.step <= self.steps, &mut rt.trigger) {
                    *fresh = true;
                }
                v
            }
            (Schedule::Realtime(_), i) => self.neighbors.offer_newest(i - 1, st, dim),
            (Schedule::Lockstep, 0) => self.own.offer(0, st, self.k, dim),
            (Schedule::Lockstep, i) => self.neighbors.offer(i - 1, st, self.k, dim),
        }
    }

    /// The leader's broadcast arrived from session `sender`.
    pub fn handle_broadcast(&mut self, sender: Option<&str>, broadcast: &LeaderBroadcast) -> Verdict {
        let verdict = match self.ledger.check_sender(Process::Leader, sender) {
            Err(v) => v,
            Ok(()) if matches!(self.schedule, Schedule::Realtime(_)) => {
                self.broadcast.offer_newest(0, broadcast, self.controller.config().dim)
            }
            Ok(()) => self.broadcast.offer(0, broadcast, self.k, self.controller.config().dim),
        };
        self.ledger.counters.count(verdict);
        verdict
    }

    /// Time passed: no plant at startup, or a plant gone silent.
    pub fn handle_timeout(&mut self, now: Duration) -> Result<(), Failure> {
        if !self.ledger.deadline.passed(now) {
            return Ok(());
        }
        let waited = self.ledger.deadline.waited;
        self.ledger.deadline.clear();
        if self.plant_seen {
            Err(Failure::PlantSilent { step: self.k, waited })
        } else {
            Err(Failure::Startup { missing: vec![Process::Plant], waited })
        }
    }

    /// What to do next, until `None`: a checkpoint when due, then the
    /// step's control once every input is in (eqs. 15_26, 15_27 run here);
    /// in real time, the answer to a fresh own state. A catch-up's steps are
    /// replayed here, one by one (only the controls the plant does not have
    /// yet come out), then the live inputs kept until it. Only progress
    /// moves the deadline.
    pub fn poll(&mut self, now: Duration) -> Result<Option<AgentOutput<'_>>, ControllerError> {
        if std::mem::take(&mut self.heard_while_waiting) && self.plant_seen {
            self.ledger.deadline.set(now, self.ledger.timeouts.map(|t| t.plant_silence(self.k)));
        }
        loop {
            if std::mem::take(&mut self.intake.checkpoint_now) {
                return Ok(Some(AgentOutput::Checkpoint));
            }
            if self.compute(now)? {
                if self.intake.checkpoints && self.k % CHECKPOINT_EVERY == 0 {
                    self.intake.checkpoint_due = Some(self.k);
                }
                if self.out.step >= self.intake.send_from {
                    return Ok(Some(AgentOutput::Control(&self.out)));
                }
                continue;
            }
            if let Some(step) = self.intake.replay.pop_front() {
                self.replay_step(&step);
                continue;
            }
            if !(self.intake.caught_up && self.intake.kept.is_some()) {
                return Ok(None);
            }
            // Caught up: the live inputs kept meanwhile, in order.
            for kept in self.intake.kept.take().unwrap_or_default() {
                // Counted as they are decided; the driver saw them as held.
                match kept {
                    Kept::Batch(sender, batch) => drop(self.receive_batch(sender.as_deref(), &batch)),
                    Kept::Broadcast(sender, b, tag) => drop(self.receive_broadcast(sender.as_deref(), &b, tag)),
                }
            }
        }
    }

    /// Computes the control into `out` when its inputs are in; whether it did.
    fn compute(&mut self, now: Duration) -> Result<bool, ControllerError> {
        if self.finished() {
            // Done, or removed by a scenario event: the plant gives its control.
            return Ok(false);
        }
        if !self.reach_pending_step() {
            return Ok(false);
        }
        let answered = match &mut self.schedule {
            Schedule::Realtime(rt) => {
                let inputs = (&self.own, &self.neighbors, &self.broadcast);
                match rt.answer(&mut self.controller, inputs, &mut self.out)? {
                    Some(k) => k,
                    None => return Ok(false),
                }
            }
            Schedule::Lockstep => {
                if !(self.own.complete() && self.neighbors.complete() && self.broadcast.complete()) {
                    return Ok(false);
                }
                let (own, broadcast) = (&self.own.values()[0], &self.broadcast.values()[0]);
                self.controller.step_into(own, self.neighbors.values(), broadcast, &mut self.out)?;
                self.own.clear();
                self.neighbors.clear();
                self.broadcast.clear();
                self.k
            }
        };
        self.step_done(answered, now);
        Ok(true)
    }

    /// The control of step `answered` is in `out`: on to the next step, the
    /// events due there applied, the plant-silence deadline moved.
    fn step_done(&mut self, answered: u64, now: Duration) {
        self.k = answered + 1;
        self.apply_changes();
        if self.finished() {
            self.ledger.deadline.clear();
        } else {
            self.ledger.deadline.set(now, self.ledger.timeouts.map(|t| t.plant_silence(self.k)));
        }
    }

    /// The in-process engine's delivery: step k's states of the whole run
    /// (agent j's at index j − 1) and the broadcast, read where they are
    /// instead of copied into the slots; `neighbors` is the driver's scratch
    /// (emptied and refilled with this agent's neighbours, so that its
    /// allocation serves every agent of a step). For inputs the slots would
    /// all accept (the right ids, step k, the space dimension) the control
    /// is the one `handle_state` of every source, `handle_broadcast` and
    /// `poll` give, the same bits; anything else, or a machine that is not
    /// plainly gathering a lockstep step (real time, a catch-up, one that
    /// writes checkpoints or has been told a session to take inputs from —
    /// the runtime's —, inputs already delivered, done, not joined yet),
    /// gives `Ok(None)` and the driver delivers into the slots, where the
    /// verdicts are told. A late copy of a step taken in place is a wrong
    /// step there, not a duplicate: the slots never held it.
    pub fn step_in_place<'s>(
        &mut self,
        states: &'s [AgentState],
        broadcast: &'s LeaderBroadcast,
        neighbors: &mut Vec<&'s AgentState>,
        now: Duration,
    ) -> Result<Option<&AgentControl>, ControllerError> {
        let k = self.k;
        let quiet = matches!(self.schedule, Schedule::Lockstep)
            && !self.finished()
            && !self.waiting_to_join(k)
            && !self.heard_while_waiting
            && self.intake.kept.is_none()
            && self.intake.replay.is_empty()
            && !self.intake.checkpoints
            && !self.intake.checkpoint_now
            && k >= self.intake.send_from
            && self.own.untouched()
            && self.neighbors.untouched()
            && self.broadcast.untouched()
            && self.ledger.check_sender(Process::Plant, None).is_ok()
            && self.ledger.check_sender(Process::Leader, None).is_ok();
        let dim = self.controller.config().dim;
        #[inline(always)]
        fn fits(states: &[AgentState], j: u32, k: u64, dim: usize) -> Option<&AgentState> {
            states.get((j as usize).wrapping_sub(1)).filter(|st| st.agent == j && st.step == k && st.dims_ok(dim))
        }
        if !quiet || broadcast.step != k || !broadcast.dims_ok(dim) {
            return Ok(None);
        }
        let Some(own) = fits(states, self.sources[0], k, dim) else { return Ok(None) };
        neighbors.clear();
        for &j in &self.sources[1..] {
            match fits(states, j, k, dim) {
                Some(st) => neighbors.push(st),
                None => return Ok(None),
            }
        }
        // `fits` checked what the controller would: ids in the order of the
        // neighbours (the sources are), step k, the dimension.
        self.controller.step_into_checked(own, neighbors, broadcast, &mut self.out)?;
        // As after the slots' step: their previous step holds nothing.
        self.own.clear();
        self.neighbors.clear();
        self.broadcast.clear();
        self.step_done(k, now);
        Ok(Some(&self.out))
    }
}

/// The intake of an agent process on real links (see the module docs).
impl AgentMachine {
    /// The plant's batch of a step from session `sender`: it vouches for the
    /// leader's session it names (the broadcasts held are decided against
    /// it), it is due a checkpoint, and the states this agent takes are
    /// taken, unless it repeats the last batch's step (the plant naming the
    /// leader again before a catch-up).
    pub fn receive_batch(&mut self, sender: Option<&str>, batch: &StepStates) -> Taken {
        if let Some(kept) = &mut self.intake.kept {
            if kept.len() < KEPT_BEFORE_CATCH_UP {
                kept.push(Kept::Batch(sender.map(str::to_owned), batch.clone()));
            }
            return Taken::of(Verdict::Held);
        }
        let mut taken = Taken::of(Verdict::Accepted);
        if self.ledger.check_sender(Process::Plant, sender).is_ok() {
            if self.intake.checkpoint_due.is_some_and(|d| batch.step >= d) && self.k == batch.step {
                self.intake.checkpoint_due = None;
                self.intake.checkpoint_now = true;
            }
            if !batch.leader.is_empty() && self.sender_of(Process::Leader) != Some(batch.leader.as_str()) {
                self.expect_sender(Process::Leader, &batch.leader);
            }
            taken.held = self.decide_held(&mut taken.broadcast);
            if self.intake.last_batch == Some(batch.step) {
                return taken;
            }
            self.intake.last_batch = Some(batch.step);
            if let Some(r) = batch.reschedule.as_ref().filter(|r| r.step == batch.step && batch.step == self.k) {
                self.reschedule(r);
            }
        }
        if self.removed() {
            // Removed by a scenario event: the run goes on without this agent.
            return taken;
        }
        if self.waiting_to_join(batch.step) {
            // Joins later: the plant is alive, the run not yet this agent's.
            self.heard_while_waiting = true;
            return taken;
        }
        let own = self.id();
        for st in &batch.states {
            if self.sources.contains(&st.agent) {
                let v = self.handle_state(st.agent, sender, st);
                taken.own_state |= v.accepted() && st.agent == own;
                taken.note(v);
            }
        }
        taken
    }

    /// The leader's broadcast from session `sender`, with the driver's
    /// `tag`: taken from the leader the plant named; from any other session
    /// (none named yet, or a restarted leader whose new session the plant's
    /// next batch names) held until that batch, then checked against the
    /// leader it names: a broadcast is never taken unchecked.
    pub fn receive_broadcast(&mut self, sender: Option<&str>, b: &LeaderBroadcast, tag: Option<u64>) -> Taken {
        if self.removed() || self.waiting_to_join(b.step) {
            // Removed by a scenario event, or joining later: what the run
            // sends the other hosted agents is genuine and not for this one.
            return Taken::of(Verdict::Accepted);
        }
        if let Some(kept) = &mut self.intake.kept {
            if kept.len() < KEPT_BEFORE_CATCH_UP {
                kept.push(Kept::Broadcast(sender.map(str::to_owned), b.clone(), tag));
            }
            return Taken::of(Verdict::Held);
        }
        if sender.is_some() && self.sender_of(Process::Leader) == sender {
            let v = self.handle_broadcast(sender, b);
            let mut taken = Taken::of(v);
            taken.broadcast = v.accepted().then_some(TakenBroadcast { tag });
            return taken;
        }
        if self.intake.held.len() < HELD_BROADCASTS {
            self.intake.held.push(Held { sender: sender.map(str::to_owned), broadcast: b.clone(), tag });
        }
        Taken::of(Verdict::Held)
    }

    /// Decides the held broadcasts against the leader now named; the most
    /// severe verdict, and into `taken` the tag of the last one taken.
    fn decide_held(&mut self, taken: &mut Option<TakenBroadcast>) -> Option<Verdict> {
        let mut worst: Option<Taken> = None;
        for h in std::mem::take(&mut self.intake.held) {
            let v = self.handle_broadcast(h.sender.as_deref(), &h.broadcast);
            if v.accepted() {
                *taken = Some(TakenBroadcast { tag: h.tag });
            }
            match &mut worst {
                Some(w) => w.note(v),
                None => worst = Some(Taken::of(v)),
            }
        }
        worst.map(|w| w.verdict)
    }

    /// The plant's catch-up of a resumed agent, from session `sender`: its
    /// steps are replayed by [`AgentMachine::poll`], which sends only the
    /// controls from `at` on; the live inputs kept meanwhile follow.
    pub fn handle_catch_up(&mut self, sender: Option<&str>, c: &CatchUp) -> Verdict {
        let v = self.handle_from_plant(sender);
        if !v.accepted() {
            return v;
        }
        self.intake.send_from = c.at;
        // The plant's batch of step `at` (naming the leader) is not new.
        self.intake.last_batch = Some(c.at);
        self.intake.replay.extend(c.steps.iter().cloned());
        self.intake.kept.get_or_insert_with(Vec::new);
        self.intake.caught_up = true;
        Verdict::Accepted
    }

    /// One step of a catch-up: the plant's own copy of the inputs (checked
    /// at the catch-up), into the slots.
    fn replay_step(&mut self, step: &CatchUpStep) {
        let dim = self.controller.config().dim;
        for st in &step.states {
            if let Some(index) = self.sources.iter().position(|&j| j == st.agent) {
                let v = match index {
                    0 => self.own.offer(0, st, self.k, dim),
                    i => self.neighbors.offer(i - 1, st, self.k, dim),
                };
                self.ledger.counters.count(v);
            }
        }
        if let Some(b) = &step.broadcast {
            let v = self.broadcast.offer(0, b, self.k, dim);
            self.ledger.counters.count(v);
        }
    }
}

impl RealtimeInputs {
    /// Real-time mode's answer to a fresh own state of step k (sampled: to
    /// instant k): the control of step k into `out` from the newest inputs
    /// held (own, neighbours', broadcast), relabelled to k; `Some(k)`, or
    /// `None` when nothing is to be answered or an input never came (idle).
    fn answer(
        &mut self,
        controller: &mut AgentController,
        (own, neighbors, broadcast): (&Slots<AgentState>, &Slots<AgentState>, &Slots<LeaderBroadcast>),
        out: &mut AgentControl,
    ) -> Result<Option<u64>, ControllerError> {
        let instant = match &mut self.trigger {
            Trigger::Fresh(fresh) => match std::mem::take(fresh) {
                true => None,
                false => return Ok(None),
            },
            Trigger::Sample(due) => match due.take() {
                Some(k) => Some(k),
                None => return Ok(None),
            },
        };
        if !(own.complete() && neighbors.complete() && broadcast.complete()) {
            self.idle += 1;
            return Ok(None);
        }
        let own = &own.values()[0];
        let k = instant.unwrap_or(own.step);
        self.used.clear();
        self.used.push(own.step);
        self.own.clone_from(own);
        self.own.step = k;
        for (dst, src) in self.neighbors.iter_mut().zip(neighbors.values()) {
            self.used.push(src.step);
            dst.clone_from(src);
            dst.step = k;
        }
        let b = &broadcast.values()[0];
        self.used.push(b.step);
        self.broadcast.clone_from(b);
        self.broadcast.step = k;
        // The plant time of this answer, for the delay-robust variant's ages
        // (the inputs keep their own sampling times `t`).
        let now = match instant {
            Some(k) => k as f64 * controller.config().control_period,
            None => self.own.t + self.own_age,
        };
        controller.step_at(now, &self.own, &self.neighbors, &self.broadcast, out)?;
        Ok(Some(k))
    }
}

impl Machine for AgentMachine {
    fn ledger(&self) -> &Ledger {
        &self.ledger
    }

    fn ledger_mut(&mut self) -> &mut Ledger {
        &mut self.ledger
    }
}

impl FollowsPlant for AgentMachine {
    /// The plant announced that the run is over (real-time mode, where the
    /// agent may never see the last step's state: nothing is resent).
    fn handle_plant_done(&mut self) {
        if let Schedule::Realtime(_) = self.schedule {
            self.k = self.k.max(self.steps + 1);
            self.ledger.deadline.clear();
        }
    }
}
