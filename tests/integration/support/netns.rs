//! Network namespaces for tests of real links: two namespaces joined by a
//! veth pair ([`NamespacePair`]), packet loss with iptables in the receiving
//! namespace ([`Namespace::add_loss`]), and on top of them two Zenoh sites
//! ([`TwoSites`]): a `zenohd` in each namespace, router B connected to router
//! A over the veth (optionally through `formation delay-proxy`), every
//! formation process a client of its own site's router.
//!
//! Needs root, `ip` and (for loss) `iptables`; without them a test prints
//! `SKIPPED: …` and passes, unless `FORMATION_REQUIRE_NETNS=1` (`.ci/run`
//! sets it), which makes it fail. Processes run inside a namespace through
//! `ip netns exec` (no unsafe `setns` here). Dropping a [`Namespace`] deletes
//! it (and with it its end of the veth pair); dropping [`TwoSites`] kills its
//! routers and proxy first.

use super::{bin, running, Output, Proc};
use std::ffi::{OsStr, OsString};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::Once;
use std::time::{Duration, Instant};

/// Why namespaces cannot be used here (None: they can).
fn missing(iptables: bool) -> Option<String> {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let uid = status.lines().find_map(|l| l.strip_prefix("Uid:")).and_then(|l| l.split_whitespace().next());
    if uid != Some("0") {
        return Some(format!("network-namespace tests need root (uid {})", uid.unwrap_or("?")));
    }
    let works = |program: &str, arg: &str| {
        Command::new(program).arg(arg).stdout(Stdio::null()).stderr(Stdio::null()).status().is_ok_and(|s| s.success())
    };
    if !works("ip", "-V") {
        return Some("no `ip` (iproute2) on PATH".into());
    }
    if iptables && !works("iptables", "-V") {
        return Some("no `iptables` on PATH (apt-get install iptables)".into());
    }
    None
}

/// True if network-namespace tests can run here (root, `ip`, and `iptables`
/// when `iptables`). Otherwise prints a loud `SKIPPED:` line and returns
/// false, or panics when `FORMATION_REQUIRE_NETNS` is set.
pub fn available(iptables: bool) -> bool {
    let Some(why) = missing(iptables) else { return true };
    assert!(std::env::var_os("FORMATION_REQUIRE_NETNS").is_none(), "FORMATION_REQUIRE_NETNS is set but {why}");
    eprintln!("SKIPPED: {why}");
    false
}

/// Runs `program args`, panicking with its stderr unless it exits 0; its stdout.
fn must(program: &str, args: &[&str]) -> String {
    let out = Command::new(program)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .unwrap_or_else(|e| panic!("{program} {}: cannot start: {e}", args.join(" ")));
    assert!(
        out.status.success(),
        "{program} {}: {}\n{}",
        args.join(" "),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Deletes namespaces `fa-<pid>-<n>` / `fb-<pid>-<n>` left behind by test
/// processes that no longer run (killed before their `Drop`). Once per process.
fn remove_stale() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let Ok(out) = Command::new("ip").args(["netns", "list"]).output() else { return };
        for line in String::from_utf8_lossy(&out.stdout).lines() {
            let Some(name) = line.split_whitespace().next() else { continue };
            let Some(rest) = name.strip_prefix("fa-").or_else(|| name.strip_prefix("fb-")) else { continue };
            let Some(pid) = rest.split('-').next().and_then(|p| p.parse::<u32>().ok()) else { continue };
            if pid != std::process::id() && !running(pid) {
                let _ = Command::new("ip").args(["netns", "del", name]).status();
            }
        }
    });
}

/// One network namespace, deleted when dropped.
#[derive(Debug)]
pub struct Namespace {
    name: String,
    /// Its end of the veth pair.
    pub iface: String,
    /// Its address on the veth pair (no prefix length).
    pub addr: String,
    /// The loss rule added, if any.
    loss: Option<f64>,
}

impl Namespace {
    fn add(name: String) -> Namespace {
        must("ip", &["netns", "add", &name]);
        Namespace { name, iface: String::new(), addr: String::new(), loss: None }
    }

