//! The paper run across two network namespaces joined by a veth pair (two
//! "sites", `support::netns::TwoSites`): the plant and the leader in A, the
//! agents in B, a real `zenohd` in each, every process a client of its own
//! site's router, router B connected to router A over the veth. The link
//! between the sites is made bad on purpose (packet loss with iptables, delay
//! with `formation delay-proxy`); lockstep makes the result independent of
//! it: byte-identical to `formation sim`.
//!
//! Needs root, `ip`, `iptables` and zenohd: elsewhere these tests print
//! `SKIPPED` and pass; `.ci/run` sets `FORMATION_REQUIRE_NETNS=1` and
//! `FORMATION_REQUIRE_ZENOHD=1`, and then they fail instead.

use crate::distributed::sim;
use crate::realtime;
use crate::support::netns::{DelayOptions, Site, SiteOptions, TwoSites};
use crate::support::{self, assert_same_bytes, Proc};
use std::path::Path;
use std::time::Duration;

/// Horizon of the runs, seconds (501 control steps of 1 ms).
const HORIZON: &str = "0.5";

/// The paper scenario with the plant and the leader in site A and the four
/// agents in site B; waits for all of them, checks they succeeded and that
/// the timeseries equals `formation sim`'s. Returns the plant's summary.
fn paper_run_across_sites(sites: &TwoSites, tag: &str, dir: &Path) -> serde_json::Value {
    let scen = support::scenario("paper-example2");
    let run = support::unique_run(tag);
    let (d1, d2) = (dir.join("sites"), dir.join("sim"));
    let plant = sites.formation(Site::A, args!["plant", &scen, "--out", &d1, "--horizon", HORIZON, "--run", &run], dir);
    let mut others = vec![sites.formation(Site::A, args!["leader", "--run", &run], dir)];
    for i in 1..=4 {
        others.push(sites.formation(Site::B, args!["agent", "--id", i.to_string(), "--run", &run], dir));
    }
    sim(&scen, &d2, HORIZON, dir);
    let o = plant.finish(Duration::from_secs(120));
    if !o.status.success() {
        panic!(
            "the plant in site A failed: {}\n--- stderr ---\n{}\n{}",
            o.status,
            support::tail(&o.stderr, 6000),
            sites.router_logs()
        );
    }
    for p in others {
        finish_ok(p, "a leader or agent across the sites");
    }
    assert_same_bytes(&d1.join("timeseries.csv"), &d2.join("timeseries.csv"));
    support::read_json(&d1.join("summary.json"))
}

fn finish_ok(p: Proc, what: &str) {
    p.finish(Duration::from_secs(30)).assert_success(what);
}

/// 5% of the packets arriving in B over the veth are dropped (iptables on
/// B's INPUT): router A's messages to the agents, and the TCP ACKs of the
/// agents' controls. TCP retransmits them; the run is byte-identical to sim,
/// and the rule did drop packets.
#[test]
fn lockstep_across_namespaces_with_packet_loss_matches_sim() {
    let dir = support::tempdir();
    let options = SiteOptions { loss_b: Some(0.05), ..SiteOptions::default() };
    let Some(sites) = TwoSites::start(&options, dir.path()) else { return };
    // The routers' own handshake may have lost packets already: count the run's.
    let before = sites.dropped_packets(Site::B);
    let summary = paper_run_across_sites(&sites, "netns-loss", dir.path());
    let dropped = sites.dropped_packets(Site::B) - before;
    // About 1 500 packets reach B during the run: 0 drops at 5% is e^-75 unlikely.
    assert!(dropped > 0, "the 5% loss rule on B's veth dropped no packet of the run");
    let wall = &summary["performance"]["wall_seconds"];
    eprintln!(
        "loss: iptables dropped {dropped} packets arriving in B (and {before} before the run); stepping {wall} s"
    );
}

