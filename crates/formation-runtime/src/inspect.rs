//! `formation tap` and `formation topics`: look at a live run from outside,
//! as `ros2 topic echo` / `ros2 topic list` do.

use crate::codec;
use crate::keys::{self, RunId, Topic};
use crate::session::ZenohOptions;
use std::collections::BTreeMap;
use std::io::Write;
use std::sync::mpsc;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Why inspection failed.
#[derive(Debug, thiserror::Error)]
pub enum InspectError {
    /// Session problems.
    #[error(transparent)]
    Session(#[from] crate::session::SessionError),
    /// A Zenoh call failed.
    #[error(transparent)]
    Zenoh(#[from] crate::session::ZenohError),
    /// No endpoint could be reached in time.
    #[error(
        "could not reach any of {endpoints:?} within {waited:?} (is the run's plant or router up? see --endpoint)"
    )]
    Unreachable {
        /// The endpoints tried.
        endpoints: Vec<String>,
        /// How long.
        waited: Duration,
    },
    /// stdout closed.
    #[error("writing to stdout")]
    Io(#[from] std::io::Error),
    /// `formation event`: the plant did not apply the event.
    #[error("the plant refused the event: {0}")]
    EventRefused(String),
    /// `formation event`: no plant of the run answered.
    #[error("no plant of run {run} answered within {waited:?} (is the run in lockstep and still running?)")]
    NoPlant {
        /// The run.
        run: String,
        /// How long.
        waited: Duration,
    },
}

/// `formation event`: asks run `run`'s plant to apply `event` (one
/// `[[events]]` table without `step`, TOML) at its next step, waiting up to
/// `waited` for its answer; the step and the applied event (JSON, as
/// `summary.json` lists it).
pub fn send_event(
    opts: &ZenohOptions,
    run: &RunId,
    event: &str,
    connect_timeout: Duration,
    waited: Duration,
) -> Result<(u64, String), InspectError> {
    use formation_core::messages::{EventReply, EventRequest};
    let session = open_observer(opts, connect_timeout)?;
    let payload = codec::encode(&EventRequest { event: event.to_string() });
    let replies = session
        .get(keys::plant_event(run))
        .payload(payload)
        .encoding(codec::zenoh_encoding::<EventRequest>())
        .timeout(waited)
        .wait()
        .map_err(zerr)?;
    while let Ok(reply) = replies.recv() {
        let Ok(sample) = reply.result() else { continue };
        let bytes = sample.payload().to_bytes();
        match codec::decode_checked::<EventReply>(&sample.encoding().to_string(), &bytes) {
            Ok(reply) => return reply.into_result().map_err(InspectError::EventRefused),
            Err(e) => tracing::warn!("event: a reply that does not decode: {e}"),
        }
    }
    Err(InspectError::NoPlant { run: run.as_str().to_string(), waited })
}

use crate::session::zerr;

/// One line of `tap` output for a sample on `key`.
pub fn tap_line(key: &str, encoding: &str, payload: &[u8]) -> serde_json::Value {
    match keys::parse(key) {
        Some((run, topic)) => match codec::decode_to_json(&topic, payload) {
            Ok(msg) => serde_json::json!({ "key": key, "run": run.as_str(), "encoding": encoding, "message": msg }),
            Err(e) => {
                serde_json::json!({ "key": key, "encoding": encoding, "error": e.to_string(), "bytes": payload.len() })
            }
        },
        None => {
            serde_json::json!({ "key": key, "encoding": encoding, "error": "not a formation key", "bytes": payload.len() })
        }
    }
}

/// An observer retries its connection every 50 ms (not the processes' 100 to
/// 500 ms back-off), so that one started before a run is connected before the
/// plant's step 0.
pub(crate) const OBSERVER_RETRY_JSON5: &str = "{period_init_ms:50,period_max_ms:50,period_increase_factor:1}";

/// Opens an observer's session and waits until it reaches a peer or a
/// router, up to `timeout`; an error names the endpoints otherwise.
fn open_observer(opts: &ZenohOptions, timeout: Duration) -> Result<zenoh::Session, InspectError> {
    let session = open_observer_session(opts)?;
    wait_for_peer(session, opts, timeout)
}

/// Opens an observer's session (fast connect retry), without waiting.
fn open_observer_session(opts: &ZenohOptions) -> Result<zenoh::Session, InspectError> {
    let mut config = opts.to_config()?;
    config
        .insert_json5("connect/retry", OBSERVER_RETRY_JSON5)
        .map_err(|e| crate::session::SessionError::Open(e.to_string()))?;
    Ok(zenoh::open(config).wait().map_err(|e| crate::session::SessionError::Open(e.to_string()))?)
}

/// Waits until `session` reaches a peer or a router, up to `timeout`.
fn wait_for_peer(
    session: zenoh::Session,
    opts: &ZenohOptions,
    timeout: Duration,
) -> Result<zenoh::Session, InspectError> {
    let deadline = Instant::now() + timeout;
    loop {
        let info = session.info();
        let peers = info.peers_zid().wait().count() + info.routers_zid().wait().count();
        if peers > 0 {
            return Ok(session);
        }
        if Instant::now() >= deadline {
            let _ = session.close().wait();
            return Err(InspectError::Unreachable { endpoints: opts.connect.clone(), waited: timeout });
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Subscribes to `keyexpr` and prints each message decoded (one JSON object a
/// line), or with `hz` the per-key rates every second. Liveliness tokens under
/// `keyexpr` are printed too, as `Alive` messages with `"alive": true` when a
/// process appears and `false` when it goes (not counted in `count`, not in
/// the rates). Stops after `count` data messages or `duration` seconds when
/// those are non-zero.
pub fn tap(
    opts: &ZenohOptions,
    keyexpr: &str,
    hz: bool,
    count: u64,
    duration: f64,
    connect_timeout: Duration,
) -> Result<(), InspectError> {
    // Subscribe before a peer is there: the declarations then go out with
    // the first handshake, and a tap started before the run hears it from
    // its first steps.
    let session = open_observer_session(opts)?;
    // (key, encoding, payload, Some(present) for a liveliness change)
    let (tx, rx) = mpsc::channel::<(String, String, Vec<u8>, Option<bool>)>();
    let data_tx = tx.clone();
    let sub = session
        .declare_subscriber(keyexpr)
        .callback(move |s| {
            let _ = data_tx.send((
                s.key_expr().as_str().to_string(),
                s.encoding().to_string(),
                s.payload().to_bytes().into_owned(),
                None,
            ));
        })
        .wait()
        .map_err(zerr)?;
    let alive_sub = session
        .liveliness()
        .declare_subscriber(keyexpr)
        .history(true)
        .callback(move |s| {
            let present = s.kind() == zenoh::sample::SampleKind::Put;
            let _ = tx.send((s.key_expr().as_str().to_string(), String::new(), Vec::new(), Some(present)));
        })
        .wait()
        .map_err(zerr)?;
    let session = match wait_for_peer(session.clone(), opts, connect_timeout) {
        Ok(s) => s,
        Err(e) => {
            drop((sub, alive_sub));
            return Err(e);
        }
    };
    tracing::info!(keyexpr, "tap: listening");
    let start = Instant::now();
    let end = (duration > 0.0).then(|| start + Duration::from_secs_f64(duration));
    let mut seen = 0u64;
    let mut rates: BTreeMap<String, u64> = BTreeMap::new();
    let mut window = Instant::now();
    let stdout = std::io::stdout();
    let result = loop {
        if end.is_some_and(|e| Instant::now() >= e) || (count > 0 && seen >= count) {
            break Ok(());
        }
        let wait = Duration::from_millis(100);
        match rx.recv_timeout(wait) {
            Ok((key, encoding, payload, alive)) => {
                if alive.is_none() {
                    seen += 1;
                }
                if hz {
                    if alive.is_none() {
                        *rates.entry(key).or_default() += 1;
                    }
                } else {
                    let mut line = tap_line(&key, &encoding, &payload);
                    if let (Some(present), Some(obj)) = (alive, line.as_object_mut()) {
                        obj.remove("encoding");
                        obj.insert("alive".into(), present.into());
                    }
                    let mut out = stdout.lock();
                    if let Err(e) = writeln!(out, "{line}").and_then(|()| out.flush()) {
                        break Err(e.into());
                    }
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break Ok(()),
        }
        if hz && window.elapsed() >= Duration::from_secs(1) {
            let secs = window.elapsed().as_secs_f64();
            let obj: serde_json::Map<String, serde_json::Value> = rates
                .iter()
                .map(|(k, n)| (k.clone(), serde_json::json!((*n as f64 / secs * 10.0).round() / 10.0)))
                .collect();
            println!("{}", serde_json::json!({ "hz": obj }));
            rates.clear();
            window = Instant::now();
        }
    };
    drop(sub);
    drop(alive_sub);
    let _ = session.close().wait();
    result
}

/// Lists live processes (liveliness tokens under `formation/**`, or of one
/// run) and the keys that carried data during `listen` seconds, with message
/// counts.
pub fn topics(
    opts: &ZenohOptions,
    run: Option<&RunId>,
    listen: f64,
    connect_timeout: Duration,
) -> Result<(), InspectError> {
    let session = open_observer(opts, connect_timeout)?;
    let (tx, rx) = mpsc::channel();
    let scope = run.map_or_else(keys::everything, keys::run_all);
    let sub = session
        .declare_subscriber(&scope)
        .callback(move |s| {
            let _ = tx.send(s.key_expr().as_str().to_string());
        })
        .wait()
        .map_err(zerr)?;
    let deadline = Instant::now() + Duration::from_secs_f64(listen.max(0.0));
    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    while let Ok(key) = rx.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
        *counts.entry(key).or_default() += 1;
    }
    let replies = session.liveliness().get(&scope).timeout(Duration::from_secs(2)).wait().map_err(zerr)?;
    let mut alive = Vec::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            let key = sample.key_expr().as_str().to_string();
            let who = match keys::parse(&key) {
                Some((run, Topic::Alive(p))) => format!("{run}: {p}"),
                _ => key.clone(),
            };
            alive.push(who);
        }
    }
    alive.sort();
    println!("live processes ({}):", alive.len());
    for a in &alive {
        println!("  {a}");
    }
    println!("keys seen in {listen} s ({}):", counts.len());
    for (k, n) in &counts {
        println!("  {k}  ({n} messages)");
    }
    drop(sub);
    let _ = session.close().wait();
    Ok(())
}
