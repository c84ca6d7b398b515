//! Building the Zenoh configuration of our processes.
//!
//! Every process (plant, leader, agents, `formation tap`) opens its session
//! from a [`ZenohOptions`], which the CLI fills from its flags. The resulting
//! [`zenoh::Config`] always disables multicast scouting (unreliable in
//! containers and CI): peers find each other through explicit `listen` /
//! `connect` endpoints and Zenoh's gossip, clients through a router.
//!
//! A Zenoh configuration file (`--zenoh-config FILE`, Zenoh's own JSON5
//! format: TLS, user/password, transport tuning) is the base the rest is
//! merged onto. Precedence, lowest first: Zenoh's defaults, formation's
//! defaults (no multicast, fast connect retry, client connect timeout, no
//! listener), the file, the explicit flags (mode and endpoints; see
//! [`ConfigFile`]).

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use zenoh::pubsub::Publisher;
use zenoh::qos::{CongestionControl, Reliability};
use zenoh::Wait;

/// A Zenoh call failed: the one error every process reports for it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("zenoh: {0}")]
pub struct ZenohError(pub String);

/// Wraps any Zenoh error (`map_err(zerr)`).
pub fn zerr(e: impl fmt::Display) -> ZenohError {
    ZenohError(e.to_string())
}

/// The one publisher configuration of every process: reliable (Zenoh's
/// default), blocking on congestion (lockstep must not lose a message),
/// express (no batching delay), tagged with `encoding`.
pub fn publisher(
    session: &zenoh::Session,
    key: String,
    encoding: zenoh::bytes::Encoding,
) -> Result<Publisher<'static>, ZenohError> {
    declare(session, key, encoding, CongestionControl::Block, Reliability::Reliable)
}

/// A real-time run's data publisher: as [`publisher`], but it drops on
/// congestion instead of blocking, so a stalled link (TCP resending over a
/// lossy one) cannot stop the plant's tick inside a put: a real-time process
/// waits for nothing, and the newest message wins anyway. For the same
/// reason it is best-effort: where a transport has a best-effort link as
/// well as a reliable one (Zenoh picks a link by the message's reliability:
/// e.g. routers joined by `tcp/` and `udp/` links with
/// `transport/unicast/max_links` 2), its messages take the best-effort one,
/// where a lost packet loses one message instead of stalling the stream
/// behind it (docs/realtime.md). Over a single link nothing changes.
pub fn realtime_publisher(
    session: &zenoh::Session,
    key: String,
    encoding: zenoh::bytes::Encoding,
) -> Result<Publisher<'static>, ZenohError> {
    declare(session, key, encoding, CongestionControl::Drop, Reliability::BestEffort)
}

fn declare(
    session: &zenoh::Session,
    key: String,
    encoding: zenoh::bytes::Encoding,
    congestion: CongestionControl,
    reliability: Reliability,
) -> Result<Publisher<'static>, ZenohError> {
    session
        .declare_publisher(key)
        .congestion_control(congestion)
        .reliability(reliability)
        .express(true)
        .encoding(encoding)
        .wait()
        .map_err(zerr)
}

/// Zenoh's thread pools for a lockstep formation process unless
/// `ZENOH_RUNTIME` says otherwise: all five pools (rx, tx, net, acc, app)
/// handed over to one tokio runtime with one worker, instead of Zenoh's six
/// workers in five runtimes. `launch` puts a few dozen processes on one
/// host, where thread wake-ups are what a step costs, and each of the
/// default's pools woke for the step's messages. Measured
/// (docs/performance.md): kernel context switches per lockstep step
/// 192 → 104 at N = 16 (71 → 40 at N = 4), N = 64 agent processes 73 → 93
/// steps/s, the ping-pong round trip 160 → 120 µs.
pub const SHARED_RUNTIME: &str =
    "(app:(worker_threads:1),net:(handover:app),acc:(handover:app),tx:(handover:app),rx:(handover:app))";

