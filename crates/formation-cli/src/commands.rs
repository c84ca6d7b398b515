//! The bodies of the commands that are not reports (those are in `report.rs`).

use crate::args::{
    AgentArgs, BenchArgs, ChildArgs, LaunchArgs, LeaderArgs, NetArgs, OnLoss, PlantArgs, Role, DEFAULT_REJOIN_TIMEOUT,
};
use anyhow::{Context, Result};
use formation_core::rigidity;
use formation_core::scenario::Scenario;
use formation_runtime::keys::RunId;
use formation_runtime::node::{self, NodeOptions, RestartOptions, SetupSource};
use formation_runtime::output;
use formation_runtime::session::ConfigFile;
use std::path::Path;
use std::time::Duration;

/// Reads and validates a scenario with its `--set` settings, optionally
/// overriding its horizon, and logs its warnings.
pub(crate) fn load(path: &Path, horizon: Option<f64>, set: &[String]) -> Result<Scenario> {
    let scenario = load_quiet(path, horizon, set)?;
    for w in scenario.warnings() {
        tracing::warn!("{}: {w}", path.display());
    }
    Ok(scenario)
}

fn load_quiet(path: &Path, horizon: Option<f64>, set: &[String]) -> Result<Scenario> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read scenario", path.display()))?;
    let file = path.display().to_string();
    Ok(formation_report::sim::load_scenario(&text, &file, horizon, set, "--horizon")?)
}

fn progress_bar(total: u64) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(total);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} steps ({per_sec}, eta {eta})",
        )
        .expect("static template"),
    );
    bar
}

/// The paper's Figures 2 to 4 of a finished run directory, unless `skip`.
pub(crate) fn figures(out: &Path, skip: bool) -> Result<()> {
    if skip {
        return Ok(());
    }
    let files = formation_report::plot_run_with(out, None, &formation_report::PlotOptions::default())
        .with_context(|| format!("{}: the run is recorded, but drawing its figures failed", out.display()))?;
    let names: Vec<String> = files.iter().filter_map(|f| f.file_name()).map(|n| n.to_string_lossy().into()).collect();
    println!(
        "figures: {} in {} (`formation compare` puts Method 2 beside it in fig4)",
        names.join(", "),
        out.display()
    );
    Ok(())
}

pub(crate) fn sim(
    path: &Path,
    out: &Path,
    horizon: Option<f64>,
    record: Option<&Path>,
    threads: usize,
    set: &[String],
) -> Result<()> {
    let scenario = load(path, horizon, set)?;
    tracing::info!(scenario = %scenario.raw.name, agents = scenario.agent_count(), steps = scenario.steps, threads, "sim: starting in-process run");
    let bar = progress_bar(scenario.steps);
    let mut progress = |k: u64| {
        if k % 256 == 0 {
            bar.set_position(k);
        }
    };
    let opts = formation_report::sim::SimOptions { record, threads };
    let outcome = formation_report::sim::run_sim(&scenario, out, &opts, &mut progress);
    bar.finish_and_clear();
    let formation_report::sim::SimOutcome { summary, rows, wall_seconds: wall, failure } = outcome?;
    let steps = summary.steps;
    println!(
        "{}: {} steps in {:.3} s ({:.0} steps/s), {} rows -> {}",
        scenario.raw.name,
        steps,
        wall,
        steps as f64 / wall.max(1e-12),
        rows,
        out.join(output::TIMESERIES_FILE).display()
    );
    println!(
        "final ADE {:.3e}, final |e_r| {:.3e}, sigma_min {:.4} (sigma* {}), mean ADE after {} s {:.3e}, max {:.3e}",
        summary.final_ade,
        summary.final_e_r,
        summary.final_sigma_min,
        summary.sigma_star.map_or("n/a".into(), |s| format!("{s:.4}")),
        summary.transient,
        summary.mean_ade_after_transient,
        summary.max_ade_after_transient
    );
    if let Some(f) = failure {
        anyhow::bail!("run stopped early: {f}");
    }
    Ok(())
}

