//! The one place that encodes and decodes payloads.
//!
//! Payloads are bincode 2.0.1 (serde API) with [`bincode::config::legacy`]:
//! little-endian, fixed-width integers, `u64` length prefix before every
//! `Vec`, `u32` variant index for enums, `f64` as its IEEE-754 bits. The byte
//! layout of every message is written out in `docs/wire.md`, so any language
//! can decode it with its standard library, and bincode can be replaced
//! without changing the wire. No other module names `bincode`.
//!
//! Each message type travels with a Zenoh encoding string
//! `formation/<Type>;v<N>` ([`WireMessage::ENCODING`]); `N` is bumped whenever
//! the layout of `<Type>` changes. Zenoh carries such a custom string
//! verbatim, and `sample.encoding().to_string()` gives it back unchanged.
//!
//! [`decode`] rejects truncated payloads, trailing bytes, unknown enum tags and
//! payloads over [`MAX_PAYLOAD`] bytes, and never allocates much more than the
//! payload itself for a forged length prefix. It does *not* check vector
//! dimensions or that the agent id in a payload matches its key: callers do.

use formation_core::messages::{
    AgentCheckpoint, AgentControl, AgentState, CatchUp, EventReply, EventRequest, JoinRequest, LeaderBroadcast,
    PlantStatus, SetupReply, StepControls, StepStates,
};
use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::keys::Topic;

/// Largest payload [`decode`] accepts, in bytes (1 MiB).
pub const MAX_PAYLOAD: usize = 1 << 20;

/// Encoding string of [`AgentState`].
pub const AGENT_STATE_ENCODING: &str = "formation/AgentState;v1";
/// Encoding string of [`StepStates`] (every agent's state of one step, in one message).
pub const STEP_STATES_ENCODING: &str = "formation/StepStates;v2";
/// Encoding string of [`StepControls`] (the controls of the agents one process hosts, in one message).
pub const STEP_CONTROLS_ENCODING: &str = "formation/StepControls;v2";
/// Encoding string of [`AgentControl`].
pub const AGENT_CONTROL_ENCODING: &str = "formation/AgentControl;v2";
/// Encoding string of [`LeaderBroadcast`].
pub const LEADER_BROADCAST_ENCODING: &str = "formation/LeaderBroadcast;v1";
/// Encoding string of [`PlantStatus`].
pub const PLANT_STATUS_ENCODING: &str = "formation/PlantStatus;v1";
/// Encoding string of [`JoinRequest`] (a setup query's payload).
pub const JOIN_REQUEST_ENCODING: &str = "formation/JoinRequest;v1";
/// Encoding string of [`SetupReply`] (the plant's answer to a setup query).
pub const SETUP_REPLY_ENCODING: &str = "formation/SetupReply;v6";
/// Encoding string of [`CatchUp`] (the plant → a restarted process).
pub const CATCH_UP_ENCODING: &str = "formation/CatchUp;v1";
/// Encoding string of [`AgentCheckpoint`] (an agent's checkpoint file; also its first bytes' meaning).
pub const AGENT_CHECKPOINT_ENCODING: &str = "formation/AgentCheckpoint;v3";

/// Configuration for encoding: legacy layout (see the module docs).
const ENCODE_CONFIG: bincode::config::Configuration<
    bincode::config::LittleEndian,
    bincode::config::Fixint,
    bincode::config::NoLimit,
> = bincode::config::legacy();

/// Configuration for decoding: the same layout, with a byte limit.
const DECODE_CONFIG: bincode::config::Configuration<
    bincode::config::LittleEndian,
    bincode::config::Fixint,
    bincode::config::Limit<MAX_PAYLOAD>,
> = bincode::config::legacy().with_limit::<MAX_PAYLOAD>();

/// A message type that travels on the wire.
pub trait WireMessage: Serialize + DeserializeOwned {
    /// Zenoh encoding string, `formation/<Type>;v<N>`.
    const ENCODING: &'static str;
    /// Type name, as in the encoding string and the `"type"` field of
    /// [`decode_to_json`].
    const TYPE_NAME: &'static str;
}

impl WireMessage for AgentState {
    const ENCODING: &'static str = AGENT_STATE_ENCODING;
    const TYPE_NAME: &'static str = "AgentState";
}

impl WireMessage for StepStates {
    const ENCODING: &'static str = STEP_STATES_ENCODING;
    const TYPE_NAME: &'static str = "StepStates";
}

impl WireMessage for StepControls {
    const ENCODING: &'static str = STEP_CONTROLS_ENCODING;
    const TYPE_NAME: &'static str = "StepControls";
}

impl WireMessage for AgentControl {
    const ENCODING: &'static str = AGENT_CONTROL_ENCODING;
    const TYPE_NAME: &'static str = "AgentControl";
}

impl WireMessage for LeaderBroadcast {
    const ENCODING: &'static str = LEADER_BROADCAST_ENCODING;
    const TYPE_NAME: &'static str = "LeaderBroadcast";
}

impl WireMessage for PlantStatus {
    const ENCODING: &'static str = PLANT_STATUS_ENCODING;
    const TYPE_NAME: &'static str = "PlantStatus";
}

impl WireMessage for JoinRequest {
    const ENCODING: &'static str = JOIN_REQUEST_ENCODING;
    const TYPE_NAME: &'static str = "JoinRequest";
}

impl WireMessage for SetupReply {
    const ENCODING: &'static str = SETUP_REPLY_ENCODING;
    const TYPE_NAME: &'static str = "SetupReply";
}

impl WireMessage for CatchUp {
    const ENCODING: &'static str = CATCH_UP_ENCODING;
    const TYPE_NAME: &'static str = "CatchUp";
}

impl WireMessage for AgentCheckpoint {
    const ENCODING: &'static str = AGENT_CHECKPOINT_ENCODING;
    const TYPE_NAME: &'static str = "AgentCheckpoint";
}

