//! Shared helpers of the integration tests: the built `formation` binary run
//! with a timeout (and its whole process group killed when it runs over or the
//! test panics), temporary directories, free loopback ports, unique run ids,
//! CSV reading and file comparison.
//!
//! Every wait in here is bounded; no test can hang the suite.

#![allow(dead_code)] // Not every test module uses every helper.

use std::collections::HashSet;
use std::ffi::OsStr;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

pub use tempfile::TempDir;

pub mod netns;

/// The `formation` binary cargo built for this test run.
pub fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_formation")
}

/// The workspace root (`crates/formation-cli/../..`).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").canonicalize().expect("workspace root")
}

/// The `zenohd` 1.10.2 on PATH; `None` (skip, loudly) without one, unless
/// `FORMATION_REQUIRE_ZENOHD` is set (`.ci/run` sets it): then it panics.
pub fn zenohd() -> Option<PathBuf> {
    let found = std::env::var_os("PATH")
        .into_iter()
        .flat_map(|p| std::env::split_paths(&p).collect::<Vec<_>>())
        .find_map(|dir| {
            let exe = dir.join("zenohd");
            let out = Command::new(&exe).arg("--version").stderr(Stdio::null()).output().ok()?;
            String::from_utf8_lossy(&out.stdout).contains("zenohd v1.10.2").then_some(exe)
        });
    if found.is_none() {
        assert!(
            std::env::var_os("FORMATION_REQUIRE_ZENOHD").is_none(),
            "FORMATION_REQUIRE_ZENOHD is set but no zenohd v1.10.2 is on PATH \
             (cargo install zenohd --version 1.10.2 --locked)"
        );
        eprintln!("SKIPPED: no zenohd v1.10.2 on PATH (cargo install zenohd --version 1.10.2 --locked)");
    }
    found
}

/// A shipped scenario, e.g. `scenario("paper-example2")`.
pub fn scenario(name: &str) -> PathBuf {
    let p = workspace_root().join("scenarios").join(format!("{name}.toml"));
    assert!(p.is_file(), "missing scenario {}", p.display());
    p
}

/// A fresh temporary directory, removed when dropped.
pub fn tempdir() -> TempDir {
    tempfile::Builder::new().prefix("formation-it-").tempdir().expect("creating a temp dir")
}

/// A loopback TCP port that was free a moment ago (bind 127.0.0.1:0, then
/// release it). Never hands out the same port twice within one test process.
pub fn free_port() -> u16 {
    static GIVEN: OnceLock<Mutex<HashSet<u16>>> = OnceLock::new();
    let given = GIVEN.get_or_init(Default::default);
    loop {
        let l = std::net::TcpListener::bind("127.0.0.1:0").expect("binding 127.0.0.1:0");
        let port = l.local_addr().expect("local addr").port();
        if given.lock().unwrap().insert(port) {
            return port;
        }
    }
}

/// `tcp/127.0.0.1:<port>` on a free port.
pub fn free_endpoint() -> String {
    format!("tcp/127.0.0.1:{}", free_port())
}

/// A run id no other test (or test process) uses: `it-<tag>-<pid>-<n>-<nanos>`.
pub fn unique_run(tag: &str) -> String {
    static N: AtomicU64 = AtomicU64::new(0);
    let nanos = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.subsec_nanos()).unwrap_or(0);
    format!("it-{tag}-{}-{}-{nanos}", std::process::id(), N.fetch_add(1, Ordering::Relaxed))
}

/// The places of one `formation launch` of a shipped scenario and of the
/// `formation sim` it is compared with: a directory of its own, the two
/// output directories in it, a free loopback endpoint and a run id no other
/// test uses (the preamble every launch test had).
pub struct LaunchRun {
    /// Removed when dropped.
    pub dir: TempDir,
    /// `scenarios/<name>.toml`.
    pub scenario: PathBuf,
    /// `<dir>/launch`.
    pub launch_out: PathBuf,
    /// `<dir>/sim`.
    pub sim_out: PathBuf,
    /// `tcp/127.0.0.1:<free port>`.
    pub endpoint: String,
    /// `it-<tag>-…`.
    pub run: String,
}

impl LaunchRun {
    /// The places of a launch of `scenarios/<name>.toml`, its run id tagged `tag`.
    pub fn new(name: &str, tag: &str) -> Self {
        let dir = tempdir();
        let (launch_out, sim_out) = (dir.path().join("launch"), dir.path().join("sim"));
        Self { scenario: scenario(name), launch_out, sim_out, endpoint: free_endpoint(), run: unique_run(tag), dir }
    }
}

