//! Rank, `σ_min` and `σ_max` of `R̄(p)` for large frameworks, without a
//! dense SVD.
//!
//! A dense SVD of the `|E| × dN` matrix is cubic in N (10–40 s at N = 1000).
//! Here everything works on the sparse `A = R̄ᵀR̄` (`dN × dN`, one `d × d`
//! block per agent and per edge):
//!
//! * **Trivial motions.** Translations and rotations span the kernel `T` of
//!   every framework (`d(d+1)/2` of them unless all agents are collinear in
//!   3-D). Pinning `|T|` well-chosen coordinates (pivoted Gram–Schmidt on the
//!   rows of an orthonormal basis of `T`) removes them: the pinned matrix
//!   `A_red` is nonsingular exactly when the framework is infinitesimally
//!   rigid, and `nullity(A) = |T| + nullity(A_red)`.
//! * **Rank.** `A_red` is factored `L D Lᵀ` in an envelope (skyline) layout
//!   after a reverse Cuthill–McKee ordering of the agents; a pivot below
//!   [`SPARSE_PIVOT_TOL`] times its diagonal entry is a zero pivot (a
//!   mechanism). `rank R(p) = dN − |T| − (zero pivots)`.
//! * **σ_min.** When the framework is infinitesimally rigid, `σ_min²` is the
//!   smallest eigenvalue of `A` on `T^⊥`. Plain Lanczos on `A` would need on
//!   the order of `√κ` iterations, and `κ = λ_max/λ_min` is 10⁸ at N = 1000
//!   and about 10¹⁰ at N = 10⁴ (σ_min of a grid falls like 1/N), so the
//!   Lanczos iteration runs on the pseudo-inverse `A⁺` instead (shift-invert
//!   at 0, each product two triangular solves with the factor), where the
//!   wanted eigenvalue is the largest and well separated: a few dozen
//!   iterations. The value returned is `‖R̄ y‖/‖y‖` of the Ritz vector `y`,
//!   computed from `R̄` itself, so its error is quadratic in the vector's and
//!   no square root of a cancelled difference is taken.
//! * **σ_max**: Lanczos on `A` (largest eigenvalue), same Ritz-vector norm.
//! * A framework with fewer edges than [`expected_rank`] whose rows are
//!   independent has `σ_min = σ_|E|`, the smallest eigenvalue of the edge
//!   Gram matrix `R̄R̄ᵀ` (nonsingular then): the same iteration with that
//!   factor. When the rank is below `min(|E|, expected)`, `σ_min = 0`.
//! * Redundant edges in 3-D (rows spanned by earlier rows, as in the dense
//!   path) are the zero pivots of `R̄R̄ᵀ` factored in edge order: pivot k of
//!   a Gram matrix is the squared distance of row k to the span of the rows
//!   before it.
//!
//! The squared matrices resolve `σ` down to about `√SPARSE_PIVOT_TOL` (1e-5)
//! relative to the rows' norm √2, where the dense path resolves 1e-9 of
//! `σ_max`: a framework with `σ_min` below about 1e-5 counts as not
//! infinitesimally rigid here. Rigid grids have `σ_min` ≈ 6e-4 at N = 1000
//! and 6e-5 at N = 10⁴. Everything is deterministic (a seeded start vector),
//! so the same framework gives the same bits on every run.

use super::graph::{check_positions, expected_rank, point, Graph, RigidityError};
use nalgebra::{DMatrix, SymmetricEigen};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Above this many agents, [`rigidity_report`](super::rigidity_report) and
/// [`framework_rank`] use the sparse path of this module; at or below it, one
/// dense SVD of `R̄` (exact to rounding, and at most about 5 ms: 4 ms at a
/// 10 × 10 grid, against 30 ms at N = 200, where the sparse path takes
/// under 1 ms).
pub const DENSE_MAX_AGENTS: usize = 100;

/// Relative zero-pivot tolerance of the sparse `L D Lᵀ` factorizations: a
/// pivot `d_k ≤ SPARSE_PIVOT_TOL · a_kk` is a zero pivot.
pub const SPARSE_PIVOT_TOL: f64 = 1e-10;

/// Lanczos iterations at most, per extreme eigenvalue.
const LANCZOS_MAX_ITER: usize = 300;

/// Lanczos on `A⁺` (σ_min) stops when the Ritz residual is below this
/// fraction of the Ritz value; the value returned, a Rayleigh quotient of
/// `R̄`, is then accurate to about the square of it.
const LANCZOS_TOL_MIN: f64 = 1e-10;

/// The same for `σ_max` (Lanczos on `A`, where the top of the spectrum is
/// less well separated); the error of `σ_max` is again about its square.
const LANCZOS_TOL_MAX: f64 = 1e-7;

/// Envelope entries above which the 3-D redundant-edge test factors `R̄R̄ᵀ`
/// in the bandwidth-reducing order instead of edge order (then the edges it
/// names are redundant with respect to edges earlier in that order).
const MAX_EDGE_ORDER_ENVELOPE: usize = 1 << 26;

/// Seed of the Lanczos start vectors.
const LANCZOS_SEED: u64 = 0x5eed_0fa1;

/// What the sparse path finds about a framework.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseRigidity {
    /// Numeric rank of `R(p)`.
    pub rank: usize,
    /// `σ_min` as defined by [`sigma_min_max`](super::sigma_min_max): the
    /// `min(|E|, expected_rank)`-th largest singular value of `R̄(p)`
    /// (0 when the rank is below that).
    pub sigma_min: f64,
    /// `σ_max(R̄(p))`.
    pub sigma_max: f64,
    /// Number of independent trivial motions (3 in 2-D and 6 in 3-D, unless
    /// the agents are collinear).
    pub trivial_motions: usize,
}

