//! MCAP recordings of a run, in the form Foxglove opens without plugins:
//! JSON messages, one channel per key expression of docs/wire.md, each with
//! a JSON Schema (Foxglove's `json` / `jsonschema` convention), so its plot
//! panel charts `p`, `u`, `e_r`, ADE and σ_min straight from the file.
//!
//! Every step gives one message per agent state, agent control, the leader's
//! broadcast and the plant's step metrics (`plant/metrics`: ADE, σ_min,
//! ‖e_r‖). `log_time` is the simulated time t_k in nanoseconds (the timeline
//! Foxglove shows); `publish_time` the wall clock when the step was recorded
//! (nanoseconds since the Unix epoch). With the run's scenario, a
//! `formation/<run>/scene` channel (`foxglove.SceneUpdate`, see
//! [`crate::scene`]) draws the formation in Foxglove's 3-D panel every
//! [`SCENE_PERIOD`] of simulated time.
//!
//! Messages go in zstd-compressed chunks (the `mcap` crate's `zstd`
//! feature: the `zstd` crate builds the vendored C library, no system one),
//! level 1 (on this JSON both faster and smaller than the default 3), in
//! chunks of 256 KiB compressed on the writing thread (no worker threads
//! next to a plant's tick). Every reader here reads them through the same crate.

