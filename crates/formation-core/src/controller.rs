//! The local controller of one agent: eqs. (10), (15-1), (15_26), (C) and the
//! RBF tuner (15_27), with the dead zone Ω_φ.
//!
//! An [`AgentController`] is built from an [`AgentConfig`], which holds only
//! what agent i may know: its gains, `g_lower`, the known bound Υ_i, τ_M, its
//! neighbours and desired distances, and its NN settings. It cannot carry the
//! plant's model (f, g, h, w) or the true delays: those live in
//! [`crate::plant`]. Each step takes the agent's own state, its neighbours'
//! states and the leader's broadcast, and nothing else.

use crate::control_hook::{ControlHook, ControlInputs, HookSlot};
use crate::delay_robust::{DelayRobust, GainCaps, RobustSettings, RobustState};
use crate::messages::{AgentControl, AgentState, LeaderBroadcast};
use crate::rbf::{RbfBasis, RbfSpec, RbfWeights};
use serde::{Deserialize, Serialize};
use std::borrow::Borrow;

/// Which formation law the agent runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ControllerKind {
    /// Method 1, the paper's distance-based law on a rigid graph.
    #[default]
    Distance,
    /// Method 2, the displacement-based comparison (READING-NOTES item 13).
    ///
    /// Same backstepping design with the distance term
    /// `σ_i = Σ_j (p_ij/‖p_ij‖) e_ij` replaced by the Laplacian displacement term
    /// `σ_i = Σ_j (p_ij − p*_ij)`, `p*_ij = p*_i − p*_j` fixed offsets of the same
    /// shape on the same edges. Then `ν_i = −k_v σ_i + v_r + k_r e_r` and its
    /// derivative `σ̇_i = Σ_j v_ij`, so γ_i becomes `−k_v Σ_j v_ij − b sgn(s_i) + k_r ė_r`.
    Displacement,
}

/// Which printed form of eq. (15_26) to apply (READING-NOTES item 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ControlLaw {
    /// The form the proof substitutes (eq. 48_1):
    /// `u = −c s − Ŵᵀφ/g + (−σ + γ)/g − s⁻¹ Υ²/(2g)`.
    #[default]
    Proof,
    /// The form printed in eq. (15_26):
    /// `u = −c s − (Ŵᵀφ − σ + γ)/g − s⁻¹ Υ²/(2g)`.
    Printed,
}

/// Gains and switches of the local law, shared by all agents of a scenario
/// (the `[controller]` table; there are no per-agent gains).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControlGains {
    /// Distance/displacement gain k_v of u_s (eq. 10).
    pub k_v: f64,
    /// Tracking gain k_r (eq. 10).
    pub k_r: f64,
    /// Robust gain b ≥ √(2N) ‖v̇_r‖_∞ (eq. 15-1).
    pub b: f64,
    /// Γ_i of eq. (C).
    pub gamma: f64,
    /// k_c of eq. (C).
    pub k_c: f64,
    /// Lower bound g_lower of g_i's eigenvalues (Assumption 1; READING-NOTES item 3).
    pub g_lower: f64,
    /// Radius o_i of the dead zone Ω_φ where u_i = 0 (READING-NOTES item 7).
    pub dead_zone: f64,
    /// Boundary layer ε of `tanh(s/ε)`; 0 means the exact `sgn` (READING-NOTES item 11).
    pub sign_eps: f64,
    /// Printed or proof form of eq. (15_26).
    pub law: ControlLaw,
    /// Keep the Υ_i terms of eqs. (15_26) and (C) (off only for ablations).
    pub delay_compensation: bool,
    /// The delay-robust variant (`[controller.robust]`), `None`: the paper's law.
    pub robust: Option<RobustSettings>,
}

/// NN settings of one agent: basis, tuning gains, and the no-NN ablation switch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NnSettings {
    /// Basis shape.
    pub basis: RbfSpec,
    /// κ_i of eq. (15_27).
    pub kappa: f64,
    /// Π_i, with F_i = Π_i I (eq. 15_27).
    pub gain: f64,
    /// When false, Ŵ stays at 0 (ablation "no NN").
    pub enabled: bool,
}

/// One neighbour of agent i in the formation graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Neighbor {
    /// 1-based id of agent j.
    pub id: u32,
    /// Desired distance d_ij (eq. 15_2).
    pub distance: f64,
    /// Desired displacement p*_i − p*_j (Method 2 only).
    pub offset: Vec<f64>,
}

/// From step `step` on, agent i's neighbours and their desired distances
/// (a scenario event changed them: [`crate::events`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NeighborChange {
    /// The first step computed with them.
    pub step: u64,
    /// N_i from then on, in the order the states are taken.
    pub neighbors: Vec<Neighbor>,
}

/// Everything agent i may know, and nothing about the plant it controls.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentConfig {
    /// 1-based agent id.
    pub id: u32,
    /// Space dimension d.
    pub dim: usize,
    /// Control period Δ (the sampling period of this digital controller).
    pub control_period: f64,
    /// Known delay bound τ_M (Assumption 4).
    pub tau_max: f64,
    /// Weights of the known bound Υ_i(x) = ‖diag(w) p_i‖ (Assumption 2).
    pub upsilon_weights: Vec<f64>,
    /// Neighbours N_i with their desired distances.
    pub neighbors: Vec<Neighbor>,
    /// Formation law.
    pub kind: ControllerKind,
    /// Gains.
    pub gains: ControlGains,
    /// NN settings.
    pub nn: NnSettings,
}

/// Why a controller step was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControllerError {
    /// The own state is for another agent.
    #[error("agent {agent}: got the state of agent {got} as its own")]
    WrongAgent {
        /// This agent.
        agent: u32,
        /// The id in the message.
        got: u32,
    },
    /// A neighbour's state is missing or out of order.
    #[error("agent {agent}: neighbour {index} should be agent {want}, got agent {got}")]
    WrongNeighbor {
        /// This agent.
        agent: u32,
        /// Position in the neighbour list.
        index: usize,
        /// Expected id.
        want: u32,
        /// Received id.
        got: u32,
    },
    /// Inputs from different steps were mixed.
    #[error("agent {agent}: inputs for step {want} mixed with step {got}")]
    StepMismatch {
        /// This agent.
        agent: u32,
        /// The own state's step.
        want: u64,
        /// The offending step.
        got: u64,
    },
    /// Wrong vector length in an input.
    #[error("agent {agent}: a {what} vector has length {got}, expected {want}")]
    Dimension {
        /// This agent.
        agent: u32,
        /// Which input.
        what: &'static str,
        /// Received length.
        got: usize,
        /// Expected length.
        want: usize,
    },
    /// A plugged-in control law ([`crate::control_hook`]) failed.
    #[error("agent {agent}: step {step}: {message}")]
    Hook {
        /// This agent.
        agent: u32,
        /// The step of the control.
        step: u64,
        /// What the hook said.
        message: String,
    },
    /// Two neighbours coincide, so p_ij/‖p_ij‖ is undefined.
    #[error("agent {agent}: coincides with neighbour {neighbor} at step {step}")]
    Coincident {
        /// This agent.
        agent: u32,
        /// The neighbour.
        neighbor: u32,
        /// Step.
        step: u64,
    },
}

