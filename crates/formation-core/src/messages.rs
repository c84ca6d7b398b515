//! The plain messages that plant, leader and agents exchange.
//!
//! The in-process engine and the Zenoh runtime pass exactly these values, so a
//! run gives the same numbers whichever carries them. Vectors are `Vec<f64>` of
//! length `d` (the space dimension, 2 or 3). Agent ids are 1-based, as in the
//! paper (agent 1 is the leader's partner that tracks the target), everywhere a
//! user sees them: messages, keys, CLI, CSV columns. Slices in code are 0-based.

use crate::controller::{AgentConfig, ControllerState};
use crate::leader::{Leader, Target};
use serde::{Deserialize, Serialize};

/// Plant → agent `agent`, its neighbours and the leader: the state at step `step`.
#[derive(Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentState {
    /// Control step index k (t = k · control period).
    pub step: u64,
    /// Simulated time t_k in seconds.
    pub t: f64,
    /// 1-based agent id.
    pub agent: u32,
    /// Position p_i(t_k).
    pub p: Vec<f64>,
    /// Velocity v_i(t_k).
    pub v: Vec<f64>,
}

/// Plant → every agent process and the leader: all agents' states at step
/// `step` in one message, so a receiving process gets one delivery per step
/// instead of one per state it takes (the per-agent state keys carry the same
/// states, for observers).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepStates {
    /// Control step index k of every state inside.
    pub step: u64,
    /// The session the plant granted the leader's id (empty before the
    /// leader joined): agents take broadcasts from that session only, as
    /// vouched for by the plant, and learn a restarted leader's new one here.
    pub leader: String,
    /// The states of agents 1..=N, in id order.
    pub states: Vec<AgentState>,
    /// A change the plant made during the run (`--on-loss continue`
    /// removing a dead agent, an operator's `formation event`), from this
    /// step on; `None` on every other batch.
    pub reschedule: Option<Reschedule>,
}

/// In a batch: what changes from its step on, for the processes it concerns.
/// It replaces what they were told before about the steps from then on (at
/// their join, or in an earlier reschedule).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Reschedule {
    /// The batch's step, the first one the change applies to.
    pub step: u64,
    /// Every agent whose neighbours, distances or removal change.
    pub agents: Vec<AgentReschedule>,
    /// The leader's tracking agent: at `step`, then each later handover.
    pub handovers: Vec<(u64, u32)>,
}

/// An operator → the plant (`formation event`): apply an event at the
/// plant's next step. `event` is one `[[events]]` table in the scenario's
/// TOML, without `step` (`kind = "scale"`, `factor = 1.5`): the scenario's
/// own syntax, checked as the file's is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EventRequest {
    /// The event's keys, TOML.
    pub event: String,
}

/// The plant's answer to an [`EventRequest`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum EventReply {
    /// Applied from this step on; the event as `summary.json` lists it (JSON).
    Applied {
        /// The first step with the change.
        step: u64,
        /// The applied event, JSON.
        event: String,
    },
    /// Not applied, and why.
    Refused(String),
}

impl EventReply {
    /// The step and the applied event, or the plant's reason.
    pub fn into_result(self) -> Result<(u64, String), String> {
        match self {
            EventReply::Applied { step, event } => Ok((step, event)),
            EventReply::Refused(reason) => Err(reason),
        }
    }
}

/// One agent's schedule from a [`Reschedule`]'s step on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentReschedule {
    /// The agent (1-based).
    pub agent: u32,
    /// Its neighbour lists from then on (the first at the reschedule's step
    /// when that one changes), as [`AgentSetup::changes`].
    pub changes: Vec<crate::controller::NeighborChange>,
    /// The step from which it computes nothing, as [`AgentSetup::removed_at`].
    pub removed_at: Option<u64>,
}

/// Agent `agent` → plant: the control held over `[t_k, t_{k+1})`, with diagnostics.
#[derive(Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentControl {
    /// Control step index k this control answers.
    pub step: u64,
    /// 1-based agent id.
    pub agent: u32,
    /// Control input u_i (eq. 15_26).
    pub u: Vec<f64>,
    /// Sliding variable s_i = v_i − ν_i (eq. 10).
    pub s: Vec<f64>,
    /// Adaptive gain c_i(t) (eq. C).
    pub c: f64,
    /// Frobenius norm of the RBF weights ‖Ŵ_i‖_F (eq. 15_27).
    pub w_norm: f64,
    /// Real-time mode: how old the inputs of this control were when it was
    /// computed (measured by the agent's driver); `None` in lockstep, where
    /// every input is of step `step` by construction.
    pub ages: Option<InputAgesAtUse>,
}

