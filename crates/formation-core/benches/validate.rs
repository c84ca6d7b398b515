//! Scenario validation (`formation check`): `Scenario::from_toml` of a
//! synthetic grid of N double integrators, TOML parsing included: the
//! Henneberg graph of the shape, the pebble game and the rank and σ_min of
//! `R̄` at the shape (the sparse path above `rigidity::DENSE_MAX_AGENTS`).
//!
//! `cargo bench -p formation-core --bench validate`. Numbers: docs/performance.md.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use formation_core::scenario::Scenario;
use formation_core::synthetic;

fn validate(c: &mut Criterion) {
    let mut group = c.benchmark_group("scenario_from_toml");
    group.sample_size(10);
    for (rows, cols) in [(10, 20), (25, 40), (100, 100)] {
        let text = synthetic::grid(rows, cols, 0.1);
        group.bench_with_input(BenchmarkId::from_parameter(rows * cols), &text, |b, t| {
            b.iter(|| Scenario::from_toml(t, "bench").expect("bench scenario is valid"))
        });
    }
    group.finish();
}

criterion_group!(benches, validate);
criterion_main!(benches);