/// Lines a child printed so far, with a condition variable to wait on.
#[derive(Default)]
struct Lines {
    lines: Mutex<(Vec<String>, bool)>, // (lines, stream closed)
    changed: Condvar,
}

impl Lines {
    fn push(&self, line: String) {
        self.lines.lock().unwrap().0.push(line);
        self.changed.notify_all();
    }

    fn close(&self) {
        self.lines.lock().unwrap().1 = true;
        self.changed.notify_all();
    }

    fn snapshot(&self) -> Vec<String> {
        self.lines.lock().unwrap().0.clone()
    }

    /// First line matching `pred`, waiting up to `timeout` (None on timeout or EOF).
    fn wait_for(&self, timeout: Duration, pred: &dyn Fn(&str) -> bool) -> Option<String> {
        let deadline = Instant::now() + timeout;
        let mut guard = self.lines.lock().unwrap();
        let mut checked = 0;
        loop {
            if let Some(l) = guard.0[checked..].iter().find(|l| pred(l)) {
                return Some(l.clone());
            }
            checked = guard.0.len();
            let now = Instant::now();
            if guard.1 || now >= deadline {
                return None;
            }
            guard = self.changed.wait_timeout(guard, deadline - now).unwrap().0;
        }
    }

    /// Waits until the stream is closed (the child and its children let go of it).
    fn wait_closed(&self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        let mut guard = self.lines.lock().unwrap();
        while !guard.1 {
            let now = Instant::now();
            if now >= deadline {
                return false;
            }
            guard = self.changed.wait_timeout(guard, deadline - now).unwrap().0;
        }
        true
    }
}

fn drain(stream: impl Read + Send + 'static, into: Arc<Lines>) {
    std::thread::spawn(move || {
        let mut r = BufReader::new(stream);
        let mut buf = Vec::new();
        loop {
            buf.clear();
            match r.read_until(b'\n', &mut buf) {
                Ok(0) | Err(_) => break,
                Ok(_) => {
                    let line = String::from_utf8_lossy(&buf);
                    into.push(line.trim_end_matches(['\n', '\r']).to_string());
                }
            }
        }
        into.close();
    });
}

/// A running `formation` child in its own process group. Its stdout and
/// stderr are read continuously (so it never blocks on a full pipe). Dropping
/// it kills the whole group (the child and anything it started).
pub struct Proc {
    child: Child,
    pgid: i32,
    status: Option<ExitStatus>,
    stdout: Arc<Lines>,
    stderr: Arc<Lines>,
    started: Instant,
    what: String,
}

/// The outcome of a finished child.
#[derive(Debug)]
pub struct Output {
    /// Exit status.
    pub status: ExitStatus,
    /// Everything it printed on stdout.
    pub stdout: String,
    /// Everything it printed on stderr.
    pub stderr: String,
    /// Wall time from spawn to exit.
    pub elapsed: Duration,
}

impl Output {
    /// Panics with the captured output unless the child exited 0.
    pub fn assert_success(&self, what: &str) -> &Self {
        assert!(
            self.status.success(),
            "{what}: {}\n--- stdout ---\n{}\n--- stderr ---\n{}",
            self.status,
            self.stdout,
            tail(&self.stderr, 8000)
        );
        self
    }

    /// Panics with the captured output if the child exited 0.
    pub fn assert_failure(&self, what: &str) -> &Self {
        assert!(
            !self.status.success(),
            "{what}: expected failure, got {}\n--- stdout ---\n{}\n--- stderr ---\n{}",
            self.status,
            self.stdout,
            tail(&self.stderr, 8000)
        );
        self
    }
}

/// A forger's control for agent 2 at `step`: a huge input, well-formed.
pub fn forged_control(step: u64) -> formation_core::messages::AgentControl {
    formation_core::messages::AgentControl {
        step,
        agent: 2,
        u: vec![1e4, -1e4],
        s: vec![0.0, 0.0],
        c: 1.0,
        w_norm: 0.0,
        ages: None,
    }
}

/// The last `max` bytes of `s` (on a char boundary), for failure messages.
pub fn tail(s: &str, max: usize) -> &str {
    if s.len() <= max {
        return s;
    }
    let mut i = s.len() - max;
    while !s.is_char_boundary(i) {
        i += 1;
    }
    &s[i..]
}

impl Proc {
    /// Starts `formation ARGS` with cwd `cwd`, in a new process group, with a
    /// fixed log filter (tests read the logs).
    pub fn spawn<I, S>(args: I, cwd: &Path) -> Proc
    where
        I: IntoIterator<Item = S>,
        S: AsRef<OsStr>,
    {
        Proc::spawn_program(bin(), args, cwd)
    }

