//! The machines driven by a hostile network: every message delivered in a
//! seeded random order, with duplicates, stale steps, conflicting copies,
//! forged ids, wrong senders and malformed payloads mixed in. Every
//! interleaving must reproduce the engine's rows byte for byte, and every
//! injected fault must get its verdict.

use super::*;
use crate::engine::{Engine, Sink, SinkError};
use crate::messages::{
    AgentControl, AgentState, CatchUp, CatchUpStep, LeaderBroadcast, Phase, PlantStatus, StepStates,
};
use crate::metrics::Sample;
use crate::scenario::Scenario;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const PAPER: &str = include_str!("../../../../scenarios/paper-example2.toml");
const HEXAGON: &str = include_str!("../../../../scenarios/hexagon-double-integrator.toml");

fn short(text: &str, horizon: f64) -> Scenario {
    let mut raw = Scenario::from_toml(text, "s.toml").unwrap().raw;
    raw.time.horizon = horizon;
    Scenario::from_raw(raw, "s.toml").unwrap()
}

/// Every recorded row, exactly (Debug of f64 round-trips).
#[derive(Default)]
struct Rows(Vec<String>);

impl Sink for Rows {
    fn record(&mut self, s: &Sample<'_>) -> Result<(), SinkError> {
        self.0.push(format!("{} {:?} {:?} {:?} {:?}", s.step, s.t, s.states, s.broadcast, s.controls));
        Ok(())
    }
}

fn engine_rows(s: &Scenario) -> Vec<String> {
    let mut rows = Rows::default();
    Engine::new(s).unwrap().run(&mut rows, &mut |_, _| {}).unwrap();
    rows.0
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Dest {
    Plant,
    Leader,
    Agent(usize),
}

#[derive(Debug, Clone)]
enum Msg {
    State(AgentState),
    Control(AgentControl),
    Broadcast(LeaderBroadcast),
    Garbage,
}

/// What a delivery is: genuine (must be accepted) or an injected fault.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Genuine,
    /// An exact copy of an accepted message.
    Copy,
    /// A different message for the same step and sender, after the genuine one.
    Conflict,
    /// The payload's id says another agent.
    ForgedId,
    /// A key the destination takes no input from.
    Foreign,
    /// Vectors of the wrong length.
    BadDimension,
    /// A payload that did not decode.
    Undecodable,
    /// A well-formed copy from a session that is not the key's process.
    Impostor,
}

#[derive(Debug, Clone)]
struct Delivery {
    dest: Dest,
    key_agent: u32,
    msg: Msg,
    kind: Kind,
}

/// The session of the process that sends on a key: the plant's states,
/// agent i's control, the leader's broadcast.
fn sender_of(d: &Delivery) -> &'static str {
    const AGENTS: [&str; 8] = ["a1", "a2", "a3", "a4", "a5", "a6", "a7", "a8"];
    if d.kind == Kind::Impostor {
        return "rogue";
    }
    match &d.msg {
        Msg::State(_) => "plant",
        Msg::Broadcast(_) => "leader",
        Msg::Control(_) => AGENTS.get(d.key_agent as usize - 1).copied().unwrap_or("a?"),
        Msg::Garbage => "?",
    }
}

fn msg_step(m: &Msg) -> u64 {
    match m {
        Msg::State(s) => s.step,
        Msg::Control(c) => c.step,
        Msg::Broadcast(b) => b.step,
        Msg::Garbage => 0,
    }
}

/// The whole run, as processes with a network between them.
struct Net {
    plant: PlantMachine,
    leader: LeaderMachine,
    agents: Vec<AgentMachine>,
    queue: Vec<Delivery>,
    rng: ChaCha8Rng,
    fault_rate: f64,
    /// Faults injected, counted by the verdict they must get, per destination.
    expected: Vec<(Dest, Verdict)>,
    got: Vec<(Dest, Verdict)>,
    n: u32,
}

impl Net {
    fn new(s: &Scenario, seed: u64, fault_rate: f64) -> Self {
        let n = s.agent_count() as u32;
        let plant = s.plant().unwrap();
        let timeouts = Some(Timeouts { startup: Duration::from_secs(30), step: Duration::from_secs(10) });
        let mut net = Net {
            plant: PlantMachine::new(plant, s.steps, timeouts),
            leader: LeaderMachine::new(s.leader(), s.leader_agent(), n, s.dim(), s.steps, timeouts),
            agents: (1..=n).map(|id| AgentMachine::new(s.agent_config(id).unwrap(), s.steps, timeouts)).collect(),
            queue: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            fault_rate,
            expected: Vec::new(),
            got: Vec::new(),
            n,
        };
        net.plant.start(Duration::ZERO);
        net.leader.start(Duration::ZERO);
        for a in &mut net.agents {
            a.start(Duration::ZERO);
            // Agents learn the plant's session from their setup reply.
            a.expect_sender(Process::Plant, "plant");
        }
        net.leader.expect_sender(Process::Plant, "plant");
        // The plant learns each process's session at its join.
        assert_eq!(net.plant.handle_join(Process::Leader, "leader", Duration::ZERO), JoinVerdict::Granted);
        for id in 1..=n {
            let zid = ["a1", "a2", "a3", "a4", "a5", "a6", "a7", "a8"][id as usize - 1];
            assert_eq!(net.plant.handle_join(Process::Agent(id), zid, Duration::ZERO), JoinVerdict::Granted);
        }
        net
    }

    fn step_of(&self, dest: Dest) -> (u64, bool) {
        match dest {
            Dest::Plant => (self.plant.step(), self.plant.phase() == Phase::Running),
            Dest::Leader => (self.leader.next_step(), true),
            Dest::Agent(a) => (self.agents[a].step(), true),
        }
    }

    /// The verdict a fault must get, given where its destination stands now.
    fn due(&self, d: &Delivery) -> Verdict {
        let (step, running) = self.step_of(d.dest);
        if d.kind == Kind::Undecodable {
            return Verdict::Malformed;
        }
        if d.kind == Kind::Foreign && d.dest == Dest::Plant {
            return Verdict::WrongSender;
        }
        // Agents know the plant's session, not the leader's.
        let checked = !(d.dest != Dest::Plant && matches!(d.msg, Msg::Broadcast(_)));
        if d.kind == Kind::Impostor && checked {
            return Verdict::Impostor;
        }
        if d.dest == Dest::Plant && !running {
            return Verdict::Early;
        }
        match d.kind {
            Kind::Foreign => return Verdict::WrongSender,
            Kind::ForgedId => {
                let got = match &d.msg {
                    Msg::State(s) => s.agent,
                    Msg::Control(c) => c.agent,
                    _ => unreachable!(),
                };
                return Verdict::MismatchedId { key: d.key_agent, got };
            }
            _ => {}
        }
        let s = msg_step(&d.msg);
        if s != step {
            // One step late: told apart from the previous step's message.
            if s + 1 == step {
                return if d.kind == Kind::Copy { Verdict::Duplicate } else { Verdict::Conflicting };
            }
            return Verdict::WrongStep { got: s, want: step };
        }
        match d.kind {
            Kind::Copy => Verdict::Duplicate,
            Kind::Conflict | Kind::Impostor => Verdict::Conflicting,
            Kind::BadDimension => Verdict::Malformed,
            _ => unreachable!(),
        }
    }

