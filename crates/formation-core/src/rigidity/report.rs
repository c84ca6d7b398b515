//! [`RigidityReport`]: everything the project checks about a graph at its
//! desired shape, and the words scenario validation prints about it.

use super::graph::{expected_rank, Graph, RigidityError};
use super::matrix::{
    normalized_rigidity_matrix, numerically_redundant_edges, rank_of, sigma_pair, singular_values, DEFAULT_RANK_TOL,
};
use super::pebble::pebble_game_2d;
use super::sparse::{sparse_redundant_edges, sparse_rigidity, DENSE_MAX_AGENTS};
use serde::Serialize;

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
    /// 2-D: from the pebble game
    /// ([`is_minimally_rigid_2d`](super::is_minimally_rigid_2d)). 3-D: when
    /// infinitesimally rigid at the shape, whether `|E| = 3N − 6` (then it is
    /// minimally rigid); otherwise unknown (`None`).
    pub minimally_rigid: Option<bool>,
    /// Independent edges found by the pebble game (2-D only).
    pub independent_edges: Option<usize>,
    /// Redundant edges, 0-based: 2-D from the pebble game (generic), 3-D those
    /// whose rows of `R(p)` are spanned by earlier rows at this shape.
    pub redundant_edges: Vec<(usize, usize)>,
    /// 2-D, flexible graph: a missing edge (0-based) that would remove a
    /// degree of freedom
    /// ([`PebbleReport::edge_hint`](super::PebbleReport::edge_hint)).
    pub edge_hint: Option<(usize, usize)>,
    /// `σ_min(R̄(p))` as defined by [`sigma_min_max`](super::sigma_min_max).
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
///
/// Up to [`DENSE_MAX_AGENTS`] agents from one dense SVD of `R̄(p)`; above,
/// from the sparse path ([`sparse_rigidity`](super::sparse_rigidity)),
/// whose rank test resolves `σ_min` down to about 1e-5 instead of 1e-9 of
/// `σ_max` (see the `sparse` room), in seconds at N = 10⁴.
pub fn rigidity_report(graph: &Graph, positions: &[f64], dim: usize) -> Result<RigidityReport, RigidityError> {
    let n = graph.n();
    let expected = expected_rank(n, dim);
    let (rank, sigma_min, sigma_max, rbar) = if n <= DENSE_MAX_AGENTS {
        let rbar = normalized_rigidity_matrix(graph, positions, dim)?;
        let sv = singular_values(&rbar);
        let (sigma_min, sigma_max) = sigma_pair(&sv, graph, dim);
        // R̄ = D·R with D the positive diagonal of 1/‖p_ij‖, so rank R̄ = rank R:
        // one SVD serves both.
        (rank_of(&sv, DEFAULT_RANK_TOL), sigma_min, sigma_max, Some(rbar))
    } else {
        let s = sparse_rigidity(graph, positions, dim)?;
        (s.rank, s.sigma_min, s.sigma_max, None)
    };
    let infinitesimally_rigid = rank == expected;
    let (generically_rigid, minimally_rigid, independent_edges, redundant_edges, edge_hint) = if dim == 2 {
        let pebble = pebble_game_2d(graph);
        let minimal = pebble.rigid && pebble.independent && graph.edge_count() == expected;
        (Some(pebble.rigid), Some(minimal), Some(pebble.independent_edges), pebble.redundant_edges, pebble.edge_hint)
    } else {
        let minimal = infinitesimally_rigid.then_some(graph.edge_count() == expected);
        let redundant = match &rbar {
            Some(rbar) => numerically_redundant_edges(graph, rbar),
            // Independent rows: nothing to look for.
            None if rank == graph.edge_count() => Vec::new(),
            None => sparse_redundant_edges(graph, positions, dim, graph.edge_count().saturating_sub(rank))?,
        };
        (None, minimal, None, redundant, None)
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
    use crate::rigidity::testutil::{complete, random_positions};
    use crate::shapes::{square, square_graph};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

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
