//! Scenario events: agents removed from a running formation, the desired
//! shape scaled or replaced, and the rigidity repair that keeps the graph
//! rigid after a removal ("closing ranks").
//!
//! A scenario's `[[events]]` resolve, before the run starts, into a
//! [`Timeline`]: one [`Epoch`] per stretch of steps with the same agents,
//! edges, desired distances and tracking agent. Everything a run does with
//! events follows from it as a pure function of the scenario: the plant
//! freezes a removed agent and stops waiting for its control, each agent
//! switches to its new neighbours and distances, the leader to its new
//! tracking agent, and the metrics to the current graph, all at the same
//! step K (an event applies at the start of step K: the states of step K
//! are the first the new epoch sees). The distributed processes learn their
//! part of it at their join (`docs/wire.md`), so nothing about it can be
//! lost or late on the wire.
//!
//! **Repair on removal** (Eren, Belhumeur & Morse, "Closing ranks in vehicle
//! formations based on rigidity", CDC 2002). Removing agent v deletes its k
//! edges; the remaining framework at the current desired shape p* has a
//! rank deficit δ = (dN' − d(d+1)/2) − rank R(p*) (N' agents left). Every
//! edge whose row is independent of the rows kept lowers δ by exactly one,
//! so adding independent edges greedily until δ = 0 adds the fewest edges
//! any repair can: δ. Candidates are tried in this order: pairs of v's
//! former neighbours (closing ranks: in 2-D a minimally rigid graph is
//! always repaired with k − 2 such edges), then every other pair; within
//! each group the shorter desired distance first (links are cheaper at
//! short range), then the lower ids. Old edges are never removed. A new
//! edge's desired distance is measured on the current desired shape.

use crate::rigidity::{self, Graph};
use serde::{Deserialize, Serialize};

/// What an event does (`[[events]]`'s `kind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EventKind {
    /// An agent leaves the formation (`agent = I`).
    Remove,
    /// A new agent enters it (`p0`, `v0`, `model`, `position`, …), attached
    /// by a Henneberg vertex addition.
    Join,
    /// Every desired distance multiplied by `factor`.
    Scale,
    /// A new desired shape for the same agents and edges (`shape = {…}`).
    Shape,
}

impl EventKind {
    /// The TOML name.
    pub fn name(self) -> &'static str {
        match self {
            EventKind::Remove => "remove",
            EventKind::Join => "join",
            EventKind::Scale => "scale",
            EventKind::Shape => "shape",
        }
    }
}

/// One applied event, as `summary.json`'s `events` lists it: the
/// `[[events]]` keys that were given, plus what the plant derived. Pasting
/// `step`, `kind` and the keys back into a scenario reproduces the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AppliedEvent {
    /// The step at whose start it applied.
    pub step: u64,
    /// What it did.
    pub kind: EventKind,
    /// `remove`: the agent (1-based); `join`: the new agent's id.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub agent: Option<u32>,
    /// `join`: p_i at its first step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p0: Option<Vec<f64>>,
    /// `join`: v_i at its first step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub v0: Option<Vec<f64>>,
    /// `join`: its plant model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<crate::scenario::ModelSpec>,
    /// `join`: its true state delay τ_i, s, when not 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delay: Option<f64>,
    /// `join`: the weights of its Υ_i, when given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub upsilon: Option<Vec<f64>>,
    /// `join`: its point in the desired shape.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position: Option<Vec<f64>>,
    /// `scale`: the factor.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub factor: Option<f64>,
    /// `shape`: the new desired positions, one per agent of the scenario.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub positions: Option<Vec<Vec<f64>>>,
    /// `remove`: the agent that tracks the target from this step (given as
    /// `tracking`, or handed over: see [`resolve`]); absent when unchanged.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracking: Option<u32>,
    /// Edges the repair added (1-based pairs, lower id first).
    pub edges_added: Vec<[u32; 2]>,
    /// Edges the event removed (1-based pairs, lower id first).
    pub edges_removed: Vec<[u32; 2]>,
    /// `remove`: the agent died without notice during step K − 1 (its process
    /// ended before its control of that step reached the plant, as under
    /// `launch --on-loss continue`): that control is zero, and its neighbours
    /// learn of the loss from step K on.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub died: bool,
}

