//! Scenario files (TOML): what a user writes, and its validation.
//!
//! [`RawScenario`] is the file as written (serde, unknown keys rejected);
//! [`Scenario`] is the validated, resolved form the engines run. Every error
//! names the file, the field (a path such as `agents[2].delay`) and what is wrong.
//! Every choice READING-NOTES leaves to the project is a named field here.

use crate::controller::{AgentConfig, ControlGains, ControlLaw, ControllerKind, Neighbor, NnSettings};
use crate::dde::{self, Method};
use crate::dynamics::{AgentModel, DoubleIntegrator, PaperExample2Model};
use crate::leader::{Leader, Target};
use crate::plant::PlantAgent;
use crate::rbf::RbfSpec;
use crate::rigidity::{self, Graph};
use crate::shapes;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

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

/// The scenario file as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawScenario {
    /// Human name; also the default run id.
    pub name: String,
    /// Run id used in Zenoh keys (defaults to `name`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run: Option<String>,
    /// Space dimension d (2 or 3).
    pub dim: usize,
    /// Seed for anything random derived from this scenario (sweeps).
    #[serde(default)]
    pub seed: u64,
    /// Sampling, integration and horizon.
    pub time: RawTime,
    /// Desired shape and graph.
    pub formation: RawFormation,
    /// Control law and gains shared by all agents.
    pub controller: RawController,
    /// RBF network settings shared by all agents.
    pub nn: NnSettingsRaw,
    /// Target trajectory.
    pub target: Target,
    /// What to record.
    #[serde(default)]
    pub output: OutputSettings,
    /// Agents, in id order (the first is agent 1).
    pub agents: Vec<RawAgent>,
}

/// `[time]`: READING-NOTES item 12.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawTime {
    /// Control period Δ in seconds (controllers sample and hold, ZOH).
    pub control_period: f64,
    /// Horizon in seconds; must be a whole number of control periods.
    pub horizon: f64,
    /// Plant integration steps per control period.
    #[serde(default = "one")]
    pub substeps: u32,
    /// Plant integration method.
    #[serde(default)]
    pub method: Method,
}

fn one() -> u32 {
    1
}

/// Desired shapes the tool can build.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum ShapeSpec {
    /// The paper's unit square (Fig. 1); with its default edges (1,2)(2,3)(3,4)(4,1)(1,3).
    Square {
        /// Side d.
        side: f64,
    },
    /// Regular polygon with `n` vertices.
    Polygon {
        /// Vertex count.
        n: usize,
        /// Side length.
        side: f64,
    },
    /// Rectangular grid, row-major.
    Grid {
        /// Rows.
        rows: usize,
        /// Columns.
        cols: usize,
        /// Spacing.
        spacing: f64,
    },
    /// Explicit coordinates, one per agent.
    Positions {
        /// p*_i.
        positions: Vec<Vec<f64>>,
    },
}

/// `[formation]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawFormation {
    /// Desired shape (needed for infinitesimal rigidity, σ* and Method 2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shape: Option<ShapeSpec>,
    /// Edges as 1-based pairs; default: the paper's square edges for `square`,
    /// else a Henneberg type-I minimally rigid graph of the shape.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub edges: Option<Vec<[u32; 2]>>,
    /// Desired distances per edge; default: measured on the shape.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distances: Option<Vec<f64>>,
    /// The agent that tracks the target (1-based; the paper's agent 1).
    #[serde(default = "one_u32")]
    pub leader: u32,
}

fn one_u32() -> u32 {
    1
}

/// `[controller]`: eqs. (10), (15-1), (15_26), (C).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawController {
    /// `distance` (Method 1) or `displacement` (Method 2).
    #[serde(default)]
    pub kind: ControllerKind,
    /// `proof` (default) or `printed` form of eq. (15_26).
    #[serde(default)]
    pub law: ControlLaw,
    /// k_v.
    pub k_v: f64,
    /// k_r.
    pub k_r: f64,
    /// b.
    pub b: f64,
    /// Γ_i.
    pub gamma: f64,
    /// k_c.
    pub k_c: f64,
    /// g_lower (READING-NOTES item 3).
    pub g_lower: f64,
    /// Dead-zone radius o_i (READING-NOTES item 7).
    pub dead_zone: f64,
    /// ε of tanh(s/ε); 0 = exact sgn (READING-NOTES item 11).
    #[serde(default)]
    pub sign_eps: f64,
    /// Keep the Υ_i delay-compensation terms.
    #[serde(default = "yes")]
    pub delay_compensation: bool,
    /// Known delay bound τ_M.
    pub tau_max: f64,
}

