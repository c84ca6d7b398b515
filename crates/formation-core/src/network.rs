//! A network model for the in-process run: latency, jitter and loss on the
//! links between plant, leader and agents, and the asynchronous engine that
//! drives [`Plant`], [`Leader`] and every [`AgentController`] through them.
//!
//! The lockstep [`Engine`](crate::engine::Engine) waits for every message, so
//! a network can slow a run but never change it. [`AsyncEngine`] waits for
//! nothing: every process acts on the clock with the newest inputs it holds.
//!
//! # Links
//!
//! Four kinds of [`Link`], each with its own [`LinkSpec`] (latency L, jitter
//! J, loss p, seed):
//!
//! | link | carries | instances |
//! | --- | --- | --- |
//! | `plant_state` | the plant's [`AgentState`] of agent i to agent i, and of the tracking agent to the leader | N + 1 |
//! | `neighbor_state` | agent j → agent i (i ∈ N_j): j's own state *as delivered to j*, forwarded the moment it arrives | one per ordered neighbour pair |
//! | `leader_broadcast` | the leader's [`LeaderBroadcast`] to agent i | N |
//! | `agent_control` | agent i's [`AgentControl`] to the plant | N |
//!
//! Each message on a link instance draws, in this order, u_loss and u_jitter,
//! both uniform on [0, 1), from that instance's own ChaCha8 stream
//! (`ChaCha8Rng::seed_from_u64(seed)`, `set_stream(kind << 56 | instance)`).
//! It is lost when u_loss < p, else it arrives L + J·u_jitter after it was
//! sent. Both numbers are drawn for every message, so the streams do not
//! depend on p or J, and one link's traffic never moves another's draws.
//! A message that would arrive after the horizon is not delivered.
//!
//! # The asynchronous loop
//!
//! Time runs on the plant's grid t = m·h, h = Δ / `substeps`; control step k
//! is t_k = kΔ. A message is usable from the first grid instant at or after
//! its arrival (within 10⁻⁶ h, so a latency of exactly n steps is n steps).
//! At each control instant t_k, in this order:
//!
//! 1. the plant sends every agent's state of t_k (on `plant_state`);
//! 2. everything due by t_k is delivered, ordered by (due instant, sequence
//!    number of sending): each process keeps, per source, the *newest* message
//!    (largest step); an older or repeated one is counted `stale` and
//!    dropped; an agent forwards its own state to its neighbours on arrival;
//! 3. the leader, if it holds a state of its tracking agent, broadcasts
//!    e_r, ė_r, v_r computed from it (at that state's time); due messages are
//!    delivered;
//! 4. every agent that holds its own state, every neighbour's state and a
//!    broadcast runs eqs. (10)–(15_27) on them and sends u_i; an agent missing
//!    any input *never received* does not act at all (no control, no NN
//!    tuning, no Υ window sample; counted in `idle_samples`); due messages are
//!    delivered;
//! 5. the plant records step k through the [`Sink`]: the true states of t_k,
//!    the true broadcast (the leader's function of the true state of t_k),
//!    and the controls it holds; an agent whose first control has not arrived
//!    is held at u_i = 0 (recorded as zero u, s, c and ‖Ŵ‖; counted in
//!    `zero_control_steps`);
//! 6. the plant integrates to t_{k+1} one grid step at a time, each with the
//!    newest control it holds (zero-order hold); controls arriving inside
//!    the period take effect at the next grid instant.
//!
//! The controller's inputs have their own time stamps; the controller is
//! given them relabelled with the current step (its step consistency check
//! is for lockstep), and their ages are counted in [`NetworkStats::ages`].
//!
//! # Relation to lockstep
//!
//! With latency 0, jitter 0 and loss 0 on every link each message is usable at
//! the instant it is sent, and the order above is lockstep's: the run is the
//! lockstep run, byte for byte (tested). With a latency 0 < L ≤ h on every link
//! (h = Δ with one substep) every hop costs one instant: agent i acts at t_k on
//! its own state of t_{k−1}, its neighbours' of t_{k−1} (2L ≤ h) or t_{k−2},
//! the broadcast made at t_{k−1} from the state of t_{k−2}, and the plant
//! holds that control from t_{k+1}: two to three periods after the states it
//! was computed from, where lockstep holds a control over the period of the
//! states it was computed from. The tests pin these ages down.

use crate::controller::{AgentController, Neighbor};
use crate::engine::{Engine, EngineError, Sink};
use crate::leader::Leader;
use crate::messages::{AgentControl, AgentState, LeaderBroadcast, LinkSetup, NetworkSetup};
use crate::metrics::Sample;
use crate::plant::{Plant, PlantError};
use crate::scenario::Scenario;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::sync::Arc;

/// A kind of link of the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Link {
    /// Plant → agent i (its own state) and plant → leader (the tracking agent's state).
    PlantState,
    /// Agent j → neighbour i: j's own state as delivered to j.
    NeighborState,
    /// Leader → agent i: e_r, ė_r, v_r.
    LeaderBroadcast,
    /// Agent i → plant: u_i.
    AgentControl,
}

impl Link {
    /// Every link, in the order of their stream numbers.
    pub const ALL: [Link; 4] = [Link::PlantState, Link::NeighborState, Link::LeaderBroadcast, Link::AgentControl];

    /// The name in `[network.links.<name>]`.
    pub fn name(self) -> &'static str {
        match self {
            Link::PlantState => "plant_state",
            Link::NeighborState => "neighbor_state",
            Link::LeaderBroadcast => "leader_broadcast",
            Link::AgentControl => "agent_control",
        }
    }

    /// The link of a `[network.links.<name>]` table.
    pub fn from_name(name: &str) -> Option<Link> {
        Link::ALL.into_iter().find(|l| l.name() == name)
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// One value per [`Link`], serialized by link name.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct PerLink<T> {
    /// `plant_state`.
    pub plant_state: T,
    /// `neighbor_state`.
    pub neighbor_state: T,
    /// `leader_broadcast`.
    pub leader_broadcast: T,
    /// `agent_control`.
    pub agent_control: T,
}

