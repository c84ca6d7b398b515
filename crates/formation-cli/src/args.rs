//! The command line: every subcommand, its flags and their parsers (the
//! command bodies live in `commands.rs`).

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use formation_core::scenario::Scenario;
use formation_runtime::keys::RunId;
pub(crate) use formation_runtime::net::Role;
use formation_runtime::net::{zenoh_base, NetFlags};
use formation_runtime::node::{NodeOptions, RestartOptions};
use formation_runtime::session::{ConfigFile, Mode, ZenohOptions};
use std::path::PathBuf;
use std::time::Duration;

use crate::report;

#[derive(Parser, Debug)]
#[command(
    name = "formation",
    version,
    about = "Neuro-adaptive distance-based formation control with state delay, in one process or over Zenoh"
)]
pub(crate) struct Cli {
    #[command(subcommand)]
    pub(crate) command: Command,
}

#[derive(Subcommand, Debug)]
pub(crate) enum Command {
    /// Run a scenario in one process; write timeseries.csv, summary.json and fig2-4.png.
    Sim {
        /// Scenario file (TOML).
        scenario: PathBuf,
        /// Threads of the lockstep engine (the same bytes for any number).
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Output directory.
        #[arg(short, long, default_value = "results")]
        out: PathBuf,
        /// Override the horizon in seconds.
        #[arg(long, allow_negative_numbers = true)]
        horizon: Option<f64>,
        /// Record every step's messages into this MCAP file (JSON with JSON
        /// Schemas: Foxglove opens it; docs/output.md).
        #[arg(long)]
        record: Option<PathBuf>,
        /// Do not draw fig2.png, fig3.png and fig4.png after the run.
        #[arg(long)]
        no_plot: bool,
        #[command(flatten)]
        set: SetArgs,
    },
    /// Validate a scenario and print what it describes.
    Check {
        /// Scenario file (TOML).
        scenario: PathBuf,
        #[command(flatten)]
        set: SetArgs,
    },
    /// Rigidity report of the scenario's graph at the desired shape.
    Rigidity {
        /// Scenario file (TOML).
        scenario: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        set: SetArgs,
    },
    /// The main job: plant, leader and N agents as separate processes over Zenoh;
    /// writes the same files as `sim`.
    Launch(LaunchArgs),
    /// The plant process: owns simulated time, integrates eq. (1), records the run.
    Plant(PlantArgs),
    /// The leader process: publishes the Assumption 5 broadcast (e_r, e_r', v_r).
    Leader(LeaderArgs),
    /// One agent process: agent I's controller and NN weight tuner.
    Agent(AgentArgs),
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
    Bench(BenchArgs),
    /// A throw-away CA, one certificate per process, and the zenohd and
    /// process configurations of a secure deployment (mTLS + access control;
    /// deploy/README.md).
    Certs {
        /// Directory to write into (configurations name the files under it as given).
        #[arg(short, long)]
        out: PathBuf,
        /// Number of agents (identities agent-1 … agent-N).
        #[arg(long)]
        agents: u32,
        /// The router's endpoint, tls/HOST:PORT: it listens there, every process connects there.
        #[arg(long, default_value = "tls/127.0.0.1:7447")]
        router: String,
        /// Replace a certificate set already in --out.
        #[arg(long)]
        force: bool,
    },
    /// Echo side of the ping-pong benchmark (started by `bench`).
    #[command(hide = true)]
    BenchPong {
        #[command(flatten)]
        net: NetArgs,
        #[command(flatten)]
        child: ChildArgs,
    },
    /// Record a live run into an MCAP file (JSON Foxglove opens, plus the exact wire bytes) until it ends.
    Record(RecordArgs),
    /// Republish a `formation record` file onto Zenoh with its keys, encodings, bytes and pacing.
    Replay(ReplayArgs),
    /// A live view of a run in the browser: agents, edges coloured by |e_ij|,
    /// the target and its path, ADE and σ_min (serves 127.0.0.1 only); with
    /// --foxglove, the run over Foxglove's WebSocket protocol instead.
    View {
        /// A `formation record` file to play (replayed onto a private loopback
        /// endpoint) instead of a live run.
        recording: Option<PathBuf>,
        /// Pacing of a recording: 1 as recorded, 0 as fast as possible.
        #[arg(long, default_value_t = 1.0, value_parser = seconds, allow_negative_numbers = true, requires = "recording")]
        speed: f64,
        /// The run's scenario, for its edges and desired distances (and its run id).
        #[arg(long)]
        scenario: Option<PathBuf>,
        /// With --scenario: set a key as the file would (as the run's `--set`; repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE", requires = "scenario")]
        set: Vec<String>,
        /// Serve the run over Foxglove's WebSocket protocol (foxglove.websocket.v1)
        /// for the Foxglove app, instead of the browser page: the scene
        /// (foxglove.SceneUpdate) and every key of the run as a JSON channel.
        #[arg(long)]
        foxglove: bool,
        /// Port on 127.0.0.1 (0: any free one; the address is printed).
        /// Default 8090, with --foxglove 8765 (Foxglove's).
        #[arg(long)]
        port: Option<u16>,
        #[command(flatten)]
        net: TapNetArgs,
    },
    /// A TCP (or, with --udp, UDP) proxy that delays every byte it forwards
    /// (user-space `netem` for a Zenoh link; docs/realtime.md). Runs until
    /// Ctrl-C or SIGTERM.
    DelayProxy(DelayProxyArgs),
    /// List live processes (liveliness tokens) and the keys seen for a while.
    /// Change a running lockstep run at its plant's next step: remove an
    /// agent, scale the desired distances, or give a new desired shape (as a
    /// scenario's `[[events]]` would; summary.json lists it, for `sim`).
    #[command(group(clap::ArgGroup::new("change").required(true).args(["remove", "scale", "shape"])))]
    Event {
        /// Remove agent I (its process leaves; the plant repairs the graph).
        #[arg(long, value_name = "I")]
        remove: Option<u32>,
        /// With --remove of the tracking agent: who tracks the target afterwards.
        #[arg(long, value_name = "J", requires = "remove")]
        tracking: Option<u32>,
        /// Multiply every desired distance (and the desired shape) by F.
        #[arg(long, value_name = "F", allow_negative_numbers = true)]
        scale: Option<f64>,
        /// A new desired shape, as `formation.shape` in TOML: `--shape '{ kind = "square", side = 2.0 }'`.
        #[arg(long, value_name = "TOML")]
        shape: Option<String>,
        /// Seconds to wait for the plant's answer (a plant that cannot be
        /// reached, or a router whose access rules drop the request, gives none).
        #[arg(long, default_value_t = 10.0, value_parser = positive_seconds, allow_negative_numbers = true)]
        timeout: f64,
        #[command(flatten)]
        net: TapNetArgs,
    },
    Topics {
        /// How long to listen, seconds.
        #[arg(long, default_value_t = 1.0, value_parser = seconds, allow_negative_numbers = true)]
        duration: f64,
        #[command(flatten)]
        net: TapNetArgs,
    },
}