/// Zenoh's own pools (every parameter at its default), for real-time runs:
/// one worker for everything lets one slow task stall every message of the
/// process, and a real-time tick cannot wait (a run with the shared pool
/// once stalled ~50 ms; docs/performance.md).
pub const ZENOH_DEFAULT_RUNTIME: &str = "()";

/// Sets `ZENOH_RUNTIME`, unless the user set it, to [`SHARED_RUNTIME`]
/// (`shared`) or to [`ZENOH_DEFAULT_RUNTIME`], for this process and every
/// process it starts. Call it in `main` before any thread exists (Zenoh
/// reads the variable once, at its first use).
pub fn choose_zenoh_runtime(shared: bool) {
    if std::env::var_os("ZENOH_RUNTIME").is_none() {
        std::env::set_var("ZENOH_RUNTIME", if shared { SHARED_RUNTIME } else { ZENOH_DEFAULT_RUNTIME });
    }
}

/// How long a client waits for its router in [`zenoh::open`], in milliseconds.
pub const CLIENT_CONNECT_TIMEOUT_MS: u64 = 5_000;

/// The `connect/retry` object set for every session: first retry after
/// 100 ms, doubling up to 500 ms (Zenoh's default starts at 1 s, which made a
/// mesh form ~4 s after a late seed instead of ~0.2 s).
pub const CONNECT_RETRY_JSON5: &str = "{period_init_ms:100,period_max_ms:500,period_increase_factor:2}";

/// Zenoh session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Mode {
    /// Peer-to-peer: listen and/or connect to other peers (the default).
    #[default]
    Peer,
    /// Client of a Zenoh router (`zenohd`), which must be given in `connect`.
    Client,
}

impl Mode {
    /// `"peer"` or `"client"`, as Zenoh spells it.
    pub fn as_str(&self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
        }
    }
}

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Mode {
    type Err = SessionError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "peer" => Ok(Mode::Peer),
            "client" => Ok(Mode::Client),
            other => Err(SessionError::UnknownMode(other.to_owned())),
        }
    }
}

/// A Zenoh configuration file (JSON5), read and checked once, at startup.
///
/// What the file sets wins over formation's defaults; the mode and the
/// endpoints in [`ZenohOptions`] win over the file. A file that names a mode
/// or endpoints is what those fields default to when the flags do not say
/// (see [`ConfigFile::mode`], [`ConfigFile::endpoints`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigFile {
    path: PathBuf,
    text: String,
    tree: serde_json::Value,
}

impl ConfigFile {
    /// Reads `path` and checks it is a Zenoh 1.10 configuration for a peer
    /// or a client (errors name the file and what is wrong).
    pub fn load(path: &Path) -> Result<Self, SessionError> {
        let bad = |reason: String| SessionError::ConfigFile { path: path.to_path_buf(), reason };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let tree: serde_json::Value = json5::from_str(&text).map_err(|e| bad(e.to_string()))?;
        if !tree.is_object() {
            return Err(bad("not a JSON5 object".into()));
        }
        zenoh::Config::from_json5(&text).map_err(|e| bad(format!("not a zenoh 1.10 configuration: {e}")))?;
        let file = Self { path: path.to_path_buf(), text, tree };
        match file.tree.get("mode").map(|m| m.as_str().map(str::parse::<Mode>)) {
            None | Some(Some(Ok(_))) => Ok(file),
            _ => Err(bad(format!(
                "`mode` = {}: a formation process is a \"peer\" or a \"client\" (routers are zenohd)",
                file.tree["mode"]
            ))),
        }
    }

    /// The file's path, as given.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The mode the file sets, if any.
    pub fn mode(&self) -> Option<Mode> {
        self.tree.get("mode").and_then(|m| m.as_str()).and_then(|m| m.parse().ok())
    }