    /// The namespace's name (for `ip netns exec NAME`).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// `ip netns exec NAME program args…`, to run to completion.
    pub fn command(&self, program: impl AsRef<OsStr>) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.name]).arg(program);
        c
    }

    /// Runs `program args` inside, panicking with its stderr unless it exits 0; its stdout.
    pub fn must(&self, program: &str, args: &[&str]) -> String {
        let mut full = vec!["netns", "exec", &self.name, program];
        full.extend_from_slice(args);
        must("ip", &full)
    }

    /// Starts `program args` inside as a [`Proc`] (killed with its group on drop).
    pub fn spawn<I, S>(&self, program: impl AsRef<OsStr>, args: I, cwd: &Path) -> Proc
    where
        I: IntoIterator<Item = S>,
        S: AsRef<OsStr>,
    {
        let mut full: Vec<OsString> = vec!["netns".into(), "exec".into(), self.name.clone().into()];
        full.push(program.as_ref().to_os_string());
        full.extend(args.into_iter().map(|a| a.as_ref().to_os_string()));
        Proc::spawn_program("ip", full, cwd)
    }

    /// Starts `formation args` inside.
    pub fn spawn_formation<I, S>(&self, args: I, cwd: &Path) -> Proc
    where
        I: IntoIterator<Item = S>,
        S: AsRef<OsStr>,
    {
        self.spawn(bin(), args, cwd)
    }

    /// Waits until something inside accepts TCP on `addr:port` (bash's `/dev/tcp`).
    pub fn wait_listening(&self, addr: &str, port: u16, timeout: Duration, what: &Proc) {
        let until = Instant::now() + timeout;
        let probe = format!("exec 3<>/dev/tcp/{addr}/{port}");
        loop {
            let ok = self
                .command("bash")
                .args(["-c", &probe])
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .status()
                .is_ok_and(|s| s.success());
            if ok {
                return;
            }
            assert!(
                Instant::now() < until,
                "{}: nothing listens on {addr}:{port} in {} after {timeout:?}\n--- stdout ---\n{}\n--- stderr ---\n{}",
                what.what(),
                self.name,
                super::tail(&what.stdout(), 4000),
                super::tail(&what.stderr(), 4000)
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Drops each packet arriving on the veth with `probability` (iptables
    /// `statistic` match on INPUT: loss of what the *other* namespace sends
    /// here; dropping on OUTPUT would fail the sender's sends with EPERM).
    pub fn add_loss(&mut self, probability: f64) {
        let p = format!("{probability}");
        self.must(
            "iptables",
            &[
                "-A",
                "INPUT",
                "-i",
                &self.iface,
                "-m",
                "statistic",
                "--mode",
                "random",
                "--probability",
                &p,
                "-j",
                "DROP",
            ],
        );
        self.loss = Some(probability);
    }

    /// Packets the loss rules of [`Namespace::add_loss`] dropped so far
    /// (`iptables -L INPUT -v -n -x`; 0 without a rule).
    pub fn dropped_packets(&self) -> u64 {
        if self.loss.is_none() {
            return 0;
        }
        let table = self.must("iptables", &["-L", "INPUT", "-v", "-n", "-x"]);
        table
            .lines()
            .filter(|l| l.contains("DROP") && l.contains("statistic"))
            .map(|l| l.split_whitespace().next().and_then(|n| n.parse::<u64>().ok()).expect("iptables packet count"))
            .sum()
    }
}

impl Drop for Namespace {
    fn drop(&mut self) {
        let _ = Command::new("ip").args(["netns", "del", &self.name]).stderr(Stdio::null()).status();
    }
}

/// Two namespaces `a` and `b` joined by a veth pair, `lo` up in both,
/// addresses `10.213.X.1/24` (a) and `10.213.X.2/24` (b).
#[derive(Debug)]
pub struct NamespacePair {
    /// Namespace A (`fa-<pid>-<n>`, veth `veth-a`).
    pub a: Namespace,
    /// Namespace B (`fb-<pid>-<n>`, veth `veth-b`).
    pub b: Namespace,
}

impl NamespacePair {
    /// Creates the pair, unique to this test (`<pid>-<n>`); call after [`available`].
    pub fn create() -> NamespacePair {
        static N: AtomicU32 = AtomicU32::new(0);
        remove_stale();
        let n = N.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        // Each pair is its own network, so the subnet need not be unique; it
        // differs anyway, which makes logs of parallel tests easier to tell apart.
        let subnet = 1 + (pid.wrapping_mul(7).wrapping_add(n)) % 250;
        let mut a = Namespace::add(format!("fa-{pid}-{n}"));
        let mut b = Namespace::add(format!("fb-{pid}-{n}"));
        // Created straight inside the namespaces: no name clash in the root one.
        must(
            "ip",
            &["link", "add", "veth-a", "netns", &a.name, "type", "veth", "peer", "name", "veth-b", "netns", &b.name],
        );
        for (ns, iface, host) in [(&mut a, "veth-a", 1), (&mut b, "veth-b", 2)] {
            ns.iface = iface.to_string();
            ns.addr = format!("10.213.{subnet}.{host}");
            must("ip", &["-n", &ns.name, "addr", "add", &format!("{}/24", ns.addr), "dev", iface]);
            must("ip", &["-n", &ns.name, "link", "set", iface, "up"]);
            must("ip", &["-n", &ns.name, "link", "set", "lo", "up"]);
        }
        NamespacePair { a, b }
    }
}

/// A `formation delay-proxy` between router B and router A.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DelayOptions {
    /// `--delay`, seconds.
    pub delay: f64,
    /// `--jitter`, seconds.
    pub jitter: f64,
    /// `--seed`.
    pub seed: u64,
}

/// What [`TwoSites::start`] sets up besides the two routers.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SiteOptions {
    /// Drop this share of the packets arriving in A over the veth (B → A).
    pub loss_a: Option<f64>,
    /// Drop this share of the packets arriving in B over the veth (A → B).
    pub loss_b: Option<f64>,
    /// Router B reaches router A through a delay proxy running in B
    /// (listening on B's 127.0.0.1, upstream router A over the veth).
    pub delay: Option<DelayOptions>,
    /// The routers are joined by a UDP link as well as the TCP one (one
    /// Zenoh transport of two links, `transport/unicast/max_links` 2 on both
    /// routers): Zenoh sends reliable messages on the TCP link and
    /// best-effort ones (a real-time run's data) on the UDP link. Needs
    /// `delay`: the UDP link goes through a delay proxy of its own
    /// (`formation delay-proxy --udp`, same delay, port [`PROXY_PORT`] too),
    /// started once the TCP link is up (see [`TwoSites::start`]).
    pub udp: bool,
}

/// One of the two sites.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Site {
    /// Namespace A, router A.
    A,
    /// Namespace B, router B.
    B,
}

