//! Agent dynamics of eq. (1): `ṗ_i = v_i`,
//! `v̇_i = f_i(x_i) + g_i(x_i) u_i + h_i(x_i(t − τ_i)) + w_i(x_i, t)`.
//!
//! The controller never sees these functions (they are "unknown" to it, and
//! approximated by the RBF network); only the plant integrates them.

use crate::dde::Unchanged;
use serde::{Deserialize, Serialize};

/// The acceleration `v̇ = f(x) + g(x) u + h(x(t − τ)) + w(x, t)` of one agent
/// (eq. 1), in a runtime space dimension `d` (2 or 3).
///
/// Contract: every slice passed to [`AgentModel::acceleration`] has length
/// [`AgentModel::dim`] (the plant guarantees it); implementations may index
/// them directly.
pub trait AgentModel: std::fmt::Debug + Send + Sync {
    /// Space dimension `d` of `p`, `v` and `u`.
    fn dim(&self) -> usize;

    /// Writes `v̇(t)` into `out`, given the current position and velocity,
    /// their delayed values at `t − τ`, and the held control `u`.
    #[allow(clippy::too_many_arguments)]
    fn acceleration(
        &self,
        t: f64,
        p: &[f64],
        v: &[f64],
        p_delayed: &[f64],
        v_delayed: &[f64],
        u: &[f64],
        out: &mut [f64],
    );

    /// Length of the `cache` that [`AgentModel::acceleration_staged`] keeps
    /// between calls (0: it keeps nothing).
    fn stage_cache_len(&self) -> usize {
        0
    }

    /// [`AgentModel::acceleration`] told which arguments are bit for bit
    /// those of the previous call with the same `cache` (`unchanged.t`;
    /// `unchanged.x` for `p` and `v`; `unchanged.delayed` for `p_delayed`
    /// and `v_delayed`; never `u`), so that the parts that do not depend on
    /// the held control can be kept in `cache` (length
    /// [`AgentModel::stage_cache_len`]) and reused. Must write the same bits
    /// as `acceleration`; the default simply calls it.
    #[allow(clippy::too_many_arguments)]
    fn acceleration_staged(
        &self,
        unchanged: Unchanged,
        t: f64,
        p: &[f64],
        v: &[f64],
        p_delayed: &[f64],
        v_delayed: &[f64],
        u: &[f64],
        cache: &mut [f64],
        out: &mut [f64],
    ) {
        let _ = (unchanged, cache);
        self.acceleration(t, p, v, p_delayed, v_delayed, u, out);
    }
}

/// The 2-D nonlinear agent of Example 2 (eq. exam-1), with the parameters of
/// one row of Table I (READING-NOTES "The system"):
///
/// * `f = [a1 v2 v1 + sin(a1 p1), b1 p2 v2 + cos(b1 p2)]`
/// * `g = diag(1 + cos(v2) sin(v1²), 1 + cos(v1) sin(v2²))`
/// * `h = [c1 p1(t−τ) cos(v1(t−τ)), c2 p2(t−τ) sin(v2(t−τ))]`
/// * `w = [d1 v2 p1² cos(1.5 t), d2 (v1 + p2) sin t]`
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperExample2Model {
    /// `a_i1`: drift coefficient of the first axis.
    pub a1: f64,
    /// `b_i1`: drift coefficient of the second axis.
    pub b1: f64,
    /// `c_i1`: delayed-term gain of the first axis.
    pub c1: f64,
    /// `c_i2`: delayed-term gain of the second axis.
    pub c2: f64,
    /// `d_i1`: disturbance gain of the first axis.
    pub d1: f64,
    /// `d_i2`: disturbance gain of the second axis.
    pub d2: f64,
}

/// Table I of the paper with the column mapping of READING-NOTES item 2:
/// `a1 := a_i1`, `b1 := b_i1`, `c1 := c_i1`, `c2 := c_i2` by header, and
/// `d1 :=` the `a_i2` column, `d2 :=` the `b_i2` column. Index 0 is agent 1.
pub const TABLE_I: [PaperExample2Model; 4] = [
    // i: a_i1, a_i2, b_i1, b_i2, c_i1, c_i2 = 1: 0.3, 1, 1, -1, -2.4, 2.1
    PaperExample2Model { a1: 0.3, b1: 1.0, c1: -2.4, c2: 2.1, d1: 1.0, d2: -1.0 },
    // 2: 0.7, -0.2, -1.2, -2.2, 1.8, -1.5
    PaperExample2Model { a1: 0.7, b1: -1.2, c1: 1.8, c2: -1.5, d1: -0.2, d2: -2.2 },
    // 3: -0.7, -0.8, 2.1, 1.2, -0.4, 1.3
    PaperExample2Model { a1: -0.7, b1: 2.1, c1: -0.4, c2: 1.3, d1: -0.8, d2: 1.2 },
    // 4: -0.6, 0.4, -0.5, -0.7, 0.6, 0.8
    PaperExample2Model { a1: -0.6, b1: -0.5, c1: 0.6, c2: 0.8, d1: 0.4, d2: -0.7 },
];

