//! `summary.json`: written from a [`SummaryFile`] by [`write_summary`], read
//! back as an owned [`RunSummary`] by [`read_summary`].
//!
//! Reading is forward compatible: fields a newer writer adds are ignored, and
//! the fields that are optional in the file (`label`, `failure`,
//! `dropped_messages`, and the metrics that may be `null`) read as `None` when
//! missing. Every other field [`SummaryFile`] writes is required. The writer
//! prints NaN and ±∞ as `null`; a plain float field (e.g. `metrics.final_ade`)
//! reads `null` back as NaN.

use crate::{OutputError, SUMMARY_FILE};
use formation_core::metrics::{OptF64, Summary};
use formation_core::scenario::Scenario;
use serde::{Deserialize, Deserializer, Serialize};
use std::path::Path;

/// Wall-clock figures of a run; not part of the deterministic results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Performance {
    /// Wall time of the stepping loop, seconds.
    #[serde(deserialize_with = "nan_if_null")]
    pub wall_seconds: f64,
    /// Control steps per wall second.
    #[serde(deserialize_with = "nan_if_null")]
    pub steps_per_second: f64,
    /// How the run was executed: "sim" (in-process), "launch" (processes over
    /// Zenoh) or "compare" (a row of `formation compare`, in-process).
    pub engine: String,
}

/// Counts of messages a process did not use, by verdict: the protocol's own
/// type (`summary.json`'s `dropped_messages`).
pub use formation_core::protocol::DropCounters;

/// `summary.json`'s `integrity`: "clean", or "compromised" when the plant
/// saw messages that only a forger sends (conflicting copies, messages for
/// another step, ids that disagree with their key, senders the run does not
/// have, impostor sessions). Their counts are in `dropped_messages`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Integrity {
    /// "clean" or "compromised".
    pub status: String,
    /// Forged messages seen ([`DropCounters::compromising`]).
    pub forged: u64,
    /// Keys they came on (the first few).
    pub keys: Vec<String>,
}

impl Integrity {
    /// The integrity of a run whose plant counted `counts`, forgeries seen on `keys`.
    pub fn of(counts: &DropCounters, keys: Vec<String>) -> Self {
        let forged = counts.compromising();
        let status = if forged == 0 { "clean" } else { "compromised" };
        Self { status: status.into(), forged, keys }
    }

    /// No forged message was seen.
    pub fn is_clean(&self) -> bool {
        self.forged == 0
    }
}

/// The controller settings of a run, as spelled in the scenario file.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunSettings {
    /// `distance` (Method 1) or `displacement` (Method 2).
    pub kind: &'static str,
    /// `proof` or `printed`.
    pub law: &'static str,
    /// ε of tanh(s/ε); 0 = exact sgn.
    pub sign_eps: f64,
    /// Υ_i delay-compensation terms on.
    pub delay_compensation: bool,
    /// RBF tuning on.
    pub nn_enabled: bool,
    /// The delay-robust variant's design (`[controller.robust]`), absent for the paper's law.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub robust: Option<&'static str>,
}

impl RunSettings {
    /// The settings of `scenario`.
    pub fn of(scenario: &Scenario) -> Self {
        use formation_core::controller::{ControlLaw, ControllerKind};
        let c = &scenario.raw.controller;
        Self {
            kind: match c.kind {
                ControllerKind::Distance => "distance",
                ControllerKind::Displacement => "displacement",
            },
            law: match c.law {
                ControlLaw::Proof => "proof",
                ControlLaw::Printed => "printed",
            },
            sign_eps: c.sign_eps,
            delay_compensation: c.delay_compensation,
            nn_enabled: scenario.raw.nn.enabled,
            robust: scenario.gains().robust.map(|r| r.design.name()),
        }
    }
}

