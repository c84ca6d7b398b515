//! `[network]` on real links (real-time runs): each receiving process draws,
//! for every message of a link the model names, whether it is lost and how
//! long it is held back, from the same seeded streams as the in-process model
//! ([`formation_core::network::LinkStream`]), on top of what the link itself
//! adds.
//!
//! The draw is the receiver's, not the publisher's: one publication reaches
//! many receivers (the plant's batch goes to every agent process), and the
//! model's links are independent per receiver, so only the receiving side
//! can give each link instance its own stream.

use super::inbox::Event;
use crate::output::Injected;
use formation_core::network::{Link, LinkStream, NetworkSpec};
use std::collections::BTreeMap;
use std::time::Duration;

/// The impairment one process injects on what it receives.
pub(super) struct Injector {
    network: NetworkSpec,
    streams: BTreeMap<(Link, u64), LinkStream>,
    /// Held-back messages by (due, arrival order).
    queue: BTreeMap<(Duration, u64), Event>,
    seq: u64,
    counts: Injected,
}

impl Injector {
    pub(super) fn new(network: NetworkSpec) -> Self {
        Self { network, streams: BTreeMap::new(), queue: BTreeMap::new(), seq: 0, counts: Injected::default() }
    }

    /// A message of instance `instance` of `link` arrived at `now`: handed
    /// back when it is usable at once, else dropped or held back.
    pub(super) fn admit(&mut self, link: Link, instance: u64, event: Event, now: Duration) -> Option<Event> {
        let network = &self.network;
        let stream = self.streams.entry((link, instance)).or_insert_with(|| LinkStream::new(network, link, instance));
        self.counts.arrived += 1;
        let Some(latency) = stream.draw() else {
            self.counts.dropped += 1;
            return None;
        };
        if latency <= 0.0 {
            return Some(event);
        }
        self.counts.delayed += 1;
        self.seq += 1;
        self.queue.insert((now + Duration::from_secs_f64(latency), self.seq), event);
        None
    }

    /// When the next held-back message is due.
    pub(super) fn next_due(&self) -> Option<Duration> {
        self.queue.keys().next().map(|(due, _)| *due)
    }

    /// The next held-back message due by `now`.
    pub(super) fn pop_due(&mut self, now: Duration) -> Option<Event> {
        let (&key, _) = self.queue.iter().next().filter(|((due, _), _)| *due <= now)?;
        self.queue.remove(&key)
    }

    /// Logs what `process` injected.
    pub(super) fn log(&self, process: &str) {
        let c = &self.counts;
        tracing::info!(arrived = c.arrived, dropped = c.dropped, delayed = c.delayed, "{process}: [network] injected");
    }

    /// What was injected so far.
    pub(super) fn counts(&self) -> &Injected {
        &self.counts
    }
}
