//! Metrics of a run: distance errors e_ij, ADE ζ(t), ‖e_r‖, σ_min(R̄(p(t))),
//! control effort and weight norms, per step and summarized.

use crate::messages::{AgentControl, AgentState, LeaderBroadcast};
use crate::rigidity::{self, Graph};
use serde::Serialize;
use std::fmt;

/// Everything one control step produced, as the plant sees it.
#[derive(Debug, Clone, Copy)]
pub struct Sample<'a> {
    /// Control step k.
    pub step: u64,
    /// t_k.
    pub t: f64,
    /// All agents' states at t_k, in id order.
    pub states: &'a [AgentState],
    /// The leader's broadcast for step k.
    pub broadcast: &'a LeaderBroadcast,
    /// All agents' controls for step k, in id order.
    pub controls: &'a [AgentControl],
}

/// Metrics of one step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepMetrics {
    /// e_ij = ‖p_ij‖ − d_ij per edge, in edge order.
    pub edge_errors: Vec<f64>,
    /// ζ(t) = (1/|E|) Σ |e_ij| (Section V).
    pub ade: f64,
    /// σ_min(R̄(p(t))), NaN when not computed or undefined.
    pub sigma_min: f64,
    /// ‖e_r‖.
    pub e_r_norm: f64,
    /// Σ_i ‖u_i‖² (instantaneous control effort).
    pub effort: f64,
    /// max_i ‖u_i‖.
    pub peak_u: f64,
    /// min_{i<j} ‖p_i − p_j‖ over all pairs of agents (not only edges); NaN
    /// with fewer than two agents or a non-finite position.
    pub min_separation: f64,
}

/// The smallest distance between two agents, over all pairs; NaN with fewer
/// than two agents or any non-finite position.
///
/// Computed every control step, so it must stay near-linear in N: above a
/// few dozen agents the pairs are swept in order of the first coordinate and
/// a pair is skipped once that coordinate alone is farther apart than the
/// best distance so far (the distances compared are computed exactly as in
/// the all-pairs loop, so the result is the same number).
pub fn min_separation(states: &[AgentState]) -> f64 {
    min_separation_with(states, &mut Vec::new())
}

/// [`min_separation`] with the sweep order kept in `order` between calls: no
/// allocation once it has grown to N, and, since agents move little from one
/// step to the next, the previous step's order is nearly sorted already (a
/// run-detecting sort then costs about N comparisons). The order of agents
/// with the same first coordinate does not matter: every pair the sweep
/// skips is farther apart than the minimum, so the result is the same.
fn min_separation_with(states: &[AgentState], order: &mut Vec<usize>) -> f64 {
    fn dist(a: &AgentState, b: &AgentState) -> f64 {
        a.p.iter().zip(&b.p).map(|(x, y)| (x - y) * (x - y)).sum::<f64>().sqrt()
    }
    if states.len() < 2 || states.iter().any(|s| s.p.is_empty() || s.p.iter().any(|x| !x.is_finite())) {
        return f64::NAN;
    }
    let mut min = f64::INFINITY;
    if states.len() <= 32 {
        for (k, a) in states.iter().enumerate() {
            for b in &states[k + 1..] {
                min = min.min(dist(a, b));
            }
        }
    } else {
        if order.len() != states.len() {
            order.clear();
            order.extend(0..states.len());
        }
        order.sort_by(|&i, &j| states[i].p[0].total_cmp(&states[j].p[0]));
        for (k, &i) in order.iter().enumerate() {
            let xi = states[i].p[0];
            for &j in &order[k + 1..] {
                // ‖p_i − p_j‖ ≥ |x_j − x_i|; the margin covers rounding.
                if states[j].p[0] - xi > min * (1.0 + 1e-9) {
                    break;
                }
                min = min.min(dist(&states[i], &states[j]));
            }
        }
    }
    if min.is_finite() {
        min
    } else {
        f64::NAN
    }
}

/// Computes [`StepMetrics`] for a fixed graph and desired distances.
#[derive(Debug, Clone)]
pub struct MetricsCalculator {
    graph: Graph,
    distances: Vec<f64>,
    dim: usize,
    sigma_min: bool,
    positions: Vec<f64>,
    /// The closest-approach sweep's order, kept from step to step.
    order: Vec<usize>,
    /// Scenario events: the epochs, and the one in use.
    timeline: Option<(crate::events::Timeline, usize)>,
    /// With events: the states of the agents present (scratch).
    present_states: Vec<AgentState>,
}

