//! The plant: every agent's delayed dynamics (eq. 1) integrated between
//! control samples.
//!
//! The controllers are digital (READING-NOTES item 12): at `t_k = k Δ` they
//! read the states, and their controls are held (zero-order hold) over
//! `[t_k, t_{k+1})`. The plant integrates each agent over that interval with
//! `substeps` steps of `h = Δ / substeps` of the chosen [`Method`], reading
//! the delayed state `x_i(t − τ_i)` from that agent's interpolated history,
//! with `x_i(t) = x_i(0)` for `t < 0` (Example 2).

use crate::dde::{ConstantHistory, DdeError, DdeSolver, Method, StagedRhs, Unchanged};
use crate::dynamics::AgentModel;
use crate::messages::{AgentControl, AgentState};
use std::sync::Arc;

/// Errors building or stepping a [`Plant`]. Agent ids are 1-based, as in the
/// messages.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlantError {
    /// A plant needs at least one agent.
    #[error("the plant has no agents")]
    NoAgents,
    /// More agents than 1-based `u32` ids can name.
    #[error("{count} agents is more than u32 ids can name")]
    TooManyAgents {
        /// Number of agents given.
        count: usize,
    },
    /// The control period must be finite and positive.
    #[error("control period must be finite and positive, got {period}")]
    InvalidControlPeriod {
        /// The rejected period.
        period: f64,
    },
    /// At least one integration step per control period is needed.
    #[error("substeps must be at least 1")]
    ZeroSubsteps,
    /// An agent's model has dimension 0.
    #[error("agent {agent}: model dimension must be at least 1")]
    ZeroDimension {
        /// 1-based agent id.
        agent: u32,
    },
    /// All agents must live in the same space dimension.
    #[error("agent {agent}: model dimension {dim}, but agent 1 has dimension {expected}")]
    MixedDimensions {
        /// 1-based agent id.
        agent: u32,
        /// This agent's dimension.
        dim: usize,
        /// Agent 1's dimension.
        expected: usize,
    },
    /// `p0` or `v0` does not have the model's dimension.
    #[error("agent {agent}: initial state has |p0| = {p_len}, |v0| = {v_len}, expected {expected}")]
    InitialStateDimension {
        /// 1-based agent id.
        agent: u32,
        /// Model dimension.
        expected: usize,
        /// Length of `p0`.
        p_len: usize,
        /// Length of `v0`.
        v_len: usize,
    },
    /// `p0` or `v0` has a NaN or infinite entry.
    #[error("agent {agent}: initial state is not finite")]
    NonFiniteInitialState {
        /// 1-based agent id.
        agent: u32,
    },
    /// The agent's delay cannot be integrated with this step (see [`DdeError`]).
    #[error("agent {agent}: {cause}")]
    Delay {
        /// 1-based agent id.
        agent: u32,
        /// Why the delay integrator refused (in the message, not a `source`,
        /// so that a chained report does not print it twice).
        cause: DdeError,
    },
    /// A control answers another step than the current one.
    #[error("agent {agent}: control for step {got}, the plant is at step {step}")]
    WrongStep {
        /// 1-based agent id.
        agent: u32,
        /// The plant's current step.
        step: u64,
        /// The step the control names.
        got: u64,
    },
    /// A control names an agent the plant does not have.
    #[error("step {step}: control for unknown agent {agent} (the plant has {count} agents)")]
    UnknownAgent {
        /// The 1-based id given.
        agent: u32,
        /// The plant's current step.
        step: u64,
        /// Number of agents.
        count: usize,
    },
    /// Two controls for the same agent.
    #[error("agent {agent}: more than one control for step {step}")]
    DuplicateControl {
        /// 1-based agent id.
        agent: u32,
        /// The plant's current step.
        step: u64,
    },
    /// No control for an agent.
    #[error("agent {agent}: no control for step {step}")]
    MissingControl {
        /// 1-based agent id.
        agent: u32,
        /// The plant's current step.
        step: u64,
    },
    /// A control has the wrong dimension.
    #[error("agent {agent}: control for step {step} has dimension {got}, expected {expected}")]
    ControlDimension {
        /// 1-based agent id.
        agent: u32,
        /// The plant's current step.
        step: u64,
        /// The space dimension.
        expected: usize,
        /// Length of `u`.
        got: usize,
    },
    /// A control has a NaN or infinite entry.
    #[error("agent {agent}: control for step {step} is not finite")]
    NonFiniteControl {
        /// 1-based agent id.
        agent: u32,
        /// The plant's current step.
        step: u64,
    },
    /// An agent's state became NaN or infinite while integrating.
    #[error("agent {agent}: state is not finite at step {step} (integrating from step {from})")]
    NonFiniteState {
        /// 1-based agent id (the first such agent).
        agent: u32,
        /// The step reached, whose state is not finite.
        step: u64,
        /// The step integrated from.
        from: u64,
    },
}

