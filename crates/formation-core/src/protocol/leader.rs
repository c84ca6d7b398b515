//! The leader's side of the protocol: join once the plant and every agent
//! are present, then one broadcast (Assumption 5) per state of its tracking
//! agent.
//!
//! In real-time mode ([`LeaderMachine::realtime`]) the leader answers every
//! state of its tracking agent that is newer than the last one it answered,
//! with the broadcast of that state's step; an older one is stale.

use super::slot::{same_id, Slots};
use super::{Failure, FollowsPlant, Ledger, Machine, Process, Timeouts, Verdict};
use crate::leader::{Leader, LeaderError};
use crate::messages::{AgentState, CatchUp, LeaderBroadcast};
use std::collections::BTreeSet;
use std::time::Duration;

/// What the leader has to send.
#[derive(Debug)]
pub enum LeaderOutput<'a> {
    /// Declare the leader present: every agent and the plant now hear it.
    Join,
    /// The broadcast of one step.
    Broadcast(&'a LeaderBroadcast),
}

/// The leader's protocol state machine around a [`Leader`].
#[derive(Debug)]
pub struct LeaderMachine {
    leader: Leader,
    leader_agent: u32,
    dim: usize,
    steps: u64,
    want: BTreeSet<Process>,
    present: BTreeSet<Process>,
    joined: bool,
    join_due: bool,
    /// Lockstep: an agent came back (restarted); the last broadcast is sent
    /// again (see [`LeaderMachine::handle_presence`]).
    resend_due: bool,
    /// `out` holds a broadcast this machine computed (not the placeholder).
    broadcast_once: bool,
    next: u64,
    input: Slots<AgentState>,
    out: LeaderBroadcast,
    ledger: Ledger,
    schedule: Schedule,
    /// Scenario events: from step `.0` on, agent `.1` is tracked.
    handovers: std::collections::VecDeque<(u64, u32)>,
    /// The step the agent tracked now was handed over at (0: from the start).
    tracking_since: u64,
}

/// The leader's schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Schedule {
    /// One broadcast per step, in order.
    Lockstep,
    /// Every fresh state answered; `fresh`: the held one is not answered yet.
    Realtime { fresh: bool },
    /// The network model's: at every sampling instant t_k of the shared
    /// clock, a broadcast from the newest state held, fresh or not
    /// (`due`: an instant came).
    Sampled { due: bool },
}

impl LeaderMachine {
    /// The machine of a leader of `agents` agents that tracks through
    /// `leader_agent`, in dimension `dim`, to step `steps` (K).
    pub fn new(
        leader: Leader,
        leader_agent: u32,
        agents: u32,
        dim: usize,
        steps: u64,
        timeouts: Option<Timeouts>,
    ) -> Self {
        let mut want: BTreeSet<Process> = (1..=agents).map(Process::Agent).collect();
        want.insert(Process::Plant);
        Self {
            leader,
            leader_agent,
            dim,
            steps,
            want,
            present: BTreeSet::new(),
            joined: false,
            join_due: false,
            resend_due: false,
            broadcast_once: false,
            next: 0,
            input: Slots::new(1),
            out: LeaderBroadcast { step: 0, t: 0.0, e_r: Vec::new(), e_r_dot: Vec::new(), v_r: Vec::new() },
            ledger: Ledger::new(timeouts),
            schedule: Schedule::Lockstep,
            handovers: Default::default(),
            tracking_since: 0,
        }
    }

    /// The scenario's changes of tracking agent ([`LeaderSetup`]'s
    /// `handovers`): from step k on, the broadcast is computed from agent
    /// j's state (newest wins: from the first state of step k or later).
    ///
    /// [`LeaderSetup`]: crate::messages::LeaderSetup
    pub fn with_handovers(mut self, handovers: Vec<(u64, u32)>) -> Self {
        self.handovers = handovers.into();
        self.apply_handovers();
        self
    }

    /// The plant changed the run from step `r.step` on (a loss under
    /// `--on-loss continue`, an operator's event; in its batch of that
    /// step): its handovers replace those the leader was told before.
    /// Lockstep, before the state of that step.
    pub fn reschedule(&mut self, sender: Option<&str>, r: &crate::messages::Reschedule) {
        if r.step == self.next && self.ledger.check_sender(Process::Plant, sender).is_ok() {
            self.handovers = r.handovers.iter().copied().collect();
            self.apply_handovers();
        }
    }

