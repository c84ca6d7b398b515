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

use nalgebra::DMatrix;
use serde::Serialize;
use thiserror::Error;

/// Default relative tolerance of the numeric rank test: a singular value
/// counts as nonzero when it exceeds `DEFAULT_RANK_TOL · σ_max`.
pub const DEFAULT_RANK_TOL: f64 = 1e-9;

/// Tolerance of the general-position test of the Henneberg construction: the
/// sine of the angle between two anchor directions (2-D), or the normalized
/// volume of three (3-D), must exceed it for the anchors to be accepted.
pub const GENERAL_POSITION_TOL: f64 = 1e-9;

/// Relative distance (to the shape's extent) below which two agents of a
/// desired shape count as coincident in the Henneberg construction.
const COINCIDENCE_REL_TOL: f64 = 1e-12;

/// Largest number of QR iterations the SVD may take per singular value before
/// it gives up (finite input converges in a handful).
const SVD_ITER_PER_VALUE: usize = 1000;

/// Why a graph could not be built.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum GraphError {
    /// A formation graph needs at least one agent.
    #[error("a formation graph needs at least one agent")]
    NoVertices,
    /// An edge joins an agent to itself.
    #[error(
        "edge #{} = ({}, {}) is a self-loop: an agent cannot keep a distance to itself",
        .index + 1, .i + 1, .i + 1
    )]
    SelfLoop {
        /// 0-based position of the edge in the edge list.
        index: usize,
        /// 0-based vertex.
        i: usize,
    },
    /// An edge names a vertex that does not exist.
    #[error(
        "edge #{} = ({}, {}) names agent {}, but the graph has only {n} agents (numbered 1 to {n})",
        .index + 1, .i + 1, .j + 1, .vertex + 1
    )]
    VertexOutOfRange {
        /// 0-based position of the edge in the edge list.
        index: usize,
        /// 0-based first endpoint as given.
        i: usize,
        /// 0-based second endpoint as given.
        j: usize,
        /// 0-based offending endpoint.
        vertex: usize,
        /// Number of vertices of the graph.
        n: usize,
    },
    /// The same undirected edge appears twice (in either orientation).
    #[error(
        "edge #{} = ({}, {}) duplicates edge #{} = ({}, {}): edges are undirected and listed once",
        .index + 1, .i + 1, .j + 1, .first_index + 1, .first.0 + 1, .first.1 + 1
    )]
    DuplicateEdge {
        /// 0-based position of the repeated edge in the edge list.
        index: usize,
        /// 0-based first endpoint of the repeated edge.
        i: usize,
        /// 0-based second endpoint of the repeated edge.
        j: usize,
        /// 0-based position of the earlier copy.
        first_index: usize,
        /// The earlier copy, 0-based, as it was given.
        first: (usize, usize),
    },
}

/// Why a rigidity computation or construction could not be done.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum RigidityError {
    /// Only planar and spatial formations are supported (the paper's `d ∈ {2, 3}`).
    #[error("dimension {dim} is not supported: positions must be 2-D or 3-D")]
    UnsupportedDimension {
        /// The dimension asked for.
        dim: usize,
    },
    /// The flat position slice does not hold `n·dim` numbers.
    #[error("expected {n} agents × {dim} coordinates = {expected} numbers, got {got}")]
    PositionLength {
        /// Number of agents.
        n: usize,
        /// Space dimension.
        dim: usize,
        /// `n·dim`.
        expected: usize,
        /// Length of the slice passed.
        got: usize,
    },
    /// The flat position slice is not a whole number of `dim`-vectors.
    #[error("{got} coordinates are not a whole number of {dim}-D positions")]
    RaggedPositions {
        /// Space dimension.
        dim: usize,
        /// Length of the slice passed.
        got: usize,
    },
    /// A coordinate is NaN or infinite.
    #[error("the position of agent {} is not finite", .agent + 1)]
    NonFinitePosition {
        /// 0-based agent.
        agent: usize,
    },
    /// The two endpoints of an edge coincide, so `p_ij/‖p_ij‖` is undefined.
    #[error(
        "agents {} and {} of edge ({}, {}) are at the same position: the normalized rigidity matrix is undefined",
        .i + 1, .j + 1, .i + 1, .j + 1
    )]
    CoincidentEndpoints {
        /// 0-based first endpoint.
        i: usize,
        /// 0-based second endpoint.
        j: usize,
    },
    /// Two agents of a desired shape coincide.
    #[error("agents {} and {} are at the same position in the desired shape", .i + 1, .j + 1)]
    CoincidentAgents {
        /// 0-based earlier agent.
        i: usize,
        /// 0-based later agent.
        j: usize,
    },
    /// In the Henneberg construction, all agents lie on one line, so agent
    /// `vertex` (the first that could not be attached) cannot be.
    #[error(
        "all agents lie on one line: agent {} cannot be attached rigidly \
         (in {dim}-D it needs {dim} other agents not on a line with it); move agents off the line",
        .vertex + 1
    )]
    Collinear {
        /// 0-based agent that could not be attached.
        vertex: usize,
        /// Space dimension.
        dim: usize,
    },
    /// In the 3-D Henneberg construction, all agents lie in one plane, so
    /// agent `vertex` (the first that could not be attached) cannot be.
    #[error(
        "all agents lie in one plane: agent {} cannot be attached rigidly \
         (in 3-D it needs 3 other agents not coplanar with it); move agents off the plane",
        .vertex + 1
    )]
    Coplanar {
        /// 0-based agent that could not be attached.
        vertex: usize,
    },
    /// The graph itself is invalid.
    #[error(transparent)]
    Graph(#[from] GraphError),
}

/// An undirected formation graph on vertices `0..n`.
///
/// The edge order is kept as given: it is the row order of `R(p)` and the
/// order of every per-edge output (desired distances, errors, redundant
/// edges).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Graph {
    n: usize,
    edges: Vec<(usize, usize)>,
    #[serde(skip)]
    neighbors: Vec<Vec<usize>>,
    #[serde(skip)]
    incident: Vec<Vec<usize>>,
}

impl Graph {
    /// Builds a graph on `n ≥ 1` vertices, rejecting self-loops, out-of-range
    /// vertices and duplicate edges (in either orientation); the error names
    /// the offending edge, 1-based.
    pub fn new(n: usize, edges: Vec<(usize, usize)>) -> Result<Graph, GraphError> {
        if n == 0 {
            return Err(GraphError::NoVertices);
        }
        let mut neighbors: Vec<Vec<usize>> = vec![Vec::new(); n];
        let mut incident: Vec<Vec<usize>> = vec![Vec::new(); n];
        for (index, &(i, j)) in edges.iter().enumerate() {
            if i >= n || j >= n {
                let vertex = if i >= n { i } else { j };
                return Err(GraphError::VertexOutOfRange { index, i, j, vertex, n });
            }
            if i == j {
                return Err(GraphError::SelfLoop { index, i });
            }
            // Scan the shorter adjacency list for an earlier copy.
            let (a, b) = if neighbors[i].len() <= neighbors[j].len() { (i, j) } else { (j, i) };
            if let Some(pos) = neighbors[a].iter().position(|&x| x == b) {
                let first_index = incident[a][pos];
                return Err(GraphError::DuplicateEdge { index, i, j, first_index, first: edges[first_index] });
            }
            neighbors[i].push(j);
            neighbors[j].push(i);
            incident[i].push(index);
            incident[j].push(index);
        }
        Ok(Graph { n, edges, neighbors, incident })
    }

    /// Number of vertices (agents) `N`.
    pub fn n(&self) -> usize {
        self.n
    }

    /// The edges, 0-based, in the order given (the row order of `R(p)`).
    pub fn edges(&self) -> &[(usize, usize)] {
        &self.edges
    }

    /// Number of edges `|E|`.
    pub fn edge_count(&self) -> usize {
        self.edges.len()
    }

    /// Neighbours `N_i` of vertex `i`, each listed once, in edge order; an
    /// empty slice for an out-of-range `i`.
    pub fn neighbors(&self, i: usize) -> &[usize] {
        self.neighbors.get(i).map_or(&[], Vec::as_slice)
    }

    /// Indices into [`Graph::edges`] of the edges at vertex `i`, parallel to
    /// [`Graph::neighbors`] (`neighbors(i)[k]` is joined to `i` by edge
    /// `incident_edges(i)[k]`), so a controller can find `d_ij`; empty for an
    /// out-of-range `i`.
    pub fn incident_edges(&self, i: usize) -> &[usize] {
        self.incident.get(i).map_or(&[], Vec::as_slice)
    }

