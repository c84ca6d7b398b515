//! The one place that builds and parses Zenoh key expressions.
//!
//! Every process names its publishers, subscribers and liveliness tokens through
//! this module, so the key space below is the whole contract (see `docs/wire.md`):
//!
//! | key                                   | topic                          |
//! |---------------------------------------|--------------------------------|
//! | `formation/<run>/agent/<i>/state`     | [`Topic::State`]`(i)`          |
//! | `formation/<run>/plant/states`        | [`Topic::States`]              |
//! | `formation/<run>/agent/<i>/control`   | [`Topic::Control`]`(i)`        |
//! | `formation/<run>/agents/<i>/controls` | [`Topic::Controls`]`(i)`       |
//! | `formation/<run>/leader/broadcast`    | [`Topic::Broadcast`]           |
//! | `formation/<run>/plant/status`        | [`Topic::Status`]              |
//! | `formation/<run>/alive/plant`         | [`Topic::Alive`]`(Plant)`      |
//! | `formation/<run>/alive/leader`        | [`Topic::Alive`]`(Leader)`     |
//! | `formation/<run>/alive/agent/<i>`     | [`Topic::Alive`]`(Agent(i))`   |
//! | `formation/<run>/setup/leader`        | [`Topic::Setup`]`(Leader)`     |
//! | `formation/<run>/setup/agent/<i>`     | [`Topic::Setup`]`(Agent(i))`   |
//! | `formation/<run>/agent/<i>/catchup`   | [`Topic::CatchUp`]`(Agent(i))` |
//! | `formation/<run>/leader/catchup`      | [`Topic::CatchUp`]`(Leader)`   |
//!
//! Agent ids `i` are 1-based and written in canonical decimal (no sign, no
//! leading zeros). Liveliness tokens live in their own `alive/` subtree, apart
//! from data keys, so a data wildcard such as [`all_states`] never matches them.
//!
//! Run ids are validated once, by [`RunId::new`]; every builder takes a
//! [`RunId`], so no unvalidated string can reach a key expression.

pub use formation_core::run_id::{RunId, RunIdError};

/// First chunk of every key of the project.
pub const ROOT: &str = "formation";

/// A process of a run, as named by its liveliness token (the protocol's own type).
pub use formation_core::protocol::Process;

/// What a key of a run carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Topic {
    /// `agent/<i>/state`: plant → agent i, its neighbours and the leader ([`formation_core::messages::AgentState`]).
    State(u32),
    /// `plant/states`: plant → agents and leader, every agent's state of a
    /// step in one message ([`formation_core::messages::StepStates`]).
    States,
    /// `agent/<i>/control`: agent i → plant ([`formation_core::messages::AgentControl`]).
    Control(u32),
    /// `agents/<i>/controls`: a process hosting agents i, i+1, … → plant,
    /// their controls of a step in one message
    /// ([`formation_core::messages::StepControls`]).
    Controls(u32),
    /// `leader/broadcast`: leader → agents ([`formation_core::messages::LeaderBroadcast`]).
    Broadcast,
    /// `plant/status`: plant → watchers ([`formation_core::messages::PlantStatus`]).
    Status,
    /// `alive/...`: liveliness token of a process (no payload).
    Alive(Process),
    /// `setup/leader`, `setup/agent/<i>`: the plant's queryable that hands a
    /// process its configuration (query [`formation_core::messages::JoinRequest`],
    /// reply [`formation_core::messages::SetupReply`]). Never `Plant`.
    Setup(Process),
    /// `agent/<i>/catchup`, `leader/catchup`: plant → a restarted process,
    /// the inputs it missed ([`formation_core::messages::CatchUp`]).
    CatchUp(Process),
}

impl Topic {
    /// The full key expression of this topic in `run`.
    ///
    /// Agent ids are 1-based; `0` is a caller bug (debug builds panic) and
    /// gives a key that [`parse`] rejects.
    pub fn key(&self, run: &RunId) -> String {
        self.key_in(run.as_str())
    }

