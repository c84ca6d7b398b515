//! The network model end to end: the recorder's bytes, the latency × loss grid
//! (`network.csv`, `network.png`), the delay margin, option errors.

use formation_core::engine::Engine;
use formation_core::network::AsyncEngine;
use formation_core::scenario::{RawNetwork, Scenario};
use formation_output::{RunRecorder, TIMESERIES_FILE};
use formation_report::network_sweep::{refine_margin, NETWORK_COLUMNS, NETWORK_CSV, NETWORK_PAPER_CSV, NETWORK_PNG};
use formation_report::{network_sweep, NetworkSweepOptions, ReportError};
use std::path::Path;

const PAPER: &str = include_str!("../../../scenarios/paper-example2.toml");

/// The paper scenario over `horizon` s, ADE statistics after 1 s.
fn paper(horizon: f64) -> Scenario {
    let mut raw = Scenario::from_toml(PAPER, "paper-example2.toml").unwrap().raw;
    raw.time.horizon = horizon;
    raw.output.transient = 1.0;
    Scenario::from_raw(raw, "paper-example2.toml").unwrap()
}

fn with_network(s: &Scenario, latency: f64, loss: f64, seed: u64) -> Scenario {
    let mut raw = s.raw.clone();
    raw.network = Some(RawNetwork { latency, jitter: 0.0, loss, seed: Some(seed), links: Default::default() });
    Scenario::from_raw(raw, "net.toml").unwrap()
}

fn timeseries(s: &Scenario, dir: &Path) -> Vec<u8> {
    let mut rec = RunRecorder::create(s, dir).unwrap();
    match &s.network {
        None => Engine::new(s).unwrap().run(&mut rec, &mut |_, _| {}).unwrap(),
        Some(net) => AsyncEngine::new(s, net).unwrap().run(&mut rec, &mut |_, _| {}).unwrap(),
    }
    rec.finish().unwrap();
    std::fs::read(dir.join(TIMESERIES_FILE)).unwrap()
}

#[test]
fn the_recorder_writes_lockstep_bytes_at_zero_latency_and_other_bytes_otherwise() {
    let tmp = tempfile::tempdir().unwrap();
    let s = paper(1.0);
    let lockstep = timeseries(&s, &tmp.path().join("lockstep"));
    assert_eq!(timeseries(&with_network(&s, 0.0, 0.0, 1), &tmp.path().join("zero")), lockstep);
    let lagged = timeseries(&with_network(&s, 0.001, 0.0, 1), &tmp.path().join("lagged"));
    assert_ne!(lagged, lockstep);
    assert_eq!(lagged.split(|&b| b == b'\n').next(), lockstep.split(|&b| b == b'\n').next(), "same header");
    // Same seed, same bytes; another seed, another run (with loss).
    let a = timeseries(&with_network(&s, 0.001, 0.05, 1), &tmp.path().join("a"));
    assert_eq!(a, timeseries(&with_network(&s, 0.001, 0.05, 1), &tmp.path().join("b")));
    assert_ne!(a, timeseries(&with_network(&s, 0.001, 0.05, 2), &tmp.path().join("c")));
}

fn grid_files(opts: &NetworkSweepOptions, dir: &Path) -> (String, Vec<u8>) {
    let report = network_sweep(&paper(2.0), opts, dir, &|_, _| {}).unwrap();
    assert_eq!(report.csv, dir.join(NETWORK_CSV));
    (std::fs::read_to_string(&report.csv).unwrap(), std::fs::read(&report.png).unwrap())
}

