//! coloc-transport: byte messages under names, between threads, processes and hosts.
//!
//! It knows nothing of what the bytes mean (the protocol crate, `coloc-proto`, does): a backend
//! moves opaque messages under a [`Topic`] key, with the delivery semantics below, checked for
//! every backend by `tests/conformance.rs`.
//!
//! - [`mem`]: in-process (threads);
//! - [`iceoryx2`] (cargo feature `iceoryx2`): shared memory between processes on one host;
//! - [`zenoh`] (cargo feature `zenoh`): TCP peers, for the field.
//!
//! # The interface
//!
//! ```text
//! Transport::publisher(&self, &Topic, Qos)     -> Box<dyn Publisher>
//! Transport::subscriber(&self, &Topic, depth)  -> Box<dyn Subscriber>
//! Publisher::send(&mut self, &[u8])            (at most MAX_PAYLOAD_BYTES)
//! Publisher::has_subscribers(&self)            (zenoh: matching status)
//! Subscriber::try_recv(&mut self)              -> Option<Vec<u8>>, never blocks
//! Subscriber::dropped(&self)                   -> messages lost, counted
//! Subscriber::publishers(&mut self)            -> live publishers of the topic (liveness)
//! wait_any(&[&dyn Subscriber], timeout)        -> true as soon as one has a message
//! recv_timeout(&mut dyn Subscriber, timeout)   -> Option<Vec<u8>>
//! wait_for_subscribers(&dyn Publisher, timeout), wait_for_publishers(..)  (setup helpers)
//! ```
//!
//! Semantics shared by every backend:
//!
//! - **Order**: messages of one publisher arrive in send order.
//! - **No history**: a subscriber gets only what is published after it exists (for zenoh:
//!   after its declaration reached the publisher's session — use [`wait_for_subscribers`];
//!   a message still on its way when the subscription was declared may also arrive).
//! - **Bounded queue**: each subscriber holds at most `depth` (1..=[`MAX_DEPTH`]) unread
//!   messages; when full, the **oldest** is dropped and counted in [`Subscriber::dropped`].
//!   Publishers never block on a slow subscriber; with [`Qos::Reliable`] a zenoh publisher may
//!   block on a congested *link* rather than drop.
//! - **Waiting is event-driven**: mem and zenoh wake a condition variable when a message is
//!   queued; iceoryx2 pairs each pub/sub service with an event service and blocks in a
//!   `WaitSet` (or the listener itself, for one subscriber). All subscribers passed to one
//!   [`wait_any`] must come from the same backend (for mem and zenoh: the same transport
//!   instance or its clones).
//! - **A vanished publisher** (process killed) causes no panic and no hang: waits time out, and
//!   [`Subscriber::publishers`] drops to zero (iceoryx2: after dead-node cleanup, which that
//!   call runs; zenoh: when the liveliness token disappears, within milliseconds of a kill).
//!
//! Ports are used from the thread that created them (iceoryx2 ports are not `Send`); the
//! [`mem::MemTransport`] and `zenoh::ZenohTransport` handles themselves are `Send + Sync`.

#![deny(missing_docs)]

#[cfg(feature = "zenoh")]
pub mod certs;
#[cfg(feature = "iceoryx2")]
pub mod iceoryx2;
pub mod mem;
mod options;
mod topic;
#[cfg(feature = "zenoh")]
pub mod zenoh;

use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

pub use options::{IceoryxOptions, ZenohMode, ZenohOptions, loopback_endpoint};
pub use topic::{Audience, MAX_CHUNK_LEN, MAX_KEY_LEN, Topic, TopicError, check_chunk};

/// Largest message a publisher accepts, bytes.
pub const MAX_PAYLOAD_BYTES: usize = 1 << 20;

/// What a publisher does when the network is congested (zenoh; the other backends never block).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Qos {
    /// Block the sender rather than drop: for messages that must arrive.
    Reliable,
    /// Drop under congestion: for messages a newer one supersedes (drops are still counted by
    /// the subscribers, from sequence gaps).
    Latest,
}