/// `--set KEY=VALUE` over the scenario file, for this run only.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct SetArgs {
    /// Set a scenario key for this run as the file would, checked like the
    /// file (repeatable): `--set controller.k_c=100 --set agents.1.delay=0.1`
    /// (a number indexes an array from 0; docs/scenario.md).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// What the run a plant records is (`launch` and `plant`).
#[derive(clap::Args, Debug, Clone)]
pub(crate) struct RunArgs {
    /// Scenario file (TOML).
    pub(crate) scenario: PathBuf,
    /// Output directory.
    #[arg(short, long, default_value = "results")]
    pub(crate) out: PathBuf,
    /// Override the horizon in seconds.
    #[arg(long, allow_negative_numbers = true)]
    pub(crate) horizon: Option<f64>,
    /// Record every step's messages into this MCAP file (JSON with JSON
    /// Schemas: Foxglove opens it; docs/output.md).
    #[arg(long)]
    pub(crate) record: Option<PathBuf>,
    #[command(flatten)]
    pub(crate) set: SetArgs,
}

/// `formation launch SCENARIO`: plant, leader and agents as child processes.
#[derive(clap::Args, Debug, Clone)]
pub(crate) struct LaunchArgs {
    #[command(flatten)]
    pub(crate) run: RunArgs,
    /// Do not draw fig2.png, fig3.png and fig4.png after the run.
    #[arg(long)]
    pub(crate) no_plot: bool,
    #[command(flatten)]
    pub(crate) clock: ClockArgs,
    #[command(flatten)]
    pub(crate) net: NetArgs,
    #[command(flatten)]
    pub(crate) timeouts: TimeoutArgs,
    /// One Zenoh configuration per process, DIR/plant.json5,
    /// DIR/leader.json5, DIR/agent-<i>.json5 (what `formation certs` writes).
    #[arg(long, value_name = "DIR", conflicts_with = "zenoh_config")]
    pub(crate) zenoh_config_dir: Option<PathBuf>,
    /// Agents per agent process (default 1: one process per agent).
    #[arg(long, default_value_t = 1)]
    pub(crate) agents_per_process: u32,
    /// Restart an agent or the leader that dies (the plant holds the
    /// step; the agent resumes from its checkpoint with its learned weights).
    #[arg(long)]
    pub(crate) restart: bool,
    /// With --restart: seconds the plant holds the step for a process
    /// that died (default 15). Keep it below twice --step-timeout: the
    /// dead agent's neighbours wait that long for the plant.
    #[arg(long, requires = "restart", value_parser = positive_seconds, allow_negative_numbers = true)]
    pub(crate) rejoin_timeout: Option<f64>,
    /// When an agent process dies: fail the run (the default), or
    /// `continue` without the agent (the plant removes it at the next step
    /// and repairs the graph; summary.json lists the event, for `sim`).
    /// Waiting for a restart is --restart.
    #[arg(long, value_enum, default_value = "fail")]
    pub(crate) on_loss: OnLoss,
}

