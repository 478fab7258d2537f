//! Wire types, codec, topics and pub/sub backends (issue "Agents as processes").
//!
//! # Layers
//!
//! - [`wire`]: the plain serde structs that travel ([`wire::SensorBatch`],
//!   [`wire::BeliefSummary`], [`wire::Estimate`], [`wire::Control`]).
//! - [`codec`]: the versioned envelope (magic, schema version, kind, sender, sequence number,
//!   timestamp) around a bincode payload; the only file that names bincode. Bad bytes give a
//!   [`codec::CodecError`], never a panic.
//! - [`topics`]: the only place that builds topic names (`coloc/<run>/<agent>/<stream>` and
//!   `coloc/<run>/world/control`), as zenoh keys and iceoryx2 service names.
//! - Backends moving opaque byte messages, behind one small synchronous interface:
//!   [`mem`] (in-process), [`iceoryx2`] (shared memory between processes on one host) and
//!   [`zenoh`] (TCP peers, for the field).
//!
//! # The interface
//!
//! ```text
//! Transport::publisher(&self, &Topic)          -> Box<dyn Publisher>
//! Transport::subscriber(&self, &Topic, depth)  -> Box<dyn Subscriber>
//! Publisher::send(&mut self, &[u8])            (at most codec::MAX_MESSAGE_BYTES)
//! Publisher::has_subscribers(&self)            (zenoh: matching status)
//! Subscriber::try_recv(&mut self)              -> Option<Vec<u8>>, never blocks
//! Subscriber::dropped(&self)                   -> messages lost, counted
//! Subscriber::publishers(&mut self)            -> live publishers of the topic (liveness)
//! wait_any(&[&dyn Subscriber], timeout)        -> true as soon as one has a message
//! recv_timeout(&mut dyn Subscriber, timeout)   -> Option<Vec<u8>>
//! wait_for_subscribers(&dyn Publisher, timeout), wait_for_publishers(..)  (setup helpers)
//! ```
//!
//! [`MessagePublisher`] / [`MessageSubscriber`] wrap these ports at the message level: encode
//! with sender and sequence number on send, decode (skipping and counting bad bytes) on
//! receive, count bytes.
//!
//! Semantics shared by every backend (checked by `tests/conformance.rs`):
//!
//! - **Order**: messages of one publisher arrive in send order.
//! - **No history**: a subscriber gets only what is published after it exists (for zenoh:
//!   after its declaration reached the publisher's session — use [`wait_for_subscribers`]).
//! - **Bounded queue**: each subscriber holds at most `depth` (1..=[`MAX_DEPTH`]) unread
//!   messages; when full, the **oldest** is dropped and counted in [`Subscriber::dropped`].
//!   Publishers never block on a slow subscriber (zenoh may block on a congested *link* for
//!   the streams where [`topics::Stream::must_arrive`]).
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
//! [`mem::MemTransport`] and [`zenoh::ZenohTransport`] handles themselves are `Send + Sync`.

pub mod codec;
pub mod iceoryx2;
pub mod mem;
pub mod topics;
pub mod typed;
pub mod wire;
pub mod zenoh;

use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

pub use codec::{CodecError, Header, Message, MessageKind};
pub use topics::{Stream, Topic, TopicError};
pub use typed::{MessagePublisher, MessageSubscriber};

/// Largest subscriber queue depth any backend accepts.
pub const MAX_DEPTH: usize = 32;

/// Largest message a publisher accepts, bytes (the codec's envelope limit).
pub const MAX_PAYLOAD_BYTES: usize = codec::MAX_MESSAGE_BYTES;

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
            .ok_or_else(|| TransportError::Config(format!("unknown transport {s:?} (expected mem, iceoryx2 or zenoh)")))
    }
}

/// A transport failure.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TransportError {
    /// A bad topic token.
    #[error(transparent)]
    Topic(#[from] TopicError),
    /// A message that does not encode (typed ports).
    #[error(transparent)]
    Codec(#[from] CodecError),
    /// The backend failed.
    #[error("{backend}: {what}")]
    Backend {
        /// Which backend.
        backend: BackendKind,
        /// What failed, with the backend's own error.
        what: String,
    },
    /// A bad configuration (options, config file).
    #[error("transport configuration: {0}")]
    Config(String),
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
    /// [`wait_any`] was given subscribers of different backends or transport instances.
    #[error("wait_any needs subscribers of one backend (and, for mem/zenoh, one transport instance)")]
    MixedWait,
}

impl TransportError {
    pub(crate) fn backend(backend: BackendKind, what: impl Into<String>) -> Self {
        Self::Backend {
            backend,
            what: what.into(),
        }
    }
}

/// Creates publishers and subscribers of one backend.
pub trait Transport: std::fmt::Debug {
    /// Which backend this is.
    fn kind(&self) -> BackendKind;
    /// A publisher on `topic`.
    fn publisher(&self, topic: &Topic) -> Result<Box<dyn Publisher>, TransportError>;
    /// A subscriber on `topic` holding at most `depth` unread messages (oldest dropped first).
    fn subscriber(&self, topic: &Topic, depth: usize) -> Result<Box<dyn Subscriber>, TransportError>;
}

/// Sends byte messages on one topic.
pub trait Publisher: std::fmt::Debug {
    /// The topic.
    fn topic(&self) -> &Topic;
    /// Sends one message to every current subscriber. Never blocks on a slow subscriber.
    fn send(&mut self, bytes: &[u8]) -> Result<(), TransportError>;
    /// Whether at least one subscriber is currently known to this publisher.
    fn has_subscribers(&self) -> Result<bool, TransportError>;
}

/// Receives byte messages of one topic.
pub trait Subscriber: std::fmt::Debug {
    /// The topic.
    fn topic(&self) -> &Topic;
    /// The oldest unread message, if any; never blocks.
    fn try_recv(&mut self) -> Result<Option<Vec<u8>>, TransportError>;
    /// Whether [`Subscriber::try_recv`] would return a message now.
    fn has_pending(&self) -> Result<bool, TransportError>;
    /// Messages lost so far: dropped from a full queue (and, for iceoryx2 and zenoh, gaps in a
    /// publisher's sequence).
    fn dropped(&self) -> u64;
    /// Live publishers of the topic that this subscriber can see. A killed publisher process
    /// stops counting (iceoryx2: this call runs dead-node cleanup first).
    fn publishers(&mut self) -> Result<usize, TransportError>;
    /// What [`wait_any`] blocks on (opaque).
    fn wait_handle(&self) -> WaitHandle<'_>;
}

/// What a subscriber offers [`wait_any`] to block on. Opaque.
#[derive(Debug)]
pub struct WaitHandle<'a>(pub(crate) WaitInner<'a>);

#[derive(Debug)]
pub(crate) enum WaitInner<'a> {
    Signal(&'a Arc<Signal>),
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
#[derive(Debug, Default)]
pub(crate) struct GapCounter<K: std::hash::Hash + Eq> {
    last: std::collections::HashMap<K, u64>,
    lost: u64,
}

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
    Iceoryx2(iceoryx2::IceoryxOptions),
    /// zenoh peers.
    Zenoh(zenoh::ZenohOptions),
}

/// Opens the backend `config` describes.
pub fn open(config: &BackendConfig) -> Result<Box<dyn Transport>, TransportError> {
    Ok(match config {
        BackendConfig::Mem => Box::new(mem::MemTransport::new()),
        BackendConfig::Iceoryx2(o) => Box::new(iceoryx2::IceoryxTransport::new(o)?),
        BackendConfig::Zenoh(o) => Box::new(zenoh::ZenohTransport::new(o)?),
    })
}