impl AppliedEvent {
    /// A short label: `remove agent 3`, `scale ×1.5`, `shape`.
    pub fn label(&self) -> String {
        match (self.kind, self.agent, self.factor) {
            (EventKind::Remove, Some(a), _) => format!("remove agent {a}"),
            (EventKind::Join, Some(a), _) => format!("agent {a} joins"),
            (EventKind::Scale, _, Some(f)) => format!("scale ×{f}"),
            (kind, _, _) => kind.name().to_string(),
        }
    }
}

/// A stretch of steps with one set of agents, edges and distances.
#[derive(Debug, Clone, PartialEq)]
pub struct Epoch {
    /// Its first step.
    pub from_step: u64,
    /// Per agent (0-based): still in the formation.
    pub present: Vec<bool>,
    /// The formation graph over all N agents (absent ones isolated); kept
    /// edges in their previous order, added ones after them.
    pub graph: Graph,
    /// Desired distance per edge of `graph`.
    pub distances: Vec<f64>,
    /// The desired shape, flat (N · d).
    pub shape: Vec<f64>,
    /// σ_min of R̄ at the desired shape over the agents present.
    pub sigma_star: f64,
    /// The agent that tracks the target (1-based).
    pub tracking: u32,
    /// The event that began it (`None` for the first epoch).
    pub event: Option<AppliedEvent>,
}

impl Epoch {
    /// Number of agents present.
    pub fn present_count(&self) -> usize {
        self.present.iter().filter(|&&p| p).count()
    }
}

/// The epochs of a run, first at step 0; `edges` is every edge that is ever
/// in the formation, in the order of `timeseries.csv`'s `e_i_j` columns.
#[derive(Debug, Clone, PartialEq)]
pub struct Timeline {
    /// In step order; the first starts at step 0.
    pub epochs: Vec<Epoch>,
    /// Every edge ever present: the first epoch's, then each added one.
    pub edges: Vec<(usize, usize)>,
}

impl Timeline {
    /// The epoch of step `k`.
    pub fn at(&self, k: u64) -> &Epoch {
        let i = self.epochs.partition_point(|e| e.from_step <= k);
        &self.epochs[i.saturating_sub(1)]
    }

    /// Whether anything changes during the run.
    pub fn has_events(&self) -> bool {
        self.epochs.len() > 1
    }

    /// The applied events, in order.
    pub fn applied(&self) -> Vec<AppliedEvent> {
        self.epochs.iter().filter_map(|e| e.event.clone()).collect()
    }

    /// The agents the events add: (agent, the first step it is in the
    /// formation), in step order.
    pub fn arrivals(&self) -> Vec<(u32, u64)> {
        self.epochs
            .iter()
            .filter_map(|e| e.event.as_ref())
            .filter(|e| e.kind == EventKind::Join)
            .filter_map(|e| Some((e.agent?, e.step)))
            .collect()
    }

    /// The step agent `i` (0-based) joins at, when an event adds it.
    pub fn joins_at(&self, i: usize) -> Option<u64> {
        let id = i as u32 + 1;
        self.arrivals().into_iter().find(|&(a, _)| a == id).map(|(_, k)| k)
    }

    /// The agents the events remove, in step order.
    pub fn departures(&self) -> Vec<Departure> {
        self.epochs
            .iter()
            .filter_map(|e| e.event.as_ref())
            .filter(|e| e.kind == EventKind::Remove)
            .filter_map(|e| {
                let agent = e.agent?;
                let silent_from = if e.died { e.step - 1 } else { e.step };
                Some(Departure { agent, silent_from, frozen_from: e.step })
            })
            .collect()
    }
}

/// One event as the scenario gives it (validated field by field by the
/// caller: `step` in 1..=K, `factor` positive, `positions` of the right
/// count and dimension).
#[derive(Debug, Clone, PartialEq)]
pub struct EventSpec {
    /// The step at whose start it applies.
    pub step: u64,
    /// What it does.
    pub kind: EventKind,
    /// `remove`: the agent.
    pub agent: Option<u32>,
    /// `remove`: who tracks the target afterwards, when it is the agent removed.
    pub tracking: Option<u32>,
    /// `scale`: the factor.
    pub factor: Option<f64>,
    /// `shape`: the new desired shape, flat (N · d).
    pub shape: Option<Vec<f64>>,
    /// `remove`: without notice ([`AppliedEvent::died`]).
    pub died: bool,
    /// `join`: the new agent.
    pub join: Option<JoinSpec>,
}

