//! The network model's driver: the protocol machines ([`crate::protocol`])
//! over the modelled links of [`crate::network`], on a simulated clock.
//!
//! The plant machine ticks on the plant's grid ([`PlantMachine::on_grid`]:
//! a newer control switches in at any grid instant, a step is recorded at
//! every control instant); the leader's and the agents' machines run their
//! sampled schedule (at every control instant, from the newest inputs they
//! hold). When a tick is due is the plant machine's ([`PlantMachine::tick_due`]);
//! what is newest, stale, idle or held at zero is the machines'. This
//! driver only moves messages: it puts what a machine sends on its link,
//! delivers what is due to the machine it is for, forwards an agent's own
//! state to its neighbours when the agent takes it (the model's neighbour
//! hop, which the Zenoh runtime does not have), and measures the ages of
//! the inputs used. Within one control instant the processes act in the
//! loop's order (the module docs of [`crate::network`]), with what is due
//! delivered between them: no process takes any time.

use crate::controller::Neighbor;
use crate::engine::{EngineError, Sink};
use crate::messages::{AgentControl, AgentState, LeaderBroadcast};
use crate::network::{AgeStats, InputAges, Link, NetworkSpec, NetworkStats, Wire};
use crate::plant::{Plant, PlantError};
use crate::protocol::{
    peers_of_plant, AgentMachine, AgentOutput, LeaderMachine, LeaderOutput, PlantMachine, PlantOutput, Process,
    StepError, Verdict,
};
use crate::scenario::Scenario;
use std::sync::Arc;
use std::time::Duration;

/// What the driver delivers, and to whom (agents by index i = id − 1).
#[derive(Debug)]
enum Payload {
    /// Plant → agent `to`: its own state.
    Own { to: usize, state: Arc<AgentState> },
    /// Plant → leader: the tracking agent's state.
    Leader { state: Arc<AgentState> },
    /// Agent → agent `to`: a neighbour's state.
    Neighbor { to: usize, state: Arc<AgentState> },
    /// Leader → agent `to`.
    Broadcast { to: usize, broadcast: Arc<LeaderBroadcast> },
    /// Agent `from` → plant.
    Control { from: usize, control: Arc<AgentControl> },
}

/// The leader's and the agents' machines have no deadlines here.
const NOW: Duration = Duration::ZERO;

/// Plant, leader and agents of one scenario over a modelled network: nothing
/// waits, every process acts at its instants on the newest inputs it holds
/// (the loop is in the module docs of [`crate::network`]).
#[derive(Debug)]
pub struct AsyncEngine {
    plant: PlantMachine,
    leader: LeaderMachine,
    agents: Vec<AgentMachine>,
    /// Per agent: who takes its state (agent index, `neighbor_state` instance).
    forward: Vec<Vec<(usize, usize)>>,
    /// The `neighbor_state` instance of each (sender, receiver) pair any
    /// step of the run has.
    pair_index: std::collections::BTreeMap<(usize, usize), usize>,
    /// The steps the scenario's events change the formation at, to come.
    event_steps: std::collections::VecDeque<u64>,
    /// From step `.0` on, the leader tracks agent index `.1`.
    handovers: std::collections::VecDeque<(u64, usize)>,
    leader_agent: usize,
    substeps: u64,
    steps: u64,
    k: u64,
    finished: bool,
    wire: Wire<Payload>,
    ages: InputAges,
}