pub(crate) fn check(path: &Path, set: &[String]) -> Result<()> {
    let s = load_quiet(path, None, set)?;
    for w in s.warnings() {
        println!("{}: warning: {w}", path.display());
    }
    println!(
        "{}: ok: {} agents in {}-D, {} edges, {} steps of {} s ({} s), run id {:?}",
        path.display(),
        s.agent_count(),
        s.dim(),
        s.graph.edge_count(),
        s.steps,
        s.control_period(),
        s.horizon(),
        s.run.as_str()
    );
    let (_, max_degree) = s.graph.max_degree();
    let gains = s.gains();
    let m = formation_core::delay_robust::predict_margin(&gains, s.control_period(), max_degree);
    let ms = |x: f64| format!("{:.3} ms", x * 1e3);
    println!(
        "{}: delay margin (linearised, g up to {}): the paper's law holds a loop delay below {} (fastest loop \
         {:.0} s^-1), about {} per link (state and control hops, one period of hold)",
        path.display(),
        m.g_upper,
        ms(m.paper_loop_delay),
        m.paper_gain,
        ms(m.paper_link_latency)
    );
    if let (Some(r), Some(d), Some(link)) = (&gains.robust, m.robust_full_gain_delay, m.robust_full_gain_link) {
        println!(
            "{}: [controller.robust] {}: the gains are bounded by the measured loop delay for a margin of {} \
             times it; the paper's gains are kept below a loop delay of {} (about {} per link), lowered as \
             1/delay above (docs/realtime.md: measured margins)",
            path.display(),
            r.design.name(),
            r.safety,
            ms(d),
            ms(link)
        );
    }
    if let Some(timeline) = &s.timeline {
        for e in &timeline.epochs[1..] {
            println!("{}: {}", path.display(), event_line(e, s.control_period()));
        }
    }
    if let Some(network) = &s.network {
        use formation_core::network::Link;
        let links: Vec<String> = Link::ALL
            .iter()
            .map(|&l| {
                let x = network.link(l);
                format!("{} {} s + U[0, {} s), loss {}", l.name(), x.latency(), x.jitter(), x.loss())
            })
            .collect();
        println!(
            "{}: network: {} (the model in `sim` and `sweep`; injected on the real links by `launch --clock realtime`, \
             which has no neighbour hop)",
            path.display(),
            links.join("; ")
        );
    }
    Ok(())
}

/// `check`'s line for the event that began epoch `e`: what it does, what
/// the repair adds, and the epoch's formation.
fn event_line(e: &formation_core::events::Epoch, dt: f64) -> String {
    use formation_core::events::EventKind;
    let Some(ev) = &e.event else {
        return String::new();
    };
    let pairs = |p: &[[u32; 2]]| {
        if p.is_empty() {
            "none".to_string()
        } else {
            p.iter().map(|[i, j]| format!("({i}, {j})")).collect::<Vec<_>>().join(" ")
        }
    };
    let what = match ev.kind {
        EventKind::Remove => format!(
            "remove agent {}: edges removed {}, repair adds {}{}",
            ev.agent.unwrap_or(0),
            pairs(&ev.edges_removed),
            pairs(&ev.edges_added),
            ev.tracking.map_or(String::new(), |t| format!(", agent {t} tracks the target"))
        ),
        EventKind::Join => format!(
            "agent {} joins at desired point {:?}: edges added {}",
            ev.agent.unwrap_or(0),
            ev.position.as_deref().unwrap_or_default(),
            pairs(&ev.edges_added)
        ),
        EventKind::Scale => format!("scale every desired distance by {}", ev.factor.unwrap_or(1.0)),
        EventKind::Shape => "new desired shape on the same edges".to_string(),
    };
    format!(
        "event at step {} (t = {:.3} s): {what}; then {} agents, {} edges, sigma* {:.4}",
        ev.step,
        ev.step as f64 * dt,
        e.present_count(),
        e.graph.edge_count(),
        e.sigma_star
    )
}

