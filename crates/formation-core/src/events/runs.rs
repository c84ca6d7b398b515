//! Runs with `[[events]]` in the in-process engine: the formation re-forms
//! after each event, against the epoch's desired distances.

use crate::engine::{Engine, Sink, SinkError};
use crate::metrics::{MetricsCalculator, Sample, StepMetrics};
use crate::scenario::Scenario;

const PAPER: &str = include_str!("../../../../scenarios/paper-example2.toml");
const POLYGON: &str = include_str!("../../../../scenarios/polygon-16-double-integrator.toml");

/// One step: its index, metrics, every agent's position and ‖e_r‖.
type Row = (u64, StepMetrics, Vec<Vec<f64>>, f64);

/// Every step's row (positions too: a frozen agent must not move).
struct Rows {
    calc: MetricsCalculator,
    rows: Vec<Row>,
}

impl Sink for Rows {
    fn record(&mut self, s: &Sample<'_>) -> Result<(), SinkError> {
        let m = self.calc.eval(s);
        let p = s.states.iter().map(|st| st.p.clone()).collect();
        let e_r = s.broadcast.e_r.iter().map(|x| x * x).sum::<f64>().sqrt();
        self.rows.push((s.step, m, p, e_r));
        Ok(())
    }
}

fn run(text: &str) -> (Scenario, Vec<Row>) {
    let s = Scenario::from_toml(text, "events.toml").unwrap();
    let mut sink = Rows { calc: MetricsCalculator::for_scenario(&s, true), rows: Vec::new() };
    Engine::new(&s).unwrap().run(&mut sink, &mut |_, _| {}).unwrap();
    (s, sink.rows)
}

fn with_events(base: &str, events: &str) -> String {
    format!("{base}\n{events}")
}

fn max_ade(rows: &[Row], from: u64, to: u64) -> f64 {
    rows.iter().filter(|r| r.0 >= from && r.0 <= to).map(|r| r.1.ade).fold(0.0, f64::max)
}

#[test]
fn the_paper_square_re_forms_as_a_triangle_after_agent_3_leaves_and_agent_3_stays_put() {
    let text = with_events(PAPER, "[[events]]\nstep = 4000\nkind = \"remove\"\nagent = 3\n");
    let (s, rows) = run(&text);
    let last = rows.last().unwrap();
    assert!(last.1.ade <= 0.01, "final ADE {}", last.1.ade);
    assert_eq!(last.1.edge_errors.len(), 3, "edges (1,2) (4,1) (2,4)");
    let e = s.timeline.as_ref().unwrap().at(4000);
    assert!((e.sigma_star - 1.0).abs() < 1e-9, "the right isosceles triangle of legs 1: σ* = {}", e.sigma_star);
    assert!((last.1.sigma_min - e.sigma_star).abs() < 0.05, "σ_min {} against σ* {}", last.1.sigma_min, e.sigma_star);
    assert_eq!(rows[4000].2[2], rows[10000].2[2], "a removed agent is frozen where it left");
    assert_ne!(rows[3999].2[2], rows[4000].2[2], "and moved until then");
    assert!(last.3 <= 0.05, "agent 1 still tracks: |e_r| = {}", last.3);
}

#[test]
fn removing_the_tracking_agent_hands_tracking_over_and_the_new_tracker_reaches_the_target() {
    let text = with_events(PAPER, "[[events]]\nstep = 3000\nkind = \"remove\"\nagent = 1\n");
    let (s, rows) = run(&text);
    assert_eq!(s.timeline.as_ref().unwrap().at(3000).tracking, 2);
    let last = rows.last().unwrap();
    assert!(last.1.ade <= 0.01, "final ADE {}", last.1.ade);
    assert!(last.3 <= 0.05, "agent 2 tracks the target: |e_r| = {}", last.3);
    assert!(rows[3000].3 > 0.3, "e_r is agent 2's from step 3000 on: {}", rows[3000].3);
}

