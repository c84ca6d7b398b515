//! The lockstep step protocol, as three pure state machines: one for the
//! plant, one for the leader, one for an agent.
//!
//! Sans-IO, after `quinn-proto` and `rustls`: a machine never reads a clock,
//! a socket or a file. Its driver feeds it what arrived (`handle_*`, each
//! returning a [`Verdict`]), the passing of time (`handle_timeout(now)`,
//! with `now` any monotonic [`Duration`] the driver chooses), and then
//! polls it for what to send (`poll`). The two drivers are the in-process
//! [`crate::engine::Engine`] (zero latency, no deadlines) and the Zenoh
//! runtime (`formation-runtime`'s `node.rs`: decode, publish, liveliness,
//! the wall clock). Both therefore run the same schedule, the same neighbour
//! routing and the same verdict ladder, written once, here.
//!
//! The protocol (docs/wire.md):
//! * **startup**: the plant waits until the leader and every agent are
//!   present; the leader joins (declares itself present) only once the plant
//!   and every agent are, so its first broadcast reaches everyone; an agent
//!   is present as soon as it listens.
//! * **step k**: plant → every agent's state k; leader (which takes its
//!   tracking agent's state) → broadcast k; agent i, once it has its own, its
//!   neighbours' and the leader's step-k inputs → control k; the plant, once
//!   it has all N controls and the broadcast of step k, records step k and
//!   integrates to k + 1, unless k = K.
//! * every other message gets a verdict that says why it was not used, and
//!   is counted in [`DropCounters`]; a peer that leaves, or silence past a
//!   deadline, is a [`Failure`].

mod agent;
mod leader;
mod plant;
mod slot;

pub use agent::{AgentMachine, AgentOutput, Taken, TakenBroadcast};
pub use leader::{LeaderMachine, LeaderOutput};
pub use plant::{JoinVerdict, PlantMachine, PlantOutput, RealtimeCounts, StepError, HISTORY, REALTIME_SETTLE};

/// How often (in steps) a restartable agent writes its checkpoint.
pub const CHECKPOINT_EVERY: u64 = 250;

use crate::messages::{Phase, PlantStatus};
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;
use std::fmt;
use std::time::Duration;

/// A process of a run: who sends what, and whose presence counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Process {
    /// The plant (simulated dynamics, startup barrier, results).
    Plant,
    /// The leader (target generator).
    Leader,
    /// Agent `i` (1-based).
    Agent(u32),
}

impl fmt::Display for Process {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Process::Plant => f.write_str("plant"),
            Process::Leader => f.write_str("leader"),
            Process::Agent(i) => write!(f, "agent {i}"),
        }
    }
}

/// Comma-separated names, e.g. "leader, agent 3".
pub fn names<'a>(set: impl IntoIterator<Item = &'a Process>) -> String {
    set.into_iter().map(|p| p.to_string()).collect::<Vec<_>>().join(", ")
}

/// The leader and agents `1..=agents`: the processes the plant waits for.
pub fn peers_of_plant(agents: u32) -> BTreeSet<Process> {
    let mut set: BTreeSet<Process> = (1..=agents).map(Process::Agent).collect();
    set.insert(Process::Leader);
    set
}

/// What became of one inbound message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Used: it was the input the machine waited for.
    Accepted,
    /// A repeat of a message already accepted for this step and sender.
    Duplicate,
    /// A second, *different* message for the same step and sender: two
    /// publishers on one key. The first one was used.
    Conflicting,
    /// For another step than the one being assembled.
    WrongStep {
        /// The message's step.
        got: u64,
        /// The step the machine assembles.
        want: u64,
    },
    /// Arrived before the machine started stepping (nothing is due yet).
    Early,
    /// The id inside the message disagrees with the key it came on.
    MismatchedId {
        /// The agent id of the key.
        key: u32,
        /// The agent id in the payload.
        got: u32,
    },
    /// On a key of the run this machine takes no input from (a sender the
    /// run does not have, say agent 99, or a non-neighbour's state).
    WrongSender,
    /// Did not decode, had the wrong encoding, or vectors of the wrong dimension.
    Malformed,
    /// From a session that is not the process of its key (the sender's
    /// identity travels with every message; the plant learns each process's
    /// at its join). Never used, whatever it says.
    Impostor,
    /// Real-time mode: not newer than the message of its sender already held
    /// (overtaken by a later one, or late). A real link does this, so it is
    /// not a forgery.
    Stale,
    /// Kept for later, not decided yet: a broadcast from a session the
    /// plant has not named the leader's (decided at the plant's next
    /// batch), or a resumed agent's live input before its catch-up.
    Held,
}

