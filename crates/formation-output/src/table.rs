//! The columns and the text of `timeseries.csv`, as pure string building.
//!
//! `formation sim`, the plant process of `formation launch` and the report
//! crate's `compare` all format rows here (through [`crate::RunRecorder`]), so
//! they write the same bytes. Floats are Rust's shortest round-trip `{}`
//! text (written faster, same bytes: `decimal`): a row is a pure function of
//! the step's values.

use crate::decimal::push_f64;
use formation_core::events::{Epoch, Timeline};
use formation_core::metrics::{Sample, StepMetrics};
use formation_core::scenario::Scenario;
use std::fmt::Write as _;

const AXES: [&str; 3] = ["x", "y", "z"];

/// The header line (with `\n`): `step,t`, every `p<i>_<axis>`, `v<i>_<axis>`,
/// `u<i>_<axis>`, one `e_<i>_<j>` per edge, `e_r_<axis>`, `e_r_dot_<axis>`,
/// `ade`, `sigma_min`, then `c<i>` and `w<i>` (‖Ŵ_i‖_F) per agent. Ids are 1-based.
pub fn csv_header(scenario: &Scenario) -> String {
    let n = scenario.agent_count();
    let axes = &AXES[..scenario.dim()];
    let mut h = String::from("step,t");
    for prefix in ["p", "v", "u"] {
        for i in 1..=n {
            for a in axes {
                let _ = write!(h, ",{prefix}{i}_{a}");
            }
        }
    }
    let edges = scenario.timeline.as_ref().map_or(scenario.graph.edges(), |t| t.edges.as_slice());
    for &(i, j) in edges {
        let _ = write!(h, ",e_{}_{}", i + 1, j + 1);
    }
    for prefix in ["e_r", "e_r_dot"] {
        for a in axes {
            let _ = write!(h, ",{prefix}_{a}");
        }
    }
    h.push_str(",ade,sigma_min");
    for i in 1..=n {
        let _ = write!(h, ",c{i}");
    }
    for i in 1..=n {
        let _ = write!(h, ",w{i}");
    }
    h.push('\n');
    h
}

/// Whether step `step` gets a row: every `record_every`-th step and the last.
pub fn is_recorded(step: u64, record_every: u64, last_step: u64) -> bool {
    step % record_every == 0 || step == last_step
}

/// Replaces `line` with the row (with `\n`) of one step, in [`csv_header`]'s column order.
/// With scenario events, `events` gives the step's epoch and every edge of
/// the run: an agent absent and an edge not in the epoch get empty cells.
pub fn format_row(line: &mut String, sample: &Sample<'_>, m: &StepMetrics, events: Option<(&Epoch, &Timeline)>) {
    if let Some((epoch, timeline)) = events {
        return format_event_row(line, sample, m, epoch, timeline);
    }
    line.clear();
    let _ = write!(line, "{}", sample.step);
    let mut col = |x: f64| {
        line.push(',');
        push_f64(line, x);
    };
    col(sample.t);
    for &x in sample.states.iter().flat_map(|s| &s.p) {
        col(x);
    }
    for &x in sample.states.iter().flat_map(|s| &s.v) {
        col(x);
    }
    for &x in sample.controls.iter().flat_map(|c| &c.u) {
        col(x);
    }
    for &e in &m.edge_errors {
        col(e);
    }
    for &x in sample.broadcast.e_r.iter().chain(&sample.broadcast.e_r_dot) {
        col(x);
    }
    col(m.ade);
    col(m.sigma_min);
    for c in sample.controls {
        col(c.c);
    }
    for c in sample.controls {
        col(c.w_norm);
    }
    line.push('\n');
}

/// [`format_row`] of a run with events: the same columns, empty where the
/// agent is absent or the edge not in the formation at this step.
fn format_event_row(line: &mut String, sample: &Sample<'_>, m: &StepMetrics, epoch: &Epoch, timeline: &Timeline) {
    line.clear();
    let _ = write!(line, "{}", sample.step);
    let mut col = |x: Option<f64>| {
        line.push(',');
        if let Some(x) = x {
            push_f64(line, x);
        }
    };
    col(Some(sample.t));
    let here = |i: usize| epoch.present.get(i).copied().unwrap_or(false);
    for (i, s) in sample.states.iter().enumerate() {
        s.p.iter().for_each(|&x| col(here(i).then_some(x)));
    }
    for (i, s) in sample.states.iter().enumerate() {
        s.v.iter().for_each(|&x| col(here(i).then_some(x)));
    }
    for (i, c) in sample.controls.iter().enumerate() {
        c.u.iter().for_each(|&x| col(here(i).then_some(x)));
    }
    for &(i, j) in &timeline.edges {
        col(epoch.graph.edge_index(i, j).and_then(|k| m.edge_errors.get(k).copied()));
    }
    for &x in sample.broadcast.e_r.iter().chain(&sample.broadcast.e_r_dot) {
        col(Some(x));
    }
    col(Some(m.ade));
    col(Some(m.sigma_min));
    for (i, c) in sample.controls.iter().enumerate() {
        col(here(i).then_some(c.c));
    }
    for (i, c) in sample.controls.iter().enumerate() {
        col(here(i).then_some(c.w_norm));
    }
    line.push('\n');
}
