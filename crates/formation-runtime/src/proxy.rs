//! `formation delay-proxy`: a user-space TCP (or UDP) proxy that delays
//! every byte it forwards, for links where the kernel has no `netem`
//! (docs/realtime.md, "Real links: delay and loss across network namespaces").
//!
//! **UDP** (`--udp`, [`Transport::Udp`]): each datagram is held like a TCP
//! chunk (same schedule, kept in order per client and direction) and sent
//! on as one datagram; nothing is resent, merged or split. Each client
//! address gets an upstream socket of its own (connected to `--connect`),
//! whose replies go back to that client from the listening socket; a client
//! silent both ways for [`UDP_IDLE`] is forgotten. A datagram that cannot be
//! queued or sent is dropped and counted ([`ProxyStats::dropped`]).
//!
//! It listens on one address; for each accepted connection it opens one to
//! the upstream address and forwards both directions. Each chunk it reads is
//! written out `delay + jitter·u` later, `u` uniform in [0, 1) from a seeded
//! ChaCha8 generator (one stream per connection and direction, so a seed
//! gives the same schedule every time). Bytes are never reordered within a
//! direction: a chunk's due time is the later of its own and the previous
//! chunk's ([`DelaySchedule`]). A half-close (EOF) is forwarded as a
//! half-close once the bytes before it are out; an error in either direction
//! closes both sockets of the pair. Connections, bytes and chunks are counted
//! per direction ([`ProxyStats`]) and logged with `tracing`.
//!
//! **Resolution.** tokio's timer wheel ticks in whole milliseconds and
//! rounds a deadline *up* to its next tick, and a request/response exchange
//! falls into step with the ticks: with `sleep_until(due)` alone a 2 ms delay
//! added p50 3.13 ms, p99 3.48 ms one way, 0.1 ms added 1.19 ms, 0.5 ms
//! added 1.75 ms (about `delay + 1.1 ms`: too coarse below a few
//! milliseconds). So the wait sleeps on tokio's timer only until 1.5 ms
//! before the due time and the rest in `std::thread::sleep` (nanosleep,
//! inside `block_in_place`). Measured then on a 2-core machine, 64 B echo
//! over loopback, extra one-way latency over a direct connection, 1000
//! round trips (`cargo test --release -p formation-runtime proxy::tests::measure
//! -- --ignored --nocapture`, three runs): delay 2 ms → p50 2.17–2.21 ms,
//! p99 2.3–3.4 ms; 1 ms → p50 1.17 ms, p99 1.3–1.9 ms; 0.5 ms → p50 0.64 ms;
//! 0.1 ms → p50 0.19 ms; 5 ms → p50 5.2 ms, p99 6.6 ms;
//! 0 → no timer, < 0.03 ms. The added delay is never less than `delay` (each
//! chunk waits at least until its due time); it is more by the OS wake-up
//! latency (≈ 0.1–0.2 ms) and, on a loaded machine, by scheduling. Each
//! waiting chunk holds a worker thread for up to 1.5 ms: meant for a few
//! links of a test or a demo, not for thousands of connections.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::net::{SocketAddr, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::net::{TcpListener, TcpStream, UdpSocket};

/// Bytes read at most per chunk.
const CHUNK: usize = 64 * 1024;
/// Chunks in flight per direction before the reader waits for the writer
/// (UDP: datagrams held per client and direction; more are dropped).
const IN_FLIGHT: usize = 4096;
/// The largest datagram the UDP mode forwards (a UDP payload's maximum).
const DATAGRAM: usize = 65_535;
/// UDP: a client address silent both ways this long loses its upstream socket.
pub const UDP_IDLE: Duration = Duration::from_secs(60);
/// UDP: client addresses served at once; datagrams from more are dropped.
pub const UDP_CLIENTS: usize = 1024;

/// What went wrong starting the proxy. The messages name the flags of
/// `formation delay-proxy` the fields come from.
#[derive(Debug, thiserror::Error)]
pub enum ProxyError {
    /// `--listen` or `--connect` is not a `HOST:PORT` that resolves.
    #[error("{flag} {addr:?}: not a HOST:PORT address ({reason})")]
    Address {
        /// The flag.
        flag: &'static str,
        /// What was given.
        addr: String,
        /// Why it does not resolve.
        reason: String,
    },
    /// Binding the listening socket failed (port in use, no such address).
    #[error("--listen {addr}: cannot listen there")]
    Listen {
        /// The address.
        addr: SocketAddr,
        /// The bind error.
        source: std::io::Error,
    },
    /// A delay or jitter that is negative, not finite or too large.
    #[error("{flag} {value}: must be a finite number of seconds >= 0")]
    Delay {
        /// The flag.
        flag: &'static str,
        /// The value given.
        value: f64,
    },
    /// The tokio runtime could not start.
    #[error("cannot start the proxy's runtime: {0}")]
    Runtime(std::io::Error),
}

/// What the proxy forwards.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Transport {
    /// TCP connections (the default): a byte stream, chunk by chunk.
    #[default]
    Tcp,
    /// UDP datagrams (`--udp`), one by one.
    Udp,
}