impl<T> PerLink<T> {
    /// The same value on every link.
    pub fn splat(v: T) -> Self
    where
        T: Clone,
    {
        Self { plant_state: v.clone(), neighbor_state: v.clone(), leader_broadcast: v.clone(), agent_control: v }
    }

    /// The value of `link`.
    pub fn get(&self, link: Link) -> &T {
        match link {
            Link::PlantState => &self.plant_state,
            Link::NeighborState => &self.neighbor_state,
            Link::LeaderBroadcast => &self.leader_broadcast,
            Link::AgentControl => &self.agent_control,
        }
    }

    /// The value of `link`, mutable.
    pub fn get_mut(&mut self, link: Link) -> &mut T {
        match link {
            Link::PlantState => &mut self.plant_state,
            Link::NeighborState => &mut self.neighbor_state,
            Link::LeaderBroadcast => &mut self.leader_broadcast,
            Link::AgentControl => &mut self.agent_control,
        }
    }
}

/// Why a [`LinkSpec`] was refused; [`LinkSpecError::field`] is the scenario key.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum LinkSpecError {
    /// Latency negative or not finite.
    #[error("must be a finite, non-negative number of seconds, got {0}")]
    Latency(f64),
    /// Jitter negative or not finite.
    #[error("must be a finite, non-negative number of seconds, got {0}")]
    Jitter(f64),
    /// Loss outside [0, 1).
    #[error("must be a probability in [0, 1), got {0}")]
    Loss(f64),
}

impl LinkSpecError {
    /// The key at fault: `latency`, `jitter` or `loss`.
    pub fn field(&self) -> &'static str {
        match self {
            LinkSpecError::Latency(_) => "latency",
            LinkSpecError::Jitter(_) => "jitter",
            LinkSpecError::Loss(_) => "loss",
        }
    }
}

/// One link's parameters: each message is lost with probability `loss`, else
/// arrives `latency + jitter · U[0, 1)` seconds after it was sent.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LinkSpec {
    latency: f64,
    jitter: f64,
    loss: f64,
    seed: u64,
}

impl LinkSpec {
    /// Checks and builds: `latency` and `jitter` finite and ≥ 0 (s), `loss` in [0, 1).
    pub fn new(latency: f64, jitter: f64, loss: f64, seed: u64) -> Result<Self, LinkSpecError> {
        if !(latency.is_finite() && latency >= 0.0) {
            return Err(LinkSpecError::Latency(latency));
        }
        if !(jitter.is_finite() && jitter >= 0.0) {
            return Err(LinkSpecError::Jitter(jitter));
        }
        if !(loss.is_finite() && (0.0..1.0).contains(&loss)) {
            return Err(LinkSpecError::Loss(loss));
        }
        Ok(Self { latency, jitter, loss, seed })
    }

    /// Zero latency, no jitter, no loss: the link of lockstep.
    pub fn ideal() -> Self {
        Self { latency: 0.0, jitter: 0.0, loss: 0.0, seed: 0 }
    }

    /// Constant latency, s.
    pub fn latency(&self) -> f64 {
        self.latency
    }

    /// Jitter bound, s.
    pub fn jitter(&self) -> f64 {
        self.jitter
    }

    /// Loss probability.
    pub fn loss(&self) -> f64 {
        self.loss
    }

    /// Seed of the link's draws.
    pub fn seed(&self) -> u64 {
        self.seed
    }
}

/// Every link's [`LinkSpec`]: the resolved `[network]` section
/// ([`Scenario::network`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct NetworkSpec {
    links: PerLink<LinkSpec>,
}

impl NetworkSpec {
    /// `link` on every link.
    pub fn uniform(link: LinkSpec) -> Self {
        Self { links: PerLink::splat(link) }
    }

    /// This network with `spec` on `link`.
    pub fn with_link(mut self, link: Link, spec: LinkSpec) -> Self {
        *self.links.get_mut(link) = spec;
        self
    }

    /// The spec of `link`.
    pub fn link(&self, link: Link) -> &LinkSpec {
        self.links.get(link)
    }

    /// Every link's spec.
    pub fn links(&self) -> &PerLink<LinkSpec> {
        &self.links
    }

    /// As the plant sends it to the other processes of a real-time run.
    pub fn to_setup(&self) -> NetworkSetup {
        let l = |link: Link| {
            let s = self.link(link);
            LinkSetup { latency: s.latency(), jitter: s.jitter(), loss: s.loss(), seed: s.seed() }
        };
        NetworkSetup {
            plant_state: l(Link::PlantState),
            neighbor_state: l(Link::NeighborState),
            leader_broadcast: l(Link::LeaderBroadcast),
            agent_control: l(Link::AgentControl),
        }
    }

    /// From the wire, checked as the scenario's `[network]` is.
    pub fn from_setup(setup: &NetworkSetup) -> Result<Self, LinkSpecError> {
        let l = |s: &LinkSetup| LinkSpec::new(s.latency, s.jitter, s.loss, s.seed);
        Ok(Self {
            links: PerLink {
                plant_state: l(&setup.plant_state)?,
                neighbor_state: l(&setup.neighbor_state)?,
                leader_broadcast: l(&setup.leader_broadcast)?,
                agent_control: l(&setup.agent_control)?,
            },
        })
    }
}

/// What happened to the messages of one kind of link.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct LinkStats {
    /// Messages put on the link.
    pub sent: u64,
    /// Lost by the loss draw.
    pub lost: u64,
    /// Would have arrived after the horizon (not delivered).
    pub after_horizon: u64,
    /// Delivered within the run.
    pub delivered: u64,
    /// Delivered but not newer than the message of that source already held
    /// (overtaken by a later one under jitter, or a repeat), so dropped.
    pub stale: u64,
}

/// Ages of the inputs used: the instant of use minus the instant the
/// message's data was taken (its step). Every message leaves and is used at a
/// control instant, so ages are whole control periods, kept exactly.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct AgeStats {
    /// Inputs counted.
    pub count: u64,
    /// Sum of their ages, in control periods.
    pub sum_periods: u64,
    /// Largest age, in control periods (0 when none).
    pub max_periods: u64,
    /// The control period Δ, s.
    pub period: f64,
}