    /// The file's `listen/endpoints` and `connect/endpoints`, when it names
    /// any endpoint at all (then the flags' defaults do not apply).
    pub fn endpoints(&self) -> Option<(Vec<String>, Vec<String>)> {
        let list = |section: &str| -> Vec<String> {
            let endpoints = self.tree.get(section).and_then(|s| s.get("endpoints"));
            endpoints
                .and_then(|e| e.as_array())
                .map(|a| a.iter().filter_map(|v| v.as_str().map(str::to_owned)).collect())
                .unwrap_or_default()
        };
        let (listen, connect) = (list("listen"), list("connect"));
        (!listen.is_empty() || !connect.is_empty()).then_some((listen, connect))
    }

    /// Whether the file sets `key` (`/`-separated, as Zenoh spells keys).
    fn sets(&self, key: &str) -> bool {
        self.tree.pointer(&format!("/{key}")).is_some()
    }
}

/// Zenoh connection options of one process (plain fields; the CLI maps its
/// flags onto them).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ZenohOptions {
    /// Peer or client.
    pub mode: Mode,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447` or
    /// `unixsock-stream//tmp/formation.sock`. Empty means *no* listener (not
    /// Zenoh's default `tcp/[::]:0`, which binds every interface). Peers other
    /// than the seed may listen on port 0 (`tcp/127.0.0.1:0`) so that gossip
    /// can connect the others to them. Must be empty in client mode.
    pub listen: Vec<String>,
    /// Endpoints to connect to: the seed peer(s), or the router in client mode.
    pub connect: Vec<String>,
    /// The Zenoh configuration file these options are merged onto.
    pub base: Option<ConfigFile>,
}

/// Why a session could not be configured or opened.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SessionError {
    /// Zenoh rejected a configuration value (e.g. a malformed endpoint).
    #[error("zenoh config `{key}` = {value}: {reason}")]
    Config {
        /// Configuration key.
        key: &'static str,
        /// The JSON5 value that was inserted.
        value: String,
        /// Zenoh's message.
        reason: String,
    },
    /// A mode string other than `peer` or `client`.
    #[error("unknown zenoh mode {0:?} (expected \"peer\" or \"client\")")]
    UnknownMode(String),
    /// A peer with neither listen nor connect endpoints could reach no one.
    #[error("a zenoh peer needs at least one listen or connect endpoint")]
    NoEndpoints,
    /// Client mode with no router to connect to.
    #[error("zenoh client mode needs at least one connect endpoint (the router)")]
    ClientWithoutConnect,
    /// An endpoint whose protocol this build does not support (Zenoh accepts
    /// it in the config and only fails when opening).
    #[error("endpoint {endpoint:?}: protocol {protocol:?} is not supported (use one of {SUPPORTED_PROTOCOLS:?})")]
    UnsupportedProtocol {
        /// The endpoint as given.
        endpoint: String,
        /// Its protocol.
        protocol: String,
    },
    /// Client mode with listen endpoints (clients do not accept connections).
    #[error("zenoh client mode does not listen; remove the listen endpoints {0:?}")]
    ClientListen(Vec<String>),
    /// A Zenoh configuration file that cannot be used.
    #[error("zenoh config file {}: {reason}", path.display())]
    ConfigFile {
        /// The file as given.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// `zenoh::open` failed (e.g. the port is taken, or no router answered in time).
    #[error("opening the zenoh session failed: {0}")]
    Open(String),
}

/// Link protocols compiled into this build: the workspace's zenoh features
/// `transport_tcp`, `transport_unixsock-stream` and `transport_tls` (the
/// session tests open a listener on each, so this list cannot outgrow them).
pub const SUPPORTED_PROTOCOLS: &[&str] = &["tcp", "unixsock-stream", "tls"];

/// `tcp/127.0.0.1:<port>`: a loopback TCP endpoint (tests bind only to 127.0.0.1).
pub fn loopback_endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

impl ZenohOptions {
    /// A peer listening on `listen` and connecting to `connect`.
    pub fn peer(listen: Vec<String>, connect: Vec<String>) -> Self {
        Self { mode: Mode::Peer, listen, connect, base: None }
    }