/// Router B reaches router A only through `formation delay-proxy` in B,
/// 2 ms each way. The run is byte-identical to sim, the proxy carried the
/// traffic both ways, and (each of the 501 lockstep steps crossing the
/// proxy at least once each way) the stepping took at least 501 · 4 ms.
#[test]
fn lockstep_across_namespaces_through_a_delay_proxy_matches_sim() {
    let dir = support::tempdir();
    let delay = 0.002;
    let options = SiteOptions { delay: Some(DelayOptions { delay, jitter: 0.0, seed: 1 }), ..SiteOptions::default() };
    let Some(mut sites) = TwoSites::start(&options, dir.path()) else { return };
    let summary = paper_run_across_sites(&sites, "netns-delay", dir.path());
    let (out, report) = sites.stop_proxy();
    assert!(report.connections >= 1, "router B never connected through the proxy:\n{}", out.stdout);
    assert!(report.up_bytes > 0 && report.down_bytes > 0, "the proxy carried no traffic: {report:?}");
    let steps = summary["metrics"]["steps"].as_f64().expect("metrics.steps");
    let wall = summary["performance"]["wall_seconds"].as_f64().expect("performance.wall_seconds");
    // A lower bound the injected delay causes, not a timing target.
    assert!(wall >= (steps - 1.0) * 2.0 * delay, "{steps} steps in {wall} s: faster than the proxy's delay allows");
    eprintln!("delay: {steps} steps in {wall:.2} s through the proxy; {report:?}");
}

/// A run across the sites in real time (`--clock realtime`): the plant
/// waits for no one, so the bad link shows in the run's account instead of
/// in its wall time. The real-time tests' scenario (`realtime::SCENARIO`,
/// Δ = 5 ms, a model delay margin of `realtime::MODEL_MARGIN` per link), for
/// `horizon` seconds, `ticks` ticks; a slipped tick is counted, not failed
/// (`--overrun-limit 1`): these tests check the links, not the machine's
/// timing. Returns the plant's summary.
fn realtime_run_across_sites(
    sites: &TwoSites,
    tag: &str,
    dir: &Path,
    horizon: &str,
    ticks: usize,
) -> serde_json::Value {
    realtime_scenario_across_sites(&realtime::scenario(), &[], sites, tag, dir, horizon, ticks)
}

/// [`realtime_run_across_sites`] of scenario `scen`, with plant flags `extra`.
fn realtime_scenario_across_sites(
    scen: &Path,
    extra: &[&str],
    sites: &TwoSites,
    tag: &str,
    dir: &Path,
    horizon: &str,
    ticks: usize,
) -> serde_json::Value {
    let run = support::unique_run(tag);
    let out = dir.join("sites");
    let mut args = args![
        "plant",
        scen,
        "--out",
        &out,
        "--horizon",
        horizon,
        "--run",
        &run,
        "--clock",
        "realtime",
        "--overrun-limit",
        "1"
    ];
    args.extend(extra.iter().map(Into::into));
    let plant = sites.formation(Site::A, args, dir);
    // Started by hand, the leader and agents do not know the clock before
    // Zenoh starts: Zenoh's own pools, as a real-time launch gives them.
    let mut others = vec![sites.formation_realtime(Site::A, args!["leader", "--run", &run], dir)];
    for i in 1..=4 {
        others.push(sites.formation_realtime(Site::B, args!["agent", "--id", i.to_string(), "--run", &run], dir));
    }
    let o = plant.finish(Duration::from_secs(120));
    if !o.status.success() {
        panic!(
            "the real-time plant in site A failed: {}\n--- stderr ---\n{}\n{}",
            o.status,
            support::tail(&o.stderr, 6000),
            sites.router_logs()
        );
    }
    for p in others {
        finish_ok(p, "a leader or agent across the sites, in real time");
    }
    let rows = support::read_csv(&out.join("timeseries.csv")).rows.len();
    assert_eq!(rows, ticks, "every tick recorded");
    support::read_json(&out.join("summary.json"))
}

fn p50(summary: &serde_json::Value, input: &str) -> f64 {
    summary["realtime"]["input_age"][input]["p50"].as_f64().unwrap_or_else(|| panic!("no {input} age: {summary}"))
}