/// The port every router listens on (each namespace has its own ports).
pub const ROUTER_PORT: u16 = 7447;
/// The port the delay proxy listens on, in B.
pub const PROXY_PORT: u16 = 7448;

/// What `formation delay-proxy` said on exit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProxyReport {
    /// Connections accepted.
    pub connections: u64,
    /// Bytes B → A (client to upstream).
    pub up_bytes: u64,
    /// Bytes A → B.
    pub down_bytes: u64,
}

impl ProxyReport {
    fn parse(stdout: &str) -> Option<ProxyReport> {
        let line = stdout.lines().find(|l| l.starts_with("delay-proxy:") && l.contains(" connections "))?;
        let words: Vec<&str> = line.split_whitespace().collect();
        let before =
            |w: &str| words.iter().position(|x| *x == w).and_then(|i| words.get(i.checked_sub(1)?)?.parse().ok());
        let after = |w: &str| words.iter().position(|x| *x == w).and_then(|i| words.get(i + 1)?.parse().ok());
        Some(ProxyReport { connections: before("connections")?, up_bytes: after("up")?, down_bytes: after("down")? })
    }
}

/// Two Zenoh sites in two namespaces: `zenohd` A listening on A's veth
/// address, `zenohd` B on B's, router B connected to router A (directly, or
/// through a delay proxy in B). Processes started with [`TwoSites::formation`]
/// are clients of their site's router. Fields drop in order: the processes
/// first, the namespaces last.
pub struct TwoSites {
    /// The delay proxy, if [`SiteOptions::delay`].
    pub proxy: Option<Proc>,
    /// The UDP delay proxy, if [`SiteOptions::delay`] and [`SiteOptions::udp`].
    pub udp_proxy: Option<Proc>,
    router_b: Proc,
    router_a: Proc,
    /// `tcp/<A's address>:7447`.
    pub router_a_endpoint: String,
    /// `tcp/<B's address>:7447`.
    pub router_b_endpoint: String,
    /// The namespaces.
    pub pair: NamespacePair,
}