impl AgeStats {
    fn new(period: f64) -> Self {
        Self { period, ..Self::default() }
    }

    fn add(&mut self, periods: u64) {
        self.count += 1;
        self.sum_periods += periods;
        self.max_periods = self.max_periods.max(periods);
    }

    /// Mean age, s; `None` when nothing was counted.
    pub fn mean(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum_periods as f64 / self.count as f64 * self.period)
    }

    /// Largest age, s (0 when nothing was counted).
    pub fn max(&self) -> f64 {
        self.max_periods as f64 * self.period
    }
}

/// Ages of the inputs each process acted on.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct InputAges {
    /// Agent i's own state, at each control it computed.
    pub own_state: AgeStats,
    /// Each neighbour's state, at each control computed.
    pub neighbor_state: AgeStats,
    /// The broadcast (the age of the leader's input state), at each control computed.
    pub broadcast: AgeStats,
    /// The leader's input state, at each broadcast.
    pub leader_state: AgeStats,
    /// The control the plant holds at each recorded step: t_k minus the
    /// instant it was computed (agents held at u = 0 are not counted).
    pub control: AgeStats,
}

/// Counters of an asynchronous run ([`AsyncEngine::stats`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct NetworkStats {
    /// Per link kind.
    pub links: PerLink<LinkStats>,
    /// Ages of the inputs used.
    pub ages: InputAges,
    /// Per agent (index i is agent i + 1): control instants at which it did
    /// not act because an input had never arrived.
    pub idle_samples: Vec<u64>,
    /// Per agent: recorded steps at which the plant held u_i = 0 because no
    /// control of that agent had arrived yet.
    pub zero_control_steps: Vec<u64>,
}

impl NetworkStats {
    /// Messages lost over all links divided by messages sent (0 when none).
    pub fn loss_fraction(&self) -> f64 {
        let (lost, sent) = Link::ALL.iter().fold((0, 0), |(l, s), &k| {
            let x = self.links.get(k);
            (l + x.lost, s + x.sent)
        });
        if sent == 0 {
            0.0
        } else {
            lost as f64 / sent as f64
        }
    }
}

/// Grid instants are compared with this tolerance (in plant steps), so that a
/// latency of exactly n steps is n steps despite rounding.
const TICK_TOL: f64 = 1e-6;

#[derive(Debug)]
enum Payload {
    /// Plant → agent `to`: its own state.
    Own { to: usize, state: Arc<AgentState> },
    /// Plant → leader: the tracking agent's state.
    Leader { state: Arc<AgentState> },
    /// Agent → agent `to`: a neighbour's state, into neighbour slot `slot`.
    Neighbor { to: usize, slot: usize, state: Arc<AgentState> },
    /// Leader → agent `to`.
    Broadcast { to: usize, broadcast: Arc<LeaderBroadcast> },
    /// Agent `from` → plant.
    Control { from: usize, control: Arc<AgentControl> },
}

#[derive(Debug)]
struct Event {
    /// First grid instant (plant step index) at which it is usable.
    due: u64,
    /// Sending order: breaks ties of `due`.
    seq: u64,
    /// Exact arrival, in plant steps (a forward leaves from here).
    arrival: f64,
    payload: Payload,
}

impl PartialEq for Event {
    fn eq(&self, other: &Self) -> bool {
        (self.due, self.seq) == (other.due, other.seq)
    }
}
impl Eq for Event {}
impl PartialOrd for Event {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Event {
    /// Reversed, so that `BinaryHeap` pops the earliest (due, seq) first.
    fn cmp(&self, other: &Self) -> Ordering {
        (other.due, other.seq).cmp(&(self.due, self.seq))
    }
}

/// The links and the messages in flight.
#[derive(Debug)]
struct Wire {
    /// Plant step h, s.
    h: f64,
    /// Last grid instant of the run (K · substeps).
    last_tick: u64,
    /// One stream per link instance: `plant_state` 0..N (agents), N (leader);
    /// `neighbor_state` j·N + i; `leader_broadcast` and `agent_control` i.
    rngs: PerLink<Vec<LinkStream>>,
    queue: BinaryHeap<Event>,
    seq: u64,
    stats: PerLink<LinkStats>,
}

impl Wire {
    fn new(spec: NetworkSpec, h: f64, last_tick: u64, n: usize, neighbor_pairs: &[(usize, usize)]) -> Self {
        let streams = |link: Link, instances: &mut dyn Iterator<Item = u64>| -> Vec<LinkStream> {
            instances.map(|i| LinkStream::new(&spec, link, i)).collect()
        };
        let nu = n as u64;
        let rngs = PerLink {
            plant_state: streams(Link::PlantState, &mut (0..=nu)),
            neighbor_state: streams(
                Link::NeighborState,
                &mut neighbor_pairs.iter().map(|&(j, i)| j as u64 * nu + i as u64),
            ),
            leader_broadcast: streams(Link::LeaderBroadcast, &mut (0..nu)),
            agent_control: streams(Link::AgentControl, &mut (0..nu)),
        };
        Self { h, last_tick, rngs, queue: BinaryHeap::new(), seq: 0, stats: PerLink::default() }
    }

    /// Sends `payload` on instance `instance` of `link` at `at` (plant steps).
    fn send(&mut self, link: Link, instance: usize, at: f64, payload: Payload) {
        let draw = self.rngs.get_mut(link)[instance].draw();
        let stats = self.stats.get_mut(link);
        stats.sent += 1;
        let Some(latency) = draw else {
            stats.lost += 1;
            return;
        };
        let arrival = at + latency / self.h;
        let due = (arrival - TICK_TOL).ceil().max(0.0);
        if due > self.last_tick as f64 {
            stats.after_horizon += 1;
            return;
        }
        self.seq += 1;
        self.queue.push(Event { due: due as u64, seq: self.seq, arrival, payload });
    }

