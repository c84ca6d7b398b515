//! The scenario gallery: every `scenarios/*.toml` passes `formation check`
//! and runs briefly (`sim --horizon`, a few dozen steps) to the horizon with
//! every value finite. A new file there is covered without a change here.

use crate::support::{self, run};
use std::time::Duration;

/// Short enough for the 100-agent grid to take a second, a whole number of
/// periods of every shipped control period (1 ms, 5 ms).
const HORIZON: &str = "0.05";

#[test]
fn every_gallery_scenario_checks_and_runs() {
    let dir = support::tempdir();
    let mut files: Vec<_> = std::fs::read_dir(support::workspace_root().join("scenarios"))
        .expect("scenarios/")
        .map(|e| e.expect("a directory entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    files.sort();
    assert!(files.len() >= 9, "the gallery shrank: {files:?}");
    for file in &files {
        let name = file.file_stem().unwrap().to_string_lossy().to_string();
        let o = run(args!["check", file], dir.path(), Duration::from_secs(60));
        o.assert_success(&format!("check {name}"));
        assert!(o.stdout.contains(": ok: "), "{name}: {}", o.stdout);
        let out = dir.path().join(&name);
        let o =
            run(args!["sim", file, "--horizon", HORIZON, "--no-plot", "-o", &out], dir.path(), Duration::from_secs(60));
        o.assert_success(&format!("sim {name}"));
        let summary = support::read_json(&out.join("summary.json"));
        let m = &summary["metrics"];
        assert_eq!(m["all_finite"], true, "{name}: {summary:#}");
        let period = summary["control_period"].as_f64().unwrap_or_else(|| panic!("{name}: {summary:#}"));
        let steps = (0.05 / period).round() as u64 + 1;
        assert_eq!(m["steps"].as_u64(), Some(steps), "{name}: ran to the horizon: {summary:#}");
        assert!(summary.get("failure").is_none(), "{name}: {summary:#}");
    }
}