    /// The key with `run` as its run chunk (a validated id, or `*`).
    fn key_in(&self, run: &str) -> String {
        match *self {
            Topic::State(i) => {
                debug_assert!(i >= 1, "agent ids are 1-based");
                format!("{ROOT}/{run}/agent/{i}/state")
            }
            Topic::Control(i) => {
                debug_assert!(i >= 1, "agent ids are 1-based");
                format!("{ROOT}/{run}/agent/{i}/control")
            }
            Topic::States => format!("{ROOT}/{run}/plant/states"),
            Topic::Controls(i) => {
                debug_assert!(i >= 1, "agent ids are 1-based");
                format!("{ROOT}/{run}/agents/{i}/controls")
            }
            Topic::Broadcast => format!("{ROOT}/{run}/leader/broadcast"),
            Topic::Status => format!("{ROOT}/{run}/plant/status"),
            Topic::Alive(Process::Plant) => format!("{ROOT}/{run}/alive/plant"),
            Topic::Alive(Process::Leader) => format!("{ROOT}/{run}/alive/leader"),
            Topic::Alive(Process::Agent(i)) => {
                debug_assert!(i >= 1, "agent ids are 1-based");
                format!("{ROOT}/{run}/alive/agent/{i}")
            }
            Topic::Setup(Process::Plant) => {
                debug_assert!(false, "the plant is not set up by anyone");
                format!("{ROOT}/{run}/setup/plant")
            }
            Topic::Setup(Process::Leader) => format!("{ROOT}/{run}/setup/leader"),
            Topic::Setup(Process::Agent(i)) => {
                debug_assert!(i >= 1, "agent ids are 1-based");
                format!("{ROOT}/{run}/setup/agent/{i}")
            }
            Topic::CatchUp(Process::Plant) => {
                debug_assert!(false, "the plant catches nobody up on itself");
                format!("{ROOT}/{run}/plant/catchup")
            }
            Topic::CatchUp(Process::Leader) => format!("{ROOT}/{run}/leader/catchup"),
            Topic::CatchUp(Process::Agent(i)) => format!("{ROOT}/{run}/agent/{i}/catchup"),
        }
    }

    /// The agent this topic belongs to, if any.
    pub fn agent(&self) -> Option<u32> {
        match *self {
            Topic::State(i) | Topic::Control(i) | Topic::Alive(Process::Agent(i)) | Topic::Setup(Process::Agent(i)) => {
                Some(i)
            }
            _ => None,
        }
    }
}

/// `formation/<run>/plant/event`: the plant's queryable for an operator's
/// live event (`formation event`; query [`formation_core::messages::EventRequest`],
/// reply [`formation_core::messages::EventReply`]).
pub fn plant_event(run: &RunId) -> String {
    format!("{ROOT}/{run}/plant/event")
}

/// `formation/<run>/bench/ping`: ping direction of `formation bench`'s round trip.
pub fn bench_ping(run: &RunId) -> String {
    format!("{ROOT}/{run}/bench/ping")
}

/// `formation/<run>/bench/pong`: pong direction of `formation bench`'s round trip.
pub fn bench_pong(run: &RunId) -> String {
    format!("{ROOT}/{run}/bench/pong")
}

/// `formation/<run>/alive/bench`: liveliness token of the bench's echo process.
pub fn bench_alive(run: &RunId) -> String {
    format!("{ROOT}/{run}/alive/bench")
}

/// `formation/<run>/setup/leader` or `formation/<run>/setup/agent/<i>`: where
/// `process` asks the plant for its configuration.
pub fn setup(run: &RunId, process: Process) -> String {
    Topic::Setup(process).key(run)
}

/// `formation/<run>/agent/<i>/catchup` or `formation/<run>/leader/catchup`.
pub fn catch_up(run: &RunId, process: Process) -> String {
    Topic::CatchUp(process).key(run)
}

