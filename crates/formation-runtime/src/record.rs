//! `formation record` and `formation replay`: a live run into an MCAP file
//! and back onto Zenoh (like `ros2 bag record` / `ros2 bag play`).
//!
//! [`record`] is an observer (as `formation tap`): it subscribes to every
//! data key and liveliness token of one run and writes each message twice,
//! as JSON on a channel named by its key (the schemas of `sim --record`, so
//! Foxglove charts it) and as its exact bytes on `raw/<key>` with the Zenoh
//! encoding and attachment (for [`replay`]). It stops when the run ends (the
//! plant's `Done`/`Failed` status or its token going away, then a short quiet
//! period for messages still in flight) or on Ctrl-C/SIGTERM, and always
//! finishes the file. The layout is in `docs/recording.md`.

use crate::codec::{self, CodecError, WireMessage};
use crate::inspect::InspectError;
use crate::keys::{self, Process, RunId, Topic};
use crate::session::{self, zerr, SessionError, ZenohError, ZenohOptions};
use formation_core::messages::{
    AgentControl, AgentState, CatchUp, LeaderBroadcast, Phase, PlantStatus, StepControls, StepStates,
};
use formation_output::mcap::{self as file, RecordedEvent, WireEvent, WireRecorder};
use formation_output::OutputError;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, OnceLock};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Why recording or replaying failed.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// Connecting the observer (e.g. nothing answered at the endpoint).
    #[error(transparent)]
    Inspect(#[from] InspectError),
    /// The MCAP file.
    #[error(transparent)]
    Output(#[from] OutputError),
    /// Session configuration.
    #[error(transparent)]
    Session(#[from] SessionError),
    /// A Zenoh call.
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
    /// A recording that cannot be replayed as asked.
    #[error("{}: {message}", path.display())]
    File {
        /// The recording.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A replay speed that is not a number ≥ 0.
    #[error("--speed {0}: must be a finite number >= 0 (0 = as fast as possible)")]
    Speed(f64),
}

/// After the run ended, recording goes on until nothing was heard for this
/// long (messages of other publishers still in flight) …
const QUIET: Duration = Duration::from_millis(500);
/// … but no longer than this.
const LINGER_MAX: Duration = Duration::from_secs(5);
/// Progress lines at most this often.
const PROGRESS_EVERY: Duration = Duration::from_secs(2);
/// A replay waits this long after its last put before closing its session,
/// so the last messages leave it.
const REPLAY_LINGER: Duration = Duration::from_millis(500);

/// Set by Ctrl-C or SIGTERM (one handler per process).
pub(crate) fn interrupted() -> &'static Arc<AtomicBool> {
    static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();
    FLAG.get_or_init(|| {
        let flag = Arc::new(AtomicBool::new(false));
        let f = flag.clone();
        if let Err(e) = ctrlc::set_handler(move || f.store(true, Ordering::SeqCst)) {
            tracing::warn!("cannot handle Ctrl-C ({e}); the recording is finished only at the end of the run");
        }
        flag
    })
}

/// What the recorder heard, sent from the Zenoh callbacks to the writer.
enum Heard {
    Data { key: String, encoding: String, attachment: Option<Vec<u8>>, payload: Vec<u8>, wall: u64 },
    Alive { key: String, present: bool, wall: u64 },
}

/// The simulated time of messages: a message that carries `t` gives it; one
/// that carries only its step gets that step's time if a state or broadcast
/// of the step was heard, else the last time known.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct SimClock {
    last: f64,
    steps: BTreeMap<u64, f64>,
}

impl SimClock {
    /// Steps whose time is remembered (the newest).
    const KEEP: usize = 1024;

    /// A message of `step` at simulated time `t` was heard.
    pub fn observe(&mut self, step: u64, t: f64) {
        if t.is_finite() {
            self.last = t;
            self.steps.insert(step, t);
            while self.steps.len() > Self::KEEP {
                self.steps.pop_first();
            }
        }
    }

    /// The simulated time of `step`, else the last known one.
    pub fn of_step(&self, step: u64) -> f64 {
        self.steps.get(&step).copied().unwrap_or(self.last)
    }

    /// The last simulated time heard (0 before any).
    pub fn last(&self) -> f64 {
        self.last
    }
}

/// Counts of a recording.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct RecordStats {
    /// `AgentState` messages recorded.
    pub states: u64,
    /// `AgentControl` messages recorded.
    pub controls: u64,
    /// `LeaderBroadcast` messages recorded.
    pub broadcasts: u64,
    /// `PlantStatus` messages recorded.
    pub status: u64,
    /// `CatchUp` messages recorded.
    pub catch_ups: u64,
    /// `StepStates` and `StepControls` batches recorded.
    pub batches: u64,
    /// Liveliness events recorded (tokens appearing or going).
    pub alive: u64,
    /// Samples on the run's keys whose payload did not decode (or had the
    /// wrong encoding): counted, not recorded.
    pub malformed: u64,
    /// Samples on keys under the run that are not formation keys: counted, not recorded.
    pub foreign: u64,
    /// MCAP messages written (a JSON and a raw one per data message).
    pub messages: u64,
    /// The last step seen in a state.
    pub last_step: Option<u64>,
}