impl AsyncEngine {
    /// The engine of a validated scenario over `network` (usually
    /// `scenario.network`, but any spec works).
    pub fn new(scenario: &Scenario, network: &NetworkSpec) -> Result<Self, EngineError> {
        let n = scenario.agent_count();
        let period = scenario.control_period();
        let h = period / f64::from(scenario.substeps());
        let substeps = u64::from(scenario.substeps());
        let mut plant = PlantMachine::new(scenario.grid_plant()?, scenario.steps, None)
            .realtime(scenario.leader())
            .on_grid(substeps, period)
            .with_events(scenario);
        let configs = scenario.agent_configs();
        // Who takes whose state: the `neighbor_state` instances, sender by
        // sender, receivers in id order; then the pairs later epochs add.
        let mut takers: Vec<Vec<usize>> = vec![Vec::new(); n];
        for (i, c) in configs.iter().enumerate() {
            for nb in &c.neighbors {
                takers[nb.id as usize - 1].push(i);
            }
        }
        let mut pairs = Vec::new();
        let mut forward = vec![Vec::new(); n];
        for (j, list) in takers.iter().enumerate() {
            for &i in list {
                debug_assert!(configs[i].neighbors.iter().any(|nb: &Neighbor| nb.id as usize == j + 1));
                forward[j].push((i, pairs.len()));
                pairs.push((j, i));
            }
        }
        let mut pair_index: std::collections::BTreeMap<_, _> =
            pairs.iter().enumerate().map(|(index, &pair)| (pair, index)).collect();
        let schedules: Vec<_> = (1..=n as u32).map(|id| scenario.agent_schedule(id)).collect();
        for (i, (changes, _)) in schedules.iter().enumerate() {
            for nb in changes.iter().flat_map(|c| &c.neighbors) {
                let pair = (nb.id as usize - 1, i);
                if let std::collections::btree_map::Entry::Vacant(e) = pair_index.entry(pair) {
                    e.insert(pairs.len());
                    pairs.push(pair);
                }
            }
        }
        let event_steps = scenario
            .timeline
            .as_ref()
            .map(|t| t.epochs.iter().skip(1).map(|e| e.from_step).collect())
            .unwrap_or_default();
        let handovers = scenario.leader_handovers().into_iter().map(|(k, a)| (k, a as usize - 1)).collect();
        let steps = scenario.steps;
        let mut leader =
            LeaderMachine::new(scenario.leader(), scenario.leader_agent(), n as u32, scenario.dim(), steps, None)
                .with_handovers(scenario.leader_handovers())
                .sampled();
        let mut agents: Vec<AgentMachine> = configs
            .into_iter()
            .zip(schedules)
            .map(|(config, (changes, removed_at))| {
                let joins_at = scenario.joins_at(config.id);
                AgentMachine::new(config, steps, None).sampled().with_changes(changes, removed_at).joining_at(joins_at)
            })
            .collect();
        // Everyone is present from the start.
        for p in peers_of_plant(n as u32) {
            leader.handle_presence(p, true, NOW).map_err(EngineError::Protocol)?;
            plant.handle_presence(p, true, NOW).map_err(EngineError::Protocol)?;
        }
        leader.handle_presence(Process::Plant, true, NOW).map_err(EngineError::Protocol)?;
        for agent in &mut agents {
            agent.handle_presence(Process::Plant, true, NOW).map_err(EngineError::Protocol)?;
        }
        if !matches!(leader.poll(NOW)?, Some(LeaderOutput::Join)) {
            return Err(EngineError::Stalled { step: 0, waiting: "the leader's join".into() });
        }
        let last_tick = steps.saturating_mul(substeps);
        Ok(Self {
            plant,
            leader,
            agents,
            forward,
            pair_index,
            event_steps,
            handovers,
            leader_agent: scenario.leader_agent() as usize - 1,
            substeps,
            steps,
            k: 0,
            finished: false,
            wire: Wire::new(*network, h, last_tick, n, &pairs),
            ages: {
                let a = AgeStats::new(period);
                InputAges { own_state: a, neighbor_state: a, broadcast: a, leader_state: a, control: a }
            },
        })
    }

    /// Last step index K.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The plant (read-only; its step counts grid steps h, not control steps).
    pub fn plant(&self) -> &Plant {
        self.plant.plant()
    }

    /// The agents' controllers (read-only: their weights).
    pub fn controllers(&self) -> impl Iterator<Item = &crate::controller::AgentController> {
        self.agents.iter().map(AgentMachine::controller)
    }

    /// What happened on the links so far, and the ages of the inputs used.
    pub fn stats(&self) -> NetworkStats {
        NetworkStats {
            links: self.wire.stats,
            ages: self.ages,
            idle_samples: self.agents.iter().map(AgentMachine::idle).collect(),
            zero_control_steps: self.plant.realtime_counts().map(|c| c.zero_control.clone()).unwrap_or_default(),
        }
    }

