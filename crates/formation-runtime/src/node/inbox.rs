//! A process's inbox: Zenoh callbacks forward into it without ever blocking.

use crate::keys::{Process, Topic};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::Arc;
use std::time::Duration;
use zenoh::query::Query;

/// What the callbacks forward to a process's thread.
pub(super) enum Event {
    Data { topic: Topic, key: String, encoding: String, payload: Vec<u8> },
    Alive { process: Process, present: bool },
    Join { process: Process, query: Query },
}

/// Capacity of a process's inbox: far above the handful of messages a
/// lockstep step has in flight, small enough to bound memory under a flood.
pub(super) const EVENT_QUEUE: usize = 4096;

/// The sending side of a process's inbox, held by its Zenoh callbacks. It
/// never blocks (Zenoh runs a session's own liveliness callbacks on the thread
/// that declares or drops a token, which may be the process's own thread).
/// Data and join messages are bounded: past [`EVENT_QUEUE`] waiting ones a
/// message is dropped and counted. Liveliness events, a handful per process
/// and each one decisive (a barrier, a death), always get through.
#[derive(Clone)]
pub(super) struct InboxSender {
    tx: Sender<Event>,
    queued: Arc<AtomicUsize>,
    overflow: Arc<AtomicU64>,
}

impl InboxSender {
    pub(super) fn deliver(&self, event: Event) {
        if !matches!(event, Event::Alive { .. }) {
            if self.queued.load(Ordering::Relaxed) >= EVENT_QUEUE {
                self.overflow.fetch_add(1, Ordering::Relaxed);
                return;
            }
            self.queued.fetch_add(1, Ordering::Relaxed);
        }
        let _ = self.tx.send(event);
    }
}

/// The receiving side, owned by the process's thread.
pub(super) struct Inbox {
    rx: Receiver<Event>,
    queued: Arc<AtomicUsize>,
    overflow: Arc<AtomicU64>,
}

impl Inbox {
    pub(super) fn new() -> (InboxSender, Inbox) {
        let (tx, rx) = mpsc::channel();
        let queued = Arc::new(AtomicUsize::new(0));
        let overflow = Arc::new(AtomicU64::new(0));
        (InboxSender { tx, queued: queued.clone(), overflow: overflow.clone() }, Inbox { rx, queued, overflow })
    }

    pub(super) fn recv_timeout(&self, timeout: Duration) -> Result<Event, RecvTimeoutError> {
        let event = self.rx.recv_timeout(timeout)?;
        if !matches!(event, Event::Alive { .. }) {
            self.queued.fetch_sub(1, Ordering::Relaxed);
        }
        Ok(event)
    }

    /// Data messages dropped so far on a full inbox.
    pub(super) fn overflow(&self) -> u64 {
        self.overflow.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_inbox_drops_data_but_never_liveliness() {
        let (tx, inbox) = Inbox::new();
        let data =
            || Event::Data { topic: Topic::Broadcast, key: "k".into(), encoding: String::new(), payload: vec![] };
        for _ in 0..EVENT_QUEUE + 3 {
            tx.deliver(data());
        }
        assert_eq!(inbox.overflow(), 3, "data past the bound is counted and dropped");
        tx.deliver(Event::Alive { process: Process::Leader, present: false });
        let mut alive = 0;
        let mut received = 0;
        while let Ok(e) = inbox.recv_timeout(Duration::ZERO) {
            received += 1;
            alive += matches!(e, Event::Alive { .. }) as usize;
        }
        assert_eq!((received, alive), (EVENT_QUEUE + 1, 1), "the liveliness event got through a full inbox");
        tx.deliver(data());
        assert_eq!(inbox.overflow(), 3, "draining makes room again");
    }
}