/// Unit vectors `p_ij/‖p_ij‖` of every edge, flat (`|E|·dim`).
fn unit_vectors(graph: &Graph, positions: &[f64], dim: usize) -> Result<Vec<f64>, RigidityError> {
    let mut out = Vec::with_capacity(graph.edge_count() * dim);
    for &(i, j) in graph.edges() {
        let (pi, pj) = (point(positions, dim, i), point(positions, dim, j));
        let len = pi.iter().zip(pj).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt();
        if len == 0.0 {
            return Err(RigidityError::CoincidentEndpoints { i, j });
        }
        out.extend(pi.iter().zip(pj).map(|(a, b)| (a - b) / len));
    }
    Ok(out)
}

/// `y = R̄ x` (`|E|`), with `x` of length `dN`.
fn rbar_mul(graph: &Graph, units: &[f64], dim: usize, x: &[f64], y: &mut [f64]) {
    for (e, &(i, j)) in graph.edges().iter().enumerate() {
        let u = &units[e * dim..(e + 1) * dim];
        y[e] = (0..dim).map(|k| u[k] * (x[i * dim + k] - x[j * dim + k])).sum();
    }
}

/// `y = R̄ᵀR̄ x`, with scratch `tmp` of length `|E|`.
fn gram_mul(graph: &Graph, units: &[f64], dim: usize, x: &[f64], tmp: &mut [f64], y: &mut [f64]) {
    rbar_mul(graph, units, dim, x, tmp);
    y.fill(0.0);
    for (e, &(i, j)) in graph.edges().iter().enumerate() {
        let u = &units[e * dim..(e + 1) * dim];
        for k in 0..dim {
            y[i * dim + k] += u[k] * tmp[e];
            y[j * dim + k] -= u[k] * tmp[e];
        }
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn norm(a: &[f64]) -> f64 {
    dot(a, a).sqrt()
}

/// An orthonormal basis of the trivial motions (translations and rotations
/// about the centroid) of `n` agents at `positions`, each of length `n·dim`;
/// dependent ones (collinear agents in 3-D, or fewer than 3 agents) dropped.
fn trivial_motions(positions: &[f64], n: usize, dim: usize) -> Vec<Vec<f64>> {
    let mut c = vec![0.0; dim];
    for i in 0..n {
        for k in 0..dim {
            c[k] += positions[i * dim + k] / n as f64;
        }
    }
    let mut raw: Vec<Vec<f64>> = Vec::new();
    for k in 0..dim {
        let mut t = vec![0.0; n * dim];
        for i in 0..n {
            t[i * dim + k] = 1.0;
        }
        raw.push(t);
    }
    // Rotation in the (a, b) plane: velocity (−q_b, q_a) in those coordinates.
    let planes: &[(usize, usize)] = if dim == 2 { &[(0, 1)] } else { &[(0, 1), (1, 2), (0, 2)] };
    for &(a, b) in planes {
        let mut t = vec![0.0; n * dim];
        for i in 0..n {
            let (qa, qb) = (positions[i * dim + a] - c[a], positions[i * dim + b] - c[b]);
            t[i * dim + a] = -qb;
            t[i * dim + b] = qa;
        }
        raw.push(t);
    }
    let mut basis: Vec<Vec<f64>> = Vec::new();
    for mut t in raw {
        let len0 = norm(&t);
        if len0 == 0.0 {
            continue;
        }
        for _ in 0..2 {
            for b in &basis {
                let c = dot(b, &t);
                t.iter_mut().zip(b).for_each(|(x, y)| *x -= c * y);
            }
        }
        let len = norm(&t);
        if len > 1e-10 * len0 {
            t.iter_mut().for_each(|x| *x /= len);
            basis.push(t);
        }
    }
    basis
}

/// Removes the components along the orthonormal `basis`.
fn project_out(basis: &[Vec<f64>], x: &mut [f64]) {
    for _ in 0..2 {
        for b in basis {
            let c = dot(b, x);
            x.iter_mut().zip(b).for_each(|(v, w)| *v -= c * w);
        }
    }
}

/// Coordinates to pin so that the trivial motions restricted to them are
/// invertible: pivoted Gram–Schmidt on the rows of the basis (each row a
/// `|T|`-vector), largest remaining norm first.
fn pinned_coordinates(basis: &[Vec<f64>], len: usize) -> Vec<usize> {
    let t = basis.len();
    let mut rows: Vec<Vec<f64>> = (0..len).map(|r| basis.iter().map(|b| b[r]).collect()).collect();
    let mut pinned = Vec::with_capacity(t);
    for _ in 0..t {
        let (best, _) = rows
            .iter()
            .enumerate()
            .filter(|(r, _)| !pinned.contains(r))
            .map(|(r, v)| (r, dot(v, v)))
            .fold((usize::MAX, -1.0), |acc, (r, s)| if s > acc.1 { (r, s) } else { acc });
        pinned.push(best);
        let q: Vec<f64> = {
            let v = &rows[best];
            let l = norm(v);
            v.iter().map(|x| x / l).collect()
        };
        for v in rows.iter_mut() {
            let c = dot(&q, v);
            v.iter_mut().zip(&q).for_each(|(x, y)| *x -= c * y);
        }
    }
    pinned
}

/// Reverse Cuthill–McKee order of a graph given by adjacency lists: a
/// permutation (`order[new] = old`) that keeps neighbours close, so the
/// envelope of a matrix with that sparsity stays narrow.
fn rcm_order(adj: &[&[usize]]) -> Vec<usize> {
    let n = adj.len();
    let mut seen = vec![false; n];
    let mut order = Vec::with_capacity(n);
    let bfs = |start: usize, seen: &mut Vec<bool>, out: &mut Vec<usize>| -> usize {
        // Breadth-first from `start`, neighbours by increasing degree; returns the last vertex.
        let begin = out.len();
        seen[start] = true;
        out.push(start);
        let mut head = begin;
        let mut nbrs: Vec<usize> = Vec::new();
        while head < out.len() {
            let v = out[head];
            head += 1;
            nbrs.clear();
            nbrs.extend(adj[v].iter().copied().filter(|&w| !seen[w]));
            nbrs.sort_by_key(|&w| (adj[w].len(), w));
            for &w in &nbrs {
                if !seen[w] {
                    seen[w] = true;
                    out.push(w);
                }
            }
        }
        out[out.len() - 1]
    };
    let mut by_degree: Vec<usize> = (0..n).collect();
    by_degree.sort_by_key(|&v| (adj[v].len(), v));
    for &s in &by_degree {
        if seen[s] {
            continue;
        }
        // A pseudo-peripheral start: the far end of a first sweep.
        let mut scratch_seen = seen.clone();
        let mut scratch = Vec::new();
        let far = bfs(s, &mut scratch_seen, &mut scratch);
        bfs(far, &mut seen, &mut order);
    }
    order.reverse();
    order
}

/// A symmetric matrix in envelope (skyline) storage, factored in place as
/// `L D Lᵀ` with zero pivots dropped.
#[derive(Debug, Clone)]
struct Skyline {
    /// First column of the envelope of each row.
    first: Vec<usize>,
    /// Offset of each row's first entry in `data`.
    start: Vec<usize>,
    /// Row i: columns `first[i]..=i` (the diagonal last).
    data: Vec<f64>,
    /// Whether each pivot was dropped as zero.
    zero: Vec<bool>,
}

impl Skyline {
    /// An all-zero matrix with the envelope `first`.
    fn new(first: Vec<usize>) -> Self {
        let mut start = Vec::with_capacity(first.len() + 1);
        let mut total = 0usize;
        for (i, &f) in first.iter().enumerate() {
            start.push(total);
            total += i - f + 1;
        }
        start.push(total);
        let n = first.len();
        Self { first, start, data: vec![0.0; total], zero: vec![false; n] }
    }

    /// Envelope entries of the lower triangle with `first`.
    fn envelope(first: &[usize]) -> usize {
        first.iter().enumerate().map(|(i, &f)| i - f + 1).sum()
    }

    fn n(&self) -> usize {
        self.first.len()
    }

    /// Adds `v` at `(r, c)`, `r ≥ c` inside the envelope.
    fn add(&mut self, r: usize, c: usize, v: f64) {
        let (r, c) = if r >= c { (r, c) } else { (c, r) };
        let k = self.start[r] + c - self.first[r];
        self.data[k] += v;
    }

    /// `L D Lᵀ` in place; returns the number of zero pivots.
    fn factor(&mut self, rel_tol: f64) -> usize {
        let n = self.n();
        let mut zeros = 0;
        for i in 0..n {
            let fi = self.first[i];
            let (before, rest) = self.data.split_at_mut(self.start[i]);
            let row = &mut rest[..i - fi + 1];
            let a_ii = row[i - fi];
            // g_ik = a_ik − Σ_m g_im l_km (row k of L is final).
            for k in fi..i {
                let fk = self.first[k];
                let lo = fi.max(fk);
                let lk = &before[self.start[k]..self.start[k] + (k - fk)];
                let s = dot(&row[lo - fi..k - fi], &lk[lo - fk..]);
                row[k - fi] -= s;
            }
            let mut dsum = 0.0;
            for k in fi..i {
                let dk = before[self.start[k] + (k - self.first[k])];
                let g = row[k - fi];
                let l = if dk == 0.0 { 0.0 } else { g / dk };
                dsum += g * l;
                row[k - fi] = l;
            }
            let d = a_ii - dsum;
            // NaN counts as zero too.
            if d.is_nan() || d <= rel_tol * a_ii {
                row[i - fi] = 0.0;
                self.zero[i] = true;
                zeros += 1;
            } else {
                row[i - fi] = d;
            }
        }
        zeros
    }

    /// Solves `L D Lᵀ x = b` in place (components at zero pivots set to 0).
    fn solve(&self, x: &mut [f64]) {
        let n = self.n();
        for i in 0..n {
            let fi = self.first[i];
            let row = &self.data[self.start[i]..self.start[i] + (i - fi)];
            x[i] -= dot(row, &x[fi..i]);
        }
        for (i, xi) in x.iter_mut().enumerate().take(n) {
            let d = self.data[self.start[i] + i - self.first[i]];
            *xi = if d == 0.0 { 0.0 } else { *xi / d };
        }
        for i in (0..n).rev() {
            let fi = self.first[i];
            let xi = x[i];
            let row = &self.data[self.start[i]..self.start[i] + (i - fi)];
            for (xk, l) in x[fi..i].iter_mut().zip(row) {
                *xk -= l * xi;
            }
        }
    }
}

/// `A_red`: `R̄ᵀR̄` without the pinned coordinates, agents in RCM order.
/// Returns the factor-to-be and, per coordinate, its index in it (`None` when
/// pinned).
fn pinned_gram(graph: &Graph, units: &[f64], dim: usize, pinned: &[usize]) -> (Skyline, Vec<Option<usize>>) {
    let n = graph.n();
    let adj: Vec<&[usize]> = (0..n).map(|i| graph.neighbors(i)).collect();
    let order = rcm_order(&adj);
    let mut index = vec![None; n * dim];
    let mut next = 0;
    for &v in &order {
        for k in 0..dim {
            let c = v * dim + k;
            if !pinned.contains(&c) {
                index[c] = Some(next);
                next += 1;
            }
        }
    }
    let mut first: Vec<usize> = (0..next).collect();
    let mut touch = |a: usize, b: usize| {
        if let (Some(x), Some(y)) = (index[a], index[b]) {
            let (r, c) = if x >= y { (x, y) } else { (y, x) };
            first[r] = first[r].min(c);
        }
    };
    for &(i, j) in graph.edges() {
        for k in 0..dim {
            for l in 0..dim {
                touch(i * dim + k, i * dim + l);
                touch(j * dim + k, j * dim + l);
                touch(i * dim + k, j * dim + l);
            }
        }
    }
    let mut a = Skyline::new(first);
    for (e, &(i, j)) in graph.edges().iter().enumerate() {
        let u = &units[e * dim..(e + 1) * dim];
        for k in 0..dim {
            for l in 0..dim {
                let v = u[k] * u[l];
                let mut put = |p: usize, q: usize, v: f64| {
                    if let (Some(x), Some(y)) = (index[p], index[q]) {
                        // Each unordered off-diagonal pair once, the diagonal as is.
                        if x >= y {
                            a.add(x, y, v);
                        }
                    }
                };
                put(i * dim + k, i * dim + l, v);
                put(j * dim + k, j * dim + l, v);
                put(i * dim + k, j * dim + l, -v);
                put(j * dim + l, i * dim + k, -v);
            }
        }
    }
    (a, index)
}

/// The edge Gram matrix `R̄R̄ᵀ` with rows in `order` (`order[new] = edge`).
fn edge_gram(graph: &Graph, units: &[f64], dim: usize, order: &[usize]) -> Skyline {
    let m = graph.edge_count();
    let mut pos = vec![0usize; m];
    for (new, &e) in order.iter().enumerate() {
        pos[e] = new;
    }
    let mut first: Vec<usize> = (0..m).collect();
    for v in 0..graph.n() {
        let inc = graph.incident_edges(v);
        let lo = inc.iter().map(|&e| pos[e]).min().unwrap_or(0);
        for &e in inc {
            first[pos[e]] = first[pos[e]].min(lo);
        }
    }
    let mut g = Skyline::new(first);
    for v in 0..graph.n() {
        let inc = graph.incident_edges(v);
        for (a, &e) in inc.iter().enumerate() {
            for &f in &inc[a..] {
                // Row e of R̄ at vertex v is ±u_e (+ at its first endpoint).
                let se = if graph.edges()[e].0 == v { 1.0 } else { -1.0 };
                let sf = if graph.edges()[f].0 == v { 1.0 } else { -1.0 };
                let ue = &units[e * dim..(e + 1) * dim];
                let uf = &units[f * dim..(f + 1) * dim];
                let val = se * sf * dot(ue, uf);
                if e == f {
                    g.add(pos[e], pos[e], val);
                } else {
                    g.add(pos[e], pos[f], val);
                }
            }
        }
    }
    g
}

/// Edge envelope of `R̄R̄ᵀ` in an edge order, without building it.
fn edge_envelope(graph: &Graph, pos: &[usize]) -> usize {
    let mut first: Vec<usize> = (0..graph.edge_count()).collect();
    for v in 0..graph.n() {
        let inc = graph.incident_edges(v);
        let lo = inc.iter().map(|&e| pos[e]).min().unwrap_or(0);
        for &e in inc {
            first[pos[e]] = first[pos[e]].min(lo);
        }
    }
    Skyline::envelope(&first)
}

/// Largest eigenvalue of the symmetric operator `op` on the subspace kept by
/// `project` (Lanczos with full reorthogonalization, seeded start): the
/// Ritz vector, unit length.
fn lanczos_top(len: usize, tol: f64, op: &mut dyn FnMut(&[f64], &mut [f64]), project: &dyn Fn(&mut [f64])) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(LANCZOS_SEED);
    let mut q: Vec<f64> = (0..len).map(|_| rng.gen_range(-1.0..1.0)).collect();
    project(&mut q);
    let l = norm(&q);
    if l == 0.0 {
        return q;
    }
    q.iter_mut().for_each(|x| *x /= l);
    let mut basis: Vec<Vec<f64>> = vec![q];
    let (mut alpha, mut beta): (Vec<f64>, Vec<f64>) = (Vec::new(), Vec::new());
    let mut w = vec![0.0; len];
    let ritz = |alpha: &[f64], beta: &[f64]| {
        let m = alpha.len();
        let t = DMatrix::from_fn(m, m, |i, j| {
            if i == j {
                alpha[i]
            } else if i + 1 == j || j + 1 == i {
                beta[i.min(j)]
            } else {
                0.0
            }
        });
        let eig = SymmetricEigen::new(t);
        let top = (0..m).max_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b])).unwrap_or(0);
        (eig.eigenvalues[top], eig.eigenvectors.column(top).iter().copied().collect::<Vec<f64>>())
    };
    let mut coeffs = vec![1.0];
    for it in 0..LANCZOS_MAX_ITER {
        op(&basis[it], &mut w);
        project(&mut w);
        let a = dot(&w, &basis[it]);
        alpha.push(a);
        // Full reorthogonalization (twice): the basis stays orthonormal.
        for _ in 0..2 {
            for b in &basis {
                let c = dot(b, &w);
                w.iter_mut().zip(b).for_each(|(x, y)| *x -= c * y);
            }
        }
        let b = norm(&w);
        let last = b <= 1e-300 || it + 1 == LANCZOS_MAX_ITER || it + 1 == len;
        // The small eigenproblem costs m³: solved every step at first, then every 10th.
        if last || it < 20 || it % 10 == 9 {
            let (theta, s) = ritz(&alpha, &beta);
            coeffs = s;
            let residual = b * coeffs.last().copied().unwrap_or(0.0).abs();
            if last || residual <= tol * theta.abs() {
                break;
            }
        }
        beta.push(b);
        basis.push(w.iter().map(|x| x / b).collect());
    }
    let mut y = vec![0.0; len];
    for (c, b) in coeffs.iter().zip(&basis) {
        y.iter_mut().zip(b).for_each(|(x, v)| *x += c * v);
    }
    project(&mut y);
    let l = norm(&y);
    if l > 0.0 {
        y.iter_mut().for_each(|x| *x /= l);
    }
    y
}