/// What a message's bytes are, for receivers that can be told (zenoh carries it as the sample's
/// `Encoding`; mem and iceoryx2 carry no metadata, and receivers there tell the formats apart by
/// their first bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Encoding {
    /// coloc's binary envelope (zenoh: `application/octet-stream`).
    Binary,
    /// UTF-8 JSON (zenoh: `application/json`).
    Json,
}

/// Largest subscriber queue depth any backend accepts.
pub const MAX_DEPTH: usize = 32;

/// Which backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BackendKind {
    /// [`mem`].
    Mem,
    /// [`iceoryx2`].
    Iceoryx2,
    /// [`zenoh`].
    Zenoh,
}

impl BackendKind {
    /// Every backend.
    pub const ALL: [BackendKind; 3] = [Self::Mem, Self::Iceoryx2, Self::Zenoh];

    /// `mem`, `iceoryx2` or `zenoh`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Mem => "mem",
            Self::Iceoryx2 => "iceoryx2",
            Self::Zenoh => "zenoh",
        }
    }
}

impl std::fmt::Display for BackendKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for BackendKind {
    type Err = TransportError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| TransportError::UnknownBackend(s.to_string()))
    }
}

/// The error type of the backends' own failures.
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// A transport failure.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// A bad topic key.
    #[error(transparent)]
    Topic(#[from] TopicError),
    /// The backend failed; the backend's own error is the source.
    #[error("{backend}: {context}")]
    Backend {
        /// Which backend.
        backend: BackendKind,
        /// What was being done.
        context: String,
        /// The backend's error.
        #[source]
        source: BoxError,
    },
    /// A transport name that is none of `mem`, `iceoryx2`, `zenoh`.
    #[error("unknown transport {0:?} (expected mem, iceoryx2 or zenoh)")]
    UnknownBackend(String),
    /// A backend this build was compiled without.
    #[error("this build has no {0} transport (cargo feature `{0}` of coloc-transport)")]
    NotCompiled(BackendKind),
    /// A zenoh configuration that cannot be used (a file that does not read or parse, a key
    /// that does not take its value); the cause is the source.
    #[error("zenoh configuration: {what}")]
    ZenohConfig {
        /// The file or key.
        what: String,
        /// Why.
        #[source]
        source: BoxError,
    },
    /// iceoryx2 services sized for no agent at all.
    #[error("iceoryx2: max_agents must be at least 1")]
    ZeroMaxAgents,
    /// A zenoh config key this build cannot honour (a link protocol or an authentication not
    /// compiled in, half a credential): refused at start rather than ignored.
    #[error("zenoh configuration: key {key}: {why}")]
    ZenohUnsupported {
        /// The key, `/`-separated.
        key: String,
        /// What this build does instead.
        why: String,
    },
    /// A zenoh key given both in the config file and as an option.
    #[error("zenoh {0} is set both in the config file and as an option")]
    ZenohConflict(&'static str),
    /// A message larger than [`MAX_PAYLOAD_BYTES`].
    #[error("message of {len} bytes exceeds the {max}-byte limit")]
    PayloadTooLarge {
        /// Its size.
        len: usize,
        /// The limit.
        max: usize,
    },
    /// A subscriber depth outside 1..=[`MAX_DEPTH`].
    #[error("subscriber depth {depth} is outside 1..={max}")]
    BadDepth {
        /// Requested.
        depth: usize,
        /// [`MAX_DEPTH`].
        max: usize,
    },
    /// A publisher on a pattern.
    #[error("cannot publish on the pattern {0:?}: a publisher needs one topic")]
    PatternPublisher(String),
    /// A backend without pattern subscriptions.
    #[error("{0} has no pattern subscriptions (topic {1:?}); use mem or zenoh")]
    NoPatterns(BackendKind, String),
    /// [`wait_any`] was given subscribers of different backends or transport instances.
    #[error("wait_any needs subscribers of one backend (and, for mem/zenoh, one transport instance)")]
    MixedWait,
}

#[cfg(any(feature = "iceoryx2", feature = "zenoh"))]
impl TransportError {
    /// A backend failure while doing `context`.
    pub(crate) fn backend<E: Into<BoxError>>(
        backend: BackendKind,
        context: impl Into<String>,
    ) -> impl FnOnce(E) -> Self {
        let context = context.into();
        move |e| Self::Backend {
            backend,
            context,
            source: e.into(),
        }
    }
}

/// Creates publishers and subscribers of one backend.
pub trait Transport: std::fmt::Debug {
    /// Which backend this is.
    fn kind(&self) -> BackendKind;
    /// A publisher on `topic`; `qos` says what to do under network congestion. A pattern is
    /// refused ([`TransportError::PatternPublisher`]).
    fn publisher(&self, topic: &Topic, qos: Qos) -> Result<Box<dyn Publisher>, TransportError>;
    /// A subscriber on `topic` holding at most `depth` unread messages (oldest dropped first).
    /// A pattern ([`Topic::pattern`]) subscribes to every matching topic, present and future
    /// (mem, zenoh; iceoryx2 refuses it with [`TransportError::NoPatterns`]).
    fn subscriber(&self, topic: &Topic, depth: usize) -> Result<Box<dyn Subscriber>, TransportError>;
    /// [`Transport::subscriber`], with `admit` judging each message as it arrives, before it
    /// takes a place in the queue: one it refuses is counted ([`Subscriber::refused`]) and can
    /// never push out one it admits, so a flood of garbage costs CPU, not messages (mem,
    /// zenoh). iceoryx2 keeps one queue per publisher and subscriber pair, so a flooding
    /// publisher only ever pushes out its own messages; there every message is admitted and
    /// judged when read.
    fn subscriber_admitting(
        &self,
        topic: &Topic,
        depth: usize,
        admit: Admit,
    ) -> Result<Box<dyn Subscriber>, TransportError> {
        let _ = admit;
        self.subscriber(topic, depth)
    }
}

/// Whether a message may enter a subscriber's queue ([`Transport::subscriber_admitting`]).
pub type Admit = Arc<dyn Fn(&[u8]) -> bool + Send + Sync>;

/// Sends byte messages on one topic.
pub trait Publisher: std::fmt::Debug {
    /// The topic.
    fn topic(&self) -> &Topic;
    /// Sends one message to every current subscriber. Never blocks on a slow subscriber.
    fn send(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        self.send_as(bytes, Encoding::Binary)
    }
    /// [`Publisher::send`], saying what the bytes are (see [`Encoding`]).
    fn send_as(&mut self, bytes: &[u8], encoding: Encoding) -> Result<(), TransportError>;
    /// Whether at least one subscriber is currently known to this publisher.
    fn has_subscribers(&self) -> Result<bool, TransportError>;
}

/// A received message and the key it was published under (shared, not copied per message).
pub type Keyed = (Arc<str>, Vec<u8>);

/// Receives byte messages of one topic.
pub trait Subscriber: std::fmt::Debug {
    /// The topic.
    fn topic(&self) -> &Topic;
    /// The oldest unread message, if any; never blocks.
    fn try_recv(&mut self) -> Result<Option<Vec<u8>>, TransportError> {
        Ok(self.try_recv_keyed()?.map(|(_, bytes)| bytes))
    }
    /// The oldest unread message and the key it was published under (for a pattern subscriber,
    /// the matching topic's key), if any; never blocks.
    fn try_recv_keyed(&mut self) -> Result<Option<crate::Keyed>, TransportError>;
    /// Whether [`Subscriber::try_recv`] would return a message now.
    fn has_pending(&self) -> Result<bool, TransportError>;
    /// Messages lost so far: dropped from a full queue (and, for iceoryx2 and zenoh, gaps in a
    /// publisher's sequence).
    fn dropped(&self) -> u64;
    /// Messages its `admit` refused on arrival ([`Transport::subscriber_admitting`]).
    fn refused(&self) -> u64 {
        0
    }
    /// Live publishers of the topic that this subscriber can see. A killed publisher process
    /// stops counting (iceoryx2: this call runs dead-node cleanup first).
    fn publishers(&mut self) -> Result<usize, TransportError>;
    /// The keys of the topics this subscriber matches that have a live publisher (sorted): the
    /// presence of each publisher under a pattern.
    fn live_keys(&mut self) -> Result<Vec<String>, TransportError> {
        Ok(match self.publishers()? {
            0 => Vec::new(),
            _ => vec![self.topic().key().to_string()],
        })
    }
    /// What [`wait_any`] blocks on (opaque).
    fn wait_handle(&self) -> WaitHandle<'_>;
}

/// What a subscriber offers [`wait_any`] to block on. Opaque.
#[derive(Debug)]
pub struct WaitHandle<'a>(pub(crate) WaitInner<'a>);