/// How the proxy runs (the flags of `formation delay-proxy`).
#[derive(Debug, Clone, PartialEq)]
pub struct ProxyConfig {
    /// TCP, or UDP with `--udp`.
    pub transport: Transport,
    /// `--listen HOST:PORT` (port 0: any free one; [`DelayProxy::local_addr`] says which).
    pub listen: String,
    /// `--connect HOST:PORT`: the upstream, resolved again for every connection.
    pub connect: String,
    /// `--delay`: seconds added to every chunk.
    pub delay: f64,
    /// `--jitter`: up to this many seconds more, uniform.
    pub jitter: f64,
    /// `--seed` of the jitter.
    pub seed: u64,
}

/// Bytes and chunks forwarded in one direction.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct DirectionStats {
    /// Bytes written out.
    pub bytes: u64,
    /// Chunks (reads; UDP: datagrams) written out.
    pub chunks: u64,
}

/// What the proxy has done so far.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct ProxyStats {
    /// Connections accepted (UDP: client addresses given an upstream socket).
    pub connections: u64,
    /// Accepted connections whose upstream connection failed (closed at
    /// once; UDP: datagrams dropped because no upstream socket could be made).
    pub upstream_failures: u64,
    /// Connections ended (both directions done, or an error; UDP: clients
    /// forgotten after [`UDP_IDLE`]).
    pub closed: u64,
    /// UDP: datagrams dropped by the proxy (queue full, too many clients, a
    /// send that failed). Always 0 for TCP, which drops nothing.
    pub dropped: u64,
    /// Client → upstream.
    pub up: DirectionStats,
    /// Upstream → client.
    pub down: DirectionStats,
}

#[derive(Debug, Default)]
struct DirCounters {
    bytes: AtomicU64,
    chunks: AtomicU64,
}

impl DirCounters {
    fn add(&self, bytes: usize) {
        self.bytes.fetch_add(bytes as u64, Ordering::Relaxed);
        self.chunks.fetch_add(1, Ordering::Relaxed);
    }

    fn get(&self) -> DirectionStats {
        DirectionStats { bytes: self.bytes.load(Ordering::Relaxed), chunks: self.chunks.load(Ordering::Relaxed) }
    }
}

#[derive(Debug, Default)]
struct Counters {
    connections: AtomicU64,
    upstream_failures: AtomicU64,
    closed: AtomicU64,
    dropped: AtomicU64,
    up: Arc<DirCounters>,
    down: Arc<DirCounters>,
}

impl Counters {
    fn get(&self) -> ProxyStats {
        ProxyStats {
            connections: self.connections.load(Ordering::Relaxed),
            upstream_failures: self.upstream_failures.load(Ordering::Relaxed),
            closed: self.closed.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
            up: self.up.get(),
            down: self.down.get(),
        }
    }
}

/// When each chunk of one direction goes out: `read_at + delay + jitter·u`,
/// `u` uniform in [0, 1) from ChaCha8 (`seed`, `stream`), but never before
/// the previous chunk (bytes keep their order). Pure: the same arguments
/// give the same schedule.
#[derive(Debug, Clone)]
pub struct DelaySchedule {
    delay: Duration,
    jitter: Duration,
    rng: ChaCha8Rng,
    last: Option<Instant>,
}

impl DelaySchedule {
    /// A schedule; `stream` tells apart connections and directions under one seed.
    pub fn new(delay: Duration, jitter: Duration, seed: u64, stream: u64) -> DelaySchedule {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(stream);
        DelaySchedule { delay, jitter, rng, last: None }
    }

    /// The next chunk's own delay, `delay + jitter·u`.
    pub fn sample(&mut self) -> Duration {
        if self.jitter.is_zero() {
            return self.delay;
        }
        let u: f64 = self.rng.gen();
        self.delay + self.jitter.mul_f64(u)
    }

    /// Due time of a chunk read at `read_at`: the later of `read_at + sample()`
    /// and the previous chunk's due time.
    pub fn due(&mut self, read_at: Instant) -> Instant {
        let own = read_at + self.sample();
        let due = self.last.map_or(own, |last| last.max(own));
        self.last = Some(due);
        due
    }
}

fn seconds(flag: &'static str, value: f64) -> Result<Duration, ProxyError> {
    if value.is_finite() && value >= 0.0 {
        Duration::try_from_secs_f64(value).map_err(|_| ProxyError::Delay { flag, value })
    } else {
        Err(ProxyError::Delay { flag, value })
    }
}

fn resolve(flag: &'static str, addr: &str) -> Result<SocketAddr, ProxyError> {
    let bad = |reason: String| ProxyError::Address { flag, addr: addr.to_string(), reason };
    addr.to_socket_addrs().map_err(|e| bad(e.to_string()))?.next().ok_or_else(|| bad("resolves to nothing".into()))
}