/// `formation plant SCENARIO`: the plant process.
#[derive(clap::Args, Debug, Clone)]
pub(crate) struct PlantArgs {
    #[command(flatten)]
    pub(crate) run: RunArgs,
    #[command(flatten)]
    pub(crate) clock: ClockArgs,
    #[command(flatten)]
    pub(crate) net: NetArgs,
    #[command(flatten)]
    pub(crate) timeouts: TimeoutArgs,
    #[command(flatten)]
    pub(crate) child: ChildArgs,
    /// Fail the run when a process dies, wait for it to rejoin
    /// (`agent --resume`, `leader --resume`), or go on without a dead agent
    /// (`continue`: removed at the next step, the graph repaired).
    #[arg(long, value_enum, default_value = "fail")]
    pub(crate) on_loss: OnLoss,
    /// With --on-loss wait: seconds to hold the step for a process that
    /// died (default 15). Keep it below twice --step-timeout: the dead
    /// agent's neighbours wait that long for the plant.
    #[arg(long, value_parser = positive_seconds, allow_negative_numbers = true)]
    pub(crate) rejoin_timeout: Option<f64>,
}

/// `formation leader`: the leader process.
#[derive(clap::Args, Debug, Clone)]
pub(crate) struct LeaderArgs {
    /// Scenario file (TOML), for offline use: without one the leader gets
    /// its configuration from the plant (then --run is needed).
    pub(crate) scenario: Option<PathBuf>,
    /// Override the horizon in seconds (with a scenario file; it must
    /// agree with the plant's).
    #[arg(long, allow_negative_numbers = true, requires = "scenario")]
    pub(crate) horizon: Option<f64>,
    /// With a scenario file: set a key for this run as the file would (as
    /// the plant's `--set`; repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", requires = "scenario")]
    pub(crate) set: Vec<String>,
    #[command(flatten)]
    pub(crate) net: NetArgs,
    #[command(flatten)]
    pub(crate) timeouts: TimeoutArgs,
    #[command(flatten)]
    pub(crate) child: ChildArgs,
    /// Rejoin a running run (one whose plant holds the step: `plant
    /// --on-loss wait`).
    #[arg(long)]
    pub(crate) resume: bool,
}

/// `formation agent --id I`: one agent process (or several, `--ids`).
#[derive(clap::Args, Debug, Clone)]
pub(crate) struct AgentArgs {
    /// Scenario file (TOML), for offline use: without one the agent gets
    /// its configuration from the plant (then --run is needed), and
    /// nothing of the plant's model or delays reaches this host.
    pub(crate) scenario: Option<PathBuf>,
    /// Agent id, 1-based.
    #[arg(long, required_unless_present_any = ["ids", "join"], conflicts_with_all = ["ids", "join"])]
    pub(crate) id: Option<u32>,
    /// Several agents in this one process (one Zenoh session, each agent
    /// its own keys and token): ranges and lists, e.g. `1-16` or `1-4,9`.
    #[arg(long, value_parser = id_list)]
    pub(crate) ids: Option<IdList>,
    /// Override the horizon in seconds.
    #[arg(long, allow_negative_numbers = true, requires = "scenario")]
    pub(crate) horizon: Option<f64>,
    /// With a scenario file: set a key for this run as the file would (as
    /// the plant's `--set`; repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", requires = "scenario")]
    pub(crate) set: Vec<String>,
    #[command(flatten)]
    pub(crate) net: NetArgs,
    #[command(flatten)]
    pub(crate) timeouts: TimeoutArgs,
    #[command(flatten)]
    pub(crate) child: ChildArgs,
    /// Write a checkpoint every 250 steps into DIR (agent-<i>.ckpt).
    #[arg(long, value_name = "DIR")]
    pub(crate) checkpoint_dir: Option<PathBuf>,
    /// Rejoin a running run (one whose plant holds the step: `plant
    /// --on-loss wait`), from the checkpoint in --checkpoint-dir when
    /// there is one, with its learned weights.
    #[arg(long)]
    pub(crate) resume: bool,
    /// Join a running lockstep run as a new agent (the plant admits it at
    /// its next step as agent N + 1, as a `join` event would): its `join`
    /// keys as a TOML table, `--join '{ p0 = [1.8, -1.2], v0 = [0.2, 0.0],
    /// model = { kind = "double_integrator" }, position = [0.5, 1.5] }'`
    /// (also `delay`, `upsilon`, `edges`). Needs --run.
    #[arg(long, value_name = "TOML", conflicts_with_all = ["ids", "scenario", "resume", "checkpoint_dir"])]
    pub(crate) join: Option<String>,
}