pub(crate) fn rigidity_cmd(path: &Path, json: bool, set: &[String]) -> Result<()> {
    let s = load(path, None, set)?;
    let Some(shape) = &s.shape else {
        anyhow::bail!("{}: formation.shape: a rigidity report needs the desired shape", path.display());
    };
    // The formation at step 0: the agents a `join` event adds come later.
    let (graph, shape) = match &s.timeline {
        Some(t) if s.agent_count() > s.raw.agents.len() => {
            formation_core::events::present_framework(&s.graph, &t.epochs[0].present, shape, s.dim())?
        }
        _ => (s.graph.clone(), shape.clone()),
    };
    let report = rigidity::rigidity_report(&graph, &shape, s.dim())?;
    // The largest neighbourhood sets the law's fastest loop (`check`'s
    // delay margin): a hub is what a sampled law cannot hold.
    let (hub, most) = graph.max_degree();
    let mean = 2.0 * graph.edge_count() as f64 / graph.n().max(1) as f64;
    if json {
        let mut v = serde_json::to_value(&report)?;
        if let Some(map) = v.as_object_mut() {
            map.insert("max_neighbours".into(), most.into());
            map.insert("max_neighbours_agent".into(), (hub + 1).into());
            map.insert("mean_neighbours".into(), mean.into());
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    let edges: Vec<String> = graph.edges().iter().map(|&(i, j)| format!("({},{})", i + 1, j + 1)).collect();
    println!("graph: {} agents, {} edges {}", report.n, report.edge_count, edges.join(" "));
    println!(
        "neighbours per agent: at most {most} (agent {}), mean {mean:.2} (the fastest loop `check` names grows with the most)",
        hub + 1
    );
    if let Some(r) = report.generically_rigid {
        println!("rigid (pebble game, generic 2-D):   {r}");
    }
    if let Some(m) = report.minimally_rigid {
        let rule = if report.dim == 2 { "|E| = 2N - 3" } else { "|E| = 3N - 6" };
        println!("minimally rigid ({rule}):     {m}");
    }
    println!(
        "infinitesimally rigid at the shape: {} (rank {} of {})",
        report.infinitesimally_rigid, report.rank, report.expected_rank
    );
    println!("sigma_min(R̄) = {:.6}  <= Theorem 1 bound sqrt 2 = {:.6}", report.sigma_min, report.theorem1_bound);
    println!(
        "sigma_max(R̄) = {:.6}  <= Gershgorin bound sqrt(2N - 2) = {:.6}",
        report.sigma_max, report.gershgorin_bound
    );
    Ok(())
}

/// `formation launch`: the scenario loaded here, the rules and the run in
/// `formation_runtime::launch`.
pub(crate) fn launch(a: &LaunchArgs) -> Result<()> {
    let scenario = load(&a.run.scenario, a.run.horizon, &a.run.set.set)?;
    let request = formation_runtime::launch::LaunchRequest {
        exe: std::env::current_exe().context("locating this binary")?,
        scenario: a.run.scenario.clone(),
        out: a.run.out.clone(),
        horizon: a.run.horizon,
        set: a.run.set.set.clone(),
        record: a.run.record.clone(),
        clock: a.clock.clock(),
        overrun_limit: a.clock.overrun_limit,
        tick: a.clock.tick(),
        net: a.net.flags(),
        zenoh_config_dir: a.zenoh_config_dir.clone(),
        startup_timeout: a.timeouts.startup_timeout,
        step_timeout: a.timeouts.step_timeout,
        agents_per_process: a.agents_per_process,
        restart: a.restart.then_some(a.rejoin_timeout.unwrap_or(DEFAULT_REJOIN_TIMEOUT)),
        continue_on_loss: match a.on_loss {
            OnLoss::Fail => false,
            OnLoss::Continue => true,
            OnLoss::Wait => anyhow::bail!(
                "--on-loss wait: a launch waits for a lost process with --restart, which also starts it again"
            ),
        },
    };
    let plan = request.plan(&scenario)?;
    let place = plan.endpoint.clone().unwrap_or_else(|| "the endpoints of its Zenoh configuration".into());
    println!("launch: run {:?} on {place}: plant, leader and {} agents", plan.run.as_str(), plan.agents);
    // What to watch it with, once started (again if a restart moved the run).
    let mut shown: Option<Option<String>> = None;
    let wall = formation_runtime::launch::run(&plan, &scenario, &mut |info| {
        if shown.as_ref() == Some(&info.endpoint) {
            return;
        }
        shown = Some(info.endpoint.clone());
        let c = &info.commands;
        println!("launch: {} (watch it with:)", info.out.join(formation_runtime::discovery::RUN_FILE).display());
        println!("  {}\n  {}\n  {}", c.tap, c.view, c.record);
        use std::io::Write;
        let _ = std::io::stdout().flush();
    })?;
    println!(
        "launch: {} done in {:.2} s -> {}",
        scenario.raw.name,
        wall.as_secs_f64(),
        a.run.out.join(output::TIMESERIES_FILE).display()
    );
    Ok(())
}

/// `formation view`: the live view of a run (or of a recording) in the
/// browser, or with `foxglove` over Foxglove's WebSocket protocol.
pub(crate) fn view(
    recording: Option<&Path>,
    speed: f64,
    scenario: Option<&Path>,
    set: &[String],
    foxglove: bool,
    port: Option<u16>,
    net: &crate::args::TapNetArgs,
) -> Result<()> {
    use formation_runtime::view::ViewGraph;
    let scenario = scenario.map(|p| load(p, None, set)).transpose()?;
    let recorded = recording.map(formation_runtime::view::recorded_run).transpose()?;
    let run = match (net.run()?, recorded, &scenario) {
        (Some(run), _, _) => run,
        (None, Some(run), _) => run,
        (None, None, Some(s)) => s.run.clone(),
        (None, None, None) => anyhow::bail!("--run: which run to view (or --scenario, whose run id is the default)"),
    };
    let graph = scenario.as_ref().map_or_else(ViewGraph::default, ViewGraph::of);
    // A recording is replayed onto a private loopback endpoint the view connects to.
    let zenoh = match recording {
        Some(file) => formation_runtime::view::play_recording(file, speed, &run)?,
        None => net.zenoh()?,
    };
    let ready = |url: &str| {
        if foxglove {
            println!("view: run {:?} for Foxglove (Open connection, Foxglove WebSocket) at {url}", run.as_str());
        } else {
            println!("view: run {:?} at {url}", run.as_str());
        }
        use std::io::Write;
        let _ = std::io::stdout().flush();
    };
    if foxglove {
        let port = port.unwrap_or(formation_runtime::foxglove::DEFAULT_PORT);
        formation_runtime::foxglove::serve(&zenoh, &run, graph, port, ready)?;
    } else {
        formation_runtime::view::serve(&zenoh, &run, graph, port.unwrap_or(8090), ready)?;
    }
    Ok(())
}

/// `formation certs`: a certificate set and the configurations of a secure deployment.
pub(crate) fn certs(out: &Path, agents: u32, router: &str, force: bool) -> Result<()> {
    let layout = formation_runtime::secure::Layout::new(out.to_path_buf(), router.to_owned(), agents)?;
    let files = layout.write(out, force)?;
    tracing::info!(files = files.len(), dir = %out.display(), "certificate set written");
    println!(
        "certs: {} files in {} (a CA, {} certificates and keys, router.json5 and one client configuration per process)",
        files.len(),
        out.display(),
        layout.identities().len() + 1
    );
    println!("  router:  zenohd -c {}", out.join("router.json5").display());
    println!("  plant:   formation plant SCENARIO --zenoh-config {}", out.join("plant.json5").display());
    println!("  agent i: formation agent --id I --run RUN --zenoh-config {}", out.join("agent-I.json5").display());
    Ok(())
}

pub(crate) fn bench_pong(net: &NetArgs, child: &ChildArgs) -> Result<()> {
    if child.exit_with_parent {
        formation_runtime::launch::exit_with_parent(Duration::ZERO);
    }
    let run = RunId::new(net.run.clone().unwrap_or_else(|| "bench".into())).context("--run")?;
    formation_runtime::bench::pong(&net.zenoh(Role::Other)?, &run, Duration::from_secs(5))?;
    Ok(())
}

/// A bench line's CPU steal, where the machine reports it.
fn steal_said(steal: Option<f64>) -> String {
    steal.map_or_else(String::new, |s| format!(", CPU steal {:.1} %", s * 100.0))
}

/// `formation bench`: the lockstep or the real-time benchmark
/// (`formation_runtime::bench::run`), each result printed as it comes.
pub(crate) fn bench_cmd(a: &BenchArgs) -> Result<()> {
    use formation_runtime::bench::{self, Measured};
    let request = bench::BenchRequest {
        exe: std::env::current_exe().context("locating this binary")?,
        agents: a.agents.clone(),
        steps: a.steps,
        clock: a.clock.into(),
        iterations: a.iterations,
        json: a.json.clone(),
        agents_per_process: a.agents_per_process,
        zenoh_config: a.zenoh_config.clone(),
        mode: a.mode,
        connect: a.connect.clone(),
        periods: a.periods.clone(),
        scenario: a.scenario.clone(),
        repeat: a.repeat,
        tick: formation_runtime::node::TickThread {
            rt_priority: a.rt_priority,
            cpu: a.cpu,
            spin: a.spin.map(std::time::Duration::from_micros),
        },
    };
    // Real time: how many launches exited 0, and how many next to a timer that held 98 %.
    let mut runs = (0u32, 0u32, 0u32, 0u32);
    bench::run(&request, &mut |measured| {
        match measured {
        Measured::PingPong { round_trip: rtt, router } => {
            let via = router.map_or_else(|| "peers".to_string(), |r| format!("clients of {r}"));
            println!(
                "zenoh ping-pong, 64 B, 2 processes ({via}): p50 {:.1} us, p99 {:.1} us, mean {:.1} us ({} samples)",
                rtt.p50_us, rtt.p99_us, rtt.mean_us, rtt.samples
            );
        }
        Measured::Lockstep(r) => println!(
            "lockstep N = {:>3}, {} per process: {:8.1} us per step = {:.2} round trips = {:.0} steps/s ({} steps)",
            r.agents, r.agents_per_process, r.step_us, r.round_trips, r.steps_per_second, r.steps,
        ),
        Measured::Timer { name, period, within_200us, lateness: q, steal } => println!(
            "timer {name:>6} at {:.3} ms: {:5.1} % of ticks within 200 us, lateness p50 {:.0} us, p99 {:.0} us, max {:.0} us{}",
            period * 1e3,
            within_200us * 100.0,
            q.p50.unwrap_or(f64::NAN) * 1e6,
            q.p99.unwrap_or(f64::NAN) * 1e6,
            q.max.unwrap_or(f64::NAN) * 1e6,
            steal_said(steal)
        ),
        Measured::Realtime { workload, agents: n, period, within_200us, timer_within_200us: anchor, realtime: rt, failure } => {
            let l = &rt.tick_lateness;
            runs.0 += 1;
            runs.1 += u32::from(failure.is_none());
            if anchor >= 0.98 {
                runs.2 += 1;
                runs.3 += u32::from(failure.is_none());
            }
            println!(
                "realtime {workload} N = {n:>3} at {:.3} ms: {:5.1} % of ticks within 200 us ({:+.2} points against the plant timer's {:.1} %), lateness p50 {:.0} us, p99 {:.0} us, max {:.0} us, {} of {} ticks overran a period{}{}",
                period * 1e3,
                within_200us * 100.0,
                (within_200us - anchor) * 100.0,
                anchor * 100.0,
                l.p50.unwrap_or(f64::NAN) * 1e6,
                l.p99.unwrap_or(f64::NAN) * 1e6,
                l.max.unwrap_or(f64::NAN) * 1e6,
                rt.ticks_overrun,
                rt.ticks,
                steal_said(rt.cpu_steal),
                failure.map_or_else(String::new, |f| format!(" (the run failed: {f})"))
            );
        }
    }
    })?;
    if runs.0 > 1 {
        println!(
            "realtime: {} of {} launches exited 0; next to a plant timer holding 98 % within 200 us: {} of {}",
            runs.1, runs.0, runs.3, runs.2
        );
    }
    Ok(())
}

/// `formation plant`.
pub(crate) fn plant(a: &PlantArgs) -> Result<()> {
    a.child.arm(Role::Plant);
    let s = load(&a.run.scenario, a.run.horizon, &a.run.set.set)?;
    let wait = a.on_loss == OnLoss::Wait;
    formation_runtime::launch::check_clock(&s, &a.run.scenario, a.clock.clock(), a.clock.overrun_limit, wait)?;
    formation_runtime::launch::check_tick(a.clock.clock(), &a.clock.tick())?;
    anyhow::ensure!(
        wait || a.rejoin_timeout.is_none(),
        "--rejoin-timeout applies with --on-loss wait: with --on-loss fail a death ends the run at once"
    );
    let rejoin = a.rejoin_timeout.unwrap_or(DEFAULT_REJOIN_TIMEOUT);
    let continue_on_loss = a.on_loss == OnLoss::Continue;
    formation_runtime::launch::check_continue(&s, &a.run.scenario, a.clock.clock(), continue_on_loss)?;
    let restart = RestartOptions {
        rejoin: wait.then(|| Duration::from_secs_f64(rejoin)),
        continue_on_loss,
        ..RestartOptions::default()
    };
    let opts = NodeOptions {
        clock: a.clock.clock(),
        overrun_limit: a.clock.overrun_limit.unwrap_or(output::DEFAULT_OVERRUN_LIMIT),
        tick: a.clock.tick(),
        ..a.net.node(Some(&s), Role::Plant, &a.timeouts, restart)?
    };
    node::run_plant(&s, &opts, &a.run.out, a.run.record.as_deref())?;
    Ok(())
}

/// `formation leader [SCENARIO]`.
pub(crate) fn leader(a: &LeaderArgs) -> Result<()> {
    a.child.arm(Role::Other);
    let s = a.scenario.as_deref().map(|p| load(p, a.horizon, &a.set)).transpose()?;
    let source = match &s {
        Some(s) => SetupSource::Local(s.leader_setup()),
        None => SetupSource::Plant,
    };
    let restart = RestartOptions { resume: a.resume, ..RestartOptions::default() };
    node::run_leader(&source, &a.net.node(s.as_ref(), Role::Other, &a.timeouts, restart)?)?;
    Ok(())
}

/// `formation agent [SCENARIO] --id I` or `--ids 1-16`.
pub(crate) fn agent(a: &AgentArgs) -> Result<()> {
    a.child.arm(Role::Other);
    if let Some(join) = &a.join {
        anyhow::ensure!(a.net.run.is_some(), "--join: which run to join (--run ID; its id is in run.json)");
        let event = formation_core::scenario::RawEvent::live_join(join).map_err(|e| anyhow::anyhow!("--join: {e}"))?;
        let opts = a.net.node(None, Role::Other, &a.timeouts, RestartOptions::default())?;
        let (id, _) = node::run_joining_agent(&event, &opts)?;
        tracing::info!(agent = id, "agent: done");
        return Ok(());
    }
    let ids: Vec<u32> = a.ids.clone().map_or_else(|| a.id.iter().copied().collect(), |l| l.0);
    let s = a.scenario.as_deref().map(|p| load(p, a.horizon, &a.set)).transpose()?;
    let mut hosted = Vec::new();
    for &id in &ids {
        anyhow::ensure!(id >= 1, "--id {id}: agent ids are 1-based");
        let source = match &s {
            Some(s) => {
                let setup = s
                    .agent_setup(id)
                    .with_context(|| format!("--id {id}: the scenario has agents 1..={}", s.agent_count()))?;
                SetupSource::Local(setup)
            }
            None => SetupSource::Plant,
        };
        hosted.push((id, source));
    }
    let restart =
        RestartOptions { checkpoint_dir: a.checkpoint_dir.clone(), resume: a.resume, ..RestartOptions::default() };
    node::run_agents(&hosted, &a.net.node(s.as_ref(), Role::Other, &a.timeouts, restart)?)?;
    Ok(())
}

/// `formation record --run ID --out FILE.mcap`.
pub(crate) fn record(a: &crate::args::RecordArgs) -> Result<()> {
    let run = a.net.run()?.context("--run: record needs the id of the run to record")?;
    let mut zenoh = a.net.zenoh()?;
    let file_endpoints = zenoh.base.as_ref().and_then(ConfigFile::endpoints).is_some();
    if !a.listen.is_empty() && a.net.endpoint.is_none() && a.net.connect.is_empty() && !file_endpoints {
        // Only listening: the run connects to the recorder, not the default endpoint.
        zenoh.connect.clear();
    }
    zenoh.listen.extend(a.listen.iter().cloned());
    let stats = formation_runtime::record::record(&zenoh, &run, &a.out, a.net.connect_wait())?;
    println!(
        "record: run {:?}: {} messages -> {} ({} states, {} controls, {} broadcasts, {} status, {} catch-ups, \
         {} liveliness events; {} malformed and {} foreign dropped)",
        run.as_str(),
        stats.messages,
        a.out.display(),
        stats.states,
        stats.controls,
        stats.broadcasts,
        stats.status,
        stats.catch_ups,
        stats.alive,
        stats.malformed,
        stats.foreign
    );
    Ok(())
}

/// `formation delay-proxy --listen A --connect B --delay S`: runs until
/// Ctrl-C or SIGTERM; prints its address first (one line), its counters last.
pub(crate) fn delay_proxy(a: &crate::args::DelayProxyArgs) -> Result<()> {
    use formation_runtime::proxy::Transport;
    use std::io::Write;
    let transport = if a.udp { Transport::Udp } else { Transport::Tcp };
    let config = formation_runtime::proxy::ProxyConfig {
        transport,
        listen: a.listen.clone(),
        connect: a.connect.clone(),
        delay: a.delay,
        jitter: a.jitter,
        seed: a.seed,
    };
    let what = if a.udp { "UDP datagrams " } else { "" };
    let stats = formation_runtime::proxy::run_until_interrupted(&config, |addr| {
        println!(
            "delay-proxy: listening on {addr}, forwarding {what}to {} with delay {} s, jitter {} s",
            a.connect, a.delay, a.jitter
        );
        let _ = std::io::stdout().flush();
    })?;
    match transport {
        Transport::Tcp => println!(
            "delay-proxy: {} connections ({} upstream failures); up {} bytes in {} chunks, down {} bytes in {} chunks",
            stats.connections,
            stats.upstream_failures,
            stats.up.bytes,
            stats.up.chunks,
            stats.down.bytes,
            stats.down.chunks
        ),
        Transport::Udp => println!(
            "delay-proxy: {} connections ({} upstream failures); up {} bytes in {} datagrams, down {} bytes in {} \
             datagrams; {} datagrams dropped",
            stats.connections,
            stats.upstream_failures,
            stats.up.bytes,
            stats.up.chunks,
            stats.down.bytes,
            stats.down.chunks,
            stats.dropped
        ),
    }
    Ok(())
}

/// `formation replay FILE.mcap [--speed X] [--run NEW_ID]`.
pub(crate) fn replay(a: &crate::args::ReplayArgs) -> Result<()> {
    let run = a.net.run.clone().map(RunId::new).transpose().context("--run")?;
    let options = formation_runtime::record::ReplayOptions {
        speed: a.speed,
        run,
        wait_subscriber: Duration::from_secs_f64(a.wait_subscriber),
    };
    let stats = formation_runtime::record::replay(&a.net.zenoh(Role::Plant)?, &a.file, &options)?;
    println!(
        "replay: {}: {} messages, {} liveliness tokens declared, {} undeclared{}",
        a.file.display(),
        stats.puts,
        stats.tokens_declared,
        stats.tokens_undeclared,
        if stats.interrupted { " (interrupted)" } else { "" }
    );
    Ok(())
}