    /// Index of the edge joining `i` and `j` (either orientation), if any.
    pub fn edge_index(&self, i: usize, j: usize) -> Option<usize> {
        let pos = self.neighbors(i).iter().position(|&x| x == j)?;
        Some(self.incident[i][pos])
    }
}

/// Rank an infinitesimally rigid framework of `n` vertices in `dim`-D must
/// reach: `dim·n − dim(dim+1)/2` when `n ≥ dim + 1`, else `n(n−1)/2` (a
/// simplex: every pair must be an independent edge).
pub fn expected_rank(n: usize, dim: usize) -> usize {
    if n > dim {
        dim * n - dim * (dim + 1) / 2
    } else {
        n * n.saturating_sub(1) / 2
    }
}

/// Checks `dim ∈ {2, 3}`, the slice length `n·dim` and finiteness.
fn check_positions(n: usize, positions: &[f64], dim: usize) -> Result<(), RigidityError> {
    if dim != 2 && dim != 3 {
        return Err(RigidityError::UnsupportedDimension { dim });
    }
    let expected = n.saturating_mul(dim);
    if positions.len() != expected {
        return Err(RigidityError::PositionLength { n, dim, expected, got: positions.len() });
    }
    if let Some(k) = positions.iter().position(|x| !x.is_finite()) {
        return Err(RigidityError::NonFinitePosition { agent: k / dim });
    }
    Ok(())
}

/// Number of agents in a flat position slice, checking `dim` and finiteness.
fn agents_in(positions: &[f64], dim: usize) -> Result<usize, RigidityError> {
    if dim != 2 && dim != 3 {
        return Err(RigidityError::UnsupportedDimension { dim });
    }
    if positions.len() % dim != 0 {
        return Err(RigidityError::RaggedPositions { dim, got: positions.len() });
    }
    let n = positions.len() / dim;
    check_positions(n, positions, dim)?;
    Ok(n)
}

fn point(positions: &[f64], dim: usize, i: usize) -> &[f64] {
    &positions[i * dim..(i + 1) * dim]
}

/// The rigidity matrix `R(p)` (`|E| × dN`): the row of edge `(i, j)` holds
/// `(p_i − p_j)^T` in block `i` and `−(p_i − p_j)^T` in block `j`, so that
/// `R(p) ṗ = 0` exactly for the first-order motions preserving all edge lengths.
pub fn rigidity_matrix(graph: &Graph, positions: &[f64], dim: usize) -> Result<DMatrix<f64>, RigidityError> {
    check_positions(graph.n(), positions, dim)?;
    let mut r = DMatrix::zeros(graph.edge_count(), graph.n() * dim);
    for (row, &(i, j)) in graph.edges().iter().enumerate() {
        let (pi, pj) = (point(positions, dim, i), point(positions, dim, j));
        for k in 0..dim {
            let d = pi[k] - pj[k];
            r[(row, i * dim + k)] = d;
            r[(row, j * dim + k)] = -d;
        }
    }
    Ok(r)
}

/// The normalized rigidity matrix `R̄(p)`: the row of edge `(i, j)` holds the
/// unit vector `p_ij/‖p_ij‖` in block `i` and its negative in block `j`.
///
/// The paper says "each row divided by the two-norm of that row", but its
/// lemma L2 (`diag(R̄ R̄^T) = 2`) and Example 1 (`σ = 1.848, …, 0.7654`) both
/// divide by `‖p_i − p_j‖`, which leaves rows of norm `√2`; that is what is
/// computed here. Errors with [`RigidityError::CoincidentEndpoints`] when an
/// edge's endpoints coincide.
pub fn normalized_rigidity_matrix(graph: &Graph, positions: &[f64], dim: usize) -> Result<DMatrix<f64>, RigidityError> {
    let mut r = rigidity_matrix(graph, positions, dim)?;
    for (row, &(i, j)) in graph.edges().iter().enumerate() {
        let (pi, pj) = (point(positions, dim, i), point(positions, dim, j));
        let len = pi.iter().zip(pj).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt();
        if len == 0.0 {
            return Err(RigidityError::CoincidentEndpoints { i, j });
        }
        r.row_mut(row).unscale_mut(len);
    }
    Ok(r)
}

/// Singular values of `m`, in descending order (`min(rows, cols)` of them;
/// none for an empty matrix). A matrix with a non-finite entry, or one whose
/// SVD does not converge, gives NaNs instead of hanging or panicking.
pub fn singular_values(m: &DMatrix<f64>) -> Vec<f64> {
    let count = m.nrows().min(m.ncols());
    if count == 0 {
        return Vec::new();
    }
    if m.iter().any(|x| !x.is_finite()) {
        return vec![f64::NAN; count];
    }
    let max_niter = SVD_ITER_PER_VALUE.saturating_mul(count);
    match m.clone().try_svd(false, false, f64::EPSILON * 5.0, max_niter) {
        Some(svd) => {
            let mut s: Vec<f64> = svd.singular_values.iter().copied().collect();
            s.sort_by(|a, b| b.total_cmp(a));
            s
        }
        None => vec![f64::NAN; count],
    }
}

/// Numeric rank of `m`: the number of singular values above
/// `rel_tol · σ_max` (0 for a zero or empty matrix).
pub fn matrix_rank(m: &DMatrix<f64>, rel_tol: f64) -> usize {
    rank_of(&singular_values(m), rel_tol)
}

fn rank_of(sv: &[f64], rel_tol: f64) -> usize {
    let max = sv.first().copied().unwrap_or(0.0);
    if max.is_nan() || max <= 0.0 {
        return 0;
    }
    sv.iter().filter(|&&s| s > rel_tol * max).count()
}

/// `(σ_min, σ_max)` of the normalized rigidity matrix `R̄(p)`.
///
/// `σ_min` is the `r`-th largest singular value with
/// `r = min(|E|, expected_rank(N, d))`: the smallest singular value an
/// infinitesimally rigid framework keeps away from zero. For a minimally
/// rigid graph `r = |E|`, so it is the smallest of the `|E|` singular values,
/// the quantity of Theorem 1 and Example 1; with redundant edges the extra
/// `|E| − r` values are zero whatever the shape and are skipped. `σ_min` drops
/// to (numerically) zero when the framework loses infinitesimal rigidity.
/// Both are 0 for a graph without edges.
pub fn sigma_min_max(graph: &Graph, positions: &[f64], dim: usize) -> Result<(f64, f64), RigidityError> {
    let sv = singular_values(&normalized_rigidity_matrix(graph, positions, dim)?);
    Ok(sigma_pair(&sv, graph, dim))
}

fn sigma_pair(sv: &[f64], graph: &Graph, dim: usize) -> (f64, f64) {
    let r = graph.edge_count().min(expected_rank(graph.n(), dim));
    if r == 0 || sv.is_empty() {
        return (0.0, 0.0);
    }
    (sv[r.min(sv.len()) - 1], sv[0])
}

/// Whether the framework is infinitesimally rigid: `rank R(p)` (with
/// relative tolerance `rel_tol`, see [`DEFAULT_RANK_TOL`]) reaches
/// [`expected_rank`]. Coincident endpoints are allowed (they only lower the rank).
pub fn is_infinitesimally_rigid(
    graph: &Graph,
    positions: &[f64],
    dim: usize,
    rel_tol: f64,
) -> Result<bool, RigidityError> {
    let r = rigidity_matrix(graph, positions, dim)?;
    Ok(matrix_rank(&r, rel_tol) == expected_rank(graph.n(), dim))
}

/// Result of the (2,3) pebble game on a graph (2-D generic rigidity).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct PebbleReport {
    /// Size of a largest (2,3)-sparse subset of the edges, taken greedily in
    /// edge order: the rank of `R(p)` at generic positions.
    pub independent_edges: usize,
    /// Generically rigid in the plane: `independent_edges` reaches
    /// [`expected_rank`]`(N, 2)` (`2N − 3` for `N ≥ 2`).
    pub rigid: bool,
    /// The whole edge set is (2,3)-sparse (no redundant edge).
    pub independent: bool,
    /// Edges (0-based, in edge order) that close a rigid subgraph already
    /// spanned by earlier edges; dropping them all leaves a maximal
    /// independent set.
    pub redundant_edges: Vec<(usize, usize)>,
    /// For a flexible graph, one missing edge (0-based) that would be
    /// independent of the others, i.e. remove a degree of freedom: a hint
    /// for the user. `None` when rigid, or when none was found among the
    /// first [`EDGE_HINT_TRIES`] candidate pairs.
    pub edge_hint: Option<(usize, usize)>,
}