#[derive(Debug)]
pub(crate) enum WaitInner<'a> {
    Signal(&'a Arc<Signal>),
    #[cfg(feature = "iceoryx2")]
    Iceoryx2(&'a iceoryx2::IceListener),
}

/// A wake-up counter with a condition variable (mem and zenoh backends).
#[derive(Debug, Default)]
pub(crate) struct Signal {
    generation: Mutex<u64>,
    cond: Condvar,
}

impl Signal {
    pub(crate) fn notify(&self) {
        let mut g = self.generation.lock().unwrap_or_else(|e| e.into_inner());
        *g = g.wrapping_add(1);
        drop(g);
        self.cond.notify_all();
    }

    fn generation(&self) -> u64 {
        *self.generation.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Blocks until the generation moves past `seen` or `deadline` passes.
    fn wait_past(&self, seen: u64, deadline: Instant) {
        let mut g = self.generation.lock().unwrap_or_else(|e| e.into_inner());
        while *g == seen {
            let now = Instant::now();
            if now >= deadline {
                return;
            }
            g = match self.cond.wait_timeout(g, deadline - now) {
                Ok((g, _)) => g,
                Err(e) => e.into_inner().0,
            };
        }
    }
}

fn any_pending(subs: &[&dyn Subscriber]) -> Result<bool, TransportError> {
    for s in subs {
        if s.has_pending()? {
            return Ok(true);
        }
    }
    Ok(false)
}

/// Blocks until at least one of `subs` has a message (`Ok(true)`) or `timeout` passes
/// (`Ok(false)`). Returns at once if one already has a message. Event-driven, no spinning.
pub fn wait_any(subs: &[&dyn Subscriber], timeout: Duration) -> Result<bool, TransportError> {
    let deadline = Instant::now() + timeout;
    let handles: Vec<WaitHandle<'_>> = subs.iter().map(|s| s.wait_handle()).collect();
    let Some(first) = handles.first() else {
        std::thread::sleep(timeout);
        return Ok(false);
    };
    match first.0 {
        WaitInner::Signal(signal) => {
            if !handles
                .iter()
                .all(|h| matches!(h.0, WaitInner::Signal(s) if Arc::ptr_eq(s, signal)))
            {
                return Err(TransportError::MixedWait);
            }
            loop {
                let seen = signal.generation();
                if any_pending(subs)? {
                    return Ok(true);
                }
                if Instant::now() >= deadline {
                    return Ok(false);
                }
                signal.wait_past(seen, deadline);
            }
        }
        #[cfg(feature = "iceoryx2")]
        WaitInner::Iceoryx2(_) => {
            let mut listeners = Vec::with_capacity(handles.len());
            for h in &handles {
                match h.0 {
                    WaitInner::Iceoryx2(l) => listeners.push(l),
                    WaitInner::Signal(_) => return Err(TransportError::MixedWait),
                }
            }
            iceoryx2::wait_listeners(&listeners, deadline, || any_pending(subs))
        }
    }
}

/// The next message of `sub`, waiting up to `timeout` for one.
pub fn recv_timeout(sub: &mut dyn Subscriber, timeout: Duration) -> Result<Option<Vec<u8>>, TransportError> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(m) = sub.try_recv()? {
            return Ok(Some(m));
        }
        let now = Instant::now();
        if now >= deadline || !wait_any(&[&*sub], deadline - now)? {
            return sub.try_recv();
        }
    }
}

