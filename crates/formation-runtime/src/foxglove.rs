//! `formation view --foxglove`: a live run over Foxglove's WebSocket
//! protocol (`foxglove.websocket.v1`), so the Foxglove app connects to it
//! (Open connection → Foxglove WebSocket → `ws://127.0.0.1:8765`).
//!
//! Hand-written over `tungstenite` (the browser view's WebSocket) rather
//! than with the `foxglove` SDK crate, which needs Rust 1.88 (this
//! workspace: 1.85) and brings its own tokio-tungstenite, a second
//! tungstenite and prost; the server side of the protocol used here is a
//! handful of JSON ops and one binary frame (docs/output.md).
//!
//! The observer session subscribes to every key of the run; each data key
//! becomes a JSON channel named by its key (the JSON Schemas of `--record`)
//! when first heard, advertised to every client, and the channel
//! `formation/<run>/scene` (`foxglove.SceneUpdate`, [`formation_output::scene`])
//! gets the newest formation about 30 times a second. A subscriber gets each
//! channel's newest message at once, then every one after it. Clients whose
//! queue is full lose messages (counted), never the run; malformed client
//! messages are counted and answered with a warning status.

use crate::codec::{self};
use crate::keys::{self, RunId, Topic};
use crate::session::ZenohOptions;
use crate::view::{ViewError, ViewGraph};
use formation_core::messages::{LeaderBroadcast, StepStates};
use formation_output::scene::{self, FollowedGraph, Scene};
use std::collections::{BTreeMap, HashMap};
use std::net::TcpStream;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// The WebSocket subprotocol of Foxglove's protocol, the one spoken here.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";
/// Foxglove's default port for it.
pub const DEFAULT_PORT: u16 = 8765;
/// The scene is sent at most this often.
const SCENE_EVERY: Duration = Duration::from_millis(33);
/// Messages waiting for one client before newer ones are dropped for it.
const QUEUE: usize = 4096;
/// How long a client's thread waits for its client before sending what is queued.
const POLL: Duration = Duration::from_millis(10);

/// Browser origins that may connect: Foxglove's web app and pages of this
/// machine. Native clients (the desktop app, tests) send no origin.
fn origin_allowed(origin: &str) -> bool {
    let host_of = |rest: &str| rest.split(['/', ':']).next().unwrap_or("").to_owned();
    match origin.split_once("://") {
        Some(("https", rest)) if host_of(rest) == "app.foxglove.dev" => true,
        Some(("http" | "https", rest)) => matches!(host_of(rest).as_str(), "127.0.0.1" | "localhost"),
        Some(("file", _)) => true,
        _ => origin == "null",
    }
}

/// A message kept for a new subscriber: its log time and payload.
type Kept = (u64, Arc<[u8]>);

/// One advertised channel: JSON messages with a JSON Schema.
#[derive(Debug)]
struct Channel {
    id: u32,
    topic: String,
    schema_name: String,
    schema: String,
    /// Its newest message (log time, payload), for a new subscriber.
    last: Option<Kept>,
}

impl Channel {
    fn advertisement(&self) -> serde_json::Value {
        serde_json::json!({
            "id": self.id, "topic": self.topic, "encoding": "json",
            "schemaName": self.schema_name, "schemaEncoding": "jsonschema", "schema": self.schema,
        })
    }
}

/// What a client's thread is sent.
#[derive(Debug)]
enum Out {
    /// A new channel (its advertisement).
    Advertise(serde_json::Value),
    /// A message on channel `channel`.
    Message { channel: u32, time: u64, payload: Arc<[u8]> },
}

/// The channels and the connected clients.
#[derive(Debug, Default)]
struct HubState {
    channels: BTreeMap<u32, Channel>,
    by_topic: HashMap<String, u32>,
    clients: Vec<SyncSender<Out>>,
}

/// Counters of a server, for its last log line and tests.
#[derive(Debug, Default)]
struct Counters {
    /// Samples of the run that did not decode.
    malformed_samples: AtomicU64,
    /// Client messages that were not a known op (or not JSON).
    malformed_client: AtomicU64,
    /// Messages a slow client lost.
    dropped: AtomicU64,
}

#[derive(Debug, Default)]
struct Hub {
    state: Mutex<HubState>,
    counters: Counters,
}