impl TwoSites {
    /// Sets the sites up, or returns None (after a `SKIPPED:` line) where
    /// namespaces, iptables (for loss) or zenohd are missing and not required.
    pub fn start(options: &SiteOptions, cwd: &Path) -> Option<TwoSites> {
        if !available(options.loss_a.is_some() || options.loss_b.is_some()) {
            return None;
        }
        let zenohd = super::zenohd()?;
        let mut pair = NamespacePair::create();
        if let Some(p) = options.loss_a {
            pair.a.add_loss(p);
        }
        if let Some(p) = options.loss_b {
            pair.b.add_loss(p);
        }
        let endpoint = |ns: &Namespace| format!("tcp/{}:{ROUTER_PORT}", ns.addr);
        let (router_a_endpoint, router_b_endpoint) = (endpoint(&pair.a), endpoint(&pair.b));
        // With a UDP link too, both routers admit two links per transport.
        let links: &[&str] = if options.udp { &["--cfg", "transport/unicast/max_links:2"] } else { &[] };
        assert!(options.delay.is_some() || !options.udp, "SiteOptions::udp needs a delay proxy (it orders the links)");
        // Router B's log says when its UDP link is up (zenohd's debug line
        // "New transport link opened … dst: udp/…"), which start waits for.
        const LINK_LOG: &str = "RUST_LOG=info,zenoh_transport::unicast::establishment::open=debug";
        let router = |ns: &Namespace, listen: &[String], connect: &[String]| {
            let mut args: Vec<OsString> = Vec::new();
            if options.udp {
                args.extend([LINK_LOG.into(), zenohd.clone().into()]);
            }
            args.push("--no-multicast-scouting".into());
            args.extend(links.iter().map(Into::into));
            for l in listen {
                args.extend(["-l".into(), l.into()]);
            }
            for c in connect {
                args.extend(["-e".into(), c.into()]);
            }
            let p = if options.udp { ns.spawn("env", args, cwd) } else { ns.spawn(&zenohd, args, cwd) };
            ns.wait_listening(&ns.addr, ROUTER_PORT, Duration::from_secs(30), &p);
            p
        };
        let mut listen_a = vec![router_a_endpoint.clone()];
        if options.udp {
            listen_a.push(format!("udp/{}:{ROUTER_PORT}", pair.a.addr));
        }
        let router_a = router(&pair.a, &listen_a, &[]);
        let delay_proxy = |d: DelayOptions, udp: bool| {
            let mut args = crate::args![
                "delay-proxy",
                "--listen",
                format!("127.0.0.1:{PROXY_PORT}"),
                "--connect",
                format!("{}:{ROUTER_PORT}", pair.a.addr),
                "--delay",
                d.delay.to_string(),
                "--jitter",
                d.jitter.to_string(),
                "--seed",
                d.seed.to_string()
            ];
            if udp {
                args.extend(crate::args!["--udp"]);
            }
            let p = pair.b.spawn_formation(args, cwd);
            let ready = p.wait_stdout(Duration::from_secs(30), |l| l.starts_with("delay-proxy: listening on"));
            assert!(ready.is_some(), "the delay proxy did not start:\n{}", p.stderr());
            p
        };
        let proxy = options.delay.map(|d| delay_proxy(d, false));
        let upstream = match proxy {
            Some(_) => format!("127.0.0.1:{PROXY_PORT}"),
            None => format!("{}:{ROUTER_PORT}", pair.a.addr),
        };
        let mut connect_b = vec![format!("tcp/{upstream}")];
        if options.udp {
            connect_b.push(format!("udp/{upstream}"));
        }
        let router_b = router(&pair.b, std::slice::from_ref(&router_b_endpoint), &connect_b);
        let mut udp_proxy = None;
        if let (true, Some(d)) = (options.udp, options.delay) {
            // The TCP link must be the transport's first: while a link is
            // alone, every message takes it, and Zenoh does not order
            // messages across links. With the UDP link first, the routers'
            // own messages sent on it were overtaken by later ones on TCP
            // ("Received LinkState … with unknown link mapping 0", "Received
            // router declaration with unknown routing context id 0" in
            // router A's log) and the run never started (3 of 10 runs). So
            // the UDP proxy starts only once the TCP link is up: router B's
            // UDP connect fails until then and is retried (every 1-4 s).
            let link_up = |proto: &str| {
                let dst = format!("dst: {proto}/");
                let up = router_b.wait_stdout(Duration::from_secs(60), |l| {
                    l.contains("New transport link opened") && l.contains(&dst)
                });
                assert!(up.is_some(), "router B's {proto} link to router A did not open:\n{}", router_b.stdout());
            };
            link_up("tcp");
            udp_proxy = Some(delay_proxy(d, true));
            link_up("udp");
        }
        Some(TwoSites { proxy, udp_proxy, router_b, router_a, router_a_endpoint, router_b_endpoint, pair })
    }