#[test]
fn the_grid_writes_network_csv_and_png_the_same_for_any_thread_count() {
    let tmp = tempfile::tempdir().unwrap();
    let mut opts = NetworkSweepOptions::new(vec![0.005, 0.0, 0.001, 0.002, 0.001], vec![0.05, 0.0], 2, 7);
    opts.threads = Some(1);
    let (csv, png) = grid_files(&opts, &tmp.path().join("one"));
    opts.threads = Some(2);
    let (csv2, png2) = grid_files(&opts, &tmp.path().join("two"));
    assert_eq!(csv, csv2, "network.csv does not depend on the thread count");
    assert_eq!(png, png2);
    let dec = png::Decoder::new(std::fs::File::open(tmp.path().join("one").join(NETWORK_PNG)).unwrap());
    let info = dec.read_info().unwrap().info().clone();
    assert_eq!((info.width, info.height), (1600, 800));

    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header, NETWORK_COLUMNS);
    assert_eq!(
        NETWORK_COLUMNS[..12],
        [
            "latency_s",
            "loss",
            "jitter_s",
            "runs",
            "bounded",
            "bounded_fraction",
            "held",
            "held_fraction",
            "mean_ade",
            "mean_ade_min",
            "mean_ade_max",
            "max_ade"
        ]
    );
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    // Latencies sorted and deduplicated, loss-major.
    let cells: Vec<(&str, &str)> = rows.iter().map(|r| (r[0], r[1])).collect();
    assert_eq!(
        cells,
        [
            ("0", "0"),
            ("0.001", "0"),
            ("0.002", "0"),
            ("0.005", "0"),
            ("0", "0.05"),
            ("0.001", "0.05"),
            ("0.002", "0.05"),
            ("0.005", "0.05")
        ]
    );
    let col = |name: &str| NETWORK_COLUMNS.iter().position(|c| *c == name).unwrap();
    for r in &rows {
        assert_eq!(r.len(), NETWORK_COLUMNS.len());
        assert_eq!(r[col("runs")], "2");
    }
    let num = |r: &Vec<&str>, name: &str| r[col(name)].parse::<f64>().unwrap();
    // Zero latency: the ages are 0 without loss; 1 ms per link: 1 ms own state, 2 ms neighbours.
    assert_eq!(num(&rows[0], "own_age_s"), 0.0);
    assert!((num(&rows[1], "own_age_s") - 0.001).abs() < 1e-12);
    assert!((num(&rows[1], "neighbor_age_s") - 0.002).abs() < 1e-12);
    // 2 ms degrades the formation measurably against 1 ms; at 5 ms it blows up.
    assert!(num(&rows[2], "mean_ade") > 10.0 * num(&rows[1], "mean_ade"), "{:?} {:?}", rows[1], rows[2]);
    assert_eq!(rows[3][col("bounded")], "0");
    assert_eq!(rows[3][col("mean_ade")], "", "no bounded run, no ADE");
    assert!(num(&rows[3], "unbounded_t_mean") < 1.0);
    // Without loss the two seeds are one run; with loss they differ.
    assert_eq!(rows[1][col("mean_ade_min")], rows[1][col("mean_ade_max")]);
    assert_ne!(rows[5][col("mean_ade_min")], rows[5][col("mean_ade_max")]);
    assert!(num(&rows[5], "lost_fraction") > 0.03 && num(&rows[5], "lost_fraction") < 0.07);
}

#[test]
fn the_delay_margin_is_bracketed_and_refined() {
    let tmp = tempfile::tempdir().unwrap();
    let s = paper(2.0);
    let opts = NetworkSweepOptions::new(vec![0.0, 0.002, 0.005], vec![0.0], 1, 0);
    let report = network_sweep(&s, &opts, tmp.path(), &|_, _| {}).unwrap();
    let m = report.margins[0];
    assert_eq!((m.holds_up_to, m.fails_at), (Some(0.002), Some(0.005)));
    assert!(report.to_markdown().contains("loss 0 %: every run holds up to 2 ms, not at 5 ms"));
    // With a 1 ms control period every hop is a whole number of periods: > 2 ms is 3 periods.
    let (lo, hi) = refine_margin(&s, &opts, 0.0, (0.002, 0.005), 1e-4).unwrap();
    assert!((0.002..0.0021).contains(&lo) && hi - lo <= 1e-4, "({lo}, {hi})");
    let e = refine_margin(&s, &opts, 0.0, (0.005, 0.01), 1e-4).unwrap_err();
    assert!(e.to_string().contains("not every run holds there"), "{e}");
}

