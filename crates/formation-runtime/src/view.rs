//! `formation view`: a live view of a run in the browser.
//!
//! An observer session takes the run's `plant/states` batches, the leader's
//! broadcast and the plant's status; an HTTP server on 127.0.0.1 serves one
//! page (shipped in the binary: `view.html`, no CDN) and a WebSocket at
//! `/ws` that sends the page the newest frame as JSON about 30 times a
//! second. The page draws the agents, the edges coloured by |e_ij| (with the
//! scenario's desired distances), the target and its path, the step and the
//! simulated time, with ADE and σ_min as strip charts.

use crate::codec;
use crate::keys::{self, RunId, Topic};
use crate::session::ZenohOptions;
use formation_core::messages::{LeaderBroadcast, PlantStatus, StepStates};
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::Wait;

/// The page, with its script and styles inline.
const PAGE: &str = include_str!("view.html");

/// How often a WebSocket client gets the newest frame.
const FRAME_EVERY: Duration = Duration::from_millis(33);

use formation_output::scene::FollowedGraph;
/// What the view knows of the run's graph (from the scenario, when given):
/// the scene's, shared with `--record` and `--foxglove`.
pub use formation_output::scene::{SceneEpoch as ViewEpoch, SceneGraph as ViewGraph};

/// Plays the recording `file` as run `run` at `speed` onto a private
/// loopback endpoint, in a thread, and returns the options of a view
/// session that connects there (the replay waits for it up to 30 s).
pub fn play_recording(file: &std::path::Path, speed: f64, run: &RunId) -> Result<ZenohOptions, ViewError> {
    let endpoint = crate::net::free_loopback_endpoint()?;
    let (file, listen) = (file.to_path_buf(), ZenohOptions::peer(vec![endpoint.clone()], Vec::new()));
    let options =
        crate::record::ReplayOptions { speed, run: Some(run.clone()), wait_subscriber: Duration::from_secs(30) };
    std::thread::spawn(move || match crate::record::replay(&listen, &file, &options) {
        Ok(stats) => tracing::info!(puts = stats.puts, "view: the recording is played; Ctrl-C to stop"),
        Err(e) => tracing::error!("view: replaying {}: {e}", file.display()),
    });
    Ok(ZenohOptions::peer(Vec::new(), vec![endpoint]))
}

