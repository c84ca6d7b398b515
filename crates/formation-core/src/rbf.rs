//! Gaussian RBF network and its weight tuning law (eq. 15_27).
//!
//! The network approximates `T_i(s_i, x_i) = f_i(x_i) + ½ s_i ρ_i(x_i)` on a
//! compact set (Section III). The paper gives neither centres nor widths; per
//! READING-NOTES item 5 the centres lie on the diagonal `μ_k = m_k (1,…,1)` with
//! `m_k` evenly spaced on `[center_min, center_max]`, and `φ_k(z) = exp(−‖z − μ_k‖² / w²)`.

use serde::{Deserialize, Serialize};

/// Shape of the RBF network: number of neurons and their placement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RbfSpec {
    /// Number of neurons η_i (the paper uses 9).
    pub neurons: usize,
    /// Lower end of the diagonal along which centres are spaced.
    pub center_min: f64,
    /// Upper end of that diagonal.
    pub center_max: f64,
    /// Gaussian width w.
    pub width: f64,
}

/// A Gaussian RBF basis φ(z) ∈ R^η on inputs z ∈ R^m.
#[derive(Debug, Clone)]
pub struct RbfBasis {
    /// Diagonal offset m_k of each centre μ_k = m_k 1.
    offsets: Vec<f64>,
    input_dim: usize,
    inv_width_sq: f64,
}

impl RbfBasis {
    /// Builds the basis of `spec` for inputs of dimension `input_dim`.
    pub fn new(spec: &RbfSpec, input_dim: usize) -> Self {
        let offsets = match spec.neurons {
            0 => Vec::new(),
            1 => vec![0.5 * (spec.center_min + spec.center_max)],
            n => (0..n)
                .map(|k| spec.center_min + (spec.center_max - spec.center_min) * k as f64 / (n - 1) as f64)
                .collect(),
        };
        Self { offsets, input_dim, inv_width_sq: 1.0 / (spec.width * spec.width) }
    }

    /// Number of neurons η.
    pub fn len(&self) -> usize {
        self.offsets.len()
    }

    /// True when the basis has no neurons.
    pub fn is_empty(&self) -> bool {
        self.offsets.is_empty()
    }

    /// Input dimension m.
    pub fn input_dim(&self) -> usize {
        self.input_dim
    }

    /// Writes φ(z) into `out` (length η).
    ///
    /// Because every centre lies on the diagonal, ‖z − m 1‖² = ‖z‖² − 2 m Σz + m² n,
    /// so one pass over z serves all neurons.
    pub fn eval(&self, z: &[f64], out: &mut [f64]) {
        debug_assert_eq!(z.len(), self.input_dim);
        let sum: f64 = z.iter().sum();
        let sq: f64 = z.iter().map(|x| x * x).sum();
        let m = self.input_dim as f64;
        for (o, &c) in out.iter_mut().zip(&self.offsets) {
            let dist_sq = (sq - 2.0 * c * sum + c * c * m).max(0.0);
            *o = libm::exp(-dist_sq * self.inv_width_sq);
        }
    }
}

/// RBF output weights Ŵ_i ∈ R^{η×d}, stored row-major (neuron k, output l).
#[derive(Debug, Clone, PartialEq)]
pub struct RbfWeights {
    w: Vec<f64>,
    outputs: usize,
}

impl RbfWeights {
    /// Ŵ_i(0) = 0 (READING-NOTES item 5).
    pub fn zeros(neurons: usize, outputs: usize) -> Self {
        Self { w: vec![0.0; neurons * outputs], outputs }
    }

    /// Weights `w` (row-major, neurons × outputs) as they were saved; `None`
    /// when the length does not fit.
    pub fn from_values(w: Vec<f64>, neurons: usize, outputs: usize) -> Option<Self> {
        (w.len() == neurons * outputs).then_some(Self { w, outputs })
    }

    /// Writes Ŵᵀ φ into `out` (length d; shorter panics): the network's
    /// estimate T̂_i.
    pub fn output(&self, phi: &[f64], out: &mut [f64]) {
        debug_assert_eq!(out.len(), self.outputs);
        match self.outputs {
            2 => self.output_in::<2>(phi, out),
            3 => self.output_in::<3>(phi, out),
            _ => self.output_in::<0>(phi, out),
        }
    }