/// One agent of the plant: its dynamics (eq. 1), delay `τ_i` and initial
/// state (also its history for `t < 0`).
#[derive(Debug)]
pub struct PlantAgent {
    /// The agent's dynamics.
    pub model: Box<dyn AgentModel>,
    /// State delay `τ_i >= 0` (Assumption 4); `0` or at least the step `h`.
    pub tau: f64,
    /// Initial position `p_i(0)`.
    pub p0: Vec<f64>,
    /// Initial velocity `v_i(0)`.
    pub v0: Vec<f64>,
    /// An agent that joins later (a scenario's `join` event): the step K
    /// it joins at. Until then it is frozen at `(p0, v0)`; from K it is
    /// integrated from `(p0, v0)` at t_K, with that constant history.
    pub joins_at: Option<u64>,
}

impl PlantAgent {
    /// Convenience constructor boxing `model`.
    pub fn new(model: impl AgentModel + 'static, tau: f64, p0: Vec<f64>, v0: Vec<f64>) -> Self {
        Self { model: Box::new(model), tau, p0, v0, joins_at: None }
    }
}

/// An agent being integrated: its model, its delay solver on `x = [p; v]`
/// and what the model keeps between evaluations
/// ([`AgentModel::acceleration_staged`]).
#[derive(Debug)]
struct AgentSim {
    model: Box<dyn AgentModel>,
    tau: f64,
    solver: DdeSolver<ConstantHistory>,
    cache: Vec<f64>,
    /// Removed from the formation ([`Plant::freeze`]): no longer integrated.
    frozen: bool,
}

/// Agents per parallel task of [`Plant::advance`], at most (each task
/// integrates a run of consecutive agents, at least four tasks per thread;
/// any split gives the same numbers).
const AGENTS_PER_TASK: usize = 64;

/// All agents' delayed dynamics (eq. 1) under zero-order-hold controls.
///
/// Each step costs, per agent, `substeps` solver steps (RK4: 5 model
/// evaluations each, Euler: 2, of which the model reuses what it can, see
/// [`AgentModel::acceleration_staged`]) and no allocation; memory per agent
/// is `(ceil(τ_i / h) + 2) · 8 d` values of history.
///
/// With a thread pool ([`Plant::set_pool`]) the agents are integrated in
/// parallel; every agent's arithmetic is its own, so the states are the same
/// bits for any number of threads.
#[derive(Debug)]
pub struct Plant {
    agents: Vec<AgentSim>,
    dim: usize,
    control_period: f64,
    substeps: u32,
    method: Method,
    step: u64,
    /// Scratch for [`Plant::advance`]: index into `controls` of each agent's control.
    slot: Vec<usize>,
    /// Threads for [`Plant::advance`] (`None`: the calling thread alone).
    pool: Option<Arc<rayon::ThreadPool>>,
}

impl Plant {
    /// Builds the plant at step 0 from the agents (agent `i + 1` is
    /// `agents[i]`), the control period `Δ`, the number of integration steps
    /// per control period and the integration method.
    ///
    /// Errors: no agents, bad `Δ`, zero substeps, mismatched dimensions,
    /// non-finite initial states, or a delay `0 < τ_i < Δ / substeps`; each
    /// agent error names the agent.
    pub fn new(
        agents: Vec<PlantAgent>,
        control_period: f64,
        substeps: u32,
        method: Method,
    ) -> Result<Self, PlantError> {
        if agents.is_empty() {
            return Err(PlantError::NoAgents);
        }
        if u32::try_from(agents.len()).is_err() {
            return Err(PlantError::TooManyAgents { count: agents.len() });
        }
        if !(control_period.is_finite() && control_period > 0.0) {
            return Err(PlantError::InvalidControlPeriod { period: control_period });
        }
        if substeps == 0 {
            return Err(PlantError::ZeroSubsteps);
        }
        let dim = agents[0].model.dim();
        let n = agents.len();
        let mut plant = Self {
            agents: Vec::with_capacity(n),
            dim,
            control_period,
            substeps,
            method,
            step: 0,
            slot: Vec::with_capacity(n),
            pool: None,
        };
        for a in agents {
            plant.add_agent(a)?;
        }
        Ok(plant)
    }

