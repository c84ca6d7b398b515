//! The in-process engine: plant, leader and every agent controller stepped in
//! one loop, exchanging the plain messages of [`crate::messages`].
//!
//! The pieces are separate values that share no mutable state; the loop only
//! routes messages between them, as the Zenoh runtime routes them between
//! processes (there each agent subscribes to exactly its neighbours' keys).

use crate::controller::{AgentController, ControllerError};
use crate::leader::{Leader, LeaderError};
use crate::messages::{AgentControl, AgentState};
use crate::metrics::Sample;
use crate::plant::{Plant, PlantError};
use crate::scenario::Scenario;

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
}

/// A sink that drops everything (benchmarks).
#[derive(Debug, Default)]
pub struct NullSink;

impl Sink for NullSink {
    fn record(&mut self, _sample: &Sample<'_>) -> Result<(), SinkError> {
        Ok(())
    }
}

/// Picks `controller`'s neighbours' states out of all states, in its
/// neighbour order: what the network delivers to that agent.
pub fn route_neighbors<'a>(controller: &AgentController, states: &'a [AgentState], out: &mut Vec<&'a AgentState>) {
    out.clear();
    out.extend(controller.config().neighbors.iter().map(|n| &states[n.id as usize - 1]));
}

/// Plant, leader and agents of one scenario, stepped in lockstep.
#[derive(Debug)]
pub struct Engine {
    plant: Plant,
    leader: Leader,
    agents: Vec<AgentController>,
    leader_index: usize,
    steps: u64,
    states: Vec<AgentState>,
    controls: Vec<AgentControl>,
    finished: bool,
}

impl Engine {
    /// Builds the engine of a validated scenario.
    pub fn new(scenario: &Scenario) -> Result<Self, EngineError> {
        let t = &scenario.raw.time;
        let plant = Plant::new(scenario.plant_agents(), t.control_period, t.substeps, t.method)?;
        let agents = (1..=scenario.agent_count() as u32)
            .map(|id| AgentController::new(scenario.agent_config(id).expect("ids come from the agent list")))
            .collect();
        Ok(Self {
            plant,
            leader: scenario.leader(),
            agents,
            leader_index: scenario.leader_agent() as usize - 1,
            steps: scenario.steps,
            states: Vec::new(),
            controls: Vec::new(),
            finished: false,
        })
    }

    /// Last step index K.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The plant (read-only).
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// One control step: states out, broadcast, controls, record, integrate.
    /// Returns false once step K has been recorded.
    pub fn step(&mut self, sink: &mut dyn Sink) -> Result<bool, EngineError> {
        if self.finished {
            return Ok(false);
        }
        let k = self.plant.step();
        self.plant.write_states(&mut self.states);
        let broadcast = self.leader.broadcast(&self.states[self.leader_index])?;
        let blank = || AgentControl { step: 0, agent: 0, u: Vec::new(), s: Vec::new(), c: 0.0, w_norm: 0.0 };
        self.controls.resize_with(self.agents.len(), blank);
        let mut neighbors = Vec::new();
        for ((agent, state), control) in self.agents.iter_mut().zip(&self.states).zip(&mut self.controls) {
            route_neighbors(agent, &self.states, &mut neighbors);
            agent.step_into(state, &neighbors, &broadcast, control)?;
        }
        let t = self.states.first().map_or(0.0, |s| s.t);
        sink.record(&Sample { step: k, t, states: &self.states, broadcast: &broadcast, controls: &self.controls })?;
        if k < self.steps {
            self.plant.advance(&self.controls)?;
            Ok(true)
        } else {
            self.finished = true;
            Ok(false)
        }
    }

    /// Runs to the horizon, calling `progress(k, K)` after each step.
    pub fn run(&mut self, sink: &mut dyn Sink, progress: &mut dyn FnMut(u64, u64)) -> Result<(), EngineError> {
        while self.step(sink)? {
            progress(self.plant.step(), self.steps);
        }
        progress(self.steps, self.steps);
        Ok(())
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
        let mut sink = Collect {
            calc: MetricsCalculator::new(scenario.graph.clone(), scenario.distances.clone(), scenario.dim(), true),
            rows: Vec::new(),
        };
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
