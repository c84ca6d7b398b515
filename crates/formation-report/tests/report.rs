//! Figures, comparison and sweep on short runs of the paper scenario.

use formation_core::scenario::Scenario;
use formation_report::compare::{parse_ablations, COMPARISON_CSV, COMPARISON_MD, METHOD1, METHOD2};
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
        assert!(r.failure.is_none() && r.summary.all_finite == Some(true), "{}: {:?}", r.name, r.failure);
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
    // `all` is every ablation; with one of them again it is a duplicate.
    assert_eq!(parse_ablations(&["all"]).unwrap(), Ablation::ALL);
    assert_eq!(parse_ablations(&[" all ", "tanh=0.5"]).unwrap().len(), 5);
    let e = parse_ablations(&["all", "no-nn"]).unwrap_err();
    assert_eq!(option_of(&e), "--ablate");
    assert!(e.to_string().contains("given twice") && e.to_string().contains("`all`"), "{e}");
    assert_eq!(option_of(&parse_ablations(&["no-nn", "nope"]).unwrap_err()), "--ablate");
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
    check(&|o| o.success_sigma = 0.0, "--success-sigma", "positive");
    check(&|o| o.success_sigma = f64::NAN, "--success-sigma", "positive");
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

/// Reads a PNG as RGB8 rows.
fn png_rgb(path: &Path) -> (u32, u32, Vec<u8>) {
    let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb);
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

/// A synthetic two-agent run directory (no summary.json) whose σ_min is σ* at every row.
fn constant_sigma_run(dir: &Path, rows: usize) {
    let sigma_star = (2.0 - 2f64.sqrt()).sqrt();
    let mut csv = String::from(
        "step,t,p1_x,p1_y,p2_x,p2_y,v1_x,v1_y,v2_x,v2_y,e_1_2,e_r_x,e_r_y,e_r_dot_x,e_r_dot_y,ade,sigma_min\n",
    );
    for k in 0..rows {
        let t = k as f64 * 0.01;
        let ade = 0.1 * (-t).exp() + 1e-3;
        csv.push_str(&format!("{k},{t},{t},0,{t},1,1,0,1,0,{ade},0,0,0,0,{ade},{sigma_star}\n"));
    }
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join(TIMESERIES_FILE), csv).unwrap();
}

#[test]
fn fig4_draws_the_sigma_star_line_over_the_curves() {
    // σ_min sits on σ* for the whole run: the dashed green σ* line must still be
    // seen, i.e. drawn after the curve (before, the curve covered it and only the
    // legend's sample of it was green).
    let tmp = tempfile::tempdir().unwrap();
    constant_sigma_run(tmp.path(), 500);
    let files = plot_run(tmp.path(), None).unwrap();
    let (w, h, rgb) = png_rgb(&files[2]);
    let green = rgb.chunks(3).filter(|p| p == &[44, 160, 44]).count();
    let legend_sample = 2 * 26 * 2; // two legends at most, 26 px × 2 px each
    assert!(green > legend_sample + (w as usize) / 2, "{green} σ* pixels in a {w}×{h} fig4.png");
}

#[test]
fn plot_rejects_a_timeseries_without_data_rows() {
    let tmp = tempfile::tempdir().unwrap();
    run_scenario(&paper(0.1), "ok", Some(tmp.path())).unwrap();
    let csv = tmp.path().join(TIMESERIES_FILE);
    let header = csv_header(&paper(0.1));
    std::fs::write(&csv, &header).unwrap();
    let e = plot_run(tmp.path(), None).unwrap_err();
    let text = e.to_string();
    assert!(text.contains(&csv.display().to_string()) && text.contains("no data rows"), "{text}");
    assert!(!tmp.path().join("fig2.png").exists(), "no figure drawn");
    // The same for the --compare run.
    let other = tmp.path().join("other");
    run_scenario(&paper(0.1), "ok", Some(&other)).unwrap();
    std::fs::write(other.join(TIMESERIES_FILE), &header).unwrap();
    run_scenario(&paper(0.1), "ok", Some(tmp.path())).unwrap();
    let e = plot_run(tmp.path(), Some(&other)).unwrap_err().to_string();
    assert!(e.contains("other") && e.contains("no data rows"), "{e}");
}

#[test]
fn fig4_plots_a_single_method_and_a_run_shorter_than_the_transient() {
    // One method only, and every row before the transient (no zoom panel).
    let tmp = tempfile::tempdir().unwrap();
    run_scenario(&paper(0.3), "short", Some(tmp.path())).unwrap();
    let files = plot_run_with(tmp.path(), None, &PlotOptions { width: 1200, height: 750, max_points: 500 }).unwrap();
    assert_eq!(png_size(&files[2]), (1200, 750));
}

