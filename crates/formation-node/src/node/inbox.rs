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
    /// An operator's live event request (`plant/event`), for the plant.
    Operator {
        query: Query,
    },
    /// An [`Inline`] handler finished or failed: the process's thread has
    /// something to look at.
    Wake,
}

/// Handles data events on the Zenoh thread that delivered them, so the
/// process's own thread is not woken for each (a wake-up per message is
/// most of what a lockstep step costs on a loaded host).
pub(super) trait Inline: Send + Sync {
    /// Handles `event` now, or hands it back (its state is busy, say) to go
    /// through the inbox. Called only while no data event waits there, so
    /// events keep their order.
    fn try_handle(&self, event: Event) -> Option<Event>;
}

/// Where a process installs its [`Inline`] handler, shared by every callback.
type InlineSlot = Arc<RwLock<Option<Arc<dyn Inline>>>>;

/// One data message as it arrived.
pub(super) struct Inbound {
    pub(super) key: String,
    pub(super) encoding: String,
    pub(super) payload: zenoh::bytes::ZBytes,
    /// The sending session's id, from the sample's attachment.
    pub(super) sender: Option<String>,
    /// When it was published (real-time runs stamp every put), on the
    /// sender's wall clock.
    pub(super) stamp: Option<std::time::SystemTime>,
}

impl Inbound {
    /// The payload's bytes: borrowed from Zenoh's receive buffer where the
    /// message arrived in one piece (always, below the fragment size).
    pub(super) fn bytes(&self) -> std::borrow::Cow<'_, [u8]> {
        self.payload.to_bytes()
    }

    /// Copies the payload out of Zenoh's receive buffer: a message that
    /// waits in the inbox must not hold that buffer (the link would
    /// allocate a new one for its next read).
    /// A payload in fragments is joined once here too, not at each read.
    fn detach(&mut self) {
        let owned = self.payload.to_bytes().into_owned();
        self.payload = zenoh::bytes::ZBytes::from(owned);
    }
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
    inline: InlineSlot,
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
            Event::Alive { .. } | Event::Wake => None,
            Event::Join { .. } | Event::Operator { .. } => Some(false),
            Event::Data { msg, trusted, .. } => {
                let known = msg.sender.as_ref().is_some_and(|s| self.trusted.read().is_ok_and(|t| t.contains(s)));
                *trusted = known;
                Some(known)
            }
        };
        if let (Event::Data { .. }, Ok(slot)) = (&event, self.inline.read()) {
            // Inline only while no data event waits: the process's thread
            // releases an event's place only once it has handled it.
            let waiting = self.lanes.trusted.load(Ordering::Acquire) + self.lanes.suspect.load(Ordering::Acquire);
            if let (Some(handler), 0) = (slot.as_ref(), waiting) {
                match handler.try_handle(event) {
                    None => return,
                    Some(back) => event = back,
                }
            }
        }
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
        if let Event::Data { msg, .. } = &mut event {
            msg.detach();
        }
        let _ = self.tx.send(event);
    }

    /// Wakes the process's thread (an [`Inline`] handler finished or failed).
    pub(super) fn wake(&self) {
        let _ = self.tx.send(Event::Wake);
    }
}

/// The receiving side, owned by the process's thread.
pub(super) struct Inbox {
    rx: Receiver<Event>,
    lanes: Arc<Lanes>,
    trusted: Trusted,
    inline: InlineSlot,
}

impl Inbox {
    pub(super) fn new() -> (InboxSender, Inbox) {
        let (tx, rx) = mpsc::channel();
        let lanes = Arc::new(Lanes::default());
        let trusted = Trusted::default();
        let inline = InlineSlot::default();
        let tx = InboxSender { tx, lanes: lanes.clone(), trusted: trusted.clone(), inline: inline.clone() };
        (tx, Inbox { rx, lanes, trusted, inline })
    }

    pub(super) fn recv_timeout(&self, timeout: Duration) -> Result<Event, RecvTimeoutError> {
        let event = self.recv_held(timeout)?;
        self.release(&event);
        Ok(event)
    }

