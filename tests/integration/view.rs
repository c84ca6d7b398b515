//! `formation view` in a real browser: headless Chromium, driven by
//! playwright-core (`tests/browser/view-check.mjs`), opens the page of a
//! live run and reads from the page itself what it draws.
//!
//! `.ci/run` installs Chromium and playwright-core and sets
//! `FORMATION_REQUIRE_BROWSER=1`, so there this test fails, not skips,
//! without them. Elsewhere it skips, loudly.

use crate::support::{self, Proc};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

/// Chromium, node and playwright-core, or `None` (skip) unless CI requires them.
fn browser() -> Option<(PathBuf, PathBuf)> {
    let chromium = PathBuf::from(std::env::var_os("CHROMIUM").unwrap_or_else(|| "/usr/bin/chromium".into()));
    let script = support::workspace_root().join("tests/browser/view-check.mjs");
    let playwright = support::workspace_root().join("tests/browser/node_modules/playwright-core");
    let node = Command::new("node").arg("--version").output().is_ok_and(|o| o.status.success());
    let missing: Vec<&str> = [
        (!chromium.is_file()).then_some("chromium"),
        (!node).then_some("node"),
        (!playwright.is_dir()).then_some("playwright-core (npm ci --prefix tests/browser)"),
    ]
    .into_iter()
    .flatten()
    .collect();
    if missing.is_empty() {
        return Some((chromium, script));
    }
    assert!(
        std::env::var_os("FORMATION_REQUIRE_BROWSER").is_none(),
        "FORMATION_REQUIRE_BROWSER is set but {missing:?} missing"
    );
    eprintln!("SKIPPED: the browser test needs {missing:?}");
    None
}

/// Runs the page check in headless Chromium; returns what the page reported.
fn check_page(chromium: &Path, script: &Path, url: &str, shot: &Path) -> serde_json::Value {
    page_report(Command::new("node").arg(script).arg(url).arg(shot).env("CHROMIUM", chromium))
}

/// What the page check run by `command` reported.
fn page_report(command: &mut Command) -> serde_json::Value {
    let out = command.output().expect("running node");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "view-check failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("{e}: {stdout}"))
}

/// `formation view` started in `dir` with `args`; returns it and its page's address.
fn start_view(dir: &Path, args: Vec<std::ffi::OsString>) -> (Proc, String) {
    let view = Proc::spawn(args, dir);
    let line = view
        .wait_stdout(Duration::from_secs(20), |l| l.starts_with("view: run"))
        .unwrap_or_else(|| panic!("the view did not start:\n{}", view.stderr()));
    let url = line.rsplit(' ').next().expect("the view prints its address").to_string();
    assert!(url.starts_with("http://127.0.0.1:"), "{line}");
    (view, url)
}

/// A recording played in the view (`formation view FILE.mcap`, replayed
/// onto a private endpoint at 1/50 of its pace): the page draws the 4
/// agents and its step counter advances.
#[test]
fn a_recording_plays_in_the_view() {
    let Some((chromium, script)) = browser() else { return };
    let dir = support::tempdir();
    let (file, _run) = crate::record::record_a_launch(dir.path());
    let scen = support::scenario("paper-example2");
    let (view, url) =
        start_view(dir.path(), args!["view", &file, "--speed", "0.02", "--scenario", &scen, "--port", "0"]);
    let seen = check_page(&chromium, &script, &url, &dir.path().join("replayed.png"));
    let (first, later) = (&seen["first"], &seen["later"]);
    assert_eq!(later["drawnAgents"], 4, "the page drew every agent: {seen}");
    assert!(later["step"].as_i64() > first["step"].as_i64(), "the step counter advances: {seen}");
    assert!(support::signal(view.pid() as i32, "TERM"), "kill -TERM the view");
    view.finish(Duration::from_secs(10)).assert_success("the view of a recording, stopped by SIGTERM");
}

/// A 30 s launch of the paper run with `formation view` watching it.
struct ViewedLaunch {
    dir: tempfile::TempDir,
    run: String,
    endpoint: String,
    view: Proc,
    url: String,
    launch: Proc,
}