/// Setup helper: polls (every millisecond) until `publisher` sees a subscriber or `timeout`
/// passes. Needed for zenoh, where a message sent before the subscriber's declaration arrived
/// is lost; harmless elsewhere.
pub fn wait_for_subscribers(publisher: &dyn Publisher, timeout: Duration) -> Result<bool, TransportError> {
    let deadline = Instant::now() + timeout;
    loop {
        if publisher.has_subscribers()? {
            return Ok(true);
        }
        if Instant::now() >= deadline {
            return Ok(false);
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// Setup helper: polls (every 2 ms) until `subscriber` sees at least `n` live publishers or
/// `timeout` passes; returns the last count.
pub fn wait_for_publishers(
    subscriber: &mut dyn Subscriber,
    n: usize,
    timeout: Duration,
) -> Result<usize, TransportError> {
    let deadline = Instant::now() + timeout;
    loop {
        let count = subscriber.publishers()?;
        if count >= n || Instant::now() >= deadline {
            return Ok(count);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

pub(crate) fn check_payload(bytes: &[u8]) -> Result<(), TransportError> {
    if bytes.len() > MAX_PAYLOAD_BYTES {
        return Err(TransportError::PayloadTooLarge {
            len: bytes.len(),
            max: MAX_PAYLOAD_BYTES,
        });
    }
    Ok(())
}

/// Refuses a pattern as a publisher's topic.
pub(crate) fn check_publishable(topic: &Topic) -> Result<(), TransportError> {
    match topic.is_pattern() {
        true => Err(TransportError::PatternPublisher(topic.key().to_string())),
        false => Ok(()),
    }
}

pub(crate) fn check_depth(depth: usize) -> Result<(), TransportError> {
    if depth == 0 || depth > MAX_DEPTH {
        return Err(TransportError::BadDepth { depth, max: MAX_DEPTH });
    }
    Ok(())
}

/// Counts losses from per-publisher sequence numbers (iceoryx2 and zenoh): a jump from `n` to
/// `n + k + 1` counts `k` lost messages. For the first message seen from a publisher,
/// `from_start` says whether the publisher is known to have started after the subscriber (then
/// messages `0..seq` were lost); otherwise it only sets the baseline (what was sent before the
/// subscriber existed is not a loss).
#[cfg(any(feature = "iceoryx2", feature = "zenoh"))]
#[derive(Debug, Default)]
pub(crate) struct GapCounter<K: std::hash::Hash + Eq> {
    last: std::collections::HashMap<K, u64>,
    lost: u64,
}

#[cfg(any(feature = "iceoryx2", feature = "zenoh"))]
impl<K: std::hash::Hash + Eq> GapCounter<K> {
    pub(crate) fn new() -> Self {
        Self {
            last: std::collections::HashMap::new(),
            lost: 0,
        }
    }

    pub(crate) fn observe(&mut self, publisher: K, seq: u64, from_start: bool) {
        match self.last.insert(publisher, seq) {
            Some(prev) if seq > prev => self.lost += seq - prev - 1,
            Some(_) => {}
            None if from_start => self.lost += seq,
            None => {}
        }
    }

    pub(crate) fn lost(&self) -> u64 {
        self.lost
    }
}

/// How to create a backend (for binaries choosing one at run time).
#[derive(Debug, Clone)]
pub enum BackendConfig {
    /// A fresh in-process bus (only useful within one process).
    Mem,
    /// iceoryx2 shared memory.
    Iceoryx2(IceoryxOptions),
    /// zenoh peers.
    Zenoh(ZenohOptions),
}

/// Opens the backend `config` describes ([`TransportError::NotCompiled`] for a backend this
/// build does not have).
pub fn open(config: &BackendConfig) -> Result<Box<dyn Transport>, TransportError> {
    Ok(match config {
        BackendConfig::Mem => Box::new(mem::MemTransport::new()),
        #[cfg(feature = "iceoryx2")]
        BackendConfig::Iceoryx2(o) => Box::new(iceoryx2::IceoryxTransport::new(o)?),
        #[cfg(feature = "zenoh")]
        BackendConfig::Zenoh(o) => Box::new(zenoh::ZenohTransport::new(o)?),
        #[cfg(not(feature = "iceoryx2"))]
        BackendConfig::Iceoryx2(_) => return Err(TransportError::NotCompiled(BackendKind::Iceoryx2)),
        #[cfg(not(feature = "zenoh"))]
        BackendConfig::Zenoh(_) => return Err(TransportError::NotCompiled(BackendKind::Zenoh)),
    })
}