impl Hub {
    /// The channel `topic`, advertised to every client when it is new.
    fn channel(state: &mut HubState, topic: &str, schema_name: &str, schema: impl FnOnce() -> String) -> u32 {
        if let Some(&id) = state.by_topic.get(topic) {
            return id;
        }
        let id = state.channels.len() as u32 + 1;
        let ch =
            Channel { id, topic: topic.to_owned(), schema_name: schema_name.to_owned(), schema: schema(), last: None };
        let ad = ch.advertisement();
        state.clients.retain(|c| !matches!(c.try_send(Out::Advertise(ad.clone())), Err(TrySendError::Disconnected(_))));
        state.channels.insert(id, ch);
        state.by_topic.insert(topic.to_owned(), id);
        id
    }

    /// Sends `payload` on `topic` to every client (and keeps it as the channel's newest).
    fn publish(&self, topic: &str, schema_name: &str, schema: impl FnOnce() -> String, time: u64, payload: Vec<u8>) {
        let Ok(mut state) = self.state.lock() else { return };
        let id = Self::channel(&mut state, topic, schema_name, schema);
        let payload: Arc<[u8]> = payload.into();
        if let Some(ch) = state.channels.get_mut(&id) {
            ch.last = Some((time, payload.clone()));
        }
        let dropped = &self.counters.dropped;
        state.clients.retain(|c| match c.try_send(Out::Message { channel: id, time, payload: payload.clone() }) {
            Ok(()) => true,
            Err(TrySendError::Full(_)) => {
                dropped.fetch_add(1, Ordering::Relaxed);
                true
            }
            Err(TrySendError::Disconnected(_)) => false,
        });
    }

    /// A new client: its queue and the channels advertised so far.
    fn join(&self) -> Option<(Receiver<Out>, Vec<serde_json::Value>)> {
        let mut state = self.state.lock().ok()?;
        let (tx, rx) = mpsc::sync_channel(QUEUE);
        state.clients.push(tx);
        Some((rx, state.channels.values().map(Channel::advertisement).collect()))
    }

    /// The newest message of channel `id`, if it exists and has one.
    fn last(&self, id: u32) -> Result<Option<Kept>, ()> {
        let state = self.state.lock().map_err(drop)?;
        state.channels.get(&id).map(|c| c.last.clone()).ok_or(())
    }
}

/// The newest formation heard.
#[derive(Debug, Default)]
struct Live {
    version: u64,
    step: u64,
    t: f64,
    positions: Vec<[f64; 3]>,
    target: Option<[f64; 3]>,
    /// The run's graph with the live changes announced since (as `formation view`'s).
    graph: FollowedGraph,
}

/// Serves run `run` over `foxglove.websocket.v1` on 127.0.0.1:`port` (0:
/// any free port) until Ctrl-C; calls `ready` with its `ws://` address
/// once it listens.
pub fn serve(
    opts: &ZenohOptions,
    run: &RunId,
    graph: ViewGraph,
    port: u16,
    ready: impl FnOnce(&str),
) -> Result<(), ViewError> {
    let (listener, address) = crate::view::bind_loopback(port)?;
    let session = opts.open()?;
    let hub = Arc::new(Hub::default());
    let scene_topic = scene::topic(run.as_str());
    // Advertised from the start: a client can subscribe before the run is there.
    if let Ok(mut state) = hub.state.lock() {
        Hub::channel(&mut state, &scene_topic, scene::SCHEMA_NAME, || scene::SCHEMA.to_owned());
    }
    let live = Arc::new(Mutex::new(Live { graph: FollowedGraph::new(graph.clone()), ..Live::default() }));
    let subscriber = {
        let (hub, live, run) = (hub.clone(), live.clone(), run.clone());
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
                let decoded = match crate::record::decode(&topic, &encoding, &bytes) {
                    None => return,
                    Some(Err(e)) => {
                        hub.counters.malformed_samples.fetch_add(1, Ordering::Relaxed);
                        tracing::debug!(key, "view: dropped a malformed message: {e}");
                        return;
                    }
                    Some(Ok(d)) => d,
                };
                let (type_name, json) = decoded.json();
                if let Ok(json) = json {
                    let schema = || formation_output::mcap::schema(type_name);
                    hub.publish(
                        key,
                        &format!("formation.{type_name}"),
                        schema,
                        formation_output::mcap::wall_clock_ns(),
                        json,
                    );
                }
                follow(&live, &topic, &encoding, &bytes);
            })
            .wait()
            .map_err(crate::session::zerr)?
    };
    let url = format!("ws://{address}");
    tracing::info!(%url, run = %run, protocol = SUBPROTOCOL, "view: serving Foxglove");
    ready(&url);
    let info = serde_json::json!({
        "op": "serverInfo",
        "name": format!("formation view (run {})", run.as_str()),
        "capabilities": [],
        "supportedEncodings": [],
        "metadata": {"run": run.as_str(), "frame_id": scene::FRAME},
        "sessionId": formation_output::mcap::wall_clock_ns().to_string(),
    })
    .to_string();
    let stop = crate::record::interrupted().clone();
    let mut scene = Scene::new(graph);
    let (mut drawn, mut graph_drawn, mut last_scene) = (0, 0, Instant::now());
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, peer)) => {
                let (hub, info, stop) = (hub.clone(), info.clone(), stop.clone());
                std::thread::spawn(move || match client(stream, &hub, &info, &stop) {
                    Ok(()) => tracing::info!(%peer, "view: a Foxglove client left"),
                    Err(e) => tracing::info!(%peer, "view: a Foxglove client left: {e}"),
                });
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(5)),
            Err(e) => tracing::warn!("view: accept: {e}"),
        }
        if last_scene.elapsed() >= SCENE_EVERY {
            last_scene = Instant::now();
            let update = live.lock().ok().filter(|l| l.version != drawn && !l.positions.is_empty()).map(|l| {
                drawn = l.version;
                if l.graph.version != graph_drawn {
                    graph_drawn = l.graph.version;
                    scene.set_graph(l.graph.graph.clone());
                }
                scene.update(l.step, l.t, &l.positions, l.target)
            });
            if let Some(update) = update {
                // Log time: the wall clock, Foxglove's live timeline (entities carry the simulated time).
                let now = formation_output::mcap::wall_clock_ns();
                hub.publish(
                    &scene_topic,
                    scene::SCHEMA_NAME,
                    || scene::SCHEMA.to_owned(),
                    now,
                    update.to_string().into_bytes(),
                );
            }
        }
    }
    let c = &hub.counters;
    tracing::info!(
        malformed_samples = c.malformed_samples.load(Ordering::Relaxed),
        malformed_client_messages = c.malformed_client.load(Ordering::Relaxed),
        dropped_for_slow_clients = c.dropped.load(Ordering::Relaxed),
        "view: stopped"
    );
    drop(subscriber);
    let _ = session.close().wait();
    Ok(())
}