/// `formation/<run>/setup/**`: the plant's setup queryable.
pub fn setup_all(run: &RunId) -> String {
    format!("{ROOT}/{run}/setup/**")
}

/// `formation/<run>/agent/<i>/state`.
pub fn agent_state(run: &RunId, agent: u32) -> String {
    Topic::State(agent).key(run)
}

/// `formation/<run>/plant/states`: every agent's state of a step, in one message.
pub fn step_states(run: &RunId) -> String {
    Topic::States.key(run)
}

/// `formation/<run>/agents/<first>/controls`: the controls of the process
/// whose first hosted agent is `first`.
pub fn step_controls(run: &RunId, first: u32) -> String {
    Topic::Controls(first).key(run)
}

/// `formation/<run>/agents/*/controls`: every multi-agent process's controls.
pub fn all_step_controls(run: &RunId) -> String {
    format!("{ROOT}/{run}/agents/*/controls")
}

/// `formation/<run>/agent/<i>/control`.
pub fn agent_control(run: &RunId, agent: u32) -> String {
    Topic::Control(agent).key(run)
}

/// `formation/<run>/leader/broadcast`.
pub fn leader_broadcast(run: &RunId) -> String {
    Topic::Broadcast.key(run)
}

/// `formation/<run>/plant/status`.
pub fn plant_status(run: &RunId) -> String {
    Topic::Status.key(run)
}

/// The liveliness token key of `process`: `formation/<run>/alive/{plant,leader,agent/<i>}`.
pub fn alive(run: &RunId, process: Process) -> String {
    Topic::Alive(process).key(run)
}

/// `formation/<run>/**`: every key of a run, data and liveliness.
pub fn run_all(run: &RunId) -> String {
    format!("{ROOT}/{run}/**")
}

/// `formation/<run>/agent/*/state`: the states of all agents.
pub fn all_states(run: &RunId) -> String {
    format!("{ROOT}/{run}/agent/*/state")
}

/// `formation/<run>/agent/*/control`: the controls of all agents.
pub fn all_controls(run: &RunId) -> String {
    format!("{ROOT}/{run}/agent/*/control")
}

/// `formation/<run>/alive/**`: every liveliness token of a run.
pub fn alive_all(run: &RunId) -> String {
    format!("{ROOT}/{run}/alive/**")
}

/// `formation/**`: every key of every run.
pub fn everything() -> String {
    format!("{ROOT}/**")
}

/// Key expressions over every run, for access-control rules (a router's ACL
/// is written before any run exists): the run chunk is `*`.
pub mod any_run {
    use super::{Process, Topic, ROOT};

    /// `formation/*/plant/event`: the plant's live-event queryable in every run.
    pub fn plant_event() -> String {
        format!("{ROOT}/*/plant/event")
    }

    /// `formation/*/…`: `topic`'s key in every run.
    pub fn key(topic: Topic) -> String {
        topic.key_in("*")
    }

    /// `formation/*/agent/*/state`: every agent's state.
    pub fn all_states() -> String {
        format!("{ROOT}/*/agent/*/state")
    }

    /// `formation/*/agent/*/control`: every agent's control.
    pub fn all_controls() -> String {
        format!("{ROOT}/*/agent/*/control")
    }

    /// `formation/*/agents/*/controls`: every multi-agent process's controls.
    pub fn all_step_controls() -> String {
        format!("{ROOT}/*/agents/*/controls")
    }

    /// `formation/*/agent/*/catchup`: every agent's catch-up.
    pub fn all_agent_catch_ups() -> String {
        format!("{ROOT}/*/agent/*/catchup")
    }

    /// `formation/*/setup/**`: the plant's setup queryable.
    pub fn setup_all() -> String {
        format!("{ROOT}/*/setup/**")
    }

    /// `formation/*/alive/**`: every liveliness token.
    pub fn alive_all() -> String {
        format!("{ROOT}/*/alive/**")
    }