    /// Sends a genuine message from a machine, with faults around it.
    fn send(&mut self, dest: Dest, key_agent: u32, msg: Msg) {
        self.queue.push(Delivery { dest, key_agent, msg, kind: Kind::Genuine });
    }

    fn publish_state(&mut self, st: &AgentState) {
        if st.agent == self.leader.leader_agent() {
            self.send(Dest::Leader, st.agent, Msg::State(st.clone()));
        }
        for a in 0..self.agents.len() {
            if self.agents[a].state_sources().contains(&st.agent) {
                self.send(Dest::Agent(a), st.agent, Msg::State(st.clone()));
            } else if self.rng.gen_bool(self.fault_rate) {
                // A state this agent does not take (a wildcard subscriber, a rogue).
                self.inject(Dest::Agent(a), st.agent, Msg::State(st.clone()), Kind::Foreign);
            }
        }
        if st.agent != self.leader.leader_agent() && self.rng.gen_bool(self.fault_rate) {
            self.inject(Dest::Leader, st.agent, Msg::State(st.clone()), Kind::Foreign);
        }
    }

    fn inject(&mut self, dest: Dest, key_agent: u32, msg: Msg, kind: Kind) {
        self.queue.push(Delivery { dest, key_agent, msg, kind });
    }

    /// After a genuine delivery: maybe a copy, a conflicting copy, a forged id
    /// or a bad dimension of the same message, delivered later.
    fn faults_after(&mut self, d: &Delivery) {
        if !self.rng.gen_bool(self.fault_rate) {
            return;
        }
        let kind = match self.rng.gen_range(0..6) {
            0 => Kind::Copy,
            1 => Kind::Conflict,
            2 => Kind::ForgedId,
            3 => Kind::BadDimension,
            4 => Kind::Impostor,
            _ => Kind::Undecodable,
        };
        let mut msg = d.msg.clone();
        match (&mut msg, kind) {
            (Msg::State(s), Kind::Conflict) => s.p[0] += 1.0,
            (Msg::Control(c), Kind::Conflict) => c.u[0] = 1e4,
            (Msg::Broadcast(b), Kind::Conflict) => b.e_r[0] += 0.5,
            (Msg::State(s), Kind::ForgedId) => s.agent = s.agent % self.n + 1,
            (Msg::Control(c), Kind::ForgedId) => c.agent = c.agent % self.n + 1,
            (Msg::Broadcast(_), Kind::ForgedId) => return,
            (Msg::State(s), Kind::BadDimension) => s.v.push(0.0),
            (Msg::Control(c), Kind::BadDimension) => {
                c.u.pop();
            }
            (Msg::Broadcast(b), Kind::BadDimension) => b.v_r.clear(),
            (Msg::State(s), Kind::Impostor) => s.p[1] -= 1.0,
            (Msg::Control(c), Kind::Impostor) => c.u[1] = -1e4,
            (Msg::Broadcast(b), Kind::Impostor) => b.v_r[0] += 1.0,
            (m, Kind::Undecodable) => *m = Msg::Garbage,
            _ => {}
        }
        self.inject(d.dest, d.key_agent, msg, kind);
        if kind == Kind::Copy && d.dest == Dest::Plant && self.rng.gen_bool(0.5) {
            // A control on a key of an agent the run does not have.
            if let Msg::Control(c) = &d.msg {
                let mut c = c.clone();
                c.agent = self.n + 1;
                self.inject(Dest::Plant, self.n + 1, Msg::Control(c), Kind::Foreign);
            }
        }
    }

    fn deliver(&mut self, d: &Delivery) -> Verdict {
        let now = Duration::from_millis(1);
        let from = Some(sender_of(d));
        match (&d.msg, d.dest) {
            (Msg::Garbage, Dest::Plant) => self.plant.handle_malformed(),
            (Msg::Garbage, Dest::Leader) => self.leader.handle_malformed(),
            (Msg::Garbage, Dest::Agent(a)) => self.agents[a].handle_malformed(),
            (Msg::State(s), Dest::Leader) => self.leader.handle_state(d.key_agent, from, s),
            (Msg::State(s), Dest::Agent(a)) => self.agents[a].handle_state(d.key_agent, from, s),
            (Msg::Broadcast(b), Dest::Plant) => self.plant.handle_broadcast(from, b),
            (Msg::Broadcast(b), Dest::Agent(a)) => self.agents[a].handle_broadcast(from, b),
            (Msg::Control(c), Dest::Plant) => self.plant.handle_control(d.key_agent, from, c),
            (m, dest) => panic!("no route for {m:?} to {dest:?} at {now:?}"),
        }
    }

    /// Polls every machine after a delivery, queueing what they send.
    fn poll_all(&mut self, rows: &mut Rows) -> bool {
        let now = Duration::from_millis(1);
        while let Some(out) = self.leader.poll(now).unwrap() {
            match out {
                LeaderOutput::Join => self.plant.handle_presence(Process::Leader, true, now).unwrap(),
                LeaderOutput::Broadcast(b) => {
                    let b = b.clone();
                    self.send(Dest::Plant, 0, Msg::Broadcast(b.clone()));
                    for a in 0..self.agents.len() {
                        self.send(Dest::Agent(a), 0, Msg::Broadcast(b.clone()));
                    }
                }
            }
        }
        for a in 0..self.agents.len() {
            if let Some(AgentOutput::Control(c)) = self.agents[a].poll(now).unwrap() {
                let c = c.clone();
                self.send(Dest::Plant, c.agent, Msg::Control(c));
            }
        }
        let (states, done) = poll_plant(&mut self.plant, now, rows);
        for st in states.iter().flatten() {
            self.publish_state(st);
        }
        done
    }

    /// Runs to the end, delivering in random order; returns the rows.
    fn run(&mut self) -> Vec<String> {
        let now = Duration::from_millis(1);
        let mut rows = Rows::default();
        // Presence in a random order: agents listen, the leader joins last.
        let mut order: Vec<u32> = (1..=self.n).collect();
        for i in (1..order.len()).rev() {
            order.swap(i, self.rng.gen_range(0..=i));
        }
        for a in &mut self.agents {
            a.handle_presence(Process::Plant, true, now).unwrap();
        }
        self.leader.handle_presence(Process::Plant, true, now).unwrap();
        for &id in &order {
            self.plant.handle_presence(Process::Agent(id), true, now).unwrap();
            self.leader.handle_presence(Process::Agent(id), true, now).unwrap();
        }
        let mut done = self.poll_all(&mut rows);
        while !self.queue.is_empty() {
            let d = self.queue.swap_remove(self.rng.gen_range(0..self.queue.len()));
            let due = if d.kind == Kind::Genuine { Verdict::Accepted } else { self.due(&d) };
            let verdict = self.deliver(&d);
            assert_eq!(verdict, due, "{:?} to {:?} ({:?})", d.kind, d.dest, msg_step(&d.msg));
            if d.kind == Kind::Genuine {
                self.faults_after(&d);
            } else {
                self.expected.push((d.dest, due));
                self.got.push((d.dest, verdict));
            }
            done |= self.poll_all(&mut rows);
        }
        assert!(done, "the run reached step K");
        rows.0
    }

