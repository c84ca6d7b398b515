//! Target trajectories and the leader's broadcast (Assumption 5).
//!
//! The leader observes the target p_r(t) and agent 1's state and broadcasts
//! `e_r = p_r − p_1`, `ė_r = v_r − v_1` and `v_r` to all followers. The target's
//! acceleration v̇_r is *not* broadcast: followers cover it with `b sgn(s_i)`
//! (eq. 15-1, READING-NOTES item 9).
//!
//! Transcendental functions come from the pure-Rust `libm` crate throughout the
//! core, so results do not depend on the host's C library.

use crate::messages::{AgentState, LeaderBroadcast};
use serde::{Deserialize, Serialize};

/// A target trajectory p_r(t) with its velocity and acceleration (as the
/// scenario's `[target]` gives it, [`crate::scenario::RawTarget`]; it travels
/// in the leader's setup as it is: docs/wire.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Target {
    /// Example 2: `v_r = [0.2, 0.5 cos 2t]`, `p_r(0) = 0`, so
    /// `p_r = [0.2 t, 0.25 sin 2t]` and `v̇_r = [0, −sin 2t]` (2-D only).
    Paper {},
    /// Uniform circular motion in the x-y plane (z = center's z in 3-D).
    Circle {
        /// Centre.
        center: Vec<f64>,
        /// Radius in metres.
        radius: f64,
        /// Angular rate in rad/s.
        omega: f64,
        /// Phase at t = 0 in rad.
        phase: f64,
    },
    /// Straight line at constant velocity: `p_r = start + velocity t`.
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

/// Position, velocity and acceleration of the target at one time.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetState {
    /// p_r(t).
    pub p: Vec<f64>,
    /// v_r(t) = ṗ_r.
    pub v: Vec<f64>,
    /// v̇_r(t).
    pub a: Vec<f64>,
}

impl Target {
    /// The dimension this target lives in, when it fixes one.
    pub fn dim(&self) -> Option<usize> {
        match self {
            Target::Paper {} => Some(2),
            Target::Circle { center, .. } => Some(center.len()),
            Target::Line { start, .. } => Some(start.len()),
            Target::Fixed { position } => Some(position.len()),
        }
    }

    /// Evaluates the target at time t in dimension `dim`.
    pub fn eval(&self, t: f64, dim: usize) -> TargetState {
        let mut p = vec![0.0; dim];
        let mut v = vec![0.0; dim];
        let mut a = vec![0.0; dim];
        match self {
            Target::Paper {} => {
                p[0] = 0.2 * t;
                p[1] = 0.25 * libm::sin(2.0 * t);
                v[0] = 0.2;
                v[1] = 0.5 * libm::cos(2.0 * t);
                a[1] = -libm::sin(2.0 * t);
            }
            Target::Circle { center, radius, omega, phase } => {
                p.copy_from_slice(center);
                let th = omega * t + phase;
                let (s, c) = (libm::sin(th), libm::cos(th));
                p[0] += radius * c;
                p[1] += radius * s;
                v[0] = -radius * omega * s;
                v[1] = radius * omega * c;
                a[0] = -radius * omega * omega * c;
                a[1] = -radius * omega * omega * s;
            }
            Target::Line { start, velocity } => {
                for l in 0..dim {
                    p[l] = start[l] + velocity[l] * t;
                    v[l] = velocity[l];
                }
            }
            Target::Fixed { position } => p.copy_from_slice(position),
        }
        TargetState { p, v, a }
    }

    /// A bound on ‖v̇_r‖_∞ over all t, used to check b ≥ √(2N) ‖v̇_r‖_∞ (eq. 15-1).
    pub fn accel_bound(&self) -> f64 {
        match self {
            Target::Paper {} => 1.0,
            Target::Circle { radius, omega, .. } => radius.abs() * omega * omega,
            Target::Line { .. } | Target::Fixed { .. } => 0.0,
        }
    }
}

/// The leader process's logic: target plus agent 1's state in, broadcast out.
#[derive(Debug, Clone)]
pub struct Leader {
    target: Target,
    dim: usize,
    leader_agent: u32,
}