/// `‖R̄ y‖` for a unit `y`.
fn rbar_norm(graph: &Graph, units: &[f64], dim: usize, y: &[f64]) -> f64 {
    let mut t = vec![0.0; graph.edge_count()];
    rbar_mul(graph, units, dim, y, &mut t);
    norm(&t)
}

/// Rank, `σ_min` and `σ_max` of `R̄(p)` by the sparse path (see the module
/// documentation); for any N, though meant for N above [`DENSE_MAX_AGENTS`].
pub fn sparse_rigidity(graph: &Graph, positions: &[f64], dim: usize) -> Result<SparseRigidity, RigidityError> {
    let n = graph.n();
    check_positions(n, positions, dim)?;
    let units = unit_vectors(graph, positions, dim)?;
    let len = n * dim;
    let m = graph.edge_count();
    if m == 0 {
        return Ok(SparseRigidity { rank: 0, sigma_min: 0.0, sigma_max: 0.0, trivial_motions: 0 });
    }
    let basis = trivial_motions(positions, n, dim);
    let pinned = pinned_coordinates(&basis, len);
    let (mut a, index) = pinned_gram(graph, &units, dim, &pinned);
    let zeros = a.factor(SPARSE_PIVOT_TOL);
    let rank = len - basis.len() - zeros;
    let expected = expected_rank(n, dim);
    let r = m.min(expected);

    // σ_max: Lanczos on R̄ᵀR̄ (its top eigenvector is orthogonal to T).
    let mut tmp = vec![0.0; m];
    let project_t = |x: &mut [f64]| project_out(&basis, x);
    let top = lanczos_top(len, LANCZOS_TOL_MAX, &mut |x, y| gram_mul(graph, &units, dim, x, &mut tmp, y), &project_t);
    let sigma_max = rbar_norm(graph, &units, dim, &top);

    let sigma_min = if rank < r {
        0.0
    } else if rank == expected {
        // Rigid: A⁺ on T^⊥ through the pinned factor.
        let mut free = vec![0.0; a.n()];
        let mut op = |x: &[f64], y: &mut [f64]| {
            for (c, idx) in index.iter().enumerate() {
                if let Some(k) = idx {
                    free[*k] = x[c];
                }
            }
            a.solve(&mut free);
            for (c, idx) in index.iter().enumerate() {
                y[c] = idx.map_or(0.0, |k| free[k]);
            }
        };
        let y = lanczos_top(len, LANCZOS_TOL_MIN, &mut op, &project_t);
        rbar_norm(graph, &units, dim, &y)
    } else {
        // rank == |E| < expected: the rows are independent, R̄R̄ᵀ is nonsingular.
        let adj: Vec<&[usize]> = (0..n).map(|i| graph.neighbors(i)).collect();
        let order = edges_by_vertex_order(graph, &rcm_order(&adj));
        let mut g = edge_gram(graph, &units, dim, &order);
        g.factor(SPARSE_PIVOT_TOL);
        let mut pos = vec![0usize; m];
        for (new, &e) in order.iter().enumerate() {
            pos[e] = new;
        }
        let mut buf = vec![0.0; m];
        let mut op = |x: &[f64], y: &mut [f64]| {
            for e in 0..m {
                buf[pos[e]] = x[e];
            }
            g.solve(&mut buf);
            for e in 0..m {
                y[e] = buf[pos[e]];
            }
        };
        let z = lanczos_top(m, LANCZOS_TOL_MIN, &mut op, &|_| {});
        // z is a left singular vector: σ = ‖R̄ᵀ z‖.
        let mut y = vec![0.0; len];
        for (e, &(i, j)) in graph.edges().iter().enumerate() {
            let u = &units[e * dim..(e + 1) * dim];
            for k in 0..dim {
                y[i * dim + k] += u[k] * z[e];
                y[j * dim + k] -= u[k] * z[e];
            }
        }
        norm(&y)
    };
    Ok(SparseRigidity { rank, sigma_min, sigma_max, trivial_motions: basis.len() })
}