    fn counters_of(&self, dest: Dest) -> &DropCounters {
        match dest {
            Dest::Plant => self.plant.counters(),
            Dest::Leader => self.leader.counters(),
            Dest::Agent(a) => self.agents[a].counters(),
        }
    }
}

#[test]
fn every_interleaving_reproduces_the_engine_and_every_fault_gets_its_verdict() {
    for (text, horizon, seeds) in [(HEXAGON, 0.06, 12u64), (PAPER, 0.05, 12)] {
        let s = short(text, horizon);
        let reference = engine_rows(&s);
        assert_eq!(reference.len() as u64, s.steps + 1);
        let mut faults = 0;
        for seed in 0..seeds {
            let mut net = Net::new(&s, seed, 0.15);
            let rows = net.run();
            assert_eq!(rows, reference, "seed {seed}: same rows as the engine, byte for byte");
            // The machines' own counters add up to the faults injected.
            let mut dests = vec![Dest::Plant, Dest::Leader];
            dests.extend((0..net.agents.len()).map(Dest::Agent));
            for dest in dests {
                let mut want = DropCounters::default();
                for (_, v) in net.expected.iter().filter(|(d, _)| *d == dest) {
                    want.count(*v);
                }
                assert_eq!(net.counters_of(dest), &want, "seed {seed}: counters of {dest:?}");
            }
            faults += net.expected.len();
            assert_eq!(net.expected, net.got);
        }
        assert!(faults > 1000, "{faults} faults injected");
    }
}

#[test]
fn every_kind_of_fault_was_exercised() {
    let s = short(HEXAGON, 0.05);
    let mut net = Net::new(&s, 99, 0.3);
    net.run();
    let mut seen = DropCounters::default();
    for (_, v) in &net.expected {
        seen.count(*v);
    }
    assert!(seen.duplicate > 0 && seen.conflicting > 0 && seen.wrong_step > 0, "{seen:?}");
    assert!(seen.mismatched_id > 0 && seen.wrong_sender > 0 && seen.malformed > 0, "{seen:?}");
    assert!(seen.impostor > 0, "{seen:?}");
}

fn machines(s: &Scenario, timeouts: Timeouts) -> (PlantMachine, LeaderMachine, AgentMachine) {
    let plant = s.plant().unwrap();
    let n = s.agent_count() as u32;
    (
        PlantMachine::new(plant, s.steps, Some(timeouts)),
        LeaderMachine::new(s.leader(), s.leader_agent(), n, s.dim(), s.steps, Some(timeouts)),
        AgentMachine::new(s.agent_config(2).unwrap(), s.steps, Some(timeouts)),
    )
}

const SEC: Duration = Duration::from_secs(1);

/// Polls the plant at `now` until it has nothing more to do, recording into
/// `rows`: the states it published last, and whether step K is recorded.
fn poll_plant(pm: &mut PlantMachine, now: Duration, rows: &mut Rows) -> (Option<Vec<AgentState>>, bool) {
    let mut published = None;
    while let Some(out) = pm.poll(now).unwrap() {
        match out {
            PlantOutput::States { states, .. } => published = Some(states.to_vec()),
            PlantOutput::Record(sample) => rows.record(&sample).unwrap(),
            other => panic!("not expected here: {other:?}"),
        }
    }
    (published, pm.finished())
}

#[test]
fn deadlines_are_inputs_and_name_who_is_missing() {
    let s = short(PAPER, 0.01);
    let timeouts = Timeouts { startup: 30 * SEC, step: 10 * SEC };
    let (mut plant, mut leader, mut agent) = machines(&s, timeouts);
    plant.start(Duration::ZERO);
    plant.handle_presence(Process::Agent(1), true, SEC).unwrap();
    plant.handle_presence(Process::Agent(2), true, SEC).unwrap();
    plant.handle_presence(Process::Agent(99), true, SEC).unwrap();
    assert_eq!(plant.poll_timeout(), Some(30 * SEC));
    plant.handle_timeout(29 * SEC).unwrap();
    let e = plant.handle_timeout(30 * SEC).unwrap_err();
    assert_eq!(
        e,
        Failure::Startup { missing: vec![Process::Leader, Process::Agent(3), Process::Agent(4)], waited: 30 * SEC }
    );
    assert_eq!(e.to_string(), "startup: no sign of leader, agent 3, agent 4 after 30s");
    assert_eq!(plant.phase(), Phase::Failed);

    // Running: the leader alone is blamed while the broadcast is missing.
    let (mut plant, _, _) = machines(&s, timeouts);
    for p in peers_of_plant(4) {
        plant.handle_presence(p, true, SEC).unwrap();
    }
    assert_eq!(plant.phase(), Phase::Running);
    assert!(matches!(plant.poll(SEC).unwrap(), Some(PlantOutput::States { .. })));
    assert!(plant.poll(SEC).unwrap().is_none(), "states once per step");
    assert_eq!(plant.waiting_for(), vec![Process::Leader]);
    let e = plant.handle_timeout(11 * SEC).unwrap_err();
    assert_eq!(e, Failure::StepTimeout { missing: vec![Process::Leader], step: 0, waited: 10 * SEC });
    // A death during the run stops it; a stray process's does not.
    let (mut plant, _, _) = machines(&s, timeouts);
    for p in peers_of_plant(4) {
        plant.handle_presence(p, true, SEC).unwrap();
    }
    plant.handle_presence(Process::Agent(7), false, SEC).unwrap();
    let e = plant.handle_presence(Process::Agent(3), false, SEC).unwrap_err();
    assert_eq!(e.to_string(), "agent 3 went away at step 0");

    // The leader joins only when the plant and every agent are there.
    leader.start(Duration::ZERO);
    leader.handle_presence(Process::Plant, true, SEC).unwrap();
    for id in 1..=3 {
        leader.handle_presence(Process::Agent(id), true, SEC).unwrap();
    }
    assert!(leader.poll(SEC).unwrap().is_none());
    assert_eq!(leader.waiting_for(), vec![Process::Agent(4)]);
    leader.handle_presence(Process::Agent(4), true, 2 * SEC).unwrap();
    assert!(matches!(leader.poll(2 * SEC).unwrap(), Some(LeaderOutput::Join)));
    // Then it gives up on a silent plant after startup + step at step 0.
    assert_eq!(leader.poll_timeout(), Some(42 * SEC));
    assert_eq!(leader.handle_timeout(42 * SEC).unwrap_err(), Failure::PlantSilent { step: 0, waited: 40 * SEC });

    // An agent without a plant gives up after the startup timeout.
    agent.start(Duration::ZERO);
    assert_eq!(
        agent.handle_timeout(30 * SEC).unwrap_err(),
        Failure::Startup { missing: vec![Process::Plant], waited: 30 * SEC }
    );
}