impl AgentControl {
    /// u = 0 for agent `agent` at step `step` in dimension `dim`: what the
    /// plant holds before an agent's first control (real time) and for an
    /// agent a scenario event removed.
    pub fn zero(step: u64, agent: u32, dim: usize) -> Self {
        Self { step, agent, u: vec![0.0; dim], s: vec![0.0; dim], c: 0.0, w_norm: 0.0, ages: None }
    }
}

/// How old an agent's inputs were when it computed a control (real-time
/// mode): from the moment each was published to the moment it was used, on
/// the sender's and the agent's wall clocks (synchronised clocks across
/// hosts; exact on one host and across its network namespaces).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct InputAgesAtUse {
    /// The plant's batch holding the agent's own and its neighbours' states, s.
    pub states: f64,
    /// The leader's broadcast, s.
    pub broadcast: f64,
}

/// How the processes of a run keep time, as the plant tells each one at its join.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// Lockstep or real time.
    pub clock: Clock,
    /// Real time: the scenario's `[network]`, injected by every receiving
    /// process on the links it models (`None`: the links as they are).
    pub network: Option<NetworkSetup>,
}

/// A `[network]` section on the wire: one [`LinkSetup`] per link, in
/// [`crate::network::Link`] order.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NetworkSetup {
    /// `plant_state`.
    pub plant_state: LinkSetup,
    /// `neighbor_state` (no such hop in the runtime: carried for completeness).
    pub neighbor_state: LinkSetup,
    /// `leader_broadcast`.
    pub leader_broadcast: LinkSetup,
    /// `agent_control`.
    pub agent_control: LinkSetup,
}

/// One link of a [`NetworkSetup`] (see [`crate::network::LinkSpec`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LinkSetup {
    /// Latency L, s.
    pub latency: f64,
    /// Jitter bound J, s.
    pub jitter: f64,
    /// Loss probability p.
    pub loss: f64,
    /// Seed of the link's streams.
    pub seed: u64,
}

/// How the processes of a distributed run keep time (`--clock`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Clock {
    /// Every step waits for every message: the network can slow a run but
    /// never change it (byte-identical to `formation sim`).
    #[default]
    Lockstep,
    /// The plant ticks on the wall clock, one control period per tick, and
    /// waits for nothing; agents and the leader answer as inputs arrive, on
    /// the newest they hold (docs/realtime.md).
    Realtime,
}

/// A process hosting several agents → plant: their controls of step `step`
/// in one message (one delivery per process per step instead of one per agent).
#[derive(Debug, PartialEq, Serialize, Deserialize)]
pub struct StepControls {
    /// Control step index k of every control inside.
    pub step: u64,
    /// The hosted agents' controls, in id order.
    pub controls: Vec<AgentControl>,
}

/// Leader → agents: the target-relative state of Assumption 5 at step `step`.
#[derive(Debug, PartialEq, Serialize, Deserialize)]
pub struct LeaderBroadcast {
    /// Control step index k.
    pub step: u64,
    /// Simulated time t_k in seconds.
    pub t: f64,
    /// Tracking error e_r = p_r − p_1.
    pub e_r: Vec<f64>,
    /// Its derivative ė_r = v_r − v_1.
    pub e_r_dot: Vec<f64>,
    /// Target velocity v_r = ṗ_r.
    pub v_r: Vec<f64>,
}

// `Clone` by hand so that `clone_from` reuses the vectors: the protocol's
// slots and the plant copy every message of every step with it, and the
// derived one allocates each time (about a fifth of the engine's instructions).
impl Clone for AgentState {
    fn clone(&self) -> Self {
        Self { step: self.step, t: self.t, agent: self.agent, p: self.p.clone(), v: self.v.clone() }
    }

    fn clone_from(&mut self, o: &Self) {
        self.step = o.step;
        self.t = o.t;
        self.agent = o.agent;
        self.p.clone_from(&o.p);
        self.v.clone_from(&o.v);
    }
}

impl Clone for AgentControl {
    fn clone(&self) -> Self {
        Self {
            step: self.step,
            agent: self.agent,
            u: self.u.clone(),
            s: self.s.clone(),
            c: self.c,
            w_norm: self.w_norm,
            ages: self.ages,
        }
    }

    fn clone_from(&mut self, o: &Self) {
        self.step = o.step;
        self.agent = o.agent;
        self.u.clone_from(&o.u);
        self.s.clone_from(&o.s);
        self.c = o.c;
        self.w_norm = o.w_norm;
        self.ages = o.ages;
    }
}

impl Clone for LeaderBroadcast {
    fn clone(&self) -> Self {
        Self { step: self.step, t: self.t, e_r: self.e_r.clone(), e_r_dot: self.e_r_dot.clone(), v_r: self.v_r.clone() }
    }

    fn clone_from(&mut self, o: &Self) {
        self.step = o.step;
        self.t = o.t;
        self.e_r.clone_from(&o.e_r);
        self.e_r_dot.clone_from(&o.e_r_dot);
        self.v_r.clone_from(&o.v_r);
    }
}