/// Why the leader could not broadcast.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LeaderError {
    /// The state is not agent 1's.
    #[error("leader: expected the state of agent {want}, got agent {got}")]
    WrongAgent {
        /// Expected id.
        want: u32,
        /// Received id.
        got: u32,
    },
    /// Wrong dimension.
    #[error("leader: state of agent {agent} has dimension {got}, expected {want}")]
    Dimension {
        /// Agent.
        agent: u32,
        /// Received.
        got: usize,
        /// Expected.
        want: usize,
    },
}

impl Leader {
    /// A leader tracking `target` in dimension `dim` through agent `leader_agent` (1-based; the paper's is 1).
    pub fn new(target: Target, dim: usize, leader_agent: u32) -> Self {
        Self { target, dim, leader_agent }
    }

    /// Tracks through agent `agent` from now on (a scenario event removed
    /// the one before: [`crate::events`]).
    pub fn track(&mut self, agent: u32) {
        self.leader_agent = agent;
    }

    /// The target trajectory.
    pub fn target(&self) -> &Target {
        &self.target
    }

    /// The broadcast `(e_r, ė_r, v_r)` for the step of `leader_state` (Assumption 5).
    pub fn broadcast(&self, leader_state: &AgentState) -> Result<LeaderBroadcast, LeaderError> {
        if leader_state.agent != self.leader_agent {
            return Err(LeaderError::WrongAgent { want: self.leader_agent, got: leader_state.agent });
        }
        if leader_state.p.len() != self.dim || leader_state.v.len() != self.dim {
            return Err(LeaderError::Dimension {
                agent: leader_state.agent,
                got: leader_state.p.len().max(leader_state.v.len()),
                want: self.dim,
            });
        }
        let target = self.target.eval(leader_state.t, self.dim);
        let e_r = target.p.iter().zip(&leader_state.p).map(|(r, p)| r - p).collect();
        let e_r_dot = target.v.iter().zip(&leader_state.v).map(|(r, v)| r - v).collect();
        Ok(LeaderBroadcast { step: leader_state.step, t: leader_state.t, e_r, e_r_dot, v_r: target.v })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn finite_difference_check(target: &Target, dim: usize) {
        let h = 1e-5;
        for k in 0..50 {
            let t = 0.37 * k as f64;
            let (m, z, pl) = (target.eval(t - h, dim), target.eval(t, dim), target.eval(t + h, dim));
            for l in 0..dim {
                let v = (pl.p[l] - m.p[l]) / (2.0 * h);
                let a = (pl.v[l] - m.v[l]) / (2.0 * h);
                assert!((v - z.v[l]).abs() < 1e-8, "{target:?} velocity at t={t}");
                assert!((a - z.a[l]).abs() < 1e-8, "{target:?} acceleration at t={t}");
                assert!(z.a[l].abs() <= target.accel_bound() + 1e-12);
            }
        }
    }

    #[test]
    fn targets_have_consistent_derivatives() {
        finite_difference_check(&Target::Paper {}, 2);
        finite_difference_check(
            &Target::Circle { center: vec![1.0, -1.0, 0.5], radius: 2.0, omega: 0.7, phase: 0.3 },
            3,
        );
        finite_difference_check(&Target::Line { start: vec![1.0, 2.0], velocity: vec![0.3, -0.1] }, 2);
        finite_difference_check(&Target::Fixed { position: vec![1.0, 2.0] }, 2);
    }

    #[test]
    fn broadcast_is_target_relative() {
        let leader = Leader::new(Target::Paper {}, 2, 1);
        let st = AgentState { step: 7, t: 0.5, agent: 1, p: vec![0.0, 1.0], v: vec![1.0, 1.5] };
        let b = leader.broadcast(&st).unwrap();
        assert_eq!(b.step, 7);
        assert!((b.e_r[0] - 0.1).abs() < 1e-15);
        assert!((b.e_r[1] - (0.25 * 1f64.sin() - 1.0)).abs() < 1e-15);
        assert!((b.v_r[1] - 0.5 * 1f64.cos()).abs() < 1e-15);
        assert!((b.e_r_dot[0] - (0.2 - 1.0)).abs() < 1e-15);
        let wrong = AgentState { agent: 2, ..st };
        assert!(leader.broadcast(&wrong).is_err());
    }
}