#[test]
fn only_progress_moves_an_agents_deadline() {
    let s = short(PAPER, 0.01);
    let timeouts = Timeouts { startup: 30 * SEC, step: 10 * SEC };
    let (_, _, mut agent) = machines(&s, timeouts);
    agent.start(Duration::ZERO);
    agent.handle_presence(Process::Plant, true, SEC).unwrap();
    assert_eq!(agent.poll_timeout(), Some(41 * SEC));
    // A flood of stray messages does not move it.
    let stray = AgentState { step: 5, t: 0.0, agent: 2, p: vec![0.0; 2], v: vec![0.0; 2] };
    for _ in 0..100 {
        assert_eq!(agent.handle_state(2, None, &stray), Verdict::WrongStep { got: 5, want: 0 });
    }
    assert_eq!(agent.poll_timeout(), Some(41 * SEC));
    assert_eq!(agent.counters().wrong_step, 100);
    assert_eq!(agent.handle_state(9, None, &stray), Verdict::WrongSender);
    // Once the plant's session is known, nobody else's state is taken.
    agent.expect_sender(Process::Plant, "plant");
    assert_eq!(agent.handle_state(2, Some("rogue"), &stray), Verdict::Impostor);
    assert_eq!(agent.handle_state(2, None, &stray), Verdict::Impostor);
    assert_eq!(agent.counters().impostor, 2);
    let e = agent.handle_presence(Process::Plant, false, 2 * SEC).unwrap_err();
    assert_eq!(e, Failure::ProcessDied { process: Process::Plant, step: 0 });
}

#[test]
fn one_id_one_process() {
    let s = short(PAPER, 0.01);
    let timeouts = Timeouts { startup: 30 * SEC, step: 10 * SEC };
    let (mut plant, _, _) = machines(&s, timeouts);
    plant.start(Duration::ZERO);
    let a3 = Process::Agent(3);
    assert_eq!(plant.handle_join(a3, "zid-a", SEC), JoinVerdict::Granted);
    assert_eq!(plant.handle_join(a3, "zid-a", SEC), JoinVerdict::Granted, "a retry of the same session");
    let JoinVerdict::Refused(why) = plant.handle_join(a3, "zid-b", 2 * SEC) else { panic!("a second claimant") };
    assert!(why.contains("agent 3 is already running"), "{why}");
    plant.handle_presence(a3, true, 2 * SEC).unwrap();
    let JoinVerdict::Refused(why) = plant.handle_join(a3, "zid-a", 60 * SEC) else { panic!("a present agent") };
    assert_eq!(why, "agent 3 is already running in this run");
    let JoinVerdict::Refused(why) = plant.handle_join(Process::Agent(5), "zid-c", SEC) else { panic!("agent 5") };
    assert!(why.contains("agents 1..=4"), "{why}");
    // A claim whose process never showed up expires.
    assert_eq!(plant.handle_join(Process::Leader, "zid-l", SEC), JoinVerdict::Granted);
    assert_eq!(plant.handle_join(Process::Leader, "zid-m", 7 * SEC), JoinVerdict::Granted);
}

#[test]
fn a_plant_that_holds_on_loss_waits_for_the_process_and_catches_it_up() {
    let s = short(PAPER, 0.01);
    let timeouts = Timeouts { startup: 30 * SEC, step: 10 * SEC };
    let (mut plant, _, _) = machines(&s, timeouts);
    plant.hold_on_loss(15 * SEC);
    let neighbors = (1..=4).map(|i| s.agent_config(i).unwrap().neighbors.iter().map(|n| n.id).collect()).collect();
    plant.set_routes(neighbors, 1);
    for p in peers_of_plant(4) {
        assert_eq!(plant.handle_join(p, &p.to_string(), SEC), JoinVerdict::Granted);
        plant.handle_presence(p, true, SEC).unwrap();
    }
    let a3 = Process::Agent(3);
    // A death holds the step for the rejoin timeout instead of failing.
    plant.handle_presence(a3, false, 2 * SEC).unwrap();
    assert_eq!(plant.phase(), Phase::Running);
    assert_eq!(plant.waiting_for(), vec![a3]);
    assert_eq!(plant.poll_timeout(), Some(17 * SEC));
    // Its new session must say it resumes; then it is granted.
    let JoinVerdict::Refused(why) = plant.handle_rejoin(a3, "new", None, 3 * SEC) else { panic!("no --resume") };
    assert!(why.contains("--resume"), "{why}");
    assert_eq!(plant.handle_rejoin(a3, "new", Some(0), 3 * SEC), JoinVerdict::Granted);
    plant.handle_presence(a3, true, 3 * SEC).unwrap();
    assert_eq!(plant.restarts().get(&a3), Some(&1));
    assert!(matches!(plant.poll(3 * SEC).unwrap(), Some(PlantOutput::States { .. })), "step 0's states");
    // The batch again first, naming the leader (whose session the new one
    // does not know), then the catch-up.
    let Some(PlantOutput::NameLeader { states, leader }) = plant.poll(3 * SEC).unwrap() else { panic!("the batch") };
    assert_eq!((states[0].step, leader), (0, "leader"));
    let Some(PlantOutput::CatchUp(who, catch_up)) = plant.poll(3 * SEC).unwrap() else { panic!("a catch-up") };
    assert!(plant.poll(3 * SEC).unwrap().is_none(), "one catch-up");
    assert_eq!((who, catch_up.at, catch_up.steps.len()), (a3, 0, 1));
    let ids: Vec<u32> = catch_up.steps[0].states.iter().map(|st| st.agent).collect();
    let mut want = vec![3];
    want.extend(s.agent_config(3).unwrap().neighbors.iter().map(|n| n.id));
    assert_eq!(ids, want, "its own state, then its neighbours'");
    // Never coming back fails the run, naming it.
    plant.handle_presence(a3, false, 4 * SEC).unwrap();
    let e = plant.handle_timeout(19 * SEC).unwrap_err();
    assert_eq!(e, Failure::NoRejoin { missing: vec![a3], step: 0, waited: 15 * SEC });
}