impl RecordStats {
    fn line(&self) -> String {
        format!(
            "{} states, {} controls, {} broadcasts, {} status, {} catch-ups, {} batches, {} liveliness events \
             ({} malformed and {} foreign dropped)",
            self.states,
            self.controls,
            self.broadcasts,
            self.status,
            self.catch_ups,
            self.batches,
            self.alive,
            self.malformed,
            self.foreign
        )
    }
}

/// A decoded data message of the run.
pub(crate) enum Decoded {
    State(AgentState),
    Control(AgentControl),
    Broadcast(LeaderBroadcast),
    Status(PlantStatus),
    CatchUp(CatchUp),
    States(StepStates),
    Controls(StepControls),
}

impl Decoded {
    /// Its type name (the JSON channels' schema) and its JSON.
    pub(crate) fn json(&self) -> (&'static str, serde_json::Result<Vec<u8>>) {
        match self {
            Decoded::State(m) => (AgentState::TYPE_NAME, serde_json::to_vec(m)),
            Decoded::Control(m) => (AgentControl::TYPE_NAME, serde_json::to_vec(m)),
            Decoded::Broadcast(m) => (LeaderBroadcast::TYPE_NAME, serde_json::to_vec(m)),
            Decoded::Status(m) => (PlantStatus::TYPE_NAME, serde_json::to_vec(m)),
            Decoded::CatchUp(m) => (CatchUp::TYPE_NAME, serde_json::to_vec(m)),
            Decoded::States(m) => (StepStates::TYPE_NAME, serde_json::to_vec(m)),
            Decoded::Controls(m) => (StepControls::TYPE_NAME, serde_json::to_vec(m)),
        }
    }
}

/// The message of a sample on `topic`: `None` for what carries no data
/// (setup queries, tokens), an error for a payload that does not decode.
pub(crate) fn decode(topic: &Topic, encoding: &str, payload: &[u8]) -> Option<Result<Decoded, CodecError>> {
    Some(match topic {
        Topic::State(_) => codec::decode_checked(encoding, payload).map(Decoded::State),
        Topic::Control(_) => codec::decode_checked(encoding, payload).map(Decoded::Control),
        Topic::Broadcast => codec::decode_checked(encoding, payload).map(Decoded::Broadcast),
        Topic::Status => codec::decode_checked(encoding, payload).map(Decoded::Status),
        Topic::CatchUp(_) => codec::decode_checked(encoding, payload).map(Decoded::CatchUp),
        Topic::States => codec::decode_checked(encoding, payload).map(Decoded::States),
        Topic::Controls(_) => codec::decode_checked(encoding, payload).map(Decoded::Controls),
        // Setup is a query, never a put; tokens are not data.
        Topic::Setup(_) | Topic::Alive(_) => return None,
    })
}