    /// The next event due by instant `tick`.
    fn pop_due(&mut self, tick: u64) -> Option<Event> {
        if self.queue.peek().is_some_and(|e| e.due <= tick) {
            self.queue.pop()
        } else {
            None
        }
    }
}

/// The draws of one link instance (see the module docs): the model's, and
/// the runtime's `[network]` injection on real links, which uses the same
/// streams with the same instance numbers (`plant_state`: agent i is i − 1,
/// the leader N; `leader_broadcast` and `agent_control`: i − 1).
#[derive(Debug, Clone)]
pub struct LinkStream {
    spec: LinkSpec,
    rng: ChaCha8Rng,
}

impl LinkStream {
    /// Instance `instance` of `link` in `network`.
    pub fn new(network: &NetworkSpec, link: Link, instance: u64) -> Self {
        let spec = *network.link(link);
        let mut rng = ChaCha8Rng::seed_from_u64(spec.seed());
        rng.set_stream((link.index() as u64) << 56 | instance);
        Self { spec, rng }
    }

    /// The next message on the link: `None` when it is lost, else its
    /// latency, s (L + J·u).
    pub fn draw(&mut self) -> Option<f64> {
        let (u_loss, u_jitter): (f64, f64) = (self.rng.gen(), self.rng.gen());
        (u_loss >= self.spec.loss()).then(|| self.spec.latency() + self.spec.jitter() * u_jitter)
    }
}

/// What one agent holds and computes.
#[derive(Debug)]
struct AgentNode {
    controller: AgentController,
    own: Option<Arc<AgentState>>,
    /// Per neighbour, in [`crate::controller::AgentConfig::neighbors`] order.
    neighbors: Vec<Option<Arc<AgentState>>>,
    broadcast: Option<Arc<LeaderBroadcast>>,
    /// Who takes this agent's state (agent index, slot in its neighbour list).
    forward_to: Vec<(usize, usize)>,
    /// Instance of `neighbor_state` per entry of `forward_to`.
    forward_links: Vec<usize>,
    out: AgentControl,
    /// Scratch: inputs relabelled to the current step.
    own_in: AgentState,
    neighbors_in: Vec<AgentState>,
    broadcast_in: LeaderBroadcast,
}

/// Keeps `new` in `slot` when it is newer than what the slot holds.
fn keep_newest<T>(slot: &mut Option<Arc<T>>, new: Arc<T>, step: impl Fn(&T) -> u64, stats: &mut LinkStats) -> bool {
    stats.delivered += 1;
    if slot.as_ref().is_some_and(|held| step(held) >= step(&new)) {
        stats.stale += 1;
        return false;
    }
    *slot = Some(new);
    true
}

fn copy_state(dst: &mut AgentState, src: &AgentState, step: u64) {
    dst.step = step;
    dst.t = src.t;
    dst.agent = src.agent;
    dst.p.clear();
    dst.p.extend_from_slice(&src.p);
    dst.v.clear();
    dst.v.extend_from_slice(&src.v);
}

/// Plant, leader and agents of one scenario over a modelled network: nothing
/// waits, every process acts at its instants on the newest inputs it holds
/// (the module documentation gives the loop).
#[derive(Debug)]
pub struct AsyncEngine {
    /// The plant on its own grid: control period h, one substep (the same
    /// numbers as Δ with `substeps` substeps, but a control can switch at
    /// every grid instant).
    plant: Plant,
    substeps: u64,
    control_period: f64,
    steps: u64,
    k: u64,
    finished: bool,
    wire: Wire,
    leader: Leader,
    leader_agent: usize,
    leader_input: Option<Arc<AgentState>>,
    /// The leader's function of the true state, for the recorded e_r.
    truth: Leader,
    agents: Vec<AgentNode>,
    /// The newest control the plant holds per agent.
    held: Vec<Option<Arc<AgentControl>>>,
    /// What the plant applies over the next grid step (steps relabelled).
    applied: Vec<AgentControl>,
    /// What is recorded at the current step.
    recorded: Vec<AgentControl>,
    states: Vec<AgentState>,
    ages: InputAges,
    idle: Vec<u64>,
    zero_control: Vec<u64>,
}

impl AsyncEngine {
    /// The engine of a validated scenario over `network` (usually
    /// `scenario.network`, but any spec works).
    pub fn new(scenario: &Scenario, network: &NetworkSpec) -> Result<Self, EngineError> {
        let t = &scenario.raw.time;
        let n = scenario.agent_count();
        let dim = scenario.dim();
        let h = t.control_period / f64::from(t.substeps);
        let plant = Plant::new(scenario.plant_agents(), h, 1, t.method)?;
        let configs: Vec<_> =
            (1..=n as u32).map(|id| scenario.agent_config(id).expect("ids come from the agent list")).collect();
        let slot_of =
            |i: usize, j: usize| configs[i].neighbors.iter().position(|nb: &Neighbor| nb.id as usize == j + 1);
        let mut pairs = Vec::new();
        let mut forward: Vec<Vec<(usize, usize)>> = vec![Vec::new(); n];
        for (i, c) in configs.iter().enumerate() {
            for (slot, nb) in c.neighbors.iter().enumerate() {
                forward[nb.id as usize - 1].push((i, slot));
            }
        }
        let mut forward_links = vec![Vec::new(); n];
        for (j, list) in forward.iter().enumerate() {
            for &(i, _) in list {
                debug_assert!(slot_of(i, j).is_some());
                forward_links[j].push(pairs.len());
                pairs.push((j, i));
            }
        }
        let zero = |agent: u32| AgentControl {
            step: 0,
            agent,
            u: vec![0.0; dim],
            s: vec![0.0; dim],
            c: 0.0,
            w_norm: 0.0,
            ages: None,
        };
        let agents = configs
            .into_iter()
            .zip(forward.into_iter().zip(forward_links))
            .map(|(config, (forward_to, forward_links))| {
                let degree = config.neighbors.len();
                let id = config.id;
                AgentNode {
                    controller: AgentController::new(config),
                    own: None,
                    neighbors: vec![None; degree],
                    broadcast: None,
                    forward_to,
                    forward_links,
                    out: zero(id),
                    own_in: AgentState { step: 0, t: 0.0, agent: id, p: vec![0.0; dim], v: vec![0.0; dim] },
                    neighbors_in: (0..degree)
                        .map(|_| AgentState { step: 0, t: 0.0, agent: 0, p: vec![0.0; dim], v: vec![0.0; dim] })
                        .collect(),
                    broadcast_in: LeaderBroadcast {
                        step: 0,
                        t: 0.0,
                        e_r: vec![0.0; dim],
                        e_r_dot: vec![0.0; dim],
                        v_r: vec![0.0; dim],
                    },
                }
            })
            .collect();
        let substeps = u64::from(t.substeps);
        let last_tick = scenario.steps.saturating_mul(substeps);
        Ok(Self {
            plant,
            substeps,
            control_period: t.control_period,
            steps: scenario.steps,
            k: 0,
            finished: false,
            wire: Wire::new(*network, h, last_tick, n, &pairs),
            leader: scenario.leader(),
            leader_agent: scenario.leader_agent() as usize - 1,
            leader_input: None,
            truth: scenario.leader(),
            agents,
            held: vec![None; n],
            applied: (1..=n as u32).map(zero).collect(),
            recorded: (1..=n as u32).map(zero).collect(),
            states: Vec::with_capacity(n),
            ages: {
                let a = AgeStats::new(t.control_period);
                InputAges { own_state: a, neighbor_state: a, broadcast: a, leader_state: a, control: a }
            },
            idle: vec![0; n],
            zero_control: vec![0; n],
        })
    }