/// How many non-edges [`pebble_game_2d`] tries when looking for an
/// [`PebbleReport::edge_hint`] (each try is one pebble search).
pub const EDGE_HINT_TRIES: usize = 10_000;

/// Working state of the pebble game: two pebbles per vertex, and every
/// accepted edge directed out of the vertex whose pebble covers it.
struct PebbleGame {
    pebbles: Vec<u8>,
    out: Vec<Vec<usize>>,
    seen: Vec<u32>,
    stamp: u32,
    parent: Vec<usize>,
    stack: Vec<usize>,
}

impl PebbleGame {
    fn new(n: usize) -> Self {
        PebbleGame {
            pebbles: vec![2; n],
            out: vec![Vec::new(); n],
            seen: vec![0; n],
            stamp: 0,
            parent: vec![0; n],
            stack: Vec::new(),
        }
    }

    /// Depth-first search from `from` (never entering `other`) for a free
    /// pebble; on success the path is reversed and the pebble moves to `from`.
    fn fetch_pebble(&mut self, from: usize, other: usize) -> bool {
        self.stamp = self.stamp.wrapping_add(1);
        if self.stamp == 0 {
            self.seen.iter_mut().for_each(|s| *s = 0);
            self.stamp = 1;
        }
        self.seen[from] = self.stamp;
        self.seen[other] = self.stamp;
        self.stack.clear();
        self.stack.push(from);
        while let Some(x) = self.stack.pop() {
            for idx in 0..self.out[x].len() {
                let y = self.out[x][idx];
                if self.seen[y] == self.stamp {
                    continue;
                }
                self.seen[y] = self.stamp;
                self.parent[y] = x;
                if self.pebbles[y] > 0 {
                    self.pebbles[y] -= 1;
                    self.pebbles[from] += 1;
                    let mut cur = y;
                    while cur != from {
                        let p = self.parent[cur];
                        if let Some(pos) = self.out[p].iter().position(|&z| z == cur) {
                            self.out[p].swap_remove(pos);
                        }
                        self.out[cur].push(p);
                        cur = p;
                    }
                    return true;
                }
                self.stack.push(y);
            }
        }
        false
    }

    /// Tries to add edge `(u, v)`: gathers 4 pebbles on its endpoints (the
    /// `l + 1` of the (2,3) game); independent iff that succeeds.
    fn try_add(&mut self, u: usize, v: usize) -> bool {
        while self.pebbles[u] + self.pebbles[v] < 4 {
            if self.pebbles[u] < 2 && self.fetch_pebble(u, v) {
                continue;
            }
            if self.pebbles[v] < 2 && self.fetch_pebble(v, u) {
                continue;
            }
            return false;
        }
        self.pebbles[u] -= 1;
        self.out[u].push(v);
        true
    }
}

/// The (2,3) pebble game of Jacobs & Hendrickson: decides generic rigidity
/// in the plane (Laman's theorem) without numerics, in `O(N·|E|)`.
pub fn pebble_game_2d(graph: &Graph) -> PebbleReport {
    let mut game = PebbleGame::new(graph.n());
    let mut independent_edges = 0;
    let mut redundant_edges = Vec::new();
    for &(u, v) in graph.edges() {
        if game.try_add(u, v) {
            independent_edges += 1;
        } else {
            redundant_edges.push((u, v));
        }
    }
    let rigid = independent_edges == expected_rank(graph.n(), 2);
    // A failed try leaves the game valid (pebbles only move along paths), so
    // the same game tests candidates; low-degree vertices first, where the
    // freedom usually is.
    let edge_hint = if rigid {
        None
    } else {
        let n = graph.n();
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by_key(|&i| graph.neighbors(i).len());
        let mut tries = 0;
        let mut hint = None;
        'search: for &u in &order {
            for v in 0..n {
                if v == u || graph.neighbors(u).contains(&v) {
                    continue;
                }
                tries += 1;
                if tries > EDGE_HINT_TRIES {
                    break 'search;
                }
                if game.try_add(u, v) {
                    hint = Some((u.min(v), u.max(v)));
                    break 'search;
                }
            }
        }
        hint
    };
    PebbleReport { independent_edges, rigid, independent: redundant_edges.is_empty(), redundant_edges, edge_hint }
}

/// Minimally rigid in the plane: generically rigid, no redundant edge, and
/// `|E| = 2N − 3` (for `N ≥ 2`; a single vertex with no edge counts too).
pub fn is_minimally_rigid_2d(graph: &Graph) -> bool {
    let p = pebble_game_2d(graph);
    p.rigid && p.independent && graph.edge_count() == expected_rank(graph.n(), 2)
}

fn sub(a: &[f64], b: &[f64]) -> [f64; 3] {
    let mut out = [0.0; 3];
    for (k, o) in out.iter_mut().enumerate().take(a.len()) {
        *o = a[k] - b[k];
    }
    out
}

fn norm(a: &[f64; 3]) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

fn cross(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Sine of the angle between `a` and `b` (0 if either is zero).
fn sine(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let den = norm(a) * norm(b);
    if den > 0.0 {
        norm(&cross(a, b)) / den
    } else {
        0.0
    }
}

/// `|det(a, b, c)| / (‖a × b‖ ‖c‖)`: sine of the angle between `c` and the
/// plane of `a`, `b` (0 if degenerate).
fn plane_sine(a: &[f64; 3], b: &[f64; 3], c: &[f64; 3]) -> f64 {
    let n = cross(a, b);
    let den = norm(&n) * norm(c);
    if den > 0.0 {
        dot(&n, c).abs() / den
    } else {
        0.0
    }
}

/// A minimally and infinitesimally rigid graph for the desired shape
/// `positions`, by Henneberg type-I (vertex addition) steps. Deterministic.
///
/// Agents are attached in index order. While fewer than `d` are placed, a
/// new agent is joined to all of them (so the first `d` agents form a
/// clique: 2-D edge (1,2), 3-D triangle 1-2-3); after that it is joined to
/// `d` placed agents, taken nearest first (ties by index) and skipping any
/// that would leave it and its anchors degenerate (2-D: collinear; 3-D:
/// coplanar; judged by [`GENERAL_POSITION_TOL`]). The new rows of `R(p)` are
/// then independent, so `R(p)` keeps full rank `expected_rank(N, d)` and
/// `|E|` equals it. An agent that cannot be attached yet (it lies on the line
/// — in 3-D, the plane — of everything placed so far, as the first row of a
/// grid does) is deferred and retried, in index order, as soon as another
/// agent has been placed. Edges of an agent `k` are `(a, k)` with its anchors
/// `a` ascending, agents in the order they were attached.
///
/// Errors: coincident agents, or all agents on one line (in 3-D, one plane),
/// naming the first agent that could not be attached, 1-based.
pub fn henneberg_minimally_rigid(positions: &[f64], dim: usize) -> Result<Graph, RigidityError> {
    let n = agents_in(positions, dim)?;
    if n == 0 {
        return Err(GraphError::NoVertices.into());
    }
    // Coincident agents, relative to the extent of the shape.
    let mut extent = 0.0f64;
    for k in 0..dim {
        let (lo, hi) = (0..n).fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), i| {
            let x = positions[i * dim + k];
            (lo.min(x), hi.max(x))
        });
        extent = extent.max(hi - lo);
    }
    let coincident = COINCIDENCE_REL_TOL * extent;
    for j in 0..n {
        for i in 0..j {
            if norm(&sub(point(positions, dim, i), point(positions, dim, j))) <= coincident {
                return Err(RigidityError::CoincidentAgents { i, j });
            }
        }
    }

    let mut edges: Vec<(usize, usize)> = Vec::with_capacity(expected_rank(n, dim));
    let mut placed: Vec<usize> = Vec::with_capacity(n);
    let mut deferred: Vec<usize> = Vec::new();
    let mut cand: Vec<(f64, usize)> = Vec::with_capacity(n);
    let mut place = |k: usize, placed: &mut Vec<usize>, edges: &mut Vec<(usize, usize)>| match henneberg_anchors(
        positions, dim, k, placed, &mut cand,
    ) {
        Ok(anchors) => {
            edges.extend(anchors.iter().map(|&a| (a, k)));
            placed.push(k);
            true
        }
        Err(_) => false,
    };
    for k in 0..n {
        if !place(k, &mut placed, &mut edges) {
            deferred.push(k);
            continue;
        }
        // The agent just placed may have left the line/plane that blocked
        // the deferred ones; retry them until nothing more can be attached.
        let mut progress = !deferred.is_empty();
        while progress {
            progress = false;
            let mut idx = 0;
            while idx < deferred.len() {
                if place(deferred[idx], &mut placed, &mut edges) {
                    deferred.remove(idx);
                    progress = true;
                } else {
                    idx += 1;
                }
            }
        }
    }
    if let Some(&v) = deferred.first() {
        let mut cand = Vec::new();
        return Err(match henneberg_anchors(positions, dim, v, &placed, &mut cand) {
            Err(e) => e,
            Ok(_) => RigidityError::Collinear { vertex: v, dim },
        });
    }
    Ok(Graph::new(n, edges)?)
}