impl MetricsCalculator {
    /// `sigma_min = false` skips the SVD (large N).
    pub fn new(graph: Graph, distances: Vec<f64>, dim: usize, sigma_min: bool) -> Self {
        let positions = vec![0.0; graph.n() * dim];
        Self {
            graph,
            distances,
            dim,
            sigma_min,
            positions,
            order: Vec::new(),
            timeline: None,
            present_states: Vec::new(),
        }
    }

    /// The metrics of a scenario: its graph and distances, or with
    /// `[[events]]` each epoch's from its first step on ([`crate::events`]):
    /// e_ij and ADE over the epoch's edges, σ_min over the agents present,
    /// the closest approach among them.
    pub fn for_scenario(scenario: &crate::scenario::Scenario, sigma_min: bool) -> Self {
        let mut calc = Self::new(scenario.graph.clone(), scenario.distances.clone(), scenario.dim(), sigma_min);
        calc.timeline = scenario.timeline.clone().map(|t| (t, 0));
        calc
    }

    /// Follows `timeline` from now on (the run changed its scenario:
    /// `launch --on-loss continue`); its epochs up to the current step are
    /// the old ones.
    pub fn set_timeline(&mut self, timeline: Option<crate::events::Timeline>) {
        // A live join adds an agent: room for its position.
        let n = timeline.as_ref().map_or(0, |t| t.epochs[0].present.len());
        self.positions.resize(self.positions.len().max(n * self.dim), 0.0);
        self.timeline = timeline.map(|t| (t, 0));
    }

    /// With events, the epoch of the last sample evaluated.
    pub fn epoch(&self) -> Option<&crate::events::Epoch> {
        self.timeline.as_ref().map(|(t, e)| &t.epochs[*e])
    }

    /// With events, every edge of the run (the CSV's `e_i_j` columns).
    pub fn timeline(&self) -> Option<&crate::events::Timeline> {
        self.timeline.as_ref().map(|(t, _)| t)
    }

    /// Moves to the epoch of step `k`.
    fn follow(&mut self, k: u64) {
        let Some((timeline, at)) = &mut self.timeline else {
            return;
        };
        let mut moved = false;
        while timeline.epochs.get(*at + 1).is_some_and(|e| e.from_step <= k) {
            *at += 1;
            moved = true;
        }
        if moved {
            let e = &timeline.epochs[*at];
            self.graph = e.graph.clone();
            self.distances = e.distances.clone();
        }
    }

    /// The formation graph.
    pub fn graph(&self) -> &Graph {
        &self.graph
    }

    /// Metrics of one sample.
    pub fn eval(&mut self, sample: &Sample<'_>) -> StepMetrics {
        let mut out = StepMetrics {
            edge_errors: Vec::new(),
            ade: f64::NAN,
            sigma_min: f64::NAN,
            e_r_norm: f64::NAN,
            effort: 0.0,
            peak_u: 0.0,
            min_separation: f64::NAN,
        };
        self.eval_into(sample, &mut out);
        out
    }