/// The Example 2 model of agent `agent` (1-based, 1..=4) from Table I
/// ([`TABLE_I`]); `None` for any other id.
pub fn table_i(agent: usize) -> Option<PaperExample2Model> {
    agent.checked_sub(1).and_then(|i| TABLE_I.get(i)).copied()
}

// sin and cos come from the pure-Rust `libm` crate rather than the platform's
// C library, so a run gives the same bits on every host (READING: determinism
// across processes spread over machines with different libc versions).
use libm::{cos, sin};

impl PaperExample2Model {
    /// Drift `f(x)` of Example 2.
    #[inline]
    pub fn f(&self, p: &[f64], v: &[f64]) -> [f64; 2] {
        [self.a1 * v[1] * v[0] + sin(self.a1 * p[0]), self.b1 * p[1] * v[1] + cos(self.b1 * p[1])]
    }

    /// Diagonal of the input gain `g(x)` of Example 2 (the paper's
    /// `v_i3, v_i4` are `x_i3 = v1`, `x_i4 = v2`); each entry lies in `[0, 2]`.
    #[inline]
    pub fn g_diag(&self, v: &[f64]) -> [f64; 2] {
        [1.0 + cos(v[1]) * sin(v[0] * v[0]), 1.0 + cos(v[0]) * sin(v[1] * v[1])]
    }

    /// Delayed term `h(x(t − τ))` of Example 2, from the delayed position and velocity.
    #[inline]
    pub fn h(&self, p_delayed: &[f64], v_delayed: &[f64]) -> [f64; 2] {
        [self.c1 * p_delayed[0] * cos(v_delayed[0]), self.c2 * p_delayed[1] * sin(v_delayed[1])]
    }

    /// Disturbance `w(x, t)` of Example 2.
    #[inline]
    pub fn w(&self, t: f64, p: &[f64], v: &[f64]) -> [f64; 2] {
        [self.d1 * v[1] * p[0] * p[0] * cos(1.5 * t), self.d2 * (v[0] + p[1]) * sin(t)]
    }

    /// `Υ(x) = sqrt((c1 p1)² + (c2 p2)²)`, the bound `‖h(x)‖ <= Υ(x)` the
    /// paper chooses for Assumptions 2–3 in Example 2 (used in eq. C).
    #[inline]
    pub fn upsilon(&self, p: &[f64]) -> f64 {
        (self.c1 * p[0]).hypot(self.c2 * p[1])
    }
}

impl AgentModel for PaperExample2Model {
    fn dim(&self) -> usize {
        2
    }

    #[inline]
    fn acceleration(
        &self,
        t: f64,
        p: &[f64],
        v: &[f64],
        p_delayed: &[f64],
        v_delayed: &[f64],
        u: &[f64],
        out: &mut [f64],
    ) {
        let mut cache = [0.0; PAPER_STAGE_CACHE];
        self.acceleration_staged(Unchanged::NONE, t, p, v, p_delayed, v_delayed, u, &mut cache, out);
    }

    fn stage_cache_len(&self) -> usize {
        PAPER_STAGE_CACHE
    }

    /// Keeps `[f1, f2, g1, g2, h1, h2, w1, w2, cos 1.5t, sin t]`: f, g from
    /// the state, h from the delayed state, the two trigonometric factors of
    /// w from t (w itself from both). An RK4 step with a delay then computes
    /// 32 of the model's 50 sines and cosines (stages 2 and 3 share h and t,
    /// stage 4 and the end-of-step derivative too, and the next step's first
    /// stage reuses all of the end-of-step derivative but `g u`). Every term
    /// is formed by the same operations in the same order as without the
    /// cache, so the result is the same bits.
    #[inline]
    fn acceleration_staged(
        &self,
        unchanged: Unchanged,
        t: f64,
        p: &[f64],
        v: &[f64],
        p_delayed: &[f64],
        v_delayed: &[f64],
        u: &[f64],
        cache: &mut [f64],
        out: &mut [f64],
    ) {
        let c = &mut cache[..PAPER_STAGE_CACHE];
        let (p1, p2, v1, v2) = (p[0], p[1], v[0], v[1]);
        if !unchanged.x {
            c[0] = self.a1 * v2 * v1 + sin(self.a1 * p1);
            c[1] = self.b1 * p2 * v2 + cos(self.b1 * p2);
            c[2] = 1.0 + cos(v2) * sin(v1 * v1);
            c[3] = 1.0 + cos(v1) * sin(v2 * v2);
        }
        if !unchanged.delayed {
            let (pd1, pd2, vd1, vd2) = (p_delayed[0], p_delayed[1], v_delayed[0], v_delayed[1]);
            c[4] = self.c1 * pd1 * cos(vd1);
            c[5] = self.c2 * pd2 * sin(vd2);
        }
        if !unchanged.t {
            c[8] = cos(1.5 * t);
            c[9] = sin(t);
        }
        if !(unchanged.x && unchanged.t) {
            c[6] = self.d1 * v2 * p1 * p1 * c[8];
            c[7] = self.d2 * (v1 + p2) * c[9];
        }
        // f + g u + h + w, left to right.
        out[0] = c[0] + c[2] * u[0] + c[4] + c[6];
        out[1] = c[1] + c[3] * u[1] + c[5] + c[7];
    }
}