/// Encoding string of [`EventRequest`] (`formation event`'s query payload).
pub const EVENT_REQUEST_ENCODING: &str = "formation/EventRequest;v1";
/// Encoding string of [`EventReply`] (the plant's answer to it).
pub const EVENT_REPLY_ENCODING: &str = "formation/EventReply;v1";

impl WireMessage for EventRequest {
    const ENCODING: &'static str = EVENT_REQUEST_ENCODING;
    const TYPE_NAME: &'static str = "EventRequest";
}

impl WireMessage for EventReply {
    const ENCODING: &'static str = EVENT_REPLY_ENCODING;
    const TYPE_NAME: &'static str = "EventReply";
}

/// Why a payload could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CodecError {
    /// The payload is longer than [`MAX_PAYLOAD`].
    #[error("{type_name}: payload of {len} bytes exceeds the limit of {limit} bytes")]
    TooLarge {
        /// Expected message type.
        type_name: &'static str,
        /// Payload length.
        len: usize,
        /// The limit, [`MAX_PAYLOAD`].
        limit: usize,
    },
    /// The payload ended before the message did (includes forged length prefixes).
    #[error("{type_name}: payload truncated ({len} bytes)")]
    Truncated {
        /// Expected message type.
        type_name: &'static str,
        /// Payload length.
        len: usize,
    },
    /// A whole message was decoded but bytes remain.
    #[error("{type_name}: {trailing} trailing byte(s) after a {used}-byte message")]
    TrailingBytes {
        /// Expected message type.
        type_name: &'static str,
        /// Bytes the message used.
        used: usize,
        /// Bytes left over.
        trailing: usize,
    },
    /// Anything else bincode rejects, e.g. an unknown enum tag.
    #[error("{type_name}: malformed payload: {reason}")]
    Malformed {
        /// Expected message type.
        type_name: &'static str,
        /// Decoder's description.
        reason: String,
    },
    /// The sample's encoding string is not the expected one.
    #[error("expected encoding {expected:?}, got {got:?}")]
    WrongEncoding {
        /// The encoding of the expected type.
        expected: &'static str,
        /// The encoding the sample carried.
        got: String,
    },
}

/// Encodes `msg` in the wire layout.
pub fn encode<M: WireMessage>(msg: &M) -> Vec<u8> {
    // The serde API only fails for sequences of unknown length or maps, which
    // our message types do not contain; and there is no encode limit.
    bincode::serde::encode_to_vec(msg, ENCODE_CONFIG)
        .expect("wire messages always encode (fixed structs of ints, floats, Vec<f64>, enums)")
}

/// The bytes of `StepStates { step, leader, states, reschedule }` without
/// copying the states (the plant's batch, every step).
pub fn encode_step_states(
    step: u64,
    leader: &str,
    states: &[AgentState],
    reschedule: Option<&formation_core::messages::Reschedule>,
) -> Vec<u8> {
    #[derive(Serialize)]
    struct Borrowed<'a> {
        step: u64,
        leader: &'a str,
        states: &'a [AgentState],
        reschedule: Option<&'a formation_core::messages::Reschedule>,
    }
    bincode::serde::encode_to_vec(Borrowed { step, leader, states, reschedule }, ENCODE_CONFIG)
        .expect("wire messages always encode (fixed structs of ints, floats, Vec<f64>, enums)")
}

/// Decodes one `M` that must fill `bytes` exactly.
pub fn decode<M: WireMessage>(bytes: &[u8]) -> Result<M, CodecError> {
    let type_name = M::TYPE_NAME;
    if bytes.len() > MAX_PAYLOAD {
        return Err(CodecError::TooLarge { type_name, len: bytes.len(), limit: MAX_PAYLOAD });
    }
    // A forged `Vec` length does not make this allocate: bincode's serde path
    // reads elements one by one and serde pre-allocates at most 1 MiB, so the
    // decode fails with UnexpectedEnd once the slice runs out.
    match bincode::serde::decode_from_slice::<M, _>(bytes, DECODE_CONFIG) {
        Ok((msg, used)) if used == bytes.len() => Ok(msg),
        Ok((_, used)) => Err(CodecError::TrailingBytes { type_name, used, trailing: bytes.len() - used }),
        Err(bincode::error::DecodeError::UnexpectedEnd { .. }) => {
            Err(CodecError::Truncated { type_name, len: bytes.len() })
        }
        Err(bincode::error::DecodeError::LimitExceeded) => {
            Err(CodecError::TooLarge { type_name, len: bytes.len(), limit: MAX_PAYLOAD })
        }
        Err(e) => Err(CodecError::Malformed { type_name, reason: e.to_string() }),
    }
}

/// Checks that `encoding` (e.g. `sample.encoding().to_string()`) is
/// `M::ENCODING`, then [`decode`]s.
pub fn decode_checked<M: WireMessage>(encoding: &str, bytes: &[u8]) -> Result<M, CodecError> {
    if encoding != M::ENCODING {
        return Err(CodecError::WrongEncoding { expected: M::ENCODING, got: encoding.to_owned() });
    }
    decode(bytes)
}

/// The Zenoh [`Encoding`](zenoh::bytes::Encoding) to publish `M` with.
pub fn zenoh_encoding<M: WireMessage>() -> zenoh::bytes::Encoding {
    zenoh::bytes::Encoding::from(M::ENCODING)
}

/// The encoding string of the message a topic carries (`None` for liveliness).
pub fn encoding_for(topic: &Topic) -> Option<&'static str> {
    match topic {
        Topic::State(_) => Some(AgentState::ENCODING),
        Topic::States => Some(StepStates::ENCODING),
        Topic::Controls(_) => Some(StepControls::ENCODING),
        Topic::Control(_) => Some(AgentControl::ENCODING),
        Topic::Broadcast => Some(LeaderBroadcast::ENCODING),
        Topic::Status => Some(PlantStatus::ENCODING),
        Topic::Setup(_) => Some(SetupReply::ENCODING),
        Topic::CatchUp(_) => Some(CatchUp::ENCODING),
        Topic::Alive(_) => None,
    }
}