/// A restarted agent's new session may subscribe to the broadcasts after the
/// leader sent the one of the step it waits for (the plant caught it up on
/// its token first): the leader sends its last broadcast again when it sees
/// an agent come back, and a session that had it counts a duplicate.
#[test]
fn a_returning_agent_gets_the_last_broadcast_again() {
    let s = short(PAPER, 0.01);
    let timeouts = Timeouts { startup: 30 * SEC, step: 10 * SEC };
    let (mut plant, mut leader, mut agent) = machines(&s, timeouts);
    leader.start(Duration::ZERO);
    let returning = Process::Agent(2);
    for p in [Process::Plant, Process::Agent(1), returning, Process::Agent(3), Process::Agent(4)] {
        leader.handle_presence(p, true, SEC).unwrap();
    }
    assert!(matches!(leader.poll(SEC).unwrap(), Some(LeaderOutput::Join)));
    // Back before any broadcast: nothing to send again.
    leader.handle_presence(returning, false, SEC).unwrap();
    leader.handle_presence(returning, true, SEC).unwrap();
    assert!(leader.poll(SEC).unwrap().is_none());
    for p in peers_of_plant(4) {
        plant.handle_presence(p, true, SEC).unwrap();
    }
    let Some(PlantOutput::States { states, .. }) = plant.poll(SEC).unwrap() else { panic!("step 0's states") };
    let states = states.to_vec();
    assert!(leader.handle_state(1, None, &states[0]).accepted());
    let Some(LeaderOutput::Broadcast(b)) = leader.poll(SEC).unwrap() else { panic!("the broadcast of step 0") };
    let first = b.clone();
    assert!(leader.poll(SEC).unwrap().is_none(), "one broadcast a step");
    // An agent comes back: the same broadcast again, once.
    leader.handle_presence(returning, false, 2 * SEC).unwrap();
    leader.handle_presence(returning, true, 2 * SEC).unwrap();
    let Some(LeaderOutput::Broadcast(again)) = leader.poll(2 * SEC).unwrap() else { panic!("sent again") };
    assert_eq!(again, &first);
    assert!(leader.poll(2 * SEC).unwrap().is_none());
    // The plant's presence sends nothing again.
    leader.handle_presence(Process::Plant, true, 2 * SEC).unwrap();
    assert!(leader.poll(2 * SEC).unwrap().is_none());
    // An agent that had it: a duplicate, not a forgery.
    agent.start(Duration::ZERO);
    agent.handle_presence(Process::Plant, true, SEC).unwrap();
    assert!(agent.handle_broadcast(None, &first).accepted());
    assert_eq!(agent.handle_broadcast(None, &first), Verdict::Duplicate);
    assert!(!Verdict::Duplicate.compromising());
}

/// On real links the plant vouches for the leader: a broadcast from a
/// session the plant's batch has not named is held, then decided against
/// the leader the batch names (a forger's an impostor's, the leader's
/// taken with its tag); a batch repeating the last step names the leader
/// again but its states are not new.
#[test]
fn an_agent_takes_broadcasts_only_from_the_leader_the_plant_names() {
    let s = short(PAPER, 0.01);
    let timeouts = Timeouts { startup: 30 * SEC, step: 10 * SEC };
    let (mut plant, mut leader, mut agent) = machines(&s, timeouts);
    agent.expect_sender(Process::Plant, "plant");
    agent.start(Duration::ZERO);
    agent.handle_presence(Process::Plant, true, SEC).unwrap();
    for p in peers_of_plant(4) {
        plant.handle_presence(p, true, SEC).unwrap();
        leader.handle_presence(p, true, SEC).unwrap();
    }
    leader.handle_presence(Process::Plant, true, SEC).unwrap();
    assert!(matches!(leader.poll(SEC).unwrap(), Some(LeaderOutput::Join)));
    let Some(PlantOutput::States { states, .. }) = plant.poll(SEC).unwrap() else { panic!("states") };
    let states = states.to_vec();
    assert!(leader.handle_state(1, None, &states[0]).accepted());
    let Some(LeaderOutput::Broadcast(b)) = leader.poll(SEC).unwrap() else { panic!("broadcast") };
    let b = b.clone();
    let mut forged = b.clone();
    forged.e_r[0] += 1.0;
    // Before the plant names anyone: both held, neither counted.
    for (from, msg, tag) in [("forger", &forged, 1), ("leader", &b, 2)] {
        let t = agent.receive_broadcast(Some(from), msg, Some(tag));
        assert_eq!((t.verdict, t.broadcast), (Verdict::Held, None));
    }
    assert_eq!(agent.counters().total(), 0);
    // The plant's batch names the leader: the forger's is an impostor's,
    // the leader's taken (with its tag), the agent's states taken.
    let batch = StepStates { step: 0, leader: "leader".into(), states: states.clone(), reschedule: None };
    let t = agent.receive_batch(Some("plant"), &batch);
    assert_eq!(t.verdict, Verdict::Accepted);
    assert_eq!(t.held, Some(Verdict::Impostor));
    assert_eq!(t.broadcast, Some(TakenBroadcast { tag: Some(2) }));
    assert!(t.own_state);
    assert_eq!(agent.counters().impostor, 1);
    assert_eq!(agent.sender_of(Process::Leader), Some("leader"));
    // From now on the leader's session is checked at once.
    assert_eq!(agent.receive_broadcast(Some("forger"), &forged, None).verdict, Verdict::Held);
    assert_eq!(agent.receive_broadcast(Some("leader"), &b, None).verdict, Verdict::Duplicate);
    // The same step's batch again: it names the leader (deciding what is
    // held), but its states are not new (no duplicates counted).
    let duplicates = agent.counters().duplicate;
    let t = agent.receive_batch(Some("plant"), &batch);
    assert_eq!((t.verdict, t.held, t.own_state), (Verdict::Accepted, Some(Verdict::Impostor), false));
    assert_eq!(agent.counters().duplicate, duplicates);
    // A batch from anyone else is not the plant's: its states are impostors'.
    let t = agent.receive_batch(Some("forger"), &StepStates { step: 1, ..batch.clone() });
    assert_eq!(t.verdict, Verdict::Impostor);
    assert!(matches!(agent.poll(SEC).unwrap(), Some(AgentOutput::Control(c)) if c.step == 0));
}

/// A resumed agent is behind the run: live inputs wait for its catch-up,
/// whose steps it replays (sending only the controls the plant lacks), and
/// it checkpoints when the plant's batch of a checkpoint step comes.
#[test]
fn a_resumed_agent_replays_its_catch_up_then_what_came_meanwhile() {
    let s = short(PAPER, 0.6);
    let every = CHECKPOINT_EVERY;
    let (from, at) = (every - 2, every - 1);
    // The reference, agent 2 in the engine: its inputs, controls and states.
    struct Keep<'a>(&'a mut Vec<(Vec<AgentState>, LeaderBroadcast, AgentControl)>);
    impl Sink for Keep<'_> {
        fn record(&mut self, sample: &Sample<'_>) -> Result<(), SinkError> {
            self.0.push((sample.states.to_vec(), sample.broadcast.clone(), sample.controls[1].clone()));
            Ok(())
        }
    }
    let mut engine = Engine::new(&s).unwrap();
    let mut steps = Vec::new();
    let mut saved = Vec::new();
    for k in 0..=every {
        saved.push(engine.agents()[1].checkpoint());
        engine.step(&mut Keep(&mut steps)).unwrap();
        assert_eq!(saved[k as usize].0, k);
    }
    let sources: Vec<u32> =
        std::iter::once(2).chain(s.agent_config(2).unwrap().neighbors.iter().map(|n| n.id)).collect();
    let catch_up = CatchUp {
        at,
        steps: (from..=at)
            .map(|k| CatchUpStep {
                step: k,
                states: sources.iter().map(|&j| steps[k as usize].0[j as usize - 1].clone()).collect(),
                broadcast: Some(steps[k as usize].1.clone()),
            })
            .collect(),
    };
    let config = s.agent_config(2).unwrap();
    let state = &saved[from as usize].1;
    let mut agent = AgentMachine::resume(config, s.steps, state, from, None).unwrap().with_checkpoints();
    agent.expect_sender(Process::Plant, "plant");
    agent.expect_sender(Process::Leader, "leader");
    // The live batch and broadcast of step `every`, before the catch-up: kept.
    let live =
        StepStates { step: every, leader: "leader".into(), states: steps[every as usize].0.clone(), reschedule: None };
    assert_eq!(agent.receive_batch(Some("plant"), &live).verdict, Verdict::Held);
    assert_eq!(agent.receive_broadcast(Some("leader"), &steps[every as usize].1, None).verdict, Verdict::Held);
    assert!(agent.poll(SEC).unwrap().is_none(), "nothing before the catch-up");
    assert_eq!(agent.handle_catch_up(Some("forger"), &catch_up), Verdict::Impostor);
    assert!(agent.handle_catch_up(Some("plant"), &catch_up).accepted());
    // Only the control the plant lacks (`at`; it has `from`'s) goes out ...
    let Some(AgentOutput::Control(c)) = agent.poll(SEC).unwrap() else { panic!("control {at}") };
    assert_eq!(c, &steps[at as usize].2, "control {at} as in the engine");
    // ... then the kept batch of step `every` makes its checkpoint due (the
    // plant has control `at`), written before the control of `every`.
    assert!(matches!(agent.poll(SEC).unwrap(), Some(AgentOutput::Checkpoint)));
    assert_eq!(agent.checkpoint(), saved[every as usize], "the checkpoint of step {every}");
    let Some(AgentOutput::Control(c)) = agent.poll(SEC).unwrap() else { panic!("control {every}") };
    assert_eq!(c, &steps[every as usize].2, "control {every} from what was kept");
    assert!(agent.poll(SEC).unwrap().is_none());
    assert_eq!(agent.counters().impostor, 1);
    assert_eq!(agent.counters().total(), 1, "{:?}", agent.counters());
}

