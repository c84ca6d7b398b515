//! What the scenario hands to each process: the plant's view of every agent
//! (model, true delay, initial state), each agent's view (gains, neighbours,
//! τ_M; nothing of the plant's model or true delay), the leader's logic, and
//! small accessors.

use super::{ModelSpec, Scenario};
use crate::controller::{AgentConfig, ControlGains, Neighbor, NeighborChange, NnSettings};
use crate::delay_robust::RobustSettings;
use crate::dynamics::{AgentModel, DoubleIntegrator, PaperExample2Model};
use crate::leader::Leader;
use crate::messages::{AgentSetup, LeaderSetup};
use crate::plant::{Plant, PlantAgent, PlantError};
use crate::rbf::RbfSpec;
use crate::rigidity::Graph;

impl Scenario {
    /// Number of agents N.
    pub fn agent_count(&self) -> usize {
        self.agents.len()
    }

    /// Space dimension d.
    pub fn dim(&self) -> usize {
        self.raw.dim
    }

    /// Control period Δ.
    pub fn control_period(&self) -> f64 {
        self.raw.time.control_period
    }

    /// Horizon T, s.
    pub fn horizon(&self) -> f64 {
        self.raw.time.horizon
    }

    /// Integration steps per control period.
    pub fn substeps(&self) -> u32 {
        self.raw.time.substeps
    }

    /// The plant of this scenario: every agent's model, true delay and
    /// initial state, integrated at Δ/`substeps`.
    pub fn plant(&self) -> Result<Plant, PlantError> {
        let t = &self.raw.time;
        Plant::new(self.plant_agents(), t.control_period, t.substeps, t.method)
    }

    /// The same plant on the grid of one integration step per plant step
    /// (the network model's, where a control may switch at any of them).
    /// A joining agent's first step is counted on that grid too.
    pub fn grid_plant(&self) -> Result<Plant, PlantError> {
        let t = &self.raw.time;
        let mut agents = self.plant_agents();
        for a in &mut agents {
            a.joins_at = a.joins_at.map(|k| k * u64::from(t.substeps));
        }
        Plant::new(agents, t.control_period / f64::from(t.substeps), 1, t.method)
    }

    /// Every agent's configuration, agent 1 first (see [`Scenario::agent_config`]).
    pub fn agent_configs(&self) -> Vec<AgentConfig> {
        (0..self.agent_count()).map(|i| self.config_at(i)).collect()
    }

    /// 1-based id of the agent that tracks the target.
    pub fn leader_agent(&self) -> u32 {
        self.raw.formation.leader
    }

    /// The gains shared by all agents.
    pub fn gains(&self) -> ControlGains {
        let c = &self.raw.controller;
        ControlGains {
            k_v: c.k_v,
            k_r: c.k_r,
            b: c.b,
            gamma: c.gamma,
            k_c: c.k_c,
            g_lower: c.g_lower,
            dead_zone: c.dead_zone,
            sign_eps: c.sign_eps,
            law: c.law,
            delay_compensation: c.delay_compensation,
            robust: c.robust.as_ref().filter(|r| r.enabled).map(|r| RobustSettings {
                design: r.design,
                safety: r.safety,
                g_upper: r.g_upper,
                observer: r.observer,
                control_latency: r.control_latency,
            }),
        }
    }

    /// What agent `id` (1-based) may know: nothing of the plant's model or
    /// true delay; `None` for an id the scenario does not have.
    pub fn agent_config(&self, id: u32) -> Option<AgentConfig> {
        let i = (id as usize).checked_sub(1).filter(|&i| i < self.agent_count())?;
        Some(self.config_at(i))
    }

    /// Agent index `i`'s configuration (`i` < N, validated).
    fn config_at(&self, i: usize) -> AgentConfig {
        let agent = &self.agents[i];
        let id = i as u32 + 1;
        let d = self.dim();
        let neighbors = neighbors_of(&self.graph, &self.distances, self.shape.as_deref(), d, i);
        let nn = &self.raw.nn;
        AgentConfig {
            id,
            dim: d,
            control_period: self.control_period(),
            tau_max: self.raw.controller.tau_max,
            upsilon_weights: agent.upsilon.clone().unwrap_or_else(|| vec![0.0; d]),
            neighbors,
            kind: self.raw.controller.kind,
            gains: self.gains(),
            nn: NnSettings {
                basis: RbfSpec {
                    neurons: nn.neurons,
                    center_min: nn.center_min,
                    center_max: nn.center_max,
                    width: nn.width,
                },
                kappa: nn.kappa,
                gain: nn.gain,
                enabled: nn.enabled,
            },
        }
    }

    /// The changes of agent `id`'s neighbours that the scenario's events
    /// make, and the step it is removed at, from which it computes nothing
    /// (its event's step, or the one before when it died; `([], None)`
    /// without events): a
    /// change at step k is one whose epoch starts there and gives it other
    /// neighbours or distances.
    pub fn agent_schedule(&self, id: u32) -> (Vec<NeighborChange>, Option<u64>) {
        let Some(timeline) = &self.timeline else {
            return (Vec::new(), None);
        };
        let i = id as usize - 1;
        let d = self.dim();
        let mut removed_at = None;
        let mut changes = Vec::new();
        let mut current = neighbors_of(&self.graph, &self.distances, self.shape.as_deref(), d, i);
        let mut joined = timeline.epochs[0].present.get(i).copied().unwrap_or(false);
        for e in &timeline.epochs[1..] {
            if !joined {
                // Joins later: its neighbours from its join on.
                joined = e.present[i];
                if !joined {
                    continue;
                }
            } else if !e.present[i] {
                // Dead without notice: it computed nothing from the step before.
                let died = e.event.as_ref().is_some_and(|ev| ev.died);
                removed_at = Some(if died { e.from_step - 1 } else { e.from_step });
                break;
            }
            let next = neighbors_of(&e.graph, &e.distances, Some(&e.shape), d, i);
            if next != current {
                changes.push(NeighborChange { step: e.from_step, neighbors: next.clone() });
                current = next;
            }
        }
        (changes, removed_at)
    }

