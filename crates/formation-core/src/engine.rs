//! The in-process engine: the plant's, the leader's and every agent's protocol
//! machine ([`crate::protocol`]) driven in one loop with zero latency,
//! exchanging the plain messages of [`crate::messages`].
//!
//! The machines are separate values that share no mutable state; the loop only
//! delivers messages between them, as the Zenoh runtime delivers them between
//! processes, so the two give the same bytes.

use crate::controller::ControllerError;
use crate::leader::LeaderError;
use crate::messages::{AgentControl, AgentState, LeaderBroadcast};
use crate::metrics::Sample;
use crate::plant::{Plant, PlantError};
use crate::protocol::{
    AgentMachine, AgentOutput, Failure, LeaderMachine, LeaderOutput, PlantMachine, PlantOutput, Process, StepError,
    Verdict,
};
use crate::scenario::Scenario;
use std::sync::Arc;
use std::time::Duration;

/// Receives every step of a run (ripgrep's `Sink` is the model).
pub trait Sink {
    /// Called once per control step k = 0..=K, in order.
    fn record(&mut self, sample: &Sample<'_>) -> Result<(), SinkError>;
}

/// A sink failed (e.g. a full disk); the run stops.
#[derive(Debug, thiserror::Error)]
#[error("output: {0}")]
pub struct SinkError(pub String);

/// Why a run stopped early.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// Plant error.
    #[error(transparent)]
    Plant(#[from] PlantError),
    /// Leader error.
    #[error(transparent)]
    Leader(#[from] LeaderError),
    /// Controller error.
    #[error(transparent)]
    Controller(#[from] ControllerError),
    /// Sink error.
    #[error(transparent)]
    Sink(#[from] SinkError),
    /// A protocol machine stopped the run (a process left, a deadline passed).
    #[error(transparent)]
    Protocol(Failure),
    /// A machine refused a message the engine delivered (a protocol bug).
    #[error("engine: the {what} of agent {agent} was refused: {verdict}")]
    Rejected {
        /// Which message.
        what: &'static str,
        /// Its agent (0 for the broadcast).
        agent: u32,
        /// The verdict.
        verdict: Verdict,
    },
    /// The step could not complete (a protocol bug).
    #[error("engine: step {step} cannot complete, waiting for {waiting}")]
    Stalled {
        /// The step.
        step: u64,
        /// What the plant waits for.
        waiting: String,
    },
    /// `threads` is 0, or the thread pool could not be started.
    #[error("engine: cannot run on {threads} threads: {reason}")]
    Threads {
        /// The number asked for.
        threads: usize,
        /// Why not.
        reason: String,
    },
}

impl From<StepError> for EngineError {
    fn from(e: StepError) -> Self {
        match e {
            StepError::Plant(e) => EngineError::Plant(e),
            StepError::Leader(e) => EngineError::Leader(e),
        }
    }
}

/// A sink that drops everything (benchmarks).
#[derive(Debug, Default)]
pub struct NullSink;

impl Sink for NullSink {
    fn record(&mut self, _sample: &Sample<'_>) -> Result<(), SinkError> {
        Ok(())
    }
}

/// Plant, leader and agents of one scenario, stepped in lockstep: the
/// zero-latency driver of the [`crate::protocol`] machines. Every message is
/// delivered the moment it is sent, to exactly the machines that take it, in
/// an order the runtime's processes could see it: the leader's agent's state
/// to the leader, the broadcast to the plant, then each agent its own and its
/// neighbours' states and the broadcast, then the controls to the plant.
///
/// [`Engine::with_threads`] spreads the agents' machines (their inputs, their
/// controller and NN step) and the plant's per-agent integration over `T`
/// threads. Each machine still receives exactly the same messages and
/// computes alone, so every row is the same bits for any `T`.
#[derive(Debug)]
pub struct Engine {
    plant: PlantMachine,
    leader: LeaderMachine,
    agents: Vec<AgentMachine>,
    finished: bool,
    /// The worker threads, when more than one.
    pool: Option<Arc<rayon::ThreadPool>>,
    /// Each agent's control of the step, agent j's at index j − 1 where
    /// `computed` says it computed one (copied out of its machine agent by
    /// agent, possibly in parallel; the other entries are stale); then
    /// handed to the plant at once ([`PlantMachine::take_controls`]), or one
    /// by one in id order.
    controls: Vec<AgentControl>,
    computed: Vec<bool>,
}

/// Agents per parallel task of [`Engine::step`] with threads, at most (at
/// least four tasks per thread; any split gives the same numbers).
const AGENTS_PER_TASK: usize = 32;

/// The engine's machines have no deadlines: the origin of their clock.
const NOW: Duration = Duration::ZERO;

impl Engine {
    /// Builds the engine of a validated scenario (one thread: the caller's).
    pub fn new(scenario: &Scenario) -> Result<Self, EngineError> {
        Self::with_threads(scenario, 1)
    }

    /// Builds the engine of a validated scenario that steps on `threads`
    /// threads (`1`: the calling thread alone, no pool). The rows are the
    /// same bits for every `threads`; errors when `threads` is 0 or the
    /// threads cannot be started.
    pub fn with_threads(scenario: &Scenario, threads: usize) -> Result<Self, EngineError> {
        let pool = match threads {
            0 => return Err(EngineError::Threads { threads, reason: "at least one is needed".into() }),
            1 => None,
            _ => Some(Arc::new(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(|i| format!("formation-engine-{i}"))
                    .build()
                    .map_err(|e| EngineError::Threads { threads, reason: e.to_string() })?,
            )),
        };
        let n = scenario.agent_count() as u32;
        let mut plant = scenario.plant()?;
        plant.set_pool(pool.clone());
        let mut plant = PlantMachine::new(plant, scenario.steps, None).with_events(scenario);
        let mut leader =
            LeaderMachine::new(scenario.leader(), scenario.leader_agent(), n, scenario.dim(), scenario.steps, None)
                .with_handovers(scenario.leader_handovers());
        let mut agents: Vec<AgentMachine> = scenario
            .agent_configs()
            .into_iter()
            .map(|config| {
                let (changes, removed_at) = scenario.agent_schedule(config.id);
                let joins_at = scenario.joins_at(config.id);
                AgentMachine::new(config, scenario.steps, None).with_changes(changes, removed_at).joining_at(joins_at)
            })
            .collect();
        // Everyone is present from the start: agents listen, then the leader
        // joins, then the plant starts.
        for agent in &mut agents {
            agent.handle_presence(Process::Plant, true, NOW).map_err(EngineError::Protocol)?;
        }
        leader.handle_presence(Process::Plant, true, NOW).map_err(EngineError::Protocol)?;
        for id in 1..=n {
            leader.handle_presence(Process::Agent(id), true, NOW).map_err(EngineError::Protocol)?;
            plant.handle_presence(Process::Agent(id), true, NOW).map_err(EngineError::Protocol)?;
        }
        if let Some(LeaderOutput::Join) = leader.poll(NOW)? {
            plant.handle_presence(Process::Leader, true, NOW).map_err(EngineError::Protocol)?;
        }
        if !matches!(plant.poll(NOW)?, Some(PlantOutput::States { .. })) {
            return Err(EngineError::Stalled { step: 0, waiting: plant.waiting_for_names() });
        }
        let controls = (1..=n).map(|j| AgentControl::zero(0, j, scenario.dim())).collect();
        Ok(Self { plant, leader, agents, finished: false, pool, controls, computed: vec![false; n as usize] })
    }

    /// Number of threads the engine steps on.
    pub fn threads(&self) -> usize {
        self.pool.as_ref().map_or(1, |p| p.current_num_threads())
    }

    /// Last step index K.
    pub fn steps(&self) -> u64 {
        self.plant.steps()
    }

    /// The plant (read-only).
    pub fn plant(&self) -> &Plant {
        self.plant.plant()
    }

    /// The agents' machines (read-only: their controllers and weights).
    pub fn agents(&self) -> &[AgentMachine] {
        &self.agents
    }

    /// One control step: states out, broadcast, controls, record, integrate.
    /// Returns false once step K has been recorded.
    pub fn step(&mut self, sink: &mut dyn Sink) -> Result<bool, EngineError> {
        if self.finished {
            return Ok(false);
        }
        self.step_agents(sink)
    }

    /// [`Engine::step`]: the leader takes its agent's state and broadcasts;
    /// then every agent, one after the other or in parallel on the pool,
    /// takes its own and its neighbours' states and the broadcast and
    /// computes its control; the controls go to the plant at once (else one
    /// by one in id order), which records the step and integrates (in
    /// parallel too). Gathering each agent's inputs while its machine is in
    /// the cache (rather than routing state by state) is also what makes one
    /// thread faster at large N.
    fn step_agents(&mut self, sink: &mut dyn Sink) -> Result<bool, EngineError> {
        use rayon::prelude::*;
        let Self { plant, leader, agents, finished, pool, controls, computed, .. } = self;
        // The step's states are out: step 0's since the start, later ones
        // since the poll after the previous record.
        let la = leader.leader_agent();
        if let Some(st) = plant.states().get(la as usize - 1) {
            expect_accepted(leader.handle_state(st.agent, None, st), "state", st.agent)?;
        }
        let broadcast = match leader.poll(NOW)? {
            Some(LeaderOutput::Broadcast(b)) => {
                expect_accepted(plant.handle_broadcast(None, b), "broadcast", 0)?;
                Some(b)
            }
            _ => None,
        };
        let states = plant.states();
        let first_error = match pool {
            None => {
                let mut scratch = Vec::new();
                let outs = controls.iter_mut().zip(computed.iter_mut());
                agents.iter_mut().zip(outs).enumerate().find_map(|(k, (agent, out))| {
                    agent_step(agent, states, broadcast, &mut scratch, out).err().map(|e| (k, e))
                })
            }
            Some(pool) => {
                let task = agents.len().div_ceil(4 * pool.current_num_threads()).clamp(1, AGENTS_PER_TASK);
                // Each task: a run of agents, their first error with its agent index.
                pool.install(|| {
                    agents
                        .par_chunks_mut(task)
                        .zip(controls.par_chunks_mut(task).zip(computed.par_chunks_mut(task)))
                        .enumerate()
                        .filter_map(|(t, (agents, (controls, computed)))| {
                            let mut scratch = Vec::new();
                            let outs = controls.iter_mut().zip(computed.iter_mut());
                            for (k, (agent, out)) in agents.iter_mut().zip(outs).enumerate() {
                                if let Err(e) = agent_step(agent, states, broadcast, &mut scratch, out) {
                                    return Some((t * task + k, e));
                                }
                            }
                            None
                        })
                        .min_by_key(|(index, _)| *index)
                })
            }
        };
        if let Some((_, e)) = first_error {
            return Err(e);
        }
        // No control from an agent this step (removed, not joined yet, a
        // stall): one by one; the plant then gives it, or reports the stall.
        if !(computed.iter().all(|&done| done) && plant.take_controls(controls)) {
            for (c, _) in controls.iter().zip(computed.iter()).filter(|(_, done)| **done) {
                expect_accepted(plant.handle_control(c.agent, None, c), "control", c.agent)?;
            }
        }
        finish(plant, finished, sink)
    }

    /// Runs to the horizon, calling `progress(k, K)` after each step.
    pub fn run(&mut self, sink: &mut dyn Sink, progress: &mut dyn FnMut(u64, u64)) -> Result<(), EngineError> {
        while self.step(sink)? {
            progress(self.plant.step(), self.steps());
        }
        progress(self.steps(), self.steps());
        Ok(())
    }
}

/// One agent's part of a step: its own and its neighbours' states, the
/// broadcast, and its control copied into `out` (`done`: whether it
/// computed one). The inputs are read where they are
/// ([`AgentMachine::step_in_place`]); only what that path does not take
/// goes through the slots, where the machine tells what is wrong.
fn agent_step<'s>(
    agent: &mut AgentMachine,
    states: &'s [AgentState],
    broadcast: Option<&'s LeaderBroadcast>,
    scratch: &mut Vec<&'s AgentState>,
    (out, done): (&mut AgentControl, &mut bool),
) -> Result<(), EngineError> {
    *done = false;
    if agent.finished() || states.first().is_some_and(|s| agent.waiting_to_join(s.step)) {
        // Removed by a scenario event, or joining later: the plant gives
        // its control.
        return Ok(());
    }
    let in_place = match broadcast {
        Some(b) => agent.step_in_place(states, b, scratch, NOW)?,
        None => None,
    };
    if let Some(c) = in_place {
        out.clone_from(c);
        *done = true;
        return Ok(());
    }
    for k in 0..agent.state_sources().len() {
        let j = agent.state_sources()[k];
        let st = &states[j as usize - 1];
        let verdict = agent.handle_state(j, None, st);
        expect_accepted(verdict, "state", j)?;
    }
    if let Some(b) = broadcast {
        expect_accepted(agent.handle_broadcast(None, b), "broadcast", 0)?;
    }
    // No control: the plant waits for it and the step is reported as stalled.
    if let Some(AgentOutput::Control(c)) = agent.poll(NOW)? {
        out.clone_from(c);
        *done = true;
    }
    Ok(())
}

/// The end of a step: the plant records it and, unless it was step K,
/// integrates to the next one and gives its states (the poll after the
/// record, made here so that the plant is at the next step when
/// [`Engine::step`] returns; the next step uses them).
fn finish(plant: &mut PlantMachine, finished: &mut bool, sink: &mut dyn Sink) -> Result<bool, EngineError> {
    match plant.poll(NOW)? {
        Some(PlantOutput::Record(sample)) => sink.record(&sample)?,
        _ => return Err(EngineError::Stalled { step: plant.step(), waiting: plant.waiting_for_names() }),
    }
    if plant.finished() {
        *finished = true;
        return Ok(false);
    }
    match plant.poll(NOW)? {
        Some(PlantOutput::States { .. }) => Ok(true),
        _ => Err(EngineError::Stalled { step: plant.step(), waiting: "the states of the next step".into() }),
    }
}

/// In the engine every message is the one the machine waits for; anything
/// else is a bug of the protocol, reported rather than ignored.
fn expect_accepted(verdict: Verdict, what: &'static str, agent: u32) -> Result<(), EngineError> {
    if verdict.accepted() {
        Ok(())
    } else {
        Err(EngineError::Rejected { what, agent, verdict })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::{MetricsCalculator, StepMetrics};

    const PAPER: &str = include_str!("../../../scenarios/paper-example2.toml");
    const HEXAGON: &str = include_str!("../../../scenarios/hexagon-double-integrator.toml");

    /// Keeps (t, metrics, every state finite) of each step.
    struct Collect {
        calc: MetricsCalculator,
        rows: Vec<(f64, StepMetrics, bool)>,
    }

    impl Sink for Collect {
        fn record(&mut self, s: &Sample<'_>) -> Result<(), SinkError> {
            let m = self.calc.eval(s);
            let finite = s.states.iter().all(|x| x.p.iter().chain(&x.v).all(|v| v.is_finite()))
                && s.controls.iter().all(|c| c.u.iter().all(|v| v.is_finite()) && c.c.is_finite());
            self.rows.push((s.t, m, finite));
            Ok(())
        }
    }

    fn run(scenario: &Scenario) -> Vec<(f64, StepMetrics, bool)> {
        let mut sink = Collect { calc: MetricsCalculator::for_scenario(scenario, true), rows: Vec::new() };
        Engine::new(scenario).unwrap().run(&mut sink, &mut |_, _| {}).unwrap();
        sink.rows
    }

    fn worst(rows: &[(f64, StepMetrics, bool)], from: f64, to: f64, f: impl Fn(&StepMetrics) -> f64) -> f64 {
        rows.iter().filter(|r| r.0 >= from && r.0 <= to).map(|r| f(&r.1)).fold(0.0, f64::max)
    }

    #[test]
    fn paper_example2_meets_the_acceptance_bounds() {
        let scenario = Scenario::from_toml(PAPER, "paper-example2.toml").unwrap();
        let rows = run(&scenario);
        assert_eq!(rows.len(), 10_001);
        assert!(rows.iter().all(|r| r.2 && r.1.ade.is_finite() && r.1.sigma_min.is_finite()), "every value finite");
        let sigma_star = (2.0 - 2f64.sqrt()).sqrt();
        let ade_2_5 = worst(&rows, 2.0, 5.0, |m| m.ade);
        let sigma_2_5 = worst(&rows, 2.0, 5.0, |m| (m.sigma_min - sigma_star).abs());
        let e_r_2_5 = worst(&rows, 2.0, 5.0, |m| m.e_r_norm);
        let ade_5_10 = worst(&rows, 5.0, 10.0, |m| m.ade);
        assert!(ade_2_5 <= 5e-3, "ADE on [2,5] s: {ade_2_5}");
        assert!(sigma_2_5 <= 0.01, "|σ_min − σ*| on [2,5] s: {sigma_2_5}");
        assert!(e_r_2_5 <= 0.03, "‖e_r‖ on [2,5] s: {e_r_2_5}");
        assert!(ade_5_10 <= 0.05, "ADE on [5,10] s: {ade_5_10}");
        // Theorem 1 holds along the whole run, not only at the shape.
        assert!(rows.iter().all(|r| r.1.sigma_min <= 2f64.sqrt() + 1e-12));
    }

    #[test]
    fn hexagon_of_double_integrators_forms() {
        let scenario = Scenario::from_toml(HEXAGON, "hexagon.toml").unwrap();
        let rows = run(&scenario);
        assert!(rows.iter().all(|r| r.2));
        let ade = worst(&rows, 3.0, 10.0, |m| m.ade);
        assert!(ade <= 0.01, "hexagon ADE after 3 s: {ade}");
    }

    #[test]
    fn a_wide_grid_holds_its_shape() {
        // 2 × 100 (docs/scenario.md: with its first row hung on one agent
        // it diverged). The strip is barely rigid (σ* ≈ 0.001): it holds its
        // start error (ADE ≈ 0.035) rather than closing it within the second.
        let text = crate::synthetic::grid(2, 100, 1.0);
        let scenario = Scenario::from_toml(&text, "grid-2x100").unwrap();
        let mut sink = Collect { calc: MetricsCalculator::for_scenario(&scenario, false), rows: Vec::new() };
        Engine::new(&scenario).unwrap().run(&mut sink, &mut |_, _| {}).unwrap();
        assert_eq!(sink.rows.len(), 1001);
        assert!(sink.rows.iter().all(|r| r.2), "every value finite");
        let ade = worst(&sink.rows, 0.0, 1.0, |m| m.ade);
        assert!(ade <= 0.07, "ADE over the second, at most twice its start: {ade}");
    }

    /// Every value of every step, as bits: the states, the broadcast, the
    /// controls (u, s, c, ‖Ŵ‖) and the metrics.
    struct Bits {
        calc: MetricsCalculator,
        rows: Vec<Vec<u64>>,
    }

    impl Sink for Bits {
        fn record(&mut self, s: &Sample<'_>) -> Result<(), SinkError> {
            let m = self.calc.eval(s);
            let mut row = vec![s.step, s.t.to_bits()];
            for st in s.states {
                row.extend(st.p.iter().chain(&st.v).map(|x| x.to_bits()));
            }
            let b = s.broadcast;
            row.extend(b.e_r.iter().chain(&b.e_r_dot).chain(&b.v_r).map(|x| x.to_bits()));
            for c in s.controls {
                row.push(u64::from(c.agent));
                row.extend(c.u.iter().chain(&c.s).chain([&c.c, &c.w_norm]).map(|x| x.to_bits()));
            }
            row.extend(
                m.edge_errors.iter().chain([&m.ade, &m.sigma_min, &m.e_r_norm, &m.min_separation]).map(|x| x.to_bits()),
            );
            self.rows.push(row);
            Ok(())
        }
    }

    fn bits(scenario: &Scenario, threads: usize) -> Vec<Vec<u64>> {
        let calc = MetricsCalculator::for_scenario(scenario, true);
        let mut sink = Bits { calc, rows: Vec::new() };
        let mut engine = Engine::with_threads(scenario, threads).unwrap();
        assert_eq!(engine.threads(), threads);
        engine.run(&mut sink, &mut |_, _| {}).unwrap();
        sink.rows
    }

    #[test]
    fn any_number_of_threads_gives_the_same_rows() {
        let paper = Scenario::from_toml(PAPER, "paper.toml").unwrap();
        let mut raw = paper.raw.clone();
        raw.time.horizon = 1.0;
        let paper = Scenario::from_raw(raw, "paper.toml").unwrap();
        // 64 agents of an 8 × 8 grid, each starting off its place.
        let starts: Vec<[f64; 2]> = (0..64)
            .map(|k| {
                let kf = k as f64;
                [(k % 8) as f64 + 0.05 * (kf * 0.7).sin(), (k / 8) as f64 + 0.05 * (kf * 1.3).cos()]
            })
            .collect();
        let shape = r#"{ kind = "grid", rows = 8, cols = 8, spacing = 1.0 }"#;
        let grid =
            Scenario::from_toml(&crate::synthetic::double_integrators("grid", shape, &starts, 0.3), "grid").unwrap();
        for s in [&paper, &grid] {
            let one = bits(s, 1);
            assert_eq!(one.len() as u64, s.steps + 1);
            // Not trivially equal: the formation moves.
            assert_ne!(one[0][2..], one[one.len() - 1][2..]);
            for threads in [2, 3] {
                let many = bits(s, threads);
                assert!(many == one, "{} agents: {threads} threads differ from one", s.agent_count());
            }
        }
        assert!(matches!(Engine::with_threads(&grid, 0), Err(EngineError::Threads { threads: 0, .. })));
    }

    #[test]
    fn runs_are_deterministic_and_variants_differ() {
        let scenario = Scenario::from_toml(PAPER, "paper.toml").unwrap();
        let mut raw = scenario.raw.clone();
        raw.time.horizon = 1.0;
        let short = Scenario::from_raw(raw.clone(), "paper.toml").unwrap();
        let a = run(&short);
        let b = run(&short);
        assert_eq!(a, b, "same scenario, same numbers");
        for variant in ["printed", "displacement", "tanh", "no-nn", "no-delay-comp"] {
            let mut r = raw.clone();
            match variant {
                "printed" => r.controller.law = crate::controller::ControlLaw::Printed,
                "displacement" => r.controller.kind = crate::controller::ControllerKind::Displacement,
                "tanh" => r.controller.sign_eps = 0.05,
                "no-nn" => r.nn.enabled = false,
                _ => r.controller.delay_compensation = false,
            }
            let v = run(&Scenario::from_raw(r, "paper.toml").unwrap());
            assert!(v.iter().all(|x| x.2), "{variant}: finite");
            assert_ne!(v, a, "{variant} changes the run");
        }
    }
}