/// `summary.json`, the same shape for `sim`, `launch`, `compare` and `sweep`
/// run directories.
#[derive(Debug, Clone, Serialize)]
pub struct SummaryFile<'a> {
    /// Scenario name.
    pub scenario: &'a str,
    /// Run id.
    pub run: &'a str,
    /// Name of the variant (e.g. `method-1-distance` in `compare`), the legend label of `plot`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub label: Option<&'a str>,
    /// 1-based id of the agent that tracks the target (p_r = p_leader + e_r).
    pub leader: u32,
    /// Agents.
    pub agents: usize,
    /// Edges.
    pub edges: usize,
    /// Control period, s.
    pub control_period: f64,
    /// Controller settings.
    pub controller: RunSettings,
    /// Metrics.
    pub metrics: &'a Summary,
    /// Wall-clock figures.
    pub performance: Performance,
    /// Present when the run stopped early: what happened.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub failure: Option<String>,
    /// Wire messages the plant dropped (distributed runs only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dropped_messages: Option<DropCounters>,
    /// Whether the run's inputs were tampered with (distributed runs only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub integrity: Option<Integrity>,
    /// Times each process was restarted and rejoined (runs whose plant holds
    /// the step for a lost process: `launch --restart`, `plant --on-loss wait`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub restarts: Option<std::collections::BTreeMap<String, u64>>,
    /// How a `--clock realtime` run kept time and how old its inputs were.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub realtime: Option<Realtime>,
    /// The scenario's `[[events]]` the run applied, in order, with what the
    /// plant derived (`edges_added`, `edges_removed`, a `tracking`
    /// handover); absent without events.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub events: Option<Vec<formation_core::events::AppliedEvent>>,
}

/// `summary.json`'s `realtime` object: how a `--clock realtime` run kept
/// time, and how old the inputs were that its processes acted on
/// (docs/output.md, docs/realtime.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Realtime {
    /// The control period Δ, s: one tick.
    pub control_period: f64,
    /// Ticks done (steps recorded).
    pub ticks: u64,
    /// Ticks that started more than [`Realtime::late_limit`] after their instant.
    pub ticks_late: u64,
    /// The lateness counted in `ticks_late`, s.
    pub late_limit: f64,
    /// Ticks that started more than one control period late (the plant fell
    /// behind the wall clock and caught up).
    pub ticks_overrun: u64,
    /// The share of ticks allowed to overrun (`--overrun-limit`; 0.01 by
    /// default). Summaries written before it existed read as the default.
    #[serde(default = "default_overrun_limit")]
    pub overrun_limit: f64,
    /// Whether the machine held the control period: at most `overrun_limit`
    /// of the ticks overran. A run that did not hold it fails (its results
    /// are not those of a real-time system).
    pub schedule_held: bool,
    /// How late the ticks started, s.
    pub tick_lateness: Quantiles,
    /// Input ages at use, s: from publication to use, on the sender's and the
    /// receiver's wall clocks. `states`: the plant's batch when an agent
    /// computed a control; `broadcast`: the leader's broadcast then;
    /// `control`: an agent's control when the plant's tick first applied it.
    pub input_age: InputAges,
    /// Control periods from a state sampled to the control computed from it
    /// taking effect, over every tick and agent with a control.
    pub loop_periods: Quantiles,
    /// Per agent (index i is agent i + 1): ticks, after its first control, at
    /// which no newer control had arrived than at the tick before.
    pub controls_missed: Vec<u64>,
    /// Per agent: ticks at which the plant held u_i = 0 (no control yet).
    pub zero_control: Vec<u64>,
    /// The `[network]` impairment the plant injected on the controls it
    /// received (`None` without `[network]`; the other processes log theirs).
    #[serde(default)]
    pub injected: Option<Injected>,
    /// Per agent (index i is agent i + 1): the ages of its own inputs, so
    /// that a late link is found by agent and by input.
    #[serde(default)]
    pub input_age_by_agent: Vec<InputAges>,
    /// The input whose ages had the largest p99: who was late, when the
    /// plant's own ticks were not (`None` before any input was used).
    #[serde(default)]
    pub slowest_input: Option<SlowestInput>,
    /// The share of the machine's CPU time, over the ticking, that the
    /// hypervisor ran something else while its CPUs were ready (Linux's
    /// steal, /proc/stat): a late tick on a virtual machine with steal is
    /// the host's. `None` where unknown.
    #[serde(default)]
    pub cpu_steal: Option<f64>,
    /// How the plant's tick thread ran (`--rt-priority`, `--cpu`, `--spin`,
    /// as applied: a plant that cannot apply them refuses to start).
    #[serde(default)]
    pub tick_thread: TickScheduling,
}

