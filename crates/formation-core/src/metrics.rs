//! Metrics of a run: distance errors e_ij, ADE ζ(t), ‖e_r‖, σ_min(R̄(p(t))),
//! control effort and weight norms, per step and summarized.

use crate::messages::{AgentControl, AgentState, LeaderBroadcast};
use crate::rigidity::{self, Graph};
use serde::Serialize;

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
}

/// Computes [`StepMetrics`] for a fixed graph and desired distances.
#[derive(Debug, Clone)]
pub struct MetricsCalculator {
    graph: Graph,
    distances: Vec<f64>,
    dim: usize,
    sigma_min: bool,
    positions: Vec<f64>,
}

impl MetricsCalculator {
    /// `sigma_min = false` skips the SVD (large N).
    pub fn new(graph: Graph, distances: Vec<f64>, dim: usize, sigma_min: bool) -> Self {
        let positions = vec![0.0; graph.n() * dim];
        Self { graph, distances, dim, sigma_min, positions }
    }

    /// The formation graph.
    pub fn graph(&self) -> &Graph {
        &self.graph
    }

    /// Metrics of one sample.
    pub fn eval(&mut self, sample: &Sample<'_>) -> StepMetrics {
        let d = self.dim;
        for (i, st) in sample.states.iter().enumerate() {
            self.positions[i * d..(i + 1) * d].copy_from_slice(&st.p);
        }
        let edge_errors: Vec<f64> = self
            .graph
            .edges()
            .iter()
            .zip(&self.distances)
            .map(|(&(i, j), dij)| {
                let dist: f64 = (0..d)
                    .map(|l| {
                        let x = self.positions[i * d + l] - self.positions[j * d + l];
                        x * x
                    })
                    .sum::<f64>()
                    .sqrt();
                dist - dij
            })
            .collect();
        let ade = edge_errors.iter().map(|e| e.abs()).sum::<f64>() / edge_errors.len().max(1) as f64;
        let sigma_min = if self.sigma_min {
            rigidity::sigma_min_max(&self.graph, &self.positions, d).map(|(lo, _)| lo).unwrap_or(f64::NAN)
        } else {
            f64::NAN
        };
        let e_r_norm = sample.broadcast.e_r.iter().map(|x| x * x).sum::<f64>().sqrt();
        let mut effort = 0.0;
        let mut peak_u: f64 = 0.0;
        for c in sample.controls {
            let sq: f64 = c.u.iter().map(|x| x * x).sum();
            effort += sq;
            peak_u = peak_u.max(sq.sqrt());
        }
        StepMetrics { edge_errors, ade, sigma_min, e_r_norm, effort, peak_u }
    }
}

/// Headline numbers of a run (`summary.json`).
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
    /// Mean ADE for t ≥ transient.
    pub mean_ade_after_transient: f64,
    /// Max ADE for t ≥ transient.
    pub max_ade_after_transient: f64,
    /// Max ‖e_r‖ for t ≥ transient.
    pub max_e_r_after_transient: f64,
    /// Max |σ_min − σ*| for t ≥ transient.
    pub max_sigma_error_after_transient: Option<f64>,
    /// First time after which ADE stays ≤ 0.01 to the end (None if it never settles).
    pub time_to_ade_0_01: Option<f64>,
    /// ∫ Σ‖u_i‖² dt (rectangle rule on the control grid, ZOH).
    pub control_energy: f64,
    /// max ‖u_i‖ over the run.
    pub peak_u: f64,
    /// Every state, control and metric was finite.
    pub all_finite: bool,
}

/// Accumulates a [`Summary`] step by step.
#[derive(Debug, Clone)]
pub struct SummaryBuilder {
    dt: f64,
    transient: f64,
    sigma_star: Option<f64>,
    steps: u64,
    t_final: f64,
    last: Option<StepMetrics>,
    after_count: u64,
    ade_sum_after: f64,
    ade_max_after: f64,
    e_r_max_after: f64,
    sigma_err_max_after: f64,
    last_above: Option<f64>,
    first_t: Option<f64>,
    energy: f64,
    peak_u: f64,
    all_finite: bool,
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
            sigma_err_max_after: 0.0,
            last_above: None,
            first_t: None,
            energy: 0.0,
            peak_u: 0.0,
            all_finite: true,
        }
    }

    /// Adds one step.
    pub fn add(&mut self, sample: &Sample<'_>, m: &StepMetrics) {
        self.steps += 1;
        self.t_final = sample.t;
        self.first_t.get_or_insert(sample.t);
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
                    self.sigma_err_max_after = self.sigma_err_max_after.max((m.sigma_min - s).abs());
                }
            }
        }
        if m.ade.is_nan() || m.ade > 0.01 {
            self.last_above = Some(sample.t);
        }
        self.energy += m.effort * self.dt;
        self.peak_u = self.peak_u.max(m.peak_u);
        self.last = Some(m.clone());
    }

    /// The summary so far.
    pub fn finish(&self) -> Summary {
        let last = self.last.clone().unwrap_or(StepMetrics {
            edge_errors: Vec::new(),
            ade: f64::NAN,
            sigma_min: f64::NAN,
            e_r_norm: f64::NAN,
            effort: 0.0,
            peak_u: 0.0,
        });
        let time_to = match (self.last_above, self.first_t) {
            (None, Some(t0)) => Some(t0),
            (Some(t), _) if t < self.t_final => Some(t + self.dt),
            _ => None,
        };
        let after = self.after_count.max(1) as f64;
        Summary {
            steps: self.steps,
            t_final: self.t_final,
            final_ade: last.ade,
            final_e_r: last.e_r_norm,
            final_sigma_min: last.sigma_min,
            sigma_star: self.sigma_star,
            final_sigma_error: self.sigma_star.map(|s| (last.sigma_min - s).abs()),
            transient: self.transient,
            mean_ade_after_transient: self.ade_sum_after / after,
            max_ade_after_transient: self.ade_max_after,
            max_e_r_after_transient: self.e_r_max_after,
            max_sigma_error_after_transient: self.sigma_star.map(|_| self.sigma_err_max_after),
            time_to_ade_0_01: time_to,
            control_energy: self.energy,
            peak_u: self.peak_u,
            all_finite: self.all_finite,
        }
    }
}