    /// The liveliness token of `process` in every run.
    pub fn alive(process: Process) -> String {
        key(Topic::Alive(process))
    }
}

/// Parses a concrete key (no wildcards) into its run and topic.
///
/// Returns `None` for any key this module would not build: foreign roots,
/// invalid run ids, unknown paths, wildcards, agent ids that are zero, signed,
/// zero-padded or out of `u32` range.
pub fn parse(key: &str) -> Option<(RunId, Topic)> {
    let mut chunks = key.split('/');
    if chunks.next()? != ROOT {
        return None;
    }
    let run = RunId::new(chunks.next()?).ok()?;
    Some((run, topic_of(chunks)?))
}

/// [`parse`] for a key that must be of run `run`: its topic, without
/// allocating (a subscriber's callback, for every message it gets). `None`
/// for a key of another run or one [`parse`] rejects.
pub fn parse_in(key: &str, run: &RunId) -> Option<Topic> {
    let mut chunks = key.split('/');
    if chunks.next()? != ROOT || chunks.next()? != run.as_str() {
        return None;
    }
    topic_of(chunks)
}

/// The topic of a key's chunks after `formation/<run>/`.
fn topic_of<'a>(chunks: impl Iterator<Item = &'a str>) -> Option<Topic> {
    // No key of ours has more than three chunks there.
    let mut rest = [""; 3];
    let mut n = 0;
    for chunk in chunks {
        *rest.get_mut(n)? = chunk;
        n += 1;
    }
    let topic = match &rest[..n] {
        ["agent", i, "state"] => Topic::State(parse_agent(i)?),
        ["agent", i, "control"] => Topic::Control(parse_agent(i)?),
        ["leader", "broadcast"] => Topic::Broadcast,
        ["plant", "status"] => Topic::Status,
        ["plant", "states"] => Topic::States,
        ["agents", i, "controls"] => Topic::Controls(parse_agent(i)?),
        ["alive", "plant"] => Topic::Alive(Process::Plant),
        ["alive", "leader"] => Topic::Alive(Process::Leader),
        ["alive", "agent", i] => Topic::Alive(Process::Agent(parse_agent(i)?)),
        ["setup", "leader"] => Topic::Setup(Process::Leader),
        ["leader", "catchup"] => Topic::CatchUp(Process::Leader),
        ["agent", i, "catchup"] => Topic::CatchUp(Process::Agent(parse_agent(i)?)),
        ["setup", "agent", i] => Topic::Setup(Process::Agent(parse_agent(i)?)),
        _ => return None,
    };
    Some(topic)
}

/// `key` moved to run `run`: the same topic under `formation/<run>/…`
/// (`formation replay --run`). `None` for a key [`parse`] rejects.
pub fn with_run(key: &str, run: &RunId) -> Option<String> {
    parse(key).map(|(_, topic)| topic.key(run))
}

