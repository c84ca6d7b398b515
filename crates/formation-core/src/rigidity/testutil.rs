//! Helpers shared by the rigidity tests.

use super::graph::Graph;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

pub(super) fn random_positions(rng: &mut ChaCha8Rng, n: usize, dim: usize) -> Vec<f64> {
    (0..n * dim).map(|_| rng.gen_range(-1.0..1.0)).collect()
}

pub(super) fn complete(n: usize) -> Graph {
    let edges = (0..n).flat_map(|i| (i + 1..n).map(move |j| (i, j))).collect();
    Graph::new(n, edges).unwrap()
}
