//! Validation of a [`RawScenario`], one function per section, called in a
//! fixed order by [`Scenario::from_raw`]; and the warnings of a valid scenario.

use super::{
    err, ModelSpec, NnSettingsRaw, OutputSettings, RawAgent, RawController, RawRobust, RawScenario, RawTime, Scenario,
    ScenarioError, ShapeSpec,
};
use crate::controller::ControllerKind;
use crate::dde;
use crate::leader::Target;
use crate::rigidity::{self, Graph};
use crate::run_id::RunId;
use crate::shapes;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Most control steps a scenario may ask for (10⁶ s at Δ = 1 ms): a bound that
/// turns a typo such as `horizon = 1e30` into an error instead of an endless run.
pub const MAX_STEPS: u64 = 1_000_000_000;

/// Most samples of the `∫_{t−τ_M}^t Υ_i²` window (τ_M / Δ) per agent: 32 MiB.
pub const MAX_UPSILON_WINDOW: f64 = (1u64 << 22) as f64;

/// Most RBF neurons per agent.
pub const MAX_NEURONS: usize = 1 << 16;

/// Most agents a scenario may have (`[[agents]]`, and the `n` of its shape).
///
/// What bounds it is validation, done once by every process: at N = 10⁴ a 2-D
/// grid takes about 1 s to check (the pebble game, the Henneberg graph and
/// the sparse rank and σ_min of R̄, see [`crate::rigidity::sparse_rigidity`]),
/// and the engine then holds about 26 kB of delayed history per agent at the
/// paper's Δ and τ_M. Larger formations were neither measured nor tested.
pub const MAX_AGENTS: usize = 10_000;

/// Top level: `dim`, and the run id (`run`, or `name` when `run` is absent),
/// which is returned.
pub(super) fn top_level(f: &str, raw: &RawScenario) -> Result<RunId, ScenarioError> {
    let d = raw.dim;
    if d != 2 && d != 3 {
        return Err(err(f, "dim", format!("must be 2 or 3, got {d}")));
    }
    let run = match &raw.run {
        Some(run) => RunId::new(run.as_str()).map_err(|e| err(f, "run", e.to_string()))?,
        None => RunId::new(raw.name.as_str())
            .map_err(|e| err(f, "name", format!("{e} (`name` is used as the run id when `run` is absent)")))?,
    };
    Ok(run)
}

/// What `[time]` resolves to.
pub(super) struct Time {
    /// Number of control steps K.
    pub(super) steps: u64,
    /// Plant integration step Δ / substeps.
    pub(super) plant_step: f64,
}

/// `[time]`.
pub(super) fn time(f: &str, t: &RawTime) -> Result<Time, ScenarioError> {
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
    Ok(Time { steps, plant_step })
}

/// `[controller]`; `control_period` is `time.control_period` (already valid).
pub(super) fn controller(f: &str, c: &RawController, control_period: f64) -> Result<(), ScenarioError> {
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
    if c.tau_max / control_period > MAX_UPSILON_WINDOW {
        return Err(err(
            f,
            "controller.tau_max",
            format!(
                "{} s is {:e} control periods; the agent's Υ² window is limited to {MAX_UPSILON_WINDOW:e} samples",
                c.tau_max,
                c.tau_max / control_period
            ),
        ));
    }
    for (name, v) in [("controller.b", c.b), ("controller.dead_zone", c.dead_zone), ("controller.sign_eps", c.sign_eps)]
    {
        non_negative(f, name, v)?;
    }
    if let Some(r) = &c.robust {
        robust(f, r, c.g_lower)?;
    }
    Ok(())
}