/// A `join` event's agent (validated by the caller: dimensions, a model
/// for the scenario's d, its edges' ids). Agents join with the ids after
/// the scenario's own, in event order.
#[derive(Debug, Clone, PartialEq)]
pub struct JoinSpec {
    /// p_i at its first step.
    pub p0: Vec<f64>,
    /// v_i at its first step.
    pub v0: Vec<f64>,
    /// Its plant model.
    pub model: crate::scenario::ModelSpec,
    /// Its true state delay, when given.
    pub delay: Option<f64>,
    /// Its Υ_i weights, when given.
    pub upsilon: Option<Vec<f64>>,
    /// Its point in the desired shape (d values).
    pub position: Vec<f64>,
    /// Its edges (0-based, each with the new agent), or `None`: the d
    /// agents present nearest to `position` in the desired shape (the
    /// lower id first among equals).
    pub edges: Option<Vec<(usize, usize)>>,
}

/// When a removed agent stops: from `silent_from` on its control is the
/// plant's zero (the event's step K, or K − 1 when it died), from
/// `frozen_from` (K) it is frozen and out of the graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Departure {
    /// The agent (1-based).
    pub agent: u32,
    /// The first step whose control is zero.
    pub silent_from: u64,
    /// The event's step: the first one without the agent.
    pub frozen_from: u64,
}

/// Why an event sequence cannot run: the index of the event and what is wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct EventError {
    /// Index into the events.
    pub index: usize,
    /// The field at fault (`agent`, `shape`, …), empty for the event as a whole.
    pub field: &'static str,
    /// What is wrong.
    pub message: String,
}

/// An edge as 1-based ids, lower first.
const fn pair(i: usize, j: usize) -> [u32; 2] {
    let (a, b) = if i < j { (i, j) } else { (j, i) };
    [a as u32 + 1, b as u32 + 1]
}

fn distance(shape: &[f64], d: usize, i: usize, j: usize) -> f64 {
    (0..d).map(|l| (shape[i * d + l] - shape[j * d + l]).powi(2)).sum::<f64>().sqrt()
}

/// The rank of the framework (`n` vertices, `edges`) at `shape`.
fn rank(n: usize, edges: &[(usize, usize)], shape: &[f64], d: usize) -> Result<usize, String> {
    let g = Graph::new(n, edges.to_vec()).map_err(|e| e.to_string())?;
    rigidity::framework_rank(&g, shape, d).map_err(|e| e.to_string())
}

/// The framework of the agents present, relabelled 0.. in id order: its
/// graph and positions (for σ_min).
pub fn present_framework(
    graph: &Graph,
    present: &[bool],
    positions: &[f64],
    d: usize,
) -> Result<(Graph, Vec<f64>), rigidity::GraphError> {
    let mut index = vec![usize::MAX; present.len()];
    let mut pos = Vec::new();
    for (i, _) in present.iter().enumerate().filter(|(_, &p)| p) {
        index[i] = pos.len() / d;
        pos.extend_from_slice(&positions[i * d..(i + 1) * d]);
    }
    let edges = graph.edges().iter().map(|&(i, j)| (index[i], index[j])).collect();
    Ok((Graph::new(pos.len() / d, edges)?, pos))
}

/// σ_min of R̄ over the agents present, at `positions` (NaN when undefined).
pub fn present_sigma_min(graph: &Graph, present: &[bool], positions: &[f64], d: usize) -> f64 {
    present_framework(graph, present, positions, d)
        .ok()
        .and_then(|(g, p)| rigidity::sigma_min_max(&g, &p, d).ok())
        .map_or(f64::NAN, |(lo, _)| lo)
}