    /// Last step index K.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The plant (read-only; its step counts grid steps h, not control steps).
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// The agents' controllers (read-only: their weights).
    pub fn controllers(&self) -> impl Iterator<Item = &AgentController> {
        self.agents.iter().map(|a| &a.controller)
    }

    /// What happened on the links so far, and the ages of the inputs used.
    pub fn stats(&self) -> NetworkStats {
        NetworkStats {
            links: self.wire.stats,
            ages: self.ages,
            idle_samples: self.idle.clone(),
            zero_control_steps: self.zero_control.clone(),
        }
    }

    /// Delivers everything due by grid instant `tick`.
    fn drain(&mut self, tick: u64) {
        while let Some(ev) = self.wire.pop_due(tick) {
            let Self { wire, agents, held, leader_input, .. } = self;
            match ev.payload {
                Payload::Own { to, state } => {
                    let a = &mut agents[to];
                    if keep_newest(&mut a.own, state.clone(), |s| s.step, wire.stats.get_mut(Link::PlantState)) {
                        for (&(i, slot), &link) in a.forward_to.iter().zip(&a.forward_links) {
                            let payload = Payload::Neighbor { to: i, slot, state: state.clone() };
                            wire.send(Link::NeighborState, link, ev.arrival, payload);
                        }
                    }
                }
                Payload::Leader { state } => {
                    keep_newest(leader_input, state, |s| s.step, wire.stats.get_mut(Link::PlantState));
                }
                Payload::Neighbor { to, slot, state } => {
                    keep_newest(
                        &mut agents[to].neighbors[slot],
                        state,
                        |s| s.step,
                        wire.stats.get_mut(Link::NeighborState),
                    );
                }
                Payload::Broadcast { to, broadcast } => {
                    keep_newest(
                        &mut agents[to].broadcast,
                        broadcast,
                        |b| b.step,
                        wire.stats.get_mut(Link::LeaderBroadcast),
                    );
                }
                Payload::Control { from, control } => {
                    keep_newest(&mut held[from], control, |c| c.step, wire.stats.get_mut(Link::AgentControl));
                }
            }
        }
    }

    /// One control step: states out, leader, agents, record, integrate.
    /// Returns false once step K has been recorded.
    pub fn step(&mut self, sink: &mut dyn Sink) -> Result<bool, EngineError> {
        if self.finished {
            return Ok(false);
        }
        let result = self.step_inner(sink);
        if !matches!(result, Ok(true)) {
            self.finished = true;
        }
        result
    }