fn yes() -> bool {
    true
}

/// `[nn]`: READING-NOTES items 5 and 6.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NnSettingsRaw {
    /// Neurons η.
    pub neurons: usize,
    /// Centre diagonal lower end.
    pub center_min: f64,
    /// Centre diagonal upper end.
    pub center_max: f64,
    /// Gaussian width.
    pub width: f64,
    /// κ_i.
    pub kappa: f64,
    /// Π_i (F_i = Π_i I).
    pub gain: f64,
    /// False freezes Ŵ at 0 (ablation).
    #[serde(default = "yes")]
    pub enabled: bool,
}

/// `[output]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputSettings {
    /// Record every n-th control step (1 = all).
    #[serde(default = "one_u64")]
    pub record_every: u64,
    /// Compute σ_min(R̄(p(t))) (an SVD every control step: the summary covers
    /// every step, recorded or not).
    #[serde(default = "yes")]
    pub sigma_min: bool,
    /// Time after which "worst" summary metrics are taken, in seconds.
    #[serde(default = "two")]
    pub transient: f64,
}

fn one_u64() -> u64 {
    1
}
fn two() -> f64 {
    2.0
}

impl Default for OutputSettings {
    fn default() -> Self {
        Self { record_every: 1, sigma_min: true, transient: 2.0 }
    }
}

/// Plant model of one agent (eq. 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ModelSpec {
    /// Example 2's nonlinear model; parameters per READING-NOTES item 2.
    Paper {
        /// a_i1.
        a1: f64,
        /// b_i1.
        b1: f64,
        /// c_i1.
        c1: f64,
        /// c_i2.
        c2: f64,
        /// d_i1 (Table I's a_i2 column).
        d1: f64,
        /// d_i2 (Table I's b_i2 column).
        d2: f64,
    },
    /// v̇ = u. (An empty struct variant so that serde rejects stray keys.)
    DoubleIntegrator {},
}

/// `[[agents]]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawAgent {
    /// p_i(0).
    pub p0: Vec<f64>,
    /// v_i(0).
    pub v0: Vec<f64>,
    /// True state delay τ_i (plant only; the agent knows τ_M).
    #[serde(default)]
    pub delay: f64,
    /// Weights w of the known bound Υ_i = ‖diag(w) p_i‖ (agent side).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub upsilon: Option<Vec<f64>>,
    /// Plant model.
    pub model: ModelSpec,
}

/// A validated scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// The file as written.
    pub raw: RawScenario,
    /// Run id.
    pub run: String,
    /// Formation graph (0-based vertices).
    pub graph: Graph,
    /// Desired distance per edge.
    pub distances: Vec<f64>,
    /// Desired shape, flat, when given.
    pub shape: Option<Vec<f64>>,
    /// σ_min of R̄ at the desired shape, when a shape is given.
    pub sigma_star: Option<f64>,
    /// Number of control steps K = horizon / Δ; rows are recorded for k = 0..=K.
    pub steps: u64,
}

/// Most control steps a scenario may ask for (10⁶ s at Δ = 1 ms): a bound that
/// turns a typo such as `horizon = 1e30` into an error instead of an endless run.
pub const MAX_STEPS: u64 = 1_000_000_000;

/// Most samples of the `∫_{t−τ_M}^t Υ_i²` window (τ_M / Δ) per agent: 32 MiB.
pub const MAX_UPSILON_WINDOW: f64 = (1u64 << 22) as f64;

