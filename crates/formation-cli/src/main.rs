//! `formation`: run, inspect and distribute neuro-adaptive formation control.
//!
//! Thin by design: every command parses its flags (`args.rs`), loads the
//! scenario and calls into `formation-core` (math) or `formation-runtime`
//! (processes, files); the bodies are in `commands.rs` and `report.rs`.

use args::{Cli, Command};
use clap::Parser;

mod args;
mod commands;
mod report;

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
    // Before any thread: Zenoh's pools, for this process and its children
    // (one shared worker in lockstep; Zenoh's own pools in real time).
    use crate::args::ClockArg::Realtime;
    let realtime = match &cli.command {
        Command::Launch(a) => a.clock.clock == Realtime,
        Command::Plant(a) => a.clock.clock == Realtime,
        Command::Bench(a) => a.clock == Realtime,
        _ => false,
    };
    formation_runtime::session::choose_zenoh_runtime(!realtime);
    let result = match &cli.command {
        Command::Sim { scenario, out, horizon, no_plot, record, threads, set } => {
            commands::sim(scenario, out, *horizon, record.as_deref(), *threads, &set.set)
                .and_then(|()| commands::figures(out, *no_plot))
        }
        Command::Check { scenario, set } => commands::check(scenario, &set.set),
        Command::Rigidity { scenario, json, set } => commands::rigidity_cmd(scenario, *json, &set.set),
        Command::Launch(a) => commands::launch(a).and_then(|()| commands::figures(&a.run.out, a.no_plot)),
        Command::Plant(a) => commands::plant(a),
        Command::Leader(a) => commands::leader(a),
        Command::Agent(a) => commands::agent(a),
        Command::Tap { keyexpr, hz, count, duration, net } => net.run().and_then(|run| {
            let keyexpr = match (keyexpr, &run) {
                (Some(k), _) => k.clone(),
                (None, Some(r)) => formation_runtime::keys::run_all(r),
                (None, None) => formation_runtime::keys::everything(),
            };
            formation_runtime::inspect::tap(&net.zenoh()?, &keyexpr, *hz, *count, *duration, net.connect_wait())
                .map_err(Into::into)
        }),
        Command::Plot(a) => report::plot(a),
        Command::Compare(a) => report::compare(a),
        Command::Sweep(a) => report::sweep(a),
        Command::Bench(a) => commands::bench_cmd(a),
        Command::Certs { out, agents, router, force } => commands::certs(out, *agents, router, *force),
        Command::BenchPong { net, child } => commands::bench_pong(net, child),
        Command::View { recording, speed, scenario, set, foxglove, port, net } => {
            commands::view(recording.as_deref(), *speed, scenario.as_deref(), set, *foxglove, *port, net)
        }
        Command::Record(a) => commands::record(a),
        Command::DelayProxy(a) => commands::delay_proxy(a),
        Command::Replay(a) => commands::replay(a),
        Command::Event { remove, tracking, scale, shape, timeout, net } => net.run().and_then(|run| {
            let run = run.ok_or_else(|| anyhow::anyhow!("--run: which run to change (its id is in run.json)"))?;
            let event = match (remove, scale, shape) {
                (Some(agent), _, _) => format!(
                    "kind = \"remove\"\nagent = {agent}\n{}",
                    tracking.map_or_else(String::new, |t| format!("tracking = {t}\n"))
                ),
                (_, Some(f), _) => format!("kind = \"scale\"\nfactor = {f:?}\n"),
                (_, _, Some(shape)) => format!("kind = \"shape\"\nshape = {shape}\n"),
                _ => anyhow::bail!("one of --remove, --scale, --shape"),
            };
            let (step, applied) = formation_runtime::inspect::send_event(
                &net.zenoh()?,
                &run,
                &event,
                net.connect_wait(),
                std::time::Duration::from_secs_f64(*timeout),
            )?;
            println!("event applied from step {step}: {applied}");
            Ok(())
        }),
        Command::Topics { duration, net } => net.run().and_then(|run| {
            formation_runtime::inspect::topics(&net.zenoh()?, run.as_ref(), *duration, net.connect_wait())
                .map_err(Into::into)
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