/// Edges sorted by the positions of their endpoints in `vertex_order`.
fn edges_by_vertex_order(graph: &Graph, vertex_order: &[usize]) -> Vec<usize> {
    let mut pos = vec![0usize; graph.n()];
    for (new, &v) in vertex_order.iter().enumerate() {
        pos[v] = new;
    }
    let mut order: Vec<usize> = (0..graph.edge_count()).collect();
    order.sort_by_key(|&e| {
        let (i, j) = graph.edges()[e];
        let (a, b) = (pos[i].min(pos[j]), pos[i].max(pos[j]));
        (b, a, e)
    });
    order
}

/// Edges (0-based) whose rows of `R̄(p)` are spanned by the rows of earlier
/// edges, by the zero pivots of `R̄R̄ᵀ` factored in edge order (the sparse
/// counterpart of the dense Gram–Schmidt test; see the module
/// documentation for the order used when that envelope is too large).
///
/// `count = |E| − rank` is how many there are (the rank from the pinned
/// factorization, which no edge order affects). Pivot k of the Gram matrix
/// is the squared distance of row k to the earlier rows, computed with an
/// error of about ε·κ² of those rows, so when near-dependent earlier rows
/// leave a redundant row's pivot above [`SPARSE_PIVOT_TOL`] the tolerance is
/// raised, a decade at a time up to [`REDUNDANT_MAX_TOL`], until the count
/// is met. Should none meet it, frameworks of at most
/// [`REDUNDANT_DENSE_MAX_AGENTS`] agents get the dense Gram–Schmidt test, and
/// larger ones the list at the tolerance whose count came closest.
pub(super) fn sparse_redundant_edges(
    graph: &Graph,
    positions: &[f64],
    dim: usize,
    count: usize,
) -> Result<Vec<(usize, usize)>, RigidityError> {
    let units = unit_vectors(graph, positions, dim)?;
    let m = graph.edge_count();
    let identity: Vec<usize> = (0..m).collect();
    let order = if edge_envelope(graph, &identity) <= MAX_EDGE_ORDER_ENVELOPE {
        identity
    } else {
        let adj: Vec<&[usize]> = (0..graph.n()).map(|i| graph.neighbors(i)).collect();
        edges_by_vertex_order(graph, &rcm_order(&adj))
    };
    let g0 = edge_gram(graph, &units, dim, &order);
    let mut best: Option<Vec<usize>> = None;
    let mut tol = SPARSE_PIVOT_TOL;
    while tol <= REDUNDANT_MAX_TOL * 1.000001 {
        let mut g = g0.clone();
        g.factor(tol);
        let mut out: Vec<usize> = (0..m).filter(|&k| g.zero[k]).map(|k| order[k]).collect();
        out.sort_unstable();
        let miss = |v: &Vec<usize>| v.len().abs_diff(count);
        if best.as_ref().is_none_or(|b| miss(&out) < miss(b)) {
            best = Some(out);
        }
        if best.as_ref().is_some_and(|b| b.len() == count) {
            break;
        }
        tol *= 10.0;
    }
    let best = best.unwrap_or_default();
    if best.len() != count && graph.n() <= REDUNDANT_DENSE_MAX_AGENTS {
        let rbar = super::normalized_rigidity_matrix(graph, positions, dim)?;
        return Ok(super::matrix::numerically_redundant_edges(graph, &rbar));
    }
    Ok(best.into_iter().map(|e| graph.edges()[e]).collect())
}