    /// Adds agent N + 1 (an operator's live `join`): it joins at its
    /// [`PlantAgent::joins_at`], frozen at its initial state until then.
    /// Errors as [`Plant::new`]'s for that agent.
    pub fn add_agent(&mut self, a: PlantAgent) -> Result<(), PlantError> {
        let agent = self.agents.len() as u32 + 1;
        let (dim, substeps) = (self.dim, self.substeps);
        let h = self.control_period / substeps as f64;
        let d = a.model.dim();
        if d == 0 {
            return Err(PlantError::ZeroDimension { agent });
        }
        if d != dim {
            return Err(PlantError::MixedDimensions { agent, dim: d, expected: dim });
        }
        if a.p0.len() != d || a.v0.len() != d {
            return Err(PlantError::InitialStateDimension { agent, expected: d, p_len: a.p0.len(), v_len: a.v0.len() });
        }
        if !a.p0.iter().chain(&a.v0).all(|x| x.is_finite()) {
            return Err(PlantError::NonFiniteInitialState { agent });
        }
        let mut x0 = a.p0;
        x0.extend_from_slice(&a.v0);
        let solver = DdeSolver::new(2 * d, h, a.tau, self.method, ConstantHistory::new(x0))
            .map_err(|cause| PlantError::Delay { agent, cause })?
            .starting_at(a.joins_at.unwrap_or(0) * u64::from(substeps));
        let cache = vec![0.0; a.model.stage_cache_len()];
        let frozen = a.joins_at.is_some();
        self.agents.push(AgentSim { model: a.model, tau: a.tau, solver, cache, frozen });
        self.slot.push(usize::MAX);
        Ok(())
    }

    /// Agent `i` (0-based) left the formation (a scenario event,
    /// [`crate::events`]): from now on it is not integrated, and its state
    /// stays where it left. Its control is still due at each step (any
    /// value; the plant machine sends zero) so that every step has N.
    pub fn freeze(&mut self, i: usize) {
        if let Some(a) = self.agents.get_mut(i) {
            a.frozen = true;
        }
    }

    /// Agent `i` (0-based), built to join at the current step
    /// ([`PlantAgent::joins_at`]), is integrated from now on.
    pub fn admit(&mut self, i: usize) {
        if let Some(a) = self.agents.get_mut(i) {
            a.frozen = false;
        }
    }

    /// Integrates the agents on `pool`'s threads from now on (`None`: on the
    /// calling thread). The states do not depend on it, bit for bit.
    pub fn set_pool(&mut self, pool: Option<Arc<rayon::ThreadPool>>) {
        self.pool = pool;
    }

    /// Number of agents `N`.
    pub fn n_agents(&self) -> usize {
        self.agents.len()
    }

    /// Space dimension `d`.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Control period `Δ`.
    pub fn control_period(&self) -> f64 {
        self.control_period
    }

    /// Integration steps per control period.
    pub fn substeps(&self) -> u32 {
        self.substeps
    }

    /// Integration method.
    pub fn method(&self) -> Method {
        self.method
    }

    /// Current control step `k`.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// Current time `t_k = k · Δ`.
    pub fn time(&self) -> f64 {
        self.step as f64 * self.control_period
    }

    /// Position `p_i(t_k)` of the agent at 0-based index `i` (agent id `i + 1`).
    ///
    /// # Panics
    /// If `i >= n_agents()`, like slice indexing.
    pub fn position(&self, i: usize) -> &[f64] {
        &self.agents[i].solver.state()[..self.dim]
    }

    /// Velocity `v_i(t_k)` of the agent at 0-based index `i` (agent id `i + 1`).
    ///
    /// # Panics
    /// If `i >= n_agents()`, like slice indexing.
    pub fn velocity(&self, i: usize) -> &[f64] {
        &self.agents[i].solver.state()[self.dim..]
    }

    /// Delay `τ_i` of the agent at 0-based index `i`.
    ///
    /// # Panics
    /// If `i >= n_agents()`, like slice indexing.
    pub fn delay(&self, i: usize) -> f64 {
        self.agents[i].tau
    }

    /// Dynamics of the agent at 0-based index `i`.
    ///
    /// # Panics
    /// If `i >= n_agents()`, like slice indexing.
    pub fn model(&self, i: usize) -> &dyn AgentModel {
        &*self.agents[i].model
    }

    /// The state messages of the current step, agent ids 1-based.
    pub fn states(&self) -> Vec<AgentState> {
        let mut out = Vec::with_capacity(self.agents.len());
        self.write_states(&mut out);
        out
    }

    /// Writes the current step's state messages into `out` (resized to `N`),
    /// reusing its allocations: no allocation once `out` has been filled once.
    pub fn write_states(&self, out: &mut Vec<AgentState>) {
        let n = self.agents.len();
        out.truncate(n);
        let (t, step, dim) = (self.time(), self.step, self.dim);
        let fill = |i: usize, a: &AgentSim, s: &mut AgentState| {
            let (p, v) = a.solver.state().split_at(dim);
            s.step = step;
            s.t = t;
            s.agent = i as u32 + 1;
            s.p.clear();
            s.p.extend_from_slice(p);
            s.v.clear();
            s.v.extend_from_slice(v);
        };
        match &self.pool {
            // Every state in place already: on the threads (a plain copy each).
            Some(pool) if out.len() == n => {
                use rayon::prelude::*;
                let task = n.div_ceil(4 * pool.current_num_threads()).clamp(1, 4 * AGENTS_PER_TASK);
                pool.install(|| {
                    out.par_chunks_mut(task).zip(self.agents.par_chunks(task)).enumerate().for_each(|(c, (o, a))| {
                        for (k, (s, a)) in o.iter_mut().zip(a).enumerate() {
                            fill(c * task + k, a, s);
                        }
                    })
                });
            }
            _ => {
                for (i, a) in self.agents.iter().enumerate() {
                    if let Some(s) = out.get_mut(i) {
                        fill(i, a, s);
                    } else {
                        let (p, v) = a.solver.state().split_at(dim);
                        out.push(AgentState { step, t, agent: i as u32 + 1, p: p.to_vec(), v: v.to_vec() });
                    }
                }
            }
        }
    }

