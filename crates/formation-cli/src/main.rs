//! `formation`: run, inspect and distribute neuro-adaptive formation control.
//!
//! Thin by design: every command parses its flags, loads the scenario and calls
//! into `formation-core` (math) or `formation-runtime` (processes, files).

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use formation_core::engine::Engine;
use formation_core::rigidity;
use formation_core::scenario::Scenario;
use formation_runtime::keys::RunId;
use formation_runtime::node::{self, NodeOptions};
use formation_runtime::output::{self, RunRecorder, SummaryFile};
use formation_runtime::session::ZenohOptions;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

mod report;

#[derive(Parser, Debug)]
#[command(
    name = "formation",
    version,
    about = "Neuro-adaptive distance-based formation control with state delay, in one process or over Zenoh"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run a scenario in one process; write timeseries.csv, summary.json and fig2-4.png.
    Sim {
        /// Scenario file (TOML).
        scenario: PathBuf,
        /// Output directory.
        #[arg(long, default_value = "results")]
        out: PathBuf,
        /// Override the horizon in seconds.
        #[arg(long, allow_negative_numbers = true)]
        horizon: Option<f64>,
        /// Do not draw fig2.png, fig3.png and fig4.png after the run.
        #[arg(long)]
        no_plot: bool,
    },
    /// Validate a scenario and print what it describes.
    Check {
        /// Scenario file (TOML).
        scenario: PathBuf,
    },
    /// Rigidity report of the scenario's graph at the desired shape.
    Rigidity {
        /// Scenario file (TOML).
        scenario: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// The main job: plant, leader and N agents as separate processes over Zenoh;
    /// writes the same files as `sim`.
    Launch {
        /// Scenario file (TOML).
        scenario: PathBuf,
        /// Output directory.
        #[arg(long, default_value = "results")]
        out: PathBuf,
        /// Override the horizon in seconds.
        #[arg(long, allow_negative_numbers = true)]
        horizon: Option<f64>,
        /// Do not draw fig2.png, fig3.png and fig4.png after the run.
        #[arg(long)]
        no_plot: bool,
        #[command(flatten)]
        net: NetArgs,
    },
    /// The plant process: owns simulated time, integrates eq. (1), records the run.
    Plant {
        /// Scenario file (TOML).
        scenario: PathBuf,
        /// Output directory.
        #[arg(long, default_value = "results")]
        out: PathBuf,
        /// Override the horizon in seconds.
        #[arg(long, allow_negative_numbers = true)]
        horizon: Option<f64>,
        #[command(flatten)]
        net: NetArgs,
    },
    /// The leader process: publishes the Assumption 5 broadcast (e_r, e_r', v_r).
    Leader {
        /// Scenario file (TOML).
        scenario: PathBuf,
        /// Override the horizon in seconds.
        #[arg(long, allow_negative_numbers = true)]
        horizon: Option<f64>,
        #[command(flatten)]
        net: NetArgs,
    },
    /// One agent process: agent I's controller and NN weight tuner.
    Agent {
        /// Scenario file (TOML).
        scenario: PathBuf,
        /// Agent id, 1-based.
        #[arg(long)]
        id: u32,
        /// Override the horizon in seconds.
        #[arg(long, allow_negative_numbers = true)]
        horizon: Option<f64>,
        #[command(flatten)]
        net: NetArgs,
    },
    /// Print every message under KEYEXPR decoded, one JSON object a line.
    Tap {
        /// Key expression to subscribe to (default: `formation/<run>/**` with
        /// --run, else `formation/**`).
        keyexpr: Option<String>,
        /// Print per-key message rates each second instead of messages.
        #[arg(long)]
        hz: bool,
        /// Stop after this many data messages (0 = never; liveliness lines do not count).
        #[arg(long, default_value_t = 0)]
        count: u64,
        /// Stop after this many seconds (0 = never).
        #[arg(long, default_value_t = 0.0, value_parser = seconds, allow_negative_numbers = true)]
        duration: f64,
        #[command(flatten)]
        net: TapNetArgs,
    },
    /// Draw fig2.png, fig3.png and fig4.png of a run directory (sim, launch or compare).
    Plot(report::PlotArgs),
    /// Method 1 against Method 2 and ablations of Method 1: comparison.csv/.md, a run dir per row, figures.
    Compare(report::CompareArgs),
    /// Seeded robustness sweep over initial conditions, delays and model parameters: sweep.csv, sweep.png.
    Sweep(report::SweepArgs),
    /// Lockstep step time of distributed runs next to a Zenoh ping-pong round trip.
    Bench {
        /// Agent counts to measure.
        #[arg(long, value_delimiter = ',', default_value = "4,16")]
        agents: Vec<usize>,
        /// Control steps per lockstep run.
        #[arg(long, default_value_t = 2000)]
        steps: u64,
        /// Ping-pong round trips to time (after 200 warm-up ones).
        #[arg(long, default_value_t = 2000)]
        iterations: usize,
        /// Write the results as JSON here too.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Echo side of the ping-pong benchmark (started by `bench`).
    #[command(hide = true)]
    BenchPong {
        #[command(flatten)]
        net: NetArgs,
    },
    /// List live processes (liveliness tokens) and the keys seen for a while.
    Topics {
        /// How long to listen, seconds.
        #[arg(long, default_value_t = 1.0, value_parser = seconds, allow_negative_numbers = true)]
        duration: f64,
        #[command(flatten)]
        net: TapNetArgs,
    },
}

/// How a process of a run reaches the others.
#[derive(clap::Args, Debug, Clone)]
struct NetArgs {
    /// Run id (default: the scenario's `run`, else its `name`).
    #[arg(long)]
    run: Option<String>,
    /// The run's rendezvous endpoint: the plant listens here, the others connect
    /// here (peer mode). `launch` picks a free loopback port when not given.
    #[arg(long)]
    endpoint: Option<String>,
    /// Further endpoints to connect to (a zenohd router in client mode).
    #[arg(long)]
    connect: Vec<String>,
    /// Endpoints this process listens on (peers other than the plant default to tcp/127.0.0.1:0).
    #[arg(long)]
    listen: Vec<String>,
    /// Zenoh mode: peer (default, no router) or client (through zenohd).
    #[arg(long, default_value = "peer")]
    mode: Mode,
    /// Seconds the startup barrier waits for the other processes.
    #[arg(long, default_value_t = 30.0, value_parser = positive_seconds, allow_negative_numbers = true)]
    startup_timeout: f64,
    /// Seconds the plant waits for one step's messages (leader and agents
    /// give up on a silent plant after twice this).
    #[arg(long, default_value_t = 10.0, value_parser = positive_seconds, allow_negative_numbers = true)]
    step_timeout: f64,
    /// Exit when stdin closes (set by `launch` on its children).
    #[arg(long, hide = true)]
    exit_with_parent: bool,
}

/// Connection flags of the inspection commands.
#[derive(clap::Args, Debug, Clone)]
struct TapNetArgs {
    /// Only this run's keys.
    #[arg(long)]
    run: Option<String>,
    /// The run's endpoint (what `launch` printed, or the plant's --endpoint);
    /// default tcp/127.0.0.1:7447 when neither this nor --connect is given.
    #[arg(long)]
    endpoint: Option<String>,
    /// Further endpoints to connect to (e.g. a zenohd router).
    #[arg(long)]
    connect: Vec<String>,
    /// Zenoh mode.
    #[arg(long, default_value = "peer")]
    mode: Mode,
}

const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// Longest timeout or duration accepted, in seconds (about 31 years): keeps
/// `Duration::from_secs_f64` far from overflow.
const MAX_SECONDS: f64 = 1e9;

/// Clap parser for a timeout: a positive, finite number of seconds.
fn positive_seconds(text: &str) -> Result<f64, String> {
    parse_seconds(text, false)
}

/// Clap parser for a duration that may be zero.
fn seconds(text: &str) -> Result<f64, String> {
    parse_seconds(text, true)
}

fn parse_seconds(text: &str, zero_ok: bool) -> Result<f64, String> {
    let v: f64 = text.parse().map_err(|_| format!("{text:?} is not a number of seconds"))?;
    let low_ok = if zero_ok { v >= 0.0 } else { v > 0.0 };
    if v.is_finite() && low_ok && v <= MAX_SECONDS {
        Ok(v)
    } else if zero_ok {
        Err(format!("{text} must be between 0 and {MAX_SECONDS:e} seconds"))
    } else {
        Err(format!("{text} must be a positive number of seconds, at most {MAX_SECONDS:e}"))
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Mode {
    Peer,
    Client,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    Plant,
    Other,
}

impl NetArgs {
    fn endpoint(&self) -> String {
        self.endpoint.clone().unwrap_or_else(|| DEFAULT_ENDPOINT.to_string())
    }

    fn zenoh(&self, role: Role) -> ZenohOptions {
        match self.mode {
            Mode::Client => {
                let mut connect = self.connect.clone();
                if connect.is_empty() {
                    connect.push(self.endpoint());
                }
                ZenohOptions::client(connect)
            }
            Mode::Peer => {
                let (mut listen, mut connect) = (self.listen.clone(), self.connect.clone());
                match role {
                    Role::Plant => {
                        if listen.is_empty() {
                            listen.push(self.endpoint());
                        }
                    }
                    Role::Other => {
                        if listen.is_empty() {
                            listen.push("tcp/127.0.0.1:0".to_string());
                        }
                        connect.insert(0, self.endpoint());
                    }
                }
                ZenohOptions::peer(listen, connect)
            }
        }
    }

    fn node(&self, scenario: &Scenario, role: Role) -> Result<NodeOptions> {
        if self.exit_with_parent {
            let grace = if role == Role::Plant { Duration::from_secs(5) } else { Duration::ZERO };
            formation_runtime::launch::exit_with_parent(grace);
        }
        let run = self.run.clone().unwrap_or_else(|| scenario.run.clone());
        Ok(NodeOptions {
            zenoh: self.zenoh(role),
            run: RunId::new(run).context("--run")?,
            startup_timeout: Duration::from_secs_f64(self.startup_timeout),
            step_timeout: Duration::from_secs_f64(self.step_timeout),
        })
    }
}

impl TapNetArgs {
    fn zenoh(&self) -> ZenohOptions {
        let mut connect: Vec<String> = self.endpoint.iter().cloned().chain(self.connect.iter().cloned()).collect();
        if connect.is_empty() {
            connect.push(DEFAULT_ENDPOINT.to_string());
        }
        match self.mode {
            Mode::Client => ZenohOptions::client(connect),
            Mode::Peer => ZenohOptions::peer(Vec::new(), connect),
        }
    }

    fn run(&self) -> Result<Option<RunId>> {
        self.run.clone().map(RunId::new).transpose().context("--run")
    }
}

/// Reads and validates a scenario, optionally overriding its horizon, and
/// logs its warnings.
pub(crate) fn load(path: &Path, horizon: Option<f64>) -> Result<Scenario> {
    let scenario = load_quiet(path, horizon)?;
    for w in scenario.warnings() {
        tracing::warn!("{}: {w}", path.display());
    }
    Ok(scenario)
}

fn load_quiet(path: &Path, horizon: Option<f64>) -> Result<Scenario> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read scenario", path.display()))?;
    let file = path.display().to_string();
    let mut raw = Scenario::from_toml(&text, &file)?.raw;
    let Some(h) = horizon else { return Ok(Scenario::from_raw(raw, &file)?) };
    if !(h.is_finite() && h > 0.0) {
        anyhow::bail!("--horizon {h}: must be a positive number of seconds");
    }
    raw.time.horizon = h;
    Scenario::from_raw(raw, &file).map_err(|e| {
        if e.field == "time.horizon" {
            anyhow::anyhow!("--horizon {h}: {}", e.message)
        } else {
            e.into()
        }
    })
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
fn figures(out: &Path, skip: bool) -> Result<()> {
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

fn sim(path: &Path, out: &Path, horizon: Option<f64>) -> Result<()> {
    let scenario = load(path, horizon)?;
    tracing::info!(scenario = %scenario.raw.name, agents = scenario.agent_count(), steps = scenario.steps, "sim: starting in-process run");
    let mut engine = Engine::new(&scenario)?;
    let mut recorder = RunRecorder::create(&scenario, out)?;
    let bar = progress_bar(scenario.steps);
    let start = Instant::now();
    let result = engine.run(&mut recorder, &mut |k, _| {
        if k % 256 == 0 {
            bar.set_position(k);
        }
    });
    let wall = start.elapsed().as_secs_f64();
    bar.finish_and_clear();
    let failure = result.as_ref().err().map(|e| e.to_string());
    let rows = recorder.rows();
    let summary = recorder.finish()?;
    let steps = summary.steps;
    output::write_summary(
        out,
        &SummaryFile { failure: failure.clone(), ..SummaryFile::new(&scenario, &summary, "sim", wall) },
    )?;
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
        scenario.sigma_star.map_or("n/a".into(), |s| format!("{s:.4}")),
        summary.transient,
        summary.mean_ade_after_transient,
        summary.max_ade_after_transient
    );
    if let Some(f) = failure {
        anyhow::bail!("run stopped early: {f}");
    }
    Ok(())
}

fn check(path: &Path) -> Result<()> {
    let s = load_quiet(path, None)?;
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
        s.raw.time.horizon,
        s.run
    );
    Ok(())
}

fn rigidity_cmd(path: &Path, json: bool) -> Result<()> {
    let s = load(path, None)?;
    let Some(shape) = &s.shape else {
        anyhow::bail!("{}: formation.shape: a rigidity report needs the desired shape", path.display());
    };
    let report = rigidity::rigidity_report(&s.graph, shape, s.dim())?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    let edges: Vec<String> = s.graph.edges().iter().map(|&(i, j)| format!("({},{})", i + 1, j + 1)).collect();
    println!("graph: {} agents, {} edges {}", report.n, report.edge_count, edges.join(" "));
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

/// Picks a free loopback port for the run's rendezvous (tests bind only to 127.0.0.1).
fn free_loopback_endpoint() -> Result<String> {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").context("binding a loopback port")?;
    Ok(format!("tcp/127.0.0.1:{}", listener.local_addr()?.port()))
}

fn launch(path: &Path, out: &Path, horizon: Option<f64>, net: &NetArgs) -> Result<()> {
    let scenario = load(path, horizon)?;
    let endpoint = match (&net.endpoint, net.mode) {
        (Some(e), _) => e.clone(),
        (None, Mode::Peer) => free_loopback_endpoint()?,
        (None, Mode::Client) => DEFAULT_ENDPOINT.to_string(),
    };
    if !net.listen.is_empty() {
        anyhow::bail!(
            "--listen {:?}: launch starts several processes, which cannot share a listener; \
             --endpoint sets the plant's, the others listen on free loopback ports",
            net.listen
        );
    }
    let run = net.run.clone().unwrap_or_else(|| scenario.run.clone());
    // Fail here, not in six children, on a bad run id or endpoint.
    RunId::new(run.clone()).context("--run")?;
    let probe = NetArgs { endpoint: Some(endpoint.clone()), ..net.clone() };
    for role in [Role::Plant, Role::Other] {
        probe.zenoh(role).to_config().context("--endpoint/--connect/--listen")?;
    }
    println!("launch: run {run:?} on {endpoint}: plant, leader and {} agents", scenario.agent_count());
    let mut common = vec![
        path.display().to_string(),
        "--run".into(),
        run.clone(),
        "--endpoint".into(),
        endpoint,
        "--mode".into(),
        match net.mode {
            Mode::Peer => "peer".into(),
            Mode::Client => "client".into(),
        },
        "--startup-timeout".into(),
        net.startup_timeout.to_string(),
        "--step-timeout".into(),
        net.step_timeout.to_string(),
    ];
    for c in &net.connect {
        common.extend(["--connect".into(), c.clone()]);
    }
    if let Some(h) = horizon {
        common.extend(["--horizon".into(), h.to_string()]);
    }
    let plan = formation_runtime::launch::LaunchPlan {
        exe: std::env::current_exe().context("locating this binary")?,
        common_args: common,
        plant_args: vec!["--out".into(), out.display().to_string()],
        agents: scenario.agent_count() as u32,
        grace: Duration::from_secs(3),
    };
    let start = Instant::now();
    let summary_path = out.join(output::SUMMARY_FILE);
    // A summary left by an earlier run must not be taken for this run's account.
    if let Err(e) = std::fs::remove_file(&summary_path) {
        if e.kind() != std::io::ErrorKind::NotFound {
            return Err(e).with_context(|| format!("{}: cannot remove the old summary", summary_path.display()));
        }
    }
    // The plant's summary.json, if it wrote one.
    let summary =
        || -> Option<serde_json::Value> { serde_json::from_str(&std::fs::read_to_string(&summary_path).ok()?).ok() };
    formation_runtime::launch::launch(&plan, &|| summary()?.get("failure")?.as_str().map(str::to_string))?;
    // Two publishers on one key leave the run's inputs ambiguous: say so.
    if let Some(n) = summary().and_then(|v| v["dropped_messages"]["conflicting"].as_u64()).filter(|&n| n > 0) {
        tracing::error!(
            "launch: the plant saw {n} conflicting messages (two publishers on one key); \
             the first of each was used, so this run may differ from `formation sim`"
        );
    }
    println!(
        "launch: {} done in {:.2} s -> {}",
        scenario.raw.name,
        start.elapsed().as_secs_f64(),
        out.join(output::TIMESERIES_FILE).display()
    );
    Ok(())
}

fn bench_pong(net: &NetArgs) -> Result<()> {
    if net.exit_with_parent {
        formation_runtime::launch::exit_with_parent(Duration::ZERO);
    }
    let run = RunId::new(net.run.clone().unwrap_or_else(|| "bench".into())).context("--run")?;
    formation_runtime::bench::pong(&net.zenoh(Role::Other), &run, Duration::from_secs(5))?;
    Ok(())
}

fn bench(agents: &[usize], steps: u64, iterations: usize, json: Option<&Path>) -> Result<()> {
    use formation_runtime::bench;
    let exe = std::env::current_exe().context("locating this binary")?;
    let endpoint = free_loopback_endpoint()?;
    let run = format!("bench-{}", std::process::id());
    // Ping-pong between this process (listening) and a child (connecting), same settings as a run.
    let mut child = std::process::Command::new(&exe)
        .args(["bench-pong", "--run", &run, "--endpoint", &endpoint, "--exit-with-parent"])
        .stdin(std::process::Stdio::piped())
        .spawn()
        .context("starting the pong process")?;
    let rtt = bench::ping(
        &ZenohOptions::peer(vec![endpoint.clone()], Vec::new()),
        &RunId::new(run.clone())?,
        64,
        200,
        iterations,
    );
    let _ = child.kill();
    let _ = child.wait();
    let rtt = rtt?;
    println!(
        "zenoh ping-pong, 64 B, 2 processes: p50 {:.1} us, p99 {:.1} us, mean {:.1} us ({} samples)",
        rtt.p50_us, rtt.p99_us, rtt.mean_us, rtt.samples
    );
    let dir = std::env::temp_dir().join(format!("formation-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let mut results = Vec::new();
    for &n in agents {
        let path = dir.join(format!("polygon-{n}.toml"));
        std::fs::write(&path, bench::polygon_scenario(n, steps as f64 * 0.001))
            .with_context(|| format!("{}: cannot write", path.display()))?;
        let out = dir.join(format!("run-{n}"));
        let status = std::process::Command::new(&exe)
            .args([
                "launch",
                &path.display().to_string(),
                "--out",
                &out.display().to_string(),
                "--run",
                &format!("{run}-{n}"),
            ])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .status()
            .context("running launch")?;
        anyhow::ensure!(status.success(), "bench: launch with {n} agents failed ({status})");
        let text = std::fs::read_to_string(out.join(output::SUMMARY_FILE))?;
        let v: serde_json::Value = serde_json::from_str(&text)?;
        let sps =
            v["performance"]["steps_per_second"].as_f64().context("summary.json: performance.steps_per_second")?;
        let step_us = 1e6 / sps;
        println!(
            "lockstep N = {n:>3}: {step_us:8.1} us per step = {:.2} round trips ({} steps, {} agents + plant + leader)",
            step_us / rtt.p50_us,
            steps + 1,
            n
        );
        results.push(serde_json::json!({ "agents": n, "step_us": step_us, "round_trips": step_us / rtt.p50_us }));
    }
    let _ = std::fs::remove_dir_all(&dir);
    if let Some(path) = json {
        let doc = serde_json::json!({ "ping_pong": rtt, "lockstep": results });
        std::fs::write(path, serde_json::to_string_pretty(&doc)? + "\n")
            .with_context(|| format!("{}: cannot write", path.display()))?;
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    use std::io::IsTerminal;
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        // A broken stderr (the launcher died) must not panic the process.
        .log_internal_errors(false)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .init();
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Sim { scenario, out, horizon, no_plot } => {
            sim(scenario, out, *horizon).and_then(|()| figures(out, *no_plot))
        }
        Command::Check { scenario } => check(scenario),
        Command::Rigidity { scenario, json } => rigidity_cmd(scenario, *json),
        Command::Launch { scenario, out, horizon, net, no_plot } => {
            launch(scenario, out, *horizon, net).and_then(|()| figures(out, *no_plot))
        }
        Command::Plant { scenario, out, horizon, net } => load(scenario, *horizon).and_then(|s| {
            node::run_plant(&s, &net.node(&s, Role::Plant)?, out)?;
            Ok(())
        }),
        Command::Leader { scenario, horizon, net } => load(scenario, *horizon).and_then(|s| {
            node::run_leader(&s, &net.node(&s, Role::Other)?)?;
            Ok(())
        }),
        Command::Agent { scenario, id, horizon, net } => load(scenario, *horizon).and_then(|s| {
            let config = s
                .agent_config(*id)
                .with_context(|| format!("--id {id}: the scenario has agents 1..={}", s.agent_count()))?;
            node::run_agent(config, s.steps, &net.node(&s, Role::Other)?)?;
            Ok(())
        }),
        Command::Tap { keyexpr, hz, count, duration, net } => net.run().and_then(|run| {
            let keyexpr = match (keyexpr, &run) {
                (Some(k), _) => k.clone(),
                (None, Some(r)) => formation_runtime::keys::run_all(r),
                (None, None) => formation_runtime::keys::everything(),
            };
            formation_runtime::inspect::tap(&net.zenoh(), &keyexpr, *hz, *count, *duration).map_err(Into::into)
        }),
        Command::Plot(a) => report::plot(a),
        Command::Compare(a) => report::compare(a),
        Command::Sweep(a) => report::sweep(a),
        Command::Bench { agents, steps, iterations, json } => bench(agents, *steps, *iterations, json.as_deref()),
        Command::BenchPong { net } => bench_pong(net),
        Command::Topics { duration, net } => net.run().and_then(|run| {
            formation_runtime::inspect::topics(&net.zenoh(), run.as_ref(), *duration).map_err(Into::into)
        }),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            use std::io::Write;
            let _ = writeln!(std::io::stderr(), "error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