/// Real time through a delay proxy between the sites holding every chunk
/// half a period (`realtime::INJECTED`, 2.5 ms; a twentieth of the
/// scenario's model margin): every input crossing the link (states A → B,
/// broadcasts A → B, controls B → A) is at least that old when it is used,
/// and a state's control, having crossed it twice, misses the next tick.
#[test]
fn realtime_across_namespaces_through_a_delay_proxy_shows_the_delay_in_the_input_ages() {
    let dir = support::tempdir();
    let delay = realtime::INJECTED;
    let options = SiteOptions { delay: Some(DelayOptions { delay, jitter: 0.0, seed: 1 }), ..SiteOptions::default() };
    let Some(mut sites) = TwoSites::start(&options, dir.path()) else { return };
    let summary =
        realtime_run_across_sites(&sites, "netns-rt-delay", dir.path(), realtime::HORIZON, realtime::TICKS as usize);
    let (_, report) = sites.stop_proxy();
    assert!(report.up_bytes > 0 && report.down_bytes > 0, "the proxy carried no traffic: {report:?}");
    for input in ["states", "broadcast", "control"] {
        assert!(p50(&summary, input) >= delay, "{input}: the link holds inputs {delay} s: {}", summary["realtime"]);
    }
    let rt = &summary["realtime"];
    eprintln!("real time through a {delay} s proxy: {}", rt["input_age"]);
    // State to control back at the plant crosses the proxy twice: ≥ 2 periods of loop.
    assert!(rt["loop_periods"]["p50"].as_f64().unwrap() >= 2.0, "{rt}");
}

/// Real time with 1 % of the packets arriving in B dropped: TCP resends
/// them, so no message is lost and none of it is taken for a forgery; the
/// run goes to the end, and what came late is in its account, which adds
/// up. (Whether a resent packet costs a tick is the machine's timing: at a
/// 5 ms period, TCP's recovery on a sub-millisecond round trip usually lands
/// within the period, and some runs miss no control at all; at 5 % loss the
/// retransmission stalls held controls long enough for the paper formation,
/// with its 2 ms margin, to diverge within half a second: docs/realtime.md.)
/// 2 s, 401 ticks: about 1 400 packets reach B, so a run without a drop is
/// e^-14 unlikely.
#[test]
fn realtime_across_namespaces_with_packet_loss_counts_what_came_late() {
    const LOSS: f64 = 0.01;
    const TICKS: u64 = 401;
    let dir = support::tempdir();
    let options = SiteOptions { loss_b: Some(LOSS), ..SiteOptions::default() };
    let Some(sites) = TwoSites::start(&options, dir.path()) else { return };
    let before = sites.dropped_packets(Site::B);
    let summary = realtime_run_across_sites(&sites, "netns-rt-loss", dir.path(), "2.0", TICKS as usize);
    let dropped = sites.dropped_packets(Site::B) - before;
    assert!(dropped > 0, "the 1% loss rule on B's veth dropped no packet of the run");
    let rt = &summary["realtime"];
    let count = |v: &serde_json::Value| v.as_u64().unwrap_or_else(|| panic!("not a count: {v}"));
    let per_agent = |key: &str| -> Vec<u64> { rt[key].as_array().unwrap().iter().map(count).collect() };
    let (missed, zero) = (per_agent("controls_missed"), per_agent("zero_control"));
    assert_eq!((missed.len(), zero.len()), (4, 4), "{rt}");
    for (m, z) in missed.iter().zip(&zero) {
        // Every tick either held u = 0 (before the first control), applied
        // a newer control, or is counted as missed.
        assert!(m + z <= TICKS && *z < TICKS, "missed {m} and u = 0 {z} of {TICKS} ticks: {rt}");
    }
    // Every control that took effect is in the loop count (an agent-tick each).
    let applied: u64 = zero.iter().map(|z| TICKS - z).sum();
    assert!(count(&rt["loop_periods"]["count"]) <= applied, "{rt}");
    let drops = &summary["dropped_messages"];
    for forged in ["wrong_step", "conflicting", "impostor", "mismatched_id", "wrong_sender"] {
        assert_eq!(drops[forged], 0, "{forged}: {drops}");
    }
    assert_eq!(summary["integrity"]["status"], "clean", "{summary}");
    let missed: u64 = missed.iter().sum();
    eprintln!("real time, {dropped} packets dropped: {missed} ticks without a new control; ages {}", rt["input_age"]);
}

/// The delay of the proxies in the robust variant's tests, each way.
const ROBUST_DELAY: f64 = 0.02;

/// The delay-robust variant's scenario (`scenarios/paper-robust-realtime.toml`,
/// its own injected `[network]` set to ideal links: the delay is the
/// proxy's) across the sites for 3 s (601 ticks); the plant's summary.
fn robust_run_across_sites(sites: &TwoSites, tag: &str, dir: &Path) -> serde_json::Value {
    let ideal = ["--set", "network.latency=0", "--set", "network.jitter=0", "--set", "network.loss=0"];
    let scen = support::scenario("paper-robust-realtime");
    realtime_scenario_across_sites(&scen, &ideal, sites, tag, dir, "3", 601)
}

