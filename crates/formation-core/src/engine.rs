//! The in-process engine: plant, leader and every agent controller stepped in
//! one loop, exchanging the plain messages of [`crate::messages`].
//!
//! The pieces are separate values that share no mutable state; the loop only
//! routes messages between them, exactly as the Zenoh runtime routes them
//! between processes. [`route_neighbors`] is that routing for one agent, used
//! by both.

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

/// Picks agent `config`'s neighbours' states out of all states, in the
/// controller's neighbour order (what the network delivers to that agent).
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
        self.controls.clear();
        let mut neighbors = Vec::new();
        for (i, agent) in self.agents.iter_mut().enumerate() {
            route_neighbors(agent, &self.states, &mut neighbors);
            self.controls.push(agent.step(&self.states[i], &neighbors, &broadcast)?);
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