    /// [`RbfWeights::output`] for `D` outputs (`0`: any number), compiled
    /// for it; the same operations in the same order for every `D`.
    fn output_in<const D: usize>(&self, phi: &[f64], out: &mut [f64]) {
        let d = if D == 0 { self.outputs } else { D };
        let out = &mut out[..d];
        out.iter_mut().for_each(|o| *o = 0.0);
        for (row, &p) in self.w.chunks_exact(d).zip(phi) {
            for (o, &w) in out.iter_mut().zip(&row[..d]) {
                *o += w * p;
            }
        }
    }

    /// One forward-Euler step of the tuning law (eq. 15_27 with W̃ = W − Ŵ):
    /// `Ŵ' = F (φ sᵀ − κ Ŵ)`, `F = Π I`, over the control period `dt`
    /// (`s` of length d; shorter panics).
    pub fn tune(&mut self, phi: &[f64], s: &[f64], gain: f64, kappa: f64, dt: f64) {
        debug_assert_eq!(s.len(), self.outputs);
        match self.outputs {
            2 => self.tune_in::<2>(phi, s, gain, kappa, dt),
            3 => self.tune_in::<3>(phi, s, gain, kappa, dt),
            _ => self.tune_in::<0>(phi, s, gain, kappa, dt),
        }
    }

    /// [`RbfWeights::tune`] for `D` outputs (`0`: any number), as
    /// [`RbfWeights::output_in`].
    fn tune_in<const D: usize>(&mut self, phi: &[f64], s: &[f64], gain: f64, kappa: f64, dt: f64) {
        let d = if D == 0 { self.outputs } else { D };
        let s = &s[..d];
        for (row, &p) in self.w.chunks_exact_mut(d).zip(phi) {
            for (w, &sl) in row[..d].iter_mut().zip(s) {
                *w += dt * gain * (p * sl - kappa * *w);
            }
        }
    }

    /// Frobenius norm ‖Ŵ‖_F.
    pub fn frobenius_norm(&self) -> f64 {
        self.w.iter().map(|x| x * x).sum::<f64>().sqrt()
    }

    /// Raw weights, row-major η×d.
    pub fn as_slice(&self) -> &[f64] {
        &self.w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper_spec() -> RbfSpec {
        RbfSpec { neurons: 9, center_min: -2.0, center_max: 2.0, width: 2.0 }
    }

    #[test]
    fn basis_matches_direct_gaussian() {
        let basis = RbfBasis::new(&paper_spec(), 6);
        let z = [0.3, -1.2, 0.8, 2.5, -0.1, 0.0];
        let mut phi = [0.0; 9];
        basis.eval(&z, &mut phi);
        for (k, &got) in phi.iter().enumerate() {
            let m = -2.0 + 0.5 * k as f64;
            let d2: f64 = z.iter().map(|x| (x - m) * (x - m)).sum();
            let want = (-d2 / 4.0).exp();
            assert!((got - want).abs() < 1e-14, "neuron {k}: {got} vs {want}");
        }
    }

    #[test]
    fn tuning_converges_to_phi_s_over_kappa() {
        // With φ and s fixed, Ŵ' = F(φ sᵀ − κŴ) has the equilibrium φ sᵀ / κ.
        let mut w = RbfWeights::zeros(3, 2);
        let phi = [1.0, 0.5, 0.25];
        let s = [0.2, -0.4];
        for _ in 0..20_000 {
            w.tune(&phi, &s, 10.0, 2.5, 1e-3);
        }
        for (row, p) in w.as_slice().chunks_exact(2).zip(phi) {
            for (got, sl) in row.iter().zip(s) {
                assert!((got - p * sl / 2.5).abs() < 1e-9);
            }
        }
        let mut out = [0.0; 2];
        w.output(&phi, &mut out);
        let norm_phi_sq: f64 = phi.iter().map(|p| p * p).sum();
        assert!((out[0] - norm_phi_sq * s[0] / 2.5).abs() < 1e-9);
    }
}
