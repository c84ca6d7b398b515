//! Runs found without an endpoint. `launch` listens on the well-known
//! [`DEFAULT_ENDPOINT`] when it is free, writes `run.json` into its `--out`
//! and, while the run lasts, registers it in a per-user directory
//! ([`registry_dir`]); an observer (`tap`, `view`, `record`, `topics`) given
//! `--run ID` and no endpoint looks the run up there ([`find`]).
//!
//! Two launches at once must not both take 7447: a launch claims it with an
//! abstract Unix socket named after the endpoint ([`EndpointClaim`]; the
//! kernel releases it when the launcher dies, however it dies) and only then
//! checks that nothing else listens there; the claim lasts as long as the
//! launch. Another launch that finds the claim taken picks a free port.

use crate::net::{self, NetError, DEFAULT_ENDPOINT};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The file `launch` writes into its `--out`.
pub const RUN_FILE: &str = "run.json";

/// One process of a launched run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ProcessEntry {
    /// As launch's log prefixes it: `plant`, `leader`, `agent 3`, `agents 1-16`.
    pub name: String,
    /// `plant`, `leader` or `agent`.
    pub role: String,
    /// Its process id.
    pub pid: u32,
}

/// What `run.json` and a registry entry hold.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunInfo {
    /// The run id.
    pub run: String,
    /// The plant's endpoint (`None`: the endpoints of the run's Zenoh configuration files).
    pub endpoint: Option<String>,
    /// `peer` or `client`.
    pub mode: String,
    /// Further endpoints every process connects to (a router).
    pub connect: Vec<String>,
    /// The launcher's process id: the entry is stale once it is gone.
    pub launcher_pid: u32,
    /// The scenario file, as given to launch.
    pub scenario: PathBuf,
    /// The output directory, as given to launch.
    pub out: PathBuf,
    /// The processes, in start order (pids as of the last start or restart).
    pub processes: Vec<ProcessEntry>,
    /// Command lines that watch this run, ready to paste.
    pub commands: WatchCommands,
}

/// Command lines that watch a run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WatchCommands {
    /// `formation tap --run ID -e ENDPOINT`.
    pub tap: String,
    /// `formation view --run ID --scenario FILE -e ENDPOINT`.
    pub view: String,
    /// `formation record --run ID -o ID.mcap -e ENDPOINT`.
    pub record: String,
}

/// Why a registry entry or `run.json` could not be written.
#[derive(Debug, thiserror::Error)]
pub enum DiscoveryError {
    /// A file or directory.
    #[error("{}: {cause}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// Cause.
        cause: std::io::Error,
    },
    /// The per-user directory is not this user's own.
    #[error("{}: not owned by this user (uid {uid}) with mode 0700; runs are not registered there", path.display())]
    NotOwn {
        /// The directory.
        path: PathBuf,
        /// This user.
        uid: u32,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DiscoveryError + '_ {
    move |cause| DiscoveryError::Io { path: path.to_path_buf(), cause }
}

/// Quotes `arg` for a POSIX shell when it needs it.
fn shell_quote(arg: &str) -> String {
    let plain = !arg.is_empty() && arg.chars().all(|c| c.is_ascii_alphanumeric() || "-_./:=,@+%".contains(c));
    if plain {
        arg.to_string()
    } else {
        format!("'{}'", arg.replace('\'', "'\\''"))
    }
}

fn line(args: &[String]) -> String {
    args.iter().map(|a| shell_quote(a)).collect::<Vec<_>>().join(" ")
}

impl WatchCommands {
    /// The command lines for run `run` reached at `endpoint` (with `mode`
    /// client, through it as a router) or with the Zenoh configuration file
    /// `config`, `exe` the binary, `sets` the run's `--set` settings (the
    /// view needs the same graph).
    pub fn new(
        exe: &str,
        run: &str,
        endpoint: Option<&str>,
        mode: &str,
        config: Option<&Path>,
        scenario: &Path,
        sets: &[String],
    ) -> Self {
        let mut net: Vec<String> = Vec::new();
        if let Some(e) = endpoint {
            net.extend(["-e".into(), e.into()]);
        }
        if let Some(c) = config {
            net.extend(["-c".into(), c.display().to_string()]);
        }
        if mode == "client" {
            net.extend(["-m".into(), "client".into()]);
        }
        let with = |mut v: Vec<String>| {
            v.extend(net.iter().cloned());
            line(&v)
        };
        let base = |cmd: &str| vec![exe.to_string(), cmd.to_string(), "--run".into(), run.to_string()];
        let mut view = base("view");
        view.extend(["--scenario".into(), scenario.display().to_string()]);
        for s in sets {
            view.extend(["--set".into(), s.clone()]);
        }
        let mut record = base("record");
        record.extend(["-o".into(), format!("{run}.mcap")]);
        Self { tap: with(base("tap")), view: with(view), record: with(record) }
    }
}