#[test]
fn the_square_scaled_by_one_and_a_half_and_back_re_forms_each_time() {
    let events = "[[events]]\nstep = 3000\nkind = \"scale\"\nfactor = 1.5\n\n\
                  [[events]]\nstep = 6500\nkind = \"scale\"\nfactor = 0.6666666666666666\n";
    let (_, rows) = run(&with_events(PAPER, events));
    assert!(rows[3000].1.ade > 0.2, "at the scale the errors jump to the new distances: {}", rows[3000].1.ade);
    assert!(max_ade(&rows, 6000, 6499) <= 0.02, "re-formed at 1.5: {}", max_ade(&rows, 6000, 6499));
    assert!(rows[6500].1.ade > 0.2);
    // Over the last second, as the paper run itself (whose mean there is 4.0e-3).
    let tail = &rows[9000..];
    let mean = tail.iter().map(|r| r.1.ade).sum::<f64>() / tail.len() as f64;
    assert!(mean <= 0.01, "re-formed at 1.0: mean ADE over the last second {mean}");
}

#[test]
fn a_16_agent_polygon_closes_ranks_and_re_forms() {
    let text = with_events(POLYGON, "[[events]]\nstep = 4000\nkind = \"remove\"\nagent = 9\n");
    let (s, rows) = run(&text);
    let ev = s.timeline.as_ref().unwrap().epochs[1].event.clone().unwrap();
    assert_eq!(ev.edges_added.len() + 2, ev.edges_removed.len(), "degree − 2 new edges: {ev:?}");
    let last = rows.last().unwrap();
    assert_eq!(last.1.edge_errors.len(), 2 * 15 - 3, "minimally rigid on 15 agents");
    assert!(last.1.ade <= 0.01, "final ADE {}", last.1.ade);
}

#[test]
fn a_3d_octahedron_loses_a_vertex_and_re_forms_as_a_square_pyramid() {
    let agents: String = [
        [1.2, 0.1, 0.0],
        [-0.9, 0.2, 0.1],
        [0.1, 1.1, -0.2],
        [0.0, -1.2, 0.1],
        [0.2, 0.1, 0.9],
        [-0.1, -0.2, -1.1],
    ]
    .iter()
    .enumerate()
    .map(|(i, p)| {
        format!(
            "[[agents]]\np0 = [{}, {}, {}]\nv0 = [0.0, 0.0, 0.0]\ndelay = {}\nmodel = {{ kind = \"double_integrator\" }}\n\n",
            p[0],
            p[1],
            p[2],
            0.02 * i as f64
        )
    })
    .collect();
    let text = format!(
        "name = \"octahedron\"\ndim = 3\n\n[time]\ncontrol_period = 0.001\nhorizon = 8.0\n\n\
         [formation]\nshape = {{ kind = \"positions\", positions = [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], \
         [0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]] }}\n\n\
         [controller]\nk_v = 15.0\nk_r = 3.0\nb = 3.0\ngamma = 2.0\nk_c = 200.0\ng_lower = 0.5\n\
         dead_zone = 0.01\ntau_max = 0.2\n\n\
         [nn]\nneurons = 9\ncenter_min = -2.0\ncenter_max = 2.0\nwidth = 2.0\nkappa = 2.5\ngain = 10.0\n\n\
         [target]\nkind = \"fixed\"\nposition = [1.0, 0.0, 0.0]\n\n{agents}\
         [[events]]\nstep = 3000\nkind = \"remove\"\nagent = 6\n"
    );
    let (s, rows) = run(&text);
    let e = s.timeline.as_ref().unwrap().at(3000);
    assert_eq!(e.graph.edge_count(), 3 * 5 - 6, "minimally rigid in 3-D on 5 agents");
    let last = rows.last().unwrap();
    assert!(last.1.ade <= 0.01, "final ADE {}", last.1.ade);
    assert!(last.1.sigma_min > 0.1, "infinitesimally rigid: σ_min {}", last.1.sigma_min);
}

/// Agent 3's control of every step (`None` where the agent is absent).
struct Controls3(Vec<(u64, Vec<f64>, Vec<f64>)>);

impl Sink for Controls3 {
    fn record(&mut self, s: &Sample<'_>) -> Result<(), SinkError> {
        self.0.push((s.step, s.controls[2].u.clone(), s.states[2].p.clone()));
        Ok(())
    }
}