/// How a real-time plant's tick thread was scheduled; `None`: as the OS
/// schedules any thread.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TickScheduling {
    /// Its SCHED_FIFO priority.
    pub rt_priority: Option<u8>,
    /// The CPU it was pinned to.
    pub cpu: Option<usize>,
    /// How long before each tick it spun instead of sleeping, µs.
    pub spin_us: Option<u64>,
}

/// The slowest input of a real-time run: which agent, which link, how old.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SlowestInput {
    /// The agent, 1-based.
    pub agent: u32,
    /// `states` (the plant's batch, at the agent), `broadcast` (the
    /// leader's, at the agent) or `control` (the agent's, at the plant).
    pub input: String,
    /// Its ages' 99th percentile, s.
    pub p99: f64,
}

impl SlowestInput {
    /// The input with the largest p99 age over `by_agent`.
    pub fn of(by_agent: &[InputAges]) -> Option<Self> {
        let mut slowest: Option<Self> = None;
        for (agent, ages) in (1..).zip(by_agent) {
            for (input, q) in [("states", &ages.states), ("broadcast", &ages.broadcast), ("control", &ages.control)] {
                if let Some(p99) = q.p99.filter(|p| slowest.as_ref().is_none_or(|s| *p > s.p99)) {
                    slowest = Some(Self { agent, input: input.to_string(), p99 });
                }
            }
        }
        slowest
    }
}

impl std::fmt::Display for SlowestInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let what = match self.input.as_str() {
            "states" => "the plant's states at agent",
            "broadcast" => "the leader's broadcast at agent",
            _ => "the control of agent",
        };
        write!(f, "{what} {} (p99 {:.3} ms from publication to use)", self.agent, self.p99 * 1e3)
    }
}

/// The share of ticks a real-time run may overrun unless `--overrun-limit`
/// says otherwise: 1 %.
pub const DEFAULT_OVERRUN_LIMIT: f64 = 0.01;

fn default_overrun_limit() -> f64 {
    DEFAULT_OVERRUN_LIMIT
}

/// Input ages of a real-time run, s.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputAges {
    /// The plant's states, at the agents.
    pub states: Quantiles,
    /// The leader's broadcast, at the agents.
    pub broadcast: Quantiles,
    /// The agents' controls, at the plant.
    pub control: Quantiles,
}

/// Order statistics of a sample (`null` fields when it is empty).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Quantiles {
    /// Values counted.
    pub count: u64,
    /// Median.
    pub p50: Option<f64>,
    /// 99th percentile.
    pub p99: Option<f64>,
    /// Largest.
    pub max: Option<f64>,
    /// Mean.
    pub mean: Option<f64>,
}

impl Quantiles {
    /// The statistics of `values` (sorted here; NaN is ignored). The
    /// q-quantile is the smallest value with at least q of the values at or
    /// below it.
    pub fn of(values: &mut [f64]) -> Self {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| !x.is_nan()).collect();
        v.sort_by(f64::total_cmp);
        let n = v.len();
        let q = |q: f64| (n > 0).then(|| v[((q * n as f64).ceil() as usize).clamp(1, n) - 1]);
        Self {
            count: n as u64,
            p50: q(0.5),
            p99: q(0.99),
            max: v.last().copied(),
            mean: (n > 0).then(|| v.iter().sum::<f64>() / n as f64),
        }
    }
}

/// What a process injected of its `[network]` links: messages seen, dropped
/// and delayed.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Injected {
    /// Messages of the modelled link that arrived.
    pub arrived: u64,
    /// Dropped by the loss draw.
    pub dropped: u64,
    /// Held back by a positive latency draw.
    pub delayed: u64,
}