/// Sliding window of Υ_i² samples giving `∫_{t−τ_M}^t Υ_i²(x_i(z)) dz` (eq. C;
/// READING-NOTES item 10) by the trapezoid rule on the control grid.
///
/// History before t = 0 is the initial state (so Υ² is constant there).
/// A running sum keeps each update O(1).
#[derive(Debug, Clone)]
struct UpsilonWindow {
    samples: Vec<f64>,
    head: usize,
    /// Full intervals in the window and the fraction of one more.
    full: usize,
    frac: f64,
    dt: f64,
    /// Sum of the newest `full + 1` samples.
    sum: f64,
    started: bool,
}

impl UpsilonWindow {
    fn new(tau_max: f64, dt: f64) -> Self {
        let ratio = tau_max / dt;
        let full = (ratio + 1e-9).floor() as usize;
        let mut frac = ratio - full as f64;
        if frac < 1e-9 {
            frac = 0.0;
        }
        Self { samples: vec![0.0; full + 2], head: 0, full, frac, dt, sum: 0.0, started: false }
    }

    /// Sample `back` steps before the newest (`back` < the ring's length;
    /// a compare instead of `%`, whose division is most of an update).
    fn back(&self, back: usize) -> f64 {
        let n = self.samples.len();
        let i = self.head + n - back;
        self.samples[if i >= n { i - n } else { i }]
    }

    fn push(&mut self, value: f64) -> f64 {
        let n = self.samples.len();
        if !self.started {
            self.samples.iter_mut().for_each(|s| *s = value);
            self.sum = value * (self.full + 1) as f64;
            self.started = true;
        } else {
            let leaving = self.back(self.full);
            self.head = if self.head + 1 == n { 0 } else { self.head + 1 };
            self.samples[self.head] = value;
            self.sum += value - leaving;
        }
        self.integral()
    }

    fn integral(&self) -> f64 {
        let newest = self.back(0);
        let oldest_full = self.back(self.full);
        // Trapezoid over `full` intervals: Δ (Σ − (first + last)/2).
        let mut total = if self.full > 0 { self.dt * (self.sum - 0.5 * (newest + oldest_full)) } else { 0.0 };
        if self.frac > 0.0 {
            let older = self.back(self.full + 1);
            let at_edge = oldest_full + self.frac * (older - oldest_full);
            total += 0.5 * self.frac * self.dt * (oldest_full + at_edge);
        }
        total
    }
}

/// Everything a controller carries from step to step: Ŵ_i and the Υ_i²
/// window, bit for bit. With its [`AgentConfig`] it restores the controller
/// exactly (a restarted agent resumes with its learned weights).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControllerState {
    /// Ŵ_i, row-major (neurons × d).
    pub weights: Vec<f64>,
    /// The window's ring of Υ_i² samples.
    pub window_samples: Vec<f64>,
    /// Index of the newest sample in the ring.
    pub window_head: u64,
    /// The running sum of the window (kept, not recomputed: the same bits).
    pub window_sum: f64,
    /// A first sample was pushed.
    pub window_started: bool,
    /// The delay-robust variant's history (`None` for the paper's law).
    pub robust: Option<RobustState>,
}

/// Agent i's controller and NN weight tuner.
#[derive(Debug, Clone)]
pub struct AgentController {
    config: AgentConfig,
    basis: RbfBasis,
    weights: RbfWeights,
    window: UpsilonWindow,
    // Scratch, so a step allocates only its returned message.
    z: Vec<f64>,
    phi: Vec<f64>,
    nn_out: Vec<f64>,
    sigma: Vec<f64>,
    sigma_dot: Vec<f64>,
    robust: Option<DelayRobust>,
    /// A law plugged in after this one ([`AgentController::set_hook`]).
    hook: Option<HookSlot>,
}

/// Exact sign (ε = 0) or boundary layer tanh(x/ε).
fn sign(x: f64, eps: f64) -> f64 {
    if eps > 0.0 {
        libm::tanh(x / eps)
    } else if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}

impl AgentController {
    /// A controller with Ŵ_i(0) = 0 and an empty Υ window.
    pub fn new(config: AgentConfig) -> Self {
        let d = config.dim;
        let basis = RbfBasis::new(&config.nn.basis, 3 * d);
        let weights = RbfWeights::zeros(basis.len(), d);
        let window = UpsilonWindow::new(config.tau_max, config.control_period);
        let robust =
            config.gains.robust.clone().map(|r| DelayRobust::new(r, config.control_period, config.gains.g_lower, d));
        Self {
            robust,
            hook: None,
            basis,
            weights,
            window,
            z: vec![0.0; 3 * d],
            phi: vec![0.0; config.nn.basis.neurons],
            nn_out: vec![0.0; d],
            sigma: vec![0.0; d],
            sigma_dot: vec![0.0; d],
            config,
        }
    }

    /// The configuration this controller runs.
    pub fn config(&self) -> &AgentConfig {
        &self.config
    }

    /// Agent i's neighbours change (a scenario event: [`crate::events`]):
    /// the law sums over `neighbors` from the next step on; the RBF weights,
    /// c_i and the Υ window are the agent's own and carry over.
    pub fn set_neighbors(&mut self, neighbors: Vec<Neighbor>) {
        self.config.neighbors = neighbors;
    }

    /// Current RBF weights Ŵ_i.
    pub fn weights(&self) -> &RbfWeights {
        &self.weights
    }

    /// The state to save for a restart.
    pub fn state(&self) -> ControllerState {
        ControllerState {
            weights: self.weights.as_slice().to_vec(),
            window_samples: self.window.samples.clone(),
            window_head: self.window.head as u64,
            window_sum: self.window.sum,
            window_started: self.window.started,
            robust: self.robust.as_ref().map(|r| r.state.clone()),
        }
    }

    /// The controller of `config` in a saved `state`; `None` when the state
    /// does not fit the configuration (another basis size, dimension or τ_M).
    pub fn restore(config: AgentConfig, state: &ControllerState) -> Option<Self> {
        let mut c = Self::new(config);
        let neurons = c.basis.len();
        c.weights = RbfWeights::from_values(state.weights.clone(), neurons, c.config.dim)?;
        if state.window_samples.len() != c.window.samples.len() || state.window_head as usize >= c.window.samples.len()
        {
            return None;
        }
        c.window.samples.clone_from(&state.window_samples);
        c.window.head = state.window_head as usize;
        c.window.sum = state.window_sum;
        c.window.started = state.window_started;
        match (&mut c.robust, &state.robust) {
            (Some(r), Some(saved)) if saved.disturbance.len() == c.config.dim => r.state.clone_from(saved),
            (None, None) => {}
            _ => return None,
        }
        Some(c)
    }