/// Resolves `events` (in step order; ties keep their order) against the
/// first epoch: `graph`, `distances`, the desired `shape` and the tracking
/// agent `tracking`. The agents from index `initial` on are those the
/// `join` events add, in order (absent, isolated in `graph`, until their
/// event). Each epoch after one is checked: at least d + 1 agents, the
/// tracking agent present, the framework infinitesimally rigid at its
/// desired shape.
///
/// Removing the tracking agent hands tracking to the event's `tracking`, or
/// else to the lowest-numbered agent still present (the paper's agent 1 is
/// the lowest id, so the rule keeps "the first agent tracks").
pub fn resolve(
    graph: &Graph,
    distances: &[f64],
    shape: &[f64],
    d: usize,
    tracking: u32,
    initial: usize,
    events: &[EventSpec],
) -> Result<Timeline, EventError> {
    let n = graph.n();
    let present0: Vec<bool> = (0..n).map(|i| i < initial).collect();
    let first = Epoch {
        from_step: 0,
        sigma_star: present_sigma_min(graph, &present0, shape, d),
        present: present0,
        graph: graph.clone(),
        distances: distances.to_vec(),
        shape: shape.to_vec(),
        tracking,
        event: None,
    };
    let mut next_joiner = initial;
    let mut all_edges = graph.edges().to_vec();
    let mut epochs = vec![first];
    for (index, ev) in events.iter().enumerate() {
        let fail = |field: &'static str, message: String| EventError { index, field, message };
        let prev = epochs.last().expect("the first epoch");
        let mut present = prev.present.clone();
        let mut edges = prev.graph.edges().to_vec();
        let mut dists = prev.distances.clone();
        let mut shape = prev.shape.clone();
        let mut tracking_now = prev.tracking;
        let mut applied = AppliedEvent {
            step: ev.step,
            kind: ev.kind,
            agent: None,
            factor: None,
            positions: None,
            tracking: None,
            edges_added: Vec::new(),
            edges_removed: Vec::new(),
            died: ev.died,
            p0: None,
            v0: None,
            model: None,
            delay: None,
            upsilon: None,
            position: None,
        };
        match ev.kind {
            EventKind::Remove => {
                let agent = ev.agent.ok_or_else(|| fail("agent", "a remove event needs `agent`".into()))?;
                let v = (agent as usize)
                    .checked_sub(1)
                    .filter(|&v| v < n)
                    .ok_or_else(|| fail("agent", format!("agent {agent} does not exist (agents are 1..={n})")))?;
                if !present[v] {
                    let why = if v >= next_joiner { "has not joined yet" } else { "was removed already" };
                    return Err(fail("agent", format!("agent {agent} {why}")));
                }
                present[v] = false;
                applied.agent = Some(agent);
                let former: Vec<usize> = prev.graph.neighbors(v).to_vec();
                let mut kept = Vec::with_capacity(edges.len());
                let mut kept_d = Vec::with_capacity(edges.len());
                for (&(i, j), &dij) in edges.iter().zip(&dists) {
                    if i == v || j == v {
                        applied.edges_removed.push(pair(i, j));
                    } else {
                        kept.push((i, j));
                        kept_d.push(dij);
                    }
                }
                (edges, dists) = (kept, kept_d);
                let left = present.iter().filter(|&&p| p).count();
                if left < d + 1 {
                    return Err(fail(
                        "agent",
                        format!(
                            "removing agent {agent} leaves {left} agents; a {d}-D formation needs at least {}",
                            d + 1
                        ),
                    ));
                }
                match ev.tracking {
                    Some(t) => {
                        let ok = (t as usize).checked_sub(1).is_some_and(|i| i < n && present[i]);
                        if !ok {
                            return Err(fail("tracking", format!("agent {t} is not in the formation after the event")));
                        }
                        if tracking_now != agent && t != tracking_now {
                            return Err(fail(
                                "tracking",
                                format!(
                                    "agent {tracking_now} tracks the target and stays: `tracking` hands over \
                                     only from the agent removed"
                                ),
                            ));
                        }
                        if t != tracking_now {
                            tracking_now = t;
                            applied.tracking = Some(t);
                        }
                    }
                    None if tracking_now == agent => {
                        let t = present.iter().position(|&p| p).expect("agents are left") as u32 + 1;
                        tracking_now = t;
                        applied.tracking = Some(t);
                    }
                    None => {}
                }
                let added = repair(n, &present, &mut edges, &shape, d, &former).map_err(|m| fail("", m))?;
                for &(i, j) in &added {
                    dists.push(distance(&shape, d, i, j));
                    applied.edges_added.push(pair(i, j));
                    if !all_edges.iter().any(|&(a, b)| (a, b) == (i, j) || (b, a) == (i, j)) {
                        all_edges.push((i, j));
                    }
                }
            }
            EventKind::Join => {
                let join = ev.join.as_ref().ok_or_else(|| fail("", "a join event needs its agent".into()))?;
                let v = next_joiner;
                if v >= n {
                    return Err(fail("", format!("no agent {} to join: the formation has {n}", v + 1)));
                }
                next_joiner += 1;
                present[v] = true;
                applied.agent = Some(v as u32 + 1);
                shape[v * d..(v + 1) * d].copy_from_slice(&join.position);
                let attach = match &join.edges {
                    Some(given) => given.clone(),
                    None => {
                        let mut near: Vec<usize> = (0..n).filter(|&i| i != v && present[i]).collect();
                        near.sort_by(|&a, &b| distance(&shape, d, v, a).total_cmp(&distance(&shape, d, v, b)));
                        near.into_iter().take(d).map(|i| (i, v)).collect()
                    }
                };
                for &(i, j) in &attach {
                    let other = if i == v { j } else { i };
                    if !present[other] {
                        return Err(fail("edges", format!("agent {} is not in the formation at this step", other + 1)));
                    }
                    if distance(&shape, d, i, j) <= 0.0 {
                        return Err(fail(
                            "position",
                            format!(
                                "it is agent {}'s point in the desired shape, but edge ({}, {}) joins them",
                                other + 1,
                                i.min(j) + 1,
                                i.max(j) + 1
                            ),
                        ));
                    }
                    edges.push((i, j));
                    dists.push(distance(&shape, d, i, j));
                    applied.edges_added.push(pair(i, j));
                    if !all_edges.iter().any(|&(a, b)| (a, b) == (i, j) || (b, a) == (i, j)) {
                        all_edges.push((i, j));
                    }
                }
                applied.p0 = Some(join.p0.clone());
                applied.v0 = Some(join.v0.clone());
                applied.model = Some(join.model.clone());
                applied.delay = join.delay;
                applied.upsilon = join.upsilon.clone();
                applied.position = Some(join.position.clone());
            }
            EventKind::Scale => {
                let factor = ev.factor.ok_or_else(|| fail("factor", "a scale event needs `factor`".into()))?;
                applied.factor = Some(factor);
                for x in &mut dists {
                    *x *= factor;
                }
                for x in &mut shape {
                    *x *= factor;
                }
            }
            EventKind::Shape => {
                let new = ev.shape.clone().ok_or_else(|| fail("shape", "a shape event needs `shape`".into()))?;
                applied.positions = Some(new.chunks(d).map(<[f64]>::to_vec).collect());
                shape = new;
                dists = edges.iter().map(|&(i, j)| distance(&shape, d, i, j)).collect();
                if let Some(&(i, j)) = edges.iter().find(|&&(i, j)| distance(&shape, d, i, j) <= 0.0) {
                    return Err(fail(
                        "shape",
                        format!(
                            "agents {} and {} share a position, but edge ({}, {}) joins them",
                            i + 1,
                            j + 1,
                            i + 1,
                            j + 1
                        ),
                    ));
                }
            }
        }
        let left = present.iter().filter(|&&p| p).count();
        let have = rank(n, &edges, &shape, d).map_err(|m| fail("", m))?;
        let want = rigidity::expected_rank(left, d);
        if have < want {
            return Err(fail(
                match ev.kind {
                    EventKind::Shape => "shape",
                    EventKind::Join => "position",
                    _ => "",
                },
                format!(
                    "after this event the formation is not infinitesimally rigid at its desired shape: \
                     rank R(p*) = {have}, needs {want} for {left} agents"
                ),
            ));
        }
        let graph = Graph::new(n, edges).map_err(|e| fail("", e.to_string()))?;
        let sigma_star = present_sigma_min(&graph, &present, &shape, d);
        epochs.push(Epoch {
            from_step: ev.step,
            present,
            graph,
            distances: dists,
            shape,
            sigma_star,
            tracking: tracking_now,
            event: Some(applied),
        });
    }
    Ok(Timeline { epochs, edges: all_edges })
}