    /// Delivers everything due by grid instant `tick` to the machines.
    fn drain(&mut self, tick: u64) -> Result<(), EngineError> {
        while let Some(ev) = self.wire.pop_due(tick) {
            let Self { wire, agents, plant, leader, forward, .. } = self;
            match ev.payload {
                Payload::Own { to, state } => {
                    let v = agents[to].handle_state(to as u32 + 1, None, &state);
                    if delivered(wire, Link::PlantState, v, "state", state.agent)? {
                        // The model's neighbour hop: forwarded on arrival.
                        for &(i, link) in &forward[to] {
                            let payload = Payload::Neighbor { to: i, state: state.clone() };
                            wire.send(Link::NeighborState, link, ev.arrival, payload);
                        }
                    }
                }
                Payload::Leader { state } => {
                    // On its agent's key: sent before a handover, it is still the old agent's.
                    let v = leader.handle_state(state.agent, None, &state);
                    delivered(wire, Link::PlantState, v, "state", state.agent)?;
                }
                Payload::Neighbor { to, state } => {
                    if !agents[to].state_sources().contains(&state.agent) {
                        // Sent before an event took that neighbour away: outdated.
                        delivered(wire, Link::NeighborState, Verdict::Stale, "state", state.agent)?;
                        continue;
                    }
                    let v = agents[to].handle_state(state.agent, None, &state);
                    delivered(wire, Link::NeighborState, v, "state", state.agent)?;
                }
                Payload::Broadcast { to, broadcast } => {
                    let v = agents[to].handle_broadcast(None, &broadcast);
                    delivered(wire, Link::LeaderBroadcast, v, "broadcast", 0)?;
                }
                Payload::Control { from, control } => {
                    let v = plant.handle_control(from as u32 + 1, None, &control);
                    delivered(wire, Link::AgentControl, v, "control", control.agent)?;
                }
            }
        }
        Ok(())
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
        let n = self.agents.len();
        let stalled = |what: &str| EngineError::Stalled { step: k, waiting: what.into() };
        let now = self.plant.tick_due().ok_or_else(|| stalled("the plant's tick"))?;

        // 0. Instant k on every clock: the events due apply.
        for agent in &mut self.agents {
            agent.handle_sample(k);
        }
        self.apply_events(k);

        // 1. The plant's states of t_k, to the agents present.
        match self.plant.poll(now)? {
            Some(PlantOutput::States { states, .. }) => {
                for (j, st) in states.iter().enumerate() {
                    let state = Arc::new(st.clone());
                    if j == self.leader_agent {
                        self.wire.send(Link::PlantState, n, at, Payload::Leader { state: state.clone() });
                    }
                    if present(&self.agents[j], k) {
                        self.wire.send(Link::PlantState, j, at, Payload::Own { to: j, state });
                    }
                }
            }
            _ => return Err(stalled("the states of the step")),
        }
        self.drain(tick)?;

        // 2. The leader, on the newest state of its tracking agent.
        self.leader.handle_sample();
        if let Some(LeaderOutput::Broadcast(b)) = self.leader.poll(NOW)? {
            self.ages.leader_state.add(k - b.step);
            let broadcast = Arc::new(b.clone());
            for i in (0..n).filter(|&i| present(&self.agents[i], k)) {
                let payload = Payload::Broadcast { to: i, broadcast: broadcast.clone() };
                self.wire.send(Link::LeaderBroadcast, i, at, payload);
            }
        }
        self.drain(tick)?;

        // 3. Every agent that holds all its inputs.
        for i in 0..n {
            let agent = &mut self.agents[i];
            let Some(AgentOutput::Control(c)) = agent.poll(NOW)? else { continue };
            let control = Arc::new(c.clone());
            if let Some((&own, rest)) = agent.used_steps().split_first() {
                self.ages.own_state.add(k - own);
                if let Some((&broadcast, neighbors)) = rest.split_last() {
                    for &nb in neighbors {
                        self.ages.neighbor_state.add(k - nb);
                    }
                    self.ages.broadcast.add(k - broadcast);
                }
            }
            self.wire.send(Link::AgentControl, i, at, Payload::Control { from: i, control });
        }
        self.drain(tick)?;

        // 4. Record step k: true states, true broadcast, the controls held.
        match self.plant.poll(now)? {
            Some(PlantOutput::Record(sample)) => sink.record(&sample)?,
            _ => return Err(stalled("the record of the step")),
        }
        // The ages of the controls the plant held for that record.
        for step in self.plant.held_control_steps().flatten() {
            self.ages.control.add(k - step);
        }
        if self.plant.finished() {
            return Ok(false);
        }

        // 5. Integrate to t_{k+1}, one grid step at a time, newest control held.
        let integrated = |e: StepError| match e {
            StepError::Plant(PlantError::NonFiniteState { agent, .. }) => {
                EngineError::Plant(PlantError::NonFiniteState { agent, step: k + 1, from: k })
            }
            e => e.into(),
        };
        self.plant.poll(now).map_err(integrated)?;
        for m in 1..self.substeps {
            self.drain(tick + m)?;
            let now = self.plant.tick_due().ok_or_else(|| stalled("the plant's grid tick"))?;
            self.plant.poll(now).map_err(integrated)?;
        }
        self.k = k + 1;
        Ok(true)
    }