impl Verdict {
    /// The message was used.
    pub fn accepted(&self) -> bool {
        matches!(self, Verdict::Accepted)
    }

    /// A well-formed message that no genuine process of a lockstep run
    /// sends: a forgery, which makes the run's integrity "compromised". (A
    /// genuine message always arrives for the step its receiver assembles,
    /// by causality; duplicates and undecodable bytes cannot change a run.)
    pub fn compromising(&self) -> bool {
        matches!(
            self,
            Verdict::Conflicting
                | Verdict::WrongStep { .. }
                | Verdict::Early
                | Verdict::MismatchedId { .. }
                | Verdict::WrongSender
                | Verdict::Impostor
        )
    }
}

impl fmt::Display for Verdict {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Verdict::Accepted => f.write_str("accepted"),
            Verdict::Duplicate => f.write_str("duplicate message for this step"),
            Verdict::Conflicting => {
                f.write_str("a second, different message for this step: two publishers on one key; the first was used")
            }
            Verdict::WrongStep { got, want } => write!(f, "message for step {got}, want {want}"),
            Verdict::Early => f.write_str("message before the run started"),
            Verdict::MismatchedId { key, got } => write!(f, "payload of agent {got} on agent {key}'s key"),
            Verdict::WrongSender => f.write_str("message from a sender this process takes no input from"),
            Verdict::Malformed => f.write_str("malformed message"),
            Verdict::Impostor => f.write_str("message from a session that is not this key's process (an impostor)"),
            Verdict::Stale => f.write_str("not newer than the message already held (real-time: late or overtaken)"),
            Verdict::Held => f.write_str("held until the plant vouches for its sender, or until the catch-up"),
        }
    }
}

/// Counts of messages that were not used, by verdict (`summary.json`'s
/// `dropped_messages`).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(default)]
pub struct DropCounters {
    /// Payloads that did not decode, or whose encoding or dimension was wrong.
    pub malformed: u64,
    /// Messages for a step other than the one being assembled (also any
    /// before the first step).
    pub wrong_step: u64,
    /// A second message for the same step and sender.
    pub duplicate: u64,
    /// Messages whose id field disagrees with their key.
    pub mismatched_id: u64,
    /// Data messages dropped because the process's inbox was full (a flood;
    /// liveliness events are never dropped); a genuine message lost this way
    /// makes the run fail on its step timeout instead of hanging.
    pub inbox_overflow: u64,
    /// A second, *different* message for the same step and sender: two
    /// publishers on one key (say a rogue tool). The first was used, so a
    /// non-zero count means the run's inputs were ambiguous.
    pub conflicting: u64,
    /// Messages on a key of the run that the process takes no input from.
    pub wrong_sender: u64,
    /// Messages from a session that is not the process of their key.
    pub impostor: u64,
    /// Real-time mode: messages not newer than the one of their sender
    /// already held (late or overtaken on the link; not a forgery).
    pub stale: u64,
}

impl DropCounters {
    /// Total dropped.
    pub fn total(&self) -> u64 {
        self.malformed
            + self.wrong_step
            + self.duplicate
            + self.mismatched_id
            + self.inbox_overflow
            + self.conflicting
            + self.wrong_sender
            + self.impostor
            + self.stale
    }

    /// Messages that only a forger sends (see [`Verdict::compromising`]).
    pub fn compromising(&self) -> u64 {
        self.conflicting + self.wrong_step + self.mismatched_id + self.wrong_sender + self.impostor
    }