/// Length of [`PaperExample2Model`]'s stage cache.
const PAPER_STAGE_CACHE: usize = 10;

/// Double integrator `v̇ = u` (eq. 1 with `f = h = w = 0`, `g = I`), in any
/// dimension; the reference case for tests and for comparison runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DoubleIntegrator {
    /// Space dimension `d`.
    pub dim: usize,
}

impl AgentModel for DoubleIntegrator {
    fn dim(&self) -> usize {
        self.dim
    }

    #[inline]
    fn acceleration(
        &self,
        _t: f64,
        _p: &[f64],
        _v: &[f64],
        _p_delayed: &[f64],
        _v_delayed: &[f64],
        u: &[f64],
        out: &mut [f64],
    ) {
        out.copy_from_slice(u);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn dynamics_table_i_uses_the_notes_column_mapping() {
        // (a_i1, a_i2, b_i1, b_i2, c_i1, c_i2) as printed in Table I.
        let rows = [
            [0.3, 1.0, 1.0, -1.0, -2.4, 2.1],
            [0.7, -0.2, -1.2, -2.2, 1.8, -1.5],
            [-0.7, -0.8, 2.1, 1.2, -0.4, 1.3],
            [-0.6, 0.4, -0.5, -0.7, 0.6, 0.8],
        ];
        for (i, r) in rows.iter().enumerate() {
            let m = table_i(i + 1).unwrap();
            assert_eq!(
                m,
                PaperExample2Model { a1: r[0], b1: r[2], c1: r[4], c2: r[5], d1: r[1], d2: r[3] },
                "agent {}",
                i + 1
            );
        }
        assert_eq!(table_i(0), None);
        assert_eq!(table_i(5), None);
        assert_eq!(table_i(usize::MAX), None);
    }

    #[test]
    fn dynamics_paper_model_at_origin() {
        // f = [0, cos 0], g = I, h = 0, w = 0 at x = 0, t = 0.
        let m = table_i(1).unwrap();
        let mut out = [0.0; 2];
        m.acceleration(0.0, &[0.0; 2], &[0.0; 2], &[0.0; 2], &[0.0; 2], &[1.0, 2.0], &mut out);
        assert_eq!(out, [1.0, 3.0]);
        assert_eq!(m.dim(), 2);
    }

    #[test]
    fn dynamics_paper_model_matches_eq_exam_1() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for agent in 1..=4 {
            let m = table_i(agent).unwrap();
            let (a1, b1, c1, c2, d1, d2) = (m.a1, m.b1, m.c1, m.c2, m.d1, m.d2);
            for _ in 0..100 {
                let mut r = || rng.gen_range(-3.0..3.0);
                let (p1, p2, v1, v2) = (r(), r(), r(), r());
                let (pd1, pd2, vd1, vd2) = (r(), r(), r(), r());
                let (u1, u2) = (r(), r());
                let t = 10.0 * r();
                // x = [p1, p2, v1, v2]; the paper's v_i3 = x3 = v1, v_i4 = x4 = v2.
                let x = [p1, p2, v1, v2];
                let e1 = a1 * v2 * v1
                    + (a1 * p1).sin()
                    + (1.0 + x[3].cos() * (x[2] * x[2]).sin()) * u1
                    + c1 * pd1 * vd1.cos()
                    + d1 * v2 * p1 * p1 * (1.5 * t).cos();
                let e2 = b1 * p2 * v2
                    + (b1 * p2).cos()
                    + (1.0 + x[2].cos() * (x[3] * x[3]).sin()) * u2
                    + c2 * pd2 * vd2.sin()
                    + d2 * (v1 + p2) * t.sin();
                let mut out = [0.0; 2];
                m.acceleration(t, &[p1, p2], &[v1, v2], &[pd1, pd2], &[vd1, vd2], &[u1, u2], &mut out);
                assert!((out[0] - e1).abs() <= 1e-12 * (1.0 + e1.abs()));
                assert!((out[1] - e2).abs() <= 1e-12 * (1.0 + e2.abs()));
                // ... and equals f + g u + h + w from the component methods, bit for bit.
                let (p, v, pd, vd) = ([p1, p2], [v1, v2], [pd1, pd2], [vd1, vd2]);
                let (f, g, h, w) = (m.f(&p, &v), m.g_diag(&v), m.h(&pd, &vd), m.w(t, &p, &v));
                assert_eq!(out[0], f[0] + g[0] * u1 + h[0] + w[0]);
                assert_eq!(out[1], f[1] + g[1] * u2 + h[1] + w[1]);
            }
        }
    }