/// `formation bench`: lockstep step time, or real-time tick quality.
#[derive(clap::Args, Debug, Clone)]
pub(crate) struct BenchArgs {
    /// Agent counts to measure: double integrators on a polygon up to 100, on
    /// the most nearly square rows × cols grid above (1000 = 25 × 40).
    #[arg(long, value_delimiter = ',', default_value = "4,16")]
    pub(crate) agents: Vec<usize>,
    /// Control steps per run (lockstep) or ticks per run (realtime).
    #[arg(long, default_value_t = 2000)]
    pub(crate) steps: u64,
    /// Lockstep: ping-pong round trips to time (after 200 warm-up ones; default 2000).
    #[arg(long)]
    pub(crate) iterations: Option<usize>,
    /// Write the results as JSON here too.
    #[arg(long)]
    pub(crate) json: Option<PathBuf>,
    /// Lockstep: agents per agent process (as `launch --agents-per-process`; default 1).
    #[arg(long)]
    pub(crate) agents_per_process: Option<u32>,
    /// Lockstep: a Zenoh configuration file for every session of the
    /// benchmark (e.g. transport tuning); its endpoints are replaced by
    /// loopback ones.
    #[arg(short = 'c', long, value_name = "FILE")]
    pub(crate) zenoh_config: Option<PathBuf>,
    /// Lockstep: peer (default), every process a peer on loopback (full
    /// mesh); client, every process, the ping-pong pair included, a client
    /// of the router at --connect.
    #[arg(short, long, value_name = "peer|client")]
    pub(crate) mode: Option<Mode>,
    /// The router (zenohd) for --mode client, e.g. tcp/127.0.0.1:7447.
    #[arg(long, required_if_eq("mode", "client"))]
    pub(crate) connect: Option<String>,
    /// lockstep: steps per second against the round trip; realtime: how
    /// well the plant keeps to the wall clock (ticks on time, lateness
    /// p99) for each --agents at the matching --periods, against a bare
    /// thread timer and a tokio timer measured in the same run.
    #[arg(long, default_value = "lockstep")]
    pub(crate) clock: ClockArg,
    /// Realtime: the control period of each --agents entry, s (one value:
    /// the same for all; default 0.001,0.005).
    #[arg(long, value_delimiter = ',')]
    pub(crate) periods: Option<Vec<f64>>,
    /// Realtime: launch this scenario, at its own period and horizon,
    /// instead of the polygon workloads (e.g. scenarios/paper-example2.toml).
    #[arg(long, value_name = "FILE")]
    pub(crate) scenario: Option<PathBuf>,
    /// Realtime: launch each workload this many times, each after its own
    /// timer anchor (default 1).
    #[arg(long, value_name = "N")]
    pub(crate) repeat: Option<u32>,
    /// Realtime: the launches' --rt-priority (see `launch --rt-priority`);
    /// the plant timer's thread runs at it too.
    #[arg(long, value_name = "P", value_parser = clap::value_parser!(u8).range(1..=99))]
    pub(crate) rt_priority: Option<u8>,
    /// Realtime: the launches' --cpu; the plant timer's thread runs there too.
    #[arg(long, value_name = "N")]
    pub(crate) cpu: Option<usize>,
    /// Realtime: the launches' --spin, µs (see `launch --spin`).
    #[arg(long, value_name = "US", value_parser = clap::value_parser!(u64).range(1..=1000))]
    pub(crate) spin: Option<u64>,
}

/// `formation record --run ID --out FILE.mcap`: an observer that records one
/// run (docs/recording.md).
#[derive(clap::Args, Debug, Clone)]
pub(crate) struct RecordArgs {
    /// The MCAP file to write (created, with its directory; replaced if it exists).
    #[arg(short, long)]
    pub(crate) out: PathBuf,
    /// Listen here, so that the run's processes can connect to the recorder
    /// (`launch --connect` this endpoint): then it hears step 0 for sure.
    /// Without --endpoint or --connect it then connects to nothing itself.
    #[arg(long)]
    pub(crate) listen: Vec<String>,
    /// `--run` is required: the run to record.
    #[command(flatten)]
    pub(crate) net: TapNetArgs,
}

/// `formation replay FILE.mcap`: republishes a recording (docs/recording.md).
/// It listens on `--endpoint` as a plant does (default tcp/127.0.0.1:7447),
/// so `tap`, `topics` and other observers connect there; `--run NEW_ID`
/// republishes under another run id. It takes the connection flags only (no
/// timeouts or restarts: it is not a process of a run).
#[derive(clap::Args, Debug, Clone)]
pub(crate) struct ReplayArgs {
    /// A file written by `formation record`.
    pub(crate) file: PathBuf,
    /// Pacing (the rate, `-r` as `ros2 bag play -r`): 1 as recorded, 2 twice as fast, 0 as fast as possible.
    #[arg(short = 'r', long, default_value_t = 1.0, value_parser = speed, allow_negative_numbers = true)]
    pub(crate) speed: f64,
    /// Seconds to wait for a subscriber before the first message (0: start at once).
    #[arg(long, default_value_t = 10.0, value_parser = seconds, allow_negative_numbers = true)]
    pub(crate) wait_subscriber: f64,
    #[command(flatten)]
    pub(crate) net: NetArgs,
}