/// The writer side of [`record`]: decodes, times and writes what was heard.
struct Recording {
    file: WireRecorder,
    clock: SimClock,
    stats: RecordStats,
}

impl Recording {
    /// Writes one event; returns why the run is over when it says so.
    fn take(&mut self, heard: Heard) -> Result<Option<&'static str>, OutputError> {
        match heard {
            Heard::Alive { key, present, wall } => {
                let Some((_, Topic::Alive(process))) = keys::parse(&key) else {
                    self.stats.foreign += 1;
                    return Ok(None);
                };
                let json = serde_json::json!({ "process": process.to_string(), "alive": present });
                self.file.json(&key, "Alive", &json, file::log_time(self.clock.last()), wall)?;
                self.stats.alive += 1;
                self.stats.messages = self.file.messages();
                Ok((process == Process::Plant && !present).then_some("the plant's liveliness token went away"))
            }
            Heard::Data { key, encoding, attachment, payload, wall } => {
                let Some((_, topic)) = keys::parse(&key) else {
                    self.stats.foreign += 1;
                    return Ok(None);
                };
                let decoded = match decode(&topic, &encoding, &payload) {
                    None => {
                        self.stats.foreign += 1;
                        return Ok(None);
                    }
                    Some(Err(e)) => {
                        self.stats.malformed += 1;
                        tracing::debug!(key, "record: dropped a malformed message: {e}");
                        return Ok(None);
                    }
                    Some(Ok(d)) => d,
                };
                let mut end = None;
                let t = match &decoded {
                    Decoded::State(m) => {
                        self.clock.observe(m.step, m.t);
                        self.stats.states += 1;
                        self.stats.last_step = self.stats.last_step.max(Some(m.step));
                        self.file.json(&key, AgentState::TYPE_NAME, m, file::log_time(m.t), wall)?;
                        m.t
                    }
                    Decoded::Control(m) => {
                        let t = self.clock.of_step(m.step);
                        self.stats.controls += 1;
                        self.file.json(&key, AgentControl::TYPE_NAME, m, file::log_time(t), wall)?;
                        t
                    }
                    Decoded::Broadcast(m) => {
                        self.clock.observe(m.step, m.t);
                        self.stats.broadcasts += 1;
                        self.file.json(&key, LeaderBroadcast::TYPE_NAME, m, file::log_time(m.t), wall)?;
                        m.t
                    }
                    Decoded::Status(m) => {
                        self.clock.observe(m.step, m.t);
                        self.stats.status += 1;
                        if matches!(m.phase, Phase::Done | Phase::Failed) {
                            end = Some("the plant reported the end of the run");
                        }
                        // The plant's last status can come before the steps' times (Waiting).
                        let t = if m.t.is_finite() { m.t } else { self.clock.last() };
                        self.file.json(&key, PlantStatus::TYPE_NAME, m, file::log_time(t), wall)?;
                        t
                    }
                    Decoded::CatchUp(m) => {
                        let t = self.clock.of_step(m.at);
                        self.stats.catch_ups += 1;
                        self.file.json(&key, CatchUp::TYPE_NAME, m, file::log_time(t), wall)?;
                        t
                    }
                    Decoded::States(m) => {
                        if let Some(first) = m.states.first() {
                            self.clock.observe(m.step, first.t);
                        }
                        self.stats.batches += 1;
                        let t = self.clock.of_step(m.step);
                        self.file.json(&key, StepStates::TYPE_NAME, m, file::log_time(t), wall)?;
                        t
                    }
                    Decoded::Controls(m) => {
                        let t = self.clock.of_step(m.step);
                        self.stats.batches += 1;
                        self.file.json(&key, StepControls::TYPE_NAME, m, file::log_time(t), wall)?;
                        t
                    }
                };
                self.file.raw(&key, &encoding, attachment.as_deref(), &payload, file::log_time(t), wall)?;
                self.stats.messages = self.file.messages();
                Ok(end)
            }
        }
    }
}