    /// The next event if one waits, without blocking (the spinning end of
    /// a real-time tick's wait).
    pub(super) fn try_recv(&self) -> Option<Event> {
        let event = self.rx.try_recv().ok()?;
        self.release(&event);
        Some(event)
    }

    /// The next event, still holding its place in its lane: with an
    /// [`Inline`] handler, [`Inbox::release`] it once handled (under the
    /// handler's lock), so no later event overtakes it inline.
    pub(super) fn recv_held(&self, timeout: Duration) -> Result<Event, RecvTimeoutError> {
        self.rx.recv_timeout(timeout)
    }

    /// Gives up the lane place of an event from [`Inbox::recv_held`].
    pub(super) fn release(&self, event: &Event) {
        match event {
            Event::Alive { .. } | Event::Wake => {}
            Event::Data { trusted: true, .. } => {
                self.lanes.trusted.fetch_sub(1, Ordering::AcqRel);
            }
            _ => {
                self.lanes.suspect.fetch_sub(1, Ordering::AcqRel);
            }
        }
    }

    /// From now on, data events go to `handler` first (see [`Inline`]);
    /// `None` removes it (the process's thread takes them all again).
    pub(super) fn set_inline(&self, handler: Option<Arc<dyn Inline>>) {
        if let Ok(mut slot) = self.inline.write() {
            *slot = handler;
        }
    }

    /// The set of trusted sessions, shared (see `Wire::trust`).
    pub(super) fn trusted(&self) -> Trusted {
        self.trusted.clone()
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
                payload: zenoh::bytes::ZBytes::new(),
                sender: Some(sender.into()),
                stamp: None,
            },
            trusted: false,
        }
    }

    #[test]
    fn a_flood_of_strangers_never_costs_a_trusted_message_its_place() {
        let (tx, inbox) = Inbox::new();
        inbox.trusted().write().unwrap().insert("plant".into());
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

    /// Takes data inline unless told to be busy; records what it took.
    #[derive(Default)]
    struct Recorder {
        busy: std::sync::atomic::AtomicBool,
        taken: std::sync::Mutex<Vec<String>>,
    }

    impl Inline for Recorder {
        fn try_handle(&self, event: Event) -> Option<Event> {
            if self.busy.load(Ordering::Relaxed) {
                return Some(event);
            }
            if let Event::Data { msg, .. } = &event {
                self.taken.lock().unwrap().push(msg.sender.clone().unwrap_or_default());
            }
            None
        }
    }

    #[test]
    fn inline_handling_never_overtakes_an_event_waiting_in_the_inbox() {
        let (tx, inbox) = Inbox::new();
        let handler = Arc::new(Recorder::default());
        inbox.set_inline(Some(handler.clone()));
        tx.deliver(data("a"));
        handler.busy.store(true, Ordering::Relaxed);
        tx.deliver(data("b"));
        handler.busy.store(false, Ordering::Relaxed);
        // "b" waits in the inbox: "c" must queue behind it, not go inline.
        tx.deliver(data("c"));
        tx.deliver(Event::Alive { process: Process::Leader, present: true });
        assert_eq!(*handler.taken.lock().unwrap(), ["a"]);
        let sender = |e: &Event| match e {
            Event::Data { msg, .. } => msg.sender.clone().unwrap_or_default(),
            _ => "alive".into(),
        };
        let mut order = Vec::new();
        while let Ok(e) = inbox.recv_held(Duration::ZERO) {
            order.push(sender(&e));
            inbox.release(&e);
        }
        assert_eq!(order, ["b", "c", "alive"], "the inbox keeps its order; liveliness never goes inline");
        // Drained: inline again; removed: the inbox takes everything.
        tx.deliver(data("d"));
        inbox.set_inline(None);
        tx.deliver(data("e"));
        assert_eq!(*handler.taken.lock().unwrap(), ["a", "d"]);
        assert!(matches!(inbox.recv_timeout(Duration::ZERO), Ok(Event::Data { .. })));
    }
}