/// Closing ranks: adds to `edges` the fewest edges that make the framework of
/// the agents `present` infinitesimally rigid at `shape` (the module docs:
/// the lost agent's `former` neighbours' pairs first); the edges added.
fn repair(
    n: usize,
    present: &[bool],
    edges: &mut Vec<(usize, usize)>,
    shape: &[f64],
    d: usize,
    former: &[usize],
) -> Result<Vec<(usize, usize)>, String> {
    let left = present.iter().filter(|&&p| p).count();
    let want = rigidity::expected_rank(left, d);
    let mut have = rank(n, edges, shape, d)?;
    if have >= want {
        return Ok(Vec::new());
    }
    let has =
        |edges: &[(usize, usize)], i: usize, j: usize| edges.iter().any(|&(a, b)| (a, b) == (i, j) || (b, a) == (i, j));
    let order = |mut pairs: Vec<(usize, usize)>| {
        pairs.sort_by(|&(a, b), &(c, e)| {
            distance(shape, d, a, b).total_cmp(&distance(shape, d, c, e)).then((a, b).cmp(&(c, e)))
        });
        pairs
    };
    let mut near: Vec<(usize, usize)> = Vec::new();
    let mut rest: Vec<(usize, usize)> = Vec::new();
    for i in (0..n).filter(|&i| present[i]) {
        for j in (i + 1..n).filter(|&j| present[j]) {
            if has(edges, i, j) || distance(shape, d, i, j) <= 0.0 {
                continue;
            }
            if former.contains(&i) && former.contains(&j) {
                near.push((i, j));
            } else {
                rest.push((i, j));
            }
        }
    }
    let mut added = Vec::new();
    for (i, j) in order(near).into_iter().chain(order(rest)) {
        edges.push((i, j));
        let r = rank(n, edges, shape, d)?;
        if r > have {
            have = r;
            added.push((i, j));
            if have >= want {
                return Ok(added);
            }
        } else {
            edges.pop();
        }
    }
    Err(format!(
        "no set of new edges makes the {left} agents left infinitesimally rigid at the desired shape \
         (rank {have} of {want}): the desired positions are degenerate"
    ))
}