/// `[controller.robust]`: checked even when `enabled = false`, so a table
/// switched off is a valid one to switch on.
fn robust(f: &str, r: &RawRobust, g_lower: f64) -> Result<(), ScenarioError> {
    finite(f, "controller.robust.safety", r.safety)?;
    if r.safety < 1.0 {
        return Err(err(
            f,
            "controller.robust.safety",
            format!("must be at least 1 (the margin over the measured loop delay), got {}", r.safety),
        ));
    }
    finite(f, "controller.robust.g_upper", r.g_upper)?;
    if r.g_upper < g_lower {
        return Err(err(
            f,
            "controller.robust.g_upper",
            format!("{} is below controller.g_lower = {g_lower}: the bounds of g_i's eigenvalues cross", r.g_upper),
        ));
    }
    positive(f, "controller.robust.observer", r.observer)?;
    if let Some(l) = r.control_latency {
        non_negative(f, "controller.robust.control_latency", l)?;
    }
    Ok(())
}

/// `[nn]`.
pub(super) fn nn(f: &str, nn: &NnSettingsRaw) -> Result<(), ScenarioError> {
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
    Ok(())
}

/// `[output]`.
pub(super) fn output(f: &str, output: &OutputSettings) -> Result<(), ScenarioError> {
    if output.record_every == 0 {
        return Err(err(f, "output.record_every", "must be at least 1"));
    }
    non_negative(f, "output.transient", output.transient)?;
    Ok(())
}

/// `[target]` in dimension `d`.
pub(super) fn target(file: &str, target: &Target, d: usize) -> Result<(), ScenarioError> {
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

/// `[[agents]]` in dimension `d`: initial states, delays against `c.tau_max`
/// and the plant step, Υ weights, models.
pub(super) fn agents(
    f: &str,
    agents: &[RawAgent],
    c: &RawController,
    plant_step: f64,
    d: usize,
) -> Result<(), ScenarioError> {
    let n = agents.len();
    if n < 2 {
        return Err(err(f, "agents", format!("a formation needs at least 2 agents, got {n}")));
    }
    if n > MAX_AGENTS {
        return Err(err(f, "agents", format!("{n} agents is more than the limit of {MAX_AGENTS}")));
    }
    for (i, a) in agents.iter().enumerate() {
        agent(f, &|field: &str| format!("agents[{i}].{field}"), a, c, plant_step, d)?;
    }
    Ok(())
}

/// One agent (of `[[agents]]`, or a `join` event's): `at` names its fields.
fn agent(
    f: &str,
    at: &dyn Fn(&str) -> String,
    a: &RawAgent,
    c: &RawController,
    plant_step: f64,
    d: usize,
) -> Result<(), ScenarioError> {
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
            format!("delay {} s is shorter than the plant step {} s; use 0 or at least one step", a.delay, plant_step),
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
                return Err(err(f, at("model.kind"), "the paper model is 2-D; set dim = 2 or use double_integrator"));
            }
            for (name, v) in [("a1", a1), ("b1", b1), ("c1", c1), ("c2", c2), ("d1", d1), ("d2", d2)] {
                finite(f, &at(&format!("model.{name}")), *v)?;
            }
        }
        ModelSpec::DoubleIntegrator {} => {}
    }
    Ok(())
}

/// What `[formation]` resolves to.
pub(super) struct Formation {
    pub(super) graph: Graph,
    pub(super) distances: Vec<f64>,
    pub(super) shape: Option<Vec<f64>>,
    pub(super) sigma_star: Option<f64>,
}

/// `[formation]`, against the (already valid) agents and controller: leader,
/// shape, edges, rigidity, distances, Method 2's need of a shape, and
/// neighbours that start on top of each other.
pub(super) fn formation(f: &str, raw: &RawScenario) -> Result<Formation, ScenarioError> {
    let d = raw.dim;
    let n = raw.agents.len();
    let leader = raw.formation.leader;
    if leader == 0 || leader as usize > n {
        return Err(err(f, "formation.leader", format!("agent {leader} does not exist (agents are 1..={n})")));
    }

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
    let sigma_star = rigid(f, &graph, shape.as_deref(), d)?;
    let distances = distances(f, raw.formation.distances.as_deref(), &graph, shape.as_deref(), d)?;
    if raw.controller.kind == ControllerKind::Displacement && shape.is_none() {
        return Err(err(f, "formation.shape", "Method 2 (controller.kind = \"displacement\") needs a desired shape"));
    }
    neighbours_apart(f, &raw.agents, &graph, &distances)?;
    Ok(Formation { graph, distances, shape, sigma_star })
}

