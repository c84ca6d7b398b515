//! Desired formation shapes as flat position slices, and the desired
//! distances `d_ij` they induce on a graph.
//!
//! Positions follow the convention of [`crate::rigidity`]: one flat
//! `Vec<f64>` of length `N·d`, agent `i` (0-based) at `[i*d..(i+1)*d]`. A
//! distance-based formation is defined only up to rigid motions, so every
//! shape here is placed with agent 1 (index 0) at the origin and agent 2
//! (index 1) on the positive x axis; shift or rotate freely.

use thiserror::Error;

use crate::rigidity::{Graph, RigidityError};

/// Why a shape could not be built.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ShapeError {
    /// Too few vertices for the shape.
    #[error("a {shape} needs at least {min} agents, got {n}")]
    TooFewAgents {
        /// Name of the shape.
        shape: &'static str,
        /// Smallest allowed count.
        min: usize,
        /// Count asked for.
        n: usize,
    },
    /// A length (side, spacing) that is not a positive finite number.
    #[error("{what} must be a positive finite number, got {value}")]
    InvalidLength {
        /// Which length.
        what: &'static str,
        /// Value given.
        value: f64,
    },
    /// The shape would have more agents than can be addressed.
    #[error("a {rows} × {cols} grid is too large")]
    TooLarge {
        /// Rows asked for.
        rows: usize,
        /// Columns asked for.
        cols: usize,
    },
}

fn check_length(what: &'static str, value: f64) -> Result<(), ShapeError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(ShapeError::InvalidLength { what, value })
    }
}

/// Regular `n`-gon (2-D, `n ≥ 3`) with side `side`, vertices numbered
/// counter-clockwise: agent 1 at `(0, 0)`, agent 2 at `(side, 0)`, the rest
/// above the x axis. `regular_polygon(4, d)` is [`square`]`(d)` up to rounding.
///
/// The trigonometry is `libm`'s, not std's (which calls the host's C library
/// and may differ in the last bit between hosts), so the shape and the desired
/// distances derived from it are bit-identical on every host.
pub fn regular_polygon(n: usize, side: f64) -> Result<Vec<f64>, ShapeError> {
    if n < 3 {
        return Err(ShapeError::TooFewAgents { shape: "regular polygon", min: 3, n });
    }
    check_length("polygon side", side)?;
    let half = std::f64::consts::PI / n as f64;
    let radius = side / (2.0 * libm::sin(half));
    let (cx, cy) = (side / 2.0, side / (2.0 * libm::tan(half)));
    let mut out = Vec::with_capacity(2 * n);
    for k in 0..n {
        // Vertex 0 sits at angle −π/2 − π/n from the centre, vertex 1 at −π/2 + π/n.
        let theta = -std::f64::consts::FRAC_PI_2 - half + 2.0 * half * k as f64;
        out.push(cx + radius * libm::cos(theta));
        out.push(cy + radius * libm::sin(theta));
    }
    // Pin the first two vertices exactly.
    out[0] = 0.0;
    out[1] = 0.0;
    out[2] = side;
    out[3] = 0.0;
    Ok(out)
}

/// The paper's square (Example 1 / Fig. 1) with side `side`: agents 1–4 at
/// `(0,0), (d,0), (d,d), (0,d)`, so the edges (1,2) (2,3) (3,4) (4,1) of
/// [`square_graph`] have length `d` and the diagonal (1,3) has `d√2`.
pub fn square(side: f64) -> Result<Vec<f64>, ShapeError> {
    check_length("square side", side)?;
    Ok(vec![0.0, 0.0, side, 0.0, side, side, 0.0, side])
}

/// The paper's square graph: edges (1,2) (2,3) (3,4) (4,1) and the diagonal
/// (1,3), i.e. 0-based `(0,1) (1,2) (2,3) (3,0) (0,2)` in this order;
/// minimally and infinitesimally rigid at [`square`].
pub fn square_graph() -> Graph {
    match Graph::new(4, vec![(0, 1), (1, 2), (2, 3), (3, 0), (0, 2)]) {
        Ok(g) => g,
        // The edge list above is a fixed valid one; this arm cannot run.
        Err(_) => unreachable!("fixed square edge list is valid"),
    }
}

/// Rectangular grid (2-D) of `rows × cols` agents spaced `spacing` apart:
/// agent `r·cols + c` (0-based, row-major) at `(c·spacing, r·spacing)`.
pub fn grid(rows: usize, cols: usize, spacing: f64) -> Result<Vec<f64>, ShapeError> {
    let n = rows.checked_mul(cols).filter(|n| n.checked_mul(2).is_some());
    let n = n.ok_or(ShapeError::TooLarge { rows, cols })?;
    if n < 1 {
        return Err(ShapeError::TooFewAgents { shape: "grid", min: 1, n });
    }
    check_length("grid spacing", spacing)?;
    let mut out = Vec::with_capacity(2 * n);
    for r in 0..rows {
        for c in 0..cols {
            out.push(c as f64 * spacing);
            out.push(r as f64 * spacing);
        }
    }
    Ok(out)
}

