//! Rigidity toolkit for distance-based formations in 2-D and 3-D.
//!
//! A framework is a graph `G = (V, E)` plus positions `p = (p_1, …, p_N)`,
//! `p_i ∈ R^d`. Positions are passed as one flat slice of length `N·d`; agent
//! `i` (0-based) sits at `positions[i*d..(i+1)*d]`. Vertices are 0-based in
//! code and printed 1-based in every message, as users count agents from 1.
//!
//! What is here, and where it comes from in the paper:
//! - the rigidity matrix `R(p)` and its normalized form `R̄(p)` (the lemma
//!   `diag(R̄ R̄^T) = 2`, label `L2` in the paper's source; Theorem 1;
//!   Example 1),
//! - singular values, `σ_min`/`σ_max` of `R̄(p)` with the bounds `√2`
//!   (Theorem 1) and `√(2N−2)` (Gershgorin remark),
//! - the numeric infinitesimal-rigidity test (the rank lemma, label `lem11`:
//!   `rank R(p) = 2N − 3` in 2-D, `3N − 6` in 3-D),
//! - the (2,3) pebble game for generic rigidity in the plane (Laman's theorem),
//! - Henneberg type-I constructions of minimally rigid graphs,
//! - a [`RigidityReport`] whose [`RigidityReport::problems`] says in words what
//!   is wrong with a graph/shape pair, for scenario validation.
//!
//! Rooms (private modules; every item is re-exported here, so the public path
//! is always `formation_core::rigidity::X`):
//! - `graph`: [`Graph`], [`GraphError`], [`RigidityError`], [`expected_rank`]
//!   and the checks of flat position slices;
//! - `matrix`: [`rigidity_matrix`], [`normalized_rigidity_matrix`],
//!   [`singular_values`], [`matrix_rank`], [`sigma_min_max`],
//!   [`is_infinitesimally_rigid`];
//! - `pebble`: [`pebble_game_2d`], [`PebbleReport`], [`is_minimally_rigid_2d`];
//! - `henneberg`: [`henneberg_minimally_rigid`], [`henneberg_random`] and their
//!   geometric helpers;
//! - `report`: [`RigidityReport`], [`rigidity_report`], [`flexible_message`];
//! - `sparse`: rank, `σ_min` and `σ_max` of large frameworks without a dense
//!   SVD ([`sparse_rigidity`], [`framework_rank`]): a pinned, RCM-ordered
//!   envelope `L D Lᵀ` of `R̄ᵀR̄` and shift-invert Lanczos, used above
//!   [`DENSE_MAX_AGENTS`] agents.

mod graph;
mod henneberg;
mod matrix;
mod pebble;
mod report;
mod sparse;
#[cfg(test)]
mod testutil;

pub use graph::{expected_rank, Graph, GraphError, RigidityError};
pub use henneberg::{henneberg_minimally_rigid, henneberg_random, GENERAL_POSITION_TOL};
pub use matrix::{
    is_infinitesimally_rigid, matrix_rank, normalized_rigidity_matrix, rigidity_matrix, sigma_min_max, singular_values,
    DEFAULT_RANK_TOL,
};
pub use pebble::{is_minimally_rigid_2d, pebble_game_2d, PebbleReport, EDGE_HINT_TRIES};
pub use report::{flexible_message, rigidity_report, RigidityReport};
pub use sparse::{framework_rank, sparse_rigidity, SparseRigidity, DENSE_MAX_AGENTS, SPARSE_PIVOT_TOL};