/// Canonical 1-based decimal: digits only, no leading zero, fits u32, not 0.
fn parse_agent(s: &str) -> Option<u32> {
    if s.is_empty() || s.starts_with('0') || !s.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    s.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run() -> RunId {
        RunId::new("run-1_a.b").unwrap()
    }

    fn all_topics() -> Vec<Topic> {
        let mut v = vec![
            Topic::States,
            Topic::Broadcast,
            Topic::Status,
            Topic::Alive(Process::Plant),
            Topic::Alive(Process::Leader),
            Topic::Setup(Process::Leader),
            Topic::CatchUp(Process::Leader),
        ];
        for i in [1, 2, 9, 10, 123, u32::MAX] {
            v.push(Topic::State(i));
            v.push(Topic::Control(i));
            v.push(Topic::Controls(i));
            v.push(Topic::Alive(Process::Agent(i)));
            v.push(Topic::Setup(Process::Agent(i)));
            v.push(Topic::CatchUp(Process::Agent(i)));
        }
        v
    }

    #[test]
    fn any_run_patterns_match_every_run_and_only_their_topic() {
        use zenoh::key_expr::KeyExpr;
        let matches =
            |pattern: &str, key: &str| KeyExpr::try_from(pattern).unwrap().intersects(&KeyExpr::try_from(key).unwrap());
        let r = RunId::new("paper").unwrap();
        assert_eq!(any_run::key(Topic::Control(3)), "formation/*/agent/3/control");
        assert!(matches(&any_run::key(Topic::Control(3)), &agent_control(&r, 3)));
        assert!(!matches(&any_run::key(Topic::Control(3)), &agent_control(&r, 2)));
        assert!(matches(&any_run::all_states(), &agent_state(&r, 7)));
        assert!(!matches(&any_run::all_states(), &agent_control(&r, 7)));
        assert!(matches(&any_run::all_controls(), &agent_control(&r, 7)));
        assert!(matches(&any_run::all_agent_catch_ups(), &catch_up(&r, Process::Agent(2))));
        assert!(!matches(&any_run::all_agent_catch_ups(), &catch_up(&r, Process::Leader)));
        assert!(matches(&any_run::setup_all(), &setup(&r, Process::Agent(4))));
        assert!(matches(&any_run::alive_all(), &alive(&r, Process::Plant)));
        assert!(!matches(&any_run::alive(Process::Agent(1)), &alive(&r, Process::Agent(2))));
        for t in all_topics() {
            if !matches!(t, Topic::Setup(Process::Plant) | Topic::CatchUp(Process::Plant)) {
                assert!(matches(&any_run::key(t), &t.key(&r)), "{t:?}");
            }
        }
    }

    #[test]
    fn exact_keys() {
        let r = RunId::new("r7").unwrap();
        assert_eq!(agent_state(&r, 3), "formation/r7/agent/3/state");
        assert_eq!(agent_control(&r, 3), "formation/r7/agent/3/control");
        assert_eq!(leader_broadcast(&r), "formation/r7/leader/broadcast");
        assert_eq!(plant_status(&r), "formation/r7/plant/status");
        assert_eq!(alive(&r, Process::Plant), "formation/r7/alive/plant");
        assert_eq!(alive(&r, Process::Leader), "formation/r7/alive/leader");
        assert_eq!(alive(&r, Process::Agent(12)), "formation/r7/alive/agent/12");
        assert_eq!(run_all(&r), "formation/r7/**");
        assert_eq!(all_states(&r), "formation/r7/agent/*/state");
        assert_eq!(all_controls(&r), "formation/r7/agent/*/control");
        assert_eq!(alive_all(&r), "formation/r7/alive/**");
        assert_eq!(everything(), "formation/**");
    }

    #[test]
    fn round_trip_every_key() {
        let r = run();
        for topic in all_topics() {
            let key = topic.key(&r);
            assert_eq!(parse(&key), Some((r.clone(), topic)), "{key}");
        }
    }

    #[test]
    fn keys_are_valid_zenoh_key_expressions() {
        let r = run();
        let mut keys: Vec<String> = all_topics().iter().map(|t| t.key(&r)).collect();
        keys.extend([run_all(&r), all_states(&r), all_controls(&r), alive_all(&r), everything()]);
        for key in keys {
            let ke = zenoh::key_expr::KeyExpr::try_from(key.clone()).unwrap_or_else(|e| panic!("{key}: {e}"));
            // Already canonical: Zenoh would not rewrite it.
            assert_eq!(ke.as_str(), key);
        }
    }

    #[test]
    fn wildcards_match_what_they_should() {
        use zenoh::key_expr::KeyExpr;
        let r = run();
        let ke = |s: String| KeyExpr::try_from(s).unwrap();
        let states = ke(all_states(&r));
        let controls = ke(all_controls(&r));
        let alive_ke = ke(alive_all(&r));
        let all = ke(run_all(&r));
        let every = ke(everything());
        for topic in all_topics() {
            let key = ke(topic.key(&r));
            assert_eq!(states.intersects(&key), matches!(topic, Topic::State(_)));
            assert_eq!(controls.intersects(&key), matches!(topic, Topic::Control(_)));
            assert_eq!(alive_ke.intersects(&key), matches!(topic, Topic::Alive(_)));
            assert!(all.includes(&key));
            assert!(every.includes(&key));
        }
        let other = RunId::new("other").unwrap();
        assert!(!all.intersects(&ke(agent_state(&other, 1))));
        // `parse_in`: the topic of a key of that run, nothing for another run's.
        for key in [agent_state(&other, 1), step_states(&other), alive(&other, Process::Leader)] {
            let (_, topic) = parse(&key).unwrap();
            assert_eq!(parse_in(&key, &other), Some(topic), "{key}");
            assert_eq!(parse_in(&key, &RunId::new("othe").unwrap()), None, "{key}");
        }
    }

    #[test]
    fn parse_foreign_keys_is_none() {
        for key in [
            "",
            "formation",
            "formation/",
            "formation/r",
            "formation/r/",
            "formation/**",
            "formation/r/**",
            "formation/r/agent/*/state",
            "formation/r/agent/1",
            "formation/r/agent/0/state",
            "formation/r/agent/01/state",
            "formation/r/agent/+1/state",
            "formation/r/agent/-1/state",
            "formation/r/agent/4294967296/state",
            "formation/r/agent/1/state/extra",
            "formation/r/agent/1/velocity",
            "formation/r/leader",
            "formation/r/leader/status",
            "formation/r/plant/broadcast",
            "formation/r/alive",
            "formation/r/alive/agent",
            "formation/r/alive/agent/0",
            "formation/r/alive/agent/1/x",
            "formation/r/alive/router",
            "formation/@r/plant/status",
            "formation/a b/plant/status",
            "formation//plant/status",
            "Formation/r/plant/status",
            "other/r/plant/status",
            "/formation/r/plant/status",
            "formation/r/plant/status/",
            "@/session/xyz",
            "demo/example/zenoh-rs-pub",
        ] {
            assert_eq!(parse(key), None, "{key:?}");
            assert_eq!(parse_in(key, &RunId::new("r").unwrap()), None, "{key:?}");
        }
    }

    #[test]
    fn with_run_moves_every_key_and_only_formation_keys() {
        let (from, to) = (run(), RunId::new("replayed-2").unwrap());
        for topic in all_topics() {
            assert_eq!(with_run(&topic.key(&from), &to), Some(topic.key(&to)), "{topic:?}");
            assert_eq!(with_run(&topic.key(&from), &from), Some(topic.key(&from)));
        }
        assert_eq!(with_run("formation/a/agent/3/state", &to).as_deref(), Some("formation/replayed-2/agent/3/state"));
        // The run id is a whole chunk: a key whose run merely contains the old id moves whole too.
        assert_eq!(
            with_run("formation/aa/leader/broadcast", &to).as_deref(),
            Some("formation/replayed-2/leader/broadcast")
        );
        for bad in ["formation/r/**", "other/r/plant/status", "formation/r/agent/0/state", "formation/r/bench/ping"] {
            assert_eq!(with_run(bad, &to), None, "{bad}");
        }
    }

    #[test]
    fn process_display() {
        assert_eq!(Process::Plant.to_string(), "plant");
        assert_eq!(Process::Leader.to_string(), "leader");
        assert_eq!(Process::Agent(3).to_string(), "agent 3");
    }

    #[test]
    fn topic_agent() {
        assert_eq!(Topic::State(2).agent(), Some(2));
        assert_eq!(Topic::Control(5).agent(), Some(5));
        assert_eq!(Topic::Alive(Process::Agent(7)).agent(), Some(7));
        assert_eq!(Topic::Alive(Process::Plant).agent(), None);
        assert_eq!(Topic::Broadcast.agent(), None);
        assert_eq!(Topic::Status.agent(), None);
    }
}