use crate::OutputError;
use formation_core::messages::{AgentControl, AgentState, LeaderBroadcast};
use formation_core::metrics::{Sample, StepMetrics};
use mcap::records::MessageHeader;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// JSON Schemas of the recorded message types (draft 2020-12, the subset
/// Foxglove reads: object properties with number/integer/array types), by
/// type name (`AgentState`, …; any other name: the step metrics).
pub fn schema(name: &str) -> String {
    let vec = r#"{"type":"array","items":{"type":"number"}}"#;
    let (fields, required): (Vec<(&str, String)>, &[&str]) = match name {
        "AgentState" => (
            vec![
                ("step", r#"{"type":"integer"}"#.into()),
                ("t", r#"{"type":"number"}"#.into()),
                ("agent", r#"{"type":"integer"}"#.into()),
                ("p", vec.into()),
                ("v", vec.into()),
            ],
            &["step", "t", "agent", "p", "v"],
        ),
        "AgentControl" => (
            vec![
                ("step", r#"{"type":"integer"}"#.into()),
                ("agent", r#"{"type":"integer"}"#.into()),
                ("u", vec.into()),
                ("s", vec.into()),
                ("c", r#"{"type":"number"}"#.into()),
                ("w_norm", r#"{"type":"number"}"#.into()),
                (
                    "ages",
                    r#"{"type":["object","null"],"properties":{"states":{"type":"number"},"broadcast":{"type":"number"}}}"#
                        .into(),
                ),
            ],
            &["step", "agent", "u", "s", "c", "w_norm"],
        ),
        "LeaderBroadcast" => (
            vec![
                ("step", r#"{"type":"integer"}"#.into()),
                ("t", r#"{"type":"number"}"#.into()),
                ("e_r", vec.into()),
                ("e_r_dot", vec.into()),
                ("v_r", vec.into()),
            ],
            &["step", "t", "e_r", "e_r_dot", "v_r"],
        ),
        "PlantStatus" => (
            vec![
                ("step", r#"{"type":"integer"}"#.into()),
                ("t", r#"{"type":"number"}"#.into()),
                ("ade", r#"{"type":["number","null"]}"#.into()),
                ("sigma_min", r#"{"type":["number","null"]}"#.into()),
                ("phase", r#"{"type":"string","enum":["Waiting","Running","Done","Failed"]}"#.into()),
            ],
            &["step", "t", "ade", "sigma_min", "phase"],
        ),
        "StepStates" => (
            vec![
                ("step", r#"{"type":"integer"}"#.into()),
                ("states", r#"{"type":"array","items":{"type":"object"}}"#.into()),
            ],
            &["step", "states"],
        ),
        "StepControls" => (
            vec![
                ("step", r#"{"type":"integer"}"#.into()),
                ("controls", r#"{"type":"array","items":{"type":"object"}}"#.into()),
            ],
            &["step", "controls"],
        ),
        "CatchUp" => (
            vec![
                ("at", r#"{"type":"integer"}"#.into()),
                ("steps", r#"{"type":"array","items":{"type":"object"}}"#.into()),
            ],
            &["at", "steps"],
        ),
        "Alive" => (
            vec![("process", r#"{"type":"string"}"#.into()), ("alive", r#"{"type":"boolean"}"#.into())],
            &["process", "alive"],
        ),
        _ => (
            vec![
                ("step", r#"{"type":"integer"}"#.into()),
                ("t", r#"{"type":"number"}"#.into()),
                ("ade", r#"{"type":["number","null"]}"#.into()),
                ("sigma_min", r#"{"type":["number","null"]}"#.into()),
                ("e_r_norm", r#"{"type":["number","null"]}"#.into()),
            ],
            &["step", "t", "ade", "sigma_min", "e_r_norm"],
        ),
    };
    let props: Vec<String> = fields.iter().map(|(k, v)| format!("\"{k}\":{v}")).collect();
    let req: Vec<String> = required.iter().map(|k| format!("\"{k}\"")).collect();
    format!(
        r#"{{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"formation.{name}","type":"object","properties":{{{}}},"required":[{}]}}"#,
        props.join(","),
        req.join(",")
    )
}

/// Channel ids of one run: states and controls per agent, broadcast, metrics, scene.
#[derive(Debug)]
struct Channels {
    states: Vec<u16>,
    controls: Vec<u16>,
    broadcast: u16,
    metrics: u16,
    scene: Option<u16>,
}

/// The scene is recorded every this much simulated time (25 Hz: smooth in
/// Foxglove, 1 message in 40 steps of the paper run).
pub const SCENE_PERIOD: f64 = 0.04;

/// The scene channel of a recording: the graph drawn and how often.
#[derive(Debug, Clone)]
pub struct SceneChannel {
    scene: crate::scene::Scene,
    /// A scene every this many steps …
    every: u64,
    /// … and at the run's last step.
    last_step: u64,
}

impl SceneChannel {
    /// The scene of `scenario`, every [`SCENE_PERIOD`] and at its last step.
    pub fn of(scenario: &formation_core::scenario::Scenario) -> Self {
        let every = (SCENE_PERIOD / scenario.control_period()).round().max(1.0) as u64;
        Self {
            scene: crate::scene::Scene::new(crate::scene::SceneGraph::of(scenario)),
            every,
            last_step: scenario.steps,
        }
    }
}

/// Writes the messages of every recorded step into an MCAP file.
pub struct McapRecorder {
    writer: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    /// `formation/<run>`: the channels' topics start with it.
    root: String,
    channels: Channels,
    scene: Option<SceneChannel>,
    positions: Vec<[f64; 3]>,
    sequence: u32,
    json: Vec<u8>,
    messages: u64,
}

impl std::fmt::Debug for McapRecorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapRecorder").field("path", &self.path).field("messages", &self.messages).finish()
    }
}

fn err(path: &Path, e: impl std::fmt::Display) -> OutputError {
    OutputError::Parse { path: path.to_path_buf(), message: format!("MCAP: {e}") }
}

/// Uncompressed bytes of a chunk: small, so that compressing one (zstd
/// level 1, about a millisecond) stalls a plant's loop only briefly.
const CHUNK_BYTES: u64 = 256 * 1024;

/// Creates `path` (and its directory) as an MCAP file of zstd chunks.
fn open_writer(path: &Path) -> Result<mcap::Writer<BufWriter<File>>, OutputError> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|cause| OutputError::Io { path: dir.to_path_buf(), cause })?;
    }
    let file = File::create(path).map_err(|cause| OutputError::Io { path: path.to_path_buf(), cause })?;
    mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .compression_level(1)
        .compression_threads(0)
        .chunk_size(Some(CHUNK_BYTES))
        .profile("")
        .create(BufWriter::with_capacity(1 << 16, file))
        .map_err(|e| err(path, e))
}

/// The `log_time` of a message of simulated time `t` seconds: nanoseconds,
/// rounded, never negative (the one rule of every recording).
pub fn log_time(t: f64) -> u64 {
    (t * 1e9).round().max(0.0) as u64
}

/// The wall clock in nanoseconds since the Unix epoch (a recording's `publish_time`).
pub fn wall_clock_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

impl McapRecorder {
    /// The run changed its scenario (a live event): the scene draws its
    /// epochs from now on, and the file carries the changed scenario too
    /// (a reader takes the last one), so a rebuild from it is the run's.
    pub fn reschedule(&mut self, scenario: &formation_core::scenario::Scenario) -> Result<(), OutputError> {
        // An agent a live join added: its keys' channels.
        while self.channels.states.len() < scenario.agent_count() {
            let i = self.channels.states.len() + 1;
            let (path, root) = (&self.path, &self.root);
            let mut channel = |ty: &str, topic: String| -> Result<u16, OutputError> {
                let id = self.writer.add_schema(&format!("formation.{ty}"), "jsonschema", schema(ty).as_bytes());
                let id = id.map_err(|e| err(path, e))?;
                self.writer.add_channel(id, &topic, "json", &BTreeMap::new()).map_err(|e| err(path, e))
            };
            let state = channel("AgentState", format!("{root}/agent/{i}/state"))?;
            let control = channel("AgentControl", format!("{root}/agent/{i}/control"))?;
            self.channels.states.push(state);
            self.channels.controls.push(control);
        }
        if let Some(sc) = self.scene.as_mut() {
            sc.scene.set_graph(crate::scene::SceneGraph::of(scenario));
        }
        let json = serde_json::to_string(&scenario.raw).map_err(|e| err(&self.path, e))?;
        self.write_scenario(&json)
    }

    /// Creates `path` for a run `run` of `agents` agents (its channels are
    /// the run's keys, `formation/<run>/…`), with a scene channel when given one.
    pub fn create(path: &Path, run: &str, agents: usize, scene: Option<SceneChannel>) -> Result<Self, OutputError> {
        let mut writer = open_writer(path)?;
        let mut channel = |ty: &str, topic: String| -> Result<u16, OutputError> {
            let id = writer.add_schema(&format!("formation.{ty}"), "jsonschema", schema(ty).as_bytes());
            let id = id.map_err(|e| err(path, e))?;
            writer.add_channel(id, &topic, "json", &BTreeMap::new()).map_err(|e| err(path, e))
        };
        let root = format!("formation/{run}");
        let states: Result<Vec<u16>, _> =
            (1..=agents).map(|i| channel("AgentState", format!("{root}/agent/{i}/state"))).collect();
        let controls: Result<Vec<u16>, _> =
            (1..=agents).map(|i| channel("AgentControl", format!("{root}/agent/{i}/control"))).collect();
        let channels = Channels {
            states: states?,
            controls: controls?,
            broadcast: channel("LeaderBroadcast", format!("{root}/leader/broadcast"))?,
            metrics: channel("StepMetrics", format!("{root}/plant/metrics"))?,
            scene: match scene {
                Some(_) => {
                    let id =
                        writer.add_schema(crate::scene::SCHEMA_NAME, "jsonschema", crate::scene::SCHEMA.as_bytes());
                    let id = id.map_err(|e| err(path, e))?;
                    Some(
                        writer
                            .add_channel(id, &crate::scene::topic(run), "json", &BTreeMap::new())
                            .map_err(|e| err(path, e))?,
                    )
                }
                None => None,
            },
        };
        Ok(Self {
            writer,
            path: path.to_path_buf(),
            root,
            channels,
            scene,
            positions: Vec::with_capacity(agents),
            sequence: 0,
            json: Vec::new(),
            messages: 0,
        })
    }

    fn put<T: serde::Serialize>(&mut self, channel: u16, value: &T, t: f64, wall: u64) -> Result<(), OutputError> {
        self.json.clear();
        serde_json::to_writer(&mut self.json, value).map_err(|e| err(&self.path, e))?;
        self.sequence = self.sequence.wrapping_add(1);
        let log_time = log_time(t);
        let header = MessageHeader { channel_id: channel, sequence: self.sequence, log_time, publish_time: wall };
        self.writer.write_to_known_channel(&header, &self.json).map_err(|e| err(&self.path, e))?;
        self.messages += 1;
        Ok(())
    }

    /// Records one step with its metrics.
    pub fn record(&mut self, s: &Sample<'_>, m: &StepMetrics) -> Result<(), OutputError> {
        let wall = wall_clock_ns();
        for st in s.states {
            let ch = self.channel(&self.channels.states, st.agent)?;
            self.put::<AgentState>(ch, st, s.t, wall)?;
        }
        for c in s.controls {
            let ch = self.channel(&self.channels.controls, c.agent)?;
            self.put::<AgentControl>(ch, c, s.t, wall)?;
        }
        self.put::<LeaderBroadcast>(self.channels.broadcast, s.broadcast, s.t, wall)?;
        let metrics = serde_json::json!({
            "step": s.step,
            "t": s.t,
            "ade": finite(m.ade),
            "sigma_min": finite(m.sigma_min),
            "e_r_norm": finite(m.e_r_norm),
        });
        self.put(self.channels.metrics, &metrics, s.t, wall)?;
        if let (Some(ch), Some(sc)) = (self.channels.scene, self.scene.as_mut()) {
            if s.step % sc.every == 0 || s.step == sc.last_step {
                // By agent id (1-based), whatever the order of the states.
                let n = s.states.iter().map(|st| st.agent as usize).max().unwrap_or(0);
                self.positions.clear();
                self.positions.resize(n, [f64::NAN; 3]);
                for st in s.states {
                    if let Some(slot) = (st.agent as usize).checked_sub(1).and_then(|i| self.positions.get_mut(i)) {
                        *slot = crate::scene::point(&st.p);
                    }
                }
                let leader = sc.scene.graph().leader_at(s.step);
                let target = crate::scene::target(&self.positions, &s.broadcast.e_r, leader);
                let update = sc.scene.update(s.step, s.t, &self.positions, target);
                self.put(ch, &update, s.t, wall)?;
            }
        }
        Ok(())
    }

    fn channel(&self, ids: &[u16], agent: u32) -> Result<u16, OutputError> {
        ids.get((agent as usize).wrapping_sub(1))
            .copied()
            .ok_or_else(|| err(&self.path, format!("agent {agent} is not in the recording's {} agents", ids.len())))
    }

    /// Messages written so far.
    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// Stores the run's scenario (`RawScenario` as JSON) in the file, as the
    /// metadata record [`SCENARIO_METADATA`], so [`read_run`] can rebuild
    /// the run's time series.
    pub fn write_scenario(&mut self, json: &str) -> Result<(), OutputError> {
        let mut metadata = BTreeMap::new();
        metadata.insert(SCENARIO_KEY.to_owned(), json.to_owned());
        let record = mcap::records::Metadata { name: SCENARIO_METADATA.to_owned(), metadata };
        self.writer.write_metadata(&record).map_err(|e| err(&self.path, e))
    }

    /// Writes the summary and index sections and closes the file.
    pub fn finish(mut self) -> Result<u64, OutputError> {
        self.writer.finish().map_err(|e| err(&self.path, e))?;
        Ok(self.messages)
    }
}

/// Name of the metadata record holding the run's scenario.
pub const SCENARIO_METADATA: &str = "formation.scenario";
/// Its key: the scenario as JSON (`RawScenario`, every field written out).
pub const SCENARIO_KEY: &str = "raw_json";

/// The messages of one step of a recording, by agent id.
#[derive(Debug, Default)]
pub struct RecordedStep {
    /// States by agent id.
    pub states: BTreeMap<u32, AgentState>,
    /// Controls by agent id.
    pub controls: BTreeMap<u32, AgentControl>,
    /// The leader's broadcast.
    pub broadcast: Option<LeaderBroadcast>,
}

/// The scenario and every step (0, 1, …) of a `--record` file. Channels are
/// told apart by their schema (`formation.AgentState`, …) and agents by the
/// messages' own `agent` field.
pub fn read_run(path: &Path) -> Result<(formation_core::scenario::Scenario, Vec<RecordedStep>), OutputError> {
    let bytes = std::fs::read(path).map_err(|cause| OutputError::Io { path: path.to_path_buf(), cause })?;
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(err(path, "not a readable MCAP file (it does not start with the MCAP magic)"));
    }
    let mut scenario = None;
    for record in mcap::read::LinearReader::new(&bytes).map_err(|e| err(path, e))? {
        if let mcap::records::Record::Metadata(m) =
            record.map_err(|e| err(path, format!("corrupt or truncated: {e}")))?
        {
            if m.name == SCENARIO_METADATA {
                // The last one: a run changed by a live event writes it again.
                scenario = m.metadata.get(SCENARIO_KEY).cloned();
            }
        }
    }
    let json = scenario.ok_or_else(|| {
        err(
            path,
            "no scenario in the recording: only `sim`, `launch` and `plant --record` files carry one \
             (a `formation record` file holds what the wire carried, and the scenario never is)",
        )
    })?;
    let raw = serde_json::from_str(&json).map_err(|e| err(path, format!("its scenario metadata: {e}")))?;
    let scenario = formation_core::scenario::Scenario::from_raw(raw, &path.display().to_string())
        .map_err(|e| err(path, format!("the scenario it carries is not valid: {e}")))?;
    let mut steps: Vec<RecordedStep> = Vec::new();
    let stream = mcap::MessageStream::new(&bytes).map_err(|e| err(path, e))?;
    for (i, m) in stream.enumerate() {
        let m = m.map_err(|e| err(path, format!("corrupt or truncated after {i} messages: {e}")))?;
        let Some(schema) = m.channel.schema.as_ref() else { continue };
        let bad = |e: serde_json::Error| {
            err(path, format!("{}: message {}: {e} (a value that was not a finite number?)", m.channel.topic, i + 1))
        };
        let at = |steps: &mut Vec<RecordedStep>, step: u64| -> Result<usize, OutputError> {
            if step > scenario.steps {
                let last = scenario.steps;
                return Err(err(path, format!("{}: step {step} is past the scenario's last, {last}", m.channel.topic)));
            }
            let k = step as usize;
            if steps.len() <= k {
                steps.resize_with(k + 1, RecordedStep::default);
            }
            Ok(k)
        };
        match schema.name.as_str() {
            "formation.AgentState" => {
                let s: AgentState = serde_json::from_slice(&m.data).map_err(bad)?;
                let k = at(&mut steps, s.step)?;
                steps[k].states.insert(s.agent, s);
            }
            "formation.AgentControl" => {
                let c: AgentControl = serde_json::from_slice(&m.data).map_err(bad)?;
                let k = at(&mut steps, c.step)?;
                steps[k].controls.insert(c.agent, c);
            }
            "formation.LeaderBroadcast" => {
                let b: LeaderBroadcast = serde_json::from_slice(&m.data).map_err(bad)?;
                let k = at(&mut steps, b.step)?;
                steps[k].broadcast = Some(b);
            }
            _ => {}
        }
    }
    if steps.is_empty() {
        return Err(err(path, "no steps recorded"));
    }
    Ok((scenario, steps))
}

fn finite(x: f64) -> serde_json::Value {
    if x.is_finite() {
        x.into()
    } else {
        serde_json::Value::Null
    }
}

/// Topic prefix of the raw channels of a wire recording (`formation record`):
/// `raw/<key>` holds the exact payload bytes of `<key>`.
pub const RAW_PREFIX: &str = "raw/";
/// Raw channel metadata: the Zenoh key expression the payloads were put on.
pub const META_KEY: &str = "key";
/// Raw channel metadata: the Zenoh encoding string of the payloads (also the
/// channel's `message_encoding`).
pub const META_ENCODING: &str = "zenoh_encoding";
/// Raw channel metadata: the Zenoh attachment every payload carried, hex
/// (absent: no attachment).
pub const META_ATTACHMENT: &str = "attachment_hex";
/// Schema name of the liveliness channels (`{"process": …, "alive": bool}`).
pub const ALIVE_SCHEMA: &str = "formation.Alive";

/// Identity of a raw channel: key, encoding, attachment.
type RawId = (String, String, Option<Vec<u8>>);

/// Writes what an observer heard on the wire into an MCAP file: a JSON
/// channel per key (the schemas of [`McapRecorder`], so the channels both
/// write agree) and a raw channel per key ([`RAW_PREFIX`]) with the exact
/// payload bytes, the Zenoh encoding and the attachment, for bit-exact
/// replay. Channels are added as their keys first appear.
pub struct WireRecorder {
    writer: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    json_channels: BTreeMap<String, u16>,
    raw_channels: BTreeMap<RawId, u16>,
    sequence: u32,
    json: Vec<u8>,
    messages: u64,
}

impl std::fmt::Debug for WireRecorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WireRecorder").field("path", &self.path).field("messages", &self.messages).finish()
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex(s: &str) -> Option<Vec<u8>> {
    if s.len() % 2 != 0 || !s.is_ascii() {
        return None;
    }
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).ok()).collect()
}

impl WireRecorder {
    /// Creates `path` (and its directory).
    pub fn create(path: &Path) -> Result<Self, OutputError> {
        Ok(Self {
            writer: open_writer(path)?,
            path: path.to_path_buf(),
            json_channels: BTreeMap::new(),
            raw_channels: BTreeMap::new(),
            sequence: 0,
            json: Vec::new(),
            messages: 0,
        })
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, channel: u16, data: &[u8], log_time: u64, publish_time: u64) -> Result<(), OutputError> {
        self.sequence = self.sequence.wrapping_add(1);
        let header = MessageHeader { channel_id: channel, sequence: self.sequence, log_time, publish_time };
        self.writer.write_to_known_channel(&header, data).map_err(|e| err(&self.path, e))?;
        self.messages += 1;
        Ok(())
    }

    /// Writes `value` as JSON on the channel `topic`, whose schema is the
    /// JSON Schema of `type_name` (`AgentState`, `AgentControl`,
    /// `LeaderBroadcast`, `PlantStatus`, `CatchUp`, `Alive`).
    pub fn json<T: serde::Serialize>(
        &mut self,
        topic: &str,
        type_name: &str,
        value: &T,
        log_time: u64,
        publish_time: u64,
    ) -> Result<(), OutputError> {
        let channel = match self.json_channels.get(topic) {
            Some(&id) => id,
            None => {
                let schema = self
                    .writer
                    .add_schema(&format!("formation.{type_name}"), "jsonschema", schema(type_name).as_bytes())
                    .map_err(|e| err(&self.path, e))?;
                let id =
                    self.writer.add_channel(schema, topic, "json", &BTreeMap::new()).map_err(|e| err(&self.path, e))?;
                self.json_channels.insert(topic.to_owned(), id);
                id
            }
        };
        self.json.clear();
        serde_json::to_writer(&mut self.json, value).map_err(|e| err(&self.path, e))?;
        let json = std::mem::take(&mut self.json);
        let r = self.write(channel, &json, log_time, publish_time);
        self.json = json;
        r
    }

    /// Writes the exact `payload` of a sample on `key` with its Zenoh
    /// `encoding` and `attachment`, on the raw channel `raw/<key>`.
    pub fn raw(
        &mut self,
        key: &str,
        encoding: &str,
        attachment: Option<&[u8]>,
        payload: &[u8],
        log_time: u64,
        publish_time: u64,
    ) -> Result<(), OutputError> {
        let id: RawId = (key.to_owned(), encoding.to_owned(), attachment.map(<[u8]>::to_vec));
        let channel = match self.raw_channels.get(&id) {
            Some(&c) => c,
            None => {
                let mut meta = BTreeMap::new();
                meta.insert(META_KEY.to_owned(), key.to_owned());
                meta.insert(META_ENCODING.to_owned(), encoding.to_owned());
                if let Some(a) = attachment {
                    meta.insert(META_ATTACHMENT.to_owned(), hex(a));
                }
                let topic = format!("{RAW_PREFIX}{key}");
                let c = self.writer.add_channel(0, &topic, encoding, &meta).map_err(|e| err(&self.path, e))?;
                self.raw_channels.insert(id, c);
                c
            }
        };
        self.write(channel, payload, log_time, publish_time)
    }

    /// Messages written so far (JSON and raw).
    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// Writes the summary and index sections and closes the file.
    pub fn finish(mut self) -> Result<u64, OutputError> {
        self.writer.finish().map_err(|e| err(&self.path, e))?;
        Ok(self.messages)
    }
}

/// What happened on the wire, as a [`WireRecorder`] file holds it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WireEvent {
    /// A sample put on `key` (from a raw channel).
    Put {
        /// Key expression.
        key: String,
        /// Zenoh encoding string.
        encoding: String,
        /// Zenoh attachment, if the sample had one.
        attachment: Option<Vec<u8>>,
        /// The exact payload.
        payload: Vec<u8>,
    },
    /// A liveliness token `key` appeared (`present`) or went away.
    Alive {
        /// The token's key expression.
        key: String,
        /// True when it appeared.
        present: bool,
    },
}

/// One [`WireEvent`] with its times.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordedEvent {
    /// Simulated time, ns.
    pub log_time: u64,
    /// Wall clock when it was heard, ns since the Unix epoch.
    pub publish_time: u64,
    /// What it was.
    pub event: WireEvent,
}

/// Reads the wire events of a `formation record` file in file order (the
/// order they were heard): raw channels and liveliness channels; the JSON
/// views of the data are skipped. Errors name the file and what is wrong: not
/// an MCAP file, a truncated one, a raw channel without its key, or a file
/// without any wire channel (e.g. one of `formation sim --record`, which holds
/// only JSON views).
pub fn read_wire_recording(path: &Path) -> Result<Vec<RecordedEvent>, OutputError> {
    let bytes = std::fs::read(path).map_err(|cause| OutputError::Io { path: path.to_path_buf(), cause })?;
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(err(path, "not a readable MCAP file (it does not start with the MCAP magic)"));
    }
    let stream = mcap::MessageStream::new(&bytes).map_err(|e| err(path, format!("not a readable MCAP file: {e}")))?;
    let mut events = Vec::new();
    let mut json_only = 0u64;
    for (i, m) in stream.enumerate() {
        let m = m.map_err(|e| err(path, format!("corrupt or truncated after {i} messages: {e}")))?;
        let ch = &m.channel;
        let event = if ch.topic.starts_with(RAW_PREFIX) {
            let meta = |name: &str| {
                ch.metadata
                    .get(name)
                    .cloned()
                    .ok_or_else(|| err(path, format!("raw channel {:?} has no {name:?} in its metadata", ch.topic)))
            };
            let attachment = match ch.metadata.get(META_ATTACHMENT) {
                None => None,
                Some(h) => Some(unhex(h).ok_or_else(|| {
                    err(path, format!("raw channel {:?}: {META_ATTACHMENT} {h:?} is not hex", ch.topic))
                })?),
            };
            WireEvent::Put {
                key: meta(META_KEY)?,
                encoding: meta(META_ENCODING)?,
                attachment,
                payload: m.data.into_owned(),
            }
        } else if ch.schema.as_ref().is_some_and(|s| s.name == ALIVE_SCHEMA) {
            let v: serde_json::Value = serde_json::from_slice(&m.data)
                .map_err(|e| err(path, format!("liveliness channel {:?}: message {}: {e}", ch.topic, i + 1)))?;
            let present = v.get("alive").and_then(serde_json::Value::as_bool).ok_or_else(|| {
                err(path, format!("liveliness channel {:?}: message {} has no boolean \"alive\"", ch.topic, i + 1))
            })?;
            WireEvent::Alive { key: ch.topic.clone(), present }
        } else {
            json_only += 1;
            continue;
        };
        events.push(RecordedEvent { log_time: m.log_time, publish_time: m.publish_time, event });
    }
    if events.is_empty() {
        let what = if json_only > 0 {
            format!(
                "no wire channels (raw/… or liveliness) among its {json_only} messages: only JSON views, as \
                 `formation sim --record` writes; record a live run with `formation record` to replay it"
            )
        } else {
            "no messages".to_owned()
        };
        return Err(err(path, what));
    }
    Ok(events)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wire_recording_round_trips_bytes_encodings_attachments_and_tokens() {
        let dir = std::env::temp_dir().join(format!("formation-mcap-test-{}", std::process::id()));
        let path = dir.join("w.mcap");
        let mut w = WireRecorder::create(&path).unwrap();
        let state = AgentState { step: 1, t: 0.001, agent: 2, p: vec![1.0, 2.0], v: vec![0.0, -0.5] };
        w.json("formation/r/agent/2/state", "AgentState", &state, log_time(0.001), 10).unwrap();
        w.raw("formation/r/agent/2/state", "formation/AgentState;v1", Some(b"ab01"), &[1, 2, 3], 1_000_000, 10)
            .unwrap();
        w.json("formation/r/alive/plant", "Alive", &serde_json::json!({"process": "plant", "alive": true}), 0, 5)
            .unwrap();
        w.raw("formation/r/plant/status", "formation/PlantStatus;v1", None, &[], 7, 11).unwrap();
        w.raw("formation/r/agent/2/state", "formation/AgentState;v1", Some(b"ab01"), &[4], 8, 12).unwrap();
        assert_eq!(w.finish().unwrap(), 5);
        let events = read_wire_recording(&path).unwrap();
        let put = |key: &str, enc: &str, att: Option<&[u8]>, payload: &[u8]| WireEvent::Put {
            key: key.into(),
            encoding: enc.into(),
            attachment: att.map(<[u8]>::to_vec),
            payload: payload.to_vec(),
        };
        let got: Vec<(u64, u64, WireEvent)> =
            events.into_iter().map(|e| (e.log_time, e.publish_time, e.event)).collect();
        assert_eq!(
            got,
            vec![
                (1_000_000, 10, put("formation/r/agent/2/state", "formation/AgentState;v1", Some(b"ab01"), &[1, 2, 3])),
                (0, 5, WireEvent::Alive { key: "formation/r/alive/plant".into(), present: true }),
                (7, 11, put("formation/r/plant/status", "formation/PlantStatus;v1", None, &[])),
                (8, 12, put("formation/r/agent/2/state", "formation/AgentState;v1", Some(b"ab01"), &[4])),
            ]
        );
        // A JSON-only file (what `sim --record` writes) is refused, by name.
        let sim = dir.join("sim.mcap");
        let mut r = McapRecorder::create(&sim, "r", 1, None).unwrap();
        r.put(r.channels.broadcast, &serde_json::json!({}), 0.0, 0).unwrap();
        r.finish().unwrap();
        let e = read_wire_recording(&sim).unwrap_err().to_string();
        assert!(e.contains("sim.mcap") && e.contains("no wire channels"), "{e}");
        // Not MCAP at all; missing.
        std::fs::write(dir.join("bad.mcap"), b"not an mcap file").unwrap();
        let e = read_wire_recording(&dir.join("bad.mcap")).unwrap_err().to_string();
        assert!(e.contains("bad.mcap") && e.contains("not a readable MCAP file"), "{e}");
        let e = read_wire_recording(&dir.join("missing.mcap")).unwrap_err().to_string();
        assert!(e.contains("missing.mcap"), "{e}");
        // Truncated: the file cut in the middle of its messages.
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(dir.join("cut.mcap"), &bytes[..bytes.len() / 2]).unwrap();
        let e = read_wire_recording(&dir.join("cut.mcap")).unwrap_err().to_string();
        assert!(e.contains("cut.mcap"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn hex_round_trip() {
        assert_eq!(hex(b"\x00\xffA"), "00ff41");
        assert_eq!(unhex("00ff41"), Some(b"\x00\xffA".to_vec()));
        assert_eq!(unhex("0"), None);
        assert_eq!(unhex("zz"), None);
    }
}