    #[test]
    fn dynamics_staged_evaluation_is_bit_for_bit_the_fresh_one() {
        // Random sequences of evaluations where each argument is either kept
        // (and said to be unchanged) or replaced; u changes every time.
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let mut reused = [0usize; 3];
        for agent in 1..=4 {
            let m = table_i(agent).unwrap();
            let mut cache = vec![f64::NAN; m.stage_cache_len()];
            let (mut t, mut p, mut v, mut pd, mut vd) = (0.3, [0.1, -0.2], [0.5, 0.4], [0.0, 0.3], [-0.1, 0.2]);
            for call in 0..400 {
                let mut un = Unchanged::NONE;
                if call > 0 {
                    un = Unchanged { t: rng.gen_bool(0.5), x: rng.gen_bool(0.5), delayed: rng.gen_bool(0.5) };
                }
                let mut r = || rng.gen_range(-3.0..3.0);
                if !un.t {
                    t = 10.0 * r();
                }
                if !un.x {
                    (p, v) = ([r(), r()], [r(), r()]);
                }
                if !un.delayed {
                    (pd, vd) = ([r(), r()], [r(), r()]);
                }
                let u = [r(), r()];
                let (mut staged, mut fresh) = ([0.0; 2], [0.0; 2]);
                m.acceleration_staged(un, t, &p, &v, &pd, &vd, &u, &mut cache, &mut staged);
                m.acceleration(t, &p, &v, &pd, &vd, &u, &mut fresh);
                assert_eq!(staged.map(f64::to_bits), fresh.map(f64::to_bits), "agent {agent} call {call} {un:?}");
                for (k, kept) in [un.t, un.x, un.delayed].into_iter().enumerate() {
                    reused[k] += usize::from(kept);
                }
            }
        }
        assert!(reused.iter().all(|&c| c > 500), "{reused:?}");
        // The double integrator keeps nothing and needs no cache.
        let di = DoubleIntegrator { dim: 2 };
        assert_eq!(di.stage_cache_len(), 0);
        let mut out = [0.0; 2];
        di.acceleration_staged(
            Unchanged::ALL,
            0.0,
            &[0.0; 2],
            &[0.0; 2],
            &[0.0; 2],
            &[0.0; 2],
            &[1.5, -2.0],
            &mut [],
            &mut out,
        );
        assert_eq!(out, [1.5, -2.0]);
    }

    #[test]
    fn dynamics_g_in_0_2_and_h_bounded_by_upsilon() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for m in TABLE_I {
            for _ in 0..1000 {
                let mut r = || rng.gen_range(-5.0..5.0);
                let (p, v) = ([r(), r()], [r(), r()]);
                for g in m.g_diag(&v) {
                    assert!((0.0..=2.0).contains(&g));
                }
                let h = m.h(&p, &v);
                assert!(h[0].hypot(h[1]) <= m.upsilon(&p) * (1.0 + 1e-15));
            }
        }
    }

    #[test]
    fn dynamics_double_integrator_returns_u() {
        let m = DoubleIntegrator { dim: 3 };
        let mut out = [0.0; 3];
        let z = [9.0; 3];
        m.acceleration(1.0, &z, &z, &z, &z, &[1.0, -2.0, 0.5], &mut out);
        assert_eq!(out, [1.0, -2.0, 0.5]);
        assert_eq!(m.dim(), 3);
    }

    #[test]
    fn dynamics_models_are_object_safe_and_deserialize() {
        let models: Vec<Box<dyn AgentModel>> = vec![Box::new(TABLE_I[0]), Box::new(DoubleIntegrator { dim: 2 })];
        assert!(models.iter().all(|m| m.dim() == 2));
        let m: PaperExample2Model =
            toml::from_str("a1 = 0.3\nb1 = 1.0\nc1 = -2.4\nc2 = 2.1\nd1 = 1.0\nd2 = -1.0").unwrap();
        assert_eq!(m, TABLE_I[0]);
        assert!(toml::from_str::<PaperExample2Model>("a1 = 0.3").is_err());
    }
}