impl<'a> SummaryFile<'a> {
    /// The summary of a run of `scenario` executed by `engine` ("sim", "launch",
    /// "compare") that took `wall_seconds`.
    pub fn new(scenario: &'a Scenario, metrics: &'a Summary, engine: &str, wall_seconds: f64) -> Self {
        Self {
            scenario: &scenario.raw.name,
            run: scenario.run.as_str(),
            label: None,
            leader: scenario.leader_agent(),
            agents: scenario.agent_count(),
            edges: scenario.graph.edge_count(),
            control_period: scenario.control_period(),
            controller: RunSettings::of(scenario),
            metrics,
            performance: Performance {
                wall_seconds,
                steps_per_second: metrics.steps as f64 / wall_seconds.max(1e-12),
                engine: engine.to_string(),
            },
            failure: None,
            dropped_messages: None,
            integrity: None,
            restarts: None,
            realtime: None,
            // Applied: at the start of a step that was recorded.
            events: scenario
                .timeline
                .as_ref()
                .map(|t| t.applied().into_iter().filter(|e| e.step < metrics.steps).collect()),
        }
    }
}

/// Writes `dir/summary.json`.
pub fn write_summary(dir: &Path, summary: &SummaryFile<'_>) -> Result<(), OutputError> {
    let path = dir.join(SUMMARY_FILE);
    let text = serde_json::to_string_pretty(summary).expect("summary is plain data");
    std::fs::write(&path, text + "\n").map_err(|cause| OutputError::Io { path, cause })
}

/// The controller settings of a run as read back from `summary.json` (the
/// owned form of [`RunSettings`]). `kind` and `law` stay strings, so a value a
/// newer writer adds still reads.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct ControllerSettings {
    /// `distance` (Method 1) or `displacement` (Method 2).
    pub kind: String,
    /// `proof` or `printed`.
    pub law: String,
    /// ε of tanh(s/ε); 0 = exact sgn.
    #[serde(deserialize_with = "nan_if_null")]
    pub sign_eps: f64,
    /// Υ_i delay-compensation terms on.
    pub delay_compensation: bool,
    /// RBF tuning on.
    pub nn_enabled: bool,
}

impl From<&RunSettings> for ControllerSettings {
    fn from(s: &RunSettings) -> Self {
        Self {
            kind: s.kind.to_string(),
            law: s.law.to_string(),
            sign_eps: s.sign_eps,
            delay_compensation: s.delay_compensation,
            nn_enabled: s.nn_enabled,
        }
    }
}

/// `summary.json` read back: the fields of [`SummaryFile`], owned.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct RunSummary {
    /// Scenario name.
    pub scenario: String,
    /// Run id.
    pub run: String,
    /// Name of the variant (written by `compare`); `None` when absent.
    #[serde(default)]
    pub label: Option<String>,
    /// 1-based id of the agent that tracks the target.
    pub leader: u32,
    /// Agents.
    pub agents: usize,
    /// Edges.
    pub edges: usize,
    /// Control period, s.
    #[serde(deserialize_with = "nan_if_null")]
    pub control_period: f64,
    /// Controller settings.
    pub controller: ControllerSettings,
    /// Metrics (a `null` plain float reads as NaN; see the module docs).
    #[serde(deserialize_with = "metrics")]
    pub metrics: Summary,
    /// Wall-clock figures.
    pub performance: Performance,
    /// Present when the run stopped early: what happened.
    #[serde(default)]
    pub failure: Option<String>,
    /// Wire messages the plant dropped (distributed runs only).
    #[serde(default)]
    pub dropped_messages: Option<DropCounters>,
    /// Whether the run's inputs were tampered with.
    #[serde(default)]
    pub integrity: Option<Integrity>,
    /// Restarts per process.
    #[serde(default)]
    pub restarts: Option<std::collections::BTreeMap<String, u64>>,
    /// A real-time run's clock and input ages.
    #[serde(default)]
    pub realtime: Option<Realtime>,
    /// The scenario events applied.
    #[serde(default)]
    pub events: Option<Vec<formation_core::events::AppliedEvent>>,
}

