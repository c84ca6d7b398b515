//! Figures, comparison and sweep on short runs of the paper scenario.

use formation_core::scenario::Scenario;
use formation_report::compare::{COMPARISON_CSV, COMPARISON_MD, METHOD1, METHOD2};
use formation_report::plot::decimate;
use formation_report::record::{csv_header, run_scenario, SUMMARY_FILE, TIMESERIES_FILE};
use formation_report::sweep::{SWEEP_CSV, SWEEP_PNG};
use formation_report::{compare, plot_run, plot_run_with, sweep, Ablation, PlotOptions, ReportError, SweepOptions};
use std::path::Path;

const PAPER: &str = include_str!("../../../scenarios/paper-example2.toml");

fn paper(horizon: f64) -> Scenario {
    let mut raw = Scenario::from_toml(PAPER, "paper-example2.toml").unwrap().raw;
    raw.time.horizon = horizon;
    Scenario::from_raw(raw, "paper-example2.toml").unwrap()
}

fn png_size(path: &Path) -> (u32, u32) {
    let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
    let mut reader = decoder.read_info().unwrap_or_else(|e| panic!("{}: not a PNG: {e}", path.display()));
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap_or_else(|e| panic!("{}: does not decode: {e}", path.display()));
    (info.width, info.height)
}

fn option_of(e: &ReportError) -> &str {
    match e {
        ReportError::InvalidOption { option, .. } => option,
        other => panic!("expected an option error, got {other}"),
    }
}

#[test]
fn csv_header_has_the_sim_columns() {
    let h = csv_header(&paper(1.0));
    assert_eq!(
        h,
        "step,t,p1_x,p1_y,p2_x,p2_y,p3_x,p3_y,p4_x,p4_y,v1_x,v1_y,v2_x,v2_y,v3_x,v3_y,v4_x,v4_y,\
         u1_x,u1_y,u2_x,u2_y,u3_x,u3_y,u4_x,u4_y,e_1_2,e_2_3,e_3_4,e_4_1,e_1_3,e_r_x,e_r_y,e_r_dot_x,e_r_dot_y,\
         ade,sigma_min,c1,c2,c3,c4,w1,w2,w3,w4\n"
    );
}

#[test]
fn each_figure_is_a_png_of_the_expected_size() {
    let tmp = tempfile::tempdir().unwrap();
    let (run, other) = (tmp.path().join("m1"), tmp.path().join("m2"));
    let s = paper(1.5);
    run_scenario(&s, "m1", Some(&run)).unwrap();
    let mut raw = s.raw.clone();
    raw.controller.kind = formation_core::controller::ControllerKind::Displacement;
    run_scenario(&Scenario::from_raw(raw, "m2").unwrap(), "m2", Some(&other)).unwrap();

    let files = plot_run(&run, Some(&other)).unwrap();
    let names: Vec<String> = files.iter().map(|f| f.file_name().unwrap().to_string_lossy().into_owned()).collect();
    assert_eq!(names, ["fig2.png", "fig3.png", "fig4.png"]);
    for f in &files {
        assert_eq!(png_size(f), (1600, 1000), "{}", f.display());
    }
    // Without a comparison run, and at another size.
    let opts = PlotOptions { width: 1200, height: 750, max_points: 500 };
    for f in plot_run_with(&other, None, &opts).unwrap() {
        assert_eq!(png_size(&f), (1200, 750), "{}", f.display());
    }
}

#[test]
fn a_run_dir_without_summary_json_still_plots() {
    let tmp = tempfile::tempdir().unwrap();
    run_scenario(&paper(0.5), "bare", Some(tmp.path())).unwrap();
    std::fs::remove_file(tmp.path().join(SUMMARY_FILE)).unwrap();
    let files = plot_run(tmp.path(), None).unwrap();
    assert_eq!(files.len(), 3);
    assert!(files.iter().all(|f| png_size(f) == (1600, 1000)));
}

