//! The formation as Foxglove's `foxglove.SceneUpdate` (JSON), so Foxglove's
//! 3-D panel draws it from a `--record` file or from `formation view
//! --foxglove`: one entity per agent (a sphere and its id), the edges as one
//! line list coloured by |e_ij| = | ‖p_i − p_j‖ − d_ij |, the target as a
//! cube and its path as a line strip, all in the frame [`FRAME`] (2-D
//! scenarios at z = 0).
//!
//! [`SCHEMA`] is Foxglove's own JSON Schema of the message
//! (`schemas/jsonschema/SceneUpdate.json` of github.com/foxglove/foxglove-sdk
//! at ca8a1ce, MIT licence, Copyright (c) Foxglove Technologies Inc),
//! minified; Foxglove picks the panel by the schema name, which must be
//! exactly [`SCHEMA_NAME`].

use serde_json::{json, Value};

/// Schema name Foxglove's 3-D panel recognises.
pub const SCHEMA_NAME: &str = "foxglove.SceneUpdate";
/// Foxglove's JSON Schema of `foxglove.SceneUpdate`.
pub const SCHEMA: &str = include_str!("scene/SceneUpdate.json");
/// The one coordinate frame of every entity (no transforms are needed).
pub const FRAME: &str = "world";
/// The target's path keeps at most this many points (older ones thinned).
pub const PATH_POINTS: usize = 256;

/// The scene's channel of run `run`.
pub fn topic(run: &str) -> String {
    format!("formation/{run}/scene")
}

/// The formation from step `from` on (a scenario event began it).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SceneEpoch {
    /// Its first step.
    pub from: u64,
    /// Edges as (i, j, desired distance), 1-based.
    pub edges: Vec<(u32, u32, f64)>,
    /// Agents that have left (1-based).
    pub absent: Vec<u32>,
    /// The agent the leader's `e_r` is relative to.
    pub leader_agent: u32,
}

/// What a scene needs of a run's graph (from its scenario, when known).
#[derive(Debug, Clone, Default)]
pub struct SceneGraph {
    /// The agent whose state the leader's `e_r` is relative to (1-based).
    pub leader_agent: u32,
    /// Edges as (i, j, desired distance), 1-based.
    pub edges: Vec<(u32, u32, f64)>,
    /// Scenario events: from each epoch's first step, its edges, the
    /// agents absent and the tracking agent (empty without events).
    pub epochs: Vec<SceneEpoch>,
}

/// A run's graph as an observer of the wire follows it (`formation view`,
/// `view --foxglove`): [`SceneGraph::reschedule`] at each live change the
/// plant's batches announce, once each.
#[derive(Debug, Clone, Default)]
pub struct FollowedGraph {
    /// The graph as known now.
    pub graph: SceneGraph,
    /// Bumped at each live change taken: a client redraws from the graph.
    pub version: u64,
    /// The step of the last live change taken (a batch may come twice).
    rescheduled: Option<u64>,
}

impl FollowedGraph {
    /// Follows `graph` (the scenario's, when known).
    pub fn new(graph: SceneGraph) -> Self {
        Self { graph, version: 0, rescheduled: None }
    }

    /// The plant's batch of step `step` and the reschedule it carries: a
    /// live change, announced in the batch of its first step, is taken
    /// once. Whether the graph changed.
    pub fn follow(&mut self, step: u64, reschedule: Option<&formation_core::messages::Reschedule>) -> bool {
        let Some(r) = reschedule.filter(|r| r.step == step && self.rescheduled.is_none_or(|k| k < r.step)) else {
            return false;
        };
        self.graph.reschedule(r);
        self.rescheduled = Some(r.step);
        self.version += 1;
        true
    }
}

/// A graph's edges as (i, j, desired distance), 1-based.
fn edges_of(graph: &formation_core::rigidity::Graph, distances: &[f64]) -> Vec<(u32, u32, f64)> {
    graph.edges().iter().zip(distances).map(|(&(i, j), &d)| (i as u32 + 1, j as u32 + 1, d)).collect()
}

