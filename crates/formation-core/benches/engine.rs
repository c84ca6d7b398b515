//! Engine throughput: control steps per second of the in-process engine
//! (plant RK4 + leader + every agent's controller and NN tuner), no output.
//!
//! `cargo bench -p formation-core --bench engine`; `-- engine_threads` for
//! `Engine::with_threads` at 1 and 2 threads. Numbers: docs/performance.md.

use criterion::{criterion_group, criterion_main, BatchSize, BenchmarkId, Criterion, Throughput};
use formation_core::engine::{Engine, NullSink};
use formation_core::scenario::Scenario;
use formation_core::synthetic;

const PAPER: &str = include_str!("../../../scenarios/paper-example2.toml");

/// A rows × cols grid of double integrators (`synthetic::grid`).
fn grid_scenario(rows: usize, cols: usize, horizon: f64) -> Scenario {
    Scenario::from_toml(&synthetic::grid(rows, cols, horizon), "bench").expect("bench scenario is valid")
}

fn paper(c: &mut Criterion) {
    let scenario = Scenario::from_toml(PAPER, "paper-example2.toml").expect("shipped scenario is valid");
    let mut group = c.benchmark_group("paper_example2_10s");
    group.sample_size(20);
    group.throughput(Throughput::Elements(scenario.steps + 1));
    group.bench_function("engine", |b| {
        // Building the engine is setup, not stepping: outside the timing.
        b.iter_batched(
            || Engine::new(&scenario).unwrap(),
            |mut engine| engine.run(&mut NullSink, &mut |_, _| {}).unwrap(),
            BatchSize::PerIteration,
        )
    });
    group.finish();
}

fn scaling(c: &mut Criterion) {
    let mut group = c.benchmark_group("engine_step_agents");
    group.sample_size(10);
    for (rows, cols) in [(2, 2), (10, 10), (25, 40)] {
        let n = rows * cols;
        // 100 control steps per iteration.
        let scenario = grid_scenario(rows, cols, 0.1);
        group.throughput(Throughput::Elements((n as u64) * (scenario.steps + 1)));
        group.bench_with_input(BenchmarkId::from_parameter(n), &scenario, |b, s| {
            b.iter_batched(
                || Engine::new(s).unwrap(),
                |mut engine| engine.run(&mut NullSink, &mut |_, _| {}).unwrap(),
                BatchSize::PerIteration,
            )
        });
    }
    group.finish();
}

/// `Engine::with_threads`: the same runs on 1 and 2 threads (same bytes;
/// the ratio is the speed-up), N = 1000 and N = 10⁴; and the anchor for
/// that ratio, `copies/2`: two independent one-thread engines of half the
/// grid at once, each on its own thread, work of the same kind and size
/// with nothing shared (about what two threads can give at most on the
/// machine measured).
fn threads(c: &mut Criterion) {
    let mut group = c.benchmark_group("engine_threads");
    group.sample_size(10);
    for (rows, cols, horizon) in [(25, 40, 0.1), (100, 100, 0.02)] {
        let n = rows * cols;
        let scenario = grid_scenario(rows, cols, horizon);
        group.throughput(Throughput::Elements((n as u64) * (scenario.steps + 1)));
        for t in [1, 2] {
            group.bench_with_input(BenchmarkId::new(format!("N{n}"), t), &scenario, |b, s| {
                b.iter_batched(
                    || Engine::with_threads(s, t).unwrap(),
                    |mut engine| engine.run(&mut NullSink, &mut |_, _| {}).unwrap(),
                    BatchSize::PerIteration,
                )
            });
        }
        let half = grid_scenario(rows, cols / 2, horizon);
        group.bench_with_input(BenchmarkId::new(format!("N{n}"), "copies/2"), &half, |b, s| {
            b.iter_batched(
                || [Engine::new(s).unwrap(), Engine::new(s).unwrap()],
                |mut engines| {
                    std::thread::scope(|scope| {
                        for engine in &mut engines {
                            scope.spawn(move || engine.run(&mut NullSink, &mut |_, _| {}).unwrap());
                        }
                    })
                },
                BatchSize::PerIteration,
            )
        });
    }
    group.finish();
}

criterion_group!(benches, paper, scaling, threads);
criterion_main!(benches);