/// How a `launch` or `plant` keeps time.
#[derive(clap::Args, Debug, Clone, Copy)]
pub(crate) struct ClockArgs {
    /// lockstep: every step waits for every message (byte-identical to
    /// `sim`); realtime: the plant ticks on the wall clock and waits for
    /// nothing, the others answer on arrival; a scenario's [network] is
    /// then injected on the real links (docs/realtime.md).
    #[arg(long, default_value = "lockstep")]
    pub(crate) clock: ClockArg,
    /// With --clock realtime: the share of ticks, 0 to 1, that may start
    /// more than a control period late before the run fails "real time
    /// not held" (default 0.01). 1 tolerates any overrun, for a run that
    /// checks something other than the schedule; overruns are counted
    /// in summary.json either way.
    #[arg(long, value_name = "SHARE", value_parser = share)]
    pub(crate) overrun_limit: Option<f64>,
    /// With --clock realtime: run the plant's tick thread under SCHED_FIFO
    /// at this priority (1 to 99) and lock the process's memory; refused
    /// with the reason where the process lacks the capability
    /// (docs/realtime.md).
    #[arg(long, value_name = "P", value_parser = clap::value_parser!(u8).range(1..=99))]
    pub(crate) rt_priority: Option<u8>,
    /// With --clock realtime: pin the plant's tick thread to this CPU (0-based).
    #[arg(long, value_name = "N")]
    pub(crate) cpu: Option<usize>,
    /// With --clock realtime: the plant's tick thread sleeps until this
    /// many microseconds before each tick and spins the rest, which costs
    /// CPU (up to 1000) the agents may need on a small machine
    /// (docs/realtime.md).
    #[arg(long, value_name = "US", value_parser = clap::value_parser!(u64).range(1..=1000))]
    pub(crate) spin: Option<u64>,
}

impl ClockArgs {
    /// The run's clock.
    pub(crate) fn clock(&self) -> formation_core::messages::Clock {
        self.clock.into()
    }

    /// The plant's tick thread settings.
    pub(crate) fn tick(&self) -> formation_runtime::node::TickThread {
        formation_runtime::node::TickThread {
            rt_priority: self.rt_priority,
            cpu: self.cpu,
            spin: self.spin.map(std::time::Duration::from_micros),
        }
    }
}

/// `--clock`.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ClockArg {
    /// Every step waits for every message.
    Lockstep,
    /// The plant ticks on the wall clock.
    Realtime,
}

impl From<ClockArg> for formation_core::messages::Clock {
    fn from(c: ClockArg) -> Self {
        match c {
            ClockArg::Lockstep => Self::Lockstep,
            ClockArg::Realtime => Self::Realtime,
        }
    }
}

/// `formation delay-proxy --listen HOST:PORT --connect HOST:PORT --delay S`.
#[derive(clap::Args, Debug, Clone)]
pub(crate) struct DelayProxyArgs {
    /// Listen here, HOST:PORT (port 0: any free one; the address is printed).
    #[arg(long, value_name = "HOST:PORT")]
    pub(crate) listen: String,
    /// The upstream, HOST:PORT (e.g. a zenohd router); one connection there per accepted one.
    #[arg(long, value_name = "HOST:PORT")]
    pub(crate) connect: String,
    /// Seconds every chunk is held, each direction (at least this; about
    /// 0.1-0.2 ms more: docs/realtime.md).
    #[arg(long, value_name = "SECONDS", value_parser = seconds, allow_negative_numbers = true)]
    pub(crate) delay: f64,
    /// Up to this many seconds more per chunk, uniform (bytes stay in order).
    #[arg(long, value_name = "SECONDS", default_value_t = 0.0, value_parser = seconds, allow_negative_numbers = true)]
    pub(crate) jitter: f64,
    /// Seed of the jitter.
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// Forward UDP datagrams instead of TCP connections (for Zenoh's `udp/`
    /// links): each datagram held like a chunk, one upstream socket per
    /// client address, nothing resent.
    #[arg(long)]
    pub(crate) udp: bool,
}

/// How a process reaches the others: every process command, `replay` and
/// `bench-pong`.
#[derive(clap::Args, Debug, Clone)]
pub(crate) struct NetArgs {
    /// Run id (default: the scenario's `run`, else its `name`).
    #[arg(long)]
    pub(crate) run: Option<String>,
    /// The run's rendezvous endpoint: the plant listens here, the others connect
    /// here (peer mode). `launch` without it takes tcp/127.0.0.1:7447 when
    /// free, else a free loopback port, and prints it.
    #[arg(short, long)]
    pub(crate) endpoint: Option<String>,
    /// Further endpoints to connect to (a zenohd router in client mode).
    #[arg(long)]
    pub(crate) connect: Vec<String>,
    /// Endpoints this process listens on (peers other than the plant default to tcp/127.0.0.1:0).
    #[arg(long)]
    pub(crate) listen: Vec<String>,
    /// Zenoh mode: peer (no router) or client (through zenohd); default
    /// the --zenoh-config file's, else peer.
    #[arg(short, long, value_name = "peer|client")]
    pub(crate) mode: Option<Mode>,
    /// A Zenoh configuration file (Zenoh's JSON5 format: TLS, user/password,
    /// transport tuning). The flags win over it; its mode and endpoints apply
    /// when no flag names any (docs/deploy: deploy/README.md).
    #[arg(short = 'c', long, value_name = "FILE")]
    pub(crate) zenoh_config: Option<PathBuf>,
}

/// The timeouts of a run's processes: `launch`, `plant`, `leader`, `agent`.
#[derive(clap::Args, Debug, Clone)]
pub(crate) struct TimeoutArgs {
    /// Seconds the startup barrier waits for the other processes.
    #[arg(long, default_value_t = 30.0, value_parser = positive_seconds, allow_negative_numbers = true)]
    pub(crate) startup_timeout: f64,
    /// Seconds the plant waits for one step's messages (leader and agents
    /// give up on a silent plant after twice this).
    #[arg(long, default_value_t = 10.0, value_parser = positive_seconds, allow_negative_numbers = true)]
    pub(crate) step_timeout: f64,
}