/// A removal that `died` (`launch --on-loss continue` writes it): the
/// agent's control of the step before is the plant's zero, then it leaves
/// as a planned removal does; the run is the planned one up to that step.
#[test]
fn an_agent_that_died_gives_no_control_for_the_step_before_its_removal() {
    let run3 = |died: &str| {
        let text = with_events(PAPER, &format!("[[events]]\nstep = 4000\nkind = \"remove\"\nagent = 3\n{died}"));
        let s = Scenario::from_toml(&text, "died.toml").unwrap();
        let mut sink = Controls3(Vec::new());
        Engine::new(&s).unwrap().run(&mut sink, &mut |_, _| {}).unwrap();
        sink.0
    };
    let (planned, died) = (run3(""), run3("died = true\n"));
    assert_eq!(planned[..3999], died[..3999], "the same run up to step 3998");
    assert!(died[3999].1.iter().all(|&u| u == 0.0), "zero at step 3999: {:?}", died[3999].1);
    assert!(planned[3999].1.iter().any(|&u| u != 0.0), "its own control there when planned");
    assert_eq!(planned[3999].2, died[3999].2, "the state of step 3999 is still the same");
    assert_ne!(planned[4000].2, died[4000].2, "it drifted uncontrolled over that step");
    assert_eq!(died[4000].2, died[10000].2, "then frozen where it stopped");
}

/// Agent 5 of the paper's model joins the square at t = 3 s as the roof of
/// a house (its point (0.5, 1.5) is nearest to agents 3 and 4).
const JOIN5: &str = "[[events]]\nstep = 3000\nkind = \"join\"\np0 = [1.8, -1.2]\nv0 = [0.2, 0.0]\ndelay = 0.1\n\
                     upsilon = [0.6, 0.8]\nposition = [0.5, 1.5]\n\
                     model = { kind = \"paper\", a1 = -0.6, b1 = -0.5, c1 = 0.6, c2 = 0.8, d1 = 0.4, d2 = -0.7 }\n";

#[test]
fn a_fifth_agent_joins_the_square_by_a_vertex_addition_and_the_house_forms() {
    let (s, rows) = run(&with_events(PAPER, JOIN5));
    assert_eq!(s.agent_count(), 5);
    let t = s.timeline.as_ref().unwrap();
    assert_eq!(t.epochs[0].present, vec![true, true, true, true, false]);
    let ev = t.epochs[1].event.as_ref().unwrap();
    assert_eq!((ev.agent, ev.edges_added.clone()), (Some(5), vec![[3, 5], [4, 5]]), "its two nearest: {ev:?}");
    assert!((t.epochs[1].distances[5] - 0.5f64.sqrt()).abs() < 1e-12);
    assert_eq!(rows[0].2[4], vec![1.8, -1.2], "frozen at p0 before the join");
    assert_eq!(rows[2999].2[4], vec![1.8, -1.2]);
    assert_eq!(rows[3000].2[4], vec![1.8, -1.2], "its first step starts at p0");
    assert_ne!(rows[3001].2[4], rows[3000].2[4], "then it moves");
    assert_eq!(rows[2999].1.edge_errors.len(), 5, "the square's edges before");
    assert_eq!(rows[3000].1.edge_errors.len(), 7, "and the two new ones from the join");
    let last = rows.last().unwrap();
    assert!(last.1.ade <= 0.01, "final ADE {}", last.1.ade);
    // The house, not its flip (agent 5 in the square's centre has the same
    // two distances): σ_min as at the desired shape, the roof 1.58 from agent 1.
    let sigma_star = t.epochs[1].sigma_star;
    assert!((last.1.sigma_min - sigma_star).abs() < 0.05, "σ_min {} against σ* {sigma_star}", last.1.sigma_min);
    let roof = ((last.2[4][0] - last.2[0][0]).powi(2) + (last.2[4][1] - last.2[0][1]).powi(2)).sqrt();
    assert!((roof - 2.5f64.sqrt()).abs() < 0.05, "|p5 − p1| = {roof}");
}