/// The delay-robust variant across the sites through a 20 ms delay proxy
/// (every chunk between the routers held 20 ms each way): the paper's
/// Example 2 at Δ = 5 ms goes to the end and holds its formation. Measured:
/// max ADE after the transient 0.014–0.027 m in 5 runs, a quarter of the
/// bound. With 1 % of B's packets dropped as well it is not a test over
/// TCP alone: 11 of 13 runs stayed below 0.05 m, one reached 0.09 m and one
/// diverged (docs/realtime.md); see the next test for a UDP link.
#[test]
fn realtime_with_the_delay_robust_variant_holds_across_namespaces_through_a_20_ms_proxy() {
    let dir = support::tempdir();
    let options = SiteOptions {
        delay: Some(DelayOptions { delay: ROBUST_DELAY, jitter: 0.0, seed: 1 }),
        ..SiteOptions::default()
    };
    let Some(mut sites) = TwoSites::start(&options, dir.path()) else { return };
    let summary = robust_run_across_sites(&sites, "netns-robust", dir.path());
    let (_, report) = sites.stop_proxy();
    assert!(report.up_bytes > 0 && report.down_bytes > 0, "the proxy carried no traffic: {report:?}");
    assert!(p50(&summary, "states") >= ROBUST_DELAY, "{}", summary["realtime"]);
    let m = &summary["metrics"];
    let worst = m["max_ade_after_transient"].as_f64().unwrap_or(f64::INFINITY);
    eprintln!(
        "robust across the sites: max ADE after the transient {worst} m; ages {}",
        summary["realtime"]["input_age"]
    );
    assert!(worst <= 0.1, "the formation must hold through the 20 ms proxy: {m}");
}

/// As the test before, with 1 % of the packets arriving in B dropped
/// (iptables) and the routers joined by a UDP link besides the TCP one,
/// each through its own 20 ms proxy: the real-time data is best-effort, so
/// Zenoh sends it on the UDP link, where a dropped packet loses one batch
/// of messages instead of stalling every message behind it as TCP does;
/// declarations and queries stay on TCP, which resends them. Measured: 14
/// runs at max ADE after the transient 8.1e-3–1.07e-2 m (the model at
/// 20 ms and 1 %: 8.1e-3–9.4e-3 m), own-state ages at most 31 ms
/// (docs/realtime.md); the bound is nine times the worst.
#[test]
fn realtime_with_the_delay_robust_variant_holds_across_namespaces_with_1_percent_loss_on_a_udp_link() {
    const LOSS: f64 = 0.01;
    let dir = support::tempdir();
    let options = SiteOptions {
        loss_b: Some(LOSS),
        delay: Some(DelayOptions { delay: ROBUST_DELAY, jitter: 0.0, seed: 1 }),
        udp: true,
        ..SiteOptions::default()
    };
    let Some(mut sites) = TwoSites::start(&options, dir.path()) else { return };
    let before = sites.dropped_packets(Site::B);
    let summary = robust_run_across_sites(&sites, "netns-robust-udp", dir.path());
    let dropped = sites.dropped_packets(Site::B) - before;
    let (_, tcp) = sites.stop_proxy();
    let (_, udp) = sites.stop_udp_proxy();
    let rt = &summary["realtime"];
    let m = &summary["metrics"];
    let worst = m["max_ade_after_transient"].as_f64().unwrap_or(f64::INFINITY);
    eprintln!(
        "robust across the sites, UDP link, {dropped} packets dropped: max ADE after the transient {worst} m; \
         tcp {tcp:?}, udp {udp:?}; ticks late {} overrun {}, controls missed {}; ages {}",
        rt["ticks_late"], rt["ticks_overrun"], rt["controls_missed"], rt["input_age"]
    );
    assert!(dropped > 0, "the 1% loss rule on B's veth dropped no packet of the run");
    // The data took the UDP link: the agents' controls (B → A) and the
    // states and broadcasts (A → B) are most of the bytes.
    assert!(udp.up_bytes > tcp.up_bytes && udp.down_bytes > tcp.down_bytes, "tcp {tcp:?}, udp {udp:?}");
    assert!(p50(&summary, "states") >= ROBUST_DELAY, "{rt}");
    assert!(worst <= 0.1, "the formation must hold with 1 % loss on the UDP link: {m}");
}