    /// Adds `other`'s counts to these (a process hosting several agents).
    pub fn add(&mut self, other: &DropCounters) {
        let DropCounters {
            malformed,
            wrong_step,
            duplicate,
            mismatched_id,
            inbox_overflow,
            conflicting,
            wrong_sender,
            impostor,
            stale,
        } = other;
        self.malformed += malformed;
        self.wrong_step += wrong_step;
        self.duplicate += duplicate;
        self.mismatched_id += mismatched_id;
        self.inbox_overflow += inbox_overflow;
        self.conflicting += conflicting;
        self.wrong_sender += wrong_sender;
        self.impostor += impostor;
        self.stale += stale;
    }

    /// Counts `verdict` (an accepted message counts nowhere).
    pub fn count(&mut self, verdict: Verdict) {
        match verdict {
            Verdict::Accepted => {}
            Verdict::Duplicate => self.duplicate += 1,
            Verdict::Conflicting => self.conflicting += 1,
            Verdict::WrongStep { .. } | Verdict::Early => self.wrong_step += 1,
            Verdict::MismatchedId { .. } => self.mismatched_id += 1,
            Verdict::WrongSender => self.wrong_sender += 1,
            Verdict::Malformed => self.malformed += 1,
            Verdict::Impostor => self.impostor += 1,
            Verdict::Stale => self.stale += 1,
            Verdict::Held => {}
        }
    }
}

/// The deadlines of a machine driven in real time (none in the engine).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Timeouts {
    /// How long the startup barrier waits for the other processes.
    pub startup: Duration,
    /// How long the plant waits for one step's controls and broadcast; the
    /// leader and agents give up on a silent plant after twice this.
    pub step: Duration,
}

impl Timeouts {
    /// How long a leader or agent waits for the plant's next input: through
    /// the plant's startup barrier before step 0, then twice the plant's own
    /// step timeout (the plant gives up on a silent process after one and
    /// leaves, which its presence going away reports much sooner).
    pub fn plant_silence(&self, step: u64) -> Duration {
        if step == 0 {
            self.startup + self.step
        } else {
            self.step * 2
        }
    }
}

/// Why a machine stopped the run.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Failure {
    /// The startup barrier timed out.
    #[error("startup: no sign of {} after {waited:?}", names(missing))]
    Startup {
        /// The processes still missing.
        missing: Vec<Process>,
        /// How long we waited.
        waited: Duration,
    },
    /// A process of the run went away.
    #[error("{process} went away at step {step}")]
    ProcessDied {
        /// Which.
        process: Process,
        /// The step being assembled.
        step: u64,
    },
    /// An agent's process died under `--on-loss continue`, and the formation
    /// cannot go on without it (too few agents left, no rigid repair).
    #[error("{process} went away at step {step}, and the run cannot go on without it: {reason}")]
    CannotContinue {
        /// Which.
        process: Process,
        /// The step being assembled.
        step: u64,
        /// Why the removal fails (the scenario check's message).
        reason: String,
    },
    /// Processes stayed silent past the plant's step timeout.
    #[error("step {step}: no message from {} within {waited:?}", names(missing))]
    StepTimeout {
        /// The silent processes (the leader alone when its broadcast is
        /// missing: agents wait for it).
        missing: Vec<Process>,
        /// The step.
        step: u64,
        /// The timeout.
        waited: Duration,
    },
    /// Processes left the running run and did not come back in time.
    #[error("{} went away at step {step} and did not come back within {waited:?}", names(missing))]
    NoRejoin {
        /// The processes that left.
        missing: Vec<Process>,
        /// The step held for them.
        step: u64,
        /// The rejoin timeout.
        waited: Duration,
    },
    /// A leader or agent heard nothing from the plant for too long (a frozen
    /// plant keeps its presence until the transport's lease runs out).
    #[error("no input from the plant for step {step} within {waited:?}")]
    PlantSilent {
        /// The step waited for.
        step: u64,
        /// How long.
        waited: Duration,
    },
}