    fn step_inner(&mut self, sink: &mut dyn Sink) -> Result<bool, EngineError> {
        let k = self.k;
        let tick = k * self.substeps;
        let at = tick as f64;
        let dt = self.control_period;
        let n = self.agents.len();

        // 1. The plant's states of t_k.
        self.plant.write_states(&mut self.states);
        let t = k as f64 * dt;
        for s in &mut self.states {
            s.step = k;
            s.t = t;
        }
        for j in 0..n {
            let state = Arc::new(self.states[j].clone());
            if j == self.leader_agent {
                self.wire.send(Link::PlantState, n, at, Payload::Leader { state: state.clone() });
            }
            self.wire.send(Link::PlantState, j, at, Payload::Own { to: j, state });
        }
        self.drain(tick);

        // 2. The leader, on the newest state of its tracking agent.
        if let Some(input) = &self.leader_input {
            self.ages.leader_state.add(k - input.step);
            let broadcast = Arc::new(self.leader.broadcast(input)?);
            for i in 0..n {
                self.wire.send(
                    Link::LeaderBroadcast,
                    i,
                    at,
                    Payload::Broadcast { to: i, broadcast: broadcast.clone() },
                );
            }
        }
        self.drain(tick);

        // 3. Every agent that holds all its inputs.
        for i in 0..n {
            let a = &mut self.agents[i];
            let (Some(own), Some(b)) = (&a.own, &a.broadcast) else {
                self.idle[i] += 1;
                continue;
            };
            if a.neighbors.iter().any(Option::is_none) {
                self.idle[i] += 1;
                continue;
            }
            copy_state(&mut a.own_in, own, k);
            self.ages.own_state.add(k - own.step);
            for (dst, src) in a.neighbors_in.iter_mut().zip(&a.neighbors) {
                let src = src.as_ref().expect("checked above");
                copy_state(dst, src, k);
                self.ages.neighbor_state.add(k - src.step);
            }
            let bi = &mut a.broadcast_in;
            bi.step = k;
            bi.t = b.t;
            for (dst, src) in [(&mut bi.e_r, &b.e_r), (&mut bi.e_r_dot, &b.e_r_dot), (&mut bi.v_r, &b.v_r)] {
                dst.clear();
                dst.extend_from_slice(src);
            }
            self.ages.broadcast.add(k - b.step);
            a.controller.step_into(&a.own_in, &a.neighbors_in, &a.broadcast_in, &mut a.out)?;
            let control = Arc::new(a.out.clone());
            self.wire.send(Link::AgentControl, i, at, Payload::Control { from: i, control });
        }
        self.drain(tick);

        // 4. Record step k: true states, true broadcast, the controls held.
        let truth = self.truth.broadcast(&self.states[self.leader_agent])?;
        for (i, rec) in self.recorded.iter_mut().enumerate() {
            match &self.held[i] {
                Some(c) => {
                    rec.clone_from(&**c);
                    self.ages.control.add(k - c.step);
                }
                None => self.zero_control[i] += 1,
            }
        }
        sink.record(&Sample { step: k, t, states: &self.states, broadcast: &truth, controls: &self.recorded })?;
        if k >= self.steps {
            return Ok(false);
        }

        // 5. Integrate to t_{k+1}, one grid step at a time, newest control held.
        for m in 0..self.substeps {
            if m > 0 {
                self.drain(tick + m);
            }
            let fine = self.plant.step();
            for (i, ap) in self.applied.iter_mut().enumerate() {
                ap.step = fine;
                if let Some(c) = &self.held[i] {
                    ap.u.clear();
                    ap.u.extend_from_slice(&c.u);
                }
            }
            if let Err(e) = self.plant.advance(&self.applied) {
                return Err(match e {
                    PlantError::NonFiniteState { agent, .. } => {
                        EngineError::Plant(PlantError::NonFiniteState { agent, step: k + 1, from: k })
                    }
                    e => EngineError::Plant(e),
                });
            }
        }
        self.k = k + 1;
        Ok(true)
    }