/// Reads `dir/summary.json`: `Ok(None)` when the file does not exist; an error
/// naming the file (and the line and column, or the missing field) when it
/// cannot be read, is not JSON or does not have the shape [`write_summary`] writes.
pub fn read_summary(dir: &Path) -> Result<Option<RunSummary>, OutputError> {
    let path = dir.join(SUMMARY_FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(cause) => return Err(OutputError::Io { path, cause }),
    };
    parse(&text).map(Some).map_err(|message| OutputError::Parse { path, message })
}

fn parse(text: &str) -> Result<RunSummary, String> {
    serde_json::from_str(text).map_err(|e| {
        if e.is_data() {
            format!("not a summary.json: {e}")
        } else {
            format!("not JSON: {e}")
        }
    })
}

/// A float the writer may have printed as `null` (NaN or ±∞): `null` is NaN.
fn nan_if_null<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// `metrics` as written from a [`Summary`]: optional values default to `None`,
/// plain floats read `null` as NaN, every other field is required.
fn metrics<'de, D: Deserializer<'de>>(d: D) -> Result<Summary, D::Error> {
    #[derive(Deserialize)]
    struct Metrics {
        steps: u64,
        #[serde(deserialize_with = "nan_if_null")]
        t_final: f64,
        #[serde(deserialize_with = "nan_if_null")]
        final_ade: f64,
        #[serde(deserialize_with = "nan_if_null")]
        final_e_r: f64,
        #[serde(deserialize_with = "nan_if_null")]
        final_sigma_min: f64,
        #[serde(default)]
        sigma_star: Option<f64>,
        #[serde(default)]
        final_sigma_error: Option<f64>,
        #[serde(deserialize_with = "nan_if_null")]
        transient: f64,
        steps_after_transient: u64,
        #[serde(default)]
        mean_ade_after_transient: Option<f64>,
        #[serde(default)]
        max_ade_after_transient: Option<f64>,
        #[serde(default)]
        max_e_r_after_transient: Option<f64>,
        #[serde(default)]
        max_sigma_error_after_transient: Option<f64>,
        #[serde(default)]
        first_time_ade_0_01: Option<f64>,
        #[serde(default)]
        settling_time_ade_0_01: Option<f64>,
        #[serde(default)]
        min_separation: Option<f64>,
        #[serde(deserialize_with = "nan_if_null")]
        final_min_separation: f64,
        #[serde(deserialize_with = "nan_if_null")]
        control_energy: f64,
        #[serde(deserialize_with = "nan_if_null")]
        peak_u: f64,
        #[serde(default)]
        all_finite: Option<bool>,
    }
    let m = Metrics::deserialize(d)?;
    Ok(Summary {
        steps: m.steps,
        t_final: m.t_final,
        final_ade: m.final_ade,
        final_e_r: m.final_e_r,
        final_sigma_min: m.final_sigma_min,
        sigma_star: m.sigma_star,
        final_sigma_error: m.final_sigma_error,
        transient: m.transient,
        steps_after_transient: m.steps_after_transient,
        mean_ade_after_transient: OptF64(m.mean_ade_after_transient),
        max_ade_after_transient: OptF64(m.max_ade_after_transient),
        max_e_r_after_transient: OptF64(m.max_e_r_after_transient),
        max_sigma_error_after_transient: OptF64(m.max_sigma_error_after_transient),
        first_time_ade_0_01: m.first_time_ade_0_01,
        settling_time_ade_0_01: m.settling_time_ade_0_01,
        min_separation: m.min_separation,
        final_min_separation: m.final_min_separation,
        control_energy: m.control_energy,
        peak_u: m.peak_u,
        all_finite: m.all_finite,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::RunRecorder;
    use formation_core::engine::Engine;

    const PAPER: &str = include_str!("../../../scenarios/paper-example2.toml");

    fn paper(horizon: f64) -> Scenario {
        let mut raw = Scenario::from_toml(PAPER, "paper-example2.toml").unwrap().raw;
        raw.time.horizon = horizon;
        Scenario::from_raw(raw, "paper-example2.toml").unwrap()
    }

    fn metrics_json(scenario: &Scenario, summary: &Summary) -> serde_json::Value {
        let file = SummaryFile::new(scenario, summary, "sim", 1.0);
        serde_json::to_value(&file).unwrap()["metrics"].clone()
    }

    #[test]
    fn a_run_shorter_than_the_transient_has_null_after_transient_metrics() {
        let s = paper(1.0);
        assert_eq!(s.raw.output.transient, 2.0);
        let mut rec = RunRecorder::summary_only(&s);
        Engine::new(&s).unwrap().run(&mut rec, &mut |_, _| {}).unwrap();
        let summary = rec.finish().unwrap();
        let m = metrics_json(&s, &summary);
        for key in [
            "mean_ade_after_transient",
            "max_ade_after_transient",
            "max_e_r_after_transient",
            "max_sigma_error_after_transient",
        ] {
            assert!(m[key].is_null(), "{key} = {} (no step after the transient)", m[key]);
        }
        assert_eq!(m["steps_after_transient"], 0);
        assert_eq!(m["all_finite"], true);
        assert!(m["final_ade"].is_f64() && m["min_separation"].is_f64(), "{m:#}");
        // The paper run first reaches ADE ≤ 0.01 m at about 0.5 s.
        assert!(m["first_time_ade_0_01"].is_f64(), "{m:#}");
        assert!(m.get("time_to_ade_0_01").is_none(), "the ambiguous old name is gone");
    }

    #[test]
    fn a_run_without_steps_claims_nothing() {
        let s = paper(0.5);
        let summary = RunRecorder::summary_only(&s).finish().unwrap();
        let m = metrics_json(&s, &summary);
        assert_eq!(m["steps"], 0);
        assert!(m["all_finite"].is_null(), "all_finite = {} with zero rows", m["all_finite"]);
        for key in ["mean_ade_after_transient", "max_ade_after_transient", "final_ade", "min_separation"] {
            assert!(m[key].is_null(), "{key} = {}", m[key]);
        }
    }

    fn tempdir(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("formation-output-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_written_summary_reads_back_equal() {
        let s = paper(3.0);
        let dir = tempdir("round-trip");
        let mut rec = RunRecorder::create(&s, &dir).unwrap();
        Engine::new(&s).unwrap().run(&mut rec, &mut |_, _| {}).unwrap();
        let metrics = rec.finish().unwrap();
        let drops = DropCounters {
            malformed: 1,
            wrong_step: 2,
            duplicate: 3,
            mismatched_id: 4,
            inbox_overflow: 5,
            conflicting: 6,
            wrong_sender: 7,
            impostor: 8,
            stale: 9,
        };
        let q = Quantiles::of(&mut [3e-4, 1e-4, f64::NAN, 2e-4]);
        assert_eq!((q.count, q.p50, q.p99, q.max), (3, Some(2e-4), Some(3e-4), Some(3e-4)));
        let realtime = Realtime {
            control_period: 1e-3,
            ticks: 11,
            ticks_late: 1,
            late_limit: 2e-4,
            ticks_overrun: 0,
            overrun_limit: DEFAULT_OVERRUN_LIMIT,
            schedule_held: true,
            tick_lateness: q.clone(),
            input_age: InputAges { states: q.clone(), broadcast: Quantiles::of(&mut []), control: q.clone() },
            loop_periods: q,
            controls_missed: vec![1, 0],
            zero_control: vec![2, 2],
            injected: Some(Injected { arrived: 10, dropped: 1, delayed: 9 }),
            input_age_by_agent: vec![],
            slowest_input: Some(SlowestInput { agent: 2, input: "control".into(), p99: 3e-4 }),
            cpu_steal: Some(0.02),
            tick_thread: TickScheduling { rt_priority: Some(50), cpu: Some(1), spin_us: None },
        };
        let file = SummaryFile {
            realtime: Some(realtime.clone()),
            label: Some("m1-no-nn"),
            failure: Some("agent 2: timed out at step 7".into()),
            dropped_messages: Some(drops.clone()),
            integrity: Some(Integrity::of(&drops, vec!["formation/r/agent/2/control".into()])),
            ..SummaryFile::new(&s, &metrics, "launch", 0.25)
        };
        write_summary(&dir, &file).unwrap();
        let back = read_summary(&dir).unwrap().expect("summary.json was written");
        assert_eq!(back.scenario, file.scenario);
        assert_eq!(back.run, file.run);
        assert_eq!(back.realtime, Some(realtime));
        assert_eq!(back.label.as_deref(), file.label);
        assert_eq!(back.leader, file.leader);
        assert_eq!(back.agents, file.agents);
        assert_eq!(back.edges, file.edges);
        assert_eq!(back.control_period, file.control_period);
        assert_eq!(back.controller, ControllerSettings::from(&file.controller));
        assert_eq!(&back.metrics, file.metrics);
        assert_eq!(back.performance, file.performance);
        assert_eq!(back.failure, file.failure);
        assert_eq!(back.integrity, file.integrity);
        assert_eq!(back.integrity.as_ref().map(|i| i.status.as_str()), Some("compromised"));
        assert_eq!(back.dropped_messages, Some(drops));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_summary_without_steps_reads_null_floats_as_nan_and_options_as_none() {
        let s = paper(0.5);
        let dir = tempdir("no-steps");
        let metrics = RunRecorder::summary_only(&s).finish().unwrap();
        write_summary(&dir, &SummaryFile::new(&s, &metrics, "sim", 1.0)).unwrap();
        let back = read_summary(&dir).unwrap().unwrap();
        assert!(back.metrics.final_ade.is_nan() && back.metrics.final_min_separation.is_nan());
        assert_eq!(back.metrics.mean_ade_after_transient, None);
        assert_eq!(back.metrics.all_finite, None);
        assert_eq!((back.label, back.failure, back.dropped_messages), (None, None, None));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn unknown_fields_are_ignored_and_missing_optional_ones_default() {
        let s = paper(1.0);
        let mut rec = RunRecorder::summary_only(&s);
        Engine::new(&s).unwrap().run(&mut rec, &mut |_, _| {}).unwrap();
        let metrics = rec.finish().unwrap();
        let mut v = serde_json::to_value(SummaryFile::new(&s, &metrics, "sim", 1.0)).unwrap();
        v["from_a_newer_writer"] = serde_json::json!({ "x": 1 });
        v["metrics"]["a_new_metric"] = serde_json::json!(2.5);
        v["dropped_messages"] = serde_json::json!({ "malformed": 3 });
        v["metrics"].as_object_mut().unwrap().remove("settling_time_ade_0_01");
        let back = parse(&v.to_string()).unwrap();
        assert_eq!(back.dropped_messages, Some(DropCounters { malformed: 3, ..DropCounters::default() }));
        assert_eq!(back.metrics.settling_time_ade_0_01, None);
        assert_eq!(back.metrics.first_time_ade_0_01, metrics.first_time_ade_0_01);
    }

    #[test]
    fn a_missing_file_is_none_and_a_bad_one_an_error_naming_it() {
        let dir = tempdir("bad");
        assert!(read_summary(&dir).unwrap().is_none());
        let path = dir.join(SUMMARY_FILE);
        std::fs::write(&path, "{ not json").unwrap();
        let e = read_summary(&dir).unwrap_err().to_string();
        assert!(e.starts_with(&path.display().to_string()) && e.contains("not JSON"), "{e}");
        std::fs::write(&path, r#"{"scenario": "s", "run": "r", "leader": "one"}"#).unwrap();
        let e = read_summary(&dir).unwrap_err().to_string();
        assert!(e.starts_with(&path.display().to_string()) && e.contains("invalid type: string \"one\""), "{e}");
        std::fs::write(&path, "{}").unwrap();
        let e = read_summary(&dir).unwrap_err().to_string();
        assert!(e.contains("missing field `scenario`"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