    /// A client of the router(s) at `connect`.
    pub fn client(connect: Vec<String>) -> Self {
        Self { mode: Mode::Client, listen: Vec::new(), connect, base: None }
    }

    /// These options merged onto the configuration file `base`.
    pub fn with_base(self, base: Option<ConfigFile>) -> Self {
        Self { base, ..self }
    }

    /// The Zenoh configuration for these options.
    ///
    /// Starts from the file in `base`, if any. Sets `mode`,
    /// `listen/endpoints` and `connect/endpoints`, and, unless the file sets
    /// them, `scouting/multicast/enabled = false` and `connect/retry` =
    /// [`CONNECT_RETRY_JSON5`]; for clients also `connect/timeout_ms` =
    /// [`CLIENT_CONNECT_TIMEOUT_MS`] (Zenoh's default 0 fails at once if the
    /// router is not up yet). Endpoints are validated by Zenoh here.
    pub fn to_config(&self) -> Result<zenoh::Config, SessionError> {
        match self.mode {
            Mode::Peer if self.listen.is_empty() && self.connect.is_empty() => return Err(SessionError::NoEndpoints),
            Mode::Client if self.connect.is_empty() => return Err(SessionError::ClientWithoutConnect),
            Mode::Client if !self.listen.is_empty() => return Err(SessionError::ClientListen(self.listen.clone())),
            _ => {}
        }
        let mut config = match &self.base {
            Some(file) => zenoh::Config::from_json5(&file.text)
                .map_err(|e| SessionError::ConfigFile { path: file.path.clone(), reason: e.to_string() })?,
            None => zenoh::Config::default(),
        };
        let file_sets = |key: &str| self.base.as_ref().is_some_and(|f| f.sets(key));
        // Zenoh's own parse comes with `insert_json5` below; this only catches
        // protocols that would pass it and fail later in `open`.
        for endpoint in self.listen.iter().chain(&self.connect) {
            if let Some((protocol, _)) = endpoint.split_once('/') {
                if !protocol.is_empty() && !SUPPORTED_PROTOCOLS.contains(&protocol) {
                    return Err(SessionError::UnsupportedProtocol {
                        endpoint: endpoint.clone(),
                        protocol: protocol.to_owned(),
                    });
                }
            }
        }
        let mut insert = |key: &'static str, value: String| {
            config.insert_json5(key, &value).map_err(|e| SessionError::Config { key, reason: e.to_string(), value })
        };
        insert("mode", json_string(self.mode.as_str()))?;
        insert("listen/endpoints", json_strings(&self.listen))?;
        insert("connect/endpoints", json_strings(&self.connect))?;
        if !file_sets("scouting/multicast/enabled") {
            insert("scouting/multicast/enabled", "false".into())?;
        }
        // `connect/retry` is one struct: its fields cannot be inserted alone.
        if !file_sets("connect/retry") {
            insert("connect/retry", CONNECT_RETRY_JSON5.into())?;
        }
        if self.mode == Mode::Client && !file_sets("connect/timeout_ms") {
            insert("connect/timeout_ms", CLIENT_CONNECT_TIMEOUT_MS.to_string())?;
        }
        Ok(config)
    }

    /// Builds the configuration and opens the session (blocking, `zenoh::Wait`).
    ///
    /// Call from a plain thread or a multi-thread tokio runtime (a
    /// `current_thread` runtime panics inside Zenoh). Close the session with
    /// `session.close().wait()` before the process exits.
    pub fn open(&self) -> Result<zenoh::Session, SessionError> {
        let config = self.to_config()?;
        zenoh::open(config).wait().map_err(|e| SessionError::Open(e.to_string()))
    }
}

fn json_string(s: &str) -> String {
    serde_json::Value::from(s).to_string()
}