/// Anchors (ascending) for attaching agent `k` to the `placed` agents in a
/// Henneberg type-I step: `min(|placed|, d)` of them, nearest first, in
/// general position with `p_k`; or why there are none.
fn henneberg_anchors(
    positions: &[f64],
    dim: usize,
    k: usize,
    placed: &[usize],
    cand: &mut Vec<(f64, usize)>,
) -> Result<Vec<usize>, RigidityError> {
    let need = placed.len().min(dim);
    let pk = point(positions, dim, k);
    cand.clear();
    cand.extend(placed.iter().map(|&i| (norm(&sub(point(positions, dim, i), pk)), i)));
    cand.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut dirs: Vec<[f64; 3]> = Vec::with_capacity(dim);
    let mut anchors: Vec<usize> = Vec::with_capacity(dim);
    for &(_, i) in cand.iter() {
        if anchors.len() == need {
            break;
        }
        let u = sub(point(positions, dim, i), pk);
        let ok = match dirs.len() {
            0 => norm(&u) > 0.0,
            1 => sine(&dirs[0], &u) > GENERAL_POSITION_TOL,
            _ => plane_sine(&dirs[0], &dirs[1], &u) > GENERAL_POSITION_TOL,
        };
        if ok {
            dirs.push(u);
            anchors.push(i);
        }
    }
    if anchors.len() < need {
        return Err(if anchors.len() < 2 {
            RigidityError::Collinear { vertex: k, dim }
        } else {
            RigidityError::Coplanar { vertex: k }
        });
    }
    anchors.sort_unstable();
    Ok(anchors)
}

/// A random minimally rigid graph on `n` vertices in `dim`-D by Henneberg
/// type-I steps: the first `min(n, dim)` vertices pairwise joined, then each
/// vertex `k` joined to `dim` distinct earlier vertices chosen uniformly.
///
/// `rand_below(m)` must return a uniform integer in `0..m` (values `≥ m` are
/// reduced modulo `m`); it keeps the core free of any RNG crate. Generically
/// (at almost all positions) the result is infinitesimally rigid.
pub fn henneberg_random(
    n: usize,
    dim: usize,
    rand_below: &mut impl FnMut(usize) -> usize,
) -> Result<Graph, RigidityError> {
    if dim != 2 && dim != 3 {
        return Err(RigidityError::UnsupportedDimension { dim });
    }
    let mut edges = Vec::with_capacity(expected_rank(n, dim));
    let mut chosen: Vec<usize> = Vec::with_capacity(dim);
    for k in 0..n {
        if k < dim {
            edges.extend((0..k).map(|i| (i, k)));
            continue;
        }
        chosen.clear();
        for t in 0..dim {
            // The x-th (0-based) of the k − t indices not chosen yet.
            let mut x = rand_below(k - t) % (k - t);
            for &c in chosen.iter() {
                if c <= x {
                    x += 1;
                }
            }
            let pos = chosen.partition_point(|&c| c < x);
            chosen.insert(pos, x);
        }
        edges.extend(chosen.iter().map(|&a| (a, k)));
    }
    Ok(Graph::new(n, edges)?)
}

/// Edges (0-based, in edge order) whose rows of `R̄(p)` are spanned by the
/// rows of earlier edges: the numeric, shape-specific counterpart of
/// [`PebbleReport::redundant_edges`]. Greedy Gram–Schmidt (twice, for
/// stability): a row is redundant when less than `1e-7` of its norm is left
/// after projecting out the earlier rows.
fn numerically_redundant_edges(graph: &Graph, rbar: &DMatrix<f64>) -> Vec<(usize, usize)> {
    let cols = rbar.ncols();
    let mut basis: Vec<Vec<f64>> = Vec::new();
    let mut redundant = Vec::new();
    for (row, &edge) in graph.edges().iter().enumerate() {
        let mut v: Vec<f64> = rbar.row(row).iter().copied().collect();
        let len0 = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        for _ in 0..2 {
            for b in basis.iter() {
                let c: f64 = b.iter().zip(&v).map(|(x, y)| x * y).sum();
                v.iter_mut().zip(b).for_each(|(x, y)| *x -= c * y);
            }
        }
        let len = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if len > 1e-7 * len0 && cols > 0 {
            v.iter_mut().for_each(|x| *x /= len);
            basis.push(v);
        } else {
            redundant.push(edge);
        }
    }
    redundant
}

/// Everything the project checks about a formation graph at its desired
/// shape, in one serializable value (vertices 0-based, as in [`Graph`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RigidityReport {
    /// Number of agents `N`.
    pub n: usize,
    /// Space dimension `d`.
    pub dim: usize,
    /// Number of edges `|E|`.
    pub edge_count: usize,
    /// Rank an infinitesimally rigid framework needs ([`expected_rank`]).
    pub expected_rank: usize,
    /// Numeric rank of `R(p)` at the shape (tolerance [`DEFAULT_RANK_TOL`]).
    pub rank: usize,
    /// `rank == expected_rank` (the paper's rank lemma in 2-D).
    pub infinitesimally_rigid: bool,
    /// Generic rigidity from the pebble game (2-D only; `None` in 3-D, where
    /// no combinatorial test exists).
    pub generically_rigid: Option<bool>,
    /// 2-D: from the pebble game ([`is_minimally_rigid_2d`]). 3-D: when
    /// infinitesimally rigid at the shape, whether `|E| = 3N − 6` (then it is
    /// minimally rigid); otherwise unknown (`None`).
    pub minimally_rigid: Option<bool>,
    /// Independent edges found by the pebble game (2-D only).
    pub independent_edges: Option<usize>,
    /// Redundant edges, 0-based: 2-D from the pebble game (generic), 3-D those
    /// whose rows of `R(p)` are spanned by earlier rows at this shape.
    pub redundant_edges: Vec<(usize, usize)>,
    /// 2-D, flexible graph: a missing edge (0-based) that would remove a
    /// degree of freedom ([`PebbleReport::edge_hint`]).
    pub edge_hint: Option<(usize, usize)>,
    /// `σ_min(R̄(p))` as defined by [`sigma_min_max`].
    pub sigma_min: f64,
    /// `σ_max(R̄(p))`.
    pub sigma_max: f64,
    /// Theorem 1's upper bound on `σ_min`: `√2`.
    pub theorem1_bound: f64,
    /// Gershgorin upper bound on `σ_max`: `√(2N − 2)`.
    pub gershgorin_bound: f64,
}

impl RigidityReport {
    /// Whether the framework is what the paper assumes: infinitesimally rigid
    /// at the shape and (where known) minimally rigid.
    pub fn is_ok(&self) -> bool {
        self.problems().is_empty()
    }

    /// Human-readable list of what is wrong (empty when nothing is), with
    /// agents numbered from 1; used verbatim by scenario validation.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        let formula = match self.dim {
            2 if self.n >= 3 => format!("2N−3 with N = {}", self.n),
            3 if self.n >= 4 => format!("3N−6 with N = {}", self.n),
            _ => format!("N(N−1)/2 with N = {}", self.n),
        };
        let list = |edges: &[(usize, usize)]| {
            edges.iter().map(|(i, j)| format!("({}, {})", i + 1, j + 1)).collect::<Vec<_>>().join(", ")
        };
        let flexible = self.generically_rigid == Some(false);
        match (self.generically_rigid, self.independent_edges) {
            (Some(false), Some(ind)) => out.push(flexible_message(ind, self.expected_rank, &formula, self.edge_hint)),
            (Some(true), _) if !self.infinitesimally_rigid => out.push(format!(
                "graph is generically rigid but the desired shape is degenerate for it: \
                 rank R(p) = {}, needs {} ({formula}); move agents off lines through their neighbours",
                self.rank, self.expected_rank
            )),
            (None, _) if !self.infinitesimally_rigid => out.push(format!(
                "framework is not infinitesimally rigid at the desired shape: rank R(p) = {}, needs {} ({formula}); \
                 the graph is flexible or the shape degenerate",
                self.rank, self.expected_rank
            )),
            _ => {}
        }
        if !self.redundant_edges.is_empty() {
            out.push(format!(
                "graph is not minimally rigid: {} redundant edge{}: {}",
                self.redundant_edges.len(),
                if self.redundant_edges.len() == 1 { "" } else { "s" },
                list(&self.redundant_edges)
            ));
        } else if self.minimally_rigid == Some(false) && self.edge_count != self.expected_rank && !flexible {
            out.push(format!(
                "graph has {} edges, a minimally rigid one has {} ({formula})",
                self.edge_count, self.expected_rank
            ));
        }
        out
    }

    /// [`RigidityReport::problems`] joined with "; ", or `None` when there is none.
    pub fn diagnosis(&self) -> Option<String> {
        let p = self.problems();
        (!p.is_empty()).then(|| p.join("; "))
    }
}