#[test]
fn compare_reports_first_reach_and_settling_time() {
    let tmp = tempfile::tempdir().unwrap();
    let table = compare(&paper(3.0), tmp.path(), &[]).unwrap();
    let md = std::fs::read_to_string(tmp.path().join(COMPARISON_MD)).unwrap();
    assert!(md.contains("| first ADE ≤ 0.01 (s) | settled ADE ≤ 0.01 (s) |"), "{md}");
    let csv = std::fs::read_to_string(tmp.path().join(COMPARISON_CSV)).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    assert!(header.contains(&"first_time_ade_0_01") && header.contains(&"settling_time_ade_0_01"), "{header:?}");
    assert!(!header.contains(&"time_to_ade_0_01"));
    for r in &table.rows {
        let m = &r.summary;
        let (first, settled) = (m.first_time_ade_0_01.unwrap(), m.settling_time_ade_0_01.unwrap());
        assert!(first <= settled, "{}: first {first} after settled {settled}", r.name);
        // Both are the t of a recorded row (not a row's t plus dt), and the ADE
        // there is ≤ 0.01 while the row before the settling time is above.
        let ts = std::fs::read_to_string(r.run_dir.join(TIMESERIES_FILE)).unwrap();
        let rows: Vec<Vec<&str>> = ts.lines().skip(1).map(|l| l.split(',').collect()).collect();
        let ade_col = csv_header(&paper(3.0)).trim_end().split(',').position(|h| h == "ade").unwrap();
        for t in [first, settled] {
            let k = rows.iter().position(|f| f[1] == t.to_string()).unwrap_or_else(|| panic!("no row at t = {t}"));
            assert!(rows[k][ade_col].parse::<f64>().unwrap() <= 0.01);
            if t == settled && k > 0 {
                assert!(rows[k - 1][ade_col].parse::<f64>().unwrap() > 0.01, "{}: settles at the first row", r.name);
            }
        }
        assert!(md.contains(&format!("| {first:.3} | {settled:.3} |")), "{} in\n{md}", r.name);
    }
    // Method 1 first reaches 0.01 m at about 0.5 s (docs/reproduction.md).
    let m1 = table.row(METHOD1).unwrap().summary.first_time_ade_0_01.unwrap();
    assert!((0.4..0.6).contains(&m1), "{m1}");
}

#[test]
fn a_horizon_inside_the_transient_gives_no_after_transient_numbers() {
    let tmp = tempfile::tempdir().unwrap();
    let s = paper(0.5);
    let table = compare(&s, tmp.path(), &[]).unwrap();
    for r in &table.rows {
        assert_eq!(r.summary.mean_ade_after_transient, None, "{}", r.name);
        assert_eq!(r.summary.max_ade_after_transient, None, "{}", r.name);
    }
    let md = std::fs::read_to_string(tmp.path().join(COMPARISON_MD)).unwrap();
    let m1 = md.lines().find(|l| l.starts_with(&format!("| {METHOD1} |"))).unwrap();
    assert!(m1.contains("| n/a | n/a |"), "{m1}");
    let csv = std::fs::read_to_string(tmp.path().join(COMPARISON_CSV)).unwrap();
    let m1 = csv.lines().find(|l| l.starts_with(&format!("{METHOD1},"))).unwrap();
    let after_description = &m1[m1.find("\",").unwrap() + 2..];
    assert!(after_description.starts_with(",,"), "mean and max ADE after the transient are empty: {m1}");
    assert!(!m1.contains(",0,0,"), "{m1}");
    // summary.json has null, and plot still draws the run.
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join(METHOD1).join(SUMMARY_FILE)).unwrap()).unwrap();
    assert!(v["metrics"]["mean_ade_after_transient"].is_null(), "{v:#}");
    plot_run(&tmp.path().join(METHOD1), Some(&tmp.path().join(METHOD2))).unwrap();
    // A sweep leaves the same fields empty.
    let report = sweep(&s, &SweepOptions::new(2, 3), &tmp.path().join("sw"), &|_, _| {}).unwrap();
    let text = std::fs::read_to_string(&report.csv).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap_or_else(|| panic!("column {name}"));
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        assert_eq!(f[col("mean_ade_after_transient")], "", "{line}");
        assert_eq!(f[col("max_ade_after_transient")], "", "{line}");
        assert_eq!(f[col("all_finite")], "true", "{line}");
    }
}

#[test]
fn sweep_rejects_a_delay_bound_inside_the_plant_step() {
    let tmp = tempfile::tempdir().unwrap();
    let s = paper(0.1);
    let mut o = SweepOptions::new(2, 1);
    o.ranges.delay_max = Some(0.0005);
    let e = sweep(&s, &o, tmp.path(), &|_, _| {}).unwrap_err();
    assert_eq!(option_of(&e), "--delay-max", "{e}");
    let text = e.to_string();
    assert!(text.contains("must be 0 or at least the plant step h = 0.001 s"), "{text}");
    assert!(!tmp.path().join(SWEEP_CSV).exists());
    // 0 and h itself are fine.
    for d in [0.0, 0.001] {
        o.ranges.delay_max = Some(d);
        let r = sweep(&s, &o, tmp.path(), &|_, _| {}).unwrap();
        assert!(r.rows.iter().all(|row| row.failure.is_none()), "--delay-max {d}: {:?}", r.rows[0].failure);
    }
}