/// Real-time mode, driven with instant delivery in the runtime's natural
/// order: at tick k the plant publishes states k and ticks at once (records
/// k with the controls that came before, integrates); then the leader and
/// the agents get states k, the agents answer at once with the broadcast
/// they hold (of step k − 1: the leader's broadcast of k is one hop behind),
/// and the broadcast of k arrives after. `lose_state(i, k)` drops the batch
/// of step k to agent i; `late(k)` holds every control answered at tick k
/// back to just after the next tick.
fn realtime_rows(
    s: &Scenario,
    lose_state: impl Fn(usize, u64) -> bool,
    late: impl Fn(u64) -> bool,
) -> (Vec<String>, RealtimeCounts, Vec<AgentMachine>, DropCounters) {
    let plant = s.plant().unwrap();
    let n = s.agent_count();
    let mut pm = PlantMachine::new(plant, s.steps, None).realtime(s.leader());
    let mut lm = LeaderMachine::new(s.leader(), s.leader_agent(), n as u32, s.dim(), s.steps, None).realtime();
    let mut agents: Vec<AgentMachine> =
        (1..=n as u32).map(|i| AgentMachine::new(s.agent_config(i).unwrap(), s.steps, None).realtime()).collect();
    let now = Duration::ZERO;
    for p in peers_of_plant(n as u32) {
        pm.handle_presence(p, true, now).unwrap();
        lm.handle_presence(p, true, now).unwrap();
    }
    lm.handle_presence(Process::Plant, true, now).unwrap();
    assert!(matches!(lm.poll(now).unwrap(), Some(LeaderOutput::Join)));
    let mut rows = Rows::default();
    let mut delayed: Vec<AgentControl> = Vec::new();
    loop {
        let (states, end) = {
            let due = pm.tick_due().expect("running");
            poll_plant(&mut pm, due, &mut rows)
        };
        let states = states.expect("states every tick");
        let k = states[0].step;
        for c in std::mem::take(&mut delayed) {
            assert!(pm.handle_control(c.agent, None, &c).accepted());
        }
        let leader_state = &states[s.leader_agent() as usize - 1];
        assert!(lm.handle_state(leader_state.agent, None, leader_state).accepted());
        let broadcast = match lm.poll(now).unwrap() {
            Some(LeaderOutput::Broadcast(b)) => b.clone(),
            other => panic!("no broadcast: {other:?}"),
        };
        for (i, a) in agents.iter_mut().enumerate() {
            if lose_state(i, k) {
                continue;
            }
            for st in &states {
                if a.state_sources().contains(&st.agent) {
                    assert!(a.handle_state(st.agent, None, st).accepted());
                }
            }
            if let Some(AgentOutput::Control(c)) = a.poll(now).unwrap() {
                assert_eq!(c.step, k, "a control answers the own state's step");
                if late(k) {
                    delayed.push(c.clone());
                } else {
                    let v = pm.handle_control(c.agent, None, c);
                    assert!(v.accepted(), "{v:?} step {k}");
                }
            }
        }
        for a in &mut agents {
            assert!(a.handle_broadcast(None, &broadcast).accepted());
        }
        if end {
            break;
        }
    }
    let counts = pm.realtime_counts().unwrap().clone();
    (rows.0, counts, agents, pm.counters().clone())
}

fn async_rows(s: &Scenario, network: &crate::network::NetworkSpec) -> Vec<String> {
    let mut rows = Rows::default();
    crate::network::AsyncEngine::new(s, network).unwrap().run(&mut rows, &mut |_, _| {}).unwrap();
    rows.0
}

#[test]
fn realtime_machines_are_the_network_model_with_one_period_on_broadcast_and_control() {
    use crate::network::{Link, LinkSpec, NetworkSpec};
    for text in [PAPER, HEXAGON] {
        let s = short(text, 0.3);
        let dt = s.control_period();
        let one = LinkSpec::new(dt, 0.0, 0.0, 0).unwrap();
        let model = NetworkSpec::uniform(LinkSpec::ideal())
            .with_link(Link::LeaderBroadcast, one)
            .with_link(Link::AgentControl, one);
        let (rows, counts, agents, drops) = realtime_rows(&s, |_, _| false, |_| false);
        assert_eq!(rows, async_rows(&s, &model), "the real-time machines and the model disagree");
        assert_ne!(rows, engine_rows(&s), "real time is not lockstep");
        let n = s.agent_count();
        assert_eq!(counts.ticks, s.steps + 1);
        // Tick 0: nothing yet; tick 1: agents were idle at tick 0 (no broadcast).
        assert_eq!(counts.zero_control, vec![2; n]);
        assert_eq!(counts.controls_missed, vec![0; n]);
        // Every control applied was computed from the state one period before.
        assert_eq!(counts.loop_quantile(0.0), Some(1));
        assert_eq!(counts.loop_quantile(1.0), Some(1));
        assert!(agents.iter().all(|a| a.idle() == 1 && a.finished()));
        assert_eq!(drops.total(), 0, "{drops:?}");
    }
}

