//! The plain messages that plant, leader and agents exchange.
//!
//! The in-process engine and the Zenoh runtime pass exactly these values, so a
//! run gives the same numbers whichever carries them. Vectors are `Vec<f64>` of
//! length `d` (the space dimension, 2 or 3). Agent ids are 1-based, as in the
//! paper (agent 1 is the leader's partner that tracks the target), everywhere a
//! user sees them: messages, keys, CLI, CSV columns. Slices in code are 0-based.

use serde::{Deserialize, Serialize};

/// Plant → agent `agent`, its neighbours and the leader: the state at step `step`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentState {
    /// Control step index k (t = k · control period).
    pub step: u64,
    /// Simulated time t_k in seconds.
    pub t: f64,
    /// 1-based agent id.
    pub agent: u32,
    /// Position p_i(t_k).
    pub p: Vec<f64>,
    /// Velocity v_i(t_k).
    pub v: Vec<f64>,
}

/// Agent `agent` → plant: the control held over `[t_k, t_{k+1})`, with diagnostics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentControl {
    /// Control step index k this control answers.
    pub step: u64,
    /// 1-based agent id.
    pub agent: u32,
    /// Control input u_i (eq. 15_26).
    pub u: Vec<f64>,
    /// Sliding variable s_i = v_i − ν_i (eq. 10).
    pub s: Vec<f64>,
    /// Adaptive gain c_i(t) (eq. C).
    pub c: f64,
    /// Frobenius norm of the RBF weights ‖Ŵ_i‖_F (eq. 15_27).
    pub w_norm: f64,
}

/// Leader → agents: the target-relative state of Assumption 5 at step `step`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LeaderBroadcast {
    /// Control step index k.
    pub step: u64,
    /// Simulated time t_k in seconds.
    pub t: f64,
    /// Tracking error e_r = p_r − p_1.
    pub e_r: Vec<f64>,
    /// Its derivative ė_r = v_r − v_1.
    pub e_r_dot: Vec<f64>,
    /// Target velocity v_r = ṗ_r.
    pub v_r: Vec<f64>,
}

/// Lifecycle phase reported by the plant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Phase {
    /// Waiting at the startup barrier for leader and agents.
    Waiting,
    /// Stepping.
    Running,
    /// Horizon reached, results written.
    Done,
    /// Stopped on an error (a process died or timed out).
    Failed,
}

/// Plant → anyone watching: progress and headline metrics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlantStatus {
    /// Last completed control step.
    pub step: u64,
    /// Simulated time of that step.
    pub t: f64,
    /// Average distance error ζ(t) at that step.
    pub ade: f64,
    /// σ_min of the normalized rigidity matrix at that step (NaN when not computed).
    pub sigma_min: f64,
    /// Lifecycle phase.
    pub phase: Phase,
}