/// Why the view stopped.
#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    /// The port could not be bound.
    #[error("view: cannot listen on 127.0.0.1:{port}: {cause}")]
    Bind {
        /// The port asked for.
        port: u16,
        /// The I/O error.
        cause: std::io::Error,
    },
    /// The Zenoh session failed.
    #[error(transparent)]
    Session(#[from] crate::session::SessionError),
    /// A Zenoh call failed.
    #[error(transparent)]
    Zenoh(#[from] crate::session::ZenohError),
    /// No loopback endpoint to play a recording onto.
    #[error(transparent)]
    Net(#[from] crate::net::NetError),
}

/// The newest state of the run, as the page gets it.
#[derive(Debug, Default)]
struct Live {
    version: u64,
    /// The run's graph: the scenario's, with the live changes the plant's
    /// batches announced since (the page gets it again at each).
    graph: FollowedGraph,
    step: Option<u64>,
    t: f64,
    p: Vec<[f64; 2]>,
    target: Option<[f64; 2]>,
    ade: Option<f64>,
    sigma_min: Option<f64>,
    phase: String,
    malformed: u64,
}

impl Live {
    /// The page's first message, and again after a live change.
    fn hello(&self, run: &str) -> String {
        serde_json::json!({
            "type": "hello",
            "run": run,
            "edges": self.graph.graph.edges,
            "epochs": self.graph.graph.epochs,
        })
        .to_string()
    }

    fn frame(&self) -> String {
        serde_json::json!({
            "type": "frame",
            "step": self.step,
            "t": self.t,
            "p": self.p,
            "target": self.target,
            "ade": self.ade,
            "sigma_min": self.sigma_min,
            "phase": self.phase,
        })
        .to_string()
    }
}

fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

/// A listener on 127.0.0.1:`port` (0: any free port) that does not block
/// its accept (the serving loop polls it and its Ctrl-C flag), and its address.
pub(crate) fn bind_loopback(port: u16) -> Result<(TcpListener, std::net::SocketAddr), ViewError> {
    let bind = |cause| ViewError::Bind { port, cause };
    let listener = TcpListener::bind(("127.0.0.1", port)).map_err(bind)?;
    let address = listener.local_addr().map_err(bind)?;
    listener.set_nonblocking(true).map_err(bind)?;
    Ok((listener, address))
}

/// Serves the view of run `run` on 127.0.0.1:`port` (0: any free port)
/// until Ctrl-C; calls `ready` with the page's address once it listens.
pub fn serve(
    opts: &ZenohOptions,
    run: &RunId,
    graph: ViewGraph,
    port: u16,
    ready: impl FnOnce(&str),
) -> Result<(), ViewError> {
    let (listener, address) = bind_loopback(port)?;
    let session = opts.open()?;
    let live = Arc::new(Mutex::new(Live { graph: FollowedGraph::new(graph), ..Live::default() }));
    let subscriber = {
        let live = live.clone();
        let run = run.clone();
        session
            .declare_subscriber(keys::run_all(&run))
            .callback(move |sample| {
                let key = sample.key_expr().as_str();
                let Some((r, topic)) = keys::parse(key) else { return };
                if r != run {
                    return;
                }
                let encoding = sample.encoding().to_string();
                let bytes = sample.payload().to_bytes();
                let Ok(mut live) = live.lock() else { return };
                match topic {
                    Topic::States => match codec::decode_checked::<StepStates>(&encoding, &bytes) {
                        Ok(batch) => {
                            live.graph.follow(batch.step, batch.reschedule.as_ref());
                            live.step = Some(batch.step);
                            live.t = batch.states.first().map_or(live.t, |s| s.t);
                            live.p = batch
                                .states
                                .iter()
                                .map(|s| [s.p.first().copied().unwrap_or(0.0), s.p.get(1).copied().unwrap_or(0.0)])
                                .collect();
                            live.version += 1;
                        }
                        Err(_) => live.malformed += 1,
                    },
                    Topic::Broadcast => match codec::decode_checked::<LeaderBroadcast>(&encoding, &bytes) {
                        // e_r = p_l - p_r (Assumption 5): the target is p_l - e_r.
                        Ok(b) => {
                            let leader_agent = live.graph.graph.leader_at(b.step) as usize;
                            if let (Some(p), Some(x), Some(y)) =
                                (live.p.get(leader_agent - 1).copied(), b.e_r.first(), b.e_r.get(1))
                            {
                                live.target = Some([p[0] - x, p[1] - y]);
                                live.version += 1;
                            }
                        }
                        Err(_) => live.malformed += 1,
                    },
                    Topic::Status => match codec::decode_checked::<PlantStatus>(&encoding, &bytes) {
                        Ok(s) => {
                            live.ade = finite(s.ade).or(live.ade);
                            live.sigma_min = finite(s.sigma_min).or(live.sigma_min);
                            live.phase = format!("{:?}", s.phase);
                            live.version += 1;
                        }
                        Err(_) => live.malformed += 1,
                    },
                    _ => {}
                }
            })
            .wait()
            .map_err(crate::session::zerr)?
    };
    let url = format!("http://{address}/");
    tracing::info!(%url, run = %run, "view: serving");
    ready(&url);
    let stop = crate::record::interrupted().clone();
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, _)) => {
                let (live, run, stop) = (live.clone(), run.clone(), stop.clone());
                std::thread::spawn(move || {
                    if let Err(e) = client(stream, &live, run.as_str(), &stop) {
                        tracing::debug!("view: a client left: {e}");
                    }
                });
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => tracing::warn!("view: accept: {e}"),
        }
    }
    let malformed = live.lock().map(|l| l.malformed).unwrap_or(0);
    tracing::info!(malformed, "view: stopped");
    drop(subscriber);
    let _ = session.close().wait();
    Ok(())
}

/// The run a `formation record` file holds (the run of its first key).
pub fn recorded_run(path: &std::path::Path) -> Result<RunId, crate::record::RecordError> {
    use formation_output::mcap::{read_wire_recording, WireEvent};
    let events = read_wire_recording(path)?;
    events
        .iter()
        .find_map(|e| match &e.event {
            WireEvent::Put { key, .. } | WireEvent::Alive { key, .. } => keys::parse(key).map(|(run, _)| run),
        })
        .ok_or_else(|| crate::record::RecordError::File {
            path: path.to_path_buf(),
            message: "holds no message of a formation run".into(),
        })
}