    /// Plugs `hook` in after the law: from now on it may change every u_i
    /// this controller computes ([`crate::control_hook`]). Replaces any hook before.
    pub fn set_hook(&mut self, hook: Box<dyn ControlHook>) {
        self.hook = Some(HookSlot(std::sync::Arc::new(std::sync::Mutex::new(hook))));
    }

    /// Runs the hook, if any, on the control the law just wrote into `out`.
    fn hooked<N: Borrow<AgentState>>(
        &self,
        own: &AgentState,
        neighbors: &[N],
        broadcast: &LeaderBroadcast,
        out: &mut AgentControl,
    ) -> Result<(), ControllerError> {
        let Some(HookSlot(hook)) = &self.hook else { return Ok(()) };
        let nbrs: Vec<&AgentState> = neighbors.iter().map(Borrow::borrow).collect();
        let AgentControl { u, s, c, w_norm, step, .. } = out;
        let inputs =
            ControlInputs { config: &self.config, own, neighbors: &nbrs, broadcast, s, c: *c, w_norm: *w_norm };
        let agent = self.config.id;
        let fail = |message: String| ControllerError::Hook { agent, step: *step, message };
        let mut hook = hook.lock().map_err(|_| fail("the control hook panicked before".into()))?;
        hook.control(&inputs, u).map_err(fail)?;
        if let Some(x) = u.iter().find(|x| !x.is_finite()) {
            return Err(fail(format!("the control hook returned a non-finite control value {x}")));
        }
        Ok(())
    }

    fn check_len(&self, what: &'static str, v: &[f64]) -> Result<(), ControllerError> {
        if v.len() == self.config.dim {
            Ok(())
        } else {
            Err(ControllerError::Dimension { agent: self.config.id, what, got: v.len(), want: self.config.dim })
        }
    }

    fn check_inputs<N: Borrow<AgentState>>(
        &self,
        own: &AgentState,
        neighbors: &[N],
        broadcast: &LeaderBroadcast,
        same_step: bool,
    ) -> Result<(), ControllerError> {
        let id = self.config.id;
        if own.agent != id {
            return Err(ControllerError::WrongAgent { agent: id, got: own.agent });
        }
        self.check_len("position", &own.p)?;
        self.check_len("velocity", &own.v)?;
        if same_step && broadcast.step != own.step {
            return Err(ControllerError::StepMismatch { agent: id, want: own.step, got: broadcast.step });
        }
        self.check_len("e_r", &broadcast.e_r)?;
        self.check_len("e_r_dot", &broadcast.e_r_dot)?;
        self.check_len("v_r", &broadcast.v_r)?;
        if neighbors.len() != self.config.neighbors.len() {
            let index = neighbors.len().min(self.config.neighbors.len());
            let want = self.config.neighbors.get(index).map_or(0, |n| n.id);
            let got = neighbors.get(index).map_or(0, |n| n.borrow().agent);
            return Err(ControllerError::WrongNeighbor { agent: id, index, want, got });
        }
        for (index, (spec, st)) in self.config.neighbors.iter().zip(neighbors).enumerate() {
            let st = st.borrow();
            if st.agent != spec.id {
                return Err(ControllerError::WrongNeighbor { agent: id, index, want: spec.id, got: st.agent });
            }
            if same_step && st.step != own.step {
                return Err(ControllerError::StepMismatch { agent: id, want: own.step, got: st.step });
            }
            self.check_len("neighbour position", &st.p)?;
            self.check_len("neighbour velocity", &st.v)?;
        }
        Ok(())
    }

    /// One control step at t_k: returns u_i (held by the plant over
    /// `[t_k, t_{k+1})`) and diagnostics, and advances Ŵ_i by eq. (15_27).
    ///
    /// `neighbors` must list the states of N_i in the order of
    /// [`AgentConfig::neighbors`], all for the same step as `own` and `broadcast`.
    pub fn step<N: Borrow<AgentState>>(
        &mut self,
        own: &AgentState,
        neighbors: &[N],
        broadcast: &LeaderBroadcast,
    ) -> Result<AgentControl, ControllerError> {
        let mut out = AgentControl { step: 0, agent: 0, u: Vec::new(), s: Vec::new(), c: 0.0, w_norm: 0.0, ages: None };
        self.step_into(own, neighbors, broadcast, &mut out)?;
        Ok(out)
    }

    /// [`AgentController::step`] writing into `out`, reusing its vectors (the
    /// engine's hot path allocates nothing per step).
    pub fn step_into<N: Borrow<AgentState>>(
        &mut self,
        own: &AgentState,
        neighbors: &[N],
        broadcast: &LeaderBroadcast,
        out: &mut AgentControl,
    ) -> Result<(), ControllerError> {
        if self.robust.is_none() {
            self.check_inputs(own, neighbors, broadcast, true)?;
        }
        self.step_into_checked(own, neighbors, broadcast, out)
    }

    /// [`AgentController::step_into`] on inputs the caller has already
    /// checked as `step_into` checks them (ids, order, one step, the
    /// dimension: the agent machine's in-place delivery does), so the law
    /// runs without checking them again; the delay-robust variant checks
    /// anyway (its inputs are of several steps).
    pub(crate) fn step_into_checked<N: Borrow<AgentState>>(
        &mut self,
        own: &AgentState,
        neighbors: &[N],
        broadcast: &LeaderBroadcast,
        out: &mut AgentControl,
    ) -> Result<(), ControllerError> {
        if self.robust.is_some() {
            return self.step_at(own.t, own, neighbors, broadcast, out);
        }
        debug_assert!(self.check_inputs(own, neighbors, broadcast, true).is_ok());
        self.law(own, neighbors, broadcast, None, out)?;
        self.hooked(own, neighbors, broadcast, out)
    }

    /// The delay-robust variant's step at `now`, the plant time as the
    /// driver knows it: each input is used at its own sampling time (its `t`,
    /// any step), predicted to the instant the control acts, with the gains
    /// bounded by the measured loop delay ([`crate::delay_robust`]). For the
    /// paper's law (no `robust` settings) this is [`AgentController::step_into`]
    /// and `now` is not used.
    pub fn step_at<N: Borrow<AgentState>>(
        &mut self,
        now: f64,
        own: &AgentState,
        neighbors: &[N],
        broadcast: &LeaderBroadcast,
        out: &mut AgentControl,
    ) -> Result<(), ControllerError> {
        let Some(mut robust) = self.robust.take() else {
            return self.step_into(own, neighbors, broadcast, out);
        };
        let result = self.check_inputs(own, neighbors, broadcast, false).and_then(|()| {
            let nbrs: Vec<&AgentState> = neighbors.iter().map(Borrow::borrow).collect();
            let (caps, predicted) = robust.begin(now, own, &nbrs, broadcast, self.config.gains.b);
            match predicted {
                Some(p) => self.law(&p.own, &p.neighbors, &p.broadcast, Some(caps), out),
                None => self.law(own, &nbrs, broadcast, Some(caps), out),
            }
            .and_then(|()| self.hooked(own, &nbrs, broadcast, out))
        });
        if result.is_ok() {
            robust.sent(now, &out.u);
            out.step = own.step;
        }
        self.robust = Some(robust);
        result
    }