#[test]
fn a_sweep_of_the_robust_variant_runs_the_papers_law_on_the_same_grid() {
    let tmp = tempfile::tempdir().unwrap();
    let text = PAPER.replacen("[nn]", "[controller.robust]\nenabled = true\n\n[nn]", 1);
    let mut raw = Scenario::from_toml(&text, "robust.toml").unwrap().raw;
    (raw.time.horizon, raw.output.transient) = (2.0, 1.0);
    let robust = Scenario::from_raw(raw, "robust.toml").unwrap();
    let opts = NetworkSweepOptions::new(vec![0.0, 0.01], vec![0.0], 1, 0);
    let report = network_sweep(&robust, &opts, &tmp.path().join("robust"), &|_, _| {}).unwrap();
    let paper_law = report.paper.as_ref().expect("the paper's law beside the variant");
    // network-paper.csv is the sweep of the scenario without the table, byte for byte.
    let plain = network_sweep(&paper(2.0), &opts, &tmp.path().join("plain"), &|_, _| {}).unwrap();
    assert!(plain.paper.is_none());
    assert_eq!(paper_law.csv, tmp.path().join("robust").join(NETWORK_PAPER_CSV));
    assert_eq!(std::fs::read(&paper_law.csv).unwrap(), std::fs::read(&plain.csv).unwrap());
    // At 10 ms the variant holds and the paper's law does not.
    assert_eq!((report.margins[0].holds_up_to, report.margins[0].fails_at), (Some(0.01), None));
    assert_eq!((paper_law.margins[0].holds_up_to, paper_law.margins[0].fails_at), (Some(0.0), Some(0.01)));
    assert!(report.to_markdown().contains("The paper's law on the same grid"));
}

fn option_of(e: ReportError) -> String {
    match e {
        ReportError::InvalidOption { option, .. } => option,
        other => panic!("expected an option error, got {other}"),
    }
}

#[test]
fn bad_grid_options_name_the_option() {
    let tmp = tempfile::tempdir().unwrap();
    let s = paper(2.0);
    let run = |o: NetworkSweepOptions| option_of(network_sweep(&s, &o, tmp.path(), &|_, _| {}).unwrap_err());
    let ok = NetworkSweepOptions::new(vec![0.001], vec![0.0], 1, 0);
    assert_eq!(run(NetworkSweepOptions { latencies: vec![-0.001], ..ok.clone() }), "--latency");
    assert_eq!(run(NetworkSweepOptions { latencies: vec![f64::NAN], ..ok.clone() }), "--latency");
    assert_eq!(run(NetworkSweepOptions { latencies: vec![], ..ok.clone() }), "--latency");
    assert_eq!(run(NetworkSweepOptions { losses: vec![1.0], ..ok.clone() }), "--loss");
    assert_eq!(run(NetworkSweepOptions { losses: vec![-0.5], ..ok.clone() }), "--loss");
    assert_eq!(run(NetworkSweepOptions { jitter: f64::INFINITY, ..ok.clone() }), "--jitter");
    assert_eq!(run(NetworkSweepOptions { runs: 0, ..ok.clone() }), "--runs");
    assert_eq!(run(NetworkSweepOptions { threads: Some(0), ..ok.clone() }), "--threads");
    assert_eq!(run(NetworkSweepOptions { hold_ade: 0.0, ..ok.clone() }), "--hold-ade");
    let short = option_of(network_sweep(&paper(1.0), &ok, tmp.path(), &|_, _| {}).unwrap_err());
    assert_eq!(short, "--horizon");
    assert!(!tmp.path().join(NETWORK_CSV).exists(), "nothing is written for bad options");
}
