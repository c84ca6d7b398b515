//! The verdict ladder, once: where an inbound message for one sender lands.

use super::Verdict;
use crate::messages::{AgentControl, AgentState, LeaderBroadcast};

/// A message that belongs to one control step and carries vectors of the
/// space dimension.
pub(crate) trait StepMessage: Clone + PartialEq {
    /// The message's step k.
    fn step(&self) -> u64;
    /// Every vector has `dim` entries.
    fn dims_ok(&self, dim: usize) -> bool;
    /// An empty value to fill (reused across steps: no allocation per step).
    fn blank() -> Self;
}

impl StepMessage for AgentState {
    fn step(&self) -> u64 {
        self.step
    }
    fn dims_ok(&self, dim: usize) -> bool {
        self.p.len() == dim && self.v.len() == dim
    }
    fn blank() -> Self {
        AgentState { step: 0, t: 0.0, agent: 0, p: Vec::new(), v: Vec::new() }
    }
}

impl StepMessage for AgentControl {
    fn step(&self) -> u64 {
        self.step
    }
    fn dims_ok(&self, dim: usize) -> bool {
        self.u.len() == dim && self.s.len() == dim
    }
    fn blank() -> Self {
        AgentControl { step: 0, agent: 0, u: Vec::new(), s: Vec::new(), c: 0.0, w_norm: 0.0, ages: None }
    }
}

impl StepMessage for LeaderBroadcast {
    fn step(&self) -> u64 {
        self.step
    }
    fn dims_ok(&self, dim: usize) -> bool {
        self.e_r.len() == dim && self.e_r_dot.len() == dim && self.v_r.len() == dim
    }
    fn blank() -> Self {
        LeaderBroadcast { step: 0, t: 0.0, e_r: Vec::new(), e_r_dot: Vec::new(), v_r: Vec::new() }
    }
}

/// The id check that precedes the ladder: the payload's agent id must be the key's.
pub(crate) fn same_id(key: u32, got: u32) -> Result<(), Verdict> {
    if key == got {
        Ok(())
    } else {
        Err(Verdict::MismatchedId { key, got })
    }
}

/// Step-k inputs of several senders, stored contiguously (the plant hands
/// its controls to the recorder as one slice, an agent its neighbours' states
/// to its controller).
#[derive(Debug, Clone)]
pub(crate) struct Slots<M> {
    values: Vec<M>,
    full: Vec<bool>,
    missing: usize,
    /// The previous step's accepted messages, to tell a late copy
    /// (duplicate) from a late forgery (conflicting).
    prev: Vec<M>,
    prev_full: Vec<bool>,
    /// No `prev_full` is set (a [`Slots::clear`] of untouched slots then
    /// has nothing to do).
    prev_empty: bool,
}

impl<M: StepMessage> Slots<M> {
    pub(crate) fn new(n: usize) -> Self {
        Self {
            values: (0..n).map(|_| M::blank()).collect(),
            full: vec![false; n],
            missing: n,
            prev: (0..n).map(|_| M::blank()).collect(),
            prev_full: vec![false; n],
            prev_empty: true,
        }
    }

    /// One more sender, its slot empty (an agent that joins during the run).
    pub(crate) fn push(&mut self) {
        self.values.push(M::blank());
        self.full.push(false);
        self.missing += 1;
        self.prev.push(M::blank());
        self.prev_full.push(false);
    }

    /// The ladder: a late copy of the previous step's message (duplicate
    /// or conflicting), another wrong step, then wrong dimension, then a
    /// repeat (duplicate or conflicting), else accepted into slot `i`.
    pub(crate) fn offer(&mut self, i: usize, msg: &M, want: u64, dim: usize) -> Verdict {
        if msg.step() != want {
            if msg.step().checked_add(1) == Some(want) && self.prev_full[i] {
                return if &self.prev[i] == msg { Verdict::Duplicate } else { Verdict::Conflicting };
            }
            return Verdict::WrongStep { got: msg.step(), want };
        }
        if !msg.dims_ok(dim) {
            return Verdict::Malformed;
        }
        if self.full[i] {
            return if &self.values[i] == msg { Verdict::Duplicate } else { Verdict::Conflicting };
        }
        self.values[i].clone_from(msg);
        self.full[i] = true;
        self.missing -= 1;
        Verdict::Accepted
    }

    /// Real-time mode's rule, newest wins: accepted into slot `i` when the
    /// slot is empty or `msg` is of a later step than the one held (which it
    /// replaces); a repeat of the held step is a duplicate or conflicting,
    /// an older step is stale. A slot once filled stays filled.
    pub(crate) fn offer_newest(&mut self, i: usize, msg: &M, dim: usize) -> Verdict {
        if !msg.dims_ok(dim) {
            return Verdict::Malformed;
        }
        if self.full[i] {
            let held = self.values[i].step();
            if msg.step() == held {
                return if &self.values[i] == msg { Verdict::Duplicate } else { Verdict::Conflicting };
            }
            if msg.step() < held {
                return Verdict::Stale;
            }
        } else {
            self.full[i] = true;
            self.missing -= 1;
        }
        self.values[i].clone_from(msg);
        Verdict::Accepted
    }

