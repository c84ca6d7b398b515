//! Henneberg type-I constructions of minimally rigid graphs (for a desired
//! shape, and at random), with the small 3-vector helpers they need.

use super::graph::{agents_in, expected_rank, point, Graph, GraphError, RigidityError};

/// Tolerance of the general-position test of the Henneberg construction: the
/// sine of the angle between two anchor directions (2-D), or the normalized
/// volume of three (3-D), must exceed it for the anchors to be accepted.
pub const GENERAL_POSITION_TOL: f64 = 1e-9;

/// Relative distance (to the shape's extent) below which two agents of a
/// desired shape count as coincident in the Henneberg construction.
const COINCIDENCE_REL_TOL: f64 = 1e-12;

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
/// grid does) is deferred; it is attached as soon as anchors no farther than
/// twice its distance to its nearest other agent are there, and at the end
/// of the pass to whatever anchors there are, in index order (docs/scenario.md
/// says why: a grid's first row no longer hangs on one agent). Edges of
/// an agent `k` are `(a, k)` with its anchors `a` ascending, agents in the
/// order they were attached.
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
    let close = |i: usize, j: usize| norm(&sub(point(positions, dim, i), point(positions, dim, j))) <= coincident;
    // A sweep in x order finds whether any pair is that close (a close pair
    // is at most that far apart in x); only then the pair to name, the first
    // in (j, i) order, is looked for among all pairs.
    let mut by_x: Vec<usize> = (0..n).collect();
    by_x.sort_unstable_by(|&a, &b| positions[a * dim].total_cmp(&positions[b * dim]).then(a.cmp(&b)));
    let any_close = by_x.iter().enumerate().any(|(k, &i)| {
        by_x[k + 1..]
            .iter()
            .take_while(|&&j| positions[j * dim] - positions[i * dim] <= coincident)
            .any(|&j| close(i, j))
    });
    if any_close {
        for j in 0..n {
            for i in 0..j {
                if close(i, j) {
                    return Err(RigidityError::CoincidentAgents { i, j });
                }
            }
        }
    }

    let mut edges: Vec<(usize, usize)> = Vec::with_capacity(expected_rank(n, dim));
    let mut placed: Vec<usize> = Vec::with_capacity(n);
    let mut cand: Vec<(f64, usize)> = Vec::with_capacity(n);
    let dist = |i: usize, j: usize| norm(&sub(point(positions, dim, i), point(positions, dim, j)));
    // Attaches `k` unless it has no anchors, or its farthest anchor lies
    // beyond `reach`.
    let mut place = |k: usize, reach: f64, placed: &mut Vec<usize>, edges: &mut Vec<(usize, usize)>| {
        let Ok(anchors) = henneberg_anchors(positions, dim, k, placed, &mut cand) else { return false };
        if anchors.iter().any(|&a| dist(a, k) > reach) {
            return false;
        }
        edges.extend(anchors.iter().map(|&a| (a, k)));
        placed.push(k);
        true
    };
    // Deferred agents, each with how far its anchors may lie while others
    // are still to come: DEFERRED_STRETCH times its nearest other agent.
    let mut deferred: Vec<(usize, f64)> = Vec::new();
    let mut just_placed: Vec<usize> = Vec::new();
    for k in 0..n {
        if !place(k, f64::INFINITY, &mut placed, &mut edges) {
            let nearest = (0..n).filter(|&i| i != k).map(|i| dist(i, k)).fold(f64::INFINITY, f64::min);
            deferred.push((k, DEFERRED_STRETCH * nearest));
            continue;
        }
        // The agent just placed may have left the line/plane that blocked
        // the deferred ones within their reach (attached at once whatever
        // the distance, a wide grid's first row hung on one agent). One
        // attached may be what another waited for: they are scanned in turn.
        just_placed.push(k);
        while let Some(p) = just_placed.pop() {
            let mut idx = 0;
            while idx < deferred.len() {
                let (j, reach) = deferred[idx];
                if dist(p, j) <= reach && place(j, reach, &mut placed, &mut edges) {
                    deferred.remove(idx);
                    just_placed.push(j);
                } else {
                    idx += 1;
                }
            }
        }
    }
    // What still waits takes the anchors there are, in index order, until
    // nothing more can be attached.
    let mut deferred: Vec<usize> = deferred.into_iter().map(|(j, _)| j).collect();
    let mut progress = !deferred.is_empty();
    while progress {
        progress = false;
        let mut idx = 0;
        while idx < deferred.len() {
            if place(deferred[idx], f64::INFINITY, &mut placed, &mut edges) {
                deferred.remove(idx);
                progress = true;
            } else {
                idx += 1;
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

/// How much farther than its nearest other agent a deferred agent's anchors
/// may lie while other agents are still to come (see
/// [`henneberg_minimally_rigid`]): a grid's deferred first row then hangs on
/// its neighbours, edges of at most √2 times the spacing.
const DEFERRED_STRETCH: f64 = 2.0;

/// Candidates [`henneberg_anchors`] orders first (by partial selection, so a
/// step costs O(placed) instead of a sort of every placed agent).
const NEAREST_FIRST: usize = 16;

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
    // Nearest first, ties by index: a total order (indices differ), so the
    // sequence is unique. Usually the first few candidates serve; sort only
    // the NEAREST_FIRST nearest, and everything only when they do not.
    let order = |a: &(f64, usize), b: &(f64, usize)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
    let mut sorted = cand.len();
    if cand.len() > NEAREST_FIRST {
        cand.select_nth_unstable_by(NEAREST_FIRST - 1, order);
        sorted = NEAREST_FIRST;
    }
    cand[..sorted].sort_unstable_by(order);
    let mut dirs: Vec<[f64; 3]> = Vec::with_capacity(dim);
    let mut anchors: Vec<usize> = Vec::with_capacity(dim);
    let mut next = 0;
    while anchors.len() < need && next < cand.len() {
        if next == sorted {
            // Not enough among the nearest: order the rest too.
            cand[sorted..].sort_unstable_by(order);
            sorted = cand.len();
        }
        let i = cand[next].1;
        next += 1;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rigidity::testutil::random_positions;
    use crate::rigidity::{
        is_infinitesimally_rigid, is_minimally_rigid_2d, matrix_rank, rigidity_matrix, rigidity_report,
        DEFAULT_RANK_TOL,
    };
    use crate::shapes::{grid, regular_polygon, square};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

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
        // and agents 3, 4 of the first row wait for anchors within reach in
        // the second.
        let p = grid(3, 4, 0.5).unwrap();
        let g = henneberg_minimally_rigid(&p, 2).unwrap();
        #[rustfmt::skip]
        let want = [(0, 1), (0, 4), (1, 4), (1, 5), (4, 5), (1, 2), (5, 2), (2, 6), (5, 6), (2, 3), (6, 3),
            (3, 7), (6, 7), (4, 8), (5, 8), (5, 9), (8, 9), (6, 10), (9, 10), (7, 11), (10, 11)];
        assert_eq!(g.edges(), &want);
        assert_minimal_and_infinitesimal(&g, &p, 2);
        assert_eq!(g.edge_count(), 21);
        let p = grid(5, 5, 1.0).unwrap();
        assert_minimal_and_infinitesimal(&henneberg_minimally_rigid(&p, 2).unwrap(), &p, 2);
        // Two agents: one edge.
        let g = henneberg_minimally_rigid(&[0.0, 0.0, 1.0, 1.0], 2).unwrap();
        assert_eq!(g.edges(), &[(0, 1)]);
    }

    #[test]
    fn rigidity_henneberg_wide_grids_keep_edges_short_and_no_hub() {
        // The first row is collinear and waits for the second (retried as
        // soon as any agent left its line, it hung on that one agent: a hub
        // of degree ≈ cols, edges as long as the row).
        for (rows, cols, spacing) in [(2, 100, 1.0), (3, 40, 0.5), (5, 60, 2.0)] {
            let p = grid(rows, cols, spacing).unwrap();
            let g = henneberg_minimally_rigid(&p, 2).unwrap();
            assert_minimal_and_infinitesimal(&g, &p, 2);
            let longest =
                g.edges().iter().map(|&(i, j)| norm(&sub(point(&p, 2, i), point(&p, 2, j)))).fold(0.0, f64::max);
            assert!(longest <= 2f64.sqrt() * spacing * (1.0 + 1e-12), "{rows}x{cols}: an edge of {longest}");
            let (_, hub) = g.max_degree();
            assert!(hub <= 6, "{rows}x{cols}: an agent of degree {hub}");
        }
    }

    #[test]
    fn rigidity_henneberg_deferred_agents_cascade_then_fall_back() {
        // Agents 1–4 on a line (0-based 0–3), 2 and 3 deferred. Agent 4
        // comes within 3's reach but 3's other anchor, 1, is out of it;
        // agent 5 releases 2, out of 3's reach itself; 2 then releases 3,
        // before agent 6 comes (which takes 3 as an anchor).
        let p = [-2.0, 0.0, 0.0, 0.0, 2.0, 0.0, 3.0, 0.0, 4.5, 0.5, 1.0, 1.2, 3.0, -1.0];
        let g = henneberg_minimally_rigid(&p, 2).unwrap();
        #[rustfmt::skip]
        let want = [(0, 1), (0, 4), (1, 4), (0, 5), (1, 5), (1, 2), (5, 2), (2, 3), (4, 3), (2, 6), (3, 6)];
        assert_eq!(g.edges(), &want);
        assert_minimal_and_infinitesimal(&g, &p, 2);
        // Nothing ever comes within reach of 2 and 3: they take the
        // anchors there are at the end.
        let p = [0.0, 0.0, 1.0, 0.0, 2.0, 0.0, 3.0, 0.0, 0.0, 10.0];
        let g = henneberg_minimally_rigid(&p, 2).unwrap();
        assert_eq!(g.edges(), &[(0, 1), (0, 4), (1, 4), (1, 2), (4, 2), (2, 3), (4, 3)]);
        assert_minimal_and_infinitesimal(&g, &p, 2);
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
}