#[test]
fn bad_run_dirs_name_the_file_and_column() {
    let tmp = tempfile::tempdir().unwrap();
    // No timeseries.csv.
    let e = plot_run(tmp.path(), None).unwrap_err();
    assert!(matches!(e, ReportError::Io { .. }), "{e}");
    assert!(e.to_string().contains(TIMESERIES_FILE), "{e}");
    // A missing column.
    let csv = tmp.path().join(TIMESERIES_FILE);
    std::fs::write(&csv, "step,t,p1_x,p1_y,v1_x,v1_y,e_r_x,e_r_y,e_r_dot_x,e_r_dot_y,e_1_2\n0,0,0,0,0,0,0,0,0,0,0\n")
        .unwrap();
    let e = plot_run(tmp.path(), None).unwrap_err();
    match &e {
        ReportError::MissingColumn { column, path, .. } => {
            assert_eq!(column, "ade");
            assert_eq!(path, &csv);
        }
        other => panic!("expected a missing column, got {other}"),
    }
    // A value that is not a number names line and column.
    std::fs::write(&csv, "step,t,ade\n0,0,0.5\n1,0.001,zero\n").unwrap();
    let e = plot_run(tmp.path(), None).unwrap_err();
    let text = e.to_string();
    assert!(text.contains("line 3") && text.contains("column ade") && text.contains("\"zero\""), "{text}");
    // Bad sizes name the option.
    run_scenario(&paper(0.2), "ok", Some(tmp.path())).unwrap();
    let e = plot_run_with(tmp.path(), None, &PlotOptions { width: 10, ..PlotOptions::default() }).unwrap_err();
    assert_eq!(option_of(&e), "--width");
    // A missing comparison dir is named.
    let e = plot_run(tmp.path(), Some(&tmp.path().join("nope"))).unwrap_err();
    assert!(e.to_string().contains("nope"), "{e}");
}

#[test]
fn decimation_keeps_recorded_rows_and_extremes() {
    let t: Vec<f64> = (0..10_001).map(|k| k as f64 * 1e-3).collect();
    let mut y: Vec<f64> = t.iter().map(|x| (7.0 * x).sin()).collect();
    y[5000] = 3.0;
    y[7000] = f64::NAN;
    let d = decimate(&t, &y, 4000);
    assert!(d.len() <= 4000 && d.len() > 1000, "{}", d.len());
    for (x, v) in &d {
        let k = (x * 1e3).round() as usize;
        assert!(t[k] == *x && (y[k] == *v || (y[k].is_nan() && v.is_nan())), "point {x} is not a row");
    }
    assert!(d.iter().any(|p| p.1 == 3.0), "the spike survives");
    assert!(d.iter().any(|p| p.1.is_nan()), "the gap survives");
    assert!(d.windows(2).all(|w| w[0].0 < w[1].0), "in time order");
    assert_eq!(decimate(&t[..100], &y[..100], 4000).len(), 100);
}

