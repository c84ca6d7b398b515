//! An agent's side of the protocol: gather its own state, its neighbours'
//! states and the leader's broadcast of step k, then one control.
//!
//! The neighbour routing lives here once: [`AgentMachine::state_sources`] is
//! what the agent listens to (the runtime subscribes to exactly those keys,
//! the engine delivers exactly those states), and an inbound state lands in
//! the slot of its sender, in the order of [`AgentConfig::neighbors`].

use super::slot::{same_id, Slots};
use super::{Failure, FollowsPlant, Ledger, Machine, Process, Timeouts, Verdict};
use crate::controller::{AgentConfig, AgentController, ControllerError, ControllerState};
use crate::messages::{AgentControl, AgentState, LeaderBroadcast};
use std::time::Duration;

/// What the agent has to send.
#[derive(Debug)]
pub enum AgentOutput<'a> {
    /// The control of one step.
    Control(&'a AgentControl),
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
    /// The own state in the slot has not been answered yet.
    fresh: bool,
    own: AgentState,
    neighbors: Vec<AgentState>,
    broadcast: LeaderBroadcast,
    /// Own states not answered because an input had never arrived.
    idle: u64,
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
        }
    }

    /// Switches to real-time mode (see the module docs): newest input wins,
    /// every new own state is answered at once.
    pub fn realtime(mut self) -> Self {
        let blank = || AgentState { step: 0, t: 0.0, agent: 0, p: Vec::new(), v: Vec::new() };
        self.schedule = Schedule::Realtime(Box::new(RealtimeInputs {
            fresh: false,
            own: blank(),
            neighbors: (0..self.sources.len() - 1).map(|_| blank()).collect(),
            broadcast: LeaderBroadcast { step: 0, t: 0.0, e_r: Vec::new(), e_r_dot: Vec::new(), v_r: Vec::new() },
            idle: 0,
        }));
        self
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

    /// Sent the control of step K: nothing more to do.
    pub fn finished(&self) -> bool {
        self.k > self.steps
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
                if v.accepted() && st.step <= self.steps {
                    rt.fresh = true;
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

    /// The step's control once every input is in (eqs. 15_26, 15_27 run
    /// here), else `None`; in real time, the answer to a fresh own state.
    /// Only progress moves the deadline.
    pub fn poll(&mut self, now: Duration) -> Result<Option<AgentOutput<'_>>, ControllerError> {
        let answered = match &mut self.schedule {
            Schedule::Realtime(rt) => {
                let inputs = (&self.own, &self.neighbors, &self.broadcast);
                match rt.answer(&mut self.controller, inputs, &mut self.out)? {
                    Some(k) => k,
                    None => return Ok(None),
                }
            }
            Schedule::Lockstep => {
                if !(self.own.complete() && self.neighbors.complete() && self.broadcast.complete()) {
                    return Ok(None);
                }
                let (own, broadcast) = (&self.own.values()[0], &self.broadcast.values()[0]);
                self.controller.step_into(own, self.neighbors.values(), broadcast, &mut self.out)?;
                self.own.clear();
                self.neighbors.clear();
                self.broadcast.clear();
                self.k
            }
        };
        self.k = answered + 1;
        if self.finished() {
            self.ledger.deadline.clear();
        } else {
            self.ledger.deadline.set(now, self.ledger.timeouts.map(|t| t.plant_silence(self.k)));
        }
        Ok(Some(AgentOutput::Control(&self.out)))
    }
}

impl RealtimeInputs {
    /// Real-time mode's answer to a fresh own state of step k: the control
    /// of step k into `out` from the newest inputs held (own, neighbours',
    /// broadcast), relabelled to k; `Some(k)`, or `None` when the own state
    /// is not fresh or another input never came (idle).
    fn answer(
        &mut self,
        controller: &mut AgentController,
        (own, neighbors, broadcast): (&Slots<AgentState>, &Slots<AgentState>, &Slots<LeaderBroadcast>),
        out: &mut AgentControl,
    ) -> Result<Option<u64>, ControllerError> {
        if !std::mem::take(&mut self.fresh) {
            return Ok(None);
        }
        if !(neighbors.complete() && broadcast.complete()) {
            self.idle += 1;
            return Ok(None);
        }
        let own = &own.values()[0];
        let k = own.step;
        self.own.clone_from(own);
        for (dst, src) in self.neighbors.iter_mut().zip(neighbors.values()) {
            dst.clone_from(src);
            dst.step = k;
        }
        self.broadcast.clone_from(&broadcast.values()[0]);
        self.broadcast.step = k;
        controller.step_into(&self.own, &self.neighbors, &self.broadcast, out)?;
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
