//! A process's inbox: Zenoh callbacks forward into it without ever blocking,
//! in two lanes so that a flood cannot cost a genuine message its place.

use crate::keys::{Process, Topic};
use std::collections::BTreeSet;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, RwLock};
use std::time::Duration;
use zenoh::query::Query;

/// What the callbacks forward to a process's thread.
pub(super) enum Event {
    Data {
        topic: Topic,
        msg: Inbound,
        /// Came in the trusted lane.
        trusted: bool,
    },
    Alive {
        process: Process,
        present: bool,
    },
    Join {
        process: Process,
        query: Query,
    },
}

/// One data message as it arrived.
pub(super) struct Inbound {
    pub(super) key: String,
    pub(super) encoding: String,
    pub(super) payload: Vec<u8>,
    /// The sending session's id, from the sample's attachment.
    pub(super) sender: Option<String>,
    /// When it was published (real-time runs stamp every put), on the
    /// sender's wall clock.
    pub(super) stamp: Option<std::time::SystemTime>,
}

/// Room for messages from unknown senders (and join requests): far above
/// what a lockstep step has in flight, small enough to bound memory under a
/// flood. Past it a message is dropped and counted.
pub(super) const SUSPECT_QUEUE: usize = 4096;

/// Room for messages from the run's own sessions: a lockstep run has at most
/// a few per process and step in flight, so this never fills unless a
/// trusted session itself floods (or its id is spoofed); then it bounds memory too.
pub(super) const TRUSTED_QUEUE: usize = 1 << 16;

/// The sessions of the run's processes, as far as this process knows them.
pub(super) type Trusted = Arc<RwLock<BTreeSet<String>>>;

/// The sending side of a process's inbox, held by its Zenoh callbacks. It
/// never blocks (Zenoh runs a session's own liveliness callbacks on the thread
/// that declares or drops a token, which may be the process's own thread).
/// Data from a trusted session goes in the trusted lane, everything else in
/// the suspect lane; each lane has its own bound. Liveliness events, a
/// handful per process and each one decisive (a barrier, a death), always
/// get through.
#[derive(Clone)]
pub(super) struct InboxSender {
    tx: Sender<Event>,
    lanes: Arc<Lanes>,
    trusted: Trusted,
}

/// Waiting messages and drops, per lane.
#[derive(Default)]
struct Lanes {
    suspect: AtomicUsize,
    trusted: AtomicUsize,
    suspect_overflow: AtomicU64,
    trusted_overflow: AtomicU64,
}

impl InboxSender {
    pub(super) fn deliver(&self, mut event: Event) {
        let lane = match &mut event {
            Event::Alive { .. } => None,
            Event::Join { .. } => Some(false),
            Event::Data { msg, trusted, .. } => {
                let known = msg.sender.as_ref().is_some_and(|s| self.trusted.read().is_ok_and(|t| t.contains(s)));
                *trusted = known;
                Some(known)
            }
        };
        if let Some(trusted) = lane {
            let (queued, overflow, cap) = if trusted {
                (&self.lanes.trusted, &self.lanes.trusted_overflow, TRUSTED_QUEUE)
            } else {
                (&self.lanes.suspect, &self.lanes.suspect_overflow, SUSPECT_QUEUE)
            };
            if queued.load(Ordering::Relaxed) >= cap {
                overflow.fetch_add(1, Ordering::Relaxed);
                return;
            }
            queued.fetch_add(1, Ordering::Relaxed);
        }
        let _ = self.tx.send(event);
    }
}

/// The receiving side, owned by the process's thread.
pub(super) struct Inbox {
    rx: Receiver<Event>,
    lanes: Arc<Lanes>,
    trusted: Trusted,
}

impl Inbox {
    pub(super) fn new() -> (InboxSender, Inbox) {
        let (tx, rx) = mpsc::channel();
        let lanes = Arc::new(Lanes::default());
        let trusted = Trusted::default();
        (InboxSender { tx, lanes: lanes.clone(), trusted: trusted.clone() }, Inbox { rx, lanes, trusted })
    }

    pub(super) fn recv_timeout(&self, timeout: Duration) -> Result<Event, RecvTimeoutError> {
        let event = self.rx.recv_timeout(timeout)?;
        match &event {
            Event::Alive { .. } => {}
            Event::Data { trusted: true, .. } => {
                self.lanes.trusted.fetch_sub(1, Ordering::Relaxed);
            }
            _ => {
                self.lanes.suspect.fetch_sub(1, Ordering::Relaxed);
            }
        }
        Ok(event)
    }

    /// From now on, data from session `zid` goes in the trusted lane.
    pub(super) fn trust(&self, zid: &str) {
        if let Ok(mut t) = self.trusted.write() {
            t.insert(zid.to_string());
        }
    }

    /// Messages dropped so far on a full lane (both lanes).
    pub(super) fn overflow(&self) -> u64 {
        self.lanes.suspect_overflow.load(Ordering::Relaxed) + self.lanes.trusted_overflow.load(Ordering::Relaxed)
    }

    /// Messages from trusted sessions dropped so far (0 unless a trusted
    /// session floods or is spoofed).
    pub(super) fn trusted_overflow(&self) -> u64 {
        self.lanes.trusted_overflow.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(sender: &str) -> Event {
        Event::Data {
            topic: Topic::Broadcast,
            msg: Inbound {
                key: "k".into(),
                encoding: String::new(),
                payload: vec![],
                sender: Some(sender.into()),
                stamp: None,
            },
            trusted: false,
        }
    }

    #[test]
    fn a_flood_of_strangers_never_costs_a_trusted_message_its_place() {
        let (tx, inbox) = Inbox::new();
        inbox.trust("plant");
        for _ in 0..SUSPECT_QUEUE + 3 {
            tx.deliver(data("rogue"));
        }
        assert_eq!(inbox.overflow(), 3, "strangers past their bound are counted and dropped");
        tx.deliver(data("plant"));
        tx.deliver(Event::Alive { process: Process::Leader, present: false });
        assert_eq!(inbox.overflow(), 3, "the trusted message and the liveliness event got in");
        let mut trusted = 0;
        let mut alive = 0;
        let mut received = 0;
        while let Ok(e) = inbox.recv_timeout(Duration::ZERO) {
            received += 1;
            trusted += matches!(e, Event::Data { trusted: true, .. }) as usize;
            alive += matches!(e, Event::Alive { .. }) as usize;
        }
        assert_eq!((received, trusted, alive), (SUSPECT_QUEUE + 2, 1, 1));
        tx.deliver(data("rogue"));
        assert_eq!(inbox.overflow(), 3, "draining makes room again");
        assert_eq!(inbox.trusted_overflow(), 0);
    }
}