#[test]
fn compare_on_the_paper_scenario_has_both_methods_and_every_ablation() {
    let tmp = tempfile::tempdir().unwrap();
    let s = paper(1.0);
    let table = compare(&s, tmp.path(), &Ablation::ALL).unwrap();
    let names: Vec<&str> = table.rows.iter().map(|r| r.name.as_str()).collect();
    assert_eq!(names, [METHOD1, METHOD2, "m1-no-nn", "m1-no-delay-comp", "m1-printed-sign", "m1-tanh-0.01"]);
    let md = std::fs::read_to_string(tmp.path().join(COMPARISON_MD)).unwrap();
    let csv = std::fs::read_to_string(tmp.path().join(COMPARISON_CSV)).unwrap();
    assert_eq!(csv.lines().count(), 1 + names.len());
    for r in &table.rows {
        assert!(md.contains(&format!("| {} |", r.name)), "{} in comparison.md", r.name);
        assert!(csv.contains(&format!("\n{},", r.name)), "{} in comparison.csv", r.name);
        assert!(r.failure.is_none() && r.summary.all_finite, "{}: {:?}", r.name, r.failure);
        assert_eq!(r.summary.steps, s.steps + 1);
        let ts = std::fs::read_to_string(r.run_dir.join(TIMESERIES_FILE)).unwrap();
        assert!(ts.starts_with(&csv_header(&s)));
        assert_eq!(ts.lines().count() as u64, 1 + s.steps + 1);
    }
    // The variants differ from Method 1 and from each other.
    let ades: Vec<f64> = table.rows.iter().map(|r| r.summary.final_ade).collect();
    for (i, a) in ades.iter().enumerate() {
        for b in &ades[i + 1..] {
            assert_ne!(a, b);
        }
    }
    // Method 1 is the scenario itself: same numbers as a plain run.
    let plain = run_scenario(&s, "plain", None).unwrap();
    assert_eq!(table.row(METHOD1).unwrap().summary, plain.summary);
    // And fig4 draws from the two method dirs.
    let figs = plot_run(&table.row(METHOD1).unwrap().run_dir, Some(&table.row(METHOD2).unwrap().run_dir)).unwrap();
    assert_eq!(png_size(&figs[2]), (1600, 1000));
}

#[test]
fn ablations_parse_and_bad_ones_are_named() {
    let parsed: Vec<Ablation> =
        ["no-nn", "no-delay-comp", "printed-sign", "tanh", "tanh=0.05"].iter().map(|s| s.parse().unwrap()).collect();
    assert_eq!(
        parsed,
        [
            Ablation::NoNn,
            Ablation::NoDelayComp,
            Ablation::PrintedSign,
            Ablation::Tanh { eps: 0.01 },
            Ablation::Tanh { eps: 0.05 }
        ]
    );
    for bad in ["nn", "tanh=0", "tanh=-1", "tanh=x", "tanh=nan"] {
        let e = bad.parse::<Ablation>().unwrap_err();
        assert_eq!(option_of(&e), "--ablate", "{bad}");
        assert!(e.to_string().contains(bad), "{e}");
    }
    let tmp = tempfile::tempdir().unwrap();
    let e = compare(&paper(0.1), tmp.path(), &[Ablation::NoNn, Ablation::NoNn]).unwrap_err();
    assert_eq!(option_of(&e), "--ablate");
}

fn sweep_files(seed: u64, threads: usize, dir: &Path) -> (Vec<u8>, Vec<u8>) {
    let mut o = SweepOptions::new(6, seed);
    o.threads = Some(threads);
    let report = sweep(&paper(1.0), &o, dir, &|_, _| {}).unwrap();
    assert_eq!(report.rows.len(), 6);
    (std::fs::read(dir.join(SWEEP_CSV)).unwrap(), std::fs::read(dir.join(SWEEP_PNG)).unwrap())
}

#[test]
fn sweep_is_byte_identical_for_a_seed_and_differs_for_another() {
    let tmp = tempfile::tempdir().unwrap();
    let a = sweep_files(7, 2, &tmp.path().join("a"));
    let b = sweep_files(7, 2, &tmp.path().join("b"));
    assert!(a.0 == b.0, "sweep.csv differs between two runs with the same seed");
    assert!(a.1 == b.1, "sweep.png differs between two runs with the same seed");
    let one_thread = sweep_files(7, 1, &tmp.path().join("c"));
    assert!(a.0 == one_thread.0, "sweep.csv depends on the thread count");
    assert!(a.1 == one_thread.1, "sweep.png depends on the thread count");
    let other = sweep_files(8, 2, &tmp.path().join("d"));
    assert!(a.0 != other.0, "another seed gives the same sweep.csv");
    assert_eq!(png_size(&tmp.path().join("a").join(SWEEP_PNG)), (1600, 700));

    // Rows: one per run, in order; delays in [0, τ_M] and never inside (0, plant step).
    let text = String::from_utf8(a.0).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap_or_else(|| panic!("column {name}"));
    for (k, line) in lines.enumerate() {
        let f: Vec<&str> = line.split(',').collect();
        assert_eq!(f[col("run")], k.to_string());
        for i in 1..=4 {
            let tau: f64 = f[col(&format!("tau{i}"))].parse().unwrap();
            assert!(tau == 0.0 || (1e-3..=0.2).contains(&tau), "tau{i} = {tau}");
        }
        assert!(["true", "false"].contains(&f[col("success")]));
        let ade: f64 = f[col("final_ade")].parse().unwrap();
        assert!(ade.is_finite());
    }
}