/// Rigidity: the law needs an infinitesimally rigid framework (Theorem 2).
/// Returns σ* when a shape is given.
fn rigid(f: &str, graph: &Graph, shape: Option<&[f64]>, d: usize) -> Result<Option<f64>, ScenarioError> {
    let n = graph.n();
    match shape {
        Some(pos) => {
            let report =
                rigidity::rigidity_report(graph, pos, d).map_err(|e| err(f, "formation.shape", e.to_string()))?;
            if !report.infinitesimally_rigid {
                let why = report.diagnosis().unwrap_or_else(|| "not infinitesimally rigid".into());
                return Err(err(f, "formation.edges", why));
            }
            Ok(Some(report.sigma_min))
        }
        None if d == 2 => {
            let report = rigidity::pebble_game_2d(graph);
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
            Ok(None)
        }
        None => {
            // No combinatorial test in 3-D: the rank of R(p) at seeded
            // random (hence, with probability one, generic) positions.
            let mut rng = ChaCha8Rng::seed_from_u64(0x0f0a_7e5d);
            let generic: Vec<f64> = (0..n * d).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let rank =
                rigidity::framework_rank(graph, &generic, d).map_err(|e| err(f, "formation.edges", e.to_string()))?;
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
            Ok(None)
        }
    }
}

/// The desired distance of every edge: `given`, checked against the shape
/// when both are given, or measured on the shape.
fn distances(
    f: &str,
    given: Option<&[f64]>,
    graph: &Graph,
    shape: Option<&[f64]>,
    d: usize,
) -> Result<Vec<f64>, ScenarioError> {
    match (given, shape) {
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
                    shapes::distances_for(graph, pos, d).map_err(|e| err(f, "formation.shape", e.to_string()))?;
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
            Ok(ds.to_vec())
        }
        (None, Some(pos)) => shapes::distances_for(graph, pos, d).map_err(|e| err(f, "formation.shape", e.to_string())),
        (None, None) => Err(err(f, "formation.distances", "needed when no shape is given")),
    }
}