/// Updates the newest formation from a sample of the plant's batch or the
/// leader's broadcast.
fn follow(live: &Mutex<Live>, topic: &Topic, encoding: &str, bytes: &[u8]) {
    let Ok(mut live) = live.lock() else { return };
    match topic {
        Topic::States => {
            if let Ok(batch) = codec::decode_checked::<StepStates>(encoding, bytes) {
                live.graph.follow(batch.step, batch.reschedule.as_ref());
                live.step = batch.step;
                live.t = batch.states.first().map_or(live.t, |s| s.t);
                let n = batch.states.iter().map(|s| s.agent as usize).max().unwrap_or(0);
                live.positions = vec![[f64::NAN; 3]; n];
                for s in &batch.states {
                    if let Some(slot) = (s.agent as usize).checked_sub(1).and_then(|i| live.positions.get_mut(i)) {
                        *slot = scene::point(&s.p);
                    }
                }
                live.version += 1;
            }
        }
        Topic::Broadcast => {
            if let Ok(b) = codec::decode_checked::<LeaderBroadcast>(encoding, bytes) {
                live.target = scene::target(&live.positions, &b.e_r, live.graph.graph.leader_at(b.step));
                live.version += 1;
            }
        }
        _ => {}
    }
}

/// The subprotocol list of a handshake offers ours.
fn offers_ours(request: &tungstenite::handshake::server::Request) -> bool {
    request
        .headers()
        .get_all("sec-websocket-protocol")
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|p| p.trim() == SUBPROTOCOL)
}

fn refuse(status: tungstenite::http::StatusCode, why: String) -> tungstenite::handshake::server::ErrorResponse {
    let mut refusal = tungstenite::handshake::server::ErrorResponse::new(Some(why));
    *refusal.status_mut() = status;
    refusal
}

/// A client's subscriptions: subscription id → channel id.
type Subscriptions = BTreeMap<u32, u32>;

/// The binary message-data frame: opcode 1, subscription id (u32 LE), log
/// time (u64 LE, ns), payload.
fn message_frame(subscription: u32, time: u64, payload: &[u8]) -> Vec<u8> {
    let mut frame = Vec::with_capacity(13 + payload.len());
    frame.push(0x01);
    frame.extend_from_slice(&subscription.to_le_bytes());
    frame.extend_from_slice(&time.to_le_bytes());
    frame.extend_from_slice(payload);
    frame
}