    /// [`MetricsCalculator::eval`] into `out`, reusing its `edge_errors`: no
    /// allocation per step (but the SVD's when `sigma_min` is on, which
    /// nalgebra allocates).
    pub fn eval_into(&mut self, sample: &Sample<'_>, out: &mut StepMetrics) {
        self.follow(sample.step);
        let d = self.dim;
        for (i, st) in sample.states.iter().enumerate() {
            self.positions[i * d..(i + 1) * d].copy_from_slice(&st.p);
        }
        let mut edge_errors = std::mem::take(&mut out.edge_errors);
        edge_errors.clear();
        edge_errors.extend(self.graph.edges().iter().zip(&self.distances).map(|(&(i, j), dij)| {
            let dist: f64 = (0..d)
                .map(|l| {
                    let x = self.positions[i * d + l] - self.positions[j * d + l];
                    x * x
                })
                .sum::<f64>()
                .sqrt();
            dist - dij
        }));
        let ade = edge_errors.iter().map(|e| e.abs()).sum::<f64>() / edge_errors.len().max(1) as f64;
        let present = self.timeline.as_ref().map(|(t, e)| t.epochs[*e].present.as_slice());
        let sigma_min = match (self.sigma_min, present) {
            (false, _) => f64::NAN,
            (true, None) => {
                rigidity::sigma_min_max(&self.graph, &self.positions, d).map(|(lo, _)| lo).unwrap_or(f64::NAN)
            }
            (true, Some(present)) => crate::events::present_sigma_min(&self.graph, present, &self.positions, d),
        };
        let e_r_norm = sample.broadcast.e_r.iter().map(|x| x * x).sum::<f64>().sqrt();
        let mut effort = 0.0;
        let mut peak_u: f64 = 0.0;
        for c in sample.controls {
            let sq: f64 = c.u.iter().map(|x| x * x).sum();
            effort += sq;
            peak_u = peak_u.max(sq.sqrt());
        }
        let min_separation = match present {
            None => min_separation_with(sample.states, &mut self.order),
            Some(present) => {
                self.present_states.clear();
                let here = sample.states.iter().zip(present).filter(|(_, &p)| p);
                self.present_states.extend(here.map(|(s, _)| s.clone()));
                min_separation_with(&self.present_states, &mut self.order)
            }
        };
        *out = StepMetrics { edge_errors, ade, sigma_min, e_r_norm, effort, peak_u, min_separation };
    }
}

/// A statistic over a window of samples that may hold none: `None` when the
/// window is empty (e.g. "after the transient" of a run shorter than
/// `output.transient`, or of a run that stopped early), never a made-up 0.
///
/// In `summary.json` it is the number or `null`; formatted with `{}` or
/// `{:.3e}` it is the number, or `n/a` when there is none.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
#[serde(transparent)]
pub struct OptF64(pub Option<f64>);

impl OptF64 {
    /// The value, if the window held any sample.
    pub fn get(self) -> Option<f64> {
        self.0
    }
}

impl From<Option<f64>> for OptF64 {
    fn from(v: Option<f64>) -> Self {
        Self(v)
    }
}

impl PartialEq<Option<f64>> for OptF64 {
    fn eq(&self, other: &Option<f64>) -> bool {
        self.0 == *other
    }
}

impl fmt::Display for OptF64 {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.0 {
            Some(v) => fmt::Display::fmt(&v, f),
            None => f.write_str("n/a"),
        }
    }
}

impl fmt::LowerExp for OptF64 {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.0 {
            Some(v) => fmt::LowerExp::fmt(&v, f),
            None => f.write_str("n/a"),
        }
    }
}

/// The ADE threshold of [`Summary::first_time_ade_0_01`] and
/// [`Summary::settling_time_ade_0_01`], m.
pub const ADE_THRESHOLD: f64 = 0.01;

/// Headline numbers of a run (`summary.json`).
///
/// Statistics over the rows "after the transient" (t ≥ `transient`) are
/// [`OptF64`]: `null` when there is no such row (a horizon shorter than
/// `output.transient`, or a run that stopped before it). `final_*` values are
/// NaN (`null` in JSON) when no step was recorded.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// Steps recorded (K + 1 when complete).
    pub steps: u64,
    /// Final time.
    pub t_final: f64,
    /// ADE at the final step.
    pub final_ade: f64,
    /// ‖e_r‖ at the final step.
    pub final_e_r: f64,
    /// σ_min at the final step.
    pub final_sigma_min: f64,
    /// σ_min of the desired shape, σ*.
    pub sigma_star: Option<f64>,
    /// |σ_min − σ*| at the final step.
    pub final_sigma_error: Option<f64>,
    /// Start of the "after transient" window, s.
    pub transient: f64,
    /// Steps with t ≥ transient (the rows the `*_after_transient` values are over).
    pub steps_after_transient: u64,
    /// Mean ADE for t ≥ transient; `null` without such a step.
    pub mean_ade_after_transient: OptF64,
    /// Max ADE for t ≥ transient; `null` without such a step.
    pub max_ade_after_transient: OptF64,
    /// Max ‖e_r‖ for t ≥ transient; `null` without such a step.
    pub max_e_r_after_transient: OptF64,
    /// Max |σ_min − σ*| for t ≥ transient; `null` without such a step, without
    /// σ*, or when σ_min is not computed (`output.sigma_min = false`).
    pub max_sigma_error_after_transient: OptF64,
    /// First reach: the time t of the first step with ADE ≤ 0.01 m (`null` if none).
    pub first_time_ade_0_01: Option<f64>,
    /// Settling time: the time t of the first step from which ADE stays ≤ 0.01 m
    /// to the last step (`null` if the last step is above, i.e. it never settles).
    pub settling_time_ade_0_01: Option<f64>,
    /// Smallest distance between any two agents over the run (all pairs, not
    /// only edges); `null` without a finite one. Near zero means two agents
    /// (nearly) collide, e.g. in the flipped realization of the square.
    pub min_separation: Option<f64>,
    /// Smallest distance between any two agents at the final step.
    pub final_min_separation: f64,
    /// ∫ Σ‖u_i‖² dt (rectangle rule on the control grid, ZOH).
    pub control_energy: f64,
    /// max ‖u_i‖ over the run.
    pub peak_u: f64,
    /// Every state, control and metric of every step was finite; `null` when no
    /// step was recorded (there is nothing to vouch for).
    pub all_finite: Option<bool>,
}

