//! MCAP recordings of a run, in the form Foxglove opens without plugins:
//! JSON messages, one channel per key expression of docs/wire.md, each with
//! a JSON Schema (Foxglove's `json` / `jsonschema` convention), so its plot
//! panel charts `p`, `u`, `e_r`, ADE and σ_min straight from the file.
//!
//! Every step gives one message per agent state, agent control, the leader's
//! broadcast and the plant's step metrics (`plant/metrics`: ADE, σ_min,
//! ‖e_r‖). `log_time` is the simulated time t_k in nanoseconds (the timeline
//! Foxglove shows); `publish_time` the wall clock when the step was recorded
//! (nanoseconds since the Unix epoch). Uncompressed: the crate's compressors
//! wrap C libraries.

use crate::OutputError;
use formation_core::messages::{AgentControl, AgentState, LeaderBroadcast};
use formation_core::metrics::{Sample, StepMetrics};
use mcap::records::MessageHeader;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// JSON Schemas of the recorded message types (draft 2020-12, the subset
/// Foxglove reads: object properties with number/integer/array types).
fn schema(name: &str) -> String {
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

/// Channel ids of one run: states and controls per agent, broadcast, metrics.
#[derive(Debug)]
struct Channels {
    states: Vec<u16>,
    controls: Vec<u16>,
    broadcast: u16,
    metrics: u16,
}

/// Writes the messages of every recorded step into an MCAP file.
pub struct McapRecorder {
    writer: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    channels: Channels,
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

impl McapRecorder {
    /// Creates `path` for a run `run` of `agents` agents (its channels are
    /// the run's keys, `formation/<run>/…`).
    pub fn create(path: &Path, run: &str, agents: usize) -> Result<Self, OutputError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|cause| OutputError::Io { path: dir.to_path_buf(), cause })?;
        }
        let file = File::create(path).map_err(|cause| OutputError::Io { path: path.to_path_buf(), cause })?;
        let mut writer = mcap::WriteOptions::new()
            .compression(None)
            .profile("")
            .create(BufWriter::with_capacity(1 << 16, file))
            .map_err(|e| err(path, e))?;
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
        };
        Ok(Self { writer, path: path.to_path_buf(), channels, sequence: 0, json: Vec::new(), messages: 0 })
    }

    fn put<T: serde::Serialize>(&mut self, channel: u16, value: &T, t: f64, wall: u64) -> Result<(), OutputError> {
        self.json.clear();
        serde_json::to_writer(&mut self.json, value).map_err(|e| err(&self.path, e))?;
        self.sequence = self.sequence.wrapping_add(1);
        let log_time = (t * 1e9).round().max(0.0) as u64;
        let header = MessageHeader { channel_id: channel, sequence: self.sequence, log_time, publish_time: wall };
        self.writer.write_to_known_channel(&header, &self.json).map_err(|e| err(&self.path, e))?;
        self.messages += 1;
        Ok(())
    }

    /// Records one step with its metrics.
    pub fn record(&mut self, s: &Sample<'_>, m: &StepMetrics) -> Result<(), OutputError> {
        let wall =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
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
        self.put(self.channels.metrics, &metrics, s.t, wall)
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

    /// Writes the summary and index sections and closes the file.
    pub fn finish(mut self) -> Result<u64, OutputError> {
        self.writer.finish().map_err(|e| err(&self.path, e))?;
        Ok(self.messages)
    }
}

fn finite(x: f64) -> serde_json::Value {
    if x.is_finite() {
        x.into()
    } else {
        serde_json::Value::Null
    }
}