fn status(level: u8, message: &str) -> tungstenite::Message {
    tungstenite::Message::text(serde_json::json!({"op": "status", "level": level, "message": message}).to_string())
}

/// What a client asked: the frames to send it now (a new subscription's
/// newest message, a warning status), or `Err` for a malformed message.
fn handle_op(text: &str, subs: &mut Subscriptions, hub: &Hub) -> Result<Vec<tungstenite::Message>, String> {
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| format!("not JSON: {e}"))?;
    let mut out = Vec::new();
    match v.get("op").and_then(serde_json::Value::as_str) {
        Some("subscribe") => {
            let list = v
                .get("subscriptions")
                .and_then(serde_json::Value::as_array)
                .ok_or("subscribe without subscriptions")?;
            for s in list {
                let field = |k: &str| s.get(k).and_then(serde_json::Value::as_u64).and_then(|x| u32::try_from(x).ok());
                let (Some(id), Some(channel)) = (field("id"), field("channelId")) else {
                    return Err(format!("subscribe: {s} has no u32 id and channelId"));
                };
                if subs.contains_key(&id) {
                    out.push(status(1, &format!("subscription {id} exists already; ignored")));
                    continue;
                }
                match hub.last(channel) {
                    Err(()) => out.push(status(1, &format!("no channel {channel}; subscription {id} ignored"))),
                    Ok(last) => {
                        subs.insert(id, channel);
                        if let Some((time, payload)) = last {
                            out.push(tungstenite::Message::binary(message_frame(id, time, &payload)));
                        }
                    }
                }
            }
        }
        Some("unsubscribe") => {
            let list = v
                .get("subscriptionIds")
                .and_then(serde_json::Value::as_array)
                .ok_or("unsubscribe without subscriptionIds")?;
            for id in list {
                let id = id
                    .as_u64()
                    .and_then(|x| u32::try_from(x).ok())
                    .ok_or_else(|| format!("unsubscribe: {id} is no u32"))?;
                subs.remove(&id);
            }
        }
        Some(op) => return Err(format!("op {op:?} is not supported by this server")),
        None => return Err("a message without an op".into()),
    }
    Ok(out)
}

