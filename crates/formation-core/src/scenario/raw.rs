//! The scenario file as written: serde types, unknown keys rejected in every
//! table (including beside a `kind` that has no fields).

use crate::controller::{ControlLaw, ControllerKind};
use crate::dde::Method;
use crate::delay_robust::RobustDesign;
use crate::leader::Target;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The scenario file as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawScenario {
    /// Human name; also the run id when `run` is absent (then it must be a
    /// valid [`RunId`](crate::run_id::RunId)).
    pub name: String,
    /// Run id used in Zenoh keys and result directories (defaults to `name`);
    /// validated by [`RunId::new`](crate::run_id::RunId::new).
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
    pub target: RawTarget,
    /// What to record.
    #[serde(default)]
    pub output: OutputSettings,
    /// Agents, in id order (the first is agent 1).
    pub agents: Vec<RawAgent>,
    /// `[network]`: latency, jitter and loss of the links between plant,
    /// leader and agents, run by the asynchronous engine
    /// ([`crate::network`]); absent, the run is lockstep.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub network: Option<RawNetwork>,
    /// `[[events]]`: agents removed and the shape changed at given steps
    /// ([`crate::events`]); none, the formation is fixed.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub events: Vec<RawEvent>,
}

/// One `[[events]]` table: at the start of step `step`, `kind` with its keys.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawEvent {
    /// The step at whose start the event applies (1..=K).
    pub step: u64,
    /// `remove`, `join`, `scale` or `shape`.
    pub kind: crate::events::EventKind,
    /// `remove`: the agent that leaves (1-based); `join`: the new agent's
    /// id, optional (it is always the next one: N + 1, N + 2, …).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub agent: Option<u32>,
    /// `remove` of the tracking agent: who tracks the target afterwards
    /// (default: the lowest id left).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracking: Option<u32>,
    /// `scale`: the factor on every desired distance.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub factor: Option<f64>,
    /// `shape`: the new desired shape, for every agent of the scenario.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shape: Option<ShapeSpec>,
    /// `remove`: the agent died without notice during step K − 1 (its
    /// control of that step is zero; `launch --on-loss continue` writes it).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub died: bool,
    /// `join`: the new agent's p_i at its first step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p0: Option<Vec<f64>>,
    /// `join`: the new agent's v_i at its first step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub v0: Option<Vec<f64>>,
    /// `join`: its plant model, as `agents[].model`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<ModelSpec>,
    /// `join`: its true state delay τ_i, s (default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delay: Option<f64>,
    /// `join`: the weights of its bound Υ_i, as `agents[].upsilon`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub upsilon: Option<Vec<f64>>,
    /// `join`: its point in the desired shape (the coordinates of
    /// `formation.shape`'s points).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position: Option<Vec<f64>>,
    /// `join`: its edges (1-based pairs, each with the new agent); default:
    /// to the d agents nearest to `position` in the desired shape.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub edges: Option<Vec<[u32; 2]>>,
}

impl RawEvent {
    /// An event of `kind` at `step` without its keys.
    pub fn new(step: u64, kind: crate::events::EventKind) -> Self {
        Self {
            step,
            kind,
            agent: None,
            tracking: None,
            factor: None,
            shape: None,
            died: false,
            p0: None,
            v0: None,
            model: None,
            delay: None,
            upsilon: None,
            position: None,
            edges: None,
        }
    }

    /// A live join's keys (`formation agent --join`: a TOML inline table,
    /// `{ p0 = [...], v0 = [...], model = {...}, position = [...] }`) as the
    /// `join` event's table text the plant takes, or what is wrong with it
    /// (the plant checks the keys as a scenario's).
    pub fn live_join(inline: &str) -> Result<String, String> {
        let doc: toml::Table =
            toml::from_str(&format!("join = {inline}")).map_err(|e| e.message().trim().to_string())?;
        let Some(toml::Value::Table(mut table)) = doc.get("join").cloned() else {
            return Err("give the new agent's keys as a TOML table: { p0 = [...], v0 = [...], ... }".into());
        };
        for key in ["step", "kind"] {
            if table.contains_key(key) {
                return Err(format!("`{key}` is the plant's to set (its next step, a join)"));
            }
        }
        table.insert("kind".into(), toml::Value::String("join".into()));
        toml::to_string(&table).map_err(|e| e.to_string())
    }

    /// One `[[events]]` table without `step` (an operator's live event,
    /// `formation event`: the plant's next step is its step), or what is
    /// wrong with it.
    pub fn parse_live(text: &str) -> Result<Self, String> {
        let mut table: toml::Table = toml::from_str(text).map_err(|e| format!("the event: {}", e.message().trim()))?;
        table.insert("step".into(), toml::Value::Integer(1));
        table.try_into().map_err(|e: toml::de::Error| format!("the event: {}", e.message().trim()))
    }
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
    /// `[controller.robust]`: the delay-robust variant.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robust: Option<RawRobust>,
}