/// Before its join an agent is absent; the rest of the run up to there is
/// the run without it, bit for bit.
#[test]
fn the_run_before_a_join_is_the_run_without_the_agent() {
    let (_, with) = run(&with_events(PAPER, JOIN5));
    let (_, without) = run(PAPER);
    for k in [0, 1500, 2999] {
        assert_eq!(with[k].2[..4], without[k].2[..], "positions at step {k}");
        assert_eq!(with[k].1.ade.to_bits(), without[k].1.ade.to_bits(), "ADE at step {k}");
    }
}

#[test]
fn join_events_are_checked_key_by_key() {
    let bad = |extra: &str, field: &str, says: &str| {
        let e = Scenario::from_toml(&with_events(PAPER, extra), "j.toml").unwrap_err();
        assert_eq!(e.field, field, "{e}");
        assert!(e.message.contains(says), "{e}");
    };
    let base = "[[events]]\nstep = 10\nkind = \"join\"\np0 = [0.0, 2.0]\nv0 = [0.0, 0.0]\n\
                model = { kind = \"double_integrator\" }\n";
    bad(base, "events[0].position", "needs `position`");
    bad(&format!("{base}position = [0.5, 1.5]\nagent = 7\n"), "events[0].agent", "is agent 5");
    bad(&format!("{base}position = [0.5, 1.5]\nfactor = 2.0\n"), "events[0].factor", "scale");
    bad(&format!("{base}position = [1.0, 1.0]\n"), "events[0].position", "agent 3's point");
    bad(&format!("{base}position = [0.5, 1.5]\nedges = [[1, 2]]\n"), "events[0].edges[0]", "the new agent, 5");
    bad(&format!("{base}position = [0.5, 1.5]\nedges = [[3, 5]]\n"), "events[0].position", "not infinitesimally rigid");
    bad(&format!("{base}position = [0.5, 1.5]\ndelay = -1.0\n"), "events[0].delay", "negative");
    bad("[[events]]\nstep = 10\nkind = \"remove\"\nagent = 1\np0 = [0.0, 0.0]\n", "events[0].p0", "join");
    bad(
        &format!("{base}position = [0.5, 1.5]\n[[events]]\nstep = 5\nkind = \"remove\"\nagent = 5\n"),
        "events[1].step",
        "before",
    );
    // Removing it before it joined.
    let early = "[[events]]\nstep = 5\nkind = \"remove\"\nagent = 5\n";
    bad(&format!("{early}{base}position = [0.5, 1.5]\n"), "events[0].agent", "has not joined yet");
    // Given edges: three, to agents 1, 3 and 4.
    let s = Scenario::from_toml(
        &with_events(PAPER, &format!("{base}position = [0.5, 1.5]\nedges = [[1, 5], [5, 3], [4, 5]]\n")),
        "j.toml",
    )
    .unwrap();
    let ev = s.timeline.as_ref().unwrap().epochs[1].event.clone().unwrap();
    assert_eq!(ev.edges_added, vec![[1, 5], [3, 5], [4, 5]]);
}

/// The paper's scenario over the network model: `latency` on every link,
/// 5 % of messages lost.
fn over_network(base: &str, latency: f64) -> String {
    format!("{base}\n[network]\nlatency = {latency}\njitter = 0.0\nloss = 0.05\n")
}

fn run_async(text: &str) -> (Scenario, Vec<Row>, crate::network::NetworkStats) {
    let s = Scenario::from_toml(text, "events.toml").unwrap();
    let mut sink = Rows { calc: MetricsCalculator::for_scenario(&s, true), rows: Vec::new() };
    let mut engine = crate::network::AsyncEngine::new(&s, s.network.as_ref().unwrap()).unwrap();
    engine.run(&mut sink, &mut |_, _| {}).unwrap();
    let stats = engine.stats();
    (s, sink.rows, stats)
}