impl SceneGraph {
    /// The graph of `scenario`: its tracking agent, its edges and their
    /// desired distances, and with `[[events]]` those of every epoch.
    pub fn of(scenario: &formation_core::scenario::Scenario) -> Self {
        let epochs = scenario.timeline.iter().flat_map(|t| &t.epochs).map(|e| SceneEpoch {
            from: e.from_step,
            edges: edges_of(&e.graph, &e.distances),
            absent: e.present.iter().enumerate().filter(|(_, &p)| !p).map(|(i, _)| i as u32 + 1).collect(),
            leader_agent: e.tracking,
        });
        Self {
            leader_agent: scenario.leader_agent(),
            edges: edges_of(&scenario.graph, &scenario.distances),
            epochs: epochs.collect(),
        }
    }

    /// The epoch of step `k`, if the run has events.
    fn epoch_at(&self, k: u64) -> Option<&SceneEpoch> {
        self.epochs.iter().rev().find(|e| e.from <= k)
    }

    /// The tracking agent at step `k` (1-based; at least 1).
    pub fn leader_at(&self, k: u64) -> u32 {
        self.epoch_at(k).map_or(self.leader_agent, |e| e.leader_agent).max(1)
    }

    /// The edges and the absent agents at step `k`.
    fn at(&self, k: u64) -> (&[(u32, u32, f64)], &[u32]) {
        self.epoch_at(k).map_or((&self.edges[..], &[][..]), |e| (&e.edges[..], &e.absent[..]))
    }

    /// A live change the plant announced in its batch of step `r.step`
    /// (`StepStates.reschedule`: an operator's event, a live join, a loss
    /// under `--on-loss continue`), taken into the epochs from that step on.
    /// The reschedule names only the agents whose schedule changed, each
    /// with its whole schedule from then on; every other agent keeps the
    /// one known. The edges of a step are those the agents' neighbour lists
    /// make then.
    pub fn reschedule(&mut self, r: &formation_core::messages::Reschedule) {
        use std::collections::{BTreeMap, BTreeSet};
        let old = self.clone();
        let neighbours_of = |id: u32, k: u64| -> Vec<(u32, f64)> {
            let (edges, _) = old.at(k);
            edges
                .iter()
                .filter_map(|&(i, j, d)| match (i == id, j == id) {
                    (true, _) => Some((j, d)),
                    (_, true) => Some((i, d)),
                    _ => None,
                })
                .collect()
        };
        let mut steps: BTreeSet<u64> = old.epochs.iter().map(|e| e.from).filter(|&f| f > r.step).collect();
        steps.insert(r.step);
        for a in &r.agents {
            steps.extend(a.changes.iter().map(|c| c.step).chain(a.removed_at).filter(|&k| k > r.step));
        }
        steps.extend(r.handovers.iter().map(|h| h.0).filter(|&k| k > r.step));
        let mut ids: BTreeSet<u32> =
            old.edges.iter().chain(old.epochs.iter().flat_map(|e| &e.edges)).flat_map(|e| [e.0, e.1]).collect();
        ids.extend(r.agents.iter().map(|a| a.agent));
        let mut epochs: Vec<SceneEpoch> = old.epochs.iter().filter(|e| e.from < r.step).cloned().collect();
        for &k in &steps {
            let mut edges = BTreeMap::new();
            let mut absent = Vec::new();
            for &id in &ids {
                let neighbours = match r.agents.iter().find(|a| a.agent == id) {
                    Some(a) => {
                        if a.removed_at.is_some_and(|at| at <= k) {
                            absent.push(id);
                            continue;
                        }
                        a.changes.iter().rev().find(|c| c.step <= k).map_or_else(
                            || neighbours_of(id, r.step),
                            |c| c.neighbors.iter().map(|n| (n.id, n.distance)).collect(),
                        )
                    }
                    None => {
                        if old.at(k).1.contains(&id) {
                            absent.push(id);
                            continue;
                        }
                        neighbours_of(id, k)
                    }
                };
                for (j, d) in neighbours {
                    edges.entry((id.min(j), id.max(j))).or_insert(d);
                }
            }
            let edges: Vec<_> = edges
                .into_iter()
                .filter(|((i, j), _)| !absent.contains(i) && !absent.contains(j))
                .map(|((i, j), d)| (i, j, d))
                .collect();
            let leader_agent = r.handovers.iter().rev().find(|h| h.0 <= k).map_or_else(|| old.leader_at(k), |h| h.1);
            epochs.push(SceneEpoch { from: k, edges, absent, leader_agent });
        }
        self.epochs = epochs;
    }