    /// Starts `PROGRAM ARGS` as [`Proc::spawn`] starts `formation` (e.g.
    /// `ip netns exec NS formation …` or `zenohd`).
    pub fn spawn_program<P, I, S>(program: P, args: I, cwd: &Path) -> Proc
    where
        P: AsRef<OsStr>,
        I: IntoIterator<Item = S>,
        S: AsRef<OsStr>,
    {
        use std::os::unix::process::CommandExt;
        let program = program.as_ref();
        let args: Vec<_> = args.into_iter().map(|a| a.as_ref().to_os_string()).collect();
        let name = if program == OsStr::new(bin()) { "formation".into() } else { program.to_string_lossy() };
        let what = format!("{name} {}", args.iter().map(|a| a.to_string_lossy()).collect::<Vec<_>>().join(" "));
        let mut child = Command::new(program)
            .args(&args)
            .current_dir(cwd)
            .env("RUST_LOG", "info,zenoh=warn")
            .env_remove("ZENOH_CONFIG")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .process_group(0)
            .spawn()
            .unwrap_or_else(|e| panic!("{what}: cannot start: {e}"));
        let pgid = child.id() as i32;
        let stdout = Arc::new(Lines::default());
        let stderr = Arc::new(Lines::default());
        drain(child.stdout.take().unwrap(), stdout.clone());
        drain(child.stderr.take().unwrap(), stderr.clone());
        Proc { child, pgid, status: None, stdout, stderr, started: Instant::now(), what }
    }

    /// The child's pid.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// How the child was started, for messages.
    pub fn what(&self) -> &str {
        &self.what
    }

    /// Time since spawn.
    pub fn elapsed(&self) -> Duration {
        self.started.elapsed()
    }

    /// Its exit status, if it has exited (reaps it).
    pub fn try_wait(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            self.status = self.child.try_wait().expect("try_wait");
        }
        self.status
    }

    /// Waits up to `timeout` for the child to exit.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = self.try_wait() {
                return Some(s);
            }
            if Instant::now() >= deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Waits up to `timeout` for the child to exit and returns its output;
    /// on timeout kills its process group and panics with what it printed.
    pub fn finish(mut self, timeout: Duration) -> Output {
        match self.wait_timeout(timeout) {
            Some(status) => {
                // The pipes close once the child (and any grandchild holding them) is gone.
                let closed =
                    self.stdout.wait_closed(Duration::from_secs(5)) & self.stderr.wait_closed(Duration::from_secs(5));
                let out =
                    Output { status, stdout: self.stdout(), stderr: self.stderr(), elapsed: self.started.elapsed() };
                assert!(closed, "{}: exited ({status}) but its output pipes stayed open 5 s (a process it started is still alive?)\n--- stderr ---\n{}", self.what, tail(&out.stderr, 8000));
                out
            }
            None => {
                self.kill_group();
                let _ = self.wait_timeout(Duration::from_secs(5));
                panic!(
                    "{}: still running after {timeout:?}; killed\n--- stdout ---\n{}\n--- stderr ---\n{}",
                    self.what,
                    tail(&self.stdout(), 4000),
                    tail(&self.stderr(), 8000)
                );
            }
        }
    }

    /// stdout so far.
    pub fn stdout(&self) -> String {
        join_lines(self.stdout.snapshot())
    }

    /// stderr so far.
    pub fn stderr(&self) -> String {
        join_lines(self.stderr.snapshot())
    }

    /// stdout lines so far.
    pub fn stdout_lines(&self) -> Vec<String> {
        self.stdout.snapshot()
    }

    /// stderr lines so far.
    pub fn stderr_lines(&self) -> Vec<String> {
        self.stderr.snapshot()
    }

    /// First stdout line matching `pred`, waiting up to `timeout`.
    pub fn wait_stdout(&self, timeout: Duration, pred: impl Fn(&str) -> bool) -> Option<String> {
        self.stdout.wait_for(timeout, &pred)
    }

    /// First stderr line matching `pred`, waiting up to `timeout`.
    pub fn wait_stderr(&self, timeout: Duration, pred: impl Fn(&str) -> bool) -> Option<String> {
        self.stderr.wait_for(timeout, &pred)
    }

    /// Waits until stdout is closed (EOF).
    pub fn wait_stdout_closed(&self, timeout: Duration) -> bool {
        self.stdout.wait_closed(timeout)
    }

    /// SIGKILL to the child's whole process group.
    pub fn kill_group(&self) {
        signal(-self.pgid, "KILL");
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        // Kill the group even if the leader exited: its children may linger.
        self.kill_group();
        if self.status.is_none() {
            let _ = self.child.kill();
            let _ = self.wait_timeout(Duration::from_secs(5));
        }
    }
}