#[test]
fn realtime_holds_the_newest_and_counts_what_missed() {
    let s = short(PAPER, 0.2);
    let n = s.agent_count();
    // Agent 2 loses every 10th batch: its control of that step never comes,
    // so at the next tick the plant holds the previous one (a miss, loop 2).
    // Every 7th tick's controls are one tick late: each agent misses that
    // tick, and the next tick has both (the newer wins; the older is stale).
    let lose = |i: usize, k: u64| i == 1 && k % 10 == 5;
    let late = |k: u64| k % 7 == 3;
    let (_, counts, agents, drops) = realtime_rows(&s, lose, late);
    let steps = s.steps;
    // A lost batch j misses at tick j + 1, unless that tick is a late one's
    // miss already, or the late control of j − 1 lands just after tick j.
    let lost_ticks = (2..=steps).filter(|k| (k - 1) % 10 == 5 && !late(k - 1) && !late(k - 2)).count() as u64;
    let late_ticks = (2..=steps).filter(|k| late(k - 1)).count() as u64;
    assert!(lost_ticks > 0 && late_ticks > 0);
    assert_eq!(counts.controls_missed[0], late_ticks);
    assert_eq!(counts.controls_missed[1], late_ticks + lost_ticks);
    assert_eq!(counts.zero_control, vec![2; n]);
    // Mostly one period; two after a miss; three when a lost batch is
    // followed by a late tick.
    assert_eq!(counts.loop_quantile(0.5), Some(1));
    assert_eq!(counts.loop_quantile(1.0), Some(3));
    // A late control arriving with the next tick's newer one is not stale
    // (the older is handed in first); none is a forgery either way.
    assert_eq!(drops.compromising(), 0, "{drops:?}");
    assert!(agents.iter().all(|a| a.finished()));
}

#[test]
fn realtime_verdicts_stale_is_not_a_forgery_and_the_future_is() {
    let s = short(PAPER, 0.05);
    let plant = s.plant().unwrap();
    let n = s.agent_count() as u32;
    let mut pm = PlantMachine::new(plant, s.steps, None).realtime(s.leader());
    let mut am = AgentMachine::new(s.agent_config(2).unwrap(), s.steps, None).realtime();
    let now = Duration::ZERO;
    for p in peers_of_plant(n) {
        pm.handle_presence(p, true, now).unwrap();
    }
    let mut rows = Rows::default();
    let s0 = {
        let due = pm.tick_due().unwrap();
        poll_plant(&mut pm, due, &mut rows)
    }
    .0
    .unwrap();
    let control =
        |step: u64| AgentControl { step, agent: 2, u: vec![0.0; 2], s: vec![0.0; 2], c: 0.0, w_norm: 0.0, ages: None };
    // A control for a state not published yet: forged.
    assert_eq!(pm.handle_control(2, None, &control(1)), Verdict::WrongStep { got: 1, want: 0 });
    let s1 = {
        let due = pm.tick_due().unwrap();
        poll_plant(&mut pm, due, &mut rows)
    }
    .0
    .unwrap();
    assert!(pm.handle_control(2, None, &control(1)).accepted());
    assert_eq!(pm.handle_control(2, None, &control(0)), Verdict::Stale);
    assert_eq!(pm.handle_control(2, None, &control(1)), Verdict::Duplicate);
    assert!(!Verdict::Stale.compromising());
    assert_eq!(pm.counters().stale, 1);
    // The agent: newer states replace older, older are stale.
    assert!(am.handle_state(2, None, &s1[1]).accepted());
    assert_eq!(am.handle_state(2, None, &s0[1]), Verdict::Stale);
    // No broadcast ever: the fresh own state is not answered.
    assert!(am.poll(now).unwrap().is_none());
    assert_eq!(am.idle(), 1);
    am.handle_plant_done();
    assert!(am.finished());
}

/// The real-time schedule is the machine's: nothing is due before the
/// barrier, tick 0 is due the settle after it, tick k k periods later, each
/// its `poll_timeout` (real time has no step deadline), and nothing after
/// the last tick; a late tick is still the one due (the driver catches up).
#[test]
fn the_realtime_plant_says_when_each_tick_is_due() {
    let s = short(PAPER, 0.003);
    let plant = s.plant().unwrap();
    let n = s.agent_count() as u32;
    let timeouts = Timeouts { startup: Duration::from_secs(30), step: Duration::from_secs(10) };
    let mut pm = PlantMachine::new(plant, s.steps, Some(timeouts)).realtime(s.leader());
    let start = Duration::from_secs(5);
    pm.start(start);
    assert_eq!(pm.tick_due(), None, "nothing is due before the barrier");
    assert_eq!(pm.poll_timeout(), Some(start + timeouts.startup), "the barrier's deadline");
    let barrier = Duration::from_secs(7);
    for p in peers_of_plant(n) {
        pm.handle_presence(p, true, barrier).unwrap();
    }
    let period = Duration::from_millis(1);
    let mut rows = Rows::default();
    for k in 0..=s.steps {
        let due = barrier + REALTIME_SETTLE + period * k as u32;
        assert_eq!(pm.tick_due(), Some(due), "tick {k}");
        assert_eq!(pm.poll_timeout(), Some(due), "tick {k}: no step deadline in real time");
        assert!(pm.poll(due - Duration::from_nanos(1)).unwrap().is_none(), "tick {k}: nothing before its instant");
        let (states, _) = poll_plant(&mut pm, due, &mut rows);
        assert_eq!(states.map(|s| s[0].step), Some(k), "tick {k} publishes step {k}'s states");
        assert_eq!(rows.0.len() as u64, k + 1, "and records step {k}");
    }
    assert_eq!(pm.tick_due(), None, "nothing after the last tick");
    assert_eq!(rows.0.len() as u64, s.steps + 1);
}

/// The plant's status is the plant's: from another session it is an
/// impostor's, counted, and does not end the run; the plant's own `Done`
/// does (real time, where the last state may never come).
#[test]
fn only_the_plants_own_status_ends_a_realtime_run() {
    let s = short(PAPER, 0.05);
    let status = |phase| PlantStatus { step: 50, t: 0.05, ade: 0.0, sigma_min: 0.0, phase };
    let mut am = AgentMachine::new(s.agent_config(2).unwrap(), s.steps, None).realtime();
    let mut lm = LeaderMachine::new(s.leader(), s.leader_agent(), 4, s.dim(), s.steps, None).realtime();
    am.expect_sender(Process::Plant, "plant-zid");
    lm.expect_sender(Process::Plant, "plant-zid");
    assert_eq!(am.handle_status(Some("forger"), &status(Phase::Done)), Verdict::Impostor);
    assert_eq!(lm.handle_status(None, &status(Phase::Done)), Verdict::Impostor);
    assert_eq!((am.counters().impostor, lm.counters().impostor), (1, 1));
    assert!(!am.finished() && !lm.finished(), "a forged status ends nothing");
    assert!(am.handle_status(Some("plant-zid"), &status(Phase::Running)).accepted());
    assert!(!am.finished(), "a running status ends nothing");
    assert!(am.handle_status(Some("plant-zid"), &status(Phase::Done)).accepted());
    assert!(lm.handle_status(Some("plant-zid"), &status(Phase::Done)).accepted());
    assert!(am.finished() && lm.finished());
}