/// Neighbours must not start on top of each other: p_ij/‖p_ij‖ is undefined there.
fn neighbours_apart(f: &str, agents: &[RawAgent], graph: &Graph, distances: &[f64]) -> Result<(), ScenarioError> {
    for (k, &(i, j)) in graph.edges().iter().enumerate() {
        let pi = &agents[i].p0;
        let pj = &agents[j].p0;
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
    Ok(())
}

/// `[network]` (absent: `None`, the run is lockstep). Every link starts from
/// the section's `latency`, `jitter`, `loss` and `seed` (default: the
/// scenario's `seed`); `[network.links.<link>]` overrides them on one link.
/// Errors name the field: `network.loss`, `network.links.agent_control.latency`,
/// or `network.links.<name>` for a link that does not exist.
pub(super) fn network(
    f: &str,
    net: Option<&super::RawNetwork>,
    scenario_seed: u64,
) -> Result<Option<crate::network::NetworkSpec>, ScenarioError> {
    use crate::network::{Link, LinkSpec, NetworkSpec};
    let Some(net) = net else {
        return Ok(None);
    };
    let at = |prefix: String| {
        move |e: crate::network::LinkSpecError| err(f, format!("{prefix}.{}", e.field()), e.to_string())
    };
    let base = LinkSpec::new(net.latency, net.jitter, net.loss, net.seed.unwrap_or(scenario_seed))
        .map_err(at("network".to_string()))?;
    let mut spec = NetworkSpec::uniform(base);
    for (name, o) in &net.links {
        let prefix = format!("network.links.{name}");
        let Some(link) = Link::from_name(name) else {
            let names = Link::ALL.iter().map(|l| l.name()).collect::<Vec<_>>().join(", ");
            return Err(err(f, prefix, format!("no such link; the links are {names}")));
        };
        let one = LinkSpec::new(
            o.latency.unwrap_or(base.latency()),
            o.jitter.unwrap_or(base.jitter()),
            o.loss.unwrap_or(base.loss()),
            o.seed.unwrap_or(base.seed()),
        )
        .map_err(at(prefix))?;
        spec = spec.with_link(link, one);
    }
    Ok(Some(spec))
}

impl Scenario {
    /// What is valid but probably not meant, one sentence each naming the
    /// field; the CLI prints them (`check`) or logs them (every run).
    pub fn warnings(&self) -> Vec<String> {
        let mut out = Vec::new();
        let n = self.agent_count() as f64;
        let b = self.raw.controller.b;
        let need = (2.0 * n).sqrt() * self.target.accel_bound();
        if b < need {
            out.push(format!(
                "controller.b = {b} is below √(2N)·‖v̇_r‖∞ = {need:.4} (Theorem 2's condition on eq. 15-1): \
                 the convergence guarantee does not cover this target"
            ));
        }
        for (i, e) in self.raw.events.iter().enumerate().filter(|(_, e)| e.step > self.steps) {
            out.push(format!(
                "events[{i}].step = {} is after the horizon's last step {}: the event does not apply in this run",
                e.step, self.steps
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
}

/// `[[events]]`: each event's keys, then the whole sequence resolved into a
/// [`crate::events::Timeline`] (every epoch rigid, enough agents, the
/// tracking agent present). `None` without events.
pub(super) fn events(
    f: &str,
    raw: &RawScenario,
    formation: &Formation,
    steps: u64,
    plant_step: f64,
) -> Result<Option<Events>, ScenarioError> {
    use crate::events::{EventKind, EventSpec, JoinSpec};
    if raw.events.is_empty() {
        return Ok(None);
    }
    let d = raw.dim;
    let initial = raw.agents.len();
    let joins = raw.events.iter().filter(|e| e.kind == EventKind::Join).count();
    let n = initial + joins;
    if n > MAX_AGENTS {
        return Err(err(f, "events", format!("{n} agents with those who join is more than the limit of {MAX_AGENTS}")));
    }
    let Some(shape) = formation.shape.as_deref() else {
        return Err(err(
            f,
            "formation.shape",
            "[[events]] need a desired shape: a repair's new distances and every epoch's rigidity are taken on it",
        ));
    };
    let mut specs = Vec::with_capacity(raw.events.len());
    let mut joiners: Vec<(u64, RawAgent)> = Vec::new();
    let mut last = 0;
    for (k, ev) in raw.events.iter().enumerate() {
        let at = |key: &str| format!("events[{k}].{key}");
        if ev.step == 0 {
            return Err(err(
                f,
                at("step"),
                "an event applies at the start of a step from 1 on (step 0 is the initial formation)",
            ));
        }
        if ev.step < last {
            return Err(err(f, at("step"), format!("{} comes before the previous event's step {last}", ev.step)));
        }
        last = ev.step;
        let only = |given: bool, key: &str, owner: &str| {
            if given {
                Err(err(f, at(key), format!("`{key}` is a key of {owner} events, not of {}", ev.kind.name())))
            } else {
                Ok(())
            }
        };
        let need = |given: bool, key: &str| {
            if given {
                Ok(())
            } else {
                Err(err(f, at(key), format!("a {} event needs `{key}`", ev.kind.name())))
            }
        };
        let mut spec = EventSpec {
            step: ev.step,
            kind: ev.kind,
            agent: ev.agent,
            tracking: ev.tracking,
            factor: ev.factor,
            shape: None,
            died: ev.died,
            join: None,
        };
        if ev.kind != EventKind::Join {
            for (given, key) in [
                (ev.p0.is_some(), "p0"),
                (ev.v0.is_some(), "v0"),
                (ev.model.is_some(), "model"),
                (ev.delay.is_some(), "delay"),
                (ev.upsilon.is_some(), "upsilon"),
                (ev.position.is_some(), "position"),
                (ev.edges.is_some(), "edges"),
            ] {
                only(given, key, "join")?;
            }
        }
        match ev.kind {
            EventKind::Join => {
                only(ev.died, "died", "remove")?;
                only(ev.tracking.is_some(), "tracking", "remove")?;
                only(ev.factor.is_some(), "factor", "scale")?;
                only(ev.shape.is_some(), "shape", "shape")?;
                for (given, key) in [
                    (ev.p0.is_some(), "p0"),
                    (ev.v0.is_some(), "v0"),
                    (ev.model.is_some(), "model"),
                    (ev.position.is_some(), "position"),
                ] {
                    need(given, key)?;
                }
                let id = (initial + joiners.len() + 1) as u32;
                if let Some(a) = ev.agent.filter(|&a| a != id) {
                    return Err(err(
                        f,
                        at("agent"),
                        format!("the agent that joins here is agent {id} (agents join with the ids after the scenario's {initial}, in event order), not {a}"),
                    ));
                }
                let joiner = RawAgent {
                    p0: ev.p0.clone().expect("checked"),
                    v0: ev.v0.clone().expect("checked"),
                    delay: ev.delay.unwrap_or(0.0),
                    upsilon: ev.upsilon.clone(),
                    model: ev.model.clone().expect("checked"),
                };
                agent(f, &at, &joiner, &raw.controller, plant_step, d)?;
                let position = ev.position.clone().expect("checked");
                vector(f, &at("position"), &position, d)?;
                let edges = match &ev.edges {
                    None => None,
                    Some(given) => {
                        let mut out = Vec::with_capacity(given.len());
                        for (e, &[i, j]) in given.iter().enumerate() {
                            let field = at(&format!("edges[{e}]"));
                            if i != id && j != id {
                                return Err(err(f, field, format!("each edge of a join has the new agent, {id}")));
                            }
                            let other = if i == id { j } else { i };
                            if other == 0 || other >= id {
                                return Err(err(
                                    f,
                                    field,
                                    format!("agent {other} is not one to attach agent {id} to (agents 1..={})", id - 1),
                                ));
                            }
                            if given[..e].iter().any(|&[a, b]| a.min(b) == other.min(id) && a.max(b) == other.max(id)) {
                                return Err(err(f, field, format!("edge ({}, {id}) is given twice", other)));
                            }
                            out.push((other as usize - 1, id as usize - 1));
                        }
                        Some(out)
                    }
                };
                spec.agent = Some(id);
                spec.join = Some(JoinSpec {
                    p0: joiner.p0.clone(),
                    v0: joiner.v0.clone(),
                    model: joiner.model.clone(),
                    delay: ev.delay,
                    upsilon: ev.upsilon.clone(),
                    position,
                    edges,
                });
                joiners.push((ev.step, joiner));
            }
            EventKind::Remove => {
                need(ev.agent.is_some(), "agent")?;
                only(ev.factor.is_some(), "factor", "scale")?;
                only(ev.shape.is_some(), "shape", "shape")?;
            }
            EventKind::Scale => {
                need(ev.factor.is_some(), "factor")?;
                only(ev.agent.is_some(), "agent", "remove")?;
                only(ev.died, "died", "remove")?;
                only(ev.tracking.is_some(), "tracking", "remove")?;
                only(ev.shape.is_some(), "shape", "shape")?;
                positive(f, &at("factor"), ev.factor.unwrap_or(0.0))?;
            }
            EventKind::Shape => {
                need(ev.shape.is_some(), "shape")?;
                only(ev.agent.is_some(), "agent", "remove")?;
                only(ev.died, "died", "remove")?;
                only(ev.tracking.is_some(), "tracking", "remove")?;
                only(ev.factor.is_some(), "factor", "scale")?;
                let spec_shape = ev.shape.as_ref().expect("checked");
                let built = build_shape(f, spec_shape, d, n).map_err(|mut e| {
                    e.field = e.field.replacen("formation.shape", &at("shape"), 1);
                    e
                })?;
                spec.shape = Some(built);
            }
        }
        specs.push(spec);
    }
    // The agents who join are in the graph from the start, isolated and
    // absent until their event; their point in the shape is their join's.
    let graph = if joiners.is_empty() {
        formation.graph.clone()
    } else {
        Graph::new(n, formation.graph.edges().to_vec()).map_err(|e| err(f, "events", e.to_string()))?
    };
    let mut shape = shape.to_vec();
    for spec in &specs {
        if let Some(j) = &spec.join {
            shape.extend_from_slice(&j.position);
        }
    }
    let resolve = |specs: &[EventSpec]| {
        crate::events::resolve(&graph, &formation.distances, &shape, d, raw.formation.leader, initial, specs).map_err(
            |e| {
                let field = match e.field {
                    "" => format!("events[{}]", e.index),
                    key => format!("events[{}].{key}", e.index),
                };
                err(f, field, e.message)
            },
        )
    };
    // The whole sequence is checked; the run applies the events up to its
    // horizon (a shortened horizon, `--set time.horizon=…`, runs the start).
    let all = resolve(&specs)?;
    // A death during the last step K is written as a removal at K + 1: its
    // zero control of step K is part of the run.
    // An agent whose join comes after the horizon stays in the scenario,
    // absent for the whole run (a shortened run keeps the full run's ids
    // and columns).
    let within = specs.iter().take_while(|e| e.step <= steps || (e.died && e.step == steps + 1)).count();
    let timeline = match within {
        0 if joiners.is_empty() => return Ok(None),
        k if k == specs.len() => all,
        k => resolve(&specs[..k])?,
    };
    Ok(Some(Events { timeline, joiners: joiners.into_iter().map(|(_, a)| a).collect(), graph, shape }))
}

/// What `[[events]]` resolve to.
pub(super) struct Events {
    pub(super) timeline: crate::events::Timeline,
    /// The agents the `join` events add, in id order (after the file's).
    pub(super) joiners: Vec<RawAgent>,
    /// The formation graph over every agent, those who join isolated.
    pub(super) graph: Graph,
    /// The desired shape over every agent, those who join at their point.
    pub(super) shape: Vec<f64>,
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
            if *m > MAX_AGENTS {
                return Err(err(
                    file,
                    "formation.shape.n",
                    format!("a polygon of {m} vertices is more than the limit of {MAX_AGENTS} agents"),
                ));
            }
            if *m != n {
                return Err(count_mismatch(*m));
            }
            shapes::regular_polygon(*m, *side).map_err(|e| err(file, "formation.shape", e.to_string()))
        }
        ShapeSpec::Grid { rows, cols, spacing } => {
            need_2d("grid")?;
            positive(file, "formation.shape.spacing", *spacing)?;
            let count = rows.checked_mul(*cols).filter(|&c| c <= MAX_AGENTS).ok_or_else(|| {
                err(
                    file,
                    "formation.shape",
                    format!("a grid of {rows} × {cols} vertices is more than the limit of {MAX_AGENTS} agents"),
                )
            })?;
            if count != n {
                return Err(count_mismatch(count));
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
    use super::super::fixtures::{assert_names, edit, error, PAPER};
    use super::*;

    #[test]
    fn bad_events_are_named_with_their_index_and_key() {
        let with = |events: &str| format!("{PAPER}\n{events}");
        let remove = |step: u64, agent: u32| format!("[[events]]\nstep = {step}\nkind = \"remove\"\nagent = {agent}\n");
        assert_names(&with(&remove(0, 3)), "events[0].step", "step 0 is the initial formation");
        assert_names(&with(&remove(10, 9)), "events[0].agent", "does not exist");
        assert_names(&with(&format!("{}{}", remove(10, 3), remove(5, 2))), "events[1].step", "before");
        assert_names(&with(&format!("{}{}", remove(10, 2), remove(20, 3))), "events[1].agent", "leaves 2 agents");
        assert_names(&with("[[events]]\nstep = 5\nkind = \"scale\"\n"), "events[0].factor", "needs `factor`");
        assert_names(
            &with("[[events]]\nstep = 5\nkind = \"remove\"\nagent = 2\nfactor = 2.0\n"),
            "events[0].factor",
            "scale events",
        );
        assert_names(&with("[[events]]\nstep = 5\nkind = \"scale\"\nfactor = -1.0\n"), "events[0].factor", "positive");
        assert_names(
            &with("[[events]]\nstep = 5\nkind = \"scale\"\nfactor = 2.0\ndied = true\n"),
            "events[0].died",
            "remove events",
        );
        let e = error(&with("[[events]]\nstep = 5\nkind = \"split\"\n"));
        assert!(e.field.starts_with("events[0]") && e.message.contains("remove"), "{e}");
        let square = "[[events]]\nstep = 5\nkind = \"shape\"\nshape = { kind = \"square\", side = -1.0 }\n";
        assert_names(&with(square), "events[0].shape.side", "positive");
        let no_shape =
            edit("shape = { kind = \"square\", side = 1.0 }", "distances = [1.0, 1.0, 1.0, 1.0, 1.4142135623730951]");
        assert_names(&format!("{no_shape}\n{}", remove(10, 3)), "formation.shape", "need a desired shape");
        // After the horizon: checked, warned about, not applied.
        let late = Scenario::from_toml(&with(&remove(20000, 3)), "late.toml").unwrap();
        assert!(late.timeline.is_none());
        assert!(late.warnings().iter().any(|w| w.contains("events[0].step = 20000")), "{:?}", late.warnings());
        // A death during the last step is an event one step after it: its
        // zero control is part of the run.
        let last = Scenario::from_toml(&with(&format!("{}died = true\n", remove(10001, 3))), "last.toml").unwrap();
        assert_eq!(last.removals()[0].silent_from, 10000);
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
        let hex = include_str!("../../../../scenarios/hexagon-double-integrator.toml");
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

    const NAME: &str = "name = \"paper-example2\"\n";

    #[test]
    fn invalid_run_ids_are_named_with_the_run_id_rule() {
        for bad in ["..", ".", "a/b", "@x", "", "my run", "a*"] {
            let text = edit(NAME, &format!("{NAME}run = {bad:?}\n"));
            let want = RunId::new(bad).unwrap_err().to_string();
            assert_names(&text, "run", &want);
            assert_eq!(error(&text).message, want);
        }
    }

    #[test]
    fn name_used_as_the_run_id_must_be_a_valid_run_id() {
        for bad in ["my run", "..", "@x", "a/b", ""] {
            let text = edit(NAME, &format!("name = {bad:?}\n"));
            let want = RunId::new(bad).unwrap_err().to_string();
            assert_names(&text, "name", &want);
            assert_names(&text, "name", "used as the run id when `run` is absent");
        }
        // With a valid `run`, `name` is only a human name.
        let s = Scenario::from_toml(&edit(NAME, "name = \"my run\"\nrun = \"my-run\"\n"), "ok.toml").unwrap();
        assert_eq!(s.run.as_str(), "my-run");
        assert_eq!(s.raw.name, "my run");
    }

    #[test]
    fn valid_run_ids_are_accepted() {
        for good in ["a", "run-1", "2025.01.02_x", "...", "-", "A_Z-0.9"] {
            let s = Scenario::from_toml(&edit(NAME, &format!("{NAME}run = {good:?}\n")), "ok.toml").unwrap();
            assert_eq!(s.run.as_str(), good);
            let s = Scenario::from_toml(&edit(NAME, &format!("name = {good:?}\n")), "ok.toml").unwrap();
            assert_eq!(s.run.as_str(), good);
            assert_eq!(s.raw.run, None);
        }
        let s = Scenario::from_toml(PAPER, "paper.toml").unwrap();
        assert_eq!(s.run.as_str(), "paper-example2");
    }

    #[test]
    fn agent_counts_above_the_limit_are_named() {
        let starts: Vec<[f64; 2]> = (0..=MAX_AGENTS).map(|k| [k as f64, 0.0]).collect();
        let shape = format!("{{ kind = \"polygon\", n = {}, side = 1.0 }}", MAX_AGENTS + 1);
        let text = crate::synthetic::double_integrators("big", &shape, &starts, 0.001);
        assert_names(&text, "agents", &format!("{} agents is more than the limit of {MAX_AGENTS}", MAX_AGENTS + 1));
        let square = "shape = { kind = \"square\", side = 1.0 }";
        let big_polygon = "shape = { kind = \"polygon\", n = 20000, side = 1.0 }";
        assert_names(
            &edit(square, big_polygon),
            "formation.shape.n",
            "polygon of 20000 vertices is more than the limit",
        );
        let big_grid = "shape = { kind = \"grid\", rows = 200, cols = 100, spacing = 1.0 }";
        assert_names(&edit(square, big_grid), "formation.shape", "grid of 200 × 100 vertices is more than the limit");
        let huge_grid = "shape = { kind = \"grid\", rows = 4294967296, cols = 4294967296, spacing = 1.0 }";
        assert_names(&edit(square, huge_grid), "formation.shape", "more than the limit of 10000 agents");
    }

    #[test]
    fn large_formations_are_checked_without_the_dense_svd() {
        // 20 × 20 = 400 agents, above the dense limit: σ* from the sparse
        // path, against one dense SVD of the same framework.
        let starts: Vec<[f64; 2]> =
            (0..400).map(|k| [(k % 20) as f64 + 0.03 * (k as f64).sin(), (k / 20) as f64]).collect();
        let shape = r#"{ kind = "grid", rows = 20, cols = 20, spacing = 1.0 }"#;
        let s = Scenario::from_toml(&crate::synthetic::double_integrators("g", shape, &starts, 0.01), "g").unwrap();
        assert!(s.agent_count() > rigidity::DENSE_MAX_AGENTS);
        let (dense, _) = rigidity::sigma_min_max(&s.graph, s.shape.as_deref().unwrap(), 2).unwrap();
        let sparse = s.sigma_star.unwrap();
        assert!((sparse - dense).abs() <= 1e-10 * dense, "{sparse} vs {dense}");
        // Without one edge the same formation is flexible, named as such.
        let mut raw = s.raw.clone();
        let edges: Vec<[u32; 2]> = s.graph.edges()[1..].iter().map(|&(i, j)| [i as u32 + 1, j as u32 + 1]).collect();
        raw.formation.edges = Some(edges);
        let e = Scenario::from_raw(raw, "g").unwrap_err();
        assert_eq!(e.field, "formation.edges");
        assert!(e.message.contains("graph is flexible: 796 independent edges, needs 797"), "{e}");
    }

    #[test]
    fn invalid_dim_is_reported_before_the_run_id() {
        let text = edit("dim = 2", "dim = 4").replacen(NAME, "name = \"..\"\n", 1);
        assert_names(&text, "dim", "must be 2 or 3");
    }

    #[test]
    fn robust_settings_out_of_range_are_refused_naming_the_key() {
        let with = |table: &str| edit("[nn]", &format!("[controller.robust]\n{table}\n\n[nn]"));
        assert_names(&with("enabled = true\nsafety = 0.5"), "controller.robust.safety", "at least 1");
        assert_names(&with("enabled = true\ng_upper = 0.25"), "controller.robust.g_upper", "below controller.g_lower");
        assert_names(&with("enabled = true\nobserver = 0.0"), "controller.robust.observer", "");
        assert_names(&with("enabled = true\ncontrol_latency = -1.0"), "controller.robust.control_latency", "");
        // Checked when switched off too: switching it on must not reveal an error.
        assert_names(&with("enabled = false\nsafety = 0.5"), "controller.robust.safety", "at least 1");
        let e = error(&with("enabled = true\ndesign = \"smith\""));
        assert!(e.to_string().contains("smith"), "{e}");
        let s = Scenario::from_toml(&with("enabled = true"), "ok.toml").unwrap();
        let r = s.gains().robust.expect("enabled = true alone runs the variant");
        assert_eq!((r.safety, r.g_upper, r.observer, r.control_latency), (2.0, 2.0, 0.1, None));
        let off = Scenario::from_toml(&with("enabled = false"), "ok.toml").unwrap();
        assert_eq!(off.gains(), Scenario::from_toml(super::super::fixtures::PAPER, "ok.toml").unwrap().gains());
    }
}