    /// Tracks the agent due at the next step.
    fn apply_handovers(&mut self) {
        self.hand_over_by(self.next);
    }

    /// Tracks the agent due at step `step`; whether that is another one.
    fn hand_over_by(&mut self, step: u64) -> bool {
        let mut changed = false;
        while let Some(&(from, agent)) = self.handovers.front().filter(|h| h.0 <= step) {
            self.handovers.pop_front();
            changed |= agent != self.leader_agent;
            self.leader_agent = agent;
            self.tracking_since = from;
            self.leader.track(agent);
        }
        changed
    }

    /// Switches to real-time mode (see the module docs).
    pub fn realtime(mut self) -> Self {
        self.schedule = Schedule::Realtime { fresh: false };
        self
    }

    /// Switches to the network model's sampled schedule: newest input
    /// wins, and at every instant ([`LeaderMachine::handle_sample`]) the
    /// broadcast of the newest state held, fresh or not (a lost broadcast
    /// is repaired at the next instant).
    pub fn sampled(mut self) -> Self {
        self.schedule = Schedule::Sampled { due: false };
        self
    }

    /// A sampling instant of the shared clock came (sampled schedule only).
    pub fn handle_sample(&mut self) {
        if let Schedule::Sampled { due } = &mut self.schedule {
            *due = true;
        }
    }

    /// The plant's catch-up of a restarted leader, from session `sender`:
    /// the run goes on from its step `at` (earlier steps are done), with the
    /// state of the leader's agent it holds; the verdict of the last state.
    pub fn handle_catch_up(&mut self, sender: Option<&str>, c: &CatchUp) -> Verdict {
        let v = self.handle_from_plant(sender);
        if !v.accepted() {
            return v;
        }
        self.next = c.at;
        self.apply_handovers();
        self.input.clear();
        let mut verdict = Verdict::Accepted;
        for st in c.steps.iter().flat_map(|s| &s.states) {
            verdict = self.handle_state(st.agent, sender, st);
        }
        verdict
    }

    /// Starts the startup clock at `now`.
    pub fn start(&mut self, now: Duration) {
        self.ledger.deadline.set(now, self.ledger.timeouts.map(|t| t.startup));
    }

    /// The agent whose state the leader reads.
    pub fn leader_agent(&self) -> u32 {
        self.leader_agent
    }

    /// The agent tracked at step `step` by the handovers known (the one
    /// tracked now for a step before the next handover).
    pub fn tracking_at(&self, step: u64) -> u32 {
        self.handovers.iter().take_while(|h| h.0 <= step).last().map_or(self.leader_agent, |h| h.1)
    }

    /// The next step to broadcast.
    pub fn next_step(&self) -> u64 {
        self.next
    }

    /// Broadcast step K: nothing more to do.
    pub fn finished(&self) -> bool {
        self.next > self.steps
    }

    /// Before joining: the processes not yet seen; then the plant.
    pub fn waiting_for(&self) -> Vec<Process> {
        if self.joined {
            if self.finished() {
                Vec::new()
            } else {
                vec![Process::Plant]
            }
        } else {
            self.want.difference(&self.present).copied().collect()
        }
    }

    /// A process of the run appeared or went away.
    ///
    /// Lockstep, once joined: an agent that appears again is a restarted
    /// one, and its new session may have missed the last broadcast. Its
    /// token reached us after its subscriptions did (declarations keep
    /// their order on a link), but the plant may have seen it earlier,
    /// caught it up and moved on before we knew of the subscription: then
    /// the broadcast of the step it waits for went to nobody. So the last
    /// broadcast goes out again; a session that had it counts a duplicate.
    pub fn handle_presence(&mut self, process: Process, present: bool, now: Duration) -> Result<(), Failure> {
        if !self.joined {
            if !self.want.contains(&process) {
                return Ok(());
            }
            if present {
                self.present.insert(process);
            } else {
                self.present.remove(&process);
            }
            if self.present.len() == self.want.len() {
                self.joined = true;
                self.join_due = true;
                self.ledger.deadline.set(now, self.ledger.timeouts.map(|t| t.plant_silence(0)));
            }
            return Ok(());
        }
        if process == Process::Plant && !present && !self.finished() {
            self.ledger.deadline.clear();
            return Err(Failure::ProcessDied { process, step: self.next });
        }
        if present && matches!(process, Process::Agent(_)) && self.schedule == Schedule::Lockstep && self.broadcast_once
        {
            self.resend_due = true;
        }
        Ok(())
    }