/// Over lossy 1 ms links the events apply at their step as in lockstep:
/// agent 3 is frozen from step 4000, its neighbours take each other's
/// states over the repair's new link, and the triangle re-forms; the plant
/// holds the removed agent at zero without counting it as a missed control.
#[test]
fn over_the_network_model_the_square_closes_ranks_after_agent_3_leaves() {
    let text = over_network(&with_events(PAPER, "[[events]]\nstep = 4000\nkind = \"remove\"\nagent = 3\n"), 0.001);
    let (_, rows, stats) = run_async(&text);
    let last = rows.last().unwrap();
    assert_eq!(last.1.edge_errors.len(), 3, "edges (1,2) (4,1) (2,4)");
    assert!(last.1.ade <= 0.01, "final ADE {}", last.1.ade);
    assert!((last.1.sigma_min - 1.0).abs() < 0.05, "the triangle's σ_min {}", last.1.sigma_min);
    assert_eq!(rows[4000].2[2], rows[10000].2[2], "a removed agent is frozen where it left");
    assert_ne!(rows[3999].2[2], rows[4000].2[2]);
    // Zero controls are counted only before each agent's first control, not for the 6000 steps agent 3 is gone.
    assert!(stats.zero_control_steps.iter().all(|&z| z <= 10), "{:?}", stats.zero_control_steps);
    let (_, again, _) = run_async(&text);
    assert!(rows.iter().zip(&again).all(|(a, b)| a.2 == b.2), "the same scenario, the same run");
}

#[test]
fn over_the_network_model_removing_the_tracking_agent_hands_tracking_over() {
    let text = over_network(&with_events(PAPER, "[[events]]\nstep = 3000\nkind = \"remove\"\nagent = 1\n"), 0.001);
    let (_, rows, _) = run_async(&text);
    let last = rows.last().unwrap();
    assert!(last.1.ade <= 0.01, "final ADE {}", last.1.ade);
    assert!(last.3 <= 0.05, "agent 2 tracks the target: |e_r| = {}", last.3);
    assert!(rows[3000].3 > 0.3, "e_r is agent 2's from step 3000 on: {}", rows[3000].3);
}

/// A join over 0.5 ms links (at 1 ms with jitter the five-agent house
/// is past the paper's law's delay margin, as without events).
#[test]
fn over_the_network_model_a_fifth_agent_joins_and_the_house_forms() {
    let (s, rows, stats) = run_async(&over_network(&with_events(PAPER, JOIN5), 0.0005));
    assert_eq!(rows[2999].2[4], vec![1.8, -1.2], "frozen at p0 before the join");
    assert_eq!(rows[3000].2[4], vec![1.8, -1.2], "its first step starts at p0");
    assert_ne!(rows[3001].2[4], rows[3000].2[4], "then it moves");
    let last = rows.last().unwrap();
    assert!(last.1.ade <= 0.01, "final ADE {}", last.1.ade);
    let sigma_star = s.timeline.as_ref().unwrap().epochs[1].sigma_star;
    assert!((last.1.sigma_min - sigma_star).abs() < 0.05, "σ_min {} against σ* {sigma_star}", last.1.sigma_min);
    assert!(stats.idle_samples[4] <= 10, "the joiner is not idle before its join: {:?}", stats.idle_samples);
}

/// The delay-robust variant (docs/realtime.md) takes events as the paper's
/// law does: its predictor keeps no per-neighbour history, and its gain
/// caps follow each step's neighbourhood. Over its scenario's 20 ms lossy
/// links the square loses agent 3 at t = 7.5 s and the triangle forms.
#[test]
fn the_delay_robust_variant_closes_ranks_over_20_ms_links() {
    const ROBUST: &str = include_str!("../../../../scenarios/paper-robust-realtime.toml");
    let text = with_events(ROBUST, "[[events]]\nstep = 1500\nkind = \"remove\"\nagent = 3\n");
    let (_, rows, _) = run_async(&text);
    let last = rows.last().unwrap();
    assert_eq!(last.1.edge_errors.len(), 3, "edges (1,2) (4,1) (2,4)");
    assert!(last.1.ade <= 0.1, "final ADE {} (the run without the event ends at 2.1e-2)", last.1.ade);
    assert!((last.1.sigma_min - 1.0).abs() < 0.1, "the triangle's σ_min {}, not the square's 0.77", last.1.sigma_min);
}
