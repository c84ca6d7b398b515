//! A network model for the in-process run: latency, jitter and loss on the
//! links between plant, leader and agents, and the messages in flight on
//! them. Its driver, [`AsyncEngine`] ([`crate::network_engine`]), runs the
//! protocol machines ([`crate::protocol`]) over these links on a simulated
//! clock; this module holds no protocol rule.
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
//! (Driven by [`AsyncEngine`]: the plant machine on a grid
//! ([`crate::protocol::PlantMachine::on_grid`]), the leader's and the
//! agents' machines on their sampled schedule.) Time runs on the plant's grid t = m·h, h = Δ / `substeps`; control step k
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

pub use crate::network_engine::{run, AsyncEngine};

use crate::messages::{LinkSetup, NetworkSetup};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::cmp::Ordering;
use std::collections::BinaryHeap;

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
    pub(crate) fn new(period: f64) -> Self {
        Self { period, ..Self::default() }
    }

    pub(crate) fn add(&mut self, periods: u64) {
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

/// A message in flight.
#[derive(Debug)]
pub(crate) struct Event<P> {
    /// First grid instant (plant step index) at which it is usable.
    pub(crate) due: u64,
    /// Sending order: breaks ties of `due`.
    seq: u64,
    /// Exact arrival, in plant steps (a forward leaves from here).
    pub(crate) arrival: f64,
    pub(crate) payload: P,
}

impl<P> PartialEq for Event<P> {
    fn eq(&self, other: &Self) -> bool {
        (self.due, self.seq) == (other.due, other.seq)
    }
}
impl<P> Eq for Event<P> {}
impl<P> PartialOrd for Event<P> {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl<P> Ord for Event<P> {
    /// Reversed, so that `BinaryHeap` pops the earliest (due, seq) first.
    fn cmp(&self, other: &Self) -> Ordering {
        (other.due, other.seq).cmp(&(self.due, self.seq))
    }
}

/// The links and the messages in flight (`P`: what the driver delivers).
#[derive(Debug)]
pub(crate) struct Wire<P> {
    /// Plant step h, s.
    h: f64,
    /// Last grid instant of the run (K · substeps).
    last_tick: u64,
    /// One stream per link instance: `plant_state` 0..N (agents), N (leader);
    /// `neighbor_state` j·N + i; `leader_broadcast` and `agent_control` i.
    rngs: PerLink<Vec<LinkStream>>,
    queue: BinaryHeap<Event<P>>,
    seq: u64,
    pub(crate) stats: PerLink<LinkStats>,
}

impl<P> Wire<P> {
    /// The links of `n` agents with the neighbour links of `neighbor_pairs`
    /// (sender j, receiver i; instance j·N + i), on a grid of step `h`.
    pub(crate) fn new(spec: NetworkSpec, h: f64, last_tick: u64, n: usize, neighbor_pairs: &[(usize, usize)]) -> Self {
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
    pub(crate) fn send(&mut self, link: Link, instance: usize, at: f64, payload: P) {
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
    pub(crate) fn pop_due(&mut self, tick: u64) -> Option<Event<P>> {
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