/// Accumulates a [`Summary`] step by step.
#[derive(Debug, Clone)]
pub struct SummaryBuilder {
    dt: f64,
    transient: f64,
    sigma_star: Option<f64>,
    steps: u64,
    t_final: f64,
    last: Option<LastStep>,
    after_count: u64,
    ade_sum_after: f64,
    ade_max_after: f64,
    e_r_max_after: f64,
    sigma_err_max_after: Option<f64>,
    first_below: Option<f64>,
    settled_since: Option<f64>,
    min_separation: Option<f64>,
    energy: f64,
    peak_u: f64,
    all_finite: bool,
}

/// The values of the last step that [`SummaryBuilder::finish`] reports
/// (kept by value: no per-step copy of the edge errors).
#[derive(Debug, Clone, Copy)]
struct LastStep {
    ade: f64,
    e_r_norm: f64,
    sigma_min: f64,
    min_separation: f64,
}

impl SummaryBuilder {
    /// A builder for a run with control period `dt`.
    pub fn new(dt: f64, transient: f64, sigma_star: Option<f64>) -> Self {
        Self {
            dt,
            transient,
            sigma_star,
            steps: 0,
            t_final: 0.0,
            last: None,
            after_count: 0,
            ade_sum_after: 0.0,
            ade_max_after: 0.0,
            e_r_max_after: 0.0,
            sigma_err_max_after: None,
            first_below: None,
            settled_since: None,
            min_separation: None,
            energy: 0.0,
            peak_u: 0.0,
            all_finite: true,
        }
    }

    /// The desired σ* from now on (a scenario event changed the formation:
    /// σ_min is compared with the current epoch's, and `sigma_star` in the
    /// summary is the last one's).
    pub fn set_sigma_star(&mut self, sigma_star: Option<f64>) {
        self.sigma_star = sigma_star;
    }

    /// Adds one step.
    pub fn add(&mut self, sample: &Sample<'_>, m: &StepMetrics) {
        self.steps += 1;
        self.t_final = sample.t;
        let finite_states = sample.states.iter().all(|s| s.p.iter().chain(&s.v).all(|x| x.is_finite()));
        let finite_controls = sample.controls.iter().all(|c| c.u.iter().all(|x| x.is_finite()));
        if !(finite_states && finite_controls && m.ade.is_finite() && m.e_r_norm.is_finite()) {
            self.all_finite = false;
        }
        if sample.t >= self.transient - 1e-12 {
            self.after_count += 1;
            self.ade_sum_after += m.ade;
            self.ade_max_after = self.ade_max_after.max(m.ade);
            self.e_r_max_after = self.e_r_max_after.max(m.e_r_norm);
            if let Some(s) = self.sigma_star {
                if m.sigma_min.is_finite() {
                    let e = (m.sigma_min - s).abs();
                    self.sigma_err_max_after = Some(self.sigma_err_max_after.map_or(e, |x| x.max(e)));
                }
            }
        }
        // NaN is not ≤ the threshold: it neither reaches nor settles.
        if m.ade <= ADE_THRESHOLD {
            self.first_below.get_or_insert(sample.t);
            self.settled_since.get_or_insert(sample.t);
        } else {
            self.settled_since = None;
        }
        if m.min_separation.is_finite() {
            self.min_separation = Some(self.min_separation.map_or(m.min_separation, |x| x.min(m.min_separation)));
        }
        self.energy += m.effort * self.dt;
        self.peak_u = self.peak_u.max(m.peak_u);
        self.last = Some(LastStep {
            ade: m.ade,
            e_r_norm: m.e_r_norm,
            sigma_min: m.sigma_min,
            min_separation: m.min_separation,
        });
    }