/// Records run `run` into `out` until the run ends or Ctrl-C/SIGTERM, and
/// finishes the file. Fails with [`InspectError::Unreachable`] (and leaves no
/// file) when nothing answers within `connect_timeout`.
pub fn record(
    opts: &ZenohOptions,
    run: &RunId,
    out: &Path,
    connect_timeout: Duration,
) -> Result<RecordStats, RecordError> {
    let stop = interrupted().clone();
    // The file first: a bad path fails before any waiting.
    let recorder = WireRecorder::create(out)?;
    let session = match open_recorder_session(opts) {
        Ok(s) => s,
        Err(e) => {
            let _ = recorder.finish();
            let _ = std::fs::remove_file(out);
            return Err(e);
        }
    };
    // Subscribe before any peer is there: Zenoh sends a session's
    // declarations to each peer as its link opens, so a process that
    // connects to the recorder (`--listen`) knows the subscription before it
    // publishes anything.
    let (tx, rx) = mpsc::channel::<Heard>();
    let data_tx = tx.clone();
    let sub = session
        .declare_subscriber(keys::run_all(run))
        .callback(move |s| {
            let wall = file::wall_clock_ns();
            let _ = data_tx.send(Heard::Data {
                key: s.key_expr().as_str().to_owned(),
                encoding: s.encoding().to_string(),
                attachment: s.attachment().map(|a| a.to_bytes().into_owned()),
                payload: s.payload().to_bytes().into_owned(),
                wall,
            });
        })
        .wait()
        .map_err(zerr)?;
    let alive_sub = session
        .liveliness()
        .declare_subscriber(keys::alive_all(run))
        .history(true)
        .callback(move |s| {
            let wall = file::wall_clock_ns();
            let present = s.kind() == zenoh::sample::SampleKind::Put;
            let _ = tx.send(Heard::Alive { key: s.key_expr().as_str().to_owned(), present, wall });
        })
        .wait()
        .map_err(zerr)?;
    if let Err(e) = wait_for_peer(&session, opts, connect_timeout) {
        drop(sub);
        drop(alive_sub);
        let _ = session.close().wait();
        let _ = recorder.finish();
        let _ = std::fs::remove_file(out);
        return Err(e);
    }
    tracing::info!(run = %run, file = %out.display(), "record: listening on {}", keys::run_all(run));
    let mut rec = Recording { file: recorder, clock: SimClock::default(), stats: RecordStats::default() };
    let mut ending: Option<(Instant, &'static str)> = None;
    let mut last_heard = Instant::now();
    let mut progress = Instant::now();
    let mut reported = 0;
    let outcome: Result<&'static str, OutputError> = loop {
        if stop.load(Ordering::SeqCst) {
            break Ok("interrupted (Ctrl-C or SIGTERM)");
        }
        if let Some((since, why)) = ending {
            if last_heard.elapsed() >= QUIET || since.elapsed() >= LINGER_MAX {
                break Ok(why);
            }
        }
        match rx.recv_timeout(Duration::from_millis(50)) {
            Ok(heard) => {
                last_heard = Instant::now();
                match rec.take(heard) {
                    Ok(Some(why)) => {
                        if ending.is_none() {
                            tracing::info!("record: {why}; recording what is still in flight");
                            ending = Some((Instant::now(), why));
                        }
                    }
                    Ok(None) => {}
                    Err(e) => break Err(e),
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break Ok("the subscriptions closed"),
        }
        let heard_more = rec.stats.messages != reported;
        if progress.elapsed() >= if heard_more { PROGRESS_EVERY } else { 5 * PROGRESS_EVERY } {
            let step = rec.stats.last_step.map_or("none".into(), |k| k.to_string());
            tracing::info!("record: {} messages so far: {}; last step {step}", rec.stats.messages, rec.stats.line());
            progress = Instant::now();
            reported = rec.stats.messages;
        }
    };
    // Stop listening, then write everything already heard.
    drop(sub);
    drop(alive_sub);
    let mut outcome = outcome;
    if outcome.is_ok() {
        while let Ok(heard) = rx.try_recv() {
            if let Err(e) = rec.take(heard) {
                outcome = Err(e);
                break;
            }
        }
    }
    let _ = session.close().wait();
    let Recording { file: recorder, stats, .. } = rec;
    let written = recorder.finish();
    let why = outcome?;
    let messages = written?;
    tracing::info!("record: stopped: {why}");
    Ok(RecordStats { messages, ..stats })
}

/// The recorder's session: an observer's (connection retried every 50 ms),
/// opened without waiting for anyone.
fn open_recorder_session(opts: &ZenohOptions) -> Result<zenoh::Session, RecordError> {
    let mut config = opts.to_config()?;
    config
        .insert_json5("connect/retry", crate::inspect::OBSERVER_RETRY_JSON5)
        .map_err(|e| SessionError::Open(e.to_string()))?;
    Ok(zenoh::open(config).wait().map_err(|e| SessionError::Open(e.to_string()))?)
}

/// Waits until the session reaches a peer or a router (it connected to one,
/// or one connected to its `--listen`), up to `timeout`; Ctrl-C/SIGTERM ends
/// the wait too (the recording then stops at once, empty but finished).
fn wait_for_peer(session: &zenoh::Session, opts: &ZenohOptions, timeout: Duration) -> Result<(), RecordError> {
    let deadline = Instant::now() + timeout;
    loop {
        let info = session.info();
        if info.peers_zid().wait().count() + info.routers_zid().wait().count() > 0
            || interrupted().load(Ordering::SeqCst)
        {
            return Ok(());
        }
        if Instant::now() >= deadline {
            let endpoints = opts.connect.iter().chain(&opts.listen).cloned().collect();
            return Err(InspectError::Unreachable { endpoints, waited: timeout }.into());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// When each message of a recording is replayed, from the start of the
/// replay: the recorded `publish_time` deltas divided by `speed` (0: all at
/// once). A wall clock that stepped backwards in the recording never
/// schedules a message before the one recorded ahead of it.
pub fn pacing(publish_times: &[u64], speed: f64) -> Vec<Duration> {
    let Some(&first) = publish_times.first() else { return Vec::new() };
    let mut latest = first;
    publish_times
        .iter()
        .map(|&t| {
            latest = latest.max(t);
            if speed == 0.0 {
                Duration::ZERO
            } else {
                Duration::try_from_secs_f64((latest - first) as f64 / 1e9 / speed).unwrap_or(Duration::MAX)
            }
        })
        .collect()
}

/// How to replay.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayOptions {
    /// Pacing factor: 1 as recorded, 2 twice as fast, 0 as fast as possible.
    pub speed: f64,
    /// Republish under this run id instead of the recorded one.
    pub run: Option<RunId>,
    /// Wait up to this long for a subscriber before the first message (0: do not wait).
    pub wait_subscriber: Duration,
}

/// Counts of a replay.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct ReplayStats {
    /// Samples put.
    pub puts: u64,
    /// Liveliness tokens declared.
    pub tokens_declared: u64,
    /// Liveliness tokens undeclared (as recorded, or at the end).
    pub tokens_undeclared: u64,
    /// True when stopped by Ctrl-C/SIGTERM before the end.
    pub interrupted: bool,
}

/// The recorded events with their keys moved to `run` (when given); errors
/// name the file and the key that is not a formation key.
fn plan(path: &Path, events: Vec<RecordedEvent>, run: Option<&RunId>) -> Result<Vec<RecordedEvent>, RecordError> {
    let mut moved: HashMap<String, String> = HashMap::new();
    let mut rekey = |key: &str, alive: bool| -> Result<String, RecordError> {
        if let Some(k) = moved.get(key) {
            return Ok(k.clone());
        }
        let bad = |why: &str| RecordError::File { path: path.to_path_buf(), message: format!("key {key:?}: {why}") };
        let Some((_, topic)) = keys::parse(key) else { return Err(bad("not a formation key (docs/wire.md)")) };
        if alive != matches!(topic, Topic::Alive(_)) {
            return Err(bad(if alive { "a liveliness channel of a data key" } else { "data on a liveliness key" }));
        }
        let new = match run {
            Some(r) => keys::with_run(key, r).ok_or_else(|| bad("cannot be moved to the new run"))?,
            None => key.to_owned(),
        };
        moved.insert(key.to_owned(), new.clone());
        Ok(new)
    };
    events
        .into_iter()
        .map(|mut e| {
            match &mut e.event {
                WireEvent::Put { key, .. } => *key = rekey(key, false)?,
                WireEvent::Alive { key, .. } => *key = rekey(key, true)?,
            }
            Ok(e)
        })
        .collect()
}

/// Republishes the recording `path` with its keys (moved to `o.run`), its
/// encodings, attachments and exact bytes, paced by [`pacing`], declaring
/// and undeclaring the recorded liveliness tokens as they appeared and went.
/// The whole file is read and checked before anything is published.
pub fn replay(opts: &ZenohOptions, path: &Path, o: &ReplayOptions) -> Result<ReplayStats, RecordError> {
    if !(o.speed.is_finite() && o.speed >= 0.0) {
        return Err(RecordError::Speed(o.speed));
    }
    let events = plan(path, file::read_wire_recording(path)?, o.run.as_ref())?;
    let times: Vec<u64> = events.iter().map(|e| e.publish_time).collect();
    let schedule = pacing(&times, o.speed);
    let stop = interrupted().clone();
    let session = opts.open()?;
    // One publisher per key and encoding, declared before the wait so that
    // subscribers can match them.
    let mut publishers: HashMap<(String, String), zenoh::pubsub::Publisher<'static>> = HashMap::new();
    for e in &events {
        if let WireEvent::Put { key, encoding, .. } = &e.event {
            if let std::collections::hash_map::Entry::Vacant(slot) = publishers.entry((key.clone(), encoding.clone())) {
                slot.insert(session::publisher(
                    &session,
                    key.clone(),
                    zenoh::bytes::Encoding::from(encoding.as_str()),
                )?);
            }
        }
    }
    let total = events.len();
    tracing::info!(file = %path.display(), events = total, keys = publishers.len(), speed = o.speed, "replay: loaded");
    if !o.wait_subscriber.is_zero() && !publishers.is_empty() {
        let deadline = Instant::now() + o.wait_subscriber;
        let matched = loop {
            let any = publishers.values().any(|p| p.matching_status().wait().is_ok_and(|m| m.matching()));
            if any || Instant::now() >= deadline || stop.load(Ordering::SeqCst) {
                break any;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        if matched {
            tracing::info!("replay: a subscriber is there; starting");
        } else {
            tracing::warn!("replay: no subscriber after {:?}; replaying anyway", o.wait_subscriber);
        }
    }
    let mut stats = ReplayStats::default();
    let mut tokens: HashMap<String, zenoh::liveliness::LivelinessToken> = HashMap::new();
    let start = Instant::now();
    let mut progress = Instant::now();
    let mut result: Result<(), RecordError> = Ok(());
    for (i, (e, at)) in events.into_iter().zip(schedule).enumerate() {
        loop {
            if stop.load(Ordering::SeqCst) {
                stats.interrupted = true;
                break;
            }
            let left = at.saturating_sub(start.elapsed());
            if left.is_zero() {
                break;
            }
            std::thread::sleep(left.min(Duration::from_millis(100)));
        }
        if stats.interrupted {
            break;
        }
        let done = match e.event {
            WireEvent::Put { key, encoding, attachment, payload } => {
                stats.puts += 1;
                let publisher = &publishers[&(key, encoding)];
                let put = publisher.put(payload);
                match attachment {
                    Some(a) => put.attachment(a).wait(),
                    None => put.wait(),
                }
                .map_err(zerr)
            }
            WireEvent::Alive { key, present: true } => match tokens.entry(key) {
                std::collections::hash_map::Entry::Occupied(_) => Ok(()),
                std::collections::hash_map::Entry::Vacant(slot) => {
                    session.liveliness().declare_token(slot.key().clone()).wait().map_err(zerr).map(|t| {
                        stats.tokens_declared += 1;
                        slot.insert(t);
                    })
                }
            },
            WireEvent::Alive { key, present: false } => match tokens.remove(&key) {
                Some(t) => {
                    stats.tokens_undeclared += 1;
                    t.undeclare().wait().map_err(zerr)
                }
                None => Ok(()),
            },
        };
        if let Err(e) = done {
            result = Err(e.into());
            break;
        }
        if progress.elapsed() >= PROGRESS_EVERY {
            tracing::info!("replay: {} of {total} events, {} puts", i + 1, stats.puts);
            progress = Instant::now();
        }
    }
    for (_, t) in tokens.drain() {
        stats.tokens_undeclared += 1;
        let _ = t.undeclare().wait();
    }
    std::thread::sleep(REPLAY_LINGER);
    drop(publishers);
    let _ = session.close().wait();
    result.map(|()| stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pacing_scales_deltas_and_never_goes_back() {
        let ms = |x: u64| x * 1_000_000;
        let times = [ms(1000), ms(1000), ms(1010), ms(1500), ms(1400), ms(2000)];
        let d = |x: u64| Duration::from_millis(x);
        assert_eq!(pacing(&times, 1.0), [d(0), d(0), d(10), d(500), d(500), d(1000)]);
        assert_eq!(pacing(&times, 2.0), [d(0), d(0), d(5), d(250), d(250), d(500)]);
        assert_eq!(pacing(&times, 0.5), [d(0), d(0), d(20), d(1000), d(1000), d(2000)]);
        assert!(pacing(&times, 0.0).iter().all(Duration::is_zero));
        assert!(pacing(&[], 1.0).is_empty());
        // A tiny speed saturates instead of panicking.
        assert_eq!(pacing(&[0, u64::MAX], 1e-300)[1], Duration::MAX);
    }

    #[test]
    fn sim_clock_gives_the_step_time_else_the_last() {
        let mut c = SimClock::default();
        assert_eq!(c.of_step(3), 0.0);
        c.observe(0, 0.0);
        c.observe(1, 0.001);
        c.observe(2, 0.002);
        assert_eq!(c.of_step(1), 0.001);
        assert_eq!(c.of_step(7), 0.002);
        c.observe(3, f64::NAN);
        assert_eq!(c.last(), 0.002, "a NaN time is not a time");
        for k in 0..5000u64 {
            c.observe(k, k as f64);
        }
        assert_eq!(c.steps.len(), SimClock::KEEP);
        assert_eq!(c.of_step(4999), 4999.0);
        assert_eq!(c.of_step(0), 4999.0, "forgotten steps get the last time");
    }

    #[test]
    fn recording_drops_malformed_and_foreign_times_controls_by_step_and_sees_the_end() {
        let dir = std::env::temp_dir().join(format!("formation-record-unit-{}", std::process::id()));
        let path = dir.join("r.mcap");
        let mut rec = Recording {
            file: WireRecorder::create(&path).unwrap(),
            clock: SimClock::default(),
            stats: RecordStats::default(),
        };
        let run = RunId::new("u").unwrap();
        let data = |key: String, encoding: &str, payload: Vec<u8>| Heard::Data {
            key,
            encoding: encoding.into(),
            attachment: Some(b"zid".to_vec()),
            payload,
            wall: 7,
        };
        let state = AgentState { step: 3, t: 0.003, agent: 1, p: vec![1.0, 2.0], v: vec![0.0, 0.0] };
        let control =
            AgentControl { step: 3, agent: 1, u: vec![0.5, 0.5], s: vec![0.0, 0.0], c: 1.0, w_norm: 0.0, ages: None };
        // Garbage, a wrong encoding, a key that is not a formation key: counted, not written.
        assert_eq!(rec.take(data(keys::agent_state(&run, 1), AgentState::ENCODING, vec![1, 2, 3])).unwrap(), None);
        let wrong = data(keys::agent_state(&run, 1), AgentControl::ENCODING, codec::encode(&state));
        assert_eq!(rec.take(wrong).unwrap(), None);
        assert_eq!(rec.take(data("formation/u/bench/ping".into(), "x", vec![0; 64])).unwrap(), None);
        assert_eq!((rec.stats.malformed, rec.stats.foreign, rec.file.messages()), (2, 1, 0));
        // A state, then its step's control: JSON view and raw bytes each.
        rec.take(data(keys::agent_state(&run, 1), AgentState::ENCODING, codec::encode(&state))).unwrap();
        rec.take(data(keys::agent_control(&run, 1), AgentControl::ENCODING, codec::encode(&control))).unwrap();
        assert_eq!((rec.stats.states, rec.stats.controls, rec.file.messages()), (1, 1, 4));
        assert_eq!(rec.clock.of_step(3), 0.003);
        // The end of the run, either way.
        let done = PlantStatus { step: 3, t: 0.003, ade: 0.1, sigma_min: f64::NAN, phase: Phase::Done };
        let end = rec.take(data(keys::plant_status(&run), PlantStatus::ENCODING, codec::encode(&done))).unwrap();
        assert!(end.is_some_and(|why| why.contains("end of the run")));
        let gone = Heard::Alive { key: keys::alive(&run, Process::Plant), present: false, wall: 8 };
        assert!(rec.take(gone).unwrap().is_some_and(|why| why.contains("token")));
        let agent_gone = Heard::Alive { key: keys::alive(&run, Process::Agent(1)), present: false, wall: 9 };
        assert_eq!(rec.take(agent_gone).unwrap(), None);
        rec.file.finish().unwrap();
        let events = file::read_wire_recording(&path).unwrap();
        let logs: Vec<u64> = events.iter().map(|e| e.log_time).collect();
        assert_eq!(logs, [3_000_000; 5], "the control and the tokens get step 3's time");
        match &events[1].event {
            WireEvent::Put { key, encoding, attachment, payload } => {
                assert_eq!(key, &keys::agent_control(&run, 1));
                assert_eq!(encoding, AgentControl::ENCODING);
                assert_eq!(attachment.as_deref(), Some(&b"zid"[..]));
                assert_eq!(payload, &codec::encode(&control));
            }
            other => panic!("{other:?}"),
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    fn put(key: &str) -> RecordedEvent {
        RecordedEvent {
            log_time: 0,
            publish_time: 0,
            event: WireEvent::Put { key: key.into(), encoding: "e".into(), attachment: None, payload: vec![1] },
        }
    }

    #[test]
    fn plan_moves_keys_to_the_new_run_and_names_bad_ones() {
        let path = Path::new("rec.mcap");
        let alive = RecordedEvent {
            log_time: 0,
            publish_time: 0,
            event: WireEvent::Alive { key: "formation/a/alive/agent/2".into(), present: true },
        };
        let new = RunId::new("b").unwrap();
        let got = plan(path, vec![put("formation/a/agent/2/state"), alive.clone()], Some(&new)).unwrap();
        assert!(matches!(&got[0].event, WireEvent::Put { key, .. } if key == "formation/b/agent/2/state"));
        assert!(matches!(&got[1].event, WireEvent::Alive { key, present: true } if key == "formation/b/alive/agent/2"));
        let same = plan(path, vec![put("formation/a/leader/broadcast")], None).unwrap();
        assert!(matches!(&same[0].event, WireEvent::Put { key, .. } if key == "formation/a/leader/broadcast"));
        for bad in ["other/a/agent/2/state", "formation/a/alive/plant"] {
            let e = plan(path, vec![put(bad)], Some(&new)).unwrap_err().to_string();
            assert!(e.starts_with("rec.mcap: key") && e.contains(bad), "{e}");
        }
    }
}
