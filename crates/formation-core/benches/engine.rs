//! Engine throughput: control steps per second of the in-process engine
//! (plant RK4 + leader + every agent's controller and NN tuner), no output.
//!
//! `cargo bench -p formation-core --bench engine`. Numbers: docs/performance.md.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use formation_core::engine::{Engine, NullSink};
use formation_core::scenario::Scenario;

const PAPER: &str = include_str!("../../../scenarios/paper-example2.toml");

/// A rows × cols grid of double integrators (Henneberg graph), each agent
/// starting 5 cm off its grid point, leader tracking a line.
fn grid_scenario(rows: usize, cols: usize, horizon: f64) -> Scenario {
    let mut toml = format!(
        r#"name = "grid-{rows}x{cols}"
dim = 2
[time]
control_period = 0.001
horizon = {horizon}
[formation]
shape = {{ kind = "grid", rows = {rows}, cols = {cols}, spacing = 1.0 }}
[controller]
k_v = 15.0
k_r = 3.0
b = 0.5
gamma = 2.0
k_c = 200.0
g_lower = 0.5
dead_zone = 0.01
tau_max = 0.2
[nn]
neurons = 9
center_min = -2.0
center_max = 2.0
width = 2.0
kappa = 2.5
gain = 10.0
[target]
kind = "line"
start = [0.0, 0.0]
velocity = [0.2, 0.0]
[output]
sigma_min = false
"#
    );
    for r in 0..rows {
        for c in 0..cols {
            let k = (r * cols + c) as f64;
            let (dx, dy) = (0.05 * (k * 0.7).sin(), 0.05 * (k * 1.3).cos());
            toml.push_str(&format!(
                "[[agents]]\np0 = [{}, {}]\nv0 = [0.0, 0.0]\ndelay = 0.1\nupsilon = [0.5, 0.5]\nmodel = {{ kind = \"double_integrator\" }}\n",
                c as f64 + dx,
                r as f64 + dy
            ));
        }
    }
    Scenario::from_toml(&toml, "bench").expect("bench scenario is valid")
}

fn paper(c: &mut Criterion) {
    let scenario = Scenario::from_toml(PAPER, "paper-example2.toml").expect("shipped scenario is valid");
    let mut group = c.benchmark_group("paper_example2_10s");
    group.sample_size(20);
    group.throughput(Throughput::Elements(scenario.steps + 1));
    group.bench_function("engine", |b| {
        b.iter(|| {
            let mut engine = Engine::new(&scenario).unwrap();
            engine.run(&mut NullSink, &mut |_, _| {}).unwrap();
        })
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
            b.iter(|| {
                let mut engine = Engine::new(s).unwrap();
                engine.run(&mut NullSink, &mut |_, _| {}).unwrap();
            })
        });
    }
    group.finish();
}

criterion_group!(benches, paper, scaling);
criterion_main!(benches);