impl ViewedLaunch {
    fn start(tag: &str) -> Self {
        let dir = support::tempdir();
        let scen = support::scenario("paper-example2");
        let endpoint = support::free_endpoint();
        let run = support::unique_run(tag);
        let (view, url) = start_view(
            dir.path(),
            args!["view", "--run", &run, "--scenario", &scen, "--endpoint", &endpoint, "--port", "0"],
        );
        let launch = Proc::spawn(
            args![
                "launch",
                &scen,
                "--out",
                dir.path().join("l"),
                "--horizon",
                "30",
                "--endpoint",
                &endpoint,
                "--run",
                &run,
                "--no-plot"
            ],
            dir.path(),
        );
        Self { dir, run, endpoint, view, url, launch }
    }
}

/// The view of a live paper run, in headless Chromium: the page draws the
/// run's 4 agents and its 5 edges, and its step counter advances.
#[test]
fn the_live_view_draws_the_formation_in_a_browser() {
    let Some((chromium, script)) = browser() else { return };
    let ViewedLaunch { dir, view, url, launch, .. } = ViewedLaunch::start("view");
    let shot = dir.path().join("view.png");
    let seen = check_page(&chromium, &script, &url, &shot);
    let (first, later) = (&seen["first"], &seen["later"]);
    assert_eq!(later["agents"], 4, "{seen}");
    assert_eq!(later["drawnAgents"], 4, "the page drew every agent: {seen}");
    assert_eq!(later["edges"], 5, "the paper graph's edges: {seen}");
    assert!(later["step"].as_i64() > first["step"].as_i64(), "the step counter advances: {seen}");
    assert!(seen["header"].as_str().is_some_and(|h| h.contains("4 agents")), "{seen}");
    assert!(std::fs::metadata(&shot).is_ok_and(|m| m.len() > 10_000), "no screenshot");
    launch.finish(Duration::from_secs(90)).assert_success("the viewed launch");
    // Ctrl-C or SIGTERM stops the view cleanly.
    assert!(support::signal(view.pid() as i32, "TERM"), "kill -TERM the view");
    view.finish(Duration::from_secs(10)).assert_success("the view, stopped by SIGTERM");
}

/// An operator's live change redraws the view: `formation event --remove 3`
/// during a launch reaches the view in the plant's batch of its step, the
/// page gets the graph again with the new epoch, and from then on draws the
/// triangle's 3 edges, not the square's 5.
#[test]
fn the_live_view_redraws_the_formation_after_a_live_event() {
    let Some((chromium, script)) = browser() else { return };
    let ViewedLaunch { dir, run, endpoint, view, url, launch } = ViewedLaunch::start("view-event");
    let shot = dir.path().join("view-event.png");
    let page = {
        let mut command = Command::new("node");
        command.arg(&script).arg(&url).arg(&shot).env("CHROMIUM", &chromium).env("VIEW_EPOCHS", "1");
        std::thread::spawn(move || page_report(&mut command))
    };
    launch
        .wait_stderr(Duration::from_secs(60), |l| l.contains("plant: progress step=1000"))
        .expect("the run under way");
    let event = support::run(
        args!["event", "--run", &run, "--endpoint", &endpoint, "--remove", "3"],
        dir.path(),
        Duration::from_secs(30),
    );
    event.assert_success("formation event --remove 3");
    let seen = page.join().expect("the page check");
    let later = &seen["later"];
    assert_eq!(later["epochs"], 1, "the live change's epoch: {seen}");
    assert_eq!(later["drawnEdges"], 3, "the triangle (1,2) (1,4) (2,4): {seen}");
    assert_eq!(later["drawnAgents"], 4, "agent 3 stays drawn, grey: {seen}");
    launch.finish(Duration::from_secs(90)).assert_success("the viewed launch");
    assert!(support::signal(view.pid() as i32, "TERM"), "kill -TERM the view");
    view.finish(Duration::from_secs(10)).assert_success("the view, stopped by SIGTERM");
}