/// What every machine keeps besides its own state: its counters, its
/// timeouts and its one deadline.
#[derive(Debug, Clone, Default)]
pub struct Ledger {
    counters: DropCounters,
    timeouts: Option<Timeouts>,
    deadline: Deadline,
    /// The session expected on each process's keys, once known.
    senders: std::collections::BTreeMap<Process, String>,
}

impl Ledger {
    fn new(timeouts: Option<Timeouts>) -> Self {
        Self { timeouts, ..Self::default() }
    }

    /// `Err(Impostor)` when `from`'s session is known and `sender` is not it.
    #[inline]
    fn check_sender(&self, from: Process, sender: Option<&str>) -> Result<(), Verdict> {
        match self.senders.get(&from) {
            Some(want) if sender != Some(want.as_str()) => Err(Verdict::Impostor),
            _ => Ok(()),
        }
    }
}

/// The surface every machine shares with its driver.
pub trait Machine {
    /// The machine's ledger (counters and deadline).
    fn ledger(&self) -> &Ledger;
    /// Mutable ledger.
    fn ledger_mut(&mut self) -> &mut Ledger;

    /// Messages not used so far, by verdict.
    fn counters(&self) -> &DropCounters {
        &self.ledger().counters
    }

    /// Mutable counters, for what only the driver sees (its inbox overflow).
    fn counters_mut(&mut self) -> &mut DropCounters {
        &mut self.ledger_mut().counters
    }

    /// A message only the plant may send (a catch-up) came from `sender`:
    /// accepted from the plant's session, counted as an impostor's from any
    /// other (what the driver applies only when accepted).
    fn handle_from_plant(&mut self, sender: Option<&str>) -> Verdict {
        match self.ledger().check_sender(Process::Plant, sender) {
            Ok(()) => Verdict::Accepted,
            Err(v) => {
                self.counters_mut().count(v);
                v
            }
        }
    }

    /// A payload that did not decode arrived.
    fn handle_malformed(&mut self) -> Verdict {
        self.counters_mut().count(Verdict::Malformed);
        Verdict::Malformed
    }

    /// From now on, messages on `process`'s keys must come from session
    /// `sender` (its Zenoh id); others are impostors.
    fn expect_sender(&mut self, process: Process, sender: &str) {
        self.ledger_mut().senders.insert(process, sender.to_string());
    }

    /// The session this machine takes `process`'s messages from, if it knows one.
    fn sender_of(&self, process: Process) -> Option<&str> {
        self.ledger().senders.get(&process).map(String::as_str)
    }

    /// When the machine's `handle_timeout` is next due (`None`: no deadline).
    fn poll_timeout(&self) -> Option<Duration> {
        self.ledger().deadline.at
    }
}

/// A machine that follows the plant (the leader's and an agent's): the
/// plant's status can end its run.
pub trait FollowsPlant: Machine {
    /// The plant announced that the run is over.
    fn handle_plant_done(&mut self);

    /// The plant's status arrived from `sender`: from the plant's session,
    /// a `Done` phase ends the run for this machine
    /// ([`FollowsPlant::handle_plant_done`]); from any other session it is
    /// an impostor's, counted and not used.
    fn handle_status(&mut self, sender: Option<&str>, status: &PlantStatus) -> Verdict {
        let v = self.handle_from_plant(sender);
        if v.accepted() && status.phase == Phase::Done {
            self.handle_plant_done();
        }
        v
    }
}

/// A deadline that only progress moves: `None` when the machine has no
/// timeouts (the engine).
#[derive(Debug, Clone, Copy, Default)]
struct Deadline {
    at: Option<Duration>,
    waited: Duration,
}

impl Deadline {
    fn set(&mut self, now: Duration, wait: Option<Duration>) {
        if let Some(w) = wait {
            self.at = Some(now.saturating_add(w));
            self.waited = w;
        }
    }

    fn clear(&mut self) {
        self.at = None;
    }

    fn passed(&self, now: Duration) -> bool {
        self.at.is_some_and(|at| now >= at)
    }
}

#[cfg(test)]
mod tests;