    /// The step agent `id` joins at, when a `join` event adds it (it
    /// computes nothing before).
    pub fn joins_at(&self, id: u32) -> Option<u64> {
        self.timeline.as_ref()?.joins_at((id as usize).checked_sub(1)?)
    }

    /// The agents the scenario's events add: (agent, its first step), in
    /// step order.
    pub fn arrivals(&self) -> Vec<(u32, u64)> {
        self.timeline.as_ref().map(|t| t.arrivals()).unwrap_or_default()
    }

    /// The agents the scenario's events remove, in step order.
    pub fn removals(&self) -> Vec<crate::events::Departure> {
        self.timeline.as_ref().map(|t| t.departures()).unwrap_or_default()
    }

    /// This scenario with one more event, `event`, validated like the file's
    /// own (a live change: `launch --on-loss continue` removing a dead
    /// agent); `file` names it in errors. It goes after the events of its
    /// step, but before the removals of higher-numbered agents there: the
    /// agents of one process die in one step, and are removed in id order
    /// whatever order their losses arrive in.
    pub fn with_event(&self, event: super::RawEvent, file: &str) -> Result<Self, super::ScenarioError> {
        let mut raw = self.raw.clone();
        let later = |e: &super::RawEvent| {
            e.step > event.step
                || (e.step == event.step && e.kind == crate::events::EventKind::Remove && e.agent > event.agent)
        };
        let at = raw.events.iter().position(later).unwrap_or(raw.events.len());
        raw.events.insert(at, event);
        Self::from_raw(raw, file)
    }

    /// The leader's changes of tracking agent: from step k on, agent j.
    pub fn leader_handovers(&self) -> Vec<(u64, u32)> {
        let Some(timeline) = &self.timeline else {
            return Vec::new();
        };
        timeline
            .epochs
            .windows(2)
            .filter(|w| w[1].tracking != w[0].tracking)
            .map(|w| (w[1].from_step, w[1].tracking))
            .collect()
    }

    /// Index of edge {i, j} in the edge list.
    pub fn edge_index(&self, i: usize, j: usize) -> Option<usize> {
        self.graph.edge_index(i, j)
    }

    /// The plant's view of every agent: model, true delay, initial state.
    pub fn plant_agents(&self) -> Vec<PlantAgent> {
        self.agents
            .iter()
            .enumerate()
            .map(|(i, a)| {
                let model: Box<dyn AgentModel> = match &a.model {
                    ModelSpec::Paper { a1, b1, c1, c2, d1, d2 } => {
                        Box::new(PaperExample2Model { a1: *a1, b1: *b1, c1: *c1, c2: *c2, d1: *d1, d2: *d2 })
                    }
                    ModelSpec::DoubleIntegrator {} => Box::new(DoubleIntegrator { dim: self.dim() }),
                };
                let joins_at = self.timeline.as_ref().and_then(|t| t.joins_at(i));
                PlantAgent { model, tau: a.delay, p0: a.p0.clone(), v0: a.v0.clone(), joins_at }
            })
            .collect()
    }

    /// What the plant sends agent `id` (1-based) at its join: its
    /// configuration and the horizon.
    pub fn agent_setup(&self, id: u32) -> Option<AgentSetup> {
        let config = self.agent_config(id)?;
        let (changes, removed_at) = self.agent_schedule(id);
        Some(AgentSetup { steps: self.steps, config, changes, removed_at, joins_at: self.joins_at(id) })
    }

    /// What the plant sends the leader at its join.
    pub fn leader_setup(&self) -> LeaderSetup {
        LeaderSetup {
            steps: self.steps,
            dim: self.dim() as u64,
            leader_agent: self.leader_agent(),
            agents: self.agent_count() as u32,
            target: self.target.clone(),
            handovers: self.leader_handovers(),
            from_batch: !self.leader_handovers().is_empty(),
        }
    }

    /// The leader's logic for this scenario.
    pub fn leader(&self) -> Leader {
        Leader::new(self.target.clone(), self.dim(), self.leader_agent())
    }
}

/// Agent `i`'s neighbours in `graph` (edge order), with their desired
/// distances and, when a shape is given, desired displacements p*_i − p*_j.
fn neighbors_of(graph: &Graph, distances: &[f64], shape: Option<&[f64]>, d: usize, i: usize) -> Vec<Neighbor> {
    graph
        .neighbors(i)
        .iter()
        .map(|&j| {
            let k = graph.edge_index(i, j).expect("neighbour lists come from the edge list");
            let offset = match shape {
                Some(pos) => (0..d).map(|l| pos[i * d + l] - pos[j * d + l]).collect(),
                None => vec![0.0; d],
            };
            Neighbor { id: j as u32 + 1, distance: distances[k], offset }
        })
        .collect()
}
