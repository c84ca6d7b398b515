//! The (2,3) pebble game for generic rigidity in the plane (Laman's
//! theorem), and the minimal-rigidity test built on it.

use super::graph::{expected_rank, Graph};
use serde::Serialize;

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rigidity::testutil::{complete, random_positions};
    use crate::rigidity::{henneberg_random, is_infinitesimally_rigid, matrix_rank, rigidity_matrix, DEFAULT_RANK_TOL};
    use crate::shapes::square_graph;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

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
}