/// Most RBF neurons per agent.
pub const MAX_NEURONS: usize = 1 << 16;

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

    /// Validates an already parsed scenario (sweeps modify a [`RawScenario`] and re-validate).
    pub fn from_raw(raw: RawScenario, file: &str) -> Result<Self, ScenarioError> {
        let f = file;
        let d = raw.dim;
        if d != 2 && d != 3 {
            return Err(err(f, "dim", format!("must be 2 or 3, got {d}")));
        }
        let run = raw.run.clone().unwrap_or_else(|| raw.name.clone());
        if run.is_empty() || !run.chars().all(|c| c.is_ascii_alphanumeric() || "_.-".contains(c)) {
            return Err(err(
                f,
                if raw.run.is_some() { "run" } else { "name" },
                format!("run id {run:?} must be non-empty and use only A-Z a-z 0-9 _ . -"),
            ));
        }

        // [time]
        let t = &raw.time;
        positive(f, "time.control_period", t.control_period)?;
        positive(f, "time.horizon", t.horizon)?;
        if t.substeps == 0 {
            return Err(err(f, "time.substeps", "must be at least 1"));
        }
        let ratio = t.horizon / t.control_period;
        let steps = ratio.round();
        if (ratio - steps).abs() > 1e-6 * ratio.max(1.0) {
            return Err(err(
                f,
                "time.horizon",
                format!("{} s is not a whole number of control periods ({} s)", t.horizon, t.control_period),
            ));
        }
        if steps < 1.0 {
            return Err(err(
                f,
                "time.horizon",
                format!("{} s is shorter than one control period ({} s)", t.horizon, t.control_period),
            ));
        }
        if steps > MAX_STEPS as f64 {
            return Err(err(
                f,
                "time.horizon",
                format!("{} s is {steps:e} control periods, more than the limit of {MAX_STEPS:e}", t.horizon),
            ));
        }
        let steps = steps as u64;
        let plant_step = t.control_period / f64::from(t.substeps);

        // [controller]
        let c = &raw.controller;
        for (name, v) in [
            ("controller.k_v", c.k_v),
            ("controller.k_r", c.k_r),
            ("controller.gamma", c.gamma),
            ("controller.k_c", c.k_c),
            ("controller.g_lower", c.g_lower),
            ("controller.tau_max", c.tau_max),
        ] {
            positive(f, name, v)?;
        }
        if c.tau_max / t.control_period > MAX_UPSILON_WINDOW {
            return Err(err(
                f,
                "controller.tau_max",
                format!(
                    "{} s is {:e} control periods; the agent's Υ² window is limited to {MAX_UPSILON_WINDOW:e} samples",
                    c.tau_max,
                    c.tau_max / t.control_period
                ),
            ));
        }
        for (name, v) in
            [("controller.b", c.b), ("controller.dead_zone", c.dead_zone), ("controller.sign_eps", c.sign_eps)]
        {
            non_negative(f, name, v)?;
        }

        // [nn]
        let nn = &raw.nn;
        if nn.neurons == 0 || nn.neurons > MAX_NEURONS {
            return Err(err(f, "nn.neurons", format!("must be between 1 and {MAX_NEURONS}, got {}", nn.neurons)));
        }
        finite(f, "nn.center_min", nn.center_min)?;
        finite(f, "nn.center_max", nn.center_max)?;
        if nn.center_max < nn.center_min {
            return Err(err(f, "nn.center_max", "must not be below nn.center_min"));
        }
        positive(f, "nn.width", nn.width)?;
        positive(f, "nn.kappa", nn.kappa)?;
        positive(f, "nn.gain", nn.gain)?;

        // [output]
        if raw.output.record_every == 0 {
            return Err(err(f, "output.record_every", "must be at least 1"));
        }
        non_negative(f, "output.transient", raw.output.transient)?;

        // [target]
        validate_target(f, &raw.target, d)?;

        // [[agents]]
        let n = raw.agents.len();
        if n < 2 {
            return Err(err(f, "agents", format!("a formation needs at least 2 agents, got {n}")));
        }
        for (i, a) in raw.agents.iter().enumerate() {
            let at = |field: &str| format!("agents[{i}].{field}");
            vector(f, &at("p0"), &a.p0, d)?;
            vector(f, &at("v0"), &a.v0, d)?;
            non_negative(f, &at("delay"), a.delay)?;
            if a.delay > c.tau_max {
                return Err(err(
                    f,
                    at("delay"),
                    format!("delay {} s exceeds controller.tau_max = {} s (Assumption 4)", a.delay, c.tau_max),
                ));
            }
            if a.delay > 0.0 && a.delay < plant_step * (1.0 - 1e-12) {
                return Err(err(
                    f,
                    at("delay"),
                    format!(
                        "delay {} s is shorter than the plant step {} s; use 0 or at least one step",
                        a.delay, plant_step
                    ),
                ));
            }
            if a.delay > 0.0 {
                let values = dde::history_values(a.delay, plant_step, 2 * d);
                if values.is_nan() || values > dde::MAX_HISTORY_VALUES as f64 {
                    return Err(err(
                        f,
                        at("delay"),
                        format!(
                            "delay {} s at the plant step {} s needs {values:e} history values, more than the \
                             limit of {:e}; use a longer time.control_period or fewer time.substeps",
                            a.delay,
                            plant_step,
                            dde::MAX_HISTORY_VALUES as f64
                        ),
                    ));
                }
            }
            if let Some(w) = &a.upsilon {
                vector(f, &at("upsilon"), w, d)?;
            }
            match &a.model {
                ModelSpec::Paper { a1, b1, c1, c2, d1, d2 } => {
                    if d != 2 {
                        return Err(err(
                            f,
                            at("model.kind"),
                            "the paper model is 2-D; set dim = 2 or use double_integrator",
                        ));
                    }
                    for (name, v) in [("a1", a1), ("b1", b1), ("c1", c1), ("c2", c2), ("d1", d1), ("d2", d2)] {
                        finite(f, &at(&format!("model.{name}")), *v)?;
                    }
                }
                ModelSpec::DoubleIntegrator {} => {}
            }
        }
        let leader = raw.formation.leader;
        if leader == 0 || leader as usize > n {
            return Err(err(f, "formation.leader", format!("agent {leader} does not exist (agents are 1..={n})")));
        }

        // [formation]
        let shape = match &raw.formation.shape {
            None => None,
            Some(spec) => Some(build_shape(f, spec, d, n)?),
        };
        let edges: Vec<(usize, usize)> = match (&raw.formation.edges, &raw.formation.shape, &shape) {
            (Some(edges), _, _) => {
                let mut out = Vec::with_capacity(edges.len());
                for (k, [i, j]) in edges.iter().enumerate() {
                    for v in [i, j] {
                        if *v == 0 || *v as usize > n {
                            return Err(err(
                                f,
                                format!("formation.edges[{k}]"),
                                format!("agent {v} does not exist (agents are 1..={n})"),
                            ));
                        }
                    }
                    out.push((*i as usize - 1, *j as usize - 1));
                }
                out
            }
            (None, Some(ShapeSpec::Square { .. }), _) => vec![(0, 1), (1, 2), (2, 3), (3, 0), (0, 2)],
            (None, _, Some(pos)) => rigidity::henneberg_minimally_rigid(pos, d)
                .map_err(|e| err(f, "formation.shape", format!("no minimally rigid graph for this shape: {e}")))?
                .edges()
                .to_vec(),
            (None, _, None) => {
                return Err(err(f, "formation", "give a shape, or edges and distances"));
            }
        };
        let graph = Graph::new(n, edges).map_err(|e| err(f, "formation.edges", e.to_string()))?;

        // Rigidity: the law needs an infinitesimally rigid framework (Theorem 2).
        let mut sigma_star = None;
        match &shape {
            Some(pos) => {
                let report =
                    rigidity::rigidity_report(&graph, pos, d).map_err(|e| err(f, "formation.shape", e.to_string()))?;
                if !report.infinitesimally_rigid {
                    let why = report.diagnosis().unwrap_or_else(|| "not infinitesimally rigid".into());
                    return Err(err(f, "formation.edges", why));
                }
                sigma_star = Some(report.sigma_min);
            }
            None if d == 2 => {
                let report = rigidity::pebble_game_2d(&graph);
                if !report.rigid {
                    let formula = format!("2N−3 with N = {n}");
                    let why = rigidity::flexible_message(
                        report.independent_edges,
                        rigidity::expected_rank(n, 2),
                        &formula,
                        report.edge_hint,
                    );
                    return Err(err(f, "formation.edges", why));
                }
            }
            None => {
                // No combinatorial test in 3-D: the rank of R(p) at seeded
                // random (hence, with probability one, generic) positions.
                let mut rng = ChaCha8Rng::seed_from_u64(0x0f0a_7e5d);
                let generic: Vec<f64> = (0..n * d).map(|_| rng.gen_range(-1.0..1.0)).collect();
                let rank = rigidity::rigidity_matrix(&graph, &generic, d)
                    .map(|r| rigidity::matrix_rank(&r, rigidity::DEFAULT_RANK_TOL))
                    .map_err(|e| err(f, "formation.edges", e.to_string()))?;
                let expected = rigidity::expected_rank(n, d);
                if rank < expected {
                    return Err(err(
                        f,
                        "formation.edges",
                        format!(
                            "graph is not rigid in 3-D: rank R(p) = {rank} at generic positions, needs {expected} \
                             (3N−6 with N = {n})"
                        ),
                    ));
                }
            }
        }

        let distances = match (&raw.formation.distances, &shape) {
            (Some(ds), shape) => {
                if ds.len() != graph.edge_count() {
                    return Err(err(
                        f,
                        "formation.distances",
                        format!("{} distances for {} edges", ds.len(), graph.edge_count()),
                    ));
                }
                for (k, v) in ds.iter().enumerate() {
                    positive(f, &format!("formation.distances[{k}]"), *v)?;
                }
                // Both given: they must describe the same framework, or σ* and
                // the rigidity verdict (from the shape) would not be the law's.
                if let Some(pos) = shape {
                    let from_shape =
                        shapes::distances_for(&graph, pos, d).map_err(|e| err(f, "formation.shape", e.to_string()))?;
                    for (k, (&given, &want)) in ds.iter().zip(&from_shape).enumerate() {
                        if (given - want).abs() > 1e-9 * want.max(1.0) {
                            let (i, j) = graph.edges()[k];
                            return Err(err(
                                f,
                                format!("formation.distances[{k}]"),
                                format!(
                                    "{given} disagrees with the shape, which gives {want} for edge [{}, {}]; \
                                     drop `distances` or make them agree",
                                    i + 1,
                                    j + 1
                                ),
                            ));
                        }
                    }
                }
                ds.clone()
            }
            (None, Some(pos)) => {
                shapes::distances_for(&graph, pos, d).map_err(|e| err(f, "formation.shape", e.to_string()))?
            }
            (None, None) => return Err(err(f, "formation.distances", "needed when no shape is given")),
        };
        if c.kind == ControllerKind::Displacement && shape.is_none() {
            return Err(err(
                f,
                "formation.shape",
                "Method 2 (controller.kind = \"displacement\") needs a desired shape",
            ));
        }

        // Neighbours must not start on top of each other: p_ij/‖p_ij‖ is undefined there.
        for (k, &(i, j)) in graph.edges().iter().enumerate() {
            let pi = &raw.agents[i].p0;
            let pj = &raw.agents[j].p0;
            let gap = pi.iter().zip(pj).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt();
            if gap <= 1e-9 * distances[k].max(1.0) {
                return Err(err(
                    f,
                    format!("agents[{j}].p0"),
                    format!(
                        "agents {} and {} are neighbours (edge {k}) and start at the same position \
                         ({gap:e} m apart)",
                        i + 1,
                        j + 1
                    ),
                ));
            }
        }

        Ok(Scenario { raw, run, graph, distances, shape, sigma_star, steps })
    }

    /// What is valid but probably not meant, one sentence each naming the
    /// field; the CLI prints them (`check`) or logs them (every run).
    pub fn warnings(&self) -> Vec<String> {
        let mut out = Vec::new();
        let n = self.agent_count() as f64;
        let b = self.raw.controller.b;
        let need = (2.0 * n).sqrt() * self.raw.target.accel_bound();
        if b < need {
            out.push(format!(
                "controller.b = {b} is below √(2N)·‖v̇_r‖∞ = {need:.4} (Theorem 2's condition on eq. 15-1): \
                 the convergence guarantee does not cover this target"
            ));
        }
        if self.raw.controller.delay_compensation {
            for (i, a) in self.raw.agents.iter().enumerate() {
                if a.upsilon.is_none() && matches!(a.model, ModelSpec::Paper { .. }) {
                    out.push(format!(
                        "agents[{i}].upsilon is not given, so Υ_{} ≡ 0 and its delay compensation terms vanish, \
                         though the paper model's delayed term h_i is not zero",
                        i + 1
                    ));
                }
            }
        }
        out
    }

    /// Number of agents N.
    pub fn agent_count(&self) -> usize {
        self.raw.agents.len()
    }

    /// Space dimension d.
    pub fn dim(&self) -> usize {
        self.raw.dim
    }

    /// Control period Δ.
    pub fn control_period(&self) -> f64 {
        self.raw.time.control_period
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
        }
    }

    /// What agent `id` (1-based) may know: nothing of the plant's model or true delay.
    pub fn agent_config(&self, id: u32) -> Option<AgentConfig> {
        let i = (id as usize).checked_sub(1)?;
        let agent = self.raw.agents.get(i)?;
        let d = self.dim();
        let neighbors = self
            .graph
            .neighbors(i)
            .iter()
            .map(|&j| {
                let k = self.graph.edge_index(i, j).expect("neighbour lists come from the edge list");
                let offset = match &self.shape {
                    Some(pos) => (0..d).map(|l| pos[i * d + l] - pos[j * d + l]).collect(),
                    None => vec![0.0; d],
                };
                Neighbor { id: j as u32 + 1, distance: self.distances[k], offset }
            })
            .collect();
        let nn = &self.raw.nn;
        Some(AgentConfig {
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
        })
    }

    /// Index of edge {i, j} in the edge list.
    pub fn edge_index(&self, i: usize, j: usize) -> Option<usize> {
        self.graph.edge_index(i, j)
    }

    /// The plant's view of every agent: model, true delay, initial state.
    pub fn plant_agents(&self) -> Vec<PlantAgent> {
        self.raw
            .agents
            .iter()
            .map(|a| {
                let model: Box<dyn AgentModel> = match &a.model {
                    ModelSpec::Paper { a1, b1, c1, c2, d1, d2 } => {
                        Box::new(PaperExample2Model { a1: *a1, b1: *b1, c1: *c1, c2: *c2, d1: *d1, d2: *d2 })
                    }
                    ModelSpec::DoubleIntegrator {} => Box::new(DoubleIntegrator { dim: self.dim() }),
                };
                PlantAgent { model, tau: a.delay, p0: a.p0.clone(), v0: a.v0.clone() }
            })
            .collect()
    }

    /// The leader's logic for this scenario.
    pub fn leader(&self) -> Leader {
        Leader::new(self.raw.target.clone(), self.dim(), self.leader_agent())
    }
}

