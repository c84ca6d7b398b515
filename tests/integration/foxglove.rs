//! `formation view --foxglove`: a live lockstep `launch` served over
//! Foxglove's WebSocket protocol, checked with a WebSocket client as the
//! Foxglove app would use it: the subprotocol, serverInfo, the advertised
//! channels, subscribe, and binary message frames of the scene.

use crate::distributed::spawn_launch_with;
use crate::support::{self, Proc};
use std::net::TcpStream;
use std::time::{Duration, Instant};
use tungstenite::client::IntoClientRequest;
use tungstenite::Message;

const T: Duration = Duration::from_secs(90);
const SUBPROTOCOL: &str = "foxglove.websocket.v1";

type Ws = tungstenite::WebSocket<TcpStream>;

/// A handshake to `url` offering `protocols` (none: no header).
fn connect(url: &str, protocols: Option<&str>) -> Result<(Ws, tungstenite::handshake::client::Response), String> {
    let mut request = url.into_client_request().unwrap();
    if let Some(p) = protocols {
        request.headers_mut().insert("Sec-WebSocket-Protocol", p.parse().unwrap());
    }
    let addr = url.trim_start_matches("ws://");
    let tcp = TcpStream::connect(addr).unwrap_or_else(|e| panic!("{addr}: {e}"));
    // Generous: a read never waits longer than this for the server.
    tcp.set_read_timeout(Some(T)).unwrap();
    tungstenite::client(request, tcp).map_err(|e| match e {
        tungstenite::HandshakeError::Failure(tungstenite::Error::Http(r)) => format!("HTTP {}", r.status()),
        other => other.to_string(),
    })
}

/// The next text message as JSON (binary frames before it are skipped and returned).
fn next_text(ws: &mut Ws) -> serde_json::Value {
    loop {
        match ws.read().expect("a message from the server") {
            Message::Text(t) => return serde_json::from_str(t.as_str()).unwrap_or_else(|e| panic!("{e}: {t}")),
            Message::Binary(_) | Message::Ping(_) | Message::Pong(_) | Message::Frame(_) => {}
            Message::Close(c) => panic!("the server closed: {c:?}"),
        }
    }
}

/// The advertised channel of `topic` among the advertise ops read so far.
fn channel<'a>(channels: &'a [serde_json::Value], topic: &str) -> Option<&'a serde_json::Value> {
    channels.iter().find(|c| c["topic"] == topic)
}