/// "graph is flexible: …" with the independent-edge count, what rigidity
/// needs, and (when known) an edge that would help, agents numbered from 1.
pub fn flexible_message(independent: usize, expected: usize, formula: &str, hint: Option<(usize, usize)>) -> String {
    let mut m = format!("graph is flexible: {independent} independent edges, needs {expected} ({formula})");
    if let Some((i, j)) = hint {
        m.push_str(&format!("; e.g. add edge [{}, {}]", i + 1, j + 1));
    }
    m
}

/// Full rigidity check of `graph` at the desired shape `positions`.
pub fn rigidity_report(graph: &Graph, positions: &[f64], dim: usize) -> Result<RigidityReport, RigidityError> {
    let n = graph.n();
    let rbar = normalized_rigidity_matrix(graph, positions, dim)?;
    let sv = singular_values(&rbar);
    let (sigma_min, sigma_max) = sigma_pair(&sv, graph, dim);
    // R̄ = D·R with D the positive diagonal of 1/‖p_ij‖, so rank R̄ = rank R:
    // one SVD serves both (validation of large scenarios is SVD-bound).
    let rank = rank_of(&sv, DEFAULT_RANK_TOL);
    let expected = expected_rank(n, dim);
    let infinitesimally_rigid = rank == expected;
    let (generically_rigid, minimally_rigid, independent_edges, redundant_edges, edge_hint) = if dim == 2 {
        let pebble = pebble_game_2d(graph);
        let minimal = pebble.rigid && pebble.independent && graph.edge_count() == expected;
        (Some(pebble.rigid), Some(minimal), Some(pebble.independent_edges), pebble.redundant_edges, pebble.edge_hint)
    } else {
        let minimal = infinitesimally_rigid.then_some(graph.edge_count() == expected);
        (None, minimal, None, numerically_redundant_edges(graph, &rbar), None)
    };
    Ok(RigidityReport {
        n,
        dim,
        edge_count: graph.edge_count(),
        expected_rank: expected,
        rank,
        infinitesimally_rigid,
        generically_rigid,
        minimally_rigid,
        independent_edges,
        redundant_edges,
        edge_hint,
        sigma_min,
        sigma_max,
        theorem1_bound: std::f64::consts::SQRT_2,
        gershgorin_bound: (2.0 * n as f64 - 2.0).max(0.0).sqrt(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::{grid, regular_polygon, square, square_graph};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_positions(rng: &mut ChaCha8Rng, n: usize, dim: usize) -> Vec<f64> {
        (0..n * dim).map(|_| rng.gen_range(-1.0..1.0)).collect()
    }

    fn complete(n: usize) -> Graph {
        let edges = (0..n).flat_map(|i| (i + 1..n).map(move |j| (i, j))).collect();
        Graph::new(n, edges).unwrap()
    }

    // ---- Graph::new ----------------------------------------------------

    #[test]
    fn rigidity_graph_new_rejects_self_loop_naming_edge() {
        let err = Graph::new(4, vec![(0, 1), (2, 2)]).unwrap_err();
        assert_eq!(err, GraphError::SelfLoop { index: 1, i: 2 });
        let msg = err.to_string();
        assert!(msg.contains("edge #2 = (3, 3)"), "{msg}");
        assert!(msg.contains("self-loop"), "{msg}");
    }

    #[test]
    fn rigidity_graph_new_rejects_out_of_range_naming_edge() {
        let err = Graph::new(3, vec![(0, 1), (1, 3)]).unwrap_err();
        assert_eq!(err, GraphError::VertexOutOfRange { index: 1, i: 1, j: 3, vertex: 3, n: 3 });
        let msg = err.to_string();
        assert!(msg.contains("edge #2 = (2, 4)"), "{msg}");
        assert!(msg.contains("agent 4"), "{msg}");
        assert!(msg.contains("only 3 agents"), "{msg}");
        // The first endpoint out of range is the one named.
        let msg = Graph::new(3, vec![(7, 1)]).unwrap_err().to_string();
        assert!(msg.contains("edge #1 = (8, 2)") && msg.contains("agent 8"), "{msg}");
    }

    #[test]
    fn rigidity_graph_new_rejects_duplicates_in_either_orientation() {
        let err = Graph::new(4, vec![(0, 1), (1, 2), (2, 0), (1, 0)]).unwrap_err();
        assert_eq!(err, GraphError::DuplicateEdge { index: 3, i: 1, j: 0, first_index: 0, first: (0, 1) });
        let msg = err.to_string();
        assert!(msg.contains("edge #4 = (2, 1) duplicates edge #1 = (1, 2)"), "{msg}");
        let err = Graph::new(4, vec![(0, 1), (2, 3), (2, 3)]).unwrap_err();
        assert!(err.to_string().contains("edge #3 = (3, 4) duplicates edge #2 = (3, 4)"), "{err}");
    }

    #[test]
    fn rigidity_graph_new_rejects_empty_graph() {
        assert_eq!(Graph::new(0, vec![]).unwrap_err(), GraphError::NoVertices);
    }

    #[test]
    fn rigidity_graph_accessors_and_adjacency_in_edge_order() {
        let g = Graph::new(4, vec![(0, 1), (2, 0), (1, 2), (3, 0)]).unwrap();
        assert_eq!(g.n(), 4);
        assert_eq!(g.edge_count(), 4);
        assert_eq!(g.edges(), &[(0, 1), (2, 0), (1, 2), (3, 0)]);
        assert_eq!(g.neighbors(0), &[1, 2, 3]);
        assert_eq!(g.neighbors(1), &[0, 2]);
        assert_eq!(g.neighbors(2), &[0, 1]);
        assert_eq!(g.neighbors(3), &[0]);
        assert_eq!(g.incident_edges(0), &[0, 1, 3]);
        assert_eq!(g.incident_edges(2), &[1, 2]);
        assert!(g.neighbors(9).is_empty());
        assert_eq!(g.edge_index(0, 2), Some(1));
        assert_eq!(g.edge_index(2, 0), Some(1));
        assert_eq!(g.edge_index(1, 3), None);
        assert_eq!(g.edge_index(7, 3), None);
    }

    // ---- matrices --------------------------------------------------------

    #[test]
    fn rigidity_matrix_rows_follow_edge_order() {
        let g = Graph::new(3, vec![(0, 1), (2, 1)]).unwrap();
        let p = [0.0, 0.0, 1.0, 2.0, 4.0, 8.0];
        let r = rigidity_matrix(&g, &p, 2).unwrap();
        let want = DMatrix::from_row_slice(2, 6, &[-1.0, -2.0, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0, -3.0, -6.0, 3.0, 6.0]);
        assert_eq!(r, want);
        // Translations are in the kernel (R(p)(1 ⊗ v) = 0).
        let t = DMatrix::from_row_slice(6, 1, &[0.3, -0.7, 0.3, -0.7, 0.3, -0.7]);
        assert!((r * t).norm() < 1e-15);
    }

    #[test]
    fn rigidity_normalized_rows_have_unit_blocks_and_diagonal_two() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for dim in [2, 3] {
            let n = 9;
            let g = complete(n);
            let p = random_positions(&mut rng, n, dim);
            let rb = normalized_rigidity_matrix(&g, &p, dim).unwrap();
            let gram = &rb * rb.transpose();
            for e in 0..g.edge_count() {
                assert!((gram[(e, e)] - 2.0).abs() < 1e-12, "diag {}", gram[(e, e)]);
            }
            // Gershgorin: off-diagonal entries are cosines, bounded by 1.
            assert!(gram.iter().all(|x| x.abs() <= 2.0 + 1e-12));
        }
    }

    #[test]
    fn rigidity_matrix_input_errors() {
        let g = square_graph();
        let p = square(1.0).unwrap();
        assert_eq!(
            rigidity_matrix(&g, &p[..6], 2).unwrap_err(),
            RigidityError::PositionLength { n: 4, dim: 2, expected: 8, got: 6 }
        );
        assert_eq!(rigidity_matrix(&g, &p, 4).unwrap_err(), RigidityError::UnsupportedDimension { dim: 4 });
        let mut bad = p.clone();
        bad[5] = f64::NAN;
        assert_eq!(rigidity_matrix(&g, &bad, 2).unwrap_err(), RigidityError::NonFinitePosition { agent: 2 });
        let mut same = p.clone();
        same[4] = 0.0;
        same[5] = 0.0; // agent 3 on top of agent 1: edge (1,3) degenerates
        let err = normalized_rigidity_matrix(&g, &same, 2).unwrap_err();
        assert_eq!(err, RigidityError::CoincidentEndpoints { i: 0, j: 2 });
        assert!(err.to_string().contains("agents 1 and 3"), "{err}");
        // The plain matrix and the rank test accept it (rank just drops).
        assert!(!is_infinitesimally_rigid(&g, &same, 2, DEFAULT_RANK_TOL).unwrap());
        assert!(rigidity_report(&g, &same, 2).is_err());
    }

    #[test]
    fn rigidity_singular_values_edge_cases() {
        assert!(singular_values(&DMatrix::zeros(0, 4)).is_empty());
        let m = DMatrix::from_row_slice(2, 3, &[3.0, 0.0, 0.0, 0.0, 0.0, 4.0]);
        let s = singular_values(&m);
        assert_eq!(s.len(), 2);
        assert!((s[0] - 4.0).abs() < 1e-14 && (s[1] - 3.0).abs() < 1e-14);
        let nan = DMatrix::from_row_slice(2, 2, &[1.0, f64::NAN, 0.0, 1.0]);
        assert!(singular_values(&nan).iter().all(|x| x.is_nan()));
        assert_eq!(matrix_rank(&DMatrix::zeros(3, 3), DEFAULT_RANK_TOL), 0);
        assert_eq!(matrix_rank(&m, DEFAULT_RANK_TOL), 2);
    }

    #[test]
    fn rigidity_expected_rank_small_cases() {
        assert_eq!(expected_rank(1, 2), 0);
        assert_eq!(expected_rank(2, 2), 1);
        assert_eq!(expected_rank(3, 2), 3);
        assert_eq!(expected_rank(4, 2), 5);
        assert_eq!(expected_rank(1, 3), 0);
        assert_eq!(expected_rank(2, 3), 1);
        assert_eq!(expected_rank(3, 3), 3);
        assert_eq!(expected_rank(4, 3), 6);
        assert_eq!(expected_rank(10, 3), 24);
        // A single edge is infinitesimally rigid in 2-D and 3-D; a path of 3 in 3-D is not.
        let g = Graph::new(2, vec![(0, 1)]).unwrap();
        assert!(is_infinitesimally_rigid(&g, &[0.0, 0.0, 1.0, 0.0], 2, DEFAULT_RANK_TOL).unwrap());
        assert!(is_infinitesimally_rigid(&g, &[0.0, 0.0, 0.0, 1.0, 2.0, 3.0], 3, DEFAULT_RANK_TOL).unwrap());
        let path = Graph::new(3, vec![(0, 1), (1, 2)]).unwrap();
        let tri = Graph::new(3, vec![(0, 1), (1, 2), (0, 2)]).unwrap();
        let p3 = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        assert!(!is_infinitesimally_rigid(&path, &p3, 3, DEFAULT_RANK_TOL).unwrap());
        assert!(is_infinitesimally_rigid(&tri, &p3, 3, DEFAULT_RANK_TOL).unwrap());
        let (smin, smax) = sigma_min_max(&g, &[0.0, 0.0, 3.0, 4.0], 2).unwrap();
        assert!((smin - 2f64.sqrt()).abs() < 1e-14 && (smax - 2f64.sqrt()).abs() < 1e-14);
        let lone = Graph::new(1, vec![]).unwrap();
        assert_eq!(sigma_min_max(&lone, &[0.5, 0.5], 2).unwrap(), (0.0, 0.0));
    }

    // ---- Example 1 -------------------------------------------------------

    #[test]
    fn rigidity_example1_unit_square_sigma_min() {
        let g = square_graph();
        let p = square(1.0).unwrap();
        let (smin, smax) = sigma_min_max(&g, &p, 2).unwrap();
        let want = (2.0 - 2f64.sqrt()).sqrt();
        assert!((smin - want).abs() < 1e-12, "sigma_min {smin} vs {want}");
        assert!((smax - (2.0 + 2f64.sqrt()).sqrt()).abs() < 1e-12);
        let sv = singular_values(&normalized_rigidity_matrix(&g, &p, 2).unwrap());
        let printed = [1.848, 1.414, 1.414, 1.414, 0.7654];
        assert_eq!(sv.len(), 5);
        for (s, w) in sv.iter().zip(printed) {
            assert!((s - w).abs() < 1e-3, "{sv:?}");
        }
        // The same at any scale, rotation and translation.
        let (c, s) = (0.3f64.cos(), 0.3f64.sin());
        let q: Vec<f64> =
            p.chunks(2).flat_map(|v| [5.0 * (c * v[0] - s * v[1]) + 2.0, 5.0 * (s * v[0] + c * v[1]) - 1.0]).collect();
        let (smin2, _) = sigma_min_max(&g, &q, 2).unwrap();
        assert!((smin2 - want).abs() < 1e-12);
        let report = rigidity_report(&g, &p, 2).unwrap();
        assert!(report.is_ok(), "{:?}", report.problems());
        assert_eq!(report.diagnosis(), None);
        assert_eq!(report.rank, 5);
        assert_eq!(report.minimally_rigid, Some(true));
        assert!((report.gershgorin_bound - 6f64.sqrt()).abs() < 1e-15);
        assert!((report.theorem1_bound - 2f64.sqrt()).abs() < 1e-15);
    }

    // ---- Theorem 1 and Gershgorin ----------------------------------------

    #[test]
    fn rigidity_theorem1_and_gershgorin_bounds_on_random_minimally_rigid_frameworks() {
        let mut rng = ChaCha8Rng::seed_from_u64(2020);
        let mut checked = 0;
        let mut closest_to_bound = 0.0f64;
        for trial in 0..1200 {
            let n = 3 + trial % 38; // N = 3..=40
            let g = henneberg_random(n, 2, &mut |m| rng.gen_range(0..m)).unwrap();
            assert_eq!(g.edge_count(), 2 * n - 3);
            assert!(is_minimally_rigid_2d(&g));
            let p = random_positions(&mut rng, n, 2);
            let (smin, smax) = sigma_min_max(&g, &p, 2).unwrap();
            assert!(smin <= 2f64.sqrt() + 1e-12, "N={n} sigma_min={smin}");
            let gersh = (2.0 * n as f64 - 2.0).sqrt();
            assert!(smax <= gersh + 1e-12, "N={n} sigma_max={smax} > {gersh}");
            closest_to_bound = closest_to_bound.max(smin);
            checked += 1;
        }
        assert!(checked >= 1000);
        // Not vacuous: sigma_min is a real, positive number.
        assert!(closest_to_bound > 0.1, "{closest_to_bound}");
    }

    #[test]
    fn rigidity_theorem1_bound_holds_in_3d_too() {
        // Same trace argument: diag(R̄R̄^T) = 2 and |E| = rank rows.
        let mut rng = ChaCha8Rng::seed_from_u64(33);
        for trial in 0..300 {
            let n = 4 + trial % 20;
            let g = henneberg_random(n, 3, &mut |m| rng.gen_range(0..m)).unwrap();
            assert_eq!(g.edge_count(), 3 * n - 6);
            let p = random_positions(&mut rng, n, 3);
            assert!(is_infinitesimally_rigid(&g, &p, 3, DEFAULT_RANK_TOL).unwrap());
            let (smin, smax) = sigma_min_max(&g, &p, 3).unwrap();
            assert!(smin > 0.0 && smin <= 2f64.sqrt() + 1e-12, "{smin}");
            assert!(smax <= (2.0 * n as f64 - 2.0).sqrt() + 1e-12);
        }
    }

    // ---- pebble game -----------------------------------------------------

    #[test]
    fn rigidity_pebble_game_known_graphs() {
        // Triangle: minimally rigid.
        assert!(is_minimally_rigid_2d(&complete(3)));
        // K4: rigid with one redundant edge (the last one).
        let k4 = pebble_game_2d(&complete(4));
        assert_eq!(k4.independent_edges, 5);
        assert!(k4.rigid && !k4.independent);
        assert_eq!(k4.redundant_edges, vec![(2, 3)]);
        // K_{3,3}: Laman, minimally rigid.
        let k33 = Graph::new(6, (0..3).flat_map(|i| (3..6).map(move |j| (i, j))).collect()).unwrap();
        assert!(is_minimally_rigid_2d(&k33));
        // Two triangles sharing a vertex: flexible (6 edges, needs 7).
        let bowtie = Graph::new(5, vec![(0, 1), (1, 2), (0, 2), (2, 3), (3, 4), (2, 4)]).unwrap();
        let b = pebble_game_2d(&bowtie);
        assert!(!b.rigid && b.independent && b.independent_edges == 6);
        // K4 plus a pendant vertex: |E| = 2N − 3 = 7 but flexible and redundant.
        let mut e: Vec<_> = complete(4).edges().to_vec();
        e.push((3, 4));
        let kp = Graph::new(5, e).unwrap();
        assert_eq!(kp.edge_count(), 7);
        let r = pebble_game_2d(&kp);
        assert!(!r.rigid && !r.independent);
        assert_eq!(r.independent_edges, 6);
        assert!(!is_minimally_rigid_2d(&kp));
        // Square without diagonal: flexible; the paper's square: minimally rigid.
        let ring = Graph::new(4, vec![(0, 1), (1, 2), (2, 3), (3, 0)]).unwrap();
        assert!(!pebble_game_2d(&ring).rigid);
        assert!(is_minimally_rigid_2d(&square_graph()));
        // Tiny cases.
        assert!(is_minimally_rigid_2d(&Graph::new(1, vec![]).unwrap()));
        assert!(is_minimally_rigid_2d(&Graph::new(2, vec![(0, 1)]).unwrap()));
        assert!(!pebble_game_2d(&Graph::new(2, vec![]).unwrap()).rigid);
    }

    #[test]
    fn rigidity_pebble_game_agrees_with_rank_at_random_positions() {
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        let (mut rigid, mut flexible, mut redundant, mut minimal) = (0, 0, 0, 0);
        for trial in 0..800 {
            let n = 3 + trial % 13; // N = 3..=15
            let density = [0.15, 0.3, 0.45, 0.6, 0.8][trial % 5];
            let mut edges: Vec<(usize, usize)> = Vec::new();
            if trial % 4 == 0 {
                // Henneberg graph with edges added or removed, near the rigidity threshold.
                let g = henneberg_random(n, 2, &mut |m| rng.gen_range(0..m)).unwrap();
                edges.extend(g.edges().iter().copied().filter(|_| rng.gen_bool(0.93)));
                for _ in 0..rng.gen_range(0..3) {
                    let (i, j) = (rng.gen_range(0..n), rng.gen_range(0..n));
                    if i != j && !edges.iter().any(|&(a, b)| (a, b) == (i, j) || (a, b) == (j, i)) {
                        edges.push((i, j));
                    }
                }
            } else {
                for i in 0..n {
                    for j in i + 1..n {
                        if rng.gen_bool(density) {
                            edges.push(if rng.gen_bool(0.5) { (i, j) } else { (j, i) });
                        }
                    }
                }
                // Shuffle the edge order: the pebble game must not depend on it.
                for k in (1..edges.len()).rev() {
                    edges.swap(k, rng.gen_range(0..=k));
                }
            }
            let g = Graph::new(n, edges).unwrap();
            let p = random_positions(&mut rng, n, 2);
            let pebble = pebble_game_2d(&g);
            let rank = matrix_rank(&rigidity_matrix(&g, &p, 2).unwrap(), DEFAULT_RANK_TOL);
            assert_eq!(pebble.independent_edges, rank, "trial {trial}: {:?}", g.edges());
            assert_eq!(pebble.rigid, is_infinitesimally_rigid(&g, &p, 2, DEFAULT_RANK_TOL).unwrap(), "trial {trial}");
            assert_eq!(pebble.independent, rank == g.edge_count(), "trial {trial}");
            assert_eq!(pebble.independent_edges + pebble.redundant_edges.len(), g.edge_count());
            // Dropping the redundant edges leaves an independent set of the same rank.
            let kept: Vec<_> = g.edges().iter().copied().filter(|e| !pebble.redundant_edges.contains(e)).collect();
            let gk = Graph::new(n, kept).unwrap();
            assert_eq!(matrix_rank(&rigidity_matrix(&gk, &p, 2).unwrap(), DEFAULT_RANK_TOL), rank);
            rigid += usize::from(pebble.rigid);
            flexible += usize::from(!pebble.rigid);
            redundant += usize::from(!pebble.independent);
            minimal += usize::from(is_minimally_rigid_2d(&g));
        }
        assert!(
            rigid >= 100 && flexible >= 100 && redundant >= 100 && minimal >= 20,
            "rigid {rigid} flexible {flexible} redundant {redundant} minimal {minimal}"
        );
    }

    #[test]
    fn rigidity_pebble_game_scales_to_thousands_of_vertices() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let n = 3000;
        let g = henneberg_random(n, 2, &mut |m| rng.gen_range(0..m)).unwrap();
        let mut edges = g.edges().to_vec();
        // A few extra edges, which must all come out redundant.
        for k in 0..20 {
            let (i, j) = (k, n - 1 - k);
            if g.edge_index(i, j).is_none() {
                edges.push((i, j));
            }
        }
        let extra = edges.len() - g.edge_count();
        let big = Graph::new(n, edges).unwrap();
        let r = pebble_game_2d(&big);
        assert!(r.rigid);
        assert_eq!(r.independent_edges, 2 * n - 3);
        assert_eq!(r.redundant_edges.len(), extra);
        assert!(is_minimally_rigid_2d(&g));
    }

    // ---- Henneberg construction ------------------------------------------

    fn assert_minimal_and_infinitesimal(g: &Graph, p: &[f64], dim: usize) {
        let n = p.len() / dim;
        assert_eq!(g.n(), n);
        assert_eq!(g.edge_count(), expected_rank(n, dim));
        let r = rigidity_matrix(g, p, dim).unwrap();
        assert_eq!(matrix_rank(&r, DEFAULT_RANK_TOL), expected_rank(n, dim));
        assert!(is_infinitesimally_rigid(g, p, dim, DEFAULT_RANK_TOL).unwrap());
        if dim == 2 {
            assert!(is_minimally_rigid_2d(g));
        }
        let report = rigidity_report(g, p, dim).unwrap();
        assert!(report.is_ok(), "{:?}", report.problems());
        assert_eq!(report.minimally_rigid, Some(true));
    }

    #[test]
    fn rigidity_henneberg_square_gives_paper_graph_up_to_order() {
        let p = square(1.0).unwrap();
        let g = henneberg_minimally_rigid(&p, 2).unwrap();
        assert_eq!(g.edges(), &[(0, 1), (0, 2), (1, 2), (0, 3), (2, 3)]);
        assert_minimal_and_infinitesimal(&g, &p, 2);
    }

    #[test]
    fn rigidity_henneberg_regular_polygons_and_grid() {
        for n in 3..=20 {
            let p = regular_polygon(n, 1.0).unwrap();
            let g = henneberg_minimally_rigid(&p, 2).unwrap();
            assert_minimal_and_infinitesimal(&g, &p, 2);
        }
        // A grid has many collinear triples: the nearest anchors must be skipped,
        // and agents 3, 4 of the first row wait for agent 5 of the second.
        let p = grid(3, 4, 0.5).unwrap();
        let g = henneberg_minimally_rigid(&p, 2).unwrap();
        assert_eq!(&g.edges()[..3], &[(0, 1), (0, 4), (1, 4)]);
        assert_minimal_and_infinitesimal(&g, &p, 2);
        assert_eq!(g.edge_count(), 21);
        let p = grid(5, 5, 1.0).unwrap();
        assert_minimal_and_infinitesimal(&henneberg_minimally_rigid(&p, 2).unwrap(), &p, 2);
        // Two agents: one edge.
        let g = henneberg_minimally_rigid(&[0.0, 0.0, 1.0, 1.0], 2).unwrap();
        assert_eq!(g.edges(), &[(0, 1)]);
    }

    #[test]
    fn rigidity_henneberg_random_3d_point_sets() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for n in [2, 3, 4, 5, 8, 13, 30, 60] {
            for _ in 0..5 {
                let p = random_positions(&mut rng, n, 3);
                let g = henneberg_minimally_rigid(&p, 3).unwrap();
                assert_minimal_and_infinitesimal(&g, &p, 3);
                if n >= 4 {
                    assert_eq!(g.edge_count(), 3 * n - 6);
                    let r = rigidity_matrix(&g, &p, 3).unwrap();
                    assert_eq!(matrix_rank(&r, DEFAULT_RANK_TOL), 3 * n - 6);
                }
            }
        }
        // A cube grid: lots of coplanar quadruples.
        let mut cube = Vec::new();
        for x in 0..3 {
            for y in 0..3 {
                for z in 0..3 {
                    cube.extend([x as f64, y as f64, z as f64]);
                }
            }
        }
        // Agents 1..3 of this ordering are collinear, (0,0,0) (0,0,1) (0,0,2), and
        // agents 1..9 coplanar (x = 0): agent 3 must wait for agent 4, and agents
        // 4..9 beyond the first triangle for agent 10 to leave the plane.
        let g = henneberg_minimally_rigid(&cube, 3).unwrap();
        assert_eq!(&g.edges()[..3], &[(0, 1), (0, 3), (1, 3)]);
        assert_minimal_and_infinitesimal(&g, &cube, 3);
        // Swap agent 3 with agent 4 (0,1,0): the first triangle is 1-2-3 again.
        cube.swap(6, 9);
        cube.swap(7, 10);
        cube.swap(8, 11);
        let g = henneberg_minimally_rigid(&cube, 3).unwrap();
        assert_eq!(&g.edges()[..3], &[(0, 1), (0, 2), (1, 2)]);
        assert_minimal_and_infinitesimal(&g, &cube, 3);
    }

    #[test]
    fn rigidity_henneberg_is_deterministic_and_picks_nearest() {
        // Agent 4 nearest to agents 3 and 1; agent 2 is farther.
        let p = [0.0, 0.0, 4.0, 0.0, 1.0, 1.0, 0.5, 1.5];
        let g = henneberg_minimally_rigid(&p, 2).unwrap();
        assert_eq!(g.edges(), &[(0, 1), (0, 2), (1, 2), (0, 3), (2, 3)]);
        assert_eq!(henneberg_minimally_rigid(&p, 2).unwrap(), g);
        // Ties by index: agent 3 equidistant from agents 1 and 2.
        let p = [0.0, 0.0, 2.0, 0.0, 1.0, 1.0];
        assert_eq!(henneberg_minimally_rigid(&p, 2).unwrap().edges(), &[(0, 1), (0, 2), (1, 2)]);
        // Agent 4 collinear with its two nearest (agents 2, 3): falls back to agent 1.
        let p = [0.0, 5.0, 0.0, 0.0, 1.0, 0.0, 2.0, 0.0];
        let g = henneberg_minimally_rigid(&p, 2).unwrap();
        assert_eq!(&g.edges()[3..], &[(0, 3), (2, 3)]);
        assert_minimal_and_infinitesimal(&g, &p, 2);
    }

    #[test]
    fn rigidity_henneberg_errors_name_the_agent() {
        // All collinear: agent 3 cannot be attached.
        let p = [0.0, 0.0, 1.0, 0.0, 2.0, 0.0, 3.0, 0.0];
        let err = henneberg_minimally_rigid(&p, 2).unwrap_err();
        assert_eq!(err, RigidityError::Collinear { vertex: 2, dim: 2 });
        assert!(err.to_string().contains("all agents lie on one line: agent 3 cannot"), "{err}");
        // Coincident agents.
        let p = [0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0];
        let err = henneberg_minimally_rigid(&p, 2).unwrap_err();
        assert_eq!(err, RigidityError::CoincidentAgents { i: 1, j: 3 });
        assert!(err.to_string().contains("agents 2 and 4"), "{err}");
        // Coplanar in 3-D: agent 4 in the plane z = 0.
        let p = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0];
        let err = henneberg_minimally_rigid(&p, 3).unwrap_err();
        assert_eq!(err, RigidityError::Coplanar { vertex: 3 });
        assert!(err.to_string().contains("all agents lie in one plane: agent 4 cannot"), "{err}");
        // 3-D, all collinear: the first agent that cannot join the first edge.
        let p = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0];
        assert_eq!(henneberg_minimally_rigid(&p, 3).unwrap_err(), RigidityError::Collinear { vertex: 2, dim: 3 });
        // Bad inputs.
        assert_eq!(
            henneberg_minimally_rigid(&[0.0; 5], 2).unwrap_err(),
            RigidityError::RaggedPositions { dim: 2, got: 5 }
        );
        assert!(matches!(henneberg_minimally_rigid(&[], 2).unwrap_err(), RigidityError::Graph(GraphError::NoVertices)));
        assert!(henneberg_minimally_rigid(&[0.0, f64::INFINITY], 2).is_err());
        assert!(henneberg_random(5, 1, &mut |_| 0).is_err());
    }

    #[test]
    fn rigidity_henneberg_random_survives_a_bad_picker() {
        // A picker returning out-of-range values is reduced modulo, never panics.
        let g = henneberg_random(12, 2, &mut |_| usize::MAX).unwrap();
        assert!(is_minimally_rigid_2d(&g));
        let g = henneberg_random(12, 3, &mut |m| m + 7).unwrap();
        assert_eq!(g.edge_count(), 30);
    }

    // ---- reports ---------------------------------------------------------

    #[test]
    fn rigidity_report_names_flexibility_and_redundancy() {
        let p = square(1.0).unwrap();
        let ring = Graph::new(4, vec![(0, 1), (1, 2), (2, 3), (3, 0)]).unwrap();
        let r = rigidity_report(&ring, &p, 2).unwrap();
        assert!(!r.is_ok() && !r.infinitesimally_rigid);
        let text = r.diagnosis().unwrap();
        assert!(text.contains("graph is flexible: 4 independent edges, needs 5 (2N−3 with N = 4)"), "{text}");

        let k4 = complete(4);
        let r = rigidity_report(&k4, &p, 2).unwrap();
        assert!(r.infinitesimally_rigid && r.generically_rigid == Some(true));
        assert_eq!(r.minimally_rigid, Some(false));
        let text = r.diagnosis().unwrap();
        assert!(text.contains("1 redundant edge: (3, 4)"), "{text}");

        // Generically rigid graph at a degenerate shape (all on a line).
        let line = [0.0, 0.0, 1.0, 0.0, 2.0, 0.0, 3.0, 0.0];
        let r = rigidity_report(&square_graph(), &line, 2).unwrap();
        assert!(!r.infinitesimally_rigid);
        assert!(r.sigma_min < 1e-9, "{}", r.sigma_min);
        let text = r.diagnosis().unwrap();
        assert!(text.contains("generically rigid but the desired shape is degenerate"), "{text}");

        // 3-D: a tetrahedron is fine; with a missing edge it is not.
        let tet = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let r = rigidity_report(&complete(4), &tet, 3).unwrap();
        assert!(r.is_ok(), "{:?}", r.problems());
        assert_eq!((r.generically_rigid, r.minimally_rigid), (None, Some(true)));
        let five = Graph::new(4, complete(4).edges()[..5].to_vec()).unwrap();
        let text = rigidity_report(&five, &tet, 3).unwrap().diagnosis().unwrap();
        assert!(text.contains("rank R(p) = 5, needs 6 (3N−6 with N = 4)"), "{text}");
        // 3-D redundancy at the shape: K5 on generic points has 10 edges, needs 9.
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let p5 = random_positions(&mut rng, 5, 3);
        let r = rigidity_report(&complete(5), &p5, 3).unwrap();
        assert_eq!(r.redundant_edges, vec![(3, 4)]);
        assert_eq!(r.minimally_rigid, Some(false));
        assert!(r.diagnosis().unwrap().contains("1 redundant edge: (4, 5)"));
    }

    #[test]
    fn rigidity_report_serializes() {
        // serde::Serialize is derived; check the field names through the toml serializer.
        let r = rigidity_report(&square_graph(), &square(1.0).unwrap(), 2).unwrap();
        let text = toml::to_string(&r).unwrap();
        for key in ["expected_rank = 5", "rank = 5", "infinitesimally_rigid = true", "sigma_min", "gershgorin_bound"] {
            assert!(text.contains(key), "{text}");
        }
    }
}