/// The largest zero-pivot tolerance [`sparse_redundant_edges`] tries
/// (squared distances below 1e-6 of a row's 2: a distance of 1.4e-3).
const REDUNDANT_MAX_TOL: f64 = 1e-6;

/// Up to this many agents [`sparse_redundant_edges`] falls back to the dense
/// Gram–Schmidt test when no tolerance meets the count (a few seconds at
/// 3-D's 1500 columns).
const REDUNDANT_DENSE_MAX_AGENTS: usize = 500;

/// Numeric rank of `R(p)`: one dense SVD up to [`DENSE_MAX_AGENTS`] agents
/// (relative tolerance [`DEFAULT_RANK_TOL`](super::DEFAULT_RANK_TOL)), the
/// sparse factorization above.
pub fn framework_rank(graph: &Graph, positions: &[f64], dim: usize) -> Result<usize, RigidityError> {
    if graph.n() <= DENSE_MAX_AGENTS {
        let r = super::rigidity_matrix(graph, positions, dim)?;
        return Ok(super::matrix_rank(&r, super::DEFAULT_RANK_TOL));
    }
    check_positions(graph.n(), positions, dim)?;
    // R(p) and R̄(p) have the same rank; a coincident pair only lowers it, so
    // such an edge's row (zero in R) is left out.
    let keep: Vec<(usize, usize)> =
        graph.edges().iter().copied().filter(|&(i, j)| point(positions, dim, i) != point(positions, dim, j)).collect();
    let g = Graph::new(graph.n(), keep)?;
    sparse_rank(&g, positions, dim)
}