/// One HTTP connection: the page, or the WebSocket of frames.
fn client(mut stream: TcpStream, live: &Mutex<Live>, run: &str, stop: &AtomicBool) -> Result<(), String> {
    stream.set_nonblocking(false).map_err(|e| e.to_string())?;
    stream.set_read_timeout(Some(Duration::from_secs(5))).map_err(|e| e.to_string())?;
    let mut head = [0u8; 16];
    let n = stream.peek(&mut head).map_err(|e| e.to_string())?;
    let line = String::from_utf8_lossy(&head[..n]).into_owned();
    if line.starts_with("GET /ws") {
        // Browsers let any page open a WebSocket to 127.0.0.1: take only our
        // own page's (or a client that sends no Origin, which is no browser).
        let port = stream.local_addr().map_err(|e| e.to_string())?.port();
        let allowed = [format!("http://127.0.0.1:{port}"), format!("http://localhost:{port}")];
        let check = |request: &tungstenite::handshake::server::Request,
                     response: tungstenite::handshake::server::Response| {
            match request.headers().get("origin").map(|o| o.to_str().unwrap_or("")) {
                Some(origin) if !allowed.iter().any(|a| a == origin) => {
                    let mut refusal = tungstenite::handshake::server::ErrorResponse::new(Some(format!(
                        "origin {origin} may not watch this run"
                    )));
                    *refusal.status_mut() = tungstenite::http::StatusCode::FORBIDDEN;
                    Err(refusal)
                }
                _ => Ok(response),
            }
        };
        let mut ws = tungstenite::accept_hdr(stream, check).map_err(|e| e.to_string())?;
        let (mut sent, mut graph_sent) = (0, None);
        while !stop.load(Ordering::Relaxed) {
            let (hello, frame) = {
                let live = live.lock().map_err(|e| e.to_string())?;
                let hello = (graph_sent != Some(live.graph.version)).then(|| (live.graph.version, live.hello(run)));
                (hello, (live.version != sent).then(|| (live.version, live.frame())))
            };
            if let Some((version, text)) = hello {
                ws.send(tungstenite::Message::text(text)).map_err(|e| e.to_string())?;
                graph_sent = Some(version);
            }
            if let Some((version, text)) = frame {
                ws.send(tungstenite::Message::text(text)).map_err(|e| e.to_string())?;
                sent = version;
            }
            std::thread::sleep(FRAME_EVERY);
        }
        let _ = ws.close(None);
        return Ok(());
    }
    // Plain HTTP: read the request head, answer the page or 404.
    let mut request = Vec::new();
    let mut buf = [0u8; 1024];
    while !request.windows(4).any(|w| w == b"\r\n\r\n") && request.len() < 16 * 1024 {
        let n = stream.read(&mut buf).map_err(|e| e.to_string())?;
        if n == 0 {
            break;
        }
        request.extend_from_slice(&buf[..n]);
    }
    let first = String::from_utf8_lossy(&request).lines().next().unwrap_or_default().to_string();
    let (status, kind, body) = if first.starts_with("GET / ") || first.starts_with("GET /index.html ") {
        ("200 OK", "text/html; charset=utf-8", PAGE)
    } else {
        ("404 Not Found", "text/plain; charset=utf-8", "not found\n")
    };
    let response = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    stream.write_all(response.as_bytes()).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scenario_with_events_gives_the_view_every_epoch() {
        let text = include_str!("../../../scenarios/paper-dropout.toml");
        let s = formation_core::scenario::Scenario::from_toml(text, "d.toml").unwrap();
        let g = ViewGraph::of(&s);
        assert_eq!(g.epochs.len(), 2);
        assert_eq!((g.epochs[1].from, g.epochs[1].absent.clone()), (4000, vec![3]));
        assert_eq!(g.epochs[1].edges.iter().map(|e| (e.0, e.1)).collect::<Vec<_>>(), vec![(1, 2), (4, 1), (2, 4)]);
        assert_eq!((g.leader_at(3999), g.leader_at(4000)), (1, 1));
        let text = text.replace("agent = 3\n", "agent = 1\n");
        let s = formation_core::scenario::Scenario::from_toml(&text, "d.toml").unwrap();
        assert_eq!((ViewGraph::of(&s).leader_at(3999), ViewGraph::of(&s).leader_at(4000)), (1, 2));
        let paper = formation_core::scenario::Scenario::from_toml(
            include_str!("../../../scenarios/paper-example2.toml"),
            "p.toml",
        )
        .unwrap();
        assert!(ViewGraph::of(&paper).epochs.is_empty(), "no events, no epochs");
    }

    #[test]
    fn the_graph_of_a_scenario_is_one_based_with_its_distances() {
        let text = crate::bench::polygon_scenario(4, 0.1);
        let s = formation_core::scenario::Scenario::from_toml(&text, "bench").unwrap();
        let g = ViewGraph::of(&s);
        assert_eq!((g.leader_agent, g.edges.len()), (s.leader_agent(), s.graph.edge_count()));
        let (i, j) = s.graph.edges()[0];
        assert_eq!(g.edges[0], (i as u32 + 1, j as u32 + 1, s.distances[0]));
    }

    #[test]
    fn a_frame_is_the_json_the_page_reads() {
        let live = Live {
            version: 3,
            step: Some(7),
            t: 0.007,
            p: vec![[0.0, 1.0], [2.0, -1.0]],
            target: Some([0.5, 0.5]),
            ade: None,
            sigma_min: Some(0.25),
            phase: "Running".into(),
            malformed: 0,
            ..Live::default()
        };
        let v: serde_json::Value = serde_json::from_str(&live.frame()).unwrap();
        assert_eq!(v["type"], "frame");
        assert_eq!(v["step"], 7);
        assert_eq!(v["p"][1][0], 2.0);
        assert_eq!(v["target"][1], 0.5);
        assert!(v["ade"].is_null());
        assert_eq!(v["sigma_min"], 0.25);
    }

    /// A WebSocket from another page's origin is refused (403); our own
    /// page's origin gets the hello and the frames.
    #[test]
    fn a_websocket_from_another_origin_is_refused() {
        use tungstenite::client::IntoClientRequest;
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        let live = Arc::new(Mutex::new(Live { version: 1, step: Some(3), ..Live::default() }));
        let stop = Arc::new(AtomicBool::new(false));
        let server = {
            let (live, stop) = (live.clone(), stop.clone());
            std::thread::spawn(move || {
                let mut clients = Vec::new();
                for _ in 0..2 {
                    let (stream, _) = listener.accept().unwrap();
                    let (live, stop) = (live.clone(), stop.clone());
                    clients.push(std::thread::spawn(move || client(stream, &live, "r", &stop)));
                }
                clients.into_iter().map(|c| c.join().unwrap()).collect::<Vec<_>>()
            })
        };
        let request = |origin: &str| {
            let mut r = format!("ws://127.0.0.1:{port}/ws").into_client_request().unwrap();
            r.headers_mut().insert("Origin", origin.parse().unwrap());
            r
        };
        let tcp = || TcpStream::connect(("127.0.0.1", port)).unwrap();
        match tungstenite::client(request("http://evil.example"), tcp()) {
            Err(tungstenite::handshake::HandshakeError::Failure(tungstenite::Error::Http(r))) => {
                assert_eq!(r.status(), 403)
            }
            other => panic!("another origin was let in: {:?}", other.map(|_| ())),
        }
        let (mut ws, _) = tungstenite::client(request(&format!("http://127.0.0.1:{port}")), tcp()).unwrap();
        let mut next =
            || -> serde_json::Value { serde_json::from_str(ws.read().unwrap().into_text().unwrap().as_str()).unwrap() };
        let hello = next();
        assert_eq!((hello["type"].as_str(), hello["run"].as_str()), (Some("hello"), Some("r")));
        assert_eq!(next()["step"], 3);
        // A live change: the page gets the graph again, with its new epoch.
        {
            let mut l = live.lock().unwrap();
            l.graph.graph.epochs.push(ViewEpoch {
                from: 5,
                edges: vec![(1, 2, 1.0)],
                absent: vec![3],
                leader_agent: 1,
            });
            l.graph.version += 1;
        }
        let again = next();
        assert_eq!((again["type"].as_str(), again["epochs"][0]["from"].as_u64()), (Some("hello"), Some(5)), "{again}");
        stop.store(true, Ordering::Relaxed);
        let results = server.join().unwrap();
        assert!(results[0].is_err(), "the refused handshake is an error: {results:?}");
    }

    /// The page ships in the binary and loads nothing from elsewhere.
    #[test]
    fn the_page_is_self_contained() {
        assert!(PAGE.contains("<canvas"), "the page draws on a canvas");
        assert!(PAGE.contains("/ws"), "the page opens the WebSocket");
        for external in ["http://", "https://", "//cdn", "<link "] {
            assert!(!PAGE.contains(external), "the page must not load {external}");
        }
    }
}