/// This process's user id (the owner of `/proc/self`).
fn uid() -> Option<u32> {
    use std::os::unix::fs::MetadataExt;
    std::fs::metadata("/proc/self").ok().map(|m| m.uid())
}

/// Where running launches are registered: `$XDG_RUNTIME_DIR/formation/runs`
/// when `XDG_RUNTIME_DIR` names a directory, else `/tmp/formation-<uid>/runs`.
pub fn registry_dir() -> PathBuf {
    match std::env::var_os("XDG_RUNTIME_DIR").map(PathBuf::from) {
        Some(dir) if dir.is_absolute() && dir.is_dir() => dir.join("formation").join("runs"),
        _ => std::env::temp_dir().join(format!("formation-{}", uid().unwrap_or(0))).join("runs"),
    }
}

/// `dir` and its parent, created 0700 if missing; an error unless both are
/// this user's own and closed to others (another user must not plant runs).
fn own_dir(dir: &Path) -> Result<(), DiscoveryError> {
    use std::os::unix::fs::{DirBuilderExt, MetadataExt};
    std::fs::DirBuilder::new().recursive(true).mode(0o700).create(dir).map_err(io(dir))?;
    let me = uid().unwrap_or(0);
    // Both are ours: `runs` and `formation` (under XDG_RUNTIME_DIR) or `formation-<uid>` (under /tmp).
    for d in [dir, dir.parent().unwrap_or(dir)] {
        let m = std::fs::metadata(d).map_err(io(d))?;
        if m.uid() != me || m.mode() & 0o077 != 0 {
            return Err(DiscoveryError::NotOwn { path: d.to_path_buf(), uid: me });
        }
    }
    Ok(())
}

/// Whether process `pid` is alive (on Linux: `/proc/<pid>` exists).
fn alive(pid: u32) -> bool {
    Path::new("/proc").join(pid.to_string()).exists()
}