    /// The smallest positive desired distance of any epoch (the scene's scale).
    fn scale(&self) -> Option<f64> {
        let all = self.edges.iter().chain(self.epochs.iter().flat_map(|e| &e.edges));
        all.map(|e| e.2).filter(|d| d.is_finite() && *d > 0.0).min_by(f64::total_cmp)
    }
}

/// A position as 3-D (a 2-D one at z = 0).
pub fn point(p: &[f64]) -> [f64; 3] {
    [p.first().copied().unwrap_or(0.0), p.get(1).copied().unwrap_or(0.0), p.get(2).copied().unwrap_or(0.0)]
}

/// The target p_r = p_l − e_r (Assumption 5), p_l the tracking agent's
/// position, when both are known.
pub fn target(positions: &[[f64; 3]], e_r: &[f64], leader_agent: u32) -> Option<[f64; 3]> {
    let p = positions.get((leader_agent as usize).checked_sub(1)?)?;
    (!e_r.is_empty()).then(|| {
        let e = point(e_r);
        [p[0] - e[0], p[1] - e[1], p[2] - e[2]]
    })
}

/// The colour of an edge of error `err`: green at 0, amber at 0.25, red
/// from 0.5 on (the browser view's map).
pub fn edge_colour(err: f64) -> [f64; 3] {
    let x = if err.is_finite() { (err.abs() / 0.5).min(1.0) } else { 1.0 };
    let mix = |a: u8, b: u8, f: f64| (f64::from(a) + (f64::from(b) - f64::from(a)) * f) / 255.0;
    if x < 0.5 {
        let f = x * 2.0;
        [mix(0x2e, 0xf9, f), mix(0x7d, 0xa8, f), mix(0x32, 0x25, f)]
    } else {
        let f = x * 2.0 - 1.0;
        [mix(0xf9, 0xc6, f), mix(0xa8, 0x28, f), mix(0x25, 0x28, f)]
    }
}

fn rgb(hex: u32) -> [f64; 3] {
    [f64::from((hex >> 16) as u8) / 255.0, f64::from((hex >> 8) as u8) / 255.0, f64::from(hex as u8) / 255.0]
}

fn colour(c: [f64; 3]) -> Value {
    json!({"r": c[0], "g": c[1], "b": c[2], "a": 1.0})
}

fn vec3(p: [f64; 3]) -> Value {
    json!({"x": p[0], "y": p[1], "z": p[2]})
}

fn pose(p: [f64; 3]) -> Value {
    json!({"position": vec3(p), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}})
}

fn finite(p: &[f64; 3]) -> bool {
    p.iter().all(|x| x.is_finite())
}

/// Builds the scene of successive steps; keeps the target's path.
#[derive(Debug, Clone)]
pub struct Scene {
    graph: SceneGraph,
    /// Sphere diameter: a quarter of the smallest desired distance.
    size: f64,
    path: Vec<[f64; 3]>,
    /// Every how many updates a target point joins the path (doubles as it thins).
    stride: u64,
    updates: u64,
}

impl Scene {
    /// A scene of `graph`, with no path yet.
    pub fn new(graph: SceneGraph) -> Self {
        let size = graph.scale().map_or(0.2, |d| 0.25 * d);
        Self { graph, size, path: Vec::new(), stride: 1, updates: 0 }
    }

    /// Draws `graph` from now on, the path kept (a live event changed the
    /// run's scenario); the sphere size stays.
    pub fn set_graph(&mut self, graph: SceneGraph) {
        self.graph = graph;
    }

    /// The graph drawn.
    pub fn graph(&self) -> &SceneGraph {
        &self.graph
    }