    /// Runs to the horizon, calling `progress(k, K)` after each step.
    pub fn run(&mut self, sink: &mut dyn Sink, progress: &mut dyn FnMut(u64, u64)) -> Result<(), EngineError> {
        while self.step(sink)? {
            progress(self.k, self.steps);
        }
        progress(self.steps, self.steps);
        Ok(())
    }
}

/// Runs `scenario` to its horizon into `sink`: lockstep ([`Engine`], the
/// bytes of every run without `[network]`) when `scenario.network` is `None`,
/// else the [`AsyncEngine`] over it, whose counters are returned.
/// `progress(k, K)` is called after each step.
pub fn run(
    scenario: &Scenario,
    sink: &mut dyn Sink,
    progress: &mut dyn FnMut(u64, u64),
) -> Result<Option<NetworkStats>, EngineError> {
    match &scenario.network {
        None => Engine::new(scenario)?.run(sink, progress).map(|()| None),
        Some(net) => {
            let mut engine = AsyncEngine::new(scenario, net)?;
            engine.run(sink, progress)?;
            Ok(Some(engine.stats()))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::SinkError;
    use crate::metrics::{MetricsCalculator, Summary, SummaryBuilder};

    const PAPER: &str = include_str!("../../../scenarios/paper-example2.toml");
    const HEXAGON: &str = include_str!("../../../scenarios/hexagon-double-integrator.toml");

    /// One recorded step, owned.
    type Row = (u64, f64, Vec<AgentState>, LeaderBroadcast, Vec<AgentControl>);

    #[derive(Default)]
    struct Rows(Vec<Row>);

    impl Sink for Rows {
        fn record(&mut self, s: &Sample<'_>) -> Result<(), SinkError> {
            self.0.push((s.step, s.t, s.states.to_vec(), s.broadcast.clone(), s.controls.to_vec()));
            Ok(())
        }
    }

    /// `text` with its horizon replaced and `network` appended.
    fn scenario(text: &str, horizon: f64, network: &str) -> Scenario {
        let mut s = Scenario::from_toml(&format!("{text}\n{network}"), "net.toml").unwrap();
        s.raw.time.horizon = horizon;
        Scenario::from_raw(s.raw, "net.toml").unwrap()
    }

    fn lockstep(s: &Scenario) -> Vec<Row> {
        let mut rows = Rows::default();
        Engine::new(s).unwrap().run(&mut rows, &mut |_, _| {}).unwrap();
        rows.0
    }

    fn asynchronous(s: &Scenario) -> (Vec<Row>, NetworkStats) {
        let mut rows = Rows::default();
        let stats = run(s, &mut rows, &mut |_, _| {}).unwrap().expect("the scenario has [network]");
        (rows.0, stats)
    }

    /// An asynchronous run that may stop early (a lossy run can blow up).
    fn attempt(s: &Scenario) -> (Vec<Row>, NetworkStats) {
        let mut rows = Rows::default();
        let mut engine = AsyncEngine::new(s, s.network.as_ref().unwrap()).unwrap();
        let _ = engine.run(&mut rows, &mut |_, _| {});
        (rows.0, engine.stats())
    }

    fn summary(s: &Scenario, rows: &[Row]) -> Summary {
        let mut calc = MetricsCalculator::new(s.graph.clone(), s.distances.clone(), s.dim(), true);
        let mut b = SummaryBuilder::new(s.control_period(), s.raw.output.transient, s.sigma_star);
        for (step, t, states, broadcast, controls) in rows {
            let sample = Sample { step: *step, t: *t, states, broadcast, controls };
            let m = calc.eval(&sample);
            b.add(&sample, &m);
        }
        b.finish()
    }

    /// Bit patterns, so that "same" means the same bytes (0.0 ≠ −0.0, NaN = NaN).
    fn bits(rows: &[Row]) -> Vec<u64> {
        let mut out = Vec::new();
        for (step, t, states, b, controls) in rows {
            out.push(*step);
            out.push(t.to_bits());
            for s in states {
                out.extend([s.step, s.t.to_bits(), u64::from(s.agent)]);
                out.extend(s.p.iter().chain(&s.v).map(|x| x.to_bits()));
            }
            out.extend(b.e_r.iter().chain(&b.e_r_dot).chain(&b.v_r).map(|x| x.to_bits()));
            for c in controls {
                out.extend(c.u.iter().chain(&c.s).chain([&c.c, &c.w_norm]).map(|x| x.to_bits()));
            }
        }
        out
    }

    #[test]
    fn zero_latency_and_no_loss_is_lockstep_byte_for_byte() {
        for (name, text, substeps) in [("paper", PAPER, 1), ("paper", PAPER, 3), ("hexagon", HEXAGON, 1)] {
            let mut s = scenario(text, 1.0, "[network]\nlatency = 0.0\njitter = 0.0\nloss = 0.0\nseed = 9");
            s.raw.time.substeps = substeps;
            let s = Scenario::from_raw(s.raw, "net.toml").unwrap();
            let (rows, stats) = asynchronous(&s);
            let want = lockstep(&s);
            assert_eq!(rows.len(), want.len());
            assert_eq!(bits(&rows), bits(&want), "{name}, {substeps} substeps");
            assert_eq!(stats.ages.own_state.max(), 0.0);
            assert_eq!(stats.ages.broadcast.max(), 0.0);
            assert_eq!(stats.ages.control.max(), 0.0);
            assert!(stats.idle_samples.iter().chain(&stats.zero_control_steps).all(|&x| x == 0));
            assert_eq!(stats.loss_fraction(), 0.0);
        }
    }

    #[test]
    fn without_network_run_is_the_lockstep_engine() {
        let s = scenario(PAPER, 0.5, "");
        assert!(s.network.is_none());
        let mut rows = Rows::default();
        assert_eq!(run(&s, &mut rows, &mut |_, _| {}).unwrap(), None);
        assert_eq!(bits(&rows.0), bits(&lockstep(&s)));
    }

    #[test]
    fn a_latency_below_one_period_costs_one_period_per_hop() {
        let dt = 0.001;
        for (latency, neighbor_age) in [(0.4 * dt, dt), (0.6 * dt, 2.0 * dt)] {
            let s = scenario(PAPER, 0.5, &format!("[network]\nlatency = {latency}"));
            let (rows, stats) = asynchronous(&s);
            let a = &stats.ages;
            // Own state: one period old; neighbours: one hop more, within the period when 2L ≤ Δ;
            // broadcast: made one instant after the state, used one instant later.
            assert!((a.own_state.max() - dt).abs() < 1e-15 && (a.own_state.mean().unwrap() - dt).abs() < 1e-12);
            assert!((a.neighbor_state.max() - neighbor_age).abs() < 1e-15, "{latency}: {:?}", a.neighbor_state);
            assert!(
                (a.broadcast.max() - 2.0 * dt).abs() < 1e-15 && (a.broadcast.mean().unwrap() - 2.0 * dt).abs() < 1e-12
            );
            assert!((a.control.max() - dt).abs() < 1e-15);
            // First action at t_2 (the broadcast is two instants late), first control held from t_3.
            assert_eq!(stats.idle_samples, vec![2; 4]);
            assert_eq!(stats.zero_control_steps, vec![3; 4]);
            for (step, _, _, _, controls) in &rows {
                for c in controls {
                    if *step < 3 {
                        assert!(c.u.iter().all(|&x| x == 0.0) && c.c == 0.0);
                    } else {
                        assert_eq!(c.step, step - 1, "the control held at t_k was computed at t_(k-1)");
                    }
                }
            }
        }
    }

    #[test]
    fn a_control_latency_of_one_period_delays_lockstep_controls_by_one_period() {
        // Only the control link is slow: the agents compute on fresh inputs, the
        // plant applies each control one period late.
        let s = scenario(PAPER, 0.3, "[network]\n[network.links.agent_control]\nlatency = 0.001");
        let (rows, stats) = asynchronous(&s);
        assert_eq!(stats.idle_samples, vec![0; 4]);
        assert_eq!(stats.zero_control_steps, vec![1; 4]);
        let want = lockstep(&s);
        // Step 0 computes lockstep's control of step 0 (same states, no history
        // yet), and the plant holds it over [t_1, t_2) instead of [t_0, t_1).
        assert!(rows[0].4.iter().all(|c| c.u.iter().all(|&x| x == 0.0)));
        assert_eq!(rows[1].4, want[0].4, "the controls of t_0, held from t_1");
        assert_ne!(rows[1].2, want[1].2, "the plant ran [t_0, t_1) with u = 0");
        for (step, _, _, _, controls) in &rows[1..] {
            assert!(controls.iter().all(|c| c.step == step - 1));
        }
    }

    #[test]
    fn same_seed_same_rows_and_seeds_matter_only_with_jitter_or_loss() {
        let with = |net: &str| attempt(&scenario(PAPER, 0.5, &format!("[network]\n{net}"))).0;
        for net in ["latency = 0.002\njitter = 0.003", "latency = 0.001\nloss = 0.2", "jitter = 0.002\nloss = 0.05"] {
            let a = with(&format!("{net}\nseed = 1"));
            assert_eq!(bits(&a), bits(&with(&format!("{net}\nseed = 1"))), "{net}: same seed, same bytes");
            assert_ne!(bits(&a), bits(&with(&format!("{net}\nseed = 2"))), "{net}: another seed, another run");
        }
        let fixed = "latency = 0.002";
        assert_eq!(bits(&with(&format!("{fixed}\nseed = 1"))), bits(&with(&format!("{fixed}\nseed = 2"))));
        // Without `seed` the scenario's seed is used.
        assert_eq!(
            bits(&with("loss = 0.2")),
            bits(&with(&format!("loss = 0.2\nseed = {}", Scenario::from_toml(PAPER, "p").unwrap().raw.seed)))
        );
        // A per-link seed changes that link's draws only.
        let base = with("loss = 0.2\nseed = 1");
        assert_ne!(bits(&base), bits(&with("loss = 0.2\nseed = 1\n[network.links.agent_control]\nseed = 5")));
    }

    #[test]
    fn loss_jitter_and_the_horizon_are_counted() {
        let (rows, st) = attempt(&scenario(PAPER, 0.5, "[network]\nloss = 0.2\nseed = 3"));
        for link in Link::ALL {
            let l = st.links.get(link);
            let (sent, lost) = (l.sent as f64, l.lost as f64);
            let sd = (sent * 0.2 * 0.8).sqrt();
            assert!((lost - 0.2 * sent).abs() < 5.0 * sd, "{}: {lost} of {sent} lost", link.name());
            assert_eq!(l.sent, l.lost + l.delivered + l.after_horizon, "{}", link.name());
        }
        // Each instant sends N states and one to the leader.
        assert_eq!(st.links.plant_state.sent, rows.len() as u64 * 5);
        assert!(st.loss_fraction() > 0.15 && st.loss_fraction() < 0.25);
        // Jitter of several periods reorders messages: older ones arriving late are stale.
        let (_, st) = attempt(&scenario(PAPER, 0.5, "[network]\njitter = 0.005\nseed = 3"));
        assert!(st.links.plant_state.stale > 0 && st.links.agent_control.stale > 0, "{:?}", st.links);
        assert!(st.ages.own_state.max() <= 0.005 + 1e-12 && st.ages.own_state.mean().unwrap() > 0.001);
        // A latency beyond the horizon: nothing arrives, nobody acts, u = 0 throughout.
        let (rows, st) = asynchronous(&scenario(PAPER, 0.1, "[network]\nlatency = 1.0"));
        assert_eq!(st.links.plant_state.delivered, 0);
        assert_eq!(st.links.plant_state.after_horizon, st.links.plant_state.sent);
        assert_eq!(st.idle_samples, vec![101; 4]);
        assert_eq!(st.zero_control_steps, vec![101; 4]);
        assert!(rows.iter().all(|r| r.4.iter().all(|c| c.u == [0.0, 0.0])));
    }

    #[test]
    fn a_large_latency_degrades_the_formation_measurably() {
        let ade = |latency: f64| {
            let s = scenario(PAPER, 4.0, &format!("[network]\nlatency = {latency}"));
            let mut rows = Rows::default();
            let result = run(&s, &mut rows, &mut |_, _| {});
            (result.is_ok(), summary(&s, &rows.0))
        };
        let (ok_small, small) = ade(0.001);
        let (ok_large, large) = ade(0.002);
        assert!(ok_small && ok_large);
        let (small, large) =
            (small.mean_ade_after_transient.get().unwrap(), large.mean_ade_after_transient.get().unwrap());
        assert!(large > 10.0 * small, "mean ADE after the transient: {small} at 1 ms, {large} at 2 ms");
        // At 10 ms per link the loop is unstable: the plant's state leaves the finite numbers.
        let s = scenario(PAPER, 4.0, "[network]\nlatency = 0.01");
        let err = run(&s, &mut Rows::default(), &mut |_, _| {}).unwrap_err();
        assert!(matches!(err, EngineError::Plant(PlantError::NonFiniteState { .. })), "{err}");
    }

    /// The paper scenario with `network` appended is refused naming `field`, saying `words`.
    fn refused(network: &str, field: &str, words: &str) {
        let e = Scenario::from_toml(&format!("{PAPER}\n{network}"), "bad.toml").unwrap_err();
        assert_eq!(e.field, field, "{network}: {e}");
        assert!(e.message.contains(words), "{network}: {e}");
    }

    #[test]
    fn bad_network_sections_are_refused_naming_the_field() {
        refused("[network]\nlatency = -0.001", "network.latency", "non-negative");
        refused("[network]\nlatency = inf", "network.latency", "finite");
        refused("[network]\njitter = nan", "network.jitter", "finite");
        refused("[network]\njitter = -1.0", "network.jitter", "non-negative");
        refused("[network]\nloss = 1.0", "network.loss", "[0, 1)");
        refused("[network]\nloss = -0.1", "network.loss", "[0, 1)");
        refused("[network]\nloss = nan", "network.loss", "[0, 1)");
        refused(
            "[network]\n[network.links.agent_control]\nlatency = -0.5",
            "network.links.agent_control.latency",
            "non-negative",
        );
        refused("[network]\n[network.links.plant_state]\nloss = 1.5", "network.links.plant_state.loss", "[0, 1)");
        refused(
            "[network]\n[network.links.leader_broadcast]\njitter = inf",
            "network.links.leader_broadcast.jitter",
            "finite",
        );
        refused(
            "[network]\n[network.links.agent_controls]\nlatency = 0.001",
            "network.links.agent_controls",
            "no such link; the links are plant_state, neighbor_state, leader_broadcast, agent_control",
        );
        refused("[network]\nlatncy = 0.001", "network.latncy", "unknown field `latncy`");
        refused(
            "[network]\n[network.links.neighbor_state]\nloss_ = 0.1",
            "network.links.neighbor_state.loss_",
            "unknown field `loss_`",
        );
        refused("[network]\nseed = -1", "network.seed", "");
        // Valid: an empty section (ideal links), every key, overrides resolved over the base.
        let s = Scenario::from_toml(&format!("{PAPER}\n[network]"), "ok.toml").unwrap();
        assert_eq!(s.network, Some(NetworkSpec::uniform(LinkSpec::new(0.0, 0.0, 0.0, s.raw.seed).unwrap())));
        let text = format!(
            "{PAPER}\n[network]\nlatency = 0.002\njitter = 0.001\nloss = 0.05\nseed = 7\n\
             [network.links.agent_control]\nlatency = 0.004\nseed = 8"
        );
        let net = Scenario::from_toml(&text, "ok.toml").unwrap().network.unwrap();
        assert_eq!(*net.link(Link::PlantState), LinkSpec::new(0.002, 0.001, 0.05, 7).unwrap());
        assert_eq!(*net.link(Link::AgentControl), LinkSpec::new(0.004, 0.001, 0.05, 8).unwrap());
    }
}