    /// Integrates every agent from `t_k` to `t_{k+1}` with its control held
    /// (zero-order hold), and moves to step `k + 1`.
    ///
    /// `controls` must hold exactly one control per agent, in any order, for
    /// the current step `k`, with `d` finite entries; otherwise nothing is
    /// integrated and the error names the offending agent and the step.
    /// If an agent's state becomes non-finite, all agents are still
    /// integrated, the plant moves to `k + 1`, and
    /// [`PlantError::NonFiniteState`] names the first such agent.
    pub fn advance(&mut self, controls: &[AgentControl]) -> Result<(), PlantError> {
        let step = self.step;
        let n = self.agents.len();
        self.slot.fill(usize::MAX);
        for (ci, c) in controls.iter().enumerate() {
            let agent = c.agent;
            let idx = (agent as usize).wrapping_sub(1);
            if idx >= n {
                return Err(PlantError::UnknownAgent { agent, step, count: n });
            }
            if c.step != step {
                return Err(PlantError::WrongStep { agent, step, got: c.step });
            }
            if self.slot[idx] != usize::MAX {
                return Err(PlantError::DuplicateControl { agent, step });
            }
            if c.u.len() != self.dim {
                return Err(PlantError::ControlDimension { agent, step, expected: self.dim, got: c.u.len() });
            }
            if !c.u.iter().all(|x| x.is_finite()) {
                return Err(PlantError::NonFiniteControl { agent, step });
            }
            self.slot[idx] = ci;
        }
        if let Some(i) = self.slot.iter().position(|&s| s == usize::MAX) {
            return Err(PlantError::MissingControl { agent: i as u32 + 1, step });
        }

        // Specialize the per-agent right-hand side on the space dimension,
        // so its slicing and copies have constant lengths.
        let (dim, substeps) = (self.dim, self.substeps);
        // Returns the index (in `agents`) of the first agent left non-finite.
        let run = |agents: &mut [AgentSim], slot: &[usize]| {
            match dim {
                2 => integrate_period::<2>(agents, slot, controls, 2, substeps),
                3 => integrate_period::<3>(agents, slot, controls, 3, substeps),
                d => integrate_period::<0>(agents, slot, controls, d, substeps),
            }
            agents.iter().position(|a| !a.solver.state().iter().all(|x| x.is_finite()))
        };
        let first_bad = match &self.pool {
            Some(pool) => {
                use rayon::prelude::*;
                let task = n.div_ceil(4 * pool.current_num_threads()).clamp(1, AGENTS_PER_TASK);
                let (agents, slot) = (&mut self.agents, &self.slot);
                pool.install(|| {
                    agents
                        .par_chunks_mut(task)
                        .zip(slot.par_chunks(task))
                        .enumerate()
                        .filter_map(|(c, (a, s))| run(a, s).map(|k| c * task + k))
                        .min()
                })
            }
            _ => run(&mut self.agents, &self.slot),
        };
        self.step = step + 1;
        match first_bad {
            Some(i) => Err(PlantError::NonFiniteState { agent: i as u32 + 1, step: self.step, from: step }),
            None => Ok(()),
        }
    }
}

/// Integrates every agent over one control period with its held control
/// `controls[slot[i]].u`. `D` is the space dimension when known at compile
/// time, else 0 (then `dim` is used).
#[inline(always)]
fn integrate_period<const D: usize>(
    agents: &mut [AgentSim],
    slot: &[usize],
    controls: &[AgentControl],
    dim: usize,
    substeps: u32,
) {
    let d = if D == 0 { dim } else { D };
    for _ in 0..substeps {
        // Read every agent's delayed values first: independent loads from
        // the history rings, so their cache misses overlap.
        for a in agents.iter_mut().filter(|a| !a.frozen) {
            a.solver.prepare_delayed();
        }
        for (a, &ci) in agents.iter_mut().zip(slot).filter(|(a, _)| !a.frozen) {
            let mut rhs = Rhs::<D> { model: &*a.model, u: &controls[ci].u[..d], cache: &mut a.cache, dim: d };
            a.solver.step_staged(&mut rhs);
        }
    }
}

/// One agent's right-hand side `[v; v̇]` of eq. (1) under its held control,
/// with the model's stage cache (kept in [`AgentSim`] from step to step).
struct Rhs<'a, const D: usize> {
    model: &'a dyn AgentModel,
    u: &'a [f64],
    cache: &'a mut [f64],
    dim: usize,
}