    /// Every slot at once, from `values` (one per slot, each already judged
    /// acceptable; the slots must be [`Slots::untouched`]): swapped in, and
    /// `values` gets the slots' old contents, whose allocations it can reuse.
    pub(crate) fn swap_in(&mut self, values: &mut Vec<M>) {
        debug_assert!(self.untouched() && values.len() == self.values.len());
        std::mem::swap(&mut self.values, values);
        self.full.fill(true);
        self.missing = 0;
    }

    /// The step of the message in slot `i`, if it holds one.
    pub(crate) fn step_of(&self, i: usize) -> Option<u64> {
        self.full[i].then(|| self.values[i].step())
    }

    /// No slot holds a message of this step.
    pub(crate) fn untouched(&self) -> bool {
        self.missing == self.full.len()
    }

    /// Every slot holds this step's message.
    pub(crate) fn complete(&self) -> bool {
        self.missing == 0
    }

    /// Indices of the empty slots.
    pub(crate) fn empty(&self) -> impl Iterator<Item = usize> + '_ {
        self.full.iter().enumerate().filter(|(_, f)| !**f).map(|(i, _)| i)
    }

    /// The messages, valid when [`Slots::complete`].
    pub(crate) fn values(&self) -> &[M] {
        &self.values
    }

    /// Empties every slot for the next step (keeping the allocations); the
    /// step's messages become the previous step's.
    pub(crate) fn clear(&mut self) {
        let untouched = self.untouched();
        if untouched && self.prev_empty {
            return;
        }
        self.prev_empty = untouched;
        std::mem::swap(&mut self.values, &mut self.prev);
        std::mem::swap(&mut self.full, &mut self.prev_full);
        self.full.fill(false);
        self.missing = self.full.len();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn st(step: u64, x: f64) -> AgentState {
        AgentState { step, t: 0.0, agent: 1, p: vec![x, 0.0], v: vec![0.0, 0.0] }
    }

    #[test]
    fn the_ladder_in_order() {
        let mut s = Slots::<AgentState>::new(2);
        assert_eq!(s.offer(0, &st(4, 1.0), 3, 2), Verdict::WrongStep { got: 4, want: 3 });
        let mut bad = st(3, 1.0);
        bad.p.push(9.0);
        assert_eq!(s.offer(0, &bad, 3, 2), Verdict::Malformed);
        assert_eq!(s.offer(0, &st(3, 1.0), 3, 2), Verdict::Accepted);
        assert_eq!(s.offer(0, &st(3, 1.0), 3, 2), Verdict::Duplicate);
        assert_eq!(s.offer(0, &st(3, 2.0), 3, 2), Verdict::Conflicting);
        assert_eq!(s.values()[0], st(3, 1.0), "the first one stays");
        assert!(!s.complete());
        assert_eq!(s.empty().collect::<Vec<_>>(), vec![1]);
        assert_eq!(s.offer(1, &st(3, 5.0), 3, 2), Verdict::Accepted);
        assert!(s.complete());
        s.clear();
        // Step 4 now: late copies of step 3 are told apart, older ones are wrong steps.
        assert_eq!(s.offer(0, &st(3, 1.0), 4, 2), Verdict::Duplicate);
        assert_eq!(s.offer(1, &st(3, 6.0), 4, 2), Verdict::Conflicting);
        assert_eq!(s.offer(1, &st(2, 5.0), 4, 2), Verdict::WrongStep { got: 2, want: 4 });
        assert!(!s.complete());
        assert_eq!(s.empty().count(), 2);
        assert_eq!(same_id(3, 4), Err(Verdict::MismatchedId { key: 3, got: 4 }));
        // A step with nothing in it leaves nothing to tell late copies by
        // (its clear forgets step 3's messages): a step-4 message now is a
        // wrong step, not a forgery of step 3's slot.
        s.clear();
        assert!(s.untouched());
        assert_eq!(s.offer(0, &st(4, 1.0), 5, 2), Verdict::WrongStep { got: 4, want: 5 });
        s.clear();
        assert_eq!(s.offer(0, &st(4, 1.0), 6, 2), Verdict::WrongStep { got: 4, want: 6 });
        // And one that had is the previous step again.
        assert_eq!(s.offer(0, &st(6, 1.0), 6, 2), Verdict::Accepted);
        s.clear();
        assert_eq!(s.offer(0, &st(6, 1.0), 7, 2), Verdict::Duplicate);
        assert_eq!(s.offer(1, &st(6, 1.0), 7, 2), Verdict::WrongStep { got: 6, want: 7 });
    }
}