#[cfg(test)]
mod runs;

#[cfg(test)]
mod tests {
    use super::*;

    fn square() -> (Graph, Vec<f64>, Vec<f64>) {
        let shape = crate::shapes::square(1.0).unwrap();
        let g = Graph::new(4, vec![(0, 1), (1, 2), (2, 3), (3, 0), (0, 2)]).unwrap();
        let dist = crate::shapes::distances_for(&g, &shape, 2).unwrap();
        (g, dist, shape)
    }

    fn remove(step: u64, agent: u32) -> EventSpec {
        EventSpec {
            step,
            kind: EventKind::Remove,
            agent: Some(agent),
            tracking: None,
            factor: None,
            shape: None,
            died: false,
            join: None,
        }
    }

    #[test]
    fn removing_agent_3_of_the_paper_square_closes_ranks_with_edge_2_4() {
        let (g, dist, shape) = square();
        let t = resolve(&g, &dist, &shape, 2, 1, 4, &[remove(100, 3)]).unwrap();
        let ev = t.epochs[1].event.as_ref().unwrap();
        assert_eq!(ev.edges_removed, vec![[2, 3], [3, 4], [1, 3]]);
        assert_eq!(ev.edges_added, vec![[2, 4]]);
        assert_eq!(t.epochs[1].graph.edges(), &[(0, 1), (3, 0), (1, 3)]);
        assert!((t.epochs[1].distances[2] - 2f64.sqrt()).abs() < 1e-12, "{:?}", t.epochs[1].distances);
        assert_eq!(t.edges.len(), 6, "the CSV gets e_2_4 after the first five");
        assert_eq!(t.at(99).from_step, 0);
        assert_eq!(t.at(100).from_step, 100);
    }

