//! Scenario files (TOML): what a user writes, and its validation.
//!
//! [`RawScenario`] is the file as written (serde, unknown keys rejected);
//! [`Scenario`] is the validated, resolved form the engines run. Every error
//! names the file, the field (a path such as `agents[2].delay`) and what is wrong.
//! Every choice READING-NOTES leaves to the project is a named field here.
//!
//! Layout: `raw` holds the serde types of the file, `validate` checks it one
//! section at a time (and says what is valid but probably not meant,
//! [`Scenario::warnings`]), and `views` hands out what the plant, the agents
//! and the leader may each know ([`Scenario::plant_agents`],
//! [`Scenario::agent_config`], [`Scenario::leader`]).

mod overrides;
mod raw;
mod validate;
mod views;

#[cfg(test)]
mod fixtures;

pub use raw::{
    ModelSpec, NnSettingsRaw, OutputSettings, RawAgent, RawController, RawEvent, RawFormation, RawLink, RawNetwork,
    RawRobust, RawScenario, RawTarget, RawTime, ShapeSpec,
};
pub use validate::{MAX_AGENTS, MAX_NEURONS, MAX_STEPS, MAX_UPSILON_WINDOW};

use crate::rigidity::Graph;

/// A scenario error: which file, which field, what is wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{file}: {field}: {message}")]
pub struct ScenarioError {
    /// The scenario file (as given by the caller).
    pub file: String,
    /// Dotted path of the offending field, e.g. `agents[2].delay`.
    pub field: String,
    /// What is wrong.
    pub message: String,
}

/// A validated scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// The file as written.
    pub raw: RawScenario,
    /// Run id: `run`, or `name` when `run` is absent.
    pub run: crate::run_id::RunId,
    /// The target trajectory.
    pub target: crate::leader::Target,
    /// Every agent: the file's `[[agents]]`, then those its `join` events
    /// add (absent until their event), in id order.
    pub agents: Vec<RawAgent>,
    /// Formation graph at step 0 (0-based vertices; the agents who join
    /// later are isolated).
    pub graph: Graph,
    /// Desired distance per edge.
    pub distances: Vec<f64>,
    /// Desired shape, flat, when given.
    pub shape: Option<Vec<f64>>,
    /// σ_min of R̄ at the desired shape, when a shape is given.
    pub sigma_star: Option<f64>,
    /// Number of control steps K = horizon / Δ; rows are recorded for k = 0..=K.
    pub steps: u64,
    /// The resolved `[network]` section: `None` runs lockstep
    /// ([`crate::engine::Engine`]), `Some` the asynchronous engine
    /// ([`crate::network::AsyncEngine`]).
    pub network: Option<crate::network::NetworkSpec>,
    /// The resolved `[[events]]` (`None` without events: the formation,
    /// its graph and distances are fixed for the whole run).
    pub timeline: Option<crate::events::Timeline>,
}

fn err(file: &str, field: impl Into<String>, message: impl Into<String>) -> ScenarioError {
    ScenarioError { file: file.to_string(), field: field.into(), message: message.into() }
}

impl Scenario {
    /// Parses and validates a scenario from TOML text; `file` names it in errors.
    pub fn from_toml(text: &str, file: &str) -> Result<Self, ScenarioError> {
        let de = toml::Deserializer::new(text);
        let raw: RawScenario = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            let field = if path == "." { "(top level)".to_string() } else { path };
            err(file, field, inner.message().trim().to_string())
        })?;
        Self::from_raw(raw, file)
    }

    /// [`Scenario::from_toml`] with `KEY=VALUE` settings over the file
    /// (`--set`, applied in order, then checked like the file): KEY is a
    /// dotted path (`controller.k_c`, `agents.1.delay` or `agents[1].delay`:
    /// a number indexes an array from 0, as the errors' `agents[1]` do); a
    /// table on the way that the file lacks is created (`network.latency`),
    /// an array index must exist. VALUE is a TOML value (`1e-3`, `true`,
    /// `[0.5, 1.0]`, `"circle"`); a bare word is a string (`kind=circle`).
    /// Errors name the setting.
    pub fn from_toml_with(text: &str, file: &str, sets: &[String]) -> Result<Self, ScenarioError> {
        if sets.is_empty() {
            return Self::from_toml(text, file);
        }
        let mut doc: toml::Table = toml::from_str(text).map_err(|e| {
            let message = e.message().trim().to_string();
            err(file, "(top level)", message)
        })?;
        for set in sets {
            overrides::apply(&mut doc, set).map_err(|m| err(file, format!("--set {set}"), m))?;
        }
        let labelled = format!("{file} (with --set)");
        let raw: RawScenario = serde_path_to_error::deserialize(toml::Value::Table(doc)).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            let field = if path == "." { "(top level)".to_string() } else { path };
            err(&labelled, field, inner.message().trim().to_string())
        })?;
        Self::from_raw(raw, &labelled)
    }

    /// Validates an already parsed scenario (sweeps modify a [`RawScenario`] and re-validate).
    ///
    /// Sections are checked in a fixed order and the first problem is
    /// returned: top level (`dim`, run id), `[time]`, `[controller]`, `[nn]`,
    /// `[output]`, `[target]`, `[[agents]]`, `[formation]`, `[network]`, `[[events]]`.
    pub fn from_raw(raw: RawScenario, file: &str) -> Result<Self, ScenarioError> {
        let f = file;
        let run = validate::top_level(f, &raw)?;
        let time = validate::time(f, &raw.time)?;
        validate::controller(f, &raw.controller, raw.time.control_period)?;
        validate::nn(f, &raw.nn)?;
        validate::output(f, &raw.output)?;
        let target = crate::leader::Target::from(&raw.target);
        validate::target(f, &target, raw.dim)?;
        validate::agents(f, &raw.agents, &raw.controller, time.plant_step, raw.dim)?;
        let formation = validate::formation(f, &raw)?;
        let network = validate::network(f, raw.network.as_ref(), raw.seed)?;
        let events = validate::events(f, &raw, &formation, time.steps, time.plant_step)?;
        let validate::Formation { mut graph, distances, mut shape, sigma_star } = formation;
        let mut agents = raw.agents.clone();
        let timeline = events.map(|e| {
            agents.extend(e.joiners);
            graph = e.graph;
            shape = Some(e.shape);
            e.timeline
        });
        Ok(Scenario {
            raw,
            run,
            target,
            agents,
            graph,
            distances,
            shape,
            sigma_star,
            steps: time.steps,
            network,
            timeline,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::fixtures::PAPER;
    use super::*;

    #[test]
    fn shipped_scenario_is_valid_and_complete() {
        let s = Scenario::from_toml(PAPER, "paper.toml").unwrap();
        assert_eq!(s.agent_count(), 4);
        assert_eq!(s.steps, 10_000);
        assert_eq!(s.graph.edges(), &[(0, 1), (1, 2), (2, 3), (3, 0), (0, 2)]);
        assert!((s.sigma_star.unwrap() - (2.0 - 2f64.sqrt()).sqrt()).abs() < 1e-12);
        let d = &s.distances;
        assert!((d[0] - 1.0).abs() < 1e-12 && (d[4] - 2f64.sqrt()).abs() < 1e-12);
        let a3 = s.agent_config(3).unwrap();
        assert_eq!(a3.neighbors.iter().map(|n| n.id).collect::<Vec<_>>(), vec![2, 4, 1]);
        assert_eq!(a3.upsilon_weights, vec![-0.4, 1.3]);
    }
}