/// Rank only (no eigenvalues).
fn sparse_rank(graph: &Graph, positions: &[f64], dim: usize) -> Result<usize, RigidityError> {
    let n = graph.n();
    let units = unit_vectors(graph, positions, dim)?;
    let basis = trivial_motions(positions, n, dim);
    let pinned = pinned_coordinates(&basis, n * dim);
    let (mut a, _) = pinned_gram(graph, &units, dim, &pinned);
    let zeros = a.factor(SPARSE_PIVOT_TOL);
    Ok(n * dim - basis.len() - zeros)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rigidity::testutil::random_positions;
    use crate::rigidity::{
        henneberg_minimally_rigid, henneberg_random, matrix_rank, normalized_rigidity_matrix, rigidity_matrix,
        rigidity_report, sigma_min_max, singular_values, DEFAULT_RANK_TOL,
    };
    use crate::shapes;

    /// Random graph near the rigidity threshold: a Henneberg graph with
    /// `drop` edges removed and `add` random edges added.
    fn graph(rng: &mut ChaCha8Rng, n: usize, dim: usize, drop: usize, add: usize) -> Graph {
        let g = henneberg_random(n, dim, &mut |m| rng.gen_range(0..m)).unwrap();
        let mut edges = g.edges().to_vec();
        for _ in 0..drop {
            let k = rng.gen_range(0..edges.len());
            edges.remove(k);
        }
        let mut added = 0;
        while added < add {
            let (i, j) = (rng.gen_range(0..n), rng.gen_range(0..n));
            if i != j && !edges.iter().any(|&(a, b)| (a, b) == (i, j) || (a, b) == (j, i)) {
                edges.insert(rng.gen_range(0..=edges.len()), (i, j));
                added += 1;
            }
        }
        Graph::new(n, edges).unwrap()
    }

    fn close(a: f64, b: f64, rel: f64) -> bool {
        (a - b).abs() <= rel * b.abs().max(1e-300)
    }

    #[test]
    fn rigidity_sparse_agrees_with_the_dense_svd_on_random_frameworks() {
        let mut rng = ChaCha8Rng::seed_from_u64(77);
        let (mut rigid, mut flexible, mut redundant, mut dependent) = (0, 0, 0, 0);
        for trial in 0..60 {
            let dim = 2 + trial % 2;
            let n = 30 + (trial * 7) % 50;
            let (drop, add) = [(0, 0), (1, 0), (3, 0), (0, 2), (0, 9), (2, 4)][trial % 6];
            let g = graph(&mut rng, n, dim, drop, add);
            let p = random_positions(&mut rng, n, dim);
            let s = sparse_rigidity(&g, &p, dim).unwrap();
            let sv = singular_values(&normalized_rigidity_matrix(&g, &p, dim).unwrap());
            let rank = matrix_rank(&rigidity_matrix(&g, &p, dim).unwrap(), DEFAULT_RANK_TOL);
            assert_eq!(s.rank, rank, "trial {trial}: N = {n}, {dim}-D, |E| = {}", g.edge_count());
            assert_eq!(s.trivial_motions, dim * (dim + 1) / 2);
            let (lo, hi) = sigma_min_max(&g, &p, dim).unwrap();
            assert!(close(s.sigma_max, hi, 1e-9), "trial {trial}: σ_max {} vs {hi}", s.sigma_max);
            let r = g.edge_count().min(expected_rank(n, dim));
            if rank < r {
                // The dense r-th value is rounding noise, the sparse one exactly 0.
                assert_eq!(s.sigma_min, 0.0);
                assert!(lo < 1e-12 * hi, "trial {trial}: {lo}");
                dependent += 1;
            } else {
                assert!(close(s.sigma_min, lo, 1e-9), "trial {trial}: σ_min {} vs {lo} ({sv:?})", s.sigma_min);
            }
            rigid += usize::from(rank == expected_rank(n, dim));
            flexible += usize::from(rank < expected_rank(n, dim));
            redundant += usize::from(g.edge_count() > rank);
        }
        assert!(
            rigid >= 15 && flexible >= 15 && redundant >= 15 && dependent >= 3,
            "{rigid} {flexible} {redundant} {dependent}"
        );
    }

    #[test]
    fn rigidity_sparse_agrees_on_grids_and_degenerate_shapes() {
        // A grid (many collinear triples) with its Henneberg graph: rigid.
        let p = shapes::grid(12, 20, 1.0).unwrap();
        let g = henneberg_minimally_rigid(&p, 2).unwrap();
        let s = sparse_rigidity(&g, &p, 2).unwrap();
        let (lo, hi) = sigma_min_max(&g, &p, 2).unwrap();
        assert_eq!(s.rank, expected_rank(240, 2));
        assert!(close(s.sigma_min, lo, 1e-10) && close(s.sigma_max, hi, 1e-10), "{s:?} vs {lo} {hi}");
        // A generically rigid graph with every agent on one line: rank 2N − 3 − (N − 2).
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let g = henneberg_random(60, 2, &mut |m| rng.gen_range(0..m)).unwrap();
        let line: Vec<f64> = (0..60).flat_map(|i| [i as f64 + 0.1 * (i as f64).sin(), 0.0]).collect();
        let s = sparse_rigidity(&g, &line, 2).unwrap();
        let rank = matrix_rank(&rigidity_matrix(&g, &line, 2).unwrap(), DEFAULT_RANK_TOL);
        assert_eq!((s.rank, rank), (59, 59));
        assert_eq!(s.sigma_min, 0.0);
        // 3-D: all agents in one plane.
        let g = henneberg_random(40, 3, &mut |m| rng.gen_range(0..m)).unwrap();
        let flat: Vec<f64> = (0..40).flat_map(|i| [(i % 7) as f64, (i / 7) as f64 + 0.01 * i as f64, 0.0]).collect();
        let s = sparse_rigidity(&g, &flat, 3).unwrap();
        let rank = matrix_rank(&rigidity_matrix(&g, &flat, 3).unwrap(), DEFAULT_RANK_TOL);
        assert_eq!(s.rank, rank);
        assert!(rank < expected_rank(40, 3));
        // Coincident endpoints are named, as by the dense path.
        let mut same = random_positions(&mut rng, 40, 3);
        let (i, j) = g.edges()[5];
        for k in 0..3 {
            same[j * 3 + k] = same[i * 3 + k];
        }
        assert_eq!(sparse_rigidity(&g, &same, 3).unwrap_err(), RigidityError::CoincidentEndpoints { i, j });
    }

    #[test]
    fn rigidity_sparse_redundant_edges_are_the_dense_ones() {
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let mut found = 0;
        for trial in 0..12 {
            let n = 25 + 5 * trial;
            let g = graph(&mut rng, n, 3, trial % 3, 1 + trial % 5);
            let p = random_positions(&mut rng, n, 3);
            let rbar = normalized_rigidity_matrix(&g, &p, 3).unwrap();
            let dense = super::super::matrix::numerically_redundant_edges(&g, &rbar);
            let rank = sparse_rigidity(&g, &p, 3).unwrap().rank;
            assert_eq!(rank, matrix_rank(&rigidity_matrix(&g, &p, 3).unwrap(), DEFAULT_RANK_TOL));
            let sparse = sparse_redundant_edges(&g, &p, 3, g.edge_count() - rank).unwrap();
            assert_eq!(sparse, dense, "trial {trial}");
            found += dense.len();
        }
        assert!(found >= 12, "{found}");
    }

    #[test]
    fn rigidity_report_above_the_dense_limit_uses_the_sparse_path() {
        // N = 150 > DENSE_MAX_AGENTS: the report's numbers against one dense SVD.
        let p = shapes::grid(10, 15, 1.0).unwrap();
        let g = henneberg_minimally_rigid(&p, 2).unwrap();
        assert!(g.n() > DENSE_MAX_AGENTS);
        let report = rigidity_report(&g, &p, 2).unwrap();
        let (lo, hi) = sigma_min_max(&g, &p, 2).unwrap();
        assert!(report.is_ok(), "{:?}", report.problems());
        assert_eq!(report.rank, expected_rank(150, 2));
        assert!(close(report.sigma_min, lo, 1e-10) && close(report.sigma_max, hi, 1e-10));
        assert_eq!(framework_rank(&g, &p, 2).unwrap(), report.rank);
        // One edge fewer: flexible, named with the pebble game's count.
        let fewer = Graph::new(150, g.edges()[1..].to_vec()).unwrap();
        let report = rigidity_report(&fewer, &p, 2).unwrap();
        assert!(!report.infinitesimally_rigid);
        assert_eq!(report.rank, expected_rank(150, 2) - 1);
        assert!(report.diagnosis().unwrap().contains("graph is flexible: 296 independent edges, needs 297"));
        // 3-D, above the limit, with two redundant edges.
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let g3 = graph(&mut rng, 120, 3, 0, 2);
        let p3 = random_positions(&mut rng, 120, 3);
        let report = rigidity_report(&g3, &p3, 3).unwrap();
        assert!(report.infinitesimally_rigid);
        assert_eq!(report.redundant_edges.len(), 2);
        assert_eq!(report.minimally_rigid, Some(false));
        let rbar = normalized_rigidity_matrix(&g3, &p3, 3).unwrap();
        assert_eq!(report.redundant_edges, super::super::matrix::numerically_redundant_edges(&g3, &rbar));
        assert_eq!(framework_rank(&g3, &p3, 3).unwrap(), expected_rank(120, 3));
    }

    #[test]
    fn rigidity_sparse_pieces() {
        // RCM keeps a path's neighbours adjacent, whatever the numbering.
        let adj: Vec<Vec<usize>> = vec![vec![3], vec![2, 4], vec![1, 3], vec![0, 2], vec![1]];
        let refs: Vec<&[usize]> = adj.iter().map(Vec::as_slice).collect();
        let order = rcm_order(&refs);
        let mut pos = [0; 5];
        for (k, &v) in order.iter().enumerate() {
            pos[v] = k;
        }
        for (v, nb) in adj.iter().enumerate() {
            assert!(nb.iter().all(|&w| pos[v].abs_diff(pos[w]) == 1), "{order:?}");
        }
        // L D Lᵀ of a small SPD matrix, and of a singular one (one zero pivot).
        let m = [[4.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 2.0]];
        let mut a = Skyline::new(vec![0, 0, 1]);
        for (i, row) in m.iter().enumerate() {
            for (j, &v) in row.iter().enumerate().take(i + 1) {
                if v != 0.0 || j + 1 >= i {
                    a.add(i, j, v);
                }
            }
        }
        assert_eq!(a.factor(SPARSE_PIVOT_TOL), 0);
        let mut x = [1.0, 2.0, 3.0];
        a.solve(&mut x);
        for (row, b) in m.iter().zip([1.0, 2.0, 3.0]) {
            assert!((dot(row, &x) - b).abs() < 1e-14);
        }
        let mut s = Skyline::new(vec![0, 0]);
        s.add(0, 0, 1.0);
        s.add(1, 0, 1.0);
        s.add(1, 1, 1.0);
        assert_eq!(s.factor(SPARSE_PIVOT_TOL), 1);
        // Trivial motions: 3 in 2-D, 6 in 3-D, 5 for collinear 3-D agents.
        let line3: Vec<f64> = (0..5).flat_map(|i| [i as f64, 2.0 * i as f64, 0.5]).collect();
        assert_eq!(trivial_motions(&line3, 5, 3).len(), 5);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert_eq!(trivial_motions(&random_positions(&mut rng, 6, 3), 6, 3).len(), 6);
        assert_eq!(trivial_motions(&random_positions(&mut rng, 6, 2), 6, 2).len(), 3);
    }
}