#[test]
fn a_flipped_realization_is_not_a_success() {
    // Run 1 of the seed-2020 sweep (docs/reproduction.md) ends in the other
    // realization of the five distances: small final ADE, σ_min ≈ 1, agents 2
    // and 4 a few mm apart.
    let tmp = tempfile::tempdir().unwrap();
    let s = paper(10.0);
    let report = sweep(&s, &SweepOptions::new(2, 2020), tmp.path(), &|_, _| {}).unwrap();
    let flipped = &report.rows[1];
    let m = flipped.summary.as_ref().unwrap();
    assert!(m.final_ade < 0.01, "{}", m.final_ade);
    assert!(m.final_sigma_error.unwrap() > 0.2, "{:?}", m.final_sigma_error);
    assert!(m.final_min_separation < 0.01 && m.min_separation.unwrap() < 0.001, "{m:?}");
    assert!(!flipped.success, "a flipped run counts as a success");
    assert!(report.rows[0].success);
    assert!(report.criterion().contains("final |sigma_min - sigma*| <= 0.1"), "{}", report.criterion());
    let text = std::fs::read_to_string(&report.csv).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    for c in ["final_sigma_min", "final_sigma_error", "min_separation", "final_min_separation"] {
        assert!(header.contains(&c), "sweep.csv has no {c}: {header:?}");
    }
    // With the σ check off, it is the old criterion again.
    let mut o = SweepOptions::new(2, 2020);
    o.success_sigma = f64::INFINITY;
    let report = sweep(&s, &o, &tmp.path().join("off"), &|_, _| {}).unwrap();
    assert!(report.rows[1].success);
    assert!(!report.criterion().contains("sigma"), "{}", report.criterion());
}

/// `--param KEY=V1,V2`: value v's rows are the plain sweep of the scenario
/// with `--set KEY=V`, line for line, after a first column holding v; and
/// the same files for any thread count.
#[test]
fn a_param_sweep_is_the_plain_sweep_at_each_value() {
    use formation_report::{param_sweep, ParamAxis};
    let tmp = tempfile::tempdir().unwrap();
    let axis = ParamAxis::parse("controller.k_c=80,5").unwrap();
    let at = |i: usize| {
        let sets = vec!["time.horizon=0.5".to_string(), axis.setting(i)];
        Scenario::from_toml_with(PAPER, "paper-example2.toml", &sets).unwrap()
    };
    let scenarios = [at(0), at(1)];
    let mut o = SweepOptions::new(3, 11);
    o.threads = Some(2);
    let report = param_sweep(&axis, &scenarios, &o, &tmp.path().join("p"), &|_, _| {}).unwrap();
    assert_eq!(report.rows.iter().map(Vec::len).collect::<Vec<_>>(), [3, 3]);
    let text = std::fs::read_to_string(tmp.path().join("p").join(SWEEP_CSV)).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 1 + 6);
    let mut expected = Vec::new();
    for (i, value) in ["5", "80"].into_iter().enumerate() {
        let plain = tmp.path().join(format!("plain-{i}"));
        sweep(&scenarios[i], &o, &plain, &|_, _| {}).unwrap();
        let plain = std::fs::read_to_string(plain.join(SWEEP_CSV)).unwrap();
        if i == 0 {
            expected.push(format!("controller.k_c,{}", plain.lines().next().unwrap()));
        }
        expected.extend(plain.lines().skip(1).map(|l| format!("{value},{l}")));
    }
    assert_eq!(lines, expected.iter().map(String::as_str).collect::<Vec<_>>());
    // The values differ in outcome, not in what was drawn (same seed, same streams).
    let cols = |l: &str| l.split(',').skip(2).take(10).collect::<Vec<_>>().join(",");
    assert_eq!(cols(lines[1]), cols(lines[4]));
    let ade = lines[0].split(',').position(|c| c == "final_ade").unwrap();
    assert_ne!(lines[1].split(',').nth(ade), lines[4].split(',').nth(ade));
    assert_eq!(png_size(&tmp.path().join("p").join(SWEEP_PNG)), (1600, 700));
    o.threads = Some(1);
    param_sweep(&axis, &scenarios, &o, &tmp.path().join("q"), &|_, _| {}).unwrap();
    for f in [SWEEP_CSV, SWEEP_PNG] {
        let (a, b) = (tmp.path().join("p").join(f), tmp.path().join("q").join(f));
        assert!(std::fs::read(a).unwrap() == std::fs::read(b).unwrap(), "{f} depends on the thread count");
    }
}