fn finite(file: &str, field: &str, v: f64) -> Result<(), ScenarioError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(err(file, field, format!("must be a finite number, got {v}")))
    }
}

fn positive(file: &str, field: &str, v: f64) -> Result<(), ScenarioError> {
    finite(file, field, v)?;
    if v > 0.0 {
        Ok(())
    } else {
        Err(err(file, field, format!("must be positive, got {v}")))
    }
}

fn non_negative(file: &str, field: &str, v: f64) -> Result<(), ScenarioError> {
    finite(file, field, v)?;
    if v >= 0.0 {
        Ok(())
    } else {
        Err(err(file, field, format!("must not be negative, got {v}")))
    }
}

fn vector(file: &str, field: &str, v: &[f64], dim: usize) -> Result<(), ScenarioError> {
    if v.len() != dim {
        return Err(err(file, field, format!("has {} components, dim is {dim}", v.len())));
    }
    for (l, x) in v.iter().enumerate() {
        finite(file, &format!("{field}[{l}]"), *x)?;
    }
    Ok(())
}

fn validate_target(file: &str, target: &Target, d: usize) -> Result<(), ScenarioError> {
    if let Some(td) = target.dim() {
        if td != d {
            return Err(err(file, "target", format!("target is {td}-D but dim is {d}")));
        }
    }
    match target {
        Target::Paper {} => {}
        Target::Circle { center, radius, omega, phase } => {
            vector(file, "target.center", center, d)?;
            positive(file, "target.radius", *radius)?;
            finite(file, "target.omega", *omega)?;
            finite(file, "target.phase", *phase)?;
        }
        Target::Line { start, velocity } => {
            vector(file, "target.start", start, d)?;
            vector(file, "target.velocity", velocity, d)?;
        }
        Target::Fixed { position } => vector(file, "target.position", position, d)?,
    }
    Ok(())
}