/// A live lockstep paper run in Foxglove: the server picks
/// `foxglove.websocket.v1` (and refuses a client that does not offer it),
/// sends serverInfo and advertises the `foxglove.SceneUpdate` channel;
/// malformed client messages get a warning and change nothing; after
/// `subscribe`, binary frames (opcode 1, the subscription id, a time) carry
/// SceneUpdates with a sphere for each of the 4 agents and the 5 edges;
/// every key of the run is advertised as a JSON channel (the plant's status
/// is subscribed to and received); SIGTERM stops the server cleanly.
#[test]
fn a_live_run_is_served_over_the_foxglove_websocket_protocol() {
    let dir = support::tempdir();
    let scen = support::scenario("paper-example2");
    let endpoint = support::free_endpoint();
    let run = support::unique_run("foxglove");
    let view = Proc::spawn(
        args!["view", "--foxglove", "--run", &run, "--scenario", &scen, "--endpoint", &endpoint, "--port", "0"],
        dir.path(),
    );
    let line = view
        .wait_stdout(Duration::from_secs(30), |l| l.starts_with("view: run"))
        .unwrap_or_else(|| panic!("the Foxglove server did not start:\n{}", view.stderr()));
    let url = line.rsplit(' ').next().unwrap().to_owned();
    assert!(url.starts_with("ws://127.0.0.1:"), "{line}");

    assert_eq!(connect(&url, None).err().as_deref(), Some("HTTP 400 Bad Request"), "no subprotocol, no connection");
    // A list of offers (no space after the comma: tungstenite's client does not trim).
    let (mut ws, response) = connect(&url, Some(&format!("other.v2,{SUBPROTOCOL}"))).expect("the handshake");
    let chosen = response.headers().get("sec-websocket-protocol").map(|v| v.to_str().unwrap().to_owned());
    assert_eq!(chosen.as_deref(), Some(SUBPROTOCOL));
    let info = next_text(&mut ws);
    assert_eq!(info["op"], "serverInfo", "{info}");
    assert!(info["name"].as_str().is_some_and(|n| n.contains(&run)), "{info}");
    assert!(info["capabilities"].is_array() && info["sessionId"].is_string(), "{info}");
    let ad = next_text(&mut ws);
    assert_eq!(ad["op"], "advertise", "{ad}");
    let mut channels: Vec<serde_json::Value> = ad["channels"].as_array().unwrap().clone();
    let scene_topic = format!("formation/{run}/scene");
    let scene = channel(&channels, &scene_topic).unwrap_or_else(|| panic!("no scene channel: {ad}")).clone();
    assert_eq!(scene["schemaName"], "foxglove.SceneUpdate");
    assert_eq!((&scene["encoding"], &scene["schemaEncoding"]), (&"json".into(), &"jsonschema".into()));
    let schema: serde_json::Value = serde_json::from_str(scene["schema"].as_str().unwrap()).expect("a JSON Schema");
    assert_eq!(schema["title"], "foxglove.SceneUpdate");

    // Malformed client messages: a warning each, the connection kept.
    ws.send(Message::text("not json")).unwrap();
    ws.send(Message::text(r#"{"op":"subscribe","subscriptions":[{"id":1,"channelId":99999}]}"#)).unwrap();
    ws.send(Message::binary(vec![1, 2, 3])).unwrap();
    for _ in 0..3 {
        let s = next_text(&mut ws);
        assert_eq!((&s["op"], &s["level"]), (&"status".into(), &1.into()), "{s}");
    }
    let scene_sub = 42u32;
    let subscribe =
        serde_json::json!({"op": "subscribe", "subscriptions": [{"id": scene_sub, "channelId": scene["id"]}]});
    ws.send(Message::text(subscribe.to_string())).unwrap();

    let launch = spawn_launch_with(&scen, &dir.path().join("l"), "2", &endpoint, &run, dir.path(), &["--no-plot"]);
    let status_topic = format!("formation/{run}/plant/status");
    let (status_sub, mut status_subscribed, mut got_status) = (43u32, false, false);
    let mut scenes = 0;
    let deadline = Instant::now() + T;
    while scenes == 0 || !got_status {
        assert!(Instant::now() < deadline, "{scenes} scenes, status {got_status} in {T:?}:\n{}", view.stderr());
        match ws.read().expect("a message from the server") {
            Message::Text(t) => {
                let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
                assert_eq!(v["op"], "advertise", "{v}");
                channels.extend(v["channels"].as_array().unwrap().iter().cloned());
                if let (false, Some(c)) = (status_subscribed, channel(&channels, &status_topic)) {
                    assert_eq!(c["schemaName"], "formation.PlantStatus", "{c}");
                    let sub = serde_json::json!({"op": "subscribe", "subscriptions": [{"id": status_sub, "channelId": c["id"]}]});
                    ws.send(Message::text(sub.to_string())).unwrap();
                    status_subscribed = true;
                }
            }
            Message::Binary(b) => {
                assert!(b.len() > 13 && b[0] == 0x01, "a message-data frame: {:?}", &b[..b.len().min(16)]);
                let id = u32::from_le_bytes(b[1..5].try_into().unwrap());
                let time = u64::from_le_bytes(b[5..13].try_into().unwrap());
                assert!(time > 0, "a log time");
                let v: serde_json::Value = serde_json::from_slice(&b[13..]).expect("a JSON payload");
                if id == status_sub {
                    assert!(v["phase"].is_string() && v["step"].is_u64(), "{v}");
                    got_status = true;
                    continue;
                }
                assert_eq!(id, scene_sub, "only subscribed channels arrive");
                let entities = v["entities"].as_array().unwrap_or_else(|| panic!("no entities: {v}"));
                for i in 1..=4 {
                    let agent = entities.iter().find(|e| e["id"] == format!("agent/{i}"));
                    let spheres = agent.and_then(|a| a["spheres"].as_array()).map_or(0, Vec::len);
                    assert_eq!(spheres, 1, "agent {i}'s sphere: {v}");
                    assert_eq!(agent.unwrap()["frame_id"], "world");
                }
                let edges = entities.iter().find(|e| e["id"] == "edges").expect("the edges");
                assert_eq!(edges["lines"][0]["points"].as_array().unwrap().len(), 10, "5 edges, 2 points each");
                assert_eq!(edges["lines"][0]["colors"].as_array().unwrap().len(), 10, "a colour per point");
                scenes += 1;
            }
            _ => {}
        }
    }
    let keys: Vec<&str> = channels.iter().filter_map(|c| c["topic"].as_str()).collect();
    assert!(keys.contains(&format!("formation/{run}/plant/states").as_str()), "{keys:?}");
    ws.send(Message::text(
        serde_json::json!({"op": "unsubscribe", "subscriptionIds": [scene_sub, status_sub]}).to_string(),
    ))
    .unwrap();
    launch.finish(T).assert_success("the launch watched in Foxglove");
    assert!(support::signal(view.pid() as i32, "TERM"), "kill -TERM the server");
    let o = view.finish(Duration::from_secs(20));
    o.assert_success("the Foxglove server, stopped by SIGTERM");
    // Not JSON and a binary frame are malformed; a subscribe to no channel is only warned of.
    assert!(o.stderr.contains("malformed_client_messages=2"), "{}", support::tail(&o.stderr, 4000));
}

/// A `formation record` file played through `view FILE --foxglove` (replayed
/// onto a private endpoint at 1/50 of its pace): a subscriber to the scene
/// gets the 4 agents' spheres and the paper graph's 5 edges.
#[test]
fn a_recording_plays_in_foxglove() {
    let dir = support::tempdir();
    let (file, _run) = crate::record::record_a_launch(dir.path());
    let scen = support::scenario("paper-example2");
    let view = Proc::spawn(
        args!["view", &file, "--foxglove", "--speed", "0.02", "--scenario", &scen, "--port", "0"],
        dir.path(),
    );
    let line = view
        .wait_stdout(Duration::from_secs(30), |l| l.starts_with("view: run"))
        .unwrap_or_else(|| panic!("the Foxglove server did not start:\n{}", view.stderr()));
    let url = line.rsplit(' ').next().unwrap().to_owned();
    let (mut ws, _) = connect(&url, Some(SUBPROTOCOL)).expect("the handshake");
    assert_eq!(next_text(&mut ws)["op"], "serverInfo");
    let ad = next_text(&mut ws);
    let scene = ad["channels"].as_array().unwrap().iter().find(|c| c["schemaName"] == "foxglove.SceneUpdate");
    let id = scene.unwrap_or_else(|| panic!("no scene channel: {ad}"))["id"].clone();
    let subscribe = serde_json::json!({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": id}]});
    ws.send(Message::text(subscribe.to_string())).unwrap();
    let deadline = Instant::now() + T;
    let scene = loop {
        assert!(Instant::now() < deadline, "no scene in {T:?}:\n{}", view.stderr());
        if let Message::Binary(b) = ws.read().expect("a message from the server") {
            assert_eq!(u32::from_le_bytes(b[1..5].try_into().unwrap()), 7);
            break serde_json::from_slice::<serde_json::Value>(&b[13..]).expect("JSON");
        }
    };
    let entities = scene["entities"].as_array().unwrap();
    let spheres = entities.iter().filter(|e| e["spheres"].as_array().is_some_and(|s| s.len() == 1)).count();
    assert_eq!(spheres, 4, "{scene}");
    let edges = entities.iter().find(|e| e["id"] == "edges").expect("the edges");
    assert_eq!(edges["lines"][0]["points"].as_array().unwrap().len(), 10, "{scene}");
    assert!(support::signal(view.pid() as i32, "TERM"), "kill -TERM the server");
    view.finish(Duration::from_secs(20)).assert_success("the Foxglove view of a recording, stopped by SIGTERM");
}