    #[test]
    fn removing_agent_2_needs_no_new_edge_and_removing_agent_1_hands_tracking_over() {
        let (g, dist, shape) = square();
        let t = resolve(&g, &dist, &shape, 2, 1, 4, &[remove(10, 2)]).unwrap();
        let ev = t.epochs[1].event.as_ref().unwrap();
        assert!(ev.edges_added.is_empty(), "{ev:?}");
        assert_eq!(ev.tracking, None);
        let t = resolve(&g, &dist, &shape, 2, 1, 4, &[remove(10, 1)]).unwrap();
        let ev = t.epochs[1].event.as_ref().unwrap();
        assert_eq!(ev.edges_added, vec![[2, 4]]);
        assert_eq!((ev.tracking, t.epochs[1].tracking), (Some(2), 2), "the lowest id left");
        let mut chosen = remove(10, 1);
        chosen.tracking = Some(4);
        let t = resolve(&g, &dist, &shape, 2, 1, 4, &[chosen]).unwrap();
        assert_eq!(t.epochs[1].tracking, 4);
    }

    #[test]
    fn a_repair_adds_exactly_the_rank_deficit_among_the_lost_agents_neighbours() {
        // 16-gon and 3-D octahedron: Henneberg graphs, every vertex removed in turn.
        let poly = crate::shapes::regular_polygon(16, 1.0).unwrap();
        let oct: Vec<f64> =
            vec![1.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, -1.0];
        for (shape, d) in [(poly, 2), (oct, 3)] {
            let n = shape.len() / d;
            let g = rigidity::henneberg_minimally_rigid(&shape, d).unwrap();
            let dist = crate::shapes::distances_for(&g, &shape, d).unwrap();
            for v in 0..n {
                let t = resolve(&g, &dist, &shape, d, 1, n, &[remove(5, v as u32 + 1)]).unwrap();
                let e = &t.epochs[1];
                let ev = e.event.as_ref().unwrap();
                let degree = g.neighbors(v).len();
                assert_eq!(ev.edges_added.len(), degree - d, "vertex {} of a minimally rigid {d}-D graph", v + 1);
                assert_eq!(e.graph.edge_count(), rigidity::expected_rank(n - 1, d), "minimally rigid again");
                // Eren et al.'s guarantee is 2-D's; the octahedron's symmetric
                // positions need a pair outside the neighbourhood for some vertices.
                if d == 2 {
                    let near = g.neighbors(v);
                    for &[a, b] in &ev.edges_added {
                        assert!(near.contains(&(a as usize - 1)) && near.contains(&(b as usize - 1)), "closing ranks");
                    }
                }
                assert!(e.sigma_star > 1e-6, "infinitesimally rigid: σ* = {}", e.sigma_star);
            }
        }
    }

    #[test]
    fn scale_and_shape_change_distances_and_too_few_agents_or_a_degenerate_shape_are_refused() {
        let (g, dist, shape) = square();
        let scale = |step, f| EventSpec {
            step,
            kind: EventKind::Scale,
            agent: None,
            tracking: None,
            factor: Some(f),
            shape: None,
            died: false,
            join: None,
        };
        let t = resolve(&g, &dist, &shape, 2, 1, 4, &[scale(10, 1.5), scale(20, 1.0 / 1.5)]).unwrap();
        assert!((t.epochs[1].distances[0] - 1.5).abs() < 1e-12);
        assert!((t.epochs[2].distances[0] - 1.0).abs() < 1e-12);
        let e = resolve(&g, &dist, &shape, 2, 1, 4, &[remove(10, 2), remove(20, 3)]).unwrap_err();
        assert_eq!(e.index, 1);
        assert!(e.message.contains("leaves 2 agents"), "{e}");
        let e = resolve(&g, &dist, &shape, 2, 1, 4, &[remove(10, 2), remove(20, 2)]).unwrap_err();
        assert!(e.message.contains("removed already"), "{e}");
        let flat = vec![0.0, 0.0, 1.0, 0.0, 2.0, 0.0, 3.0, 0.0];
        let line = EventSpec {
            step: 5,
            kind: EventKind::Shape,
            agent: None,
            tracking: None,
            factor: None,
            shape: Some(flat),
            died: false,
            join: None,
        };
        let e = resolve(&g, &dist, &shape, 2, 1, 4, &[line]).unwrap_err();
        assert_eq!(e.field, "shape");
        assert!(e.message.contains("not infinitesimally rigid"), "{e}");
    }
}
