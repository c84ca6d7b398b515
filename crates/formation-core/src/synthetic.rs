//! Scenario text for synthetic workloads (benchmarks): N double integrators
//! in a given shape, the paper's gains and NN, the leader on a line.
//!
//! Written as TOML and validated like any user file, so benchmarks measure
//! exactly what a user would run.

use std::fmt::Write as _;

/// TOML of a scenario named `name` with the shape `shape_toml` (an inline
/// table such as `{ kind = "grid", rows = 2, cols = 2, spacing = 1.0 }`), one
/// double integrator starting at rest at each of `starts`, τ_i = 0.1 s, and
/// `horizon` seconds at a 1 ms control period; σ_min is not recorded.
pub fn double_integrators(name: &str, shape_toml: &str, starts: &[[f64; 2]], horizon: f64) -> String {
    let mut toml = format!(
        r#"name = "{name}"
dim = 2
[time]
control_period = 0.001
horizon = {horizon}
[formation]
shape = {shape_toml}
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
    for [x, y] in starts {
        let _ = write!(
            toml,
            "[[agents]]\np0 = [{x}, {y}]\nv0 = [0.0, 0.0]\ndelay = 0.1\nupsilon = [0.5, 0.5]\nmodel = {{ kind = \"double_integrator\" }}\n"
        );
    }
    toml
}

/// TOML of a `rows × cols` grid of double integrators (a Henneberg graph of
/// the grid shape, spacing 1 m), each starting 5 cm off its grid point:
/// rigid and non-degenerate at any size, unlike a large regular polygon.
pub fn grid(rows: usize, cols: usize, horizon: f64) -> String {
    let starts: Vec<[f64; 2]> = (0..rows * cols)
        .map(|k| {
            let (r, c, kf) = (k / cols, k % cols, k as f64);
            [c as f64 + 0.05 * (kf * 0.7).sin(), r as f64 + 0.05 * (kf * 1.3).cos()]
        })
        .collect();
    let shape = format!("{{ kind = \"grid\", rows = {rows}, cols = {cols}, spacing = 1.0 }}");
    double_integrators(&format!("grid-{rows}x{cols}"), &shape, &starts, horizon)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::Scenario;

    #[test]
    fn synthetic_scenarios_validate() {
        let starts = [[0.0, 0.0], [1.02, 0.0], [1.0, 0.97], [0.01, 1.0]];
        let text = double_integrators("grid", r#"{ kind = "grid", rows = 2, cols = 2, spacing = 1.0 }"#, &starts, 0.1);
        let s = Scenario::from_toml(&text, "synthetic").unwrap();
        assert_eq!((s.agent_count(), s.steps), (4, 100));
    }
}