fn yes() -> bool {
    true
}

/// `[controller.robust]`: the variant for communication delay
/// (`formation_core::delay_robust`); `enabled = true` alone runs it with the
/// defaults below.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawRobust {
    /// Run the variant (false: the paper's law, as without the table).
    pub enabled: bool,
    /// `predict` (default) or `bound`.
    #[serde(default)]
    pub design: RobustDesign,
    /// κ ≥ 1: the designed delay margin over the measured loop delay.
    #[serde(default = "two")]
    pub safety: f64,
    /// ḡ, upper bound of g_i's eigenvalues (Example 2: 2).
    #[serde(default = "two")]
    pub g_upper: f64,
    /// Disturbance observer time constant, s.
    #[serde(default = "observer_default")]
    pub observer: f64,
    /// Latency of the control back to the plant, s; default: the own state's measured age.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control_latency: Option<f64>,
}

fn observer_default() -> f64 {
    0.1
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

/// `[network]`: every link's latency (constant plus seeded jitter) and loss,
/// with optional per-link overrides in `[network.links.<link>]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawNetwork {
    /// Constant latency of every link, s.
    #[serde(default)]
    pub latency: f64,
    /// Jitter bound, s: each message's latency is `latency + jitter · U[0, 1)`.
    #[serde(default)]
    pub jitter: f64,
    /// Probability that a message is lost, in [0, 1).
    #[serde(default)]
    pub loss: f64,
    /// Seed of the links' draws (default: the scenario's `seed`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Per-link overrides, keyed by link name (`plant_state`,
    /// `neighbor_state`, `leader_broadcast`, `agent_control`).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub links: BTreeMap<String, RawLink>,
}

/// `[network.links.<link>]`: what differs from `[network]` on one link.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawLink {
    /// Constant latency, s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latency: Option<f64>,
    /// Jitter bound, s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub jitter: Option<f64>,
    /// Loss probability, in [0, 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss: Option<f64>,
    /// Seed of this link's draws.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

/// `[target]` as written: a `kind` and that kind's keys (the plain
/// [`Target`] is what the leader computes with and what travels).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum RawTarget {
    /// Example 2's target. (An empty struct variant, not a unit one, so
    /// that serde rejects keys such as `radius` written beside `kind = "paper"`.)
    Paper {},
    /// Uniform circular motion in the x-y plane.
    Circle {
        /// Centre.
        center: Vec<f64>,
        /// Radius in metres.
        radius: f64,
        /// Angular rate in rad/s.
        omega: f64,
        /// Phase at t = 0 in rad.
        #[serde(default)]
        phase: f64,
    },
    /// Straight line at constant velocity.
    Line {
        /// Position at t = 0.
        start: Vec<f64>,
        /// Constant velocity.
        velocity: Vec<f64>,
    },
    /// A fixed point.
    Fixed {
        /// The point.
        position: Vec<f64>,
    },
}

impl From<&RawTarget> for Target {
    fn from(t: &RawTarget) -> Self {
        match t.clone() {
            RawTarget::Paper {} => Target::Paper {},
            RawTarget::Circle { center, radius, omega, phase } => Target::Circle { center, radius, omega, phase },
            RawTarget::Line { start, velocity } => Target::Line { start, velocity },
            RawTarget::Fixed { position } => Target::Fixed { position },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::fixtures::{edit, error};
    use super::super::Scenario;

    #[test]
    fn unknown_keys_are_named() {
        let e = error(&edit("k_v = 15.0", "k_v = 15.0\nk_vv = 1.0"));
        assert!(e.field.starts_with("controller"), "{e}");
        assert!(e.message.contains("k_vv"), "{e}");
    }

    #[test]
    fn stray_keys_beside_fieldless_kinds_are_named() {
        let e = error(&edit("kind = \"paper\"           #", "radius = 1.0\nkind = \"paper\" #"));
        assert!(e.field.starts_with("target") && e.message.contains("radius"), "{e}");
        let hex = include_str!("../../../../scenarios/hexagon-double-integrator.toml");
        let text = hex.replacen("{ kind = \"double_integrator\" }", "{ kind = \"double_integrator\", a1 = 0.3 }", 1);
        let e = Scenario::from_toml(&text, "bad.toml").unwrap_err();
        assert!(e.field.starts_with("agents[0].model") && e.message.contains("a1"), "{e}");
    }
}