/// A running proxy: it stops (closing every connection) when dropped.
#[derive(Debug)]
pub struct DelayProxy {
    local: SocketAddr,
    counters: Arc<Counters>,
    runtime: Option<tokio::runtime::Runtime>,
}

impl DelayProxy {
    /// Validates `config`, binds the listening socket and starts forwarding
    /// on a runtime of its own (two worker threads). Errors name the flag.
    pub fn start(config: &ProxyConfig) -> Result<DelayProxy, ProxyError> {
        let delay = seconds("--delay", config.delay)?;
        let jitter = seconds("--jitter", config.jitter)?;
        let listen = resolve("--listen", &config.listen)?;
        resolve("--connect", &config.connect)?;
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("delay-proxy")
            .enable_all()
            .build()
            .map_err(ProxyError::Runtime)?;
        let counters = Arc::new(Counters::default());
        let link = Link { upstream: config.connect.clone(), delay, jitter, seed: config.seed };
        let bind_error = |source| ProxyError::Listen { addr: listen, source };
        let local = match config.transport {
            Transport::Tcp => {
                let listener = runtime.block_on(TcpListener::bind(listen)).map_err(bind_error)?;
                let local = listener.local_addr().map_err(bind_error)?;
                runtime.spawn(accept_loop(listener, link, counters.clone()));
                local
            }
            Transport::Udp => {
                let socket = runtime.block_on(UdpSocket::bind(listen)).map_err(bind_error)?;
                let local = socket.local_addr().map_err(bind_error)?;
                runtime.spawn(udp_loop(Arc::new(socket), link, counters.clone()));
                local
            }
        };
        tracing::info!(
            %local,
            transport = ?config.transport,
            upstream = %config.connect,
            ?delay,
            ?jitter,
            seed = config.seed,
            "delay proxy listening"
        );
        Ok(DelayProxy { local, counters, runtime: Some(runtime) })
    }

    /// The address it listens on.
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// Counters so far.
    pub fn stats(&self) -> ProxyStats {
        self.counters.get()
    }
}

impl Drop for DelayProxy {
    fn drop(&mut self) {
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_timeout(Duration::from_secs(1));
        }
    }
}

/// `formation delay-proxy`: starts the proxy, calls `ready` with its address,
/// runs until Ctrl-C or SIGTERM, and returns the counters.
pub fn run_until_interrupted(config: &ProxyConfig, ready: impl FnOnce(SocketAddr)) -> Result<ProxyStats, ProxyError> {
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        if let Err(e) = ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst)) {
            tracing::warn!("cannot handle Ctrl-C ({e}); stop the proxy with SIGKILL");
        }
    }
    let proxy = DelayProxy::start(config)?;
    ready(proxy.local_addr());
    while !stop.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(50));
    }
    let stats = proxy.stats();
    drop(proxy);
    Ok(stats)
}

/// What every connection needs.
#[derive(Debug, Clone)]
struct Link {
    upstream: String,
    delay: Duration,
    jitter: Duration,
    seed: u64,
}