    /// A site's namespace.
    pub fn namespace(&self, site: Site) -> &Namespace {
        match site {
            Site::A => &self.pair.a,
            Site::B => &self.pair.b,
        }
    }

    /// A site's router endpoint.
    pub fn endpoint(&self, site: Site) -> &str {
        match site {
            Site::A => &self.router_a_endpoint,
            Site::B => &self.router_b_endpoint,
        }
    }

    /// Starts `formation ARGS --mode client --connect <site's router>` in the site's namespace.
    pub fn formation<I, S>(&self, site: Site, args: I, cwd: &Path) -> Proc
    where
        I: IntoIterator<Item = S>,
        S: AsRef<OsStr>,
    {
        let mut all: Vec<OsString> = args.into_iter().map(|a| a.as_ref().to_os_string()).collect();
        all.extend(crate::args!["--mode", "client", "--connect", self.endpoint(site)]);
        self.namespace(site).spawn_formation(all, cwd)
    }

    /// Starts a leader or agent of a real-time run in `site`, like
    /// [`TwoSites::formation`], on Zenoh's own thread pools
    /// (`ZENOH_RUNTIME='()'`): started by hand, it cannot know the plant's
    /// clock before Zenoh starts, and docs/realtime.md says to start it so.
    pub fn formation_realtime<I, S>(&self, site: Site, args: I, cwd: &Path) -> Proc
    where
        I: IntoIterator<Item = S>,
        S: AsRef<OsStr>,
    {
        let mut all: Vec<OsString> = crate::args!["ZENOH_RUNTIME=()", bin()];
        all.extend(args.into_iter().map(|a| a.as_ref().to_os_string()));
        all.extend(crate::args!["--mode", "client", "--connect", self.endpoint(site)]);
        self.namespace(site).spawn("env", all, cwd)
    }

    /// Packets the site's loss rule dropped so far (0 without one).
    pub fn dropped_packets(&self, site: Site) -> u64 {
        self.namespace(site).dropped_packets()
    }

    /// Stops the delay proxy (SIGTERM) and returns its exit output and counters.
    pub fn stop_proxy(&mut self) -> (Output, ProxyReport) {
        let proxy = self.proxy.take().expect("these sites have no delay proxy");
        Self::stop(proxy)
    }

    /// Stops the UDP delay proxy, as [`TwoSites::stop_proxy`] (chunks: datagrams).
    pub fn stop_udp_proxy(&mut self) -> (Output, ProxyReport) {
        let proxy = self.udp_proxy.take().expect("these sites have no UDP delay proxy");
        Self::stop(proxy)
    }

    fn stop(proxy: Proc) -> (Output, ProxyReport) {
        assert!(super::signal(proxy.pid() as i32, "TERM"), "cannot signal the delay proxy");
        let out = proxy.finish(Duration::from_secs(10));
        out.assert_success("formation delay-proxy after SIGTERM");
        let report = ProxyReport::parse(&out.stdout)
            .unwrap_or_else(|| panic!("no counters in the delay proxy's output:\n{}", out.stdout));
        (out, report)
    }

    /// The routers' output so far (for failure messages).
    pub fn router_logs(&self) -> String {
        format!(
            "--- router A ---\n{}{}\n--- router B ---\n{}{}",
            super::tail(&self.router_a.stdout(), 3000),
            super::tail(&self.router_a.stderr(), 3000),
            super::tail(&self.router_b.stdout(), 3000),
            super::tail(&self.router_b.stderr(), 3000)
        )
    }
}