/// Writes `info` atomically to `path` (a temporary file renamed over it).
fn write_json(path: &Path, info: &RunInfo) -> Result<(), DiscoveryError> {
    let text = serde_json::to_string_pretty(info).expect("a RunInfo serializes") + "\n";
    let tmp = path.with_extension(format!("json.{}.tmp", std::process::id()));
    std::fs::write(&tmp, text).map_err(io(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io(path))
}

/// Writes `run.json` into the run's `--out` (created if missing).
pub fn write_run_file(info: &RunInfo) -> Result<PathBuf, DiscoveryError> {
    std::fs::create_dir_all(&info.out).map_err(io(&info.out))?;
    let path = info.out.join(RUN_FILE);
    write_json(&path, info)?;
    Ok(path)
}

/// A run registered in [`registry_dir`] while its launch lasts; the entry
/// goes when this is dropped (a launcher killed outright leaves a stale
/// entry, which [`find`] ignores and removes).
#[derive(Debug)]
pub struct Registration {
    path: PathBuf,
}

impl Registration {
    /// Registers (or updates) `info` under its run id.
    pub fn write(info: &RunInfo) -> Result<Self, DiscoveryError> {
        let dir = registry_dir();
        own_dir(&dir)?;
        let path = dir.join(format!("{}.json", info.run));
        write_json(&path, info)?;
        Ok(Self { path })
    }

    /// The entry's file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for Registration {
    fn drop(&mut self) {
        // Only our own entry: a later launch of the same run id may have replaced it.
        let ours = read(&self.path).is_some_and(|i| i.launcher_pid == std::process::id());
        if ours {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

fn read(path: &Path) -> Option<RunInfo> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

/// The registered launch of run `run` on this host, if one is running; a
/// stale entry (its launcher gone) is removed.
pub fn find(run: &str) -> Option<RunInfo> {
    let path = registry_dir().join(format!("{run}.json"));
    let info = read(&path)?;
    if info.run == run && alive(info.launcher_pid) {
        Some(info)
    } else {
        tracing::debug!(path = %path.display(), "a stale run entry (its launcher is gone): removed");
        let _ = std::fs::remove_file(&path);
        None
    }
}

/// Where an observer of run `run` connects when no flag or file names an
/// endpoint: the endpoint of that run's registered launch on this host,
/// else [`DEFAULT_ENDPOINT`].
pub fn observer_endpoint(run: Option<&str>) -> String {
    let found = run.and_then(find).and_then(|info| info.endpoint.or_else(|| info.connect.first().cloned()));
    match found {
        Some(e) => {
            tracing::info!(run = run.unwrap_or_default(), endpoint = %e, "found the run's launch on this host");
            e
        }
        None => DEFAULT_ENDPOINT.to_string(),
    }
}

/// Launch's hold on the well-known endpoint: while it lives no other launch
/// plans to listen there. An abstract Unix socket, so the kernel releases it
/// with the process, even after `kill -9`.
#[derive(Debug, Clone)]
pub struct EndpointClaim {
    _socket: Arc<std::os::unix::net::UnixListener>,
}

impl EndpointClaim {
    /// Claims `endpoint`, or `None` when another launch holds it.
    fn take(endpoint: &str) -> Option<Self> {
        use std::os::linux::net::SocketAddrExt;
        let name = format!("formation/launch-endpoint/{endpoint}");
        let addr = std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes()).ok()?;
        let socket = std::os::unix::net::UnixListener::bind_addr(&addr).ok()?;
        Some(Self { _socket: Arc::new(socket) })
    }
}

/// The endpoint a launch in peer mode listens on when none is given:
/// [`DEFAULT_ENDPOINT`] with its claim when no other launch holds it and
/// nothing listens there, else a free loopback port.
pub fn launch_endpoint() -> Result<(String, Option<EndpointClaim>), NetError> {
    if let Some(claim) = EndpointClaim::take(DEFAULT_ENDPOINT) {
        let addr = DEFAULT_ENDPOINT.trim_start_matches("tcp/");
        if std::net::TcpListener::bind(addr).is_ok() {
            return Ok((DEFAULT_ENDPOINT.to_string(), Some(claim)));
        }
        tracing::info!("launch: {DEFAULT_ENDPOINT} is taken; listening on a free loopback port");
    }
    Ok((net::free_loopback_endpoint()?, None))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn watch_commands_are_ready_to_paste() {
        let c = WatchCommands::new(
            "formation",
            "paper",
            Some("tcp/127.0.0.1:7447"),
            "peer",
            None,
            Path::new("my scenarios/p.toml"),
            &["controller.k_c=100".into()],
        );
        assert_eq!(c.tap, "formation tap --run paper -e tcp/127.0.0.1:7447");
        assert_eq!(
            c.view,
            "formation view --run paper --scenario 'my scenarios/p.toml' --set controller.k_c=100 -e tcp/127.0.0.1:7447"
        );
        assert_eq!(c.record, "formation record --run paper -o paper.mcap -e tcp/127.0.0.1:7447");
        let client = WatchCommands::new("f", "r", Some("tcp/10.0.0.1:7447"), "client", None, Path::new("s.toml"), &[]);
        assert_eq!(client.tap, "f tap --run r -e tcp/10.0.0.1:7447 -m client");
        assert_eq!(shell_quote("it's"), "'it'\\''s'");
        let secure =
            WatchCommands::new("f", "r", None, "client", Some(Path::new("d/observer.json5")), Path::new("s"), &[]);
        assert_eq!(secure.tap, "f tap --run r -c d/observer.json5 -m client");
    }

    #[test]
    fn a_second_launch_listens_elsewhere_while_the_first_holds_the_endpoint() {
        let (first, claim) = launch_endpoint().unwrap();
        let (second, again) = launch_endpoint().unwrap();
        assert!(again.is_none(), "two launches hold {first}");
        assert!(second.starts_with("tcp/127.0.0.1:"), "{second}");
        if claim.is_some() {
            assert_eq!(first, DEFAULT_ENDPOINT);
            assert_ne!(second, DEFAULT_ENDPOINT);
        }
    }

    #[test]
    fn a_claim_excludes_a_second_one_until_dropped() {
        let name = format!("tcp/127.0.0.1:test-{}", std::process::id());
        let a = EndpointClaim::take(&name).expect("first claim");
        assert!(EndpointClaim::take(&name).is_none(), "a second claim while the first lives");
        drop(a);
        assert!(EndpointClaim::take(&name).is_some(), "claimable again");
    }
}