    /// A state arrived on agent `key_agent`'s state key from session `sender`.
    pub fn handle_state(&mut self, key_agent: u32, sender: Option<&str>, state: &AgentState) -> Verdict {
        let verdict = self.admit(key_agent, sender, state);
        self.ledger.counters.count(verdict);
        verdict
    }

    fn admit(&mut self, key_agent: u32, sender: Option<&str>, st: &AgentState) -> Verdict {
        if let Err(v) = self.ledger.check_sender(Process::Plant, sender) {
            return v;
        }
        if !self.joined {
            return Verdict::Early;
        }
        if self.schedule != Schedule::Lockstep {
            // Newest wins: a state of the handover's step or later is the
            // new agent's (the one held, the old agent's, is not used again);
            // one of the old agent's still in flight is outdated.
            if self.hand_over_by(st.step) {
                self.input = Slots::new(1);
            }
            if key_agent != self.leader_agent && st.step < self.tracking_since {
                return Verdict::Stale;
            }
        }
        if key_agent != self.leader_agent {
            return Verdict::WrongSender;
        }
        if let Err(v) = same_id(key_agent, st.agent) {
            return v;
        }
        match &mut self.schedule {
            Schedule::Realtime { fresh } => {
                let v = self.input.offer_newest(0, st, self.dim);
                if v.accepted() && st.step <= self.steps {
                    *fresh = true;
                }
                v
            }
            Schedule::Sampled { .. } => self.input.offer_newest(0, st, self.dim),
            Schedule::Lockstep => self.input.offer(0, st, self.next, self.dim),
        }
    }

    /// Time passed: the barrier or the plant took too long.
    pub fn handle_timeout(&mut self, now: Duration) -> Result<(), Failure> {
        if !self.ledger.deadline.passed(now) {
            return Ok(());
        }
        let waited = self.ledger.deadline.waited;
        self.ledger.deadline.clear();
        if self.joined {
            Err(Failure::PlantSilent { step: self.next, waited })
        } else {
            Err(Failure::Startup { missing: self.waiting_for(), waited })
        }
    }

    /// What to send now, if anything. Only progress (a broadcast computed)
    /// moves the deadline: a flood of stray messages must not keep a leader
    /// waiting on a frozen plant.
    pub fn poll(&mut self, now: Duration) -> Result<Option<LeaderOutput<'_>>, LeaderError> {
        if std::mem::take(&mut self.join_due) {
            return Ok(Some(LeaderOutput::Join));
        }
        if std::mem::take(&mut self.resend_due) {
            return Ok(Some(LeaderOutput::Broadcast(&self.out)));
        }
        match &mut self.schedule {
            Schedule::Realtime { fresh } => {
                if !std::mem::take(fresh) {
                    return Ok(None);
                }
                self.out = self.leader.broadcast(&self.input.values()[0])?;
                self.next = self.out.step + 1;
            }
            Schedule::Sampled { due } => {
                if !(std::mem::take(due) && self.input.complete()) {
                    return Ok(None);
                }
                self.out = self.leader.broadcast(&self.input.values()[0])?;
                self.next = self.out.step + 1;
            }
            Schedule::Lockstep => {
                if !self.input.complete() {
                    return Ok(None);
                }
                self.out = self.leader.broadcast(&self.input.values()[0])?;
                self.input.clear();
                self.next += 1;
                self.apply_handovers();
            }
        }
        self.broadcast_once = true;
        if self.finished() {
            self.ledger.deadline.clear();
        } else {
            self.ledger.deadline.set(now, self.ledger.timeouts.map(|t| t.plant_silence(self.next)));
        }
        Ok(Some(LeaderOutput::Broadcast(&self.out)))
    }
}

impl Machine for LeaderMachine {
    fn ledger(&self) -> &Ledger {
        &self.ledger
    }

    fn ledger_mut(&mut self) -> &mut Ledger {
        &mut self.ledger
    }
}

impl FollowsPlant for LeaderMachine {
    /// The plant announced that the run is over (real-time mode: the last
    /// step's state may never come).
    fn handle_plant_done(&mut self) {
        if self.schedule != Schedule::Lockstep {
            self.next = self.next.max(self.steps + 1);
            self.ledger.deadline.clear();
        }
    }
}