    /// The `foxglove.SceneUpdate` of step `step` at simulated time `t`
    /// seconds with the agents at `positions` (agent i at index i − 1) and
    /// the target, if known. Non-finite points are left out. The path
    /// gains the target every `stride`-th update and is thinned to every
    /// other point past [`PATH_POINTS`], so a message stays bounded and a
    /// run's messages depend only on its steps.
    pub fn update(&mut self, step: u64, t: f64, positions: &[[f64; 3]], target: Option<[f64; 3]>) -> Value {
        if let Some(p) = target.filter(finite) {
            if self.updates % self.stride == 0 {
                self.path.push(p);
                if self.path.len() > PATH_POINTS {
                    self.path = self.path.iter().step_by(2).copied().collect();
                    self.stride *= 2;
                }
            }
        }
        self.updates += 1;
        let ns = crate::mcap::log_time(t);
        let stamp = json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000});
        let entity = |id: String, kind: &str, primitives: Value| {
            let mut e = json!({
                "timestamp": stamp, "frame_id": FRAME, "id": id,
                "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": false, "metadata": [],
                "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [],
                "triangles": [], "texts": [], "models": [],
            });
            e[kind] = primitives;
            e
        };
        let (edges, absent) = self.graph.at(step);
        let mut entities = Vec::with_capacity(positions.len() + 3);
        for (i, p) in positions.iter().enumerate().filter(|(_, p)| finite(p)) {
            let agent = i as u32 + 1;
            // An agent that has left stays where it stopped, grey.
            let c = if absent.contains(&agent) { rgb(0xb0bec5) } else { rgb(0x1565c0) };
            let sphere = json!({"pose": pose(*p), "size": vec3([self.size; 3]), "color": colour(c)});
            let mut e = entity(format!("agent/{agent}"), "spheres", json!([sphere]));
            let above = [p[0], p[1], p[2] + self.size];
            e["texts"] = json!([{
                "pose": pose(above), "billboard": true, "font_size": 14.0, "scale_invariant": true,
                "color": colour([1.0; 3]), "text": agent.to_string(),
            }]);
            entities.push(e);
        }
        let (mut points, mut colours) = (Vec::new(), Vec::new());
        for &(i, j, d) in edges {
            let at = |k: u32| (k as usize).checked_sub(1).and_then(|k| positions.get(k));
            let (Some(a), Some(b)) = (at(i), at(j)) else { continue };
            if !(finite(a) && finite(b)) {
                continue;
            }
            let err = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt() - d;
            let c = colour(edge_colour(err));
            points.extend([vec3(*a), vec3(*b)]);
            colours.extend([c.clone(), c]);
        }
        let line = |kind: u8, points: Vec<Value>, colours: Vec<Value>, c: [f64; 3], thickness: f64| {
            json!({
                "type": kind, "pose": pose([0.0; 3]), "thickness": thickness, "scale_invariant": false,
                "points": points, "color": colour(c), "colors": colours, "indices": [],
            })
        };
        let thin = 0.2 * self.size;
        entities.push(entity("edges".into(), "lines", json!([line(2, points, colours, rgb(0x2e7d32), thin)])));
        if let Some(p) = target.filter(finite) {
            let cube = json!({"pose": pose(p), "size": vec3([0.8 * self.size; 3]), "color": colour(rgb(0x6a1b9a))});
            entities.push(entity("target".into(), "cubes", json!([cube])));
        }
        let path: Vec<Value> = self.path.iter().copied().map(vec3).collect();
        entities.push(entity(
            "target/path".into(),
            "lines",
            json!([line(0, path, Vec::new(), rgb(0x90a4ae), thin / 2.0)]),
        ));
        json!({"deletions": [], "entities": entities})
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The paper square losing agent 3 at step 100 by an operator's event:
    /// the plant's reschedule names agents 1, 2 and 4 with their new lists
    /// and agent 3 with its removal; the epoch from step 100 is the
    /// triangle with the repair's edge (2, 4), and agent 2 tracks from a
    /// later handover on.
    #[test]
    fn a_live_change_becomes_the_epochs_from_its_step() {
        use formation_core::controller::{Neighbor, NeighborChange};
        use formation_core::messages::{AgentReschedule, Reschedule};
        let r2 = std::f64::consts::SQRT_2;
        let mut g = SceneGraph {
            leader_agent: 1,
            edges: vec![(1, 2, 1.0), (2, 3, 1.0), (3, 4, 1.0), (4, 1, 1.0), (1, 3, r2)],
            epochs: Vec::new(),
        };
        let to = |step: u64, list: &[(u32, f64)]| NeighborChange {
            step,
            neighbors: list.iter().map(|&(id, distance)| Neighbor { id, distance, offset: Vec::new() }).collect(),
        };
        let agent = |agent: u32, changes: Vec<NeighborChange>, removed_at: Option<u64>| AgentReschedule {
            agent,
            changes,
            removed_at,
        };
        let r = Reschedule {
            step: 100,
            agents: vec![
                agent(1, vec![to(100, &[(2, 1.0), (4, 1.0)])], None),
                agent(2, vec![to(100, &[(1, 1.0), (4, r2)])], None),
                agent(3, Vec::new(), Some(100)),
                agent(4, vec![to(100, &[(1, 1.0), (2, r2)])], None),
            ],
            handovers: vec![(100, 1), (150, 2)],
        };
        g.reschedule(&r);
        assert_eq!(g.at(99).0, &g.edges[..], "before the change: the square");
        let e = g.epoch_at(100).unwrap();
        assert_eq!(e.edges, vec![(1, 2, 1.0), (1, 4, 1.0), (2, 4, r2)]);
        assert_eq!(e.absent, vec![3]);
        assert_eq!((g.leader_at(120), g.leader_at(150)), (1, 2));
        assert_eq!(g.epoch_at(200).unwrap().edges, e.edges, "the handover keeps the triangle");
        // A later change names only the agents it touches: agent 5 joins onto 2 and 4.
        let join = Reschedule {
            step: 300,
            agents: vec![
                agent(2, vec![to(300, &[(1, 1.0), (4, r2), (5, 1.0)])], None),
                agent(4, vec![to(300, &[(1, 1.0), (2, r2), (5, 1.0)])], None),
                agent(5, vec![to(300, &[(2, 1.0), (4, 1.0)])], None),
            ],
            handovers: vec![(300, 2)],
        };
        g.reschedule(&join);
        let e = g.epoch_at(300).unwrap();
        assert_eq!(e.edges, vec![(1, 2, 1.0), (1, 4, 1.0), (2, 4, r2), (2, 5, 1.0), (4, 5, 1.0)]);
        assert_eq!((e.absent.clone(), g.epochs.len()), (vec![3], 3), "epochs from 100, 150 and 300");
    }

    fn graph() -> SceneGraph {
        SceneGraph {
            leader_agent: 1,
            edges: vec![(1, 2, 1.0), (2, 3, 1.0)],
            epochs: vec![
                SceneEpoch { from: 0, edges: vec![(1, 2, 1.0), (2, 3, 1.0)], absent: vec![], leader_agent: 1 },
                SceneEpoch { from: 10, edges: vec![(1, 2, 1.0)], absent: vec![3], leader_agent: 2 },
            ],
        }
    }

    fn entity<'a>(scene: &'a Value, id: &str) -> &'a Value {
        scene["entities"].as_array().unwrap().iter().find(|e| e["id"] == id).unwrap_or_else(|| panic!("no {id}"))
    }

    #[test]
    fn agents_are_spheres_edges_are_coloured_by_their_error_and_absent_agents_grey() {
        let mut s = Scene::new(graph());
        let p = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.5, 0.0]];
        let u = s.update(3, 1.25, &p, Some([0.5, 0.5, 0.0]));
        for i in 1..=3 {
            let a = entity(&u, &format!("agent/{i}"));
            assert_eq!(a["frame_id"], FRAME);
            assert_eq!(a["spheres"].as_array().unwrap().len(), 1);
            assert_eq!(a["texts"][0]["text"], i.to_string());
            assert_eq!(a["timestamp"], json!({"sec": 1, "nsec": 250_000_000}));
        }
        assert_eq!(entity(&u, "agent/3")["spheres"][0]["pose"]["position"]["y"], 1.5);
        let lines = &entity(&u, "edges")["lines"][0];
        assert_eq!(lines["type"], 2, "a line list");
        assert_eq!(lines["points"].as_array().unwrap().len(), 4);
        // Edge 1-2 is exact (green); edge 2-3 is 0.5 off (red).
        let green = colour(edge_colour(0.0));
        let red = colour(edge_colour(0.5));
        assert_eq!(lines["colors"], json!([green, green, red, red]));
        assert_eq!(entity(&u, "target")["cubes"][0]["pose"]["position"]["x"], 0.5);
        // After the event: agent 3 grey, one edge.
        let later = s.update(10, 2.0, &p, None);
        assert_eq!(entity(&later, "edges")["lines"][0]["points"].as_array().unwrap().len(), 2);
        assert_eq!(entity(&later, "agent/3")["spheres"][0]["color"], colour(rgb(0xb0bec5)));
        assert_ne!(entity(&later, "agent/2")["spheres"][0]["color"], colour(rgb(0xb0bec5)));
        assert!(later["entities"].as_array().unwrap().iter().all(|e| e["id"] != "target"), "no target, no cube");
    }

    #[test]
    fn every_update_validates_against_foxglove_s_required_fields() {
        let schema: Value = serde_json::from_str(SCHEMA).unwrap();
        assert_eq!(schema["title"], SCHEMA_NAME);
        let required = |v: &Value| -> Vec<String> {
            v["required"].as_array().unwrap().iter().map(|k| k.as_str().unwrap().to_owned()).collect()
        };
        let ent = &schema["properties"]["entities"]["items"];
        let mut s = Scene::new(graph());
        let u = s.update(0, 0.0, &[[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], Some([0.0; 3]));
        s.update(1, 0.1, &[[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], Some([1.0, 0.0, 0.0]));
        for k in required(&schema) {
            assert!(u.get(&k).is_some(), "SceneUpdate.{k}");
        }
        for e in u["entities"].as_array().unwrap() {
            for k in required(ent) {
                assert!(e.get(&k).is_some(), "{}: {k}", e["id"]);
            }
            for kind in ["spheres", "lines", "texts", "cubes"] {
                for p in e[kind].as_array().unwrap() {
                    for k in required(&ent["properties"][kind]["items"]) {
                        assert!(p.get(&k).is_some(), "{} {kind}: {k}", e["id"]);
                    }
                }
            }
        }
    }

    #[test]
    fn the_path_is_bounded_and_thinned_deterministically() {
        let mut s = Scene::new(SceneGraph::default());
        let mut last = Value::Null;
        for k in 0..2000u64 {
            last = s.update(k, k as f64 * 0.01, &[[0.0; 3]], Some([k as f64, 0.0, 0.0]));
        }
        let path = &entity(&last, "target/path")["lines"][0]["points"];
        let n = path.as_array().unwrap().len();
        assert!((PATH_POINTS / 2..=PATH_POINTS).contains(&n), "{n} points");
        assert_eq!(path[0]["x"], 0.0, "the path starts where the target did");
        let mut again = Scene::new(SceneGraph::default());
        let mut same = Value::Null;
        for k in 0..2000u64 {
            same = again.update(k, k as f64 * 0.01, &[[0.0; 3]], Some([k as f64, 0.0, 0.0]));
        }
        assert_eq!(last, same);
    }

    #[test]
    fn the_target_is_the_tracking_agent_less_e_r_and_non_finite_points_are_left_out() {
        assert_eq!(target(&[[1.0, 2.0, 0.0], [5.0, 5.0, 1.0]], &[0.5, 0.5], 2), Some([4.5, 4.5, 1.0]));
        assert_eq!(target(&[[1.0, 2.0, 0.0]], &[0.5, 0.5], 2), None);
        assert_eq!(target(&[[1.0, 2.0, 0.0]], &[], 1), None);
        assert_eq!(point(&[1.0, 2.0]), [1.0, 2.0, 0.0]);
        let mut s = Scene::new(graph());
        let u = s.update(0, 0.0, &[[f64::NAN, 0.0, 0.0], [1.0, 0.0, 0.0]], Some([f64::INFINITY, 0.0, 0.0]));
        let ids: Vec<&str> = u["entities"].as_array().unwrap().iter().map(|e| e["id"].as_str().unwrap()).collect();
        assert_eq!(ids, ["agent/2", "edges", "target/path"]);
        // Edges naming no agent (0, or past the positions) are left out, never a panic.
        let odd = SceneGraph { leader_agent: 1, edges: vec![(0, 1, 1.0), (1, 9, 1.0)], epochs: vec![] };
        let u = Scene::new(odd).update(0, 0.0, &[[0.0; 3]], None);
        assert_eq!(entity(&u, "edges")["lines"][0]["points"], json!([]));
    }
}