fn build_shape(file: &str, spec: &ShapeSpec, d: usize, n: usize) -> Result<Vec<f64>, ScenarioError> {
    let count_mismatch = |count: usize| {
        err(file, "formation.shape", format!("shape has {count} vertices but the scenario has {n} agents"))
    };
    let need_2d = |what: &str| {
        if d == 2 {
            Ok(())
        } else {
            Err(err(file, "formation.shape.kind", format!("{what} is a 2-D shape; dim is {d}")))
        }
    };
    match spec {
        ShapeSpec::Square { side } => {
            need_2d("square")?;
            positive(file, "formation.shape.side", *side)?;
            if n != 4 {
                return Err(count_mismatch(4));
            }
            shapes::square(*side).map_err(|e| err(file, "formation.shape", e.to_string()))
        }
        ShapeSpec::Polygon { n: m, side } => {
            need_2d("polygon")?;
            positive(file, "formation.shape.side", *side)?;
            if *m < 3 {
                return Err(err(file, "formation.shape.n", format!("a polygon needs at least 3 vertices, got {m}")));
            }
            if *m != n {
                return Err(count_mismatch(*m));
            }
            shapes::regular_polygon(*m, *side).map_err(|e| err(file, "formation.shape", e.to_string()))
        }
        ShapeSpec::Grid { rows, cols, spacing } => {
            need_2d("grid")?;
            positive(file, "formation.shape.spacing", *spacing)?;
            if rows * cols != n {
                return Err(count_mismatch(rows * cols));
            }
            shapes::grid(*rows, *cols, *spacing).map_err(|e| err(file, "formation.shape", e.to_string()))
        }
        ShapeSpec::Positions { positions } => {
            if positions.len() != n {
                return Err(count_mismatch(positions.len()));
            }
            let mut flat = Vec::with_capacity(n * d);
            for (i, p) in positions.iter().enumerate() {
                vector(file, &format!("formation.shape.positions[{i}]"), p, d)?;
                flat.extend_from_slice(p);
            }
            Ok(flat)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PAPER: &str = include_str!("../../../scenarios/paper-example2.toml");

    fn edit(from: &str, to: &str) -> String {
        assert!(PAPER.contains(from), "fixture text {from:?} not found");
        PAPER.replacen(from, to, 1)
    }

    fn error(text: &str) -> ScenarioError {
        Scenario::from_toml(text, "bad.toml").expect_err("scenario should be rejected")
    }

    fn assert_names(text: &str, field: &str, words: &str) {
        let e = error(text);
        assert_eq!(e.file, "bad.toml");
        assert_eq!(e.field, field, "{e}");
        assert!(e.message.contains(words), "message {:?} should say {words:?}", e.message);
        assert!(e.to_string().starts_with(&format!("bad.toml: {field}: ")));
    }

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

    #[test]
    fn unknown_keys_are_named() {
        let e = error(&edit("k_v = 15.0", "k_v = 15.0\nk_vv = 1.0"));
        assert!(e.field.starts_with("controller"), "{e}");
        assert!(e.message.contains("k_vv"), "{e}");
    }

    #[test]
    fn non_positive_gains_are_named() {
        assert_names(&edit("k_v = 15.0", "k_v = -1.0"), "controller.k_v", "positive");
        assert_names(&edit("g_lower = 0.5", "g_lower = 0.0"), "controller.g_lower", "positive");
        assert_names(&edit("kappa = 2.5", "kappa = 0.0"), "nn.kappa", "positive");
        assert_names(&edit("control_period = 0.001", "control_period = -0.001"), "time.control_period", "positive");
    }

    #[test]
    fn nan_is_named() {
        assert_names(&edit("k_r = 3.0", "k_r = nan"), "controller.k_r", "finite");
        assert_names(&edit("p0 = [0.3, 0.5]", "p0 = [0.3, nan]"), "agents[3].p0[1]", "finite");
    }

    #[test]
    fn delay_above_tau_max_is_named() {
        assert_names(&edit("delay = 0.18", "delay = 0.25"), "agents[1].delay", "tau_max");
    }

    #[test]
    fn agent_count_mismatch_is_named() {
        let idx = PAPER.rfind("[[agents]]").unwrap();
        assert_names(&PAPER[..idx], "formation.shape", "3 agents");
    }

    #[test]
    fn non_rigid_graph_is_named() {
        let text = edit("edges = [[1, 2], [2, 3], [3, 4], [4, 1], [1, 3]]", "edges = [[1, 2], [2, 3], [3, 4], [4, 1]]");
        assert_names(&text, "formation.edges", "flexible");
        let text = edit(
            "edges = [[1, 2], [2, 3], [3, 4], [4, 1], [1, 3]]",
            "edges = [[1, 2], [2, 3], [3, 4], [4, 1], [1, 5]]",
        );
        assert_names(&text, "formation.edges[4]", "agent 5");
    }

    #[test]
    fn coincident_neighbours_are_named() {
        assert_names(&edit("p0 = [-0.2, 0.0]", "p0 = [0.0, 1.0]"), "agents[1].p0", "same position");
    }

    #[test]
    fn horizon_must_be_whole_periods() {
        assert_names(&edit("horizon = 10.0", "horizon = 10.0005"), "time.horizon", "whole number");
    }

    #[test]
    fn stray_keys_beside_fieldless_kinds_are_named() {
        let e = error(&edit("kind = \"paper\"           #", "radius = 1.0\nkind = \"paper\" #"));
        assert!(e.field.starts_with("target") && e.message.contains("radius"), "{e}");
        let hex = include_str!("../../../scenarios/hexagon-double-integrator.toml");
        let text = hex.replacen("{ kind = \"double_integrator\" }", "{ kind = \"double_integrator\", a1 = 0.3 }", 1);
        let e = Scenario::from_toml(&text, "bad.toml").unwrap_err();
        assert!(e.field.starts_with("agents[0].model") && e.message.contains("a1"), "{e}");
    }

    #[test]
    fn every_gain_must_be_positive() {
        for (from, to, field) in [
            ("k_r = 3.0", "k_r = 0.0", "controller.k_r"),
            ("gamma = 2.0", "gamma = -2.0", "controller.gamma"),
            ("k_c = 200.0", "k_c = 0.0", "controller.k_c"),
            ("tau_max = 0.2", "tau_max = 0.0", "controller.tau_max"),
            ("gain = 10.0", "gain = -10.0", "nn.gain"),
        ] {
            assert_names(&edit(from, to), field, "positive");
        }
    }

    #[test]
    fn sizes_that_would_exhaust_memory_are_named() {
        assert_names(&edit("tau_max = 0.2", "tau_max = 1e15"), "controller.tau_max", "window");
        assert_names(&edit("neurons = 9", "neurons = 100000000000"), "nn.neurons", "between 1 and");
        let e = error(&edit("substeps = 1 ", "substeps = 4000000000 "));
        assert!(e.field.starts_with("agents[") && e.field.ends_with(".delay"), "{e}");
        assert!(e.message.contains("history values"), "{e}");
    }

    #[test]
    fn horizon_needs_one_to_max_steps() {
        assert_names(&edit("horizon = 10.0", "horizon = 1e30"), "time.horizon", "limit");
        assert_names(&edit("horizon = 10.0", "horizon = 1e-10"), "time.horizon", "shorter than one control period");
    }

    #[test]
    fn distances_must_agree_with_the_shape() {
        let text = edit("leader = 1 #", "distances = [1.0, 1.0, 1.0, 1.0, 9.0]\nleader = 1 #");
        assert_names(&text, "formation.distances[4]", "disagrees with the shape");
        let text = edit("leader = 1 #", "distances = [1.0, 1.0, 1.0, 1.0]\nleader = 1 #");
        assert_names(&text, "formation.distances", "4 distances for 5 edges");
    }

    #[test]
    fn flexible_graph_names_an_edge_to_add() {
        let text = edit("edges = [[1, 2], [2, 3], [3, 4], [4, 1], [1, 3]]", "edges = [[1, 2], [2, 3], [3, 4], [4, 1]]");
        let e = error(&text);
        assert!(e.message.contains("add edge [1, 3]"), "{e}");
        assert!(!e.message.contains("a minimally rigid one has"), "said twice: {e}");
    }

    /// A 3-D scenario of double integrators with explicit edges and distances (no shape).
    fn three_d(edges: &str, distances: &str) -> String {
        let agents: String = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
            .iter()
            .map(|p| {
                format!(
                    "[[agents]]\np0 = [{}, {}, {}]\nv0 = [0.0, 0.0, 0.0]\nmodel = {{ kind = \"double_integrator\" }}\n",
                    p[0], p[1], p[2]
                )
            })
            .collect();
        let hex = include_str!("../../../scenarios/hexagon-double-integrator.toml");
        let head = &hex[..hex.find("[[agents]]").unwrap()];
        head.replacen("dim = 2", "dim = 3", 1)
            .replacen(
                "shape = { kind = \"polygon\", n = 6, side = 1.0 }",
                &format!("edges = {edges}\ndistances = {distances}"),
                1,
            )
            .replacen(
                "kind = \"circle\"\ncenter = [0.0, 0.0]\nradius = 0.5\nomega = 0.5",
                "kind = \"fixed\"\nposition = [0.0, 0.0, 0.0]",
                1,
            )
            + &agents
    }

    #[test]
    fn three_d_graph_without_shape_is_checked_for_rigidity() {
        let tetra = three_d("[[1, 2], [1, 3], [1, 4], [2, 3], [2, 4], [3, 4]]", "[1.0, 1.0, 1.0, 1.4, 1.4, 1.4]");
        Scenario::from_toml(&tetra, "tetra.toml").unwrap();
        let path = three_d("[[1, 2], [2, 3], [3, 4]]", "[1.0, 1.4, 1.4]");
        assert_names(&path, "formation.edges", "not rigid in 3-D");
    }

    #[test]
    fn nearly_coincident_neighbours_are_named() {
        assert_names(&edit("p0 = [-0.2, 0.0]", "p0 = [1e-13, 1.0]"), "agents[1].p0", "same position");
    }

    #[test]
    fn warnings_name_b_below_the_theorem_bound_and_missing_upsilon() {
        let s = Scenario::from_toml(PAPER, "paper.toml").unwrap();
        assert!(s.warnings().is_empty(), "{:?}", s.warnings());
        let s = Scenario::from_toml(&edit("b = 3.0", "b = 1.0"), "b.toml").unwrap();
        assert!(s.warnings().iter().any(|w| w.starts_with("controller.b = 1 is below")), "{:?}", s.warnings());
        let s = Scenario::from_toml(&edit("upsilon = [-2.4, 2.1]\n", ""), "u.toml").unwrap();
        assert!(s.warnings().iter().any(|w| w.starts_with("agents[0].upsilon")), "{:?}", s.warnings());
    }

    #[test]
    fn wrong_dimension_is_named() {
        assert_names(&edit("v0 = [1.0, -1.0]", "v0 = [1.0, -1.0, 0.0]"), "agents[2].v0", "3 components");
    }
}
