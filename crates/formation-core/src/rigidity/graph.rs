//! The formation graph `G = (V, E)`, the errors of the rigidity toolkit, and
//! the rank an infinitesimally rigid framework must reach.

use serde::Serialize;
use thiserror::Error;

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

    /// The vertex with the most neighbours (the first of them) and how many
    /// it has; `(0, 0)` without vertices. Its loop is a distance law's
    /// fastest ([`crate::delay_robust::predict_margin`]).
    pub fn max_degree(&self) -> (usize, usize) {
        let mut best = (0, 0);
        for (i, nbrs) in self.neighbors.iter().enumerate() {
            if nbrs.len() > best.1 {
                best = (i, nbrs.len());
            }
        }
        best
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
pub(super) fn check_positions(n: usize, positions: &[f64], dim: usize) -> Result<(), RigidityError> {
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
pub(super) fn agents_in(positions: &[f64], dim: usize) -> Result<usize, RigidityError> {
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

pub(super) fn point(positions: &[f64], dim: usize, i: usize) -> &[f64] {
    &positions[i * dim..(i + 1) * dim]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rigidity::{is_infinitesimally_rigid, sigma_min_max, DEFAULT_RANK_TOL};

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
}