/// The engine's in-place delivery gives the control the slots give, and
/// declines (for the slots to judge) what they would not simply accept.
#[test]
fn in_place_delivery_is_the_slots_control_and_declines_the_rest() {
    let s = short(PAPER, 0.05);
    let (n, dim) = (s.agent_count() as u32, s.dim());
    let states = |step: u64| -> Vec<AgentState> {
        (1..=n)
            .map(|j| {
                let p = vec![f64::from(j), 0.5 * f64::from(j) * f64::from(j), 0.25][..dim].to_vec();
                AgentState { step, t: step as f64 * 1e-3, agent: j, p, v: vec![0.1 * f64::from(j); dim] }
            })
            .collect()
    };
    let broadcast = |step: u64| LeaderBroadcast {
        step,
        t: step as f64 * 1e-3,
        e_r: vec![0.2; dim],
        e_r_dot: vec![-0.1; dim],
        v_r: vec![0.3; dim],
    };
    let machine = || AgentMachine::new(s.agent_config(2).unwrap(), s.steps, None);
    let (mut slots, mut direct) = (machine(), machine());
    let now = Duration::ZERO;
    for k in 0..5 {
        let (st, b) = (states(k), broadcast(k));
        for j in slots.state_sources().to_vec() {
            assert!(slots.handle_state(j, None, &st[j as usize - 1]).accepted());
        }
        assert!(slots.handle_broadcast(None, &b).accepted());
        let Some(AgentOutput::Control(want)) = slots.poll(now).unwrap() else { panic!("step {k}: no control") };
        let want = want.clone();
        let got = direct.step_in_place(&st, &b, &mut Vec::new(), now).unwrap().expect("taken in place").clone();
        assert_eq!(got, want, "step {k}");
        assert_ne!(got.u, vec![0.0; dim], "step {k}: a control that does something");
        assert_eq!(direct.step(), k + 1);
    }
    // Declined, and the slots then tell what is wrong.
    let neighbor = direct.state_sources()[1];
    let (good, b) = (states(5), broadcast(5));
    let mut late = good.clone();
    late[neighbor as usize - 1].step = 4;
    assert!(direct.step_in_place(&late, &b, &mut Vec::new(), now).unwrap().is_none());
    let mut forged = good.clone();
    forged[neighbor as usize - 1].agent = n + 1;
    assert!(direct.step_in_place(&forged, &b, &mut Vec::new(), now).unwrap().is_none());
    assert!(direct.step_in_place(&good, &broadcast(4), &mut Vec::new(), now).unwrap().is_none());
    // A step taken in place left the slots nothing to tell a late copy by.
    assert_eq!(
        direct.handle_state(neighbor, None, &late[neighbor as usize - 1]),
        Verdict::WrongStep { got: 4, want: 5 }
    );
    // Inputs already in the slots: the slots finish the step.
    assert!(direct.handle_state(2, None, &good[1]).accepted());
    assert!(direct.step_in_place(&good, &b, &mut Vec::new(), now).unwrap().is_none());
    assert_eq!(direct.step(), 5, "nothing computed in place");
    // ... and give the control a machine fed only through them gives.
    for j in direct.state_sources().to_vec() {
        let v = direct.handle_state(j, None, &good[j as usize - 1]);
        assert!(v.accepted() || (j == 2 && v == Verdict::Duplicate), "agent {j}: {v:?}");
        assert!(slots.handle_state(j, None, &good[j as usize - 1]).accepted());
    }
    assert!(direct.handle_broadcast(None, &b).accepted() && slots.handle_broadcast(None, &b).accepted());
    let Some(AgentOutput::Control(got)) = direct.poll(now).unwrap() else { panic!("no control of step 5") };
    let got = got.clone();
    let Some(AgentOutput::Control(want)) = slots.poll(now).unwrap() else { panic!("no control of step 5") };
    assert_eq!(&got, want, "step 5 through the slots after five in place");
    // Real time answers from the newest inputs held, never in place.
    let mut rt = machine().realtime();
    assert!(rt.step_in_place(&states(0), &broadcast(0), &mut Vec::new(), now).unwrap().is_none());
}

/// The engine's batch intake takes a whole step's controls only when each
/// is what the ladder would accept, and leaves the rest to it.
#[test]
fn the_plant_takes_a_steps_controls_at_once_only_when_each_fits() {
    let s = short(PAPER, 0.01);
    let timeouts = Timeouts { startup: 30 * SEC, step: 10 * SEC };
    let (mut plant, _, _) = machines(&s, timeouts);
    for p in peers_of_plant(4) {
        plant.handle_presence(p, true, SEC).unwrap();
    }
    assert!(matches!(plant.poll(SEC).unwrap(), Some(PlantOutput::States { .. })));
    let controls = |step: u64| -> Vec<AgentControl> {
        (1..=4).map(|j| AgentControl { u: vec![0.1 * f64::from(j), -0.2], ..AgentControl::zero(step, j, 2) }).collect()
    };
    // Not in order of agents, of another step, of the wrong dimension: declined, nothing taken.
    let mut swapped = controls(0);
    swapped.swap(0, 1);
    let mut late = controls(0);
    late[2].step = 1;
    let mut wide = controls(0);
    wide[3].u.push(0.0);
    for mut bad in [swapped, late, wide, controls(0)[..3].to_vec()] {
        let before = bad.clone();
        assert!(!plant.take_controls(&mut bad));
        assert_eq!(bad, before);
    }
    // Nothing was taken; with one already in its slot the ladder takes the rest.
    let mut all = controls(0);
    assert!(plant.handle_control(1, None, &all[0]).accepted());
    assert!(!plant.take_controls(&mut all));
    assert_eq!(plant.handle_control(1, None, &all[0]), Verdict::Duplicate);
    let (mut plant, _, _) = machines(&s, timeouts);
    for p in peers_of_plant(4) {
        plant.handle_presence(p, true, SEC).unwrap();
    }
    assert!(matches!(plant.poll(SEC).unwrap(), Some(PlantOutput::States { .. })));
    let mut all = controls(0);
    assert!(plant.take_controls(&mut all));
    assert_eq!(plant.handle_control(2, None, &controls(0)[1]), Verdict::Duplicate);
    assert_eq!(plant.handle_control(2, None, &controls(1)[1]), Verdict::WrongStep { got: 1, want: 0 });
}

/// The engine's in-place paths (`step_in_place`, `take_controls`) give the
/// rows the slots give: every message delivered one by one through the
/// ladder, in a seeded order, for a 3-D shape, displacement-based control
/// and the delay-robust variant, besides the paper's law in the plane.
#[test]
fn the_engines_in_place_rows_are_the_slots_rows() {
    const OCTAHEDRON: &str = include_str!("../../../../scenarios/octahedron-3d.toml");
    const METHOD2: &str = include_str!("../../../../scenarios/hexagon-method2.toml");
    const ROBUST: &str = include_str!("../../../../scenarios/paper-robust-realtime.toml");
    for (name, text) in [("octahedron", OCTAHEDRON), ("method 2", METHOD2), ("robust", ROBUST)] {
        let s = short(text, 0.05);
        let reference = engine_rows(&s);
        assert_eq!(reference.len() as u64, s.steps + 1, "{name}");
        assert_ne!(reference.first(), reference.last(), "{name}: the formation moves");
        let rows = Net::new(&s, 7, 0.0).run();
        assert_eq!(rows, reference, "{name}: the slots' rows, byte for byte");
    }
}