/// Desired distances `d_ij = ‖p*_i − p*_j‖` of the shape `positions`, one
/// per edge of `graph`, in edge order.
pub fn distances_for(graph: &Graph, positions: &[f64], dim: usize) -> Result<Vec<f64>, RigidityError> {
    if dim != 2 && dim != 3 {
        return Err(RigidityError::UnsupportedDimension { dim });
    }
    let expected = graph.n().saturating_mul(dim);
    if positions.len() != expected {
        return Err(RigidityError::PositionLength { n: graph.n(), dim, expected, got: positions.len() });
    }
    if let Some(k) = positions.iter().position(|x| !x.is_finite()) {
        return Err(RigidityError::NonFinitePosition { agent: k / dim });
    }
    Ok(graph
        .edges()
        .iter()
        .map(|&(i, j)| {
            let (a, b) = (&positions[i * dim..(i + 1) * dim], &positions[j * dim..(j + 1) * dim]);
            a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>().sqrt()
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rigidity::{
        henneberg_minimally_rigid, is_infinitesimally_rigid, is_minimally_rigid_2d, DEFAULT_RANK_TOL,
    };

    fn dist(p: &[f64], i: usize, j: usize) -> f64 {
        ((p[2 * i] - p[2 * j]).powi(2) + (p[2 * i + 1] - p[2 * j + 1]).powi(2)).sqrt()
    }

    #[test]
    fn shapes_square_matches_paper_edges() {
        let d = 2.5;
        let p = square(d).unwrap();
        assert_eq!(p, vec![0.0, 0.0, 2.5, 0.0, 2.5, 2.5, 0.0, 2.5]);
        let g = square_graph();
        assert_eq!(g.edges(), &[(0, 1), (1, 2), (2, 3), (3, 0), (0, 2)]);
        let dij = distances_for(&g, &p, 2).unwrap();
        let want = [d, d, d, d, d * 2f64.sqrt()];
        for (a, b) in dij.iter().zip(want) {
            assert!((a - b).abs() < 1e-14, "{dij:?}");
        }
        assert!(is_minimally_rigid_2d(&g));
        assert!(is_infinitesimally_rigid(&g, &p, 2, DEFAULT_RANK_TOL).unwrap());
    }

    #[test]
    fn shapes_regular_polygon_sides_orientation_and_square() {
        for n in 3..=24 {
            let side = 0.7;
            let p = regular_polygon(n, side).unwrap();
            assert_eq!(p.len(), 2 * n);
            assert_eq!(&p[..4], &[0.0, 0.0, side, 0.0]);
            for k in 0..n {
                assert!((dist(&p, k, (k + 1) % n) - side).abs() < 1e-12, "n={n} k={k}");
                // Counter-clockwise: every vertex but the first two above the x axis.
                if k >= 2 {
                    assert!(p[2 * k + 1] > 0.0, "n={n} k={k}");
                }
            }
            // All on the circumcircle.
            let r = side / (2.0 * (std::f64::consts::PI / n as f64).sin());
            let (cx, cy) = (side / 2.0, side / (2.0 * (std::f64::consts::PI / n as f64).tan()));
            for k in 0..n {
                let rk = ((p[2 * k] - cx).powi(2) + (p[2 * k + 1] - cy).powi(2)).sqrt();
                assert!((rk - r).abs() < 1e-12);
            }
        }
        let sq = regular_polygon(4, 1.0).unwrap();
        for (a, b) in sq.iter().zip(square(1.0).unwrap()) {
            assert!((a - b).abs() < 1e-15, "{sq:?}");
        }
    }

    #[test]
    fn shapes_grid_layout() {
        let p = grid(3, 4, 0.5).unwrap();
        assert_eq!(p.len(), 24);
        // Agent r*cols + c at (c*s, r*s).
        assert_eq!(&p[2 * 6..2 * 6 + 2], &[1.0, 0.5]);
        assert_eq!(&p[2 * 11..], &[1.5, 1.0]);
        let g = henneberg_minimally_rigid(&p, 2).unwrap();
        assert!(is_minimally_rigid_2d(&g));
        assert!(is_infinitesimally_rigid(&g, &p, 2, DEFAULT_RANK_TOL).unwrap());
    }

    #[test]
    fn shapes_reject_bad_input() {
        assert_eq!(
            regular_polygon(2, 1.0).unwrap_err(),
            ShapeError::TooFewAgents { shape: "regular polygon", min: 3, n: 2 }
        );
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(regular_polygon(5, bad).is_err());
            assert!(square(bad).is_err());
            assert!(grid(2, 2, bad).is_err());
        }
        assert!(square(-1.0).unwrap_err().to_string().contains("square side must be a positive finite number"));
        assert!(grid(0, 3, 1.0).is_err());
        assert_eq!(grid(usize::MAX, 2, 1.0).unwrap_err(), ShapeError::TooLarge { rows: usize::MAX, cols: 2 });
    }

    #[test]
    fn shapes_distances_for_3d_and_errors() {
        let g = Graph::new(3, vec![(0, 1), (2, 0)]).unwrap();
        let p = [0.0, 0.0, 0.0, 1.0, 2.0, 2.0, 0.0, 0.0, -4.0];
        let d = distances_for(&g, &p, 3).unwrap();
        assert_eq!(d, vec![3.0, 4.0]);
        assert!(matches!(distances_for(&g, &p, 2), Err(RigidityError::PositionLength { .. })));
        assert!(matches!(distances_for(&g, &p, 1), Err(RigidityError::UnsupportedDimension { dim: 1 })));
        let mut q = p;
        q[8] = f64::NAN;
        assert_eq!(distances_for(&g, &q, 3).unwrap_err(), RigidityError::NonFinitePosition { agent: 2 });
    }
}