    /// Eqs. (10), (15-1), (15_26), (C), (15_27) on inputs of one instant; with
    /// `caps`, the total gain on s_i and the boundary layer bounded. The
    /// plane and space are compiled for their dimension (loops unrolled, no
    /// bounds checks in them); every dimension computes the same operations
    /// in the same order, so the bits do not depend on the dispatch.
    fn law<N: Borrow<AgentState>>(
        &mut self,
        own: &AgentState,
        neighbors: &[N],
        broadcast: &LeaderBroadcast,
        caps: Option<GainCaps>,
        out: &mut AgentControl,
    ) -> Result<(), ControllerError> {
        match self.config.dim {
            2 => self.law_in::<N, 2>(own, neighbors, broadcast, caps, out),
            3 => self.law_in::<N, 3>(own, neighbors, broadcast, caps, out),
            _ => self.law_in::<N, 0>(own, neighbors, broadcast, caps, out),
        }
    }

    /// [`AgentController::law`] in dimension `D` (`0`: the configuration's).
    fn law_in<N: Borrow<AgentState>, const D: usize>(
        &mut self,
        own: &AgentState,
        neighbors: &[N],
        broadcast: &LeaderBroadcast,
        caps: Option<GainCaps>,
        out: &mut AgentControl,
    ) -> Result<(), ControllerError> {
        let d = if D == 0 { self.config.dim } else { D };
        let g = &self.config.gains;
        let (p, v) = (&own.p[..d], &own.v[..d]);
        let (v_r, e_r, e_r_dot) = (&broadcast.v_r[..d], &broadcast.e_r[..d], &broadcast.e_r_dot[..d]);
        let sigma = &mut self.sigma[..d];
        let sigma_dot = &mut self.sigma_dot[..d];

        // σ_i and its derivative σ̇_i (the bracket of eq. 15-1).
        sigma.iter_mut().for_each(|x| *x = 0.0);
        sigma_dot.iter_mut().for_each(|x| *x = 0.0);
        for (spec, nb) in self.config.neighbors.iter().zip(neighbors) {
            let nb = nb.borrow();
            let (np, nv) = (&nb.p[..d], &nb.v[..d]);
            match self.config.kind {
                ControllerKind::Distance => {
                    let mut norm_sq = 0.0;
                    let mut pv = 0.0;
                    for l in 0..d {
                        let pij = p[l] - np[l];
                        norm_sq += pij * pij;
                        pv += pij * (v[l] - nv[l]);
                    }
                    let norm = norm_sq.sqrt();
                    if norm == 0.0 {
                        return Err(ControllerError::Coincident {
                            agent: self.config.id,
                            neighbor: spec.id,
                            step: own.step,
                        });
                    }
                    let e = norm - spec.distance; // e_ij (Section III)
                    let e_dot = pv / norm; // eq. (4)
                    let norm_cubed = norm_sq * norm;
                    for l in 0..d {
                        let pij = p[l] - np[l];
                        let vij = v[l] - nv[l];
                        sigma[l] += pij / norm * e;
                        sigma_dot[l] += ((vij * e + e_dot * pij) * norm_sq - pv * pij * e) / norm_cubed;
                    }
                }
                ControllerKind::Displacement => {
                    let offset = &spec.offset[..d];
                    for l in 0..d {
                        sigma[l] += (p[l] - np[l]) - offset[l];
                        sigma_dot[l] += v[l] - nv[l];
                    }
                }
            }
        }

        // s_i = v_i + k_v σ_i − (v_r + k_r e_r)  (eq. 10); k_v bounded by the
        // delay in the robust variant.
        let k_v = caps.map_or(g.k_v, |c| g.k_v.min(c.k_v));
        out.s.clear();
        out.s.resize(d, 0.0);
        let s = &mut out.s[..d];
        let mut s_norm_sq = 0.0;
        for l in 0..d {
            s[l] = v[l] + k_v * sigma[l] - (v_r[l] + g.k_r * e_r[l]);
            s_norm_sq += s[l] * s[l];
        }
        let s_norm = s_norm_sq.sqrt();

        // Υ_i² now, and its window integral over [t − τ_M, t].
        let upsilon_sq: f64 = self.config.upsilon_weights.iter().zip(p).map(|(w, x)| (w * x) * (w * x)).sum();
        let window_integral = self.window.push(upsilon_sq);

        // φ_i(z), z = [p_i, v_i, s_i] (READING-NOTES item 5).
        self.z[..d].copy_from_slice(p);
        self.z[d..2 * d].copy_from_slice(v);
        self.z[2 * d..].copy_from_slice(s);
        self.basis.eval(&self.z, &mut self.phi);
        self.weights.output(&self.phi, &mut self.nn_out);
        let nn_out = &self.nn_out[..d];

        out.u.clear();
        out.u.resize(d, 0.0);
        let u = &mut out.u[..d];
        let mut c = 0.0;
        if s_norm >= g.dead_zone && s_norm > 0.0 {
            let inv_g = 1.0 / g.g_lower;
            let delay_term = if g.delay_compensation { window_integral / (2.0 * s_norm_sq) } else { 0.0 };
            // eq. (C)
            c = g.gamma * inv_g * (delay_term + 1.0 + g.k_c / (2.0 * g.gamma));
            let mut upsilon_gain = if g.delay_compensation { 0.5 * inv_g * upsilon_sq / s_norm_sq } else { 0.0 };
            let mut sign_eps = g.sign_eps;
            if let Some(caps) = caps {
                // The delay-robust bound on the loop gain (crate::delay_robust).
                let total = c + upsilon_gain;
                if total > caps.s_gain {
                    let scale = caps.s_gain / total;
                    c *= scale;
                    upsilon_gain *= scale;
                }
                sign_eps = sign_eps.max(caps.sign_eps);
            }
            for l in 0..d {
                // γ_i (eq. 15-1), with v̇_r replaced by the robust term −b sgn(s_i).
                let gamma_i = -k_v * sigma_dot[l] - g.b * sign(s[l], sign_eps) + g.k_r * e_r_dot[l];
                let formation = match g.law {
                    ControlLaw::Proof => inv_g * (-sigma[l] + gamma_i),
                    ControlLaw::Printed => -inv_g * (-sigma[l] + gamma_i),
                };
                // eq. (15_26); s⁻¹ = s/‖s‖².
                u[l] = -c * s[l] - inv_g * nn_out[l] + formation - upsilon_gain * s[l];
            }
        }

        if self.config.nn.enabled {
            let nn = &self.config.nn;
            self.weights.tune(&self.phi, &out.s, nn.gain, nn.kappa, self.config.control_period);
        }
        out.step = own.step;
        out.agent = self.config.id;
        out.c = c;
        out.w_norm = self.weights.frobenius_norm();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rbf::RbfWeights;

    fn window(tau: f64, dt: f64) -> UpsilonWindow {
        UpsilonWindow::new(tau, dt)
    }

    #[test]
    fn window_integrates_constant_history() {
        let mut w = window(0.2, 0.001);
        let got = w.push(3.0);
        assert!((got - 0.6).abs() < 1e-12, "{got}");
    }

    #[test]
    fn window_integrates_a_ramp_exactly() {
        // Υ² = t on a grid with Δ = 0.01 and τ_M = 0.155 (not a multiple of Δ):
        // after t ≥ τ_M, ∫_{t−τ}^t z dz = τ t − τ²/2.
        let (tau, dt) = (0.155, 0.01);
        let mut w = window(tau, dt);
        let mut got = 0.0;
        for k in 0..=100 {
            got = w.push(k as f64 * dt);
        }
        let t = 1.0;
        let want = tau * t - tau * tau / 2.0;
        assert!((got - want).abs() < 1e-12, "{got} vs {want}");
    }

    #[test]
    fn sign_is_exact_at_eps_zero_and_smooth_otherwise() {
        assert_eq!(sign(0.3, 0.0), 1.0);
        assert_eq!(sign(-1e-300, 0.0), -1.0);
        assert_eq!(sign(0.0, 0.0), 0.0);
        assert!((sign(0.01, 0.01) - 1f64.tanh()).abs() < 1e-15);
    }

    // ---- the control law, equation by equation ---------------------------

    /// Gains of the hand-worked example (not the paper's: round numbers).
    fn test_gains() -> ControlGains {
        ControlGains {
            k_v: 2.0,
            k_r: 1.0,
            b: 0.5,
            gamma: 2.0,
            k_c: 4.0,
            g_lower: 0.5,
            dead_zone: 0.01,
            sign_eps: 0.0,
            law: ControlLaw::Proof,
            delay_compensation: true,
            robust: None,
        }
    }

    fn test_nn() -> NnSettings {
        NnSettings {
            basis: RbfSpec { neurons: 9, center_min: -2.0, center_max: 2.0, width: 2.0 },
            kappa: 2.5,
            gain: 10.0,
            enabled: true,
        }
    }

    /// Agent 2 with neighbours `(id, d_ij, p*_i − p*_j)`, Δ = 0.01, τ_M = 0.2
    /// (20 whole control periods), Υ weights `(2, 4[, 1])`.
    fn test_config(kind: ControllerKind, dim: usize, neighbors: &[(u32, f64, &[f64])]) -> AgentConfig {
        AgentConfig {
            id: 2,
            dim,
            control_period: 0.01,
            tau_max: 0.2,
            upsilon_weights: [2.0, 4.0, 1.0][..dim].to_vec(),
            neighbors: neighbors
                .iter()
                .map(|&(id, distance, offset)| Neighbor { id, distance, offset: offset.to_vec() })
                .collect(),
            kind,
            gains: test_gains(),
            nn: test_nn(),
        }
    }

    fn agent(step: u64, agent: u32, p: &[f64], v: &[f64]) -> AgentState {
        AgentState { step, t: step as f64 * 0.01, agent, p: p.to_vec(), v: v.to_vec() }
    }

    fn leader(step: u64, e_r: &[f64], e_r_dot: &[f64], v_r: &[f64]) -> LeaderBroadcast {
        LeaderBroadcast { step, t: step as f64 * 0.01, e_r: e_r.to_vec(), e_r_dot: e_r_dot.to_vec(), v_r: v_r.to_vec() }
    }

    fn run(ctrl: &mut AgentController, own: &AgentState, nbrs: &[AgentState], bc: &LeaderBroadcast) -> AgentControl {
        let refs: Vec<&AgentState> = nbrs.iter().collect();
        ctrl.step(own, &refs, bc).unwrap()
    }

    /// σ_i recovered from the public output s_i = v_i + k_v σ_i − (v_r + k_r e_r) (eq. 10).
    fn sigma_from_s(cfg: &AgentConfig, own: &AgentState, nbrs: &[AgentState], bc: &LeaderBroadcast) -> Vec<f64> {
        let out = run(&mut AgentController::new(cfg.clone()), own, nbrs, bc);
        let g = &cfg.gains;
        (0..cfg.dim).map(|l| (out.s[l] - own.v[l] + bc.v_r[l] + g.k_r * bc.e_r[l]) / g.k_v).collect()
    }

    /// Moves a state along p(t + h) = p + h v (velocity held).
    fn moved(st: &AgentState, h: f64) -> AgentState {
        let p: Vec<f64> = st.p.iter().zip(&st.v).map(|(p, v)| p + h * v).collect();
        AgentState { p, ..st.clone() }
    }

    /// Checks the controller's σ̇_i (the bracket of eq. 15-1) against a central
    /// difference of σ_i along p(t + h) = p + h v, σ_i read from the public s_i.
    fn check_sigma_dot(cfg: &AgentConfig, own: &AgentState, nbrs: &[AgentState], bc: &LeaderBroadcast) {
        let mut ctrl = AgentController::new(cfg.clone());
        run(&mut ctrl, own, nbrs, bc);
        let sigma_dot = ctrl.sigma_dot.clone();
        // The scratch σ is the one s_i was built from.
        for (a, b) in ctrl.sigma.iter().zip(sigma_from_s(cfg, own, nbrs, bc)) {
            assert!((a - b).abs() < 1e-12, "{:?}", ctrl.sigma);
        }
        let h = 1e-5;
        let shift = |h: f64| (moved(own, h), nbrs.iter().map(|n| moved(n, h)).collect::<Vec<_>>());
        let (own_p, nbrs_p) = shift(h);
        let (own_m, nbrs_m) = shift(-h);
        let plus = sigma_from_s(cfg, &own_p, &nbrs_p, bc);
        let minus = sigma_from_s(cfg, &own_m, &nbrs_m, bc);
        for l in 0..cfg.dim {
            let fd = (plus[l] - minus[l]) / (2.0 * h);
            assert!(
                (fd - sigma_dot[l]).abs() < 1e-7 * (1.0 + fd.abs()),
                "{:?}, axis {l}: σ̇ = {} vs finite difference {fd}",
                cfg.kind,
                sigma_dot[l]
            );
        }
        // Not vacuous: σ̇ really varies along the motion.
        assert!(sigma_dot.iter().any(|x| x.abs() > 0.1), "{sigma_dot:?}");
    }

    #[test]
    fn controller_sigma_dot_matches_finite_difference_distance() {
        // 2-D, three neighbours at generic positions, all moving.
        let cfg = test_config(ControllerKind::Distance, 2, &[(1, 1.0, &[]), (3, 1.5, &[]), (4, 0.8, &[])]);
        let own = agent(0, 2, &[0.3, -0.2], &[0.7, 0.4]);
        let nbrs = [
            agent(0, 1, &[1.2, 0.5], &[-0.3, 0.2]),
            agent(0, 3, &[-0.8, 0.9], &[0.1, -0.6]),
            agent(0, 4, &[0.1, -1.4], &[0.5, 0.5]),
        ];
        let bc = leader(0, &[0.1, -0.3], &[0.2, 0.1], &[0.2, 0.5]);
        check_sigma_dot(&cfg, &own, &nbrs, &bc);
        // 3-D, two neighbours.
        let cfg = test_config(ControllerKind::Distance, 3, &[(1, 1.0, &[]), (3, 2.0, &[])]);
        let own = agent(0, 2, &[0.3, -0.2, 0.5], &[0.7, 0.4, -0.9]);
        let nbrs =
            [agent(0, 1, &[1.2, 0.5, -0.4], &[-0.3, 0.2, 0.6]), agent(0, 3, &[-0.8, 0.9, 1.1], &[0.1, -0.6, 0.3])];
        let bc = leader(0, &[0.1, -0.3, 0.2], &[0.2, 0.1, 0.0], &[0.2, 0.5, -0.1]);
        check_sigma_dot(&cfg, &own, &nbrs, &bc);
    }

    #[test]
    fn controller_sigma_dot_matches_finite_difference_displacement() {
        let cfg = test_config(
            ControllerKind::Displacement,
            2,
            &[(1, 1.0, &[1.0, 0.0]), (3, 1.0, &[0.0, -1.0]), (4, 1.5, &[-1.0, -1.0])],
        );
        let own = agent(0, 2, &[0.3, -0.2], &[0.7, 0.4]);
        let nbrs = [
            agent(0, 1, &[1.2, 0.5], &[-0.3, 0.2]),
            agent(0, 3, &[-0.8, 0.9], &[0.1, -0.6]),
            agent(0, 4, &[0.1, -1.4], &[0.5, 0.5]),
        ];
        let bc = leader(0, &[0.1, -0.3], &[0.2, 0.1], &[0.2, 0.5]);
        check_sigma_dot(&cfg, &own, &nbrs, &bc);
        // Method 2's σ is Σ_j (p_ij − p*_ij); by hand:
        // (−0.9−1, −0.7) + (1.1, −1.1+1) + (0.2+1, 1.2+1) = (0.4, 1.4);
        // σ̇ = Σ_j v_ij = (1, 0.2) + (0.6, 1) + (0.2, −0.1) = (1.8, 1.1).
        let mut ctrl = AgentController::new(cfg.clone());
        run(&mut ctrl, &own, &nbrs, &bc);
        for (got, want) in ctrl.sigma.iter().zip([0.4, 1.4]).chain(ctrl.sigma_dot.iter().zip([1.8, 1.1])) {
            assert!((got - want).abs() < 1e-12, "{:?} {:?}", ctrl.sigma, ctrl.sigma_dot);
        }
    }

    /// The hand-worked state of `controller_u_hand_worked_*`: agent 2 at
    /// p = (1, 0.5), v = (0.5, 0); neighbour 1 at (0, 0.5) at rest with
    /// d = 0.5; neighbour 3 at (1, 2.5) moving (0, 1) with d = 1.
    fn hand_state(step: u64, v: &[f64]) -> (AgentConfig, AgentState, [AgentState; 2], LeaderBroadcast) {
        let cfg = test_config(ControllerKind::Distance, 2, &[(1, 0.5, &[]), (3, 1.0, &[])]);
        let own = agent(step, 2, &[1.0, 0.5], v);
        let nbrs = [agent(step, 1, &[0.0, 0.5], &[0.0, 0.0]), agent(step, 3, &[1.0, 2.5], &[0.0, 1.0])];
        let bc = leader(step, &[0.1, -0.2], &[0.2, 0.1], &[0.3, 0.4]);
        (cfg, own, nbrs, bc)
    }

    #[test]
    fn controller_u_hand_worked_first_step_proof_and_printed() {
        // Edge (2,1): p_ij = (1, 0), ‖p_ij‖ = 1, e = 0.5, v_ij = (0.5, 0), ė = 0.5 (eq. 4).
        //   σ term (p/‖p‖) e = (0.5, 0);
        //   σ̇ term ((v e + ė p)‖p‖² − (pᵀv) p e)/‖p‖³ = (0.25 + 0.5 − 0.25, 0) = (0.5, 0).
        // Edge (2,3): p_ij = (0, −2), ‖p_ij‖ = 2, e = 1, v_ij = (0.5, −1), pᵀv = 2, ė = 1.
        //   σ term = (0, −1);
        //   σ̇ term = ((0.5, −1 − 2)·4 − 2 (0, −2))/8 = (2, −8)/8 = (0.25, −1).
        // σ = (0.5, −1), σ̇ = (0.75, −1).
        // s = v + k_v σ − (v_r + k_r e_r) = (0.5, 0) + (1, −2) − (0.4, 0.2) = (1.1, −2.2)   (eq. 10)
        // ‖s‖² = 6.05 = 121/20.
        // Υ² = (2·1)² + (4·0.5)² = 8; first step, so the history is constant and
        // ∫_{t−τ_M}^t Υ² dz = τ_M Υ² = 0.2·8 = 1.6.
        // c = Γ/g (∫/(2‖s‖²) + 1 + k_c/(2Γ)) = 4 (1.6/12.1 + 2) = 1032/121   (eq. C)
        // γ = −k_v σ̇ − b sgn(s) + k_r ė_r = (−1.5, 2) + (−0.5, 0.5) + (0.2, 0.1) = (−1.8, 2.6)   (eq. 15-1)
        // γ − σ = (−2.3, 3.6);  (γ − σ)/g = (−4.6, 7.2).
        // Ŵ = 0, so Ŵᵀφ = 0.
        // −c s = (−1032/110, 1032/55) = (−516/55, 1032/55).
        // s⁻¹ Υ²/(2g) = s Υ²/(2 g ‖s‖²) = (160/121) s = (16/11, −32/11) = (80/55, −160/55).
        // Proof form:   u = −c s + (γ − σ)/g − s⁻¹Υ²/(2g) = (−849/55, 1588/55)
        // Printed form: u = −c s − (γ − σ)/g − s⁻¹Υ²/(2g) = (−343/55,  796/55)
        let (mut cfg, own, nbrs, bc) = hand_state(0, &[0.5, 0.0]);
        let close = |got: f64, want: f64| (got - want).abs() <= 1e-12 * (1.0 + want.abs());
        let mut outs = Vec::new();
        for (law, want_u) in
            [(ControlLaw::Proof, [-849.0 / 55.0, 1588.0 / 55.0]), (ControlLaw::Printed, [-343.0 / 55.0, 796.0 / 55.0])]
        {
            cfg.gains.law = law;
            let mut ctrl = AgentController::new(cfg.clone());
            let out = run(&mut ctrl, &own, &nbrs, &bc);
            assert!(close(out.s[0], 1.1) && close(out.s[1], -2.2), "{law:?}: s = {:?}", out.s);
            assert!(close(out.c, 1032.0 / 121.0), "{law:?}: c = {}", out.c);
            assert!(close(out.u[0], want_u[0]) && close(out.u[1], want_u[1]), "{law:?}: u = {:?} vs {want_u:?}", out.u);
            // Ŵ(0) = 0 was used; after the step Ŵ = Δ Π φ sᵀ (eq. 15_27, one Euler step from 0),
            // so ‖Ŵ‖_F = Δ Π ‖φ‖ ‖s‖.
            let mut phi = vec![0.0; 9];
            RbfBasis::new(&cfg.nn.basis, 6).eval(&[1.0, 0.5, 0.5, 0.0, out.s[0], out.s[1]], &mut phi);
            let phi_norm = phi.iter().map(|x| x * x).sum::<f64>().sqrt();
            let want_w = 0.01 * 10.0 * phi_norm * 6.05f64.sqrt();
            assert!(close(out.w_norm, want_w) && want_w > 0.0, "{law:?}: ‖Ŵ‖ = {} vs {want_w}", out.w_norm);
            // Second step at the same state: the window still holds Υ² = 8 only, so c
            // is unchanged, and now Ŵᵀφ = Δ Π φᵀφ s, entering u as −Ŵᵀφ/g under both laws.
            let (_, own1, nbrs1, bc1) = hand_state(1, &[0.5, 0.0]);
            let second = run(&mut ctrl, &own1, &nbrs1, &bc1);
            assert!(close(second.c, 1032.0 / 121.0), "{law:?}: c = {}", second.c);
            for l in 0..2 {
                let want = out.u[l] - 0.01 * 10.0 * phi_norm * phi_norm * out.s[l] / 0.5;
                assert!(close(second.u[l], want), "{law:?}, axis {l}: u = {:?}, want {want}", second.u);
            }
            outs.push(out);
        }
        // The two forms differ exactly by the sign of the (γ − σ)/g term:
        // u_proof − u_printed = 2 (γ − σ)/g = (−9.2, 14.4), and their mean is the
        // common part −c s − Ŵᵀφ/g − s⁻¹Υ²/(2g).
        let (proof, printed) = (&outs[0], &outs[1]);
        for (l, (gs, common)) in [(-2.3 / 0.5, -516.0 / 55.0 - 80.0 / 55.0), (3.6 / 0.5, 1032.0 / 55.0 + 160.0 / 55.0)]
            .into_iter()
            .enumerate()
        {
            assert!(close(proof.u[l] - printed.u[l], 2.0 * gs), "axis {l}");
            assert!(close(0.5 * (proof.u[l] + printed.u[l]), common), "axis {l}");
        }
        assert_eq!((proof.s.clone(), proof.c, proof.w_norm), (printed.s.clone(), printed.c, printed.w_norm));
    }

    /// The law compiled for its dimension and the one for any dimension give
    /// the same bits, step after step (weights and window carried along).
    #[test]
    fn the_law_is_the_same_bits_compiled_for_its_dimension_or_not() {
        for (kind, dim) in
            [(ControllerKind::Distance, 2), (ControllerKind::Distance, 3), (ControllerKind::Displacement, 2)]
        {
            let cfg = test_config(kind, dim, &[(1, 1.0, &[1.0, 0.5, 0.2][..dim]), (3, 1.4, &[-0.3, 1.0, 0.1][..dim])]);
            let (mut fixed, mut any) = (AgentController::new(cfg.clone()), AgentController::new(cfg));
            for step in 0..20u64 {
                let k = step as f64;
                let own = agent(step, 2, &[0.1 * k, 0.3, -0.2][..dim], &[0.5, -0.1 * k, 0.05][..dim]);
                let nbrs = [
                    agent(step, 1, &[1.2, 0.4 + 0.05 * k, 0.3][..dim], &[0.2, 0.1, -0.3][..dim]),
                    agent(step, 3, &[-0.4, 1.1, 0.6 - 0.02 * k][..dim], &[-0.1, 0.3, 0.2][..dim]),
                ];
                let bc = leader(step, &[0.3, -0.2, 0.1][..dim], &[0.05, 0.1, 0.0][..dim], &[0.2, 0.5, -0.1][..dim]);
                let mut a = AgentControl::zero(0, 0, 0);
                let mut b = AgentControl::zero(0, 0, 0);
                match dim {
                    2 => fixed.law_in::<_, 2>(&own, &nbrs, &bc, None, &mut a).unwrap(),
                    _ => fixed.law_in::<_, 3>(&own, &nbrs, &bc, None, &mut a).unwrap(),
                }
                any.law_in::<_, 0>(&own, &nbrs, &bc, None, &mut b).unwrap();
                assert_eq!(a, b, "{kind:?} in {dim}-D, step {step}");
                assert!(a.u.iter().any(|&x| x != 0.0), "{kind:?} in {dim}-D, step {step}: a control");
            }
            assert_eq!(fixed.weights(), any.weights(), "{kind:?} in {dim}-D");
        }
    }

    #[test]
    fn controller_dead_zone_zeroes_u_and_c_but_tunes_weights() {
        // Choose v so that s = v + k_v σ − (v_r + k_r e_r) = (0.003, −0.004), ‖s‖ = 0.005 < o = 0.01.
        // σ = (0.5, −1) as in the hand-worked state (σ does not depend on v).
        let v = [0.4 - 1.0 + 0.003, 0.2 + 2.0 - 0.004];
        let (cfg, _, _, _) = hand_state(0, &v);
        let mut ctrl = AgentController::new(cfg.clone());
        let mut last = ctrl.weights().clone();
        assert!(last.as_slice().iter().all(|&w| w == 0.0));
        for step in 0..5 {
            let (_, own, nbrs, bc) = hand_state(step, &v);
            let out = run(&mut ctrl, &own, &nbrs, &bc);
            let s_norm = out.s.iter().map(|x| x * x).sum::<f64>().sqrt();
            assert!((s_norm - 0.005).abs() < 1e-12, "‖s‖ = {s_norm}");
            assert_eq!(out.u, vec![0.0, 0.0], "step {step}: u inside Ω_φ");
            assert_eq!(out.c, 0.0, "step {step}: c inside Ω_φ");
            // Ŵ still follows eq. (15_27).
            let now = ctrl.weights().clone();
            assert_ne!(now, last, "step {step}: Ŵ did not tune");
            assert!(out.w_norm > 0.0 && out.w_norm == now.frobenius_norm());
            last = now;
        }
        // Just outside the zone (‖s‖ = 0.02) the law is on again.
        let v_out = [0.4 - 1.0 + 0.012, 0.2 + 2.0 - 0.016];
        let (_, own, nbrs, bc) = hand_state(0, &v_out);
        let out = run(&mut AgentController::new(cfg), &own, &nbrs, &bc);
        assert!(out.c > 0.0 && out.u.iter().any(|&x| x != 0.0), "{out:?}");
    }

    /// A short closed trajectory: agent 2 and its neighbours drift with fixed
    /// velocities, the leader's broadcast varies; returns every step's output.
    fn drive(cfg: &AgentConfig, steps: u64) -> Vec<(AgentControl, RbfWeights)> {
        let mut ctrl = AgentController::new(cfg.clone());
        let mut out = Vec::new();
        for k in 0..steps {
            let t = k as f64 * 0.01;
            let own = agent(k, 2, &[1.0 + 0.3 * t, 0.5 - 0.2 * t], &[0.3, -0.2]);
            let nbrs = [agent(k, 1, &[0.1 * t, 0.5], &[0.1, 0.0]), agent(k, 3, &[1.0, 2.5 + 0.4 * t], &[0.0, 0.4])];
            let bc = leader(k, &[0.1 - 0.05 * t, -0.2], &[-0.05, 0.1 * t.cos()], &[0.2, 0.5 * (2.0 * t).cos()]);
            let o = run(&mut ctrl, &own, &nbrs, &bc);
            out.push((o, ctrl.weights().clone()));
        }
        out
    }

    #[test]
    fn controller_ablation_no_nn_keeps_weights_zero() {
        let mut off = test_config(ControllerKind::Distance, 2, &[(1, 0.5, &[]), (3, 1.0, &[])]);
        off.nn.enabled = false;
        let on = AgentConfig { nn: NnSettings { enabled: true, ..off.nn.clone() }, ..off.clone() };
        // The same law with Ŵ pinned at 0 another way: tuning gain Π = 0.
        let frozen = AgentConfig { nn: NnSettings { enabled: true, gain: 0.0, ..off.nn.clone() }, ..off.clone() };
        let steps = 300;
        let (a, b, c) = (drive(&off, steps), drive(&on, steps), drive(&frozen, steps));
        for (k, ((off_k, w_off), (frozen_k, _))) in a.iter().zip(&c).enumerate() {
            assert!(w_off.as_slice().iter().all(|&w| w == 0.0), "step {k}: Ŵ ≠ 0");
            assert_eq!(off_k.w_norm, 0.0, "step {k}");
            // Ŵ ≡ 0 is the ablation's only effect.
            assert_eq!(off_k, frozen_k, "step {k}");
        }
        // Not vacuous: with the NN on, the same run tunes Ŵ and that changes u.
        assert_eq!(a[0].0.u, b[0].0.u, "Ŵ(0) = 0 in both");
        assert!(b.iter().skip(1).all(|(o, _)| o.w_norm > 0.0));
        assert!(a.iter().zip(&b).skip(1).all(|((x, _), (y, _))| x.u != y.u));
    }

    #[test]
    fn controller_ablation_no_delay_compensation_drops_the_upsilon_terms() {
        let mut off = test_config(ControllerKind::Distance, 2, &[(1, 0.5, &[]), (3, 1.0, &[])]);
        off.gains.delay_compensation = false;
        // The law with Υ ≡ 0 (all weights 0), compensation nominally on.
        let mut zero_upsilon = off.clone();
        zero_upsilon.gains.delay_compensation = true;
        zero_upsilon.upsilon_weights = vec![0.0, 0.0];
        let on = AgentConfig { gains: ControlGains { delay_compensation: true, ..off.gains.clone() }, ..off.clone() };
        let steps = 300;
        let (a, b, c) = (drive(&off, steps), drive(&zero_upsilon, steps), drive(&on, steps));
        let g = &off.gains;
        let c_no_delay = g.gamma / g.g_lower * (1.0 + g.k_c / (2.0 * g.gamma));
        for (k, ((x, _), (y, _))) in a.iter().zip(&b).enumerate() {
            assert_eq!(x, y, "step {k}");
            assert_eq!(x.c, c_no_delay, "step {k}: c keeps only Γ/g (1 + k_c/(2Γ))");
        }
        // Not vacuous: with the Υ terms on, c and u differ at every step.
        for (k, ((x, _), (z, _))) in a.iter().zip(&c).enumerate() {
            assert!(z.c > x.c, "step {k}: {} vs {}", z.c, x.c);
            assert!(x.u.iter().zip(&z.u).all(|(p, q)| p != q), "step {k}");
        }
    }

    // ---- a control law plugged in (crate::control_hook) ------------------

    /// Agent 2 of a square with neighbours 1 and 3, ten steps of one trajectory.
    fn hooked_steps(hook: Option<Box<dyn ControlHook>>) -> Result<Vec<AgentControl>, ControllerError> {
        let cfg = test_config(ControllerKind::Distance, 2, &[(1, 1.0, &[0.0, 0.0]), (3, 1.0, &[0.0, 0.0])]);
        let mut ctrl = AgentController::new(cfg);
        if let Some(h) = hook {
            ctrl.set_hook(h);
        }
        (0..10u64)
            .map(|k| {
                let x = k as f64 * 0.01;
                let own = agent(k, 2, &[1.2 + x, 0.1], &[0.3, -0.2]);
                let nbrs = [agent(k, 1, &[0.0, 0.0], &[0.1, 0.0]), agent(k, 3, &[1.0, 1.1 - x], &[0.0, 0.2])];
                let refs: Vec<&AgentState> = nbrs.iter().collect();
                ctrl.step(&own, &refs, &leader(k, &[0.5, -0.5], &[0.1, 0.0], &[1.0, 0.0]))
            })
            .collect()
    }

    #[test]
    fn a_hook_that_keeps_u_changes_nothing_and_one_that_adds_is_sent() {
        let plain = hooked_steps(None).unwrap();
        let mut seen = Vec::new();
        let same = hooked_steps(Some(Box::new(move |i: &ControlInputs<'_>, _: &mut [f64]| {
            seen.push((i.own.step, i.neighbors.iter().map(|n| n.agent).collect::<Vec<_>>()));
            assert_eq!(seen.last().unwrap().1, [1, 3], "neighbours in configuration order");
            Ok(())
        })))
        .unwrap();
        assert_eq!(plain, same);
        let added = hooked_steps(Some(Box::new(|i: &ControlInputs<'_>, u: &mut [f64]| {
            u[0] += 1.0 + i.own.step as f64;
            Ok(())
        })))
        .unwrap();
        for (k, (a, b)) in plain.iter().zip(&added).enumerate() {
            assert_eq!(b.u[0], a.u[0] + 1.0 + k as f64);
            assert_eq!((b.u[1], &b.s, b.c, b.w_norm), (a.u[1], &a.s, a.c, a.w_norm), "only u changes");
        }
    }

    #[test]
    fn a_failing_or_non_finite_hook_stops_the_agent_with_its_reason() {
        let failing = |i: &ControlInputs<'_>, _: &mut [f64]| {
            if i.own.step == 3 {
                Err("my law broke".to_string())
            } else {
                Ok(())
            }
        };
        let e = hooked_steps(Some(Box::new(failing))).unwrap_err();
        assert_eq!(e.to_string(), "agent 2: step 3: my law broke");
        let nan = |_: &ControlInputs<'_>, u: &mut [f64]| {
            u[1] = f64::NAN;
            Ok(())
        };
        let e = hooked_steps(Some(Box::new(nan))).unwrap_err();
        assert_eq!(e.to_string(), "agent 2: step 0: the control hook returned a non-finite control value NaN");
    }
}