/// A process `launch` (or `bench`) starts as its child.
#[derive(clap::Args, Debug, Clone)]
pub(crate) struct ChildArgs {
    /// Exit when stdin closes (set by `launch` on its children).
    #[arg(long, hide = true)]
    pub(crate) exit_with_parent: bool,
}

impl ChildArgs {
    /// Arms the exit on a closed stdin, the plant with a grace to write its files.
    pub(crate) fn arm(&self, role: Role) {
        if self.exit_with_parent {
            let grace = if role == Role::Plant { Duration::from_secs(5) } else { Duration::ZERO };
            formation_runtime::launch::exit_with_parent(grace);
        }
    }
}

/// What to do when a process dies mid-run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum OnLoss {
    /// The run fails (the default).
    Fail,
    /// The plant holds the step for the process to be restarted (`agent --resume`).
    Wait,
    /// A dead agent leaves the formation at the next step (a `remove`
    /// event, with the rigidity repair), and the run goes on; a dead plant
    /// or leader still ends it. Lockstep only.
    Continue,
}

/// Seconds the plant holds the step for a process that died, unless
/// `--rejoin-timeout` says otherwise.
pub(crate) const DEFAULT_REJOIN_TIMEOUT: f64 = 15.0;

/// Connection flags of the inspection commands.
#[derive(clap::Args, Debug, Clone)]
pub(crate) struct TapNetArgs {
    /// Only this run's keys.
    #[arg(long)]
    pub(crate) run: Option<String>,
    /// The run's endpoint (what `launch` printed, or the plant's --endpoint);
    /// when neither this nor --connect is given: the endpoint of the
    /// `launch` of --run on this host (its registry entry), else tcp/127.0.0.1:7447.
    #[arg(short, long)]
    pub(crate) endpoint: Option<String>,
    /// Further endpoints to connect to (e.g. a zenohd router).
    #[arg(long)]
    pub(crate) connect: Vec<String>,
    /// Zenoh mode (default the --zenoh-config file's, else peer).
    #[arg(short, long, value_name = "peer|client")]
    pub(crate) mode: Option<Mode>,
    /// A Zenoh configuration file (JSON5), e.g. deploy/secure/observer.json5;
    /// the flags win over it.
    #[arg(short = 'c', long, value_name = "FILE")]
    pub(crate) zenoh_config: Option<PathBuf>,
    /// Seconds to wait for the endpoint to answer before giving up (exit 1).
    #[arg(long, default_value_t = 10.0, value_parser = positive_seconds, allow_negative_numbers = true)]
    pub(crate) connect_timeout: f64,
}

/// Longest timeout or duration accepted, in seconds (about 31 years): keeps
/// `Duration::from_secs_f64` far from overflow.
const MAX_SECONDS: f64 = 1e9;

/// Agent ids of `--ids`, sorted, no repeats.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct IdList(pub(crate) Vec<u32>);

/// Clap parser for `--ids`: `1-4,7,9-10` → [1, 2, 3, 4, 7, 9, 10] (sorted, no repeats).
pub(crate) fn id_list(text: &str) -> Result<IdList, String> {
    let mut ids = std::collections::BTreeSet::new();
    for part in text.split(',') {
        let id = |s: &str| -> Result<u32, String> {
            match s.trim().parse::<u32>() {
                Ok(0) | Err(_) => Err(format!("{s:?} in {text:?} is not an agent id (1, 2, ...)")),
                Ok(i) => Ok(i),
            }
        };
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b) = (id(a)?, id(b)?);
                if a > b || b - a >= formation_core::scenario::MAX_AGENTS as u32 {
                    return Err(format!("{part:?} in {text:?} is not a range of agent ids"));
                }
                ids.extend(a..=b);
            }
            None => {
                ids.insert(id(part)?);
            }
        }
    }
    Ok(IdList(ids.into_iter().collect()))
}

/// Clap parser for a timeout: a positive, finite number of seconds.
pub(crate) fn positive_seconds(text: &str) -> Result<f64, String> {
    parse_seconds(text, false)
}