    /// The summary so far.
    pub fn finish(&self) -> Summary {
        let last = self.last.unwrap_or(LastStep {
            ade: f64::NAN,
            e_r_norm: f64::NAN,
            sigma_min: f64::NAN,
            min_separation: f64::NAN,
        });
        let after = |v: f64| OptF64((self.after_count > 0).then_some(v));
        Summary {
            steps: self.steps,
            t_final: self.t_final,
            final_ade: last.ade,
            final_e_r: last.e_r_norm,
            final_sigma_min: last.sigma_min,
            sigma_star: self.sigma_star,
            final_sigma_error: self.sigma_star.map(|s| (last.sigma_min - s).abs()),
            transient: self.transient,
            steps_after_transient: self.after_count,
            mean_ade_after_transient: after(self.ade_sum_after / self.after_count.max(1) as f64),
            max_ade_after_transient: after(self.ade_max_after),
            max_e_r_after_transient: after(self.e_r_max_after),
            max_sigma_error_after_transient: OptF64(self.sigma_err_max_after),
            first_time_ade_0_01: self.first_below,
            settling_time_ade_0_01: self.settled_since,
            min_separation: self.min_separation,
            final_min_separation: last.min_separation,
            control_energy: self.energy,
            peak_u: self.peak_u,
            all_finite: (self.steps > 0).then_some(self.all_finite),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two agents on one edge of length 1; the builder sees `ade` directly.
    struct Run {
        builder: SummaryBuilder,
        broadcast: LeaderBroadcast,
        controls: Vec<AgentControl>,
    }

    impl Run {
        fn new(dt: f64, transient: f64) -> Self {
            let broadcast =
                LeaderBroadcast { step: 0, t: 0.0, e_r: vec![0.0, 0.0], e_r_dot: vec![0.0; 2], v_r: vec![0.0; 2] };
            let controls = (1..=2)
                .map(|agent| AgentControl {
                    step: 0,
                    agent,
                    u: vec![0.0; 2],
                    s: vec![0.0; 2],
                    c: 0.0,
                    w_norm: 0.0,
                    ages: None,
                })
                .collect();
            Self { builder: SummaryBuilder::new(dt, transient, Some(1.0)), broadcast, controls }
        }

        fn add(&mut self, step: u64, t: f64, ade: f64, states: &[AgentState]) {
            let sample = Sample { step, t, states, broadcast: &self.broadcast, controls: &self.controls };
            let m = StepMetrics {
                edge_errors: vec![ade],
                ade,
                sigma_min: 1.0,
                e_r_norm: 0.0,
                effort: 0.0,
                peak_u: 0.0,
                min_separation: min_separation(states),
            };
            self.builder.add(&sample, &m);
        }

        fn ades(dt: f64, transient: f64, ts: &[f64], ades: &[f64]) -> Summary {
            let mut r = Self::new(dt, transient);
            let states = agents(&[[0.0, 0.0], [1.0, 0.0]]);
            for (k, (&t, &a)) in ts.iter().zip(ades).enumerate() {
                r.add(k as u64, t, a, &states);
            }
            r.builder.finish()
        }
    }

    fn agents(p: &[[f64; 2]]) -> Vec<AgentState> {
        p.iter()
            .enumerate()
            .map(|(i, p)| AgentState { step: 0, t: 0.0, agent: i as u32 + 1, p: p.to_vec(), v: vec![0.0; 2] })
            .collect()
    }

    #[test]
    fn first_reach_and_settling_time_are_recorded_sample_times() {
        // 9.85 + 0.001 is 9.850999999999999 in f64: the settling time must be the
        // recorded t of the step, 9.851, not the last step above plus dt.
        let ts = [9.848, 9.849, 9.85, 9.851, 9.852];
        let s = Run::ades(0.001, 0.0, &ts, &[0.02, 0.005, 0.03, 0.004, 0.001]);
        assert_eq!(s.first_time_ade_0_01, Some(9.849));
        assert_eq!(s.settling_time_ade_0_01, Some(9.851));
    }

    #[test]
    fn a_late_excursion_moves_the_settling_time_but_not_the_first_reach() {
        let ts: Vec<f64> = (0..=100).map(|k| f64::from(k) * 0.1).collect();
        let ades: Vec<f64> = ts
            .iter()
            .map(|&t| {
                if t < 0.5 {
                    0.1
                } else if (9.0..9.35).contains(&t) {
                    0.02
                } else {
                    0.001
                }
            })
            .collect();
        let s = Run::ades(0.1, 2.0, &ts, &ades);
        assert_eq!(s.first_time_ade_0_01, Some(ts[5]));
        assert_eq!(s.settling_time_ade_0_01, Some(ts[94]));
    }

    #[test]
    fn settling_needs_the_last_step_below_and_nan_never_counts() {
        let s = Run::ades(1.0, 0.0, &[0.0, 1.0, 2.0], &[0.001, 0.001, 0.5]);
        assert_eq!(s.first_time_ade_0_01, Some(0.0));
        assert_eq!(s.settling_time_ade_0_01, None);
        let s = Run::ades(1.0, 0.0, &[0.0, 1.0, 2.0], &[0.001, f64::NAN, 0.002]);
        assert_eq!(s.settling_time_ade_0_01, Some(2.0));
        let s = Run::ades(1.0, 0.0, &[0.0, 1.0], &[f64::NAN, 0.5]);
        assert_eq!((s.first_time_ade_0_01, s.settling_time_ade_0_01), (None, None));
        // Below from the first step: both are the first step's t.
        let s = Run::ades(1.0, 0.0, &[3.0, 4.0], &[0.001, 0.002]);
        assert_eq!((s.first_time_ade_0_01, s.settling_time_ade_0_01), (Some(3.0), Some(3.0)));
    }

    #[test]
    fn no_step_after_the_transient_gives_none_not_zero() {
        let s = Run::ades(0.5, 2.0, &[0.0, 0.5, 1.0], &[0.3, 0.2, 0.1]);
        assert_eq!(s.steps_after_transient, 0);
        assert_eq!(s.mean_ade_after_transient, None);
        assert_eq!(s.max_ade_after_transient, None);
        assert_eq!(s.max_e_r_after_transient, None);
        assert_eq!(s.max_sigma_error_after_transient, None);
        assert_eq!(format!("{:.3e}", s.mean_ade_after_transient), "n/a");
        assert_eq!(s.all_finite, Some(true));
        // With steps after it, the statistics are over those steps only.
        let s = Run::ades(0.5, 1.0, &[0.0, 0.5, 1.0, 1.5], &[0.3, 0.2, 0.1, 0.3]);
        assert_eq!(s.steps_after_transient, 2);
        assert_eq!(s.mean_ade_after_transient, Some(0.2));
        assert_eq!(s.max_ade_after_transient, Some(0.3));
        assert_eq!(s.max_sigma_error_after_transient, Some(0.0));
        assert_eq!(format!("{:.3e}", s.max_ade_after_transient), "3.000e-1");
    }

    #[test]
    fn a_run_without_steps_does_not_claim_all_finite() {
        let s = SummaryBuilder::new(0.001, 2.0, Some(1.0)).finish();
        assert_eq!(s.steps, 0);
        assert_eq!(s.all_finite, None);
        assert_eq!(s.mean_ade_after_transient, None);
        assert_eq!(s.min_separation, None);
        assert!(s.final_ade.is_nan());
        assert_eq!((s.first_time_ade_0_01, s.settling_time_ade_0_01), (None, None));
    }

    #[test]
    fn min_separation_sweep_equals_all_pairs() {
        // A 20 × 10 grid, jittered, with one near collision: the sweep (N > 32)
        // must give the very number the all-pairs loop gives.
        let mut pts = Vec::new();
        for k in 0..200 {
            let (r, c) = ((k / 20) as f64, (k % 20) as f64);
            pts.push([c + 0.1 * (k as f64 * 0.7).sin(), r + 0.1 * (k as f64 * 1.3).cos()]);
        }
        pts[77] = [pts[13][0] + 3e-4, pts[13][1] - 2e-4];
        let states = agents(&pts);
        let mut brute = f64::INFINITY;
        for i in 0..states.len() {
            for j in i + 1..states.len() {
                let d = states[i].p.iter().zip(&states[j].p).map(|(x, y)| (x - y) * (x - y)).sum::<f64>().sqrt();
                brute = brute.min(d);
            }
        }
        assert_eq!(min_separation(&states).to_bits(), brute.to_bits());
        assert!((brute - (3e-4f64.hypot(2e-4))).abs() < 1e-12);
    }

    #[test]
    fn eval_into_reuses_its_vectors_and_gives_the_numbers_of_eval() {
        // 60 agents on a jittered 10 × 6 grid (the sweep path), moving from
        // step to step; with σ_min.
        let edges: Vec<(usize, usize)> = (0..59).map(|i| (i, i + 1)).chain((0..50).map(|i| (i, i + 10))).collect();
        let graph = Graph::new(60, edges).unwrap();
        let distances = vec![1.0; graph.edge_count()];
        let mut a = MetricsCalculator::new(graph.clone(), distances.clone(), 2, true);
        let mut b = MetricsCalculator::new(graph, distances, 2, true);
        let broadcast =
            LeaderBroadcast { step: 0, t: 0.0, e_r: vec![0.1, -0.2], e_r_dot: vec![0.0; 2], v_r: vec![0.0; 2] };
        let controls: Vec<AgentControl> = (1..=60)
            .map(|agent| AgentControl {
                step: 0,
                agent,
                u: vec![0.3, -0.1],
                s: vec![0.0; 2],
                c: 0.0,
                w_norm: 0.0,
                ages: None,
            })
            .collect();
        let mut out = StepMetrics {
            edge_errors: Vec::new(),
            ade: 0.0,
            sigma_min: 0.0,
            e_r_norm: 0.0,
            effort: 0.0,
            peak_u: 0.0,
            min_separation: 0.0,
        };
        let mut ptr = None;
        for step in 0..20u64 {
            let pts: Vec<[f64; 2]> = (0..60)
                .map(|k| {
                    let (kf, sf) = (k as f64, step as f64);
                    [(k % 10) as f64 + 0.2 * (kf * 0.7 + sf * 0.3).sin(), (k / 10) as f64 + 0.2 * (kf + sf).cos()]
                })
                .collect();
            let states = agents(&pts);
            let sample = Sample { step, t: 0.0, states: &states, broadcast: &broadcast, controls: &controls };
            a.eval_into(&sample, &mut out);
            let fresh = b.eval(&sample);
            let bits = |m: &StepMetrics| {
                let mut v: Vec<u64> = m.edge_errors.iter().map(|x| x.to_bits()).collect();
                v.extend([m.ade, m.sigma_min, m.e_r_norm, m.effort, m.peak_u, m.min_separation].map(f64::to_bits));
                v
            };
            assert_eq!(bits(&out), bits(&fresh), "step {step}");
            assert_eq!(out.min_separation.to_bits(), min_separation(&states).to_bits());
            // The same buffer every step.
            let p = out.edge_errors.as_ptr();
            assert_eq!(*ptr.get_or_insert(p), p);
        }
        assert!(out.sigma_min > 0.0 && out.min_separation > 0.3);
    }

    #[test]
    fn min_separation_is_over_all_pairs_and_the_whole_run() {
        assert!(min_separation(&agents(&[[0.0, 0.0]])).is_nan());
        let square = agents(&[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]);
        assert_eq!(min_separation(&square), 1.0);
        // Agents 2 and 4 of a flipped square nearly coincide (no edge joins them).
        let flipped = agents(&[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.0, 0.002]]);
        assert!((min_separation(&flipped) - 0.002).abs() < 1e-12);
        assert!(min_separation(&agents(&[[0.0, f64::NAN], [1.0, 0.0]])).is_nan());
        let mut r = Run::new(0.1, 0.0);
        r.add(0, 0.0, 0.1, &square);
        r.add(1, 0.1, 0.1, &flipped);
        r.add(2, 0.2, 0.1, &square);
        let s = r.builder.finish();
        assert!((s.min_separation.unwrap() - 0.002).abs() < 1e-12);
        assert_eq!(s.final_min_separation, 1.0);
    }
}
