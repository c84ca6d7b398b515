//! Rigidity matrices `R(p)` and `R̄(p)`, their singular values and numeric
//! rank, `σ_min`/`σ_max` (Theorem 1, Gershgorin remark) and the numeric
//! infinitesimal-rigidity test (the rank lemma).

use super::graph::{check_positions, expected_rank, point, Graph, RigidityError};
use nalgebra::DMatrix;

/// Default relative tolerance of the numeric rank test: a singular value
/// counts as nonzero when it exceeds `DEFAULT_RANK_TOL · σ_max`.
pub const DEFAULT_RANK_TOL: f64 = 1e-9;

/// Largest number of QR iterations the SVD may take per singular value before
/// it gives up (finite input converges in a handful).
const SVD_ITER_PER_VALUE: usize = 1000;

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

pub(super) fn rank_of(sv: &[f64], rel_tol: f64) -> usize {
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

pub(super) fn sigma_pair(sv: &[f64], graph: &Graph, dim: usize) -> (f64, f64) {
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

/// Edges (0-based, in edge order) whose rows of `R̄(p)` are spanned by the
/// rows of earlier edges: the numeric, shape-specific counterpart of
/// [`PebbleReport::redundant_edges`](super::PebbleReport::redundant_edges).
/// Greedy Gram–Schmidt (twice, for stability): a row is redundant when less
/// than `1e-7` of its norm is left after projecting out the earlier rows.
pub(super) fn numerically_redundant_edges(graph: &Graph, rbar: &DMatrix<f64>) -> Vec<(usize, usize)> {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rigidity::testutil::{complete, random_positions};
    use crate::rigidity::{henneberg_random, is_minimally_rigid_2d, rigidity_report};
    use crate::shapes::{square, square_graph};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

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
}