async fn accept_loop(listener: TcpListener, link: Link, counters: Arc<Counters>) {
    let mut n: u64 = 0;
    loop {
        match listener.accept().await {
            Ok((client, peer)) => {
                counters.connections.fetch_add(1, Ordering::Relaxed);
                let id = n;
                n += 1;
                tokio::spawn(serve(id, client, peer, link.clone(), counters.clone()));
            }
            Err(e) => {
                // E.g. EMFILE: keep serving the connections there are.
                tracing::warn!("delay proxy: accept failed: {e}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    }
}

async fn serve(id: u64, client: TcpStream, peer: SocketAddr, link: Link, counters: Arc<Counters>) {
    let upstream = match TcpStream::connect(link.upstream.as_str()).await {
        Ok(s) => s,
        Err(e) => {
            counters.upstream_failures.fetch_add(1, Ordering::Relaxed);
            counters.closed.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(conn = id, %peer, "delay proxy: cannot connect to {}: {e}; closing", link.upstream);
            return;
        }
    };
    for s in [&client, &upstream] {
        let _ = s.set_nodelay(true);
    }
    tracing::info!(conn = id, %peer, upstream = %link.upstream, "delay proxy: connection open");
    let (cr, cw) = client.into_split();
    let (ur, uw) = upstream.into_split();
    // Streams 2·id and 2·id + 1 of the seed: each connection and direction its own.
    let up = DelaySchedule::new(link.delay, link.jitter, link.seed, 2 * id);
    let down = DelaySchedule::new(link.delay, link.jitter, link.seed, 2 * id + 1);
    let mine = (Arc::new(DirCounters::default()), Arc::new(DirCounters::default()));
    // Each direction a task of its own (a writer's precise wait blocks its
    // task only); the first error drops the other direction (its sockets close).
    let up = AbortOnDrop(tokio::spawn(pump(cr, uw, up, [counters.up.clone(), mine.0.clone()])));
    let down = AbortOnDrop(tokio::spawn(pump(ur, cw, down, [counters.down.clone(), mine.1.clone()])));
    let result = tokio::try_join!(up.join(), down.join());
    counters.closed.fetch_add(1, Ordering::Relaxed);
    let (u, d) = (mine.0.get(), mine.1.get());
    let how = match result {
        Ok(_) => "closed".to_string(),
        Err(e) => format!("ended: {e}"),
    };
    tracing::info!(
        conn = id,
        up_bytes = u.bytes,
        up_chunks = u.chunks,
        down_bytes = d.bytes,
        down_chunks = d.chunks,
        "delay proxy: connection {how}"
    );
}

/// One UDP client address: its upstream socket and the tasks that forward
/// for it (aborted when it is dropped).
struct UdpClient {
    /// Client → upstream: datagrams with their due times, to its writer.
    up: tokio::sync::mpsc::Sender<(Instant, Vec<u8>)>,
    up_schedule: DelaySchedule,
    /// When a datagram last came from either side.
    last: Arc<std::sync::Mutex<Instant>>,
    counters: (Arc<DirCounters>, Arc<DirCounters>),
    _tasks: [AbortOnDrop<()>; 3],
}

impl UdpClient {
    fn touch(last: &std::sync::Mutex<Instant>) {
        *last.lock().unwrap_or_else(|e| e.into_inner()) = Instant::now();
    }

    fn idle_since(&self) -> Instant {
        *self.last.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// The upstream socket for one client: bound to any port of the upstream's
/// address family, connected to it (so only its replies arrive there).
async fn udp_upstream(upstream: &str) -> std::io::Result<UdpSocket> {
    let to =
        tokio::net::lookup_host(upstream).await?.next().ok_or_else(|| std::io::Error::other("resolves to nothing"))?;
    let any: SocketAddr =
        if to.is_ipv4() { ([0, 0, 0, 0], 0).into() } else { (std::net::Ipv6Addr::UNSPECIFIED, 0).into() };
    let socket = UdpSocket::bind(any).await?;
    socket.connect(to).await?;
    Ok(socket)
}

/// Holds each datagram until its due time, then sends it with `send`; a
/// failed send drops the datagram (counted), as the network would.
async fn udp_writer<F, Fut>(
    mut rx: tokio::sync::mpsc::Receiver<(Instant, Vec<u8>)>,
    immediate: bool,
    counters: [Arc<DirCounters>; 2],
    all: Arc<Counters>,
    what: &'static str,
    send: F,
) where
    F: Fn(Vec<u8>) -> Fut,
    Fut: std::future::Future<Output = std::io::Result<usize>>,
{
    while let Some((due, bytes)) = rx.recv().await {
        if !immediate {
            wait_until(due).await;
        }
        let n = bytes.len();
        match send(bytes).await {
            Ok(_) => {
                for c in &counters {
                    c.add(n);
                }
            }
            Err(e) => {
                all.dropped.fetch_add(1, Ordering::Relaxed);
                tracing::debug!("delay proxy (udp): {what}: a datagram of {n} bytes not sent: {e}");
            }
        }
    }
}

/// The UDP mode: one loop reads the listening socket; each new client
/// address gets a [`UdpClient`]; idle ones are forgotten.
async fn udp_loop(socket: Arc<UdpSocket>, link: Link, counters: Arc<Counters>) {
    let immediate = link.delay.is_zero() && link.jitter.is_zero();
    let mut clients: std::collections::HashMap<SocketAddr, UdpClient> = std::collections::HashMap::new();
    let mut n: u64 = 0;
    let mut buf = vec![0u8; DATAGRAM];
    let mut sweep = tokio::time::interval(UDP_IDLE / 4);
    sweep.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        let (len, peer) = tokio::select! {
            r = socket.recv_from(&mut buf) => match r {
                Ok(got) => got,
                Err(e) => {
                    // Not a datagram lost (Linux reports no ICMP errors on an
                    // unconnected socket): log it and keep serving.
                    tracing::debug!("delay proxy (udp): receive failed: {e}");
                    tokio::time::sleep(Duration::from_millis(1)).await;
                    continue;
                }
            },
            _ = sweep.tick() => {
                let now = Instant::now();
                clients.retain(|peer, c| {
                    let keep = now.duration_since(c.idle_since()) < UDP_IDLE;
                    if !keep {
                        counters.closed.fetch_add(1, Ordering::Relaxed);
                        let (u, d) = (c.counters.0.get(), c.counters.1.get());
                        tracing::info!(
                            %peer,
                            up_bytes = u.bytes,
                            up_datagrams = u.chunks,
                            down_bytes = d.bytes,
                            down_datagrams = d.chunks,
                            "delay proxy (udp): client idle for {UDP_IDLE:?}, forgotten"
                        );
                    }
                    keep
                });
                continue;
            }
        };
        let read_at = Instant::now();
        if !clients.contains_key(&peer) {
            if clients.len() >= UDP_CLIENTS {
                counters.dropped.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(%peer, "delay proxy (udp): {UDP_CLIENTS} clients already; datagram dropped");
                continue;
            }
            let upstream = match udp_upstream(&link.upstream).await {
                Ok(s) => Arc::new(s),
                Err(e) => {
                    counters.upstream_failures.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(%peer, "delay proxy (udp): no socket to {}: {e}; datagram dropped", link.upstream);
                    continue;
                }
            };
            counters.connections.fetch_add(1, Ordering::Relaxed);
            let id = n;
            n += 1;
            tracing::info!(conn = id, %peer, upstream = %link.upstream, "delay proxy (udp): new client");
            let mine = (Arc::new(DirCounters::default()), Arc::new(DirCounters::default()));
            let last = Arc::new(std::sync::Mutex::new(read_at));
            let (up_tx, up_rx) = tokio::sync::mpsc::channel::<(Instant, Vec<u8>)>(IN_FLIGHT);
            let (down_tx, down_rx) = tokio::sync::mpsc::channel::<(Instant, Vec<u8>)>(IN_FLIGHT);
            let up_writer = {
                let upstream = upstream.clone();
                let c = [counters.up.clone(), mine.0.clone()];
                tokio::spawn(udp_writer(up_rx, immediate, c, counters.clone(), "to upstream", move |b| {
                    let upstream = upstream.clone();
                    async move { upstream.send(&b).await }
                }))
            };
            let down_writer = {
                let socket = socket.clone();
                let c = [counters.down.clone(), mine.1.clone()];
                tokio::spawn(udp_writer(down_rx, immediate, c, counters.clone(), "to client", move |b| {
                    let socket = socket.clone();
                    async move { socket.send_to(&b, peer).await }
                }))
            };
            // Streams 2·id and 2·id + 1 of the seed, as for TCP connections.
            let mut down_schedule = DelaySchedule::new(link.delay, link.jitter, link.seed, 2 * id + 1);
            let down_reader = {
                let (last, all) = (last.clone(), counters.clone());
                tokio::spawn(async move {
                    let mut buf = vec![0u8; DATAGRAM];
                    loop {
                        match upstream.recv(&mut buf).await {
                            Ok(len) => {
                                let due = down_schedule.due(Instant::now());
                                UdpClient::touch(&last);
                                if down_tx.try_send((due, buf[..len].to_vec())).is_err() {
                                    all.dropped.fetch_add(1, Ordering::Relaxed);
                                }
                            }
                            Err(e) => {
                                // E.g. ECONNREFUSED: an earlier datagram, sent, found
                                // the upstream port closed (ICMP). Nothing to forward.
                                tracing::debug!(conn = id, "delay proxy (udp): from upstream: {e}");
                                tokio::time::sleep(Duration::from_millis(1)).await;
                            }
                        }
                    }
                })
            };
            let client = UdpClient {
                up: up_tx,
                up_schedule: DelaySchedule::new(link.delay, link.jitter, link.seed, 2 * id),
                last,
                counters: mine,
                _tasks: [AbortOnDrop(up_writer), AbortOnDrop(down_writer), AbortOnDrop(down_reader)],
            };
            clients.insert(peer, client);
        }
        let Some(client) = clients.get_mut(&peer) else { continue };
        UdpClient::touch(&client.last);
        let due = client.up_schedule.due(read_at);
        if client.up.try_send((due, buf[..len].to_vec())).is_err() {
            counters.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// tokio's timer rounds a deadline up to its next 1 ms tick; a wait ends on
/// it only up to this long before the due time, then sleeps the rest with
/// the OS's (finer) sleep.
const COARSE: Duration = Duration::from_micros(1500);

/// Waits until `due`: on tokio's timer while more than [`COARSE`] remains,
/// then in `std::thread::sleep` (in `block_in_place`, so the runtime's other
/// tasks move to another worker meanwhile).
async fn wait_until(due: Instant) {
    let now = Instant::now();
    if due <= now {
        return;
    }
    if due - now > COARSE {
        tokio::time::sleep_until((due - COARSE).into()).await;
    }
    let rest = due.saturating_duration_since(Instant::now());
    if !rest.is_zero() {
        tokio::task::block_in_place(|| std::thread::sleep(rest));
    }
}

/// Aborts a spawned task when dropped (a pair that ends stops its readers).
struct AbortOnDrop<T>(tokio::task::JoinHandle<T>);

impl AbortOnDrop<std::io::Result<()>> {
    /// The task's result (a panic or abort as an error).
    async fn join(mut self) -> std::io::Result<()> {
        match (&mut self.0).await {
            Ok(r) => r,
            Err(e) => Err(std::io::Error::other(e)),
        }
    }
}

impl<T> Drop for AbortOnDrop<T> {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// One direction: read chunks, hold each until its due time, write in order;
/// EOF becomes a half-close after the last chunk. The reader is a task of
/// its own, so a chunk's read time is taken when it arrives even while the
/// writer waits.
async fn pump(
    mut from: OwnedReadHalf,
    mut to: OwnedWriteHalf,
    mut schedule: DelaySchedule,
    counters: [Arc<DirCounters>; 2],
) -> std::io::Result<()> {
    let immediate = schedule.delay.is_zero() && schedule.jitter.is_zero();
    let (tx, mut rx) = tokio::sync::mpsc::channel::<(Instant, Vec<u8>)>(IN_FLIGHT);
    let reader = AbortOnDrop(tokio::spawn(async move {
        let mut buf = vec![0u8; CHUNK];
        loop {
            let n = from.read(&mut buf).await?;
            if n == 0 {
                return Ok::<_, std::io::Error>(());
            }
            let due = schedule.due(Instant::now());
            if tx.send((due, buf[..n].to_vec())).await.is_err() {
                return Ok(()); // The writer ended, with its own error.
            }
        }
    }));
    while let Some((due, bytes)) = rx.recv().await {
        if !immediate {
            wait_until(due).await;
        }
        to.write_all(&bytes).await?;
        for c in &counters {
            c.add(bytes.len());
        }
    }
    // The channel closed: the reader saw EOF or an error.
    reader.join().await?;
    to.shutdown().await
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};
    use std::net::{Shutdown, TcpListener as StdListener, TcpStream as StdStream};

    fn config(upstream: SocketAddr, delay: f64, jitter: f64) -> ProxyConfig {
        ProxyConfig {
            transport: Transport::Tcp,
            listen: "127.0.0.1:0".into(),
            connect: upstream.to_string(),
            delay,
            jitter,
            seed: 7,
        }
    }

    fn udp_config(upstream: SocketAddr, delay: f64, jitter: f64) -> ProxyConfig {
        ProxyConfig { transport: Transport::Udp, ..config(upstream, delay, jitter) }
    }

    /// A UDP echo server on loopback: every datagram goes back to its sender.
    fn udp_echo_server() -> SocketAddr {
        let s = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let addr = s.local_addr().unwrap();
        std::thread::spawn(move || {
            let mut buf = vec![0u8; DATAGRAM];
            while let Ok((n, from)) = s.recv_from(&mut buf) {
                let _ = s.send_to(&buf[..n], from);
            }
        });
        addr
    }

    fn udp_client(proxy: &DelayProxy) -> std::net::UdpSocket {
        let c = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        c.connect(proxy.local_addr()).unwrap();
        c.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        c
    }

    /// Datagrams of every size up to UDP's largest (over IPv4) come back
    /// whole, one for one, in order; the counters count them.
    #[test]
    fn udp_datagrams_arrive_whole_and_in_order_both_ways() {
        let echo = udp_echo_server();
        let proxy = DelayProxy::start(&udp_config(echo, 0.001, 0.002)).unwrap();
        let c = udp_client(&proxy);
        let sizes: Vec<usize> = (0..150usize).map(|i| (i * 7919) % 9000).chain([1, 65_507]).collect();
        let mut buf = vec![0u8; DATAGRAM];
        let mut total = 0u64;
        for (i, &len) in sizes.iter().enumerate() {
            let data: Vec<u8> = (0..len).map(|j| (i * 31 + j) as u8).collect();
            c.send(&data).unwrap();
            let n = c.recv(&mut buf).unwrap();
            assert!(buf[..n] == data[..], "datagram {i} ({len} bytes) came back as {n} other bytes");
            total += len as u64;
        }
        // The last echo can arrive before its writer counts it.
        wait_for("the last datagram to be counted", || proxy.stats().down.chunks == sizes.len() as u64);
        let st = proxy.stats();
        assert_eq!(st.connections, 1, "{st:?}");
        assert_eq!((st.up.chunks, st.down.chunks), (sizes.len() as u64, sizes.len() as u64), "{st:?}");
        assert_eq!((st.up.bytes, st.down.bytes), (total, total), "{st:?}");
        assert_eq!((st.dropped, st.upstream_failures), (0, 0), "{st:?}");
    }

    /// Two client addresses get upstream sockets of their own: each hears
    /// only its own echoes.
    #[test]
    fn udp_clients_are_told_apart_by_address() {
        let echo = udp_echo_server();
        let proxy = DelayProxy::start(&udp_config(echo, 0.001, 0.0)).unwrap();
        let (a, b) = (udp_client(&proxy), udp_client(&proxy));
        let mut buf = [0u8; 64];
        for i in 0..20u8 {
            a.send(&[b'a', i]).unwrap();
            b.send(&[b'b', i]).unwrap();
            let n = b.recv(&mut buf).unwrap();
            assert_eq!(&buf[..n], &[b'b', i]);
            let n = a.recv(&mut buf).unwrap();
            assert_eq!(&buf[..n], &[b'a', i]);
        }
        assert_eq!(proxy.stats().connections, 2);
    }

    #[test]
    fn a_udp_round_trip_takes_at_least_twice_the_delay() {
        let delay = 0.002;
        let echo = udp_echo_server();
        let proxy = DelayProxy::start(&udp_config(echo, delay, 0.0)).unwrap();
        let c = udp_client(&proxy);
        let mut buf = [0u8; 64];
        for i in 0..50u8 {
            let t = Instant::now();
            c.send(&[i; 64]).unwrap();
            c.recv(&mut buf).unwrap();
            let rtt = t.elapsed();
            assert!(rtt >= Duration::from_secs_f64(2.0 * delay), "a round trip took {rtt:?} through a {delay} s proxy");
        }
    }

    /// An upstream that is not there: the datagrams are lost (as on a
    /// network), the proxy keeps running, and serves an upstream that appears.
    #[test]
    fn a_udp_proxy_outlives_an_upstream_that_is_not_there() {
        let gone = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let addr = gone.local_addr().unwrap();
        drop(gone);
        let proxy = DelayProxy::start(&udp_config(addr, 0.0, 0.0)).unwrap();
        let c = udp_client(&proxy);
        c.set_read_timeout(Some(Duration::from_millis(200))).unwrap();
        let mut buf = [0u8; 16];
        for _ in 0..5 {
            c.send(b"lost").unwrap();
            assert!(c.recv(&mut buf).is_err(), "an answer from nowhere");
        }
        // The port comes alive: the same client's datagrams get through again.
        let Ok(back) = std::net::UdpSocket::bind(addr) else { return }; // Taken meanwhile: nothing to check.
        c.send(b"hello").unwrap();
        let mut got = [0u8; 16];
        back.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let (n, _) = back.recv_from(&mut got).unwrap();
        assert_eq!(&got[..n], b"hello");
    }

    /// An echo server on loopback (one thread per connection) that echoes
    /// until EOF, then half-closes.
    fn echo_server() -> SocketAddr {
        let l = StdListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap();
        std::thread::spawn(move || {
            for s in l.incoming() {
                let Ok(mut s) = s else { return };
                std::thread::spawn(move || {
                    s.set_nodelay(true).unwrap();
                    let mut buf = [0u8; 8192];
                    loop {
                        match s.read(&mut buf) {
                            Ok(0) | Err(_) => break,
                            Ok(n) => {
                                if s.write_all(&buf[..n]).is_err() {
                                    return;
                                }
                            }
                        }
                    }
                    let _ = s.shutdown(Shutdown::Write);
                });
            }
        });
        addr
    }

    fn wait_for(what: &str, cond: impl Fn() -> bool) {
        let until = Instant::now() + Duration::from_secs(10);
        while !cond() {
            assert!(Instant::now() < until, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    #[test]
    fn bytes_arrive_complete_and_in_order_both_ways() {
        let echo = echo_server();
        let proxy = DelayProxy::start(&config(echo, 0.001, 0.002)).unwrap();
        let data: Vec<u8> = (0..2_000_000u32).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8).collect();
        let mut s = StdStream::connect(proxy.local_addr()).unwrap();
        let mut r = s.try_clone().unwrap();
        let reader = std::thread::spawn(move || {
            let mut got = Vec::new();
            r.read_to_end(&mut got).unwrap(); // Ends at the echo's half-close, forwarded.
            got
        });
        for piece in data.chunks(7919) {
            s.write_all(piece).unwrap();
        }
        s.shutdown(Shutdown::Write).unwrap(); // Our half-close reaches the echo server.
        let got = reader.join().unwrap();
        assert_eq!(got.len(), data.len());
        assert!(got == data, "bytes reordered or changed");
        wait_for("the connection to close", || proxy.stats().closed == 1);
        let st = proxy.stats();
        assert_eq!(st.connections, 1);
        assert_eq!(st.up.bytes, data.len() as u64);
        assert_eq!(st.down.bytes, data.len() as u64);
        assert!(st.up.chunks > 0 && st.down.chunks > 0, "{st:?}");
    }

    /// Round trips of 64 B through the proxy, as extra one-way latency over
    /// a direct connection's round trip (sorted, seconds).
    fn added_one_way(delay: f64, trips: usize) -> (Vec<f64>, Duration) {
        let echo = echo_server();
        let rtt = |addr: SocketAddr, n: usize| {
            let mut s = StdStream::connect(addr).unwrap();
            s.set_nodelay(true).unwrap();
            let mut buf = [0u8; 64];
            let mut out = Vec::with_capacity(n);
            for i in 0..n + 20 {
                let t = Instant::now();
                s.write_all(&[i as u8; 64]).unwrap();
                s.read_exact(&mut buf).unwrap();
                if i >= 20 {
                    out.push(t.elapsed());
                }
            }
            out
        };
        let mut direct = rtt(echo, trips);
        direct.sort();
        let base = direct[direct.len() / 2];
        let proxy = DelayProxy::start(&config(echo, delay, 0.0)).unwrap();
        let through = rtt(proxy.local_addr(), trips);
        let min = *through.iter().min().unwrap();
        let mut added: Vec<f64> =
            through.iter().map(|t| (t.as_secs_f64() - base.as_secs_f64()).max(0.0) / 2.0).collect();
        added.sort_by(f64::total_cmp);
        (added, min)
    }

    fn pct(sorted: &[f64], p: f64) -> f64 {
        sorted[((sorted.len() - 1) as f64 * p).round() as usize]
    }

    #[test]
    fn a_round_trip_takes_at_least_twice_the_delay() {
        let delay = 0.002;
        let (added, min) = added_one_way(delay, 100);
        // Both directions are delayed: no round trip can beat 2·delay.
        assert!(min >= Duration::from_secs_f64(2.0 * delay), "a round trip took {min:?} through a {delay} s proxy");
        eprintln!(
            "delay {delay} s: added one way p50 {:.3} ms, p99 {:.3} ms",
            pct(&added, 0.5) * 1e3,
            pct(&added, 0.99) * 1e3
        );
    }

    /// The numbers of the module doc: run with `-- --ignored --nocapture`.
    #[test]
    #[ignore = "a measurement, not a check; prints the added latency"]
    fn measure() {
        for delay in [0.0, 0.0001, 0.0005, 0.001, 0.002, 0.005] {
            let (added, min) = added_one_way(delay, 1000);
            assert!(min >= Duration::from_secs_f64(2.0 * delay));
            eprintln!(
                "delay {:.1} ms: added one way p50 {:.3} ms, p90 {:.3} ms, p99 {:.3} ms, max {:.3} ms",
                delay * 1e3,
                pct(&added, 0.5) * 1e3,
                pct(&added, 0.9) * 1e3,
                pct(&added, 0.99) * 1e3,
                added[added.len() - 1] * 1e3
            );
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_schedule() {
        let t0 = Instant::now();
        let reads: Vec<Instant> = (0..200u64).map(|i| t0 + Duration::from_micros(i * 137 % 900 + i * 300)).collect();
        let run = |seed, stream| {
            let mut s = DelaySchedule::new(Duration::from_millis(2), Duration::from_millis(5), seed, stream);
            reads.iter().map(|&r| s.due(r)).collect::<Vec<_>>()
        };
        let a = run(42, 0);
        assert_eq!(a, run(42, 0), "same seed and stream, different schedule");
        assert_ne!(a, run(43, 0), "another seed gave the same schedule");
        assert_ne!(a, run(42, 1), "another stream gave the same schedule");
        for (w, r) in a.windows(2).zip(&reads[1..]) {
            assert!(w[1] >= w[0], "a chunk would overtake the one before it");
            assert!(w[1] >= *r + Duration::from_millis(2), "a chunk left before its delay");
        }
        // The samples span [delay, delay + jitter).
        let mut s = DelaySchedule::new(Duration::from_millis(2), Duration::from_millis(5), 42, 0);
        let samples: Vec<Duration> = (0..1000).map(|_| s.sample()).collect();
        assert!(samples.iter().all(|d| *d >= Duration::from_millis(2) && *d < Duration::from_millis(7)));
        assert!(samples.iter().any(|d| *d > Duration::from_micros(6500)), "jitter never near its top");
        assert!(samples.iter().any(|d| *d < Duration::from_micros(2500)), "jitter never near zero");
    }

    #[test]
    fn bad_configurations_name_the_flag() {
        let ok = config("127.0.0.1:9".parse().unwrap(), 0.0, 0.0);
        let err = |c: ProxyConfig| DelayProxy::start(&c).unwrap_err().to_string();
        assert!(err(ProxyConfig { delay: -1.0, ..ok.clone() }).starts_with("--delay"));
        assert!(err(ProxyConfig { delay: f64::NAN, ..ok.clone() }).starts_with("--delay"));
        assert!(err(ProxyConfig { jitter: f64::INFINITY, ..ok.clone() }).starts_with("--jitter"));
        assert!(err(ProxyConfig { listen: "nonsense".into(), ..ok.clone() }).starts_with("--listen"));
        assert!(err(ProxyConfig { connect: "127.0.0.1:99999".into(), ..ok.clone() }).starts_with("--connect"));
        let taken = StdListener::bind("127.0.0.1:0").unwrap();
        let e = err(ProxyConfig { listen: taken.local_addr().unwrap().to_string(), ..ok.clone() });
        assert!(e.starts_with("--listen") && e.contains("cannot listen"), "{e}");
        let udp = ProxyConfig { transport: Transport::Udp, ..ok };
        assert!(err(ProxyConfig { delay: -1.0, ..udp.clone() }).starts_with("--delay"));
        assert!(err(ProxyConfig { connect: "nonsense".into(), ..udp.clone() }).starts_with("--connect"));
        let taken = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let e = err(ProxyConfig { listen: taken.local_addr().unwrap().to_string(), ..udp });
        assert!(e.starts_with("--listen") && e.contains("cannot listen"), "{e}");
    }

    #[test]
    fn an_unreachable_upstream_closes_the_client_connection() {
        let gone = StdListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap(); // Released at once.
        let proxy = DelayProxy::start(&config(gone, 0.001, 0.0)).unwrap();
        let mut s = StdStream::connect(proxy.local_addr()).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let mut buf = [0u8; 16];
        assert_eq!(s.read(&mut buf).unwrap_or(0), 0, "the client connection stayed open");
        wait_for("the failure to be counted", || proxy.stats().upstream_failures == 1);
    }
}