fn json_strings(v: &[String]) -> String {
    serde_json::Value::from(v.to_vec()).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::{self, WireMessage};
    use crate::keys::{self, Process, RunId, Topic};
    use formation_core::messages::AgentState;
    use std::sync::mpsc;
    use std::time::{Duration, Instant};
    use zenoh::sample::SampleKind;
    use zenoh::Wait;

    /// Runs `f` on its own thread and fails the test if it takes longer than
    /// `limit`, so a Zenoh hang cannot hang the test suite.
    fn with_deadline<F: FnOnce() + Send + 'static>(limit: Duration, f: F) {
        let (tx, rx) = mpsc::channel();
        let handle = std::thread::spawn(move || {
            f();
            let _ = tx.send(());
        });
        match rx.recv_timeout(limit) {
            Ok(()) => handle.join().unwrap(),
            // The closure panicked: re-raise its panic.
            Err(mpsc::RecvTimeoutError::Disconnected) => std::panic::resume_unwind(handle.join().unwrap_err()),
            Err(mpsc::RecvTimeoutError::Timeout) => panic!("test exceeded {limit:?}"),
        }
    }

    fn free_loopback_port() -> u16 {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    }

    #[test]
    fn loopback_endpoint_format() {
        assert_eq!(loopback_endpoint(7447), "tcp/127.0.0.1:7447");
    }

    #[test]
    fn mode_parse_and_display() {
        assert_eq!("peer".parse::<Mode>().unwrap(), Mode::Peer);
        assert_eq!("client".parse::<Mode>().unwrap(), Mode::Client);
        assert!(matches!(
            "router".parse::<Mode>(),
            Err(SessionError::UnknownMode(m)) if m == "router"
        ));
        assert_eq!(Mode::Client.to_string(), "client");
        assert_eq!(Mode::default(), Mode::Peer);
    }

    #[test]
    fn peer_config_values() {
        let opts =
            ZenohOptions::peer(vec![loopback_endpoint(7501)], vec![loopback_endpoint(7502), loopback_endpoint(7503)]);
        let c = opts.to_config().unwrap();
        assert_eq!(c.get_json("mode").unwrap(), r#""peer""#);
        assert_eq!(c.get_json("listen/endpoints").unwrap(), r#"["tcp/127.0.0.1:7501"]"#);
        assert_eq!(c.get_json("connect/endpoints").unwrap(), r#"["tcp/127.0.0.1:7502","tcp/127.0.0.1:7503"]"#);
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        let retry: serde_json::Value = serde_json::from_str(&c.get_json("connect/retry").unwrap()).unwrap();
        assert_eq!(retry["period_init_ms"], 100);
        assert_eq!(retry["period_max_ms"], 500);
        assert_eq!(retry["period_increase_factor"], 2.0);
        // Peers keep Zenoh's connect timeout (background retry).
        assert_eq!(c.get_json("connect/timeout_ms").unwrap(), "null");
        // A non-seed peer with only a connect endpoint has no listener at all.
        let c = ZenohOptions::peer(vec![], vec![loopback_endpoint(7502)]).to_config().unwrap();
        assert_eq!(c.get_json("listen/endpoints").unwrap(), "[]");
    }

    #[test]
    fn client_config_values() {
        let c = ZenohOptions::client(vec![loopback_endpoint(7447)]).to_config().unwrap();
        assert_eq!(c.get_json("mode").unwrap(), r#""client""#);
        assert_eq!(c.get_json("connect/endpoints").unwrap(), r#"["tcp/127.0.0.1:7447"]"#);
        assert_eq!(c.get_json("connect/timeout_ms").unwrap(), CLIENT_CONNECT_TIMEOUT_MS.to_string());
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
    }

    #[test]
    fn invalid_options_are_errors() {
        assert_eq!(ZenohOptions::peer(vec![], vec![]).to_config().err(), Some(SessionError::NoEndpoints));
        assert_eq!(ZenohOptions::client(vec![]).to_config().err(), Some(SessionError::ClientWithoutConnect));
        let opts = ZenohOptions {
            mode: Mode::Client,
            listen: vec![loopback_endpoint(1)],
            connect: vec![loopback_endpoint(2)],
            base: None,
        };
        assert!(matches!(opts.to_config(), Err(SessionError::ClientListen(_))));
        for bad in ["udp/127.0.0.1:1", "quic/127.0.0.1:1", "ws/127.0.0.1:1"] {
            let err = ZenohOptions::peer(vec![], vec![bad.into()]).to_config().unwrap_err();
            assert!(
                matches!(&err, SessionError::UnsupportedProtocol { endpoint, .. } if endpoint == bad),
                "{bad:?}: {err:?}"
            );
        }
        for bad in ["127.0.0.1:7447", "/127.0.0.1:1", "", "tcp", "tcp/"] {
            let err = ZenohOptions::peer(vec![bad.into()], vec![]).to_config().unwrap_err();
            assert!(matches!(err, SessionError::Config { key: "listen/endpoints", .. }), "{bad:?}: {err:?}");
        }
        // Quotes in endpoints are escaped, not injected into the JSON5.
        // (Zenoh checks only the endpoint syntax here; the address fails at open.)
        let tricky = r#"tcp/x"],"y"#;
        let c = ZenohOptions::peer(vec![], vec![tricky.into()]).to_config().unwrap();
        let got: Vec<String> = serde_json::from_str(&c.get_json("connect/endpoints").unwrap()).unwrap();
        assert_eq!(got, [tricky]);
    }

    fn config_file(name: &str, text: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("formation-session-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        path
    }

    /// Zenoh's defaults < formation's < the file < the flags.
    #[test]
    fn a_config_file_is_merged_under_the_flags() {
        let path = config_file(
            "merge.json5",
            r#"{ // a comment, as JSON5 allows
                mode: "client",
                connect: { endpoints: ["tcp/127.0.0.1:9"] },
                scouting: { multicast: { enabled: true } },
                transport: { link: { tx: { batch_size: 8192 } } },
            }"#,
        );
        let file = ConfigFile::load(&path).unwrap();
        assert_eq!(file.mode(), Some(Mode::Client));
        assert_eq!(file.endpoints(), Some((vec![], vec!["tcp/127.0.0.1:9".to_string()])));
        let c = ZenohOptions::peer(vec![loopback_endpoint(7501)], vec![])
            .with_base(Some(file.clone()))
            .to_config()
            .unwrap();
        // The flags win: mode and endpoints.
        assert_eq!(c.get_json("mode").unwrap(), r#""peer""#);
        assert_eq!(c.get_json("listen/endpoints").unwrap(), r#"["tcp/127.0.0.1:7501"]"#);
        assert_eq!(c.get_json("connect/endpoints").unwrap(), "[]");
        // The file wins over formation's defaults, and keeps what it alone sets.
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "true");
        assert_eq!(c.get_json("transport/link/tx/batch_size").unwrap(), "8192");
        // Formation's defaults fill what the file does not set.
        let retry: serde_json::Value = serde_json::from_str(&c.get_json("connect/retry").unwrap()).unwrap();
        assert_eq!(retry["period_init_ms"], 100);
        let c = ZenohOptions::client(vec![loopback_endpoint(9)]).with_base(Some(file)).to_config().unwrap();
        assert_eq!(c.get_json("connect/timeout_ms").unwrap(), CLIENT_CONNECT_TIMEOUT_MS.to_string());
    }

    #[test]
    fn a_bad_config_file_is_an_error_naming_it() {
        let missing = std::env::temp_dir().join("formation-no-such-config.json5");
        let cases = [
            (missing, "No such file"),
            (config_file("syntax.json5", "{ mode: "), ""),
            (config_file("array.json5", "[1, 2]"), "not a JSON5 object"),
            (config_file("unknown.json5", "{ no_such_section: { a: 1 } }"), "not a zenoh 1.10 configuration"),
            (config_file("router.json5", r#"{ mode: "router" }"#), "routers are zenohd"),
        ];
        for (path, why) in cases {
            let err = ConfigFile::load(&path).unwrap_err();
            let text = err.to_string();
            assert!(matches!(&err, SessionError::ConfigFile { path: p, .. } if *p == path), "{text}");
            assert!(text.contains(&path.display().to_string()) && text.contains(why), "{text}");
        }
    }

    #[test]
    fn client_without_router_fails_to_open() {
        with_deadline(Duration::from_secs(30), || {
            let port = free_loopback_port();
            let start = Instant::now();
            let err = ZenohOptions::client(vec![loopback_endpoint(port)]).open().unwrap_err();
            assert!(matches!(err, SessionError::Open(_)), "{err:?}");
            // It waited for the router (retrying) rather than failing at once.
            assert!(start.elapsed() >= Duration::from_millis(1_000), "{err}");
        });
    }

    #[test]
    fn two_peers_on_loopback_exchange_an_agent_state() {
        with_deadline(Duration::from_secs(60), || {
            let run = RunId::new("session-test").unwrap();
            let port = free_loopback_port();
            let seed = ZenohOptions::peer(vec![loopback_endpoint(port)], vec![]).open().unwrap();
            let other = ZenohOptions::peer(vec![], vec![loopback_endpoint(port)]).open().unwrap();

            // Agent 2 (on `seed`): subscriber first, then its liveliness token.
            let state_key = keys::agent_state(&run, 2);
            let sub = seed.declare_subscriber(&state_key).wait().unwrap();
            let token = seed.liveliness().declare_token(keys::alive(&run, Process::Agent(2))).wait().unwrap();

            // Plant (on `other`): wait for agent 2's token before publishing.
            let alive_sub = other.liveliness().declare_subscriber(keys::alive_all(&run)).history(true).wait().unwrap();
            let deadline = Instant::now() + Duration::from_secs(20);
            loop {
                let sample = alive_sub
                    .recv_deadline(deadline)
                    .unwrap()
                    .expect("agent 2's liveliness token did not arrive in 20 s");
                let parsed = keys::parse(sample.key_expr().as_str());
                if sample.kind() == SampleKind::Put && parsed == Some((run.clone(), Topic::Alive(Process::Agent(2)))) {
                    break;
                }
            }

            let publisher = other
                .declare_publisher(&state_key)
                .encoding(codec::zenoh_encoding::<AgentState>())
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .express(true)
                .wait()
                .unwrap();
            let msg = AgentState { step: 7, t: 0.07, agent: 2, p: vec![1.0, 2.0], v: vec![-0.5, 0.25] };
            publisher.put(codec::encode(&msg)).wait().unwrap();

            let sample =
                sub.recv_timeout(Duration::from_secs(10)).unwrap().expect("the AgentState did not arrive in 10 s");
            assert_eq!(sample.key_expr().as_str(), state_key);
            let encoding = sample.encoding().to_string();
            assert_eq!(encoding, AgentState::ENCODING);
            let got: AgentState = codec::decode_checked(&encoding, &sample.payload().to_bytes()).unwrap();
            assert_eq!(got, msg);

            // Dropping agent 2's token is seen as a Delete by the plant.
            token.undeclare().wait().unwrap();
            let deadline = Instant::now() + Duration::from_secs(10);
            loop {
                let sample =
                    alive_sub.recv_deadline(deadline).unwrap().expect("agent 2's token Delete did not arrive in 10 s");
                if sample.kind() == SampleKind::Delete {
                    assert_eq!(sample.key_expr().as_str(), keys::alive(&run, Process::Agent(2)));
                    break;
                }
            }

            drop(publisher);
            drop(alive_sub);
            drop(sub);
            other.close().wait().unwrap();
            seed.close().wait().unwrap();
        });
    }
}
