//! `formation bench`: the lockstep step time of a distributed run next to a
//! plain Zenoh ping-pong round trip measured with the same transport settings
//! (reliable, `CongestionControl::Block`, express) between two processes.
//!
//! A lockstep step is three hops (plant → leader → agents → plant), so 1.5
//! round trips is the floor.

use crate::keys::{self, RunId};
use crate::session::ZenohOptions;
use std::sync::mpsc;
use std::time::{Duration, Instant};
use zenoh::pubsub::Publisher;
use zenoh::Wait;

mod runs;
pub use runs::{run, BenchRequest, LockstepRun, Measured};

/// Errors of the benchmark.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// Session problems.
    #[error(transparent)]
    Session(#[from] crate::session::SessionError),
    /// A Zenoh call failed.
    #[error(transparent)]
    Zenoh(#[from] crate::session::ZenohError),
    /// The echo side never answered.
    #[error("ping-pong: no pong within {0:?}")]
    NoPong(Duration),
    /// The tokio runtime of the timer benchmark did not start.
    #[error("tokio runtime: {0}")]
    Runtime(String),
    /// The request breaks a rule of the benchmark (the message says which).
    #[error("{0}")]
    Refused(String),
    /// A file or a child process.
    #[error("{what}: {cause}")]
    Io {
        /// What was being done.
        what: String,
        /// Cause (in the message, not a `source`: printed once).
        cause: std::io::Error,
    },
    /// A launch failed or left no account.
    #[error("{0}")]
    Failed(String),
    /// A launch's summary.json.
    #[error(transparent)]
    Output(#[from] crate::output::OutputError),
    /// The results as JSON.
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    /// A loopback endpoint.
    #[error(transparent)]
    Net(#[from] crate::net::NetError),
    /// The benchmark's run id.
    #[error(transparent)]
    RunId(#[from] crate::keys::RunIdError),
}

use crate::session::zerr;

/// Round-trip statistics in microseconds.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RoundTrip {
    /// Samples.
    pub samples: usize,
    /// Median.
    pub p50_us: f64,
    /// 99th percentile.
    pub p99_us: f64,
    /// Mean.
    pub mean_us: f64,
}

/// A publisher with the lockstep run's settings (opaque bytes).
fn run_settings_publisher(session: &zenoh::Session, key: String) -> Result<Publisher<'static>, BenchError> {
    Ok(crate::session::publisher(session, key, zenoh::bytes::Encoding::default())?)
}

/// The echo side: republishes every ping as a pong until `pings` were echoed
/// or `idle` passes without one.
pub fn pong(opts: &ZenohOptions, run: &RunId, idle: Duration) -> Result<u64, BenchError> {
    let session = opts.open()?;
    let publisher = run_settings_publisher(&session, keys::bench_pong(run))?;
    let (tx, rx) = mpsc::channel::<Vec<u8>>();
    let _sub = session
        .declare_subscriber(keys::bench_ping(run))
        .callback(move |s| {
            let _ = tx.send(s.payload().to_bytes().into_owned());
        })
        .wait()
        .map_err(zerr)?;
    let _token = session.liveliness().declare_token(keys::bench_alive(run)).wait().map_err(zerr)?;
    let mut echoed = 0;
    while let Ok(p) = rx.recv_timeout(idle) {
        publisher.put(p).wait().map_err(zerr)?;
        echoed += 1;
    }
    drop(_sub);
    let _ = session.close().wait();
    Ok(echoed)
}

/// The ping side: waits for the echo process's token, then measures
/// `iterations` round trips of a `size`-byte payload after `warmup` ones.
pub fn ping(
    opts: &ZenohOptions,
    run: &RunId,
    size: usize,
    warmup: usize,
    iterations: usize,
) -> Result<RoundTrip, BenchError> {
    let session = opts.open()?;
    let publisher = run_settings_publisher(&session, keys::bench_ping(run))?;
    let (tx, rx) = mpsc::channel::<()>();
    let _sub = session
        .declare_subscriber(keys::bench_pong(run))
        .callback(move |_| {
            let _ = tx.send(());
        })
        .wait()
        .map_err(zerr)?;
    // The echo side's token comes after its subscriber: once seen, pings arrive.
    let (ltx, lrx) = mpsc::channel::<()>();
    let _alive = session
        .liveliness()
        .declare_subscriber(keys::bench_alive(run))
        .history(true)
        .callback(move |_| {
            let _ = ltx.send(());
        })
        .wait()
        .map_err(zerr)?;
    let wait = Duration::from_secs(20);
    lrx.recv_timeout(wait).map_err(|_| BenchError::NoPong(wait))?;
    let payload = vec![0xA5u8; size];
    let timeout = Duration::from_secs(5);
    let mut samples = Vec::with_capacity(iterations);
    for i in 0..warmup + iterations {
        let start = Instant::now();
        publisher.put(payload.clone()).wait().map_err(zerr)?;
        rx.recv_timeout(timeout).map_err(|_| BenchError::NoPong(timeout))?;
        if i >= warmup {
            samples.push(start.elapsed().as_secs_f64() * 1e6);
        }
    }
    drop(_sub);
    let _ = session.close().wait();
    samples.sort_by(f64::total_cmp);
    let pick = |q: f64| samples[((samples.len() - 1) as f64 * q).round() as usize];
    Ok(RoundTrip {
        samples: samples.len(),
        p50_us: pick(0.5),
        p99_us: pick(0.99),
        mean_us: samples.iter().sum::<f64>() / samples.len() as f64,
    })
}

/// Up to this many agents the lockstep benchmark runs a polygon; above, a
/// grid (a regular polygon of a few hundred vertices is too close to
/// degenerate for the rigidity check: its σ_min falls under the resolution).
pub const POLYGON_MAX_AGENTS: usize = 100;

/// The lockstep benchmark's workload for `n` agents: [`polygon_scenario`]
/// up to [`POLYGON_MAX_AGENTS`], above it the most nearly square
/// `rows × cols = n` grid ([`formation_core::synthetic::grid`]); `None`
/// when `n` above the limit has no such grid (a prime, say).
pub fn lockstep_scenario(n: usize, horizon: f64) -> Option<String> {
    if n <= POLYGON_MAX_AGENTS {
        return Some(polygon_scenario(n, horizon));
    }
    let rows = (2..=n.isqrt()).rev().find(|r| n % r == 0)?;
    Some(formation_core::synthetic::grid(rows, n / rows, horizon))
}

/// Scenario text of `n` double integrators on a regular polygon (Henneberg
/// graph), leader on a line: the lockstep benchmark's workload.
pub fn polygon_scenario(n: usize, horizon: f64) -> String {
    let radius = 0.5 / (std::f64::consts::PI / n as f64).sin();
    let starts: Vec<[f64; 2]> = (0..n)
        .map(|i| {
            let th = 2.0 * std::f64::consts::PI * i as f64 / n as f64;
            [radius * th.cos() + 0.03 * (i as f64).sin(), radius * th.sin()]
        })
        .collect();
    let shape = format!("{{ kind = \"polygon\", n = {n}, side = 1.0 }}");
    formation_core::synthetic::double_integrators(&format!("bench-polygon-{n}"), &shape, &starts, horizon)
}

/// `polygon_scenario` at control period `period`, s, with the gain k_c
/// scaled by 1 ms / `period`: a real-time loop is one period slower than
/// lockstep's, and c_i ≥ (Γ/g̲)(1 + k_c/2Γ) sets its delay margin
/// (docs/realtime.md), so the gain that holds at 1 ms blows up at 5 ms.
pub fn polygon_scenario_at(n: usize, horizon: f64, period: f64) -> String {
    let text = polygon_scenario(n, horizon);
    let (line, gain) = ("control_period = 0.001", "k_c = 200.0");
    debug_assert_eq!(text.matches(line).count(), 1, "the synthetic scenario names its control period once");
    debug_assert_eq!(text.matches(gain).count(), 1, "and its k_c once");
    let k_c = 200.0 * (0.001 / period).min(1.0);
    text.replacen(line, &format!("control_period = {period:?}"), 1).replacen(gain, &format!("k_c = {k_c:?}"), 1)
}

/// A timer that wakes a thread once per control period.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TickTimer {
    /// A plain thread waiting on a channel (`mpsc::Receiver::recv_timeout`)
    /// until the tick, with Linux's default timer slack (50 µs).
    Thread,
    /// The same with the timer slack the real-time plant sets
    /// ([`crate::node::TICK_TIMER_SLACK`]): the plant's tick.
    ThreadLowSlack,
    /// `tokio::time::sleep_until` on a multi-thread tokio runtime (tokio's timer wheel).
    Tokio,
}

/// How late each of `ticks` ticks of `period` woke under `timer`, s: the
/// anchor of `bench --clock realtime`, measured in the same run. The
/// [`TickTimer::ThreadLowSlack`] thread is scheduled as `sched` says (the
/// plant's `--rt-priority` and `--cpu`, the memory left unlocked).
pub fn tick_lateness(
    timer: TickTimer,
    period: Duration,
    ticks: u32,
    sched: crate::node::TickThread,
) -> Result<Vec<f64>, BenchError> {
    let late = match timer {
        TickTimer::Thread | TickTimer::ThreadLowSlack => {
            let slack = if timer == TickTimer::Thread { 50_000 } else { crate::node::TICK_TIMER_SLACK };
            let sched = if timer == TickTimer::Thread { Default::default() } else { sched };
            std::thread::scope(|scope| {
                scope
                    .spawn(|| {
                        sched.apply_to_thread().map_err(BenchError::Refused)?;
                        crate::node::set_timer_slack(slack);
                        Ok::<_, BenchError>(thread_ticks(period, ticks))
                    })
                    .join()
                    .expect("the timer thread does not panic")
            })?
        }
        TickTimer::Tokio => {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .enable_time()
                .build()
                .map_err(|e| BenchError::Runtime(e.to_string()))?;
            rt.block_on(async move {
                let start = tokio::time::Instant::now();
                let mut late = Vec::with_capacity(ticks as usize);
                for k in 1..=ticks {
                    let due = start + period * k;
                    tokio::time::sleep_until(due).await;
                    late.push(tokio::time::Instant::now().duration_since(due).as_secs_f64());
                }
                late
            })
        }
    };
    Ok(late)
}

fn thread_ticks(period: Duration, ticks: u32) -> Vec<f64> {
    let (_tx, rx) = std::sync::mpsc::channel::<()>();
    let mut late = Vec::with_capacity(ticks as usize);
    let start = std::time::Instant::now();
    for k in 1..=ticks {
        let due = start + period * k;
        while let Some(left) = due.checked_duration_since(std::time::Instant::now()) {
            let _ = rx.recv_timeout(left);
        }
        late.push(std::time::Instant::now().duration_since(due).as_secs_f64());
    }
    late
}

#[cfg(test)]
mod tests {
    use super::*;
    use formation_core::scenario::Scenario;

    #[test]
    fn the_real_time_workload_has_its_period_and_scaled_gain() {
        let text = polygon_scenario_at(16, 0.5, 0.005);
        let s = Scenario::from_toml(&text, "bench").unwrap();
        assert_eq!(s.control_period(), 0.005);
        assert_eq!(s.raw.controller.k_c, 40.0, "k_c scaled by 1 ms / 5 ms");
        assert_eq!((s.agent_count(), s.steps), (16, 100));
        let one = Scenario::from_toml(&polygon_scenario_at(4, 0.1, 0.001), "bench").unwrap();
        assert_eq!(one.raw.controller.k_c, 200.0, "unchanged at 1 ms");
    }

    #[test]
    fn large_lockstep_workloads_are_valid_grids_and_primes_are_refused() {
        let s = Scenario::from_toml(&lockstep_scenario(1000, 0.01).unwrap(), "bench").unwrap();
        assert_eq!((s.agent_count(), s.raw.name.as_str()), (1000, "grid-25x40"));
        let s = Scenario::from_toml(&lockstep_scenario(64, 0.01).unwrap(), "bench").unwrap();
        assert_eq!((s.agent_count(), s.raw.name.as_str()), (64, "bench-polygon-64"));
        assert!(lockstep_scenario(101, 0.01).is_none(), "101 is prime: no grid");
    }
}