fn join_lines(lines: Vec<String>) -> String {
    let mut s = lines.join("\n");
    if !s.is_empty() {
        s.push('\n');
    }
    s
}

/// `kill -SIG pid` (negative pid: a process group). True if the signal was delivered.
pub fn signal(pid: i32, sig: &str) -> bool {
    Command::new("kill")
        .arg(format!("-{sig}"))
        .arg("--")
        .arg(pid.to_string())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

/// True while `pid` exists (`kill -0`). A zombie still counts as existing.
pub fn alive(pid: u32) -> bool {
    signal(pid as i32, "0")
}

/// Runs `formation ARGS` in `cwd` to completion, killing it after `timeout`.
pub fn run<I, S>(args: I, cwd: &Path, timeout: Duration) -> Output
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    Proc::spawn(args, cwd).finish(timeout)
}

/// A CSV file as text, header and rows (no quoting: the project's CSV has none).
#[derive(Debug)]
pub struct Csv {
    /// The raw file.
    pub text: String,
    /// Header fields.
    pub header: Vec<String>,
    /// Data rows, split on ','.
    pub rows: Vec<Vec<String>>,
}

/// Reads a CSV file.
pub fn read_csv(path: &Path) -> Csv {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let header =
        lines.next().unwrap_or_else(|| panic!("{}: empty", path.display())).split(',').map(str::to_string).collect();
    let rows = lines.map(|l| l.split(',').map(str::to_string).collect()).collect();
    Csv { text, header, rows }
}

/// Reads and parses a JSON file.
pub fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: not JSON: {e}\n{text}", path.display()))
}

/// Asserts two files are byte-identical; on a difference names the first
/// differing line instead of dumping megabytes.
pub fn assert_same_bytes(a: &Path, b: &Path) {
    let x = std::fs::read(a).unwrap_or_else(|e| panic!("{}: {e}", a.display()));
    let y = std::fs::read(b).unwrap_or_else(|e| panic!("{}: {e}", b.display()));
    if x == y {
        return;
    }
    let xs = String::from_utf8_lossy(&x);
    let ys = String::from_utf8_lossy(&y);
    let (xl, yl): (Vec<&str>, Vec<&str>) = (xs.lines().collect(), ys.lines().collect());
    let first = xl.iter().zip(&yl).position(|(p, q)| p != q);
    match first {
        Some(i) => panic!(
            "{} and {} differ first at line {} ({} vs {} lines, {} vs {} bytes):\n< {}\n> {}",
            a.display(),
            b.display(),
            i + 1,
            xl.len(),
            yl.len(),
            x.len(),
            y.len(),
            xl[i],
            yl[i]
        ),
        None => panic!(
            "{} and {} differ: {} vs {} lines, {} vs {} bytes (one is a prefix of the other)",
            a.display(),
            b.display(),
            xl.len(),
            yl.len(),
            x.len(),
            y.len()
        ),
    }
}

/// Writes a copy of `src` to `dir/name` with `edit` applied to its text;
/// panics if the edit changed nothing (the test would test nothing).
pub fn edited_copy(src: &Path, dir: &Path, name: &str, edit: impl Fn(&str) -> String) -> PathBuf {
    let text = std::fs::read_to_string(src).unwrap();
    let new = edit(&text);
    assert_ne!(new, text, "the edit of {} for {name} changed nothing", src.display());
    let path = dir.join(name);
    std::fs::write(&path, new).unwrap();
    path
}

/// Replaces exactly one occurrence of `from` in `text`.
pub fn replace_once(text: &str, from: &str, to: &str) -> String {
    assert_eq!(text.matches(from).count(), 1, "{from:?} must occur exactly once");
    text.replacen(from, to, 1)
}

/// Command-line arguments of mixed types (`&str`, `&String`, `&PathBuf`) as `Vec<OsString>`.
#[macro_export]
macro_rules! args {
    ($($a:expr),* $(,)?) => {
        vec![$(::std::ffi::OsString::from($a)),*]
    };
}

/// True while `pid` runs: exists and is not a zombie (orphans are re-parented
/// to a PID 1 that may never reap them, so `kill -0` alone is not enough).
pub fn running(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => stat.rsplit_once(") ").is_some_and(|(_, rest)| !rest.starts_with('Z') && !rest.starts_with('X')),
        Err(_) => false,
    }
}