impl<const D: usize> StagedRhs for Rhs<'_, D> {
    #[inline(always)]
    fn eval(&mut self, t: f64, x: &[f64], xd: &[f64], unchanged: Unchanged, dx: &mut [f64]) {
        let d = if D == 0 { self.dim } else { D };
        let (p, v) = x[..2 * d].split_at(d);
        let (pd, vd) = xd[..2 * d].split_at(d);
        let (dp, dv) = dx[..2 * d].split_at_mut(d);
        dp.copy_from_slice(v);
        self.model.acceleration_staged(unchanged, t, p, v, pd, vd, self.u, self.cache, dv);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics::{table_i, DoubleIntegrator, PaperExample2Model};

    fn control(step: u64, agent: u32, u: Vec<f64>) -> AgentControl {
        let d = u.len();
        AgentControl { step, agent, u, s: vec![0.0; d], c: 0.0, w_norm: 0.0, ages: None }
    }

    fn paper_agents() -> Vec<PlantAgent> {
        let taus = [0.10, 0.18, 0.13, 0.12];
        let p0 = [[0.0, 1.0], [-0.2, 0.0], [0.2, -1.0], [0.3, 0.5]];
        let v0 = [[1.0, 1.5], [-1.0, 1.0], [1.0, -1.0], [0.5, 0.5]];
        (0..4).map(|i| PlantAgent::new(table_i(i + 1).unwrap(), taus[i], p0[i].to_vec(), v0[i].to_vec())).collect()
    }

    fn zero_controls(plant: &Plant) -> Vec<AgentControl> {
        (0..plant.n_agents()).map(|i| control(plant.step(), i as u32 + 1, vec![0.0; plant.dim()])).collect()
    }

    #[test]
    fn plant_double_integrator_constant_u_is_exact() {
        let (p0, v0, u) = ([1.0, -2.0, 0.5], [0.3, 0.1, -0.7], [0.2, -0.05, 0.01]);
        for method in [Method::Rk4, Method::Euler] {
            for tau in [0.0, 0.05] {
                let agent = PlantAgent::new(DoubleIntegrator { dim: 3 }, tau, p0.to_vec(), v0.to_vec());
                let mut plant = Plant::new(vec![agent], 0.01, 1, method).unwrap();
                for k in 0..1000u64 {
                    plant.advance(&[control(k, 1, u.to_vec())]).unwrap();
                }
                assert_eq!(plant.step(), 1000);
                let t = plant.time();
                assert!((t - 10.0).abs() < 1e-12);
                for j in 0..3 {
                    let p = p0[j] + v0[j] * t + 0.5 * u[j] * t * t;
                    let v = v0[j] + u[j] * t;
                    if method == Method::Rk4 {
                        assert!((plant.position(0)[j] - p).abs() < 1e-12, "{method:?} tau {tau}");
                        assert!((plant.velocity(0)[j] - v).abs() < 1e-12);
                    } else {
                        // Euler is exact for v only.
                        assert!((plant.velocity(0)[j] - v).abs() < 1e-12);
                    }
                }
            }
        }
    }

    #[test]
    fn plant_zoh_control_is_integrated_piecewise_exactly() {
        // u changes every step: over each period p gains v Δ + u Δ²/2 exactly.
        let dt = 0.02;
        for substeps in [1, 3] {
            let agent = PlantAgent::new(DoubleIntegrator { dim: 2 }, 0.07, vec![0.0, 1.0], vec![1.0, 0.0]);
            let mut plant = Plant::new(vec![agent], dt, substeps, Method::Rk4).unwrap();
            let (mut p, mut v) = ([0.0, 1.0], [1.0, 0.0]);
            for k in 0..500u64 {
                let kf = k as f64;
                let u = [(0.37 * kf).sin(), if k % 2 == 0 { 1.0 } else { -2.0 }];
                plant.advance(&[control(k, 1, u.to_vec())]).unwrap();
                for j in 0..2 {
                    p[j] += v[j] * dt + 0.5 * u[j] * dt * dt;
                    v[j] += u[j] * dt;
                }
                for j in 0..2 {
                    assert!((plant.position(0)[j] - p[j]).abs() < 1e-12, "step {k}");
                    assert!((plant.velocity(0)[j] - v[j]).abs() < 1e-12, "step {k}");
                }
            }
        }
    }

    /// Runs the four paper agents with u = 0 to `t_end` and returns the
    /// final states.
    fn run_paper_u0(dt: f64, substeps: u32, method: Method, t_end: f64) -> Vec<Vec<f64>> {
        let mut plant = Plant::new(paper_agents(), dt, substeps, method).unwrap();
        let steps = (t_end / dt).round() as u64;
        let mut controls = zero_controls(&plant);
        for k in 0..steps {
            for c in &mut controls {
                c.step = k;
            }
            plant.advance(&controls).unwrap();
        }
        (0..4).map(|i| [plant.position(i), plant.velocity(i)].concat()).collect()
    }

    fn max_diff(a: &[Vec<f64>], b: &[Vec<f64>]) -> f64 {
        a.iter().flatten().zip(b.iter().flatten()).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
    }

    #[test]
    fn plant_paper_model_delayed_converges_to_fine_reference() {
        // Δ = 0.012 makes τ_i / h off-grid, so delayed values are interpolated.
        let (dt, t_end) = (0.012, 0.6);
        let reference = run_paper_u0(dt / 10.0, 1, Method::Rk4, t_end);
        let reference_sub = run_paper_u0(dt, 10, Method::Rk4, t_end);
        // Substeps and a finer control period give the same grid with u = 0.
        assert!(max_diff(&reference, &reference_sub) < 1e-12);
        let e1 = max_diff(&run_paper_u0(dt, 1, Method::Rk4, t_end), &reference);
        let e2 = max_diff(&run_paper_u0(dt, 2, Method::Rk4, t_end), &reference);
        assert!(e1 < 1e-5, "e1 = {e1:e}");
        assert!(e1 / e2 > 10.0, "e1 = {e1:e}, e2 = {e2:e}");
        let eu1 = max_diff(&run_paper_u0(dt, 1, Method::Euler, t_end), &reference);
        let eu2 = max_diff(&run_paper_u0(dt, 2, Method::Euler, t_end), &reference);
        assert!(eu1 > 100.0 * e1);
        assert!((1.6..2.4).contains(&(eu1 / eu2)), "eu1 = {eu1:e}, eu2 = {eu2:e}");
        // The delay matters: the same run without delay is clearly different.
        let no_delay: Vec<PlantAgent> = paper_agents().into_iter().map(|a| PlantAgent { tau: 0.0, ..a }).collect();
        let mut plant = Plant::new(no_delay, dt, 1, Method::Rk4).unwrap();
        for k in 0..50u64 {
            let cs: Vec<_> = (1..=4).map(|a| control(k, a, vec![0.0; 2])).collect();
            plant.advance(&cs).unwrap();
        }
        let nd: Vec<Vec<f64>> = (0..4).map(|i| [plant.position(i), plant.velocity(i)].concat()).collect();
        assert!(max_diff(&nd, &reference) > 1e-3);
    }

    #[test]
    fn plant_history_before_zero_is_the_initial_state() {
        // Over [0, τ] the delayed term is h(x(0)), a constant: compare one
        // agent's first step with a hand-built ODE using that constant.
        let m = table_i(2).unwrap();
        let (p0, v0) = (vec![-0.2, 0.0], vec![-1.0, 1.0]);
        let mut plant =
            Plant::new(vec![PlantAgent::new(m, 0.18, p0.clone(), v0.clone())], 0.01, 1, Method::Rk4).unwrap();
        plant.advance(&[control(0, 1, vec![0.5, -0.5])]).unwrap();
        let hx0 = m.h(&p0, &v0);
        let mut ode =
            DdeSolver::with_constant_history(&[p0.clone(), v0.clone()].concat(), 0.01, 0.0, Method::Rk4).unwrap();
        ode.step(&mut |t: f64, x: &[f64], _xd: &[f64], dx: &mut [f64]| {
            let (p, v) = x.split_at(2);
            dx[..2].copy_from_slice(v);
            let mut a = [0.0; 2];
            m.acceleration(t, p, v, &[0.0; 2], &[0.0; 2], &[0.5, -0.5], &mut a);
            // acceleration with zero delayed state has h = 0; add h(x(0)).
            dx[2] = a[0] + hx0[0];
            dx[3] = a[1] + hx0[1];
        });
        let x: Vec<f64> = [plant.position(0), plant.velocity(0)].concat();
        assert!(max_diff(&[x], &[ode.state().to_vec()]) < 1e-14);
    }

    #[test]
    fn plant_states_messages_are_one_based_and_reuse_buffers() {
        let mut plant = Plant::new(paper_agents(), 0.001, 1, Method::Rk4).unwrap();
        let s = plant.states();
        assert_eq!(s.len(), 4);
        assert_eq!(s[2].agent, 3);
        assert_eq!(s[2].p, vec![0.2, -1.0]);
        assert_eq!(s[2].v, vec![1.0, -1.0]);
        assert_eq!((s[0].step, s[0].t), (0, 0.0));
        let mut buf = s;
        let ptr = buf[1].p.as_ptr();
        plant.advance(&zero_controls(&plant)).unwrap();
        plant.write_states(&mut buf);
        assert_eq!(buf.len(), 4);
        assert_eq!(buf[1].p.as_ptr(), ptr);
        assert_eq!((buf[1].step, buf[1].t), (1, 0.001));
        assert_eq!(buf[1].p, plant.position(1));
        assert_eq!(buf[1].v, plant.velocity(1));
        // An oversized buffer is truncated, an empty one filled.
        let mut big = plant.states();
        big.extend(plant.states());
        plant.write_states(&mut big);
        assert_eq!(big, plant.states());
        assert_eq!(plant.time(), 0.001);
    }

    #[test]
    fn plant_states_are_the_same_bits_on_any_number_of_threads() {
        // 70 agents (more than one task per thread), paper models with
        // their delays and double integrators, two substeps, a control that
        // changes every step.
        let agents = || -> Vec<PlantAgent> {
            (0..70)
                .map(|i| {
                    let (p0, v0) = (vec![0.1 * i as f64, -0.05 * i as f64], vec![0.2, -0.1]);
                    if i % 3 == 0 {
                        PlantAgent::new(DoubleIntegrator { dim: 2 }, 0.0, p0, v0)
                    } else {
                        PlantAgent::new(table_i(i % 4 + 1).unwrap(), 0.02 + 0.001 * i as f64, p0, v0)
                    }
                })
                .collect()
        };
        let run = |threads: usize| {
            let mut plant = Plant::new(agents(), 0.01, 2, Method::Rk4).unwrap();
            if threads > 1 {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                plant.set_pool(Some(Arc::new(pool)));
            }
            let mut trace = Vec::new();
            for k in 0..60u64 {
                let cs: Vec<_> =
                    (1..=70u32).map(|a| control(k, a, vec![(0.3 * (k + u64::from(a)) as f64).sin(), -0.2])).collect();
                plant.advance(&cs).unwrap();
                trace.extend(plant.states().iter().flat_map(|s| s.p.iter().chain(&s.v).map(|x| x.to_bits())));
            }
            trace
        };
        let one = run(1);
        assert_eq!(one.len(), 60 * 70 * 4);
        assert_eq!(run(2), one);
        assert_eq!(run(3), one);
        // A blow-up is named the same way: the first agent left non-finite.
        let pool = Arc::new(rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap());
        let mut plant = Plant::new(agents(), 0.01, 1, Method::Rk4).unwrap();
        plant.set_pool(Some(pool));
        let cs: Vec<_> = (1..=70u32).map(|a| control(0, a, vec![if a >= 50 { f64::MAX } else { 0.0 }, 0.0])).collect();
        assert_eq!(plant.advance(&cs), Err(PlantError::NonFiniteState { agent: 50, step: 1, from: 0 }));
    }

    #[test]
    fn plant_controls_may_come_in_any_order() {
        let mut a = Plant::new(paper_agents(), 0.01, 1, Method::Rk4).unwrap();
        let mut b = Plant::new(paper_agents(), 0.01, 1, Method::Rk4).unwrap();
        let cs: Vec<_> = (1..=4).map(|i| control(0, i, vec![i as f64, -(i as f64)])).collect();
        let rev: Vec<_> = cs.iter().rev().cloned().collect();
        a.advance(&cs).unwrap();
        b.advance(&rev).unwrap();
        assert_eq!(a.states(), b.states());
    }

    #[test]
    fn plant_bad_controls_name_the_agent_and_step() {
        let mut plant = Plant::new(paper_agents(), 0.01, 1, Method::Rk4).unwrap();
        plant.advance(&zero_controls(&plant)).unwrap();
        let before = plant.states();
        let good = zero_controls(&plant);
        assert_eq!(good[0].step, 1);

        let mut cs = good.clone();
        cs[2].step = 0;
        assert_eq!(plant.advance(&cs), Err(PlantError::WrongStep { agent: 3, step: 1, got: 0 }));
        let cs = vec![good[0].clone(), good[1].clone(), good[3].clone()];
        assert_eq!(plant.advance(&cs), Err(PlantError::MissingControl { agent: 3, step: 1 }));
        let mut cs = good.clone();
        cs[1].u = vec![0.0; 3];
        assert_eq!(plant.advance(&cs), Err(PlantError::ControlDimension { agent: 2, step: 1, expected: 2, got: 3 }));
        let mut cs = good.clone();
        cs.push(good[3].clone());
        assert_eq!(plant.advance(&cs), Err(PlantError::DuplicateControl { agent: 4, step: 1 }));
        let mut cs = good.clone();
        cs[0].agent = 5;
        assert_eq!(plant.advance(&cs), Err(PlantError::UnknownAgent { agent: 5, step: 1, count: 4 }));
        cs[0].agent = 0;
        assert!(matches!(plant.advance(&cs), Err(PlantError::UnknownAgent { agent: 0, .. })));
        let mut cs = good.clone();
        cs[3].u[1] = f64::NAN;
        assert_eq!(plant.advance(&cs), Err(PlantError::NonFiniteControl { agent: 4, step: 1 }));
        assert_eq!(plant.advance(&[]), Err(PlantError::MissingControl { agent: 1, step: 1 }));
        // Rejected controls leave the plant untouched.
        assert_eq!(plant.states(), before);
        let msg = PlantError::MissingControl { agent: 3, step: 1 }.to_string();
        assert!(msg.contains("agent 3") && msg.contains("step 1"), "{msg}");
        plant.advance(&good).unwrap();
        assert_eq!(plant.step(), 2);
    }

    #[test]
    fn plant_non_finite_state_names_agent_and_step() {
        let agents = vec![
            PlantAgent::new(DoubleIntegrator { dim: 2 }, 0.0, vec![0.0; 2], vec![0.0; 2]),
            PlantAgent::new(DoubleIntegrator { dim: 2 }, 0.0, vec![0.0; 2], vec![0.0; 2]),
        ];
        let mut plant = Plant::new(agents, 0.1, 1, Method::Rk4).unwrap();
        let cs = vec![control(0, 1, vec![1.0, 1.0]), control(0, 2, vec![f64::MAX, 0.0])];
        assert_eq!(plant.advance(&cs), Err(PlantError::NonFiniteState { agent: 2, step: 1, from: 0 }));
        assert_eq!(plant.step(), 1);
        assert!(plant.position(0).iter().all(|x| x.is_finite()));
        // A blow-up of the paper model is caught the same way.
        let m = PaperExample2Model { a1: 0.0, b1: 50.0, c1: 0.0, c2: 0.0, d1: 0.0, d2: 0.0 };
        let mut plant =
            Plant::new(vec![PlantAgent::new(m, 0.1, vec![0.0, 1.0], vec![0.0, 1.0])], 0.01, 1, Method::Rk4).unwrap();
        let err = (0..10_000u64).find_map(|k| plant.advance(&[control(k, 1, vec![0.0, 0.0])]).err()).unwrap();
        assert!(matches!(err, PlantError::NonFiniteState { agent: 1, .. }), "{err}");
    }

    #[test]
    fn plant_rejects_bad_configuration() {
        let di = |tau, p: Vec<f64>| PlantAgent::new(DoubleIntegrator { dim: 2 }, tau, p, vec![0.0; 2]);
        let ok = || vec![di(0.1, vec![0.0; 2]), di(0.1, vec![0.0; 2])];
        assert!(matches!(Plant::new(vec![], 0.01, 1, Method::Rk4), Err(PlantError::NoAgents)));
        assert!(matches!(Plant::new(ok(), 0.0, 1, Method::Rk4), Err(PlantError::InvalidControlPeriod { .. })));
        assert!(matches!(Plant::new(ok(), f64::NAN, 1, Method::Rk4), Err(PlantError::InvalidControlPeriod { .. })));
        assert!(matches!(Plant::new(ok(), 0.01, 0, Method::Rk4), Err(PlantError::ZeroSubsteps)));
        let r = Plant::new(vec![di(0.1, vec![0.0; 2]), di(0.1, vec![0.0; 3])], 0.01, 1, Method::Rk4);
        assert!(matches!(r, Err(PlantError::InitialStateDimension { agent: 2, expected: 2, p_len: 3, v_len: 2 })));
        let r = Plant::new(vec![di(0.1, vec![0.0; 2]), di(0.1, vec![f64::NAN, 0.0])], 0.01, 1, Method::Rk4);
        assert!(matches!(r, Err(PlantError::NonFiniteInitialState { agent: 2 })));
        let mixed =
            vec![di(0.1, vec![0.0; 2]), PlantAgent::new(DoubleIntegrator { dim: 3 }, 0.1, vec![0.0; 3], vec![0.0; 3])];
        assert!(matches!(
            Plant::new(mixed, 0.01, 1, Method::Rk4),
            Err(PlantError::MixedDimensions { agent: 2, dim: 3, expected: 2 })
        ));
        let zero = vec![PlantAgent::new(DoubleIntegrator { dim: 0 }, 0.1, vec![], vec![])];
        assert!(matches!(Plant::new(zero, 0.01, 1, Method::Rk4), Err(PlantError::ZeroDimension { agent: 1 })));
        // τ = 0.1 is fine with h = 0.01 but not with h = 0.2.
        let r = Plant::new(vec![di(0.3, vec![0.0; 2]), di(0.1, vec![0.0; 2])], 0.2, 1, Method::Rk4);
        assert!(matches!(r, Err(PlantError::Delay { agent: 2, cause: DdeError::DelayShorterThanStep { .. } })));
        // ...unless the period is split into substeps.
        assert!(Plant::new(vec![di(0.3, vec![0.0; 2]), di(0.1, vec![0.0; 2])], 0.2, 2, Method::Rk4).is_ok());
        let r = Plant::new(vec![di(-1.0, vec![0.0; 2])], 0.01, 1, Method::Rk4);
        assert!(matches!(r, Err(PlantError::Delay { agent: 1, cause: DdeError::InvalidDelay { .. } })));
    }
}