/// Decodes the payload of `topic` into one JSON object, for `formation tap`.
///
/// The object has a `"type"` field (`"AgentState"`, `"AgentControl"`,
/// `"LeaderBroadcast"`, `"PlantStatus"`) and the message's fields by name;
/// `phase` is its variant name (`"Running"`). Floats are serde_json numbers
/// (shortest round-trip form), except that NaN and ±∞ become `null`, as
/// serde_json does. Keys come out in alphabetical order (serde_json without
/// `preserve_order`). A liveliness topic has no payload: empty `bytes` give
/// `{"type":"Alive","process":"agent 3"}`.
pub fn decode_to_json(topic: &Topic, bytes: &[u8]) -> Result<serde_json::Value, CodecError> {
    fn obj<M: WireMessage>(bytes: &[u8]) -> Result<serde_json::Value, CodecError> {
        let msg: M = decode(bytes)?;
        let mut value = serde_json::to_value(&msg)
            .map_err(|e| CodecError::Malformed { type_name: M::TYPE_NAME, reason: e.to_string() })?;
        if let serde_json::Value::Object(map) = &mut value {
            map.insert("type".into(), M::TYPE_NAME.into());
        }
        Ok(value)
    }
    match topic {
        Topic::State(_) => obj::<AgentState>(bytes),
        Topic::States => obj::<StepStates>(bytes),
        Topic::Controls(_) => obj::<StepControls>(bytes),
        Topic::Control(_) => obj::<AgentControl>(bytes),
        Topic::Broadcast => obj::<LeaderBroadcast>(bytes),
        Topic::Status => obj::<PlantStatus>(bytes),
        Topic::Setup(_) => obj::<SetupReply>(bytes),
        Topic::CatchUp(_) => obj::<CatchUp>(bytes),
        Topic::Alive(process) => {
            if !bytes.is_empty() {
                return Err(CodecError::TrailingBytes { type_name: "Alive", used: 0, trailing: bytes.len() });
            }
            Ok(serde_json::json!({ "type": "Alive", "process": process.to_string() }))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::keys::Process;
    use formation_core::controller::{AgentConfig, ControlGains, ControlLaw, ControllerKind, Neighbor, NnSettings};
    use formation_core::leader::Target;
    use formation_core::messages::{
        AgentSetup, Clock, InputAgesAtUse, LeaderSetup, LinkSetup, NetworkSetup, Phase, Timing,
    };
    use formation_core::rbf::RbfSpec;

    fn hex(bytes: &[u8]) -> String {
        bytes.iter().map(|b| format!("{b:02x}")).collect()
    }

    fn unhex(s: &str) -> Vec<u8> {
        assert!(s.len() % 2 == 0);
        (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
    }

    // Golden values; the same bytes are worked through in docs/wire.md.
    fn golden_state() -> AgentState {
        AgentState { step: 42, t: 0.5, agent: 3, p: vec![1.0, -2.0], v: vec![0.25, 0.0] }
    }
    const GOLDEN_STATE: &str = concat!(
        "2a00000000000000",
        "000000000000e03f",
        "03000000",
        "0200000000000000",
        "000000000000f03f",
        "00000000000000c0",
        "0200000000000000",
        "000000000000d03f",
        "0000000000000000",
    );

    fn golden_control() -> AgentControl {
        AgentControl {
            step: 42,
            agent: 3,
            u: vec![-0.5, 1.5],
            s: vec![0.125, -0.0625],
            c: 2.0,
            w_norm: 0.75,
            ages: None,
        }
    }
    const GOLDEN_CONTROL: &str = concat!(
        "2a00000000000000",
        "03000000",
        "0200000000000000",
        "000000000000e0bf",
        "000000000000f83f",
        "0200000000000000",
        "000000000000c03f",
        "000000000000b0bf",
        "0000000000000040",
        "000000000000e83f",
        "00",
    );

    /// A real-time control: the ages of its inputs follow (`Some`).
    const GOLDEN_CONTROL_AGES: &str = concat!("01", "000000000000403f", "000000000000503f");

    fn golden_broadcast() -> LeaderBroadcast {
        LeaderBroadcast {
            step: 7,
            t: 0.75,
            e_r: vec![1.0, 2.0, 3.0],
            e_r_dot: vec![-1.0, 0.0, 0.5],
            v_r: vec![0.0, 0.0, 1.0],
        }
    }
    const GOLDEN_BROADCAST: &str = concat!(
        "0700000000000000",
        "000000000000e83f",
        "0300000000000000",
        "000000000000f03f",
        "0000000000000040",
        "0000000000000840",
        "0300000000000000",
        "000000000000f0bf",
        "0000000000000000",
        "000000000000e03f",
        "0300000000000000",
        "0000000000000000",
        "0000000000000000",
        "000000000000f03f",
    );

    fn golden_status() -> PlantStatus {
        PlantStatus { step: 1000, t: 10.0, ade: 0.015625, sigma_min: 0.5, phase: Phase::Running }
    }
    const GOLDEN_STATUS: &str =
        concat!("e803000000000000", "0000000000002440", "000000000000903f", "000000000000e03f", "01000000",);

    fn check_golden<M: WireMessage + PartialEq + std::fmt::Debug>(value: M, golden: &str) {
        let bytes = encode(&value);
        assert_eq!(hex(&bytes), golden, "{}", M::TYPE_NAME);
        assert_eq!(decode::<M>(&unhex(golden)).unwrap(), value);
    }

    /// `Leader { plant: "p", steps 10, dim 2, agent 1, 4 agents, Paper }`, before its timing.
    /// A `Leader` reply up to its handovers: plant "p", steps 10, dim 2,
    /// agent 1, 4 agents, the paper's target.
    const LEADER_SETUP_HEAD: &str = concat!(
        "01000000",
        "0100000000000000",
        "70",
        "0a00000000000000",
        "0200000000000000",
        "01000000",
        "04000000",
        "00000000",
    );
    /// `handovers`: none (v4); `from_batch`: false (v5).
    const GOLDEN_NO_HANDOVERS: &str = "000000000000000000";

    #[test]
    fn golden_join_request_and_setup_replies() {
        check_golden(
            JoinRequest { claimant: "ab".into(), resume_from: None },
            concat!("0200000000000000", "6162", "00"),
        );
        check_golden(
            JoinRequest { claimant: "ab".into(), resume_from: Some(250) },
            concat!("0200000000000000", "6162", "01", "fa00000000000000"),
        );
        check_golden(SetupReply::Refused("no".into()), concat!("02000000", "0200000000000000", "6e6f"));
        let leader = LeaderSetup {
            steps: 10,
            dim: 2,
            leader_agent: 1,
            agents: 4,
            target: Target::Paper {},
            handovers: vec![],
            from_batch: false,
        };
        check_golden(
            SetupReply::Leader { plant: "p".into(), setup: leader.clone(), timing: Timing::default() },
            &[LEADER_SETUP_HEAD, GOLDEN_NO_HANDOVERS, "00000000", "00"].concat(), // timing: Lockstep, no network
        );
        let link = |latency: f64, seed: u64| LinkSetup { latency, jitter: 0.0, loss: 0.25, seed };
        let network = NetworkSetup {
            plant_state: link(0.5, 1),
            neighbor_state: link(0.0, 2),
            leader_broadcast: link(0.5, 3),
            agent_control: link(2.0, 4),
        };
        let realtime = Timing { clock: Clock::Realtime, network: Some(network) };
        let link_hex = |latency: &str, seed: &str| [latency, "0000000000000000", "000000000000d03f", seed].concat();
        let golden = [
            LEADER_SETUP_HEAD,
            GOLDEN_NO_HANDOVERS,
            // Timing: Realtime, Some(network): four links of latency, jitter, loss, seed.
            "01000000",
            "01",
            &link_hex("000000000000e03f", "0100000000000000"),
            &link_hex("0000000000000000", "0200000000000000"),
            &link_hex("000000000000e03f", "0300000000000000"),
            &link_hex("0000000000000040", "0400000000000000"),
        ]
        .concat();
        check_golden(SetupReply::Leader { plant: "p".into(), setup: leader, timing: realtime }, &golden);
        check_golden(
            SetupReply::Agent { plant: "p".into(), setup: golden_agent_setup(), timing: Timing::default() },
            &[GOLDEN_AGENT_SETUP_GAINS, GOLDEN_NO_ROBUST, GOLDEN_AGENT_SETUP_NN, GOLDEN_NO_CHANGES, "00000000", "00"]
                .concat(),
        );
    }

    fn golden_agent_setup() -> AgentSetup {
        AgentSetup {
            steps: 10,
            config: AgentConfig {
                id: 2,
                dim: 2,
                control_period: 0.5,
                tau_max: 0.25,
                upsilon_weights: vec![1.0, 2.0],
                neighbors: vec![Neighbor { id: 1, distance: 1.0, offset: vec![1.0, 0.0] }],
                kind: ControllerKind::Distance,
                gains: ControlGains {
                    k_v: 1.0,
                    k_r: 2.0,
                    b: 3.0,
                    gamma: 2.0,
                    k_c: 0.5,
                    g_lower: 0.5,
                    dead_zone: 0.25,
                    sign_eps: 0.0,
                    law: ControlLaw::Printed,
                    delay_compensation: true,
                    robust: None,
                },
                nn: NnSettings {
                    basis: RbfSpec { neurons: 9, center_min: -2.0, center_max: 2.0, width: 2.0 },
                    kappa: 2.5,
                    gain: 10.0,
                    enabled: false,
                },
            },
            changes: vec![],
            removed_at: None,
            joins_at: None,
        }
    }
    const GOLDEN_AGENT_SETUP_GAINS: &str = concat!(
        "00000000",         // SetupReply::Agent
        "0100000000000000", // plant: len 1
        "70",               //   "p"
        "0a00000000000000", // steps
        "02000000",         // id
        "0200000000000000", // dim
        "000000000000e03f", // control_period
        "000000000000d03f", // tau_max
        "0200000000000000", // upsilon_weights: len 2
        "000000000000f03f",
        "0000000000000040",
        "0100000000000000", // neighbors: len 1
        "01000000",         //   id
        "000000000000f03f", //   distance
        "0200000000000000", //   offset: len 2
        "000000000000f03f",
        "0000000000000000",
        "00000000",         // kind: Distance
        "000000000000f03f", // gains.k_v
        "0000000000000040", // k_r
        "0000000000000840", // b
        "0000000000000040", // gamma
        "000000000000e03f", // k_c
        "000000000000e03f", // g_lower
        "000000000000d03f", // dead_zone
        "0000000000000000", // sign_eps
        "01000000",         // law: Printed
        "01",               // delay_compensation
    );
    /// `changes`: none, `removed_at`: None (v4), `joins_at`: None (v6),
    /// after the NN settings.
    const GOLDEN_NO_CHANGES: &str = "00000000000000000000";
    /// `robust: None` (the paper's law) between the gains and the NN settings.
    const GOLDEN_NO_ROBUST: &str = "00";
    const GOLDEN_AGENT_SETUP_NN: &str = concat!(
        "0900000000000000", // nn.neurons
        "00000000000000c0", // center_min
        "0000000000000040", // center_max
        "0000000000000040", // width
        "0000000000000440", // kappa
        "0000000000002440", // gain
        "00",               // enabled
    );

    #[test]
    fn golden_event_schedules() {
        use formation_core::controller::NeighborChange;
        let mut setup = golden_agent_setup();
        setup.changes =
            vec![NeighborChange { step: 7, neighbors: vec![Neighbor { id: 3, distance: 0.5, offset: vec![] }] }];
        setup.removed_at = Some(9);
        setup.joins_at = Some(4);
        let changes = concat!(
            "0100000000000000", // changes: len 1
            "0700000000000000", //   step
            "0100000000000000", //   neighbors: len 1
            "03000000",         //     id
            "000000000000e03f", //     distance
            "0000000000000000", //     offset: len 0
            "01",               // removed_at: Some
            "0900000000000000", //   step 9
            "01",               // joins_at: Some (v6)
            "0400000000000000", //   step 4
        );
        check_golden(
            SetupReply::Agent { plant: "p".into(), setup, timing: Timing::default() },
            &[GOLDEN_AGENT_SETUP_GAINS, GOLDEN_NO_ROBUST, GOLDEN_AGENT_SETUP_NN, changes, "00000000", "00"].concat(),
        );
        let leader = LeaderSetup {
            steps: 10,
            dim: 2,
            leader_agent: 1,
            agents: 4,
            target: Target::Paper {},
            handovers: vec![(7, 2)],
            from_batch: true,
        };
        let handovers = concat!(
            "0100000000000000", // handovers: len 1
            "0700000000000000", //   from step 7
            "02000000",         //   agent 2
            "01",               // from_batch
            "00000000",         // timing: Lockstep
            "00",               //   no network
        );
        check_golden(
            SetupReply::Leader { plant: "p".into(), setup: leader, timing: Timing::default() },
            &[LEADER_SETUP_HEAD, handovers].concat(),
        );
    }

    #[test]
    fn golden_robust_settings() {
        use formation_core::delay_robust::{RobustDesign, RobustSettings};
        let mut setup = golden_agent_setup();
        setup.config.gains.robust = Some(RobustSettings {
            design: RobustDesign::Bound,
            safety: 2.0,
            g_upper: 2.0,
            observer: 0.25,
            control_latency: Some(0.5),
        });
        let robust = concat!(
            "01",               // Some
            "01000000",         // design: Bound
            "0000000000000040", // safety
            "0000000000000040", // g_upper
            "000000000000d03f", // observer
            "01",               // control_latency: Some
            "000000000000e03f", //   0.5
        );
        check_golden(
            SetupReply::Agent { plant: "p".into(), setup, timing: Timing::default() },
            &[GOLDEN_AGENT_SETUP_GAINS, robust, GOLDEN_AGENT_SETUP_NN, GOLDEN_NO_CHANGES, "00000000", "00"].concat(),
        );
    }

    #[test]
    fn a_checkpoint_restores_the_controller_bit_for_bit() {
        use formation_core::protocol::AgentMachine;
        let text = include_str!("../../../scenarios/paper-example2.toml");
        let s = formation_core::scenario::Scenario::from_toml(text, "s.toml").unwrap();
        let config = s.agent_config(3).unwrap();
        let mut c = formation_core::controller::AgentController::new(config.clone());
        let st = |k: u64, i: u32, x: f64| AgentState {
            step: k,
            t: k as f64 * 1e-3,
            agent: i,
            p: vec![x, 0.3 * x],
            v: vec![0.1, -0.2 * x],
        };
        let b = |k: u64| LeaderBroadcast {
            step: k,
            t: k as f64 * 1e-3,
            e_r: vec![0.1, 0.2],
            e_r_dot: vec![0.0, 0.1],
            v_r: vec![0.2, 0.5],
        };
        let neighbors: Vec<u32> = config.neighbors.iter().map(|n| n.id).collect();
        let step = |c: &mut formation_core::controller::AgentController, k: u64| {
            let nb: Vec<AgentState> = neighbors.iter().map(|&j| st(k, j, j as f64 + k as f64 * 1e-3)).collect();
            c.step(&st(k, 3, 0.2 + k as f64 * 1e-3), &nb, &b(k)).unwrap()
        };
        for k in 0..300 {
            step(&mut c, k);
        }
        let file = AgentCheckpoint { setup: s.agent_setup(3).unwrap(), step: 300, controller: c.state() };
        let back: AgentCheckpoint = decode(&encode(&file)).unwrap();
        assert_eq!(back, file);
        let m = AgentMachine::resume(config.clone(), s.steps, &back.controller, back.step, None).unwrap();
        assert_eq!(m.step(), 300);
        let mut restored = formation_core::controller::AgentController::restore(config, &back.controller).unwrap();
        for k in 300..400 {
            assert_eq!(step(&mut restored, k), step(&mut c, k), "step {k}: the same bits as never stopped");
        }
    }

    #[test]
    fn agent_setups_carry_the_whole_agent_config() {
        for text in [
            include_str!("../../../scenarios/paper-example2.toml"),
            include_str!("../../../scenarios/hexagon-double-integrator.toml"),
        ] {
            let s = formation_core::scenario::Scenario::from_toml(text, "s.toml").unwrap();
            for id in 1..=s.agent_count() as u32 {
                let config = s.agent_config(id).unwrap();
                let reply = SetupReply::Agent {
                    plant: "zid".into(),
                    setup: s.agent_setup(id).unwrap(),
                    timing: Timing::default(),
                };
                let SetupReply::Agent { setup: back, .. } = decode::<SetupReply>(&encode(&reply)).unwrap() else {
                    panic!()
                };
                assert_eq!(back.config, config);
                assert_eq!(back.steps, s.steps);
            }
        }
    }

    #[test]
    fn golden_agent_state() {
        check_golden(golden_state(), GOLDEN_STATE);
        assert_eq!(GOLDEN_STATE.len() / 2, 20 + 8 + 16 + 8 + 16);
    }

    /// A batch is its step, the leader's session (a string: u64 length,
    /// UTF-8), then the states as a Vec: the AgentState layout after a u64
    /// count (docs/wire.md); the borrowed encoder gives the same bytes.
    #[test]
    fn golden_step_states() {
        let second = AgentState { step: 42, t: 0.5, agent: 4, p: vec![0.0, 1.0], v: vec![0.0, 0.0] };
        let batch =
            StepStates { step: 42, leader: "ab".into(), states: vec![golden_state(), second], reschedule: None };
        let golden = [
            "2a00000000000000",
            "0200000000000000",
            "6162",
            "0200000000000000",
            GOLDEN_STATE,
            "2a00000000000000",
            "000000000000e03f",
            "04000000",
            "0200000000000000",
            "0000000000000000",
            "000000000000f03f",
            "0200000000000000",
            "0000000000000000",
            "0000000000000000",
            "00",
        ]
        .concat();
        assert_eq!(hex(&encode_step_states(42, "ab", &batch.states, None)), golden);
        check_golden(batch, &golden);
    }

    /// A reschedule after the states: Some (01), its step, the agents (a
    /// u64 count; each its id, its changes as the setup's, its removal),
    /// the handovers (a u64 count of (u64, u32) pairs).
    #[test]
    fn golden_reschedule() {
        use formation_core::controller::{Neighbor, NeighborChange};
        use formation_core::messages::{AgentReschedule, Reschedule};
        let r = Reschedule {
            step: 7,
            agents: vec![AgentReschedule {
                agent: 2,
                changes: vec![NeighborChange {
                    step: 7,
                    neighbors: vec![Neighbor { id: 4, distance: 2.0, offset: vec![0.5, -0.5] }],
                }],
                removed_at: None,
            }],
            handovers: vec![(7, 1)],
        };
        let golden = [
            "01",
            "0700000000000000",
            "0100000000000000",
            "02000000",
            "0100000000000000",
            "0700000000000000",
            "0100000000000000",
            "04000000",
            "0000000000000040",
            "0200000000000000",
            "000000000000e03f",
            "000000000000e0bf",
            "00",
            "0100000000000000",
            "0700000000000000",
            "01000000",
        ]
        .concat();
        let batch = StepStates { step: 7, leader: String::new(), states: Vec::new(), reschedule: Some(r) };
        let head = ["0700000000000000", "0000000000000000", "0000000000000000"].concat();
        assert_eq!(hex(&encode_step_states(7, "", &[], batch.reschedule.as_ref())), format!("{head}{golden}"));
        check_golden(batch, &format!("{head}{golden}"));
    }

    /// A process's controls: its step, then the AgentControls as a Vec.
    #[test]
    fn golden_step_controls() {
        let golden = ["2a00000000000000", "0100000000000000", GOLDEN_CONTROL].concat();
        check_golden(StepControls { step: 42, controls: vec![golden_control()] }, &golden);
    }

    #[test]
    fn golden_agent_control() {
        check_golden(golden_control(), GOLDEN_CONTROL);
        let with_ages = AgentControl {
            ages: Some(InputAgesAtUse { states: 1.0 / 2048.0, broadcast: 1.0 / 1024.0 }),
            ..golden_control()
        };
        let golden = [&GOLDEN_CONTROL[..GOLDEN_CONTROL.len() - 2], GOLDEN_CONTROL_AGES].concat();
        check_golden(with_ages, &golden);
    }

    #[test]
    fn golden_leader_broadcast() {
        check_golden(golden_broadcast(), GOLDEN_BROADCAST);
    }

    #[test]
    fn golden_plant_status() {
        check_golden(golden_status(), GOLDEN_STATUS);
        assert_eq!(GOLDEN_STATUS.len() / 2, 36);
    }

    #[test]
    fn phase_tags_and_nan() {
        for (phase, tag) in [(Phase::Waiting, 0u32), (Phase::Running, 1), (Phase::Done, 2), (Phase::Failed, 3)] {
            let msg = PlantStatus { phase, ..golden_status() };
            let bytes = encode(&msg);
            assert_eq!(bytes[32..], tag.to_le_bytes());
            assert_eq!(decode::<PlantStatus>(&bytes).unwrap(), msg);
        }
        let msg = PlantStatus { sigma_min: f64::NAN, phase: Phase::Done, ..golden_status() };
        let bytes = encode(&msg);
        assert_eq!(hex(&bytes), "e8030000000000000000000000002440000000000000903f000000000000f87f02000000");
        let back = decode::<PlantStatus>(&bytes).unwrap();
        assert!(back.sigma_min.is_nan());
        assert_eq!(back.phase, Phase::Done);
    }

    /// An event request is its TOML as a string; the reply a u32 variant
    /// (0 `Applied` with the step and the event's JSON, 1 `Refused`).
    #[test]
    fn golden_event_request_and_replies() {
        check_golden(EventRequest { event: "kind".into() }, concat!("0400000000000000", "6b696e64"));
        check_golden(
            EventReply::Applied { step: 7, event: "{}".into() },
            concat!("00000000", "0700000000000000", "0200000000000000", "7b7d"),
        );
        check_golden(EventReply::Refused("no".into()), concat!("01000000", "0200000000000000", "6e6f"));
    }

    #[test]
    fn encoding_strings() {
        assert_eq!(AgentState::ENCODING, "formation/AgentState;v1");
        assert_eq!(AgentControl::ENCODING, "formation/AgentControl;v2");
        assert_eq!(LeaderBroadcast::ENCODING, "formation/LeaderBroadcast;v1");
        assert_eq!(PlantStatus::ENCODING, "formation/PlantStatus;v1");
        for enc in [AGENT_STATE_ENCODING, AGENT_CONTROL_ENCODING, LEADER_BROADCAST_ENCODING, PLANT_STATUS_ENCODING] {
            // Zenoh keeps a custom encoding string verbatim.
            assert_eq!(zenoh::bytes::Encoding::from(enc).to_string(), enc);
        }
        assert_eq!(zenoh_encoding::<AgentState>().to_string(), AGENT_STATE_ENCODING);
        assert_eq!(encoding_for(&Topic::State(1)), Some(AGENT_STATE_ENCODING));
        assert_eq!(encoding_for(&Topic::Control(1)), Some(AGENT_CONTROL_ENCODING));
        assert_eq!(encoding_for(&Topic::Broadcast), Some(LEADER_BROADCAST_ENCODING));
        assert_eq!(encoding_for(&Topic::Status), Some(PLANT_STATUS_ENCODING));
        assert_eq!(encoding_for(&Topic::Alive(Process::Plant)), None);
    }

    #[test]
    fn decode_checked_rejects_wrong_encoding() {
        let bytes = encode(&golden_state());
        assert_eq!(decode_checked::<AgentState>(AGENT_STATE_ENCODING, &bytes).unwrap(), golden_state());
        assert_eq!(
            decode_checked::<AgentState>("formation/AgentState;v2", &bytes),
            Err(CodecError::WrongEncoding { expected: AGENT_STATE_ENCODING, got: "formation/AgentState;v2".into() })
        );
        assert!(matches!(
            decode_checked::<AgentControl>(AGENT_STATE_ENCODING, &bytes),
            Err(CodecError::WrongEncoding { .. })
        ));
    }

    #[test]
    fn truncated_payloads_are_errors() {
        for golden in [GOLDEN_STATE, GOLDEN_CONTROL, GOLDEN_BROADCAST, GOLDEN_STATUS] {
            let bytes = unhex(golden);
            for n in 0..bytes.len() {
                let cut = &bytes[..n];
                let errs = [
                    decode::<AgentState>(cut).err(),
                    decode::<AgentControl>(cut).err(),
                    decode::<LeaderBroadcast>(cut).err(),
                    decode::<PlantStatus>(cut).err(),
                ];
                // The prefix may happen to be a shorter valid message of
                // another type, but never of its own type.
                let own = match golden {
                    GOLDEN_STATE => &errs[0],
                    GOLDEN_CONTROL => &errs[1],
                    GOLDEN_BROADCAST => &errs[2],
                    _ => &errs[3],
                };
                assert!(
                    matches!(own, Some(CodecError::Truncated { len, .. }) if *len == n),
                    "{golden} cut at {n}: {own:?}"
                );
            }
        }
    }

    #[test]
    fn trailing_byte_is_an_error() {
        let mut bytes = unhex(GOLDEN_STATE);
        bytes.push(0);
        assert_eq!(
            decode::<AgentState>(&bytes),
            Err(CodecError::TrailingBytes { type_name: "AgentState", used: 68, trailing: 1 })
        );
        let mut bytes = unhex(GOLDEN_STATUS);
        bytes.extend([1, 2, 3]);
        assert!(matches!(decode::<PlantStatus>(&bytes), Err(CodecError::TrailingBytes { trailing: 3, .. })));
    }

    #[test]
    fn huge_length_prefix_is_an_error_without_allocating() {
        for len in [u64::MAX, 1 << 62, 1 << 40, 1 << 20, 3] {
            let mut bytes = unhex(GOLDEN_STATE);
            bytes[20..28].copy_from_slice(&len.to_le_bytes());
            let err = decode::<AgentState>(&bytes).unwrap_err();
            assert!(matches!(err, CodecError::Truncated { .. } | CodecError::Malformed { .. }), "{len}: {err:?}");
        }
        // Length prefix of the last vector claims u64::MAX elements.
        let mut bytes = unhex(GOLDEN_BROADCAST);
        bytes[80..88].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(decode::<LeaderBroadcast>(&bytes).is_err());
        // Over the limit: rejected before decoding.
        let big = vec![0u8; MAX_PAYLOAD + 1];
        assert!(matches!(
            decode::<AgentState>(&big),
            Err(CodecError::TooLarge { len, .. }) if len == MAX_PAYLOAD + 1
        ));
    }

    #[test]
    fn wrong_enum_tag_is_an_error() {
        for tag in [4u32, 5, 255, u32::MAX] {
            let mut bytes = unhex(GOLDEN_STATUS);
            bytes[32..36].copy_from_slice(&tag.to_le_bytes());
            let err = decode::<PlantStatus>(&bytes).unwrap_err();
            assert!(matches!(err, CodecError::Malformed { .. }), "{tag}: {err:?}");
        }
    }

    #[test]
    fn json_for_tap() {
        let v = decode_to_json(&Topic::State(3), &unhex(GOLDEN_STATE)).unwrap();
        assert_eq!(
            serde_json::to_string(&v).unwrap(),
            r#"{"agent":3,"p":[1.0,-2.0],"step":42,"t":0.5,"type":"AgentState","v":[0.25,0.0]}"#
        );
        let v = decode_to_json(&Topic::Control(3), &unhex(GOLDEN_CONTROL)).unwrap();
        assert_eq!(
            serde_json::to_string(&v).unwrap(),
            r#"{"agent":3,"ages":null,"c":2.0,"s":[0.125,-0.0625],"step":42,"type":"AgentControl","u":[-0.5,1.5],"w_norm":0.75}"#
        );
        let v = decode_to_json(&Topic::Broadcast, &unhex(GOLDEN_BROADCAST)).unwrap();
        assert_eq!(
            serde_json::to_string(&v).unwrap(),
            r#"{"e_r":[1.0,2.0,3.0],"e_r_dot":[-1.0,0.0,0.5],"step":7,"t":0.75,"type":"LeaderBroadcast","v_r":[0.0,0.0,1.0]}"#
        );
        let v = decode_to_json(&Topic::Status, &unhex(GOLDEN_STATUS)).unwrap();
        assert_eq!(
            serde_json::to_string(&v).unwrap(),
            r#"{"ade":0.015625,"phase":"Running","sigma_min":0.5,"step":1000,"t":10.0,"type":"PlantStatus"}"#
        );
        let nan = PlantStatus { sigma_min: f64::NAN, ..golden_status() };
        let v = decode_to_json(&Topic::Status, &encode(&nan)).unwrap();
        assert_eq!(v["sigma_min"], serde_json::Value::Null);
        let v = decode_to_json(&Topic::Alive(Process::Agent(3)), &[]).unwrap();
        assert_eq!(serde_json::to_string(&v).unwrap(), r#"{"process":"agent 3","type":"Alive"}"#);
        assert!(decode_to_json(&Topic::Alive(Process::Plant), &[0]).is_err());
        // Payload of the wrong type for the key.
        assert!(decode_to_json(&Topic::Status, &unhex(GOLDEN_STATE)).is_err());
        // Non-shortest floats print as serde_json does (shortest round trip).
        let s = AgentState { t: 0.1 + 0.2, ..golden_state() };
        let v = decode_to_json(&Topic::State(3), &encode(&s)).unwrap();
        assert_eq!(v["t"].to_string(), "0.30000000000000004");
    }

    /// SplitMix64: deterministic pseudo-random numbers without a rand dependency.
    struct Mix(u64);
    impl Mix {
        fn next(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^ (z >> 31)
        }
        fn f64(&mut self) -> f64 {
            match self.next() % 8 {
                // Any bit pattern: NaNs with payloads, infinities, subnormals.
                0 => f64::from_bits(self.next()),
                1 => [0.0, -0.0, f64::MIN_POSITIVE, f64::MAX, f64::EPSILON][self.next() as usize % 5],
                _ => (self.next() as i64 as f64) / (1u64 << (self.next() % 64)) as f64,
            }
        }
        fn vec(&mut self) -> Vec<f64> {
            let n = (self.next() % 5) as usize; // 0..=4, dimension is not codec's business
            (0..n).map(|_| self.f64()).collect()
        }
    }

    fn round_trip<M: WireMessage>(msg: &M) -> M {
        let bytes = encode(msg);
        let back: M = decode(&bytes).unwrap();
        // Bit-exact, NaN payloads included.
        assert_eq!(encode(&back), bytes, "{}", M::TYPE_NAME);
        back
    }

    fn same_bits(a: &[f64], b: &[f64]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
    }

    #[test]
    fn random_values_round_trip() {
        let mut r = Mix(0x5eed_f0f0_1234_5678);
        for _ in 0..2000 {
            let s = AgentState { step: r.next(), t: r.f64(), agent: r.next() as u32, p: r.vec(), v: r.vec() };
            let b = round_trip(&s);
            assert!(b.step == s.step && b.agent == s.agent);
            assert!(same_bits(&[b.t], &[s.t]) && same_bits(&b.p, &s.p) && same_bits(&b.v, &s.v));
            assert_eq!(encode(&s).len(), 8 + 8 + 4 + 8 + 8 * s.p.len() + 8 + 8 * s.v.len());

            let c = AgentControl {
                step: r.next(),
                agent: r.next() as u32,
                u: r.vec(),
                s: r.vec(),
                c: r.f64(),
                w_norm: r.f64(),
                ages: (r.next() % 2 == 0).then(|| InputAgesAtUse { states: r.f64(), broadcast: r.f64() }),
            };
            let b = round_trip(&c);
            assert!(same_bits(&b.u, &c.u) && same_bits(&b.s, &c.s));
            assert!(same_bits(&[b.c, b.w_norm], &[c.c, c.w_norm]));

            let l = LeaderBroadcast { step: r.next(), t: r.f64(), e_r: r.vec(), e_r_dot: r.vec(), v_r: r.vec() };
            let b = round_trip(&l);
            assert!(same_bits(&b.e_r, &l.e_r) && same_bits(&b.e_r_dot, &l.e_r_dot));
            assert!(same_bits(&b.v_r, &l.v_r) && b.step == l.step);

            let phase = [Phase::Waiting, Phase::Running, Phase::Done, Phase::Failed][r.next() as usize % 4];
            let p = PlantStatus { step: r.next(), t: r.f64(), ade: r.f64(), sigma_min: r.f64(), phase };
            let b = round_trip(&p);
            assert_eq!(b.phase, p.phase);
            assert_eq!(encode(&p).len(), 36);

            // NaN-free values compare equal with PartialEq too.
            if !s.p.iter().chain(&s.v).chain([&s.t]).any(|x| x.is_nan()) {
                assert_eq!(decode::<AgentState>(&encode(&s)).unwrap(), s);
            }
        }
    }

    #[test]
    fn random_bytes_never_panic() {
        let mut r = Mix(42);
        let topics =
            [Topic::State(1), Topic::Control(1), Topic::Broadcast, Topic::Status, Topic::Alive(Process::Leader)];
        for _ in 0..5000 {
            let n = (r.next() % 160) as usize;
            let mut bytes: Vec<u8> = (0..n).map(|_| r.next() as u8).collect();
            // Often make the first length prefix small so decoding goes deeper.
            if n >= 28 && r.next() % 2 == 0 {
                bytes[20..28].copy_from_slice(&(r.next() % 6).to_le_bytes());
            }
            let _ = decode::<AgentState>(&bytes);
            let _ = decode::<AgentControl>(&bytes);
            let _ = decode::<LeaderBroadcast>(&bytes);
            let _ = decode::<PlantStatus>(&bytes);
            for t in &topics {
                let _ = decode_to_json(t, &bytes);
            }
        }
    }
}