    /// The scenario's events at step `k` (the machines apply their own):
    /// the leader's agent, and who takes whose state from now on.
    fn apply_events(&mut self, k: u64) {
        while let Some(&(_, agent)) = self.handovers.front().filter(|h| h.0 <= k) {
            self.handovers.pop_front();
            self.leader_agent = agent;
        }
        if self.event_steps.front().is_none_or(|&s| s > k) {
            return;
        }
        while self.event_steps.front().is_some_and(|&s| s <= k) {
            self.event_steps.pop_front();
        }
        // As at the start: sender by sender, receivers in id order.
        for list in &mut self.forward {
            list.clear();
        }
        for (i, agent) in self.agents.iter().enumerate().filter(|(_, a)| present(a, k)) {
            for &id in &agent.state_sources()[1..] {
                let j = id as usize - 1;
                self.forward[j].push((i, self.pair_index[&(j, i)]));
            }
        }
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

/// Agent `agent` is in the formation at step `k` (not removed by an event,
/// not joining later): its process is there to be sent to.
fn present(agent: &AgentMachine, k: u64) -> bool {
    !(agent.removed() || agent.waiting_to_join(k))
}

/// A delivery on `link` and its verdict: counted, and whether it was taken.
/// Newest wins, so an older or repeated message is stale; anything else a
/// machine refuses here is a bug of the protocol, reported.
fn delivered(
    wire: &mut Wire<Payload>,
    link: Link,
    verdict: Verdict,
    what: &'static str,
    agent: u32,
) -> Result<bool, EngineError> {
    let stats = wire.stats.get_mut(link);
    stats.delivered += 1;
    match verdict {
        Verdict::Accepted => Ok(true),
        Verdict::Stale | Verdict::Duplicate => {
            stats.stale += 1;
            Ok(false)
        }
        verdict => Err(EngineError::Rejected { what, agent, verdict }),
    }
}

/// Runs `scenario` to its horizon into `sink`: lockstep ([`crate::engine::Engine`],
/// the bytes of every run without `[network]`) when `scenario.network` is
/// `None`, else the [`AsyncEngine`] over it, whose counters are returned.
/// `progress(k, K)` is called after each step.
pub fn run(
    scenario: &Scenario,
    sink: &mut dyn Sink,
    progress: &mut dyn FnMut(u64, u64),
) -> Result<Option<NetworkStats>, EngineError> {
    match &scenario.network {
        None => crate::engine::Engine::new(scenario)?.run(sink, progress).map(|()| None),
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
    use crate::engine::{Engine, SinkError};
    use crate::metrics::Sample;
    use crate::metrics::{MetricsCalculator, Summary, SummaryBuilder};
    use crate::network::LinkSpec;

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

    /// The largest ADE after `after` seconds of `rows`, `None` when a value
    /// is not finite.
    fn max_ade_after(s: &Scenario, rows: &[Row], after: f64) -> Option<f64> {
        let mut calc = MetricsCalculator::new(s.graph.clone(), s.distances.clone(), s.dim(), false);
        let mut worst: f64 = 0.0;
        for (step, t, states, broadcast, controls) in rows {
            let m = calc.eval(&Sample { step: *step, t: *t, states, broadcast, controls });
            if !m.ade.is_finite() || states.iter().any(|st| st.p.iter().chain(&st.v).any(|x| !x.is_finite())) {
                return None;
            }
            if *t >= after {
                worst = worst.max(m.ade);
            }
        }
        Some(worst)
    }

    #[test]
    fn the_delay_robust_variant_holds_where_the_papers_law_diverges() {
        // 10 ms on every link: four times the paper law's margin (about
        // 2.25 ms), half of the variant's design point.
        let network = "[network]\nlatency = 0.01\nseed = 7";
        let paper = scenario(PAPER, 3.0, network);
        let (rows, _) = attempt(&paper);
        let steps = paper.steps as usize + 1;
        assert!(
            rows.len() < steps || max_ade_after(&paper, &rows, 2.0).is_none_or(|m| m > 0.1),
            "the paper's law was expected to lose the formation at 10 ms"
        );
        let robust = scenario(&PAPER.replacen("[nn]", "[controller.robust]\nenabled = true\n\n[nn]", 1), 3.0, network);
        let (rows, _) = asynchronous(&robust);
        assert_eq!(rows.len(), steps);
        let worst = max_ade_after(&robust, &rows, 2.0).expect("every value finite");
        assert!(worst < 0.02, "max ADE after 2 s {worst} m (measured about 2e-3)");
    }

    #[test]
    fn a_robust_table_switched_off_is_the_papers_law_byte_for_byte() {
        let network = "[network]\nlatency = 0.0005\njitter = 0.0005\nloss = 0.05\nseed = 3";
        let paper = scenario(PAPER, 0.3, network);
        let off = scenario(&PAPER.replacen("[nn]", "[controller.robust]\nenabled = false\n\n[nn]", 1), 0.3, network);
        assert_eq!(bits(&asynchronous(&paper).0), bits(&asynchronous(&off).0));
        assert_eq!(bits(&lockstep(&paper)), bits(&lockstep(&off)));
    }
}