/// One Foxglove client: the handshake (our subprotocol, an allowed origin),
/// serverInfo and the channels, then its ops and the messages it subscribed to.
fn client(stream: TcpStream, hub: &Hub, info: &str, stop: &AtomicBool) -> Result<(), String> {
    stream.set_nonblocking(false).map_err(|e| e.to_string())?;
    stream.set_read_timeout(Some(Duration::from_secs(5))).map_err(|e| e.to_string())?;
    let check = |request: &tungstenite::handshake::server::Request,
                 mut response: tungstenite::handshake::server::Response| {
        use tungstenite::http::StatusCode;
        if let Some(origin) = request.headers().get("origin").map(|o| o.to_str().unwrap_or("")) {
            if !origin_allowed(origin) {
                return Err(refuse(StatusCode::FORBIDDEN, format!("origin {origin} may not watch this run")));
            }
        }
        if !offers_ours(request) {
            return Err(refuse(
                StatusCode::BAD_REQUEST,
                format!("this server speaks the subprotocol {SUBPROTOCOL} only"),
            ));
        }
        response
            .headers_mut()
            .insert("sec-websocket-protocol", tungstenite::http::HeaderValue::from_static(SUBPROTOCOL));
        Ok(response)
    };
    let mut ws = tungstenite::accept_hdr(stream, check).map_err(|e| e.to_string())?;
    ws.get_ref().set_read_timeout(Some(POLL)).map_err(|e| e.to_string())?;
    let (rx, channels) = hub.join().ok_or("the server is stopping")?;
    ws.send(tungstenite::Message::text(info.to_owned())).map_err(|e| e.to_string())?;
    let advertise = |channels: Vec<serde_json::Value>| {
        tungstenite::Message::text(serde_json::json!({"op": "advertise", "channels": channels}).to_string())
    };
    ws.send(advertise(channels)).map_err(|e| e.to_string())?;
    let mut subs = Subscriptions::new();
    while !stop.load(Ordering::Relaxed) {
        match ws.read() {
            Ok(tungstenite::Message::Text(text)) => match handle_op(text.as_str(), &mut subs, hub) {
                Ok(frames) => {
                    for f in frames {
                        ws.write(f).map_err(|e| e.to_string())?;
                    }
                }
                Err(why) => {
                    hub.counters.malformed_client.fetch_add(1, Ordering::Relaxed);
                    tracing::debug!("view: a malformed client message: {why}");
                    ws.write(status(1, &format!("ignored: {why}"))).map_err(|e| e.to_string())?;
                }
            },
            Ok(tungstenite::Message::Binary(_)) => {
                // Client publishing is not a capability of this server.
                hub.counters.malformed_client.fetch_add(1, Ordering::Relaxed);
                ws.write(status(1, "ignored: this server takes no binary messages")).map_err(|e| e.to_string())?;
            }
            Ok(tungstenite::Message::Close(_)) => return Ok(()),
            Ok(_) => {}
            Err(tungstenite::Error::Io(e))
                if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => return Ok(()),
            Err(e) => return Err(e.to_string()),
        }
        for out in rx.try_iter().take(QUEUE) {
            match out {
                Out::Advertise(ch) => ws.write(advertise(vec![ch])).map_err(|e| e.to_string())?,
                Out::Message { channel, time, payload } => {
                    for (&id, _) in subs.iter().filter(|(_, &c)| c == channel) {
                        ws.write(tungstenite::Message::binary(message_frame(id, time, &payload)))
                            .map_err(|e| e.to_string())?;
                    }
                }
            }
        }
        ws.flush().map_err(|e| e.to_string())?;
    }
    let _ = ws.close(None);
    let _ = ws.flush();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn foxglove_s_app_and_this_machine_s_pages_may_connect_others_not() {
        for ok in ["https://app.foxglove.dev", "http://127.0.0.1:8080", "http://localhost", "file://", "null"] {
            assert!(origin_allowed(ok), "{ok}");
        }
        for bad in
            ["https://evil.example", "https://app.foxglove.dev.evil.example", "http://127.0.0.1.evil.example", ""]
        {
            assert!(!origin_allowed(bad), "{bad}");
        }
    }

    #[test]
    fn a_message_frame_is_opcode_subscription_time_payload() {
        let f = message_frame(7, 0x0102_0304_0506_0708, b"{}");
        assert_eq!(f, [&[1u8, 7, 0, 0, 0, 8, 7, 6, 5, 4, 3, 2, 1][..], b"{}"].concat());
    }

    #[test]
    fn ops_subscribe_unsubscribe_and_malformed_ones_are_told_apart() {
        let hub = Hub::default();
        hub.publish("a", "formation.AgentState", || "{}".into(), 5, b"{\"x\":1}".to_vec());
        let mut subs = Subscriptions::new();
        let frames =
            handle_op(r#"{"op":"subscribe","subscriptions":[{"id":3,"channelId":1}]}"#, &mut subs, &hub).unwrap();
        assert_eq!(subs, BTreeMap::from([(3, 1)]));
        assert_eq!(frames, [tungstenite::Message::binary(message_frame(3, 5, b"{\"x\":1}"))], "the newest at once");
        let warn =
            handle_op(r#"{"op":"subscribe","subscriptions":[{"id":4,"channelId":9}]}"#, &mut subs, &hub).unwrap();
        assert!(matches!(&warn[..], [tungstenite::Message::Text(t)] if t.as_str().contains("no channel 9")));
        assert_eq!(subs.len(), 1);
        handle_op(r#"{"op":"unsubscribe","subscriptionIds":[3]}"#, &mut subs, &hub).unwrap();
        assert!(subs.is_empty());
        for bad in [
            "not json",
            "{}",
            r#"{"op":"publish"}"#,
            r#"{"op":"subscribe"}"#,
            r#"{"op":"subscribe","subscriptions":[{"id":-1,"channelId":1}]}"#,
        ] {
            assert!(handle_op(bad, &mut subs, &hub).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_new_channel_is_advertised_to_clients_and_a_full_queue_drops_not_blocks() {
        let hub = Hub::default();
        let (rx, before) = hub.join().unwrap();
        assert!(before.is_empty());
        hub.publish("k", "formation.X", || "{}".into(), 1, vec![1]);
        let got: Vec<Out> = rx.try_iter().collect();
        assert!(
            matches!(&got[0], Out::Advertise(ad) if ad["topic"] == "k" && ad["id"] == 1 && ad["encoding"] == "json")
        );
        assert!(matches!(&got[1], Out::Message { channel: 1, time: 1, .. }));
        for i in 0..QUEUE as u64 + 10 {
            hub.publish("k", "formation.X", || "{}".into(), i, vec![]);
        }
        assert_eq!(hub.counters.dropped.load(Ordering::Relaxed), 10);
        drop(rx);
        hub.publish("k", "formation.X", || "{}".into(), 0, vec![]);
        assert!(hub.state.lock().unwrap().clients.is_empty(), "a client that left is forgotten");
    }
}