/// The first of `flags` (name, whether given) that was given: for refusing
/// the flags of another mode of a command, with the reason.
pub(crate) fn first_given(flags: &[(&'static str, bool)]) -> Option<&'static str> {
    flags.iter().find(|(_, given)| *given).map(|(flag, _)| *flag)
}

/// Clap parser for a share: a number from 0 to 1.
pub(crate) fn share(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(v) if (0.0..=1.0).contains(&v) => Ok(v),
        _ => Err(format!("{text:?} is not a share (a number from 0 to 1, e.g. 0.01 for 1 %)")),
    }
}

/// Clap parser for `replay --speed`: a finite factor >= 0.
pub(crate) fn speed(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        _ => Err(format!("{text:?} is not a speed factor (a number >= 0; 0 = as fast as possible)")),
    }
}

/// Clap parser for a duration that may be zero.
pub(crate) fn seconds(text: &str) -> Result<f64, String> {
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

impl NetArgs {
    /// These flags as the library's plain settings.
    pub(crate) fn flags(&self) -> NetFlags {
        NetFlags {
            run: self.run.clone(),
            endpoint: self.endpoint.clone(),
            connect: self.connect.clone(),
            listen: self.listen.clone(),
            mode: self.mode,
            zenoh_config: self.zenoh_config.clone(),
        }
    }

    /// This process's Zenoh options: the flags over the --zenoh-config file.
    pub(crate) fn zenoh(&self, role: Role) -> Result<ZenohOptions> {
        Ok(self.flags().zenoh(role)?)
    }

    /// A run process's options: these connection flags, `timeouts` and
    /// what it does about restarts.
    pub(crate) fn node(
        &self,
        scenario: Option<&Scenario>,
        role: Role,
        timeouts: &TimeoutArgs,
        restart: RestartOptions,
    ) -> Result<NodeOptions> {
        let run = self.flags().run_id(scenario)?;
        Ok(NodeOptions {
            zenoh: self.zenoh(role)?,
            run,
            startup_timeout: Duration::from_secs_f64(timeouts.startup_timeout),
            step_timeout: Duration::from_secs_f64(timeouts.step_timeout),
            restart,
            clock: formation_core::messages::Clock::Lockstep,
            overrun_limit: formation_runtime::output::DEFAULT_OVERRUN_LIMIT,
            tick: Default::default(),
        })
    }
}

impl TapNetArgs {
    /// The observer's Zenoh options: the flags over the --zenoh-config file;
    /// with neither naming an endpoint, the endpoint of the launch of `--run`
    /// registered on this host, else tcp/127.0.0.1:7447.
    pub(crate) fn zenoh(&self) -> Result<ZenohOptions> {
        let (base, mode) = zenoh_base(self.zenoh_config.as_deref(), self.mode)?;
        let mut connect: Vec<String> = self.endpoint.iter().cloned().chain(self.connect.iter().cloned()).collect();
        let options = match base.as_ref().and_then(ConfigFile::endpoints) {
            Some((listen, file_connect)) if connect.is_empty() => {
                ZenohOptions { mode, listen, connect: file_connect, base: None }
            }
            _ => {
                if connect.is_empty() {
                    connect.push(formation_runtime::discovery::observer_endpoint(self.run.as_deref()));
                }
                match mode {
                    Mode::Client => ZenohOptions::client(connect),
                    Mode::Peer => ZenohOptions::peer(Vec::new(), connect),
                }
            }
        };
        Ok(options.with_base(base))
    }

    pub(crate) fn connect_wait(&self) -> Duration {
        Duration::from_secs_f64(self.connect_timeout)
    }

    pub(crate) fn run(&self) -> Result<Option<RunId>> {
        self.run.clone().map(RunId::new).transpose().context("--run")
    }
}

#[cfg(test)]
mod tests {
    use super::Cli;
    use clap::CommandFactory;
    use std::collections::BTreeMap;

    /// Every flag each subcommand accepts, and only those: each was checked
    /// to be used by its command, or refused with the reason in a mode that
    /// cannot use it (tests/integration/cli.rs,
    /// `flags_a_command_cannot_use_are_refused_not_ignored`). A shared group
    /// flattened into a command that does not use it — how `agent
    /// --zenoh-config-dir` was once accepted and ignored, so an agent ran
    /// without TLS — fails here until the new pair is decided.
    const ACCEPTED: &[(&str, &str)] = &[
        ("sim", "horizon no-plot out record set threads"),
        ("check", "set"),
        ("rigidity", "json set"),
        (
            "launch",
            "agents-per-process clock connect cpu endpoint horizon listen mode no-plot on-loss out overrun-limit \
             record rejoin-timeout restart rt-priority run set spin startup-timeout step-timeout zenoh-config \
             zenoh-config-dir",
        ),
        (
            "plant",
            "clock connect cpu endpoint exit-with-parent horizon listen mode on-loss out overrun-limit record \
             rejoin-timeout rt-priority run set spin startup-timeout step-timeout zenoh-config",
        ),
        (
            "leader",
            "connect endpoint exit-with-parent horizon listen mode resume run set startup-timeout \
             step-timeout zenoh-config",
        ),
        (
            "agent",
            "checkpoint-dir connect endpoint exit-with-parent horizon id ids join listen mode resume run set \
             startup-timeout step-timeout zenoh-config",
        ),
        ("tap", "connect connect-timeout count duration endpoint hz mode run zenoh-config"),
        ("plot", "compare height max-points out width"),
        ("compare", "ablate horizon no-plot out set"),
        (
            "sweep",
            "delay-max hold-ade horizon jitter keep-delays latency loss out param param-range pos-range runs \
             seed set success-ade success-sigma threads vel-range",
        ),
        (
            "bench",
            "agents agents-per-process clock connect cpu iterations json mode periods repeat rt-priority scenario spin \
             steps zenoh-config",
        ),
        ("certs", "agents force out router"),
        ("bench-pong", "connect endpoint exit-with-parent listen mode run zenoh-config"),
        ("record", "connect connect-timeout endpoint listen mode out run zenoh-config"),
        ("replay", "connect endpoint listen mode run speed wait-subscriber zenoh-config"),
        ("view", "connect connect-timeout endpoint foxglove mode port run scenario set speed zenoh-config"),
        ("delay-proxy", "connect delay jitter listen seed udp"),
        ("topics", "connect connect-timeout duration endpoint mode run zenoh-config"),
        ("event", "connect connect-timeout endpoint mode remove run scale shape timeout tracking zenoh-config"),
    ];

    /// What `launch` writes on its children's command lines, this binary
    /// accepts: every child of a plan with each option set parses.
    #[test]
    fn the_children_launch_starts_parse() {
        use clap::Parser;
        use formation_runtime::launch::{LaunchPlan, ZenohConfigs};
        for (clock, restart, configs) in [
            (formation_core::messages::Clock::Lockstep, Some(5.0), Some(ZenohConfigs::PerProcess("dir".into()))),
            (formation_core::messages::Clock::Realtime, None, Some(ZenohConfigs::One("z.json5".into()))),
        ] {
            let plan = LaunchPlan {
                exe: "formation".into(),
                scenario: "s.toml".into(),
                out: "out".into(),
                horizon: Some(1.5),
                set: vec!["controller.k_c=2".into()],
                run: formation_runtime::keys::RunId::new("r".to_string()).unwrap(),
                endpoint: Some("tcp/127.0.0.1:7447".into()),
                mode: formation_runtime::session::Mode::Client,
                connect: vec!["tcp/127.0.0.1:7448".into()],
                startup_timeout: 30.0,
                step_timeout: 10.0,
                agents: 4,
                grace: std::time::Duration::from_secs(3),
                restart,
                continue_on_loss: restart.is_none(),
                agents_per_process: 1,
                record: Some("run.mcap".into()),
                zenoh_config: configs,
                clock,
                overrun_limit: (clock == formation_core::messages::Clock::Realtime).then_some(0.5),
                tick: formation_runtime::node::TickThread {
                    rt_priority: (clock == formation_core::messages::Clock::Realtime).then_some(20),
                    cpu: (clock == formation_core::messages::Clock::Realtime).then_some(1),
                    spin: (clock == formation_core::messages::Clock::Realtime)
                        .then_some(std::time::Duration::from_micros(100)),
                },
                endpoint_claim: None,
            };
            let mut argvs = vec![plan.plant_argv(), plan.leader_argv(), plan.agent_argv(3), plan.agents_argv(1, 2)];
            argvs.extend([plan.agent_argv(3), plan.leader_argv()].map(|mut v| {
                v.push("--resume".into());
                v
            }));
            for argv in argvs {
                let parsed = Cli::try_parse_from(std::iter::once("formation".to_string()).chain(argv.iter().cloned()));
                assert!(parsed.is_ok(), "{argv:?}: {}", parsed.unwrap_err());
            }
        }
    }

    /// Short flags where the ecosystem has them: Zenoh's tools' `-c` (config),
    /// `-e` (endpoint), `-m` (mode), ROS's `-o` (output) and `ros2 bag play
    /// -r` (rate). Every command with one of these long flags has its short
    /// one, and no short flag means anything else.
    const SHORT: &[(char, &str)] = &[('c', "zenoh-config"), ('e', "endpoint"), ('m', "mode"), ('o', "out")];

    #[test]
    fn short_flags_are_the_ecosystems_and_mean_one_thing() {
        let mut seen = 0;
        for sub in Cli::command().get_subcommands() {
            let name = sub.get_name();
            for a in sub.get_arguments() {
                let (Some(long), short) = (a.get_long(), a.get_short()) else { continue };
                if long == "help" || long == "version" {
                    continue;
                }
                let want = SHORT
                    .iter()
                    .find(|(_, l)| *l == long)
                    .map(|(s, _)| *s)
                    .or((name == "replay" && long == "speed").then_some('r'));
                assert_eq!(short, want, "`{name} --{long}`");
                seen += usize::from(short.is_some());
            }
        }
        assert!(seen >= 30, "only {seen} short flags");
    }

    #[test]
    fn every_subcommand_accepts_exactly_the_flags_it_uses() {
        let want: BTreeMap<&str, Vec<&str>> =
            ACCEPTED.iter().map(|(c, f)| (*c, f.split_whitespace().collect())).collect();
        let mut got = BTreeMap::new();
        for sub in Cli::command().get_subcommands() {
            let mut flags: Vec<String> = sub
                .get_arguments()
                .filter_map(|a| a.get_long().map(str::to_string))
                .filter(|l| l != "help" && l != "version")
                .collect();
            flags.sort();
            got.insert(sub.get_name().to_string(), flags);
        }
        for (name, flags) in &got {
            let want = want.get(name.as_str()).unwrap_or_else(|| panic!("`{name}`: a new subcommand: list its flags"));
            assert_eq!(flags, want, "`{name}`: the flags it accepts changed: decide each new one");
        }
        for name in want.keys() {
            assert!(got.contains_key(*name), "`{name}` is listed but is no subcommand");
        }
    }
}