#[test]
fn keep_delays_keeps_the_scenario_delays_and_the_other_draws() {
    let tmp = tempfile::tempdir().unwrap();
    let s = paper(0.2);
    let mut o = SweepOptions::new(3, 5);
    let drawn = sweep(&s, &o, &tmp.path().join("a"), &|_, _| {}).unwrap();
    o.ranges.keep_delays = true;
    let kept = sweep(&s, &o, &tmp.path().join("b"), &|_, _| {}).unwrap();
    let want: Vec<f64> = s.raw.agents.iter().map(|a| a.delay).collect();
    for (a, b) in drawn.rows.iter().zip(&kept.rows) {
        assert_eq!(b.delays, want);
        assert_ne!(a.delays, want);
        assert_eq!(a.pos_offsets, b.pos_offsets);
        assert_eq!(a.param_factors, b.param_factors);
    }
    assert_eq!(kept.delay_max, 0.18);
}

#[test]
fn sweep_reports_progress_up_to_the_total() {
    let tmp = tempfile::tempdir().unwrap();
    let seen = std::sync::Mutex::new(Vec::new());
    let o = SweepOptions::new(3, 1);
    sweep(&paper(0.2), &o, tmp.path(), &|done, total| seen.lock().unwrap().push((done, total))).unwrap();
    let mut seen = seen.into_inner().unwrap();
    seen.sort_unstable();
    assert_eq!(seen, [(0, 3), (1, 3), (2, 3), (3, 3)]);
}

#[test]
fn invalid_sweep_options_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let s = paper(0.1);
    let check = |edit: &dyn Fn(&mut SweepOptions), option: &str, words: &str| {
        let mut o = SweepOptions::new(2, 1);
        edit(&mut o);
        let e = sweep(&s, &o, tmp.path(), &|_, _| {}).unwrap_err();
        assert_eq!(option_of(&e), option, "{e}");
        assert!(e.to_string().contains(words), "{e:?} should say {words:?}");
    };
    check(&|o| o.runs = 0, "--runs", "at least 1");
    check(&|o| o.threads = Some(0), "--threads", "at least 1");
    check(&|o| o.ranges.delay_max = Some(0.5), "--delay-max", "--delay-max 0.5: exceeds controller.tau_max 0.2");
    check(&|o| o.ranges.delay_max = Some(-0.1), "--delay-max", "negative");
    check(&|o| o.ranges.pos_range = -1.0, "--pos-range", "negative");
    check(&|o| o.ranges.vel_range = -0.5, "--vel-range", "negative");
    check(&|o| o.ranges.vel_range = f64::NAN, "--vel-range", "finite");
    check(&|o| o.ranges.param_range = -0.1, "--param-range", "negative");
    check(&|o| o.ranges.param_range = 1.5, "--param-range", "at most 1");
    check(&|o| o.success_ade = 0.0, "--success-ade", "positive");
    check(
        &|o| {
            o.ranges.keep_delays = true;
            o.ranges.delay_max = Some(0.1);
        },
        "--delay-max",
        "--keep-delays",
    );
    assert!(!tmp.path().join(SWEEP_CSV).exists(), "nothing written on an invalid option");
}