/// Lifecycle phase reported by the plant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Phase {
    /// Waiting at the startup barrier for leader and agents.
    Waiting,
    /// Stepping.
    Running,
    /// Horizon reached, results written.
    Done,
    /// Stopped on an error (a process died or timed out).
    Failed,
}

/// Plant → anyone watching: progress and headline metrics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlantStatus {
    /// Last completed control step.
    pub step: u64,
    /// Simulated time of that step.
    pub t: f64,
    /// Average distance error ζ(t) at that step.
    pub ade: f64,
    /// σ_min of the normalized rigidity matrix at that step (NaN when not computed).
    pub sigma_min: f64,
    /// Lifecycle phase.
    pub phase: Phase,
}

/// A process → the plant: "let me run as the process of this key" (the
/// payload of a query on the setup key). The plant grants each process of
/// the run to one claimant at a time (one id, one process).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JoinRequest {
    /// Who asks: the asking session's Zenoh id, so that the plant tells a
    /// retry by the same process from a second process with the same id.
    pub claimant: String,
    /// A restarted process: the step it resumes from (an agent's checkpoint
    /// step; the plant sends the inputs from there on). `None` at a first start.
    pub resume_from: Option<u64>,
}

/// The plant → a process that rejoined a running run: the inputs it missed,
/// from the step it resumes from up to the step the run is at (`at`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CatchUp {
    /// The step the plant is assembling: controls of earlier steps are
    /// already applied and must not be sent again.
    pub at: u64,
    /// One entry per step, in order.
    pub steps: Vec<CatchUpStep>,
}

/// The inputs of one step for one process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CatchUpStep {
    /// The step.
    pub step: u64,
    /// The states the process takes (an agent: its own, then N_i; the leader: its agent's).
    pub states: Vec<AgentState>,
    /// The leader's broadcast of the step, when the plant has it (agents only).
    pub broadcast: Option<LeaderBroadcast>,
}

/// An agent's checkpoint file: its setup and its controller's state at the
/// start of step `step` (before that step's inputs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentCheckpoint {
    /// The setup it ran with (a resume checks it against the plant's).
    pub setup: AgentSetup,
    /// The next step to compute.
    pub step: u64,
    /// Ŵ_i and the Υ_i² window.
    pub controller: ControllerState,
}

/// The plant → a process that asked to join: its configuration, or why not.
// Built and sent once per process, at its join: the variants' sizes are
// not on any hot path, and boxing would only move the bytes.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum SetupReply {
    /// Agent i's configuration: everything it may know and nothing of the plant.
    Agent {
        /// The plant's session id: the only sender whose states the agent takes.
        plant: String,
        /// The configuration.
        setup: AgentSetup,
        /// How the run keeps time (the plant's `--clock`, its `[network]`).
        timing: Timing,
    },
    /// The leader's configuration.
    Leader {
        /// The plant's session id.
        plant: String,
        /// The configuration.
        setup: LeaderSetup,
        /// How the run keeps time.
        timing: Timing,
    },
    /// Refused, with the reason (e.g. "agent 3 is already running in this run").
    Refused(String),
}

/// What agent i is sent: the horizon and its [`AgentConfig`] as it is
/// (bincode writes a nested struct as its fields in order, so the layout of
/// docs/wire.md is the config's fields after `steps`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentSetup {
    /// Last step index K.
    pub steps: u64,
    /// Everything the agent may know.
    pub config: AgentConfig,
    /// Scenario events: from which step its neighbours change (empty
    /// without events).
    pub changes: Vec<crate::controller::NeighborChange>,
    /// Scenario events: the step the agent leaves the formation at (its last
    /// control is of the step before).
    pub removed_at: Option<u64>,
    /// Scenario events: the step the agent joins the formation at (its
    /// first control is of that step; it takes nothing before).
    pub joins_at: Option<u64>,
}

/// What the leader is sent: the target and whom it tracks through.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LeaderSetup {
    /// Last step index K.
    pub steps: u64,
    /// Space dimension d.
    pub dim: u64,
    /// The agent whose state the leader reads (the paper's agent 1).
    pub leader_agent: u32,
    /// Number of agents N (the leader joins once all are present).
    pub agents: u32,
    /// The target trajectory.
    pub target: Target,
    /// Scenario events: from step `.0` on the leader reads agent `.1`
    /// (empty without events).
    pub handovers: Vec<(u64, u32)>,
    /// The tracking agent can change during the run (handovers, or
    /// `--on-loss continue`): the leader reads its state from the plant's
    /// batch, which names every change, instead of from one agent's key.
    pub from_batch: bool,
}

impl LeaderSetup {
    /// The leader's logic it carries.
    pub fn leader(&self) -> Leader {
        Leader::new(self.target.clone(), self.dim as usize, self.leader_agent)
    }
}
