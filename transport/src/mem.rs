//! In-process backend: for tests and `--transport mem` (agents as threads of one process).
//!
//! A [`MemTransport`] is a handle on one bus; clones share it (hand one clone to each
//! in-process agent). Every subscriber has its own bounded queue: a full queue drops its oldest
//! message and counts it. One condition variable per bus wakes [`crate::wait_any`]. A pattern
//! subscriber is registered on every matching topic, those that exist and those created later.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, Weak};

use crate::{
    Admit, BackendKind, Encoding, Publisher, Qos, Signal, Subscriber, Topic, Transport, TransportError, WaitHandle,
    WaitInner, check_depth, check_payload, check_publishable,
};

#[derive(Debug, Default)]
struct Queue {
    /// Each message with the key it was published under.
    items: VecDeque<crate::Keyed>,
    dropped: u64,
    refused: u64,
}

struct SubState {
    depth: usize,
    queue: Mutex<Queue>,
    admit: Option<Admit>,
}

impl std::fmt::Debug for SubState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SubState")
            .field("depth", &self.depth)
            .finish_non_exhaustive()
    }
}

#[derive(Debug, Default)]
struct TopicState {
    subscribers: Mutex<Vec<Weak<SubState>>>,
    publishers: AtomicUsize,
}

#[derive(Debug, Default)]
struct Bus {
    topics: Mutex<HashMap<String, Arc<TopicState>>>,
    patterns: Mutex<Vec<(Topic, Weak<SubState>)>>,
    signal: Arc<Signal>,
}

/// The in-process backend (cheap to clone; clones share one bus).
#[derive(Debug, Clone, Default)]
pub struct MemTransport {
    bus: Arc<Bus>,
}

impl MemTransport {
    /// A new, empty bus.
    pub fn new() -> Self {
        Self::default()
    }

    fn topic_state(&self, topic: &Topic) -> Arc<TopicState> {
        let mut topics = self.bus.topics.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(state) = topics.get(topic.key()) {
            return state.clone();
        }
        let state = Arc::new(TopicState::default());
        let mut patterns = self.bus.patterns.lock().unwrap_or_else(|e| e.into_inner());
        patterns.retain(|(_, w)| w.strong_count() > 0);
        let matching = patterns.iter().filter(|(p, _)| p.matches(topic.key()));
        lock(&state.subscribers).extend(matching.map(|(_, w)| w.clone()));
        topics.insert(topic.key().to_string(), state.clone());
        state
    }

    /// Registers a pattern subscriber on the matching topics, now and later.
    fn add_pattern(&self, pattern: &Topic, sub: &Arc<SubState>) {
        let topics = self.bus.topics.lock().unwrap_or_else(|e| e.into_inner());
        for (_, state) in topics.iter().filter(|(k, _)| pattern.matches(k)) {
            lock(&state.subscribers).push(Arc::downgrade(sub));
        }
        lock(&self.bus.patterns).push((pattern.clone(), Arc::downgrade(sub)));
    }

    /// The keys matching `pattern` with their live publishers (at least one), sorted.
    fn live_keys(&self, pattern: &Topic) -> Vec<(String, usize)> {
        let topics = self.bus.topics.lock().unwrap_or_else(|e| e.into_inner());
        let mut keys: Vec<(String, usize)> = topics
            .iter()
            .filter(|(k, _)| pattern.matches(k))
            .map(|(k, st)| (k.clone(), st.publishers.load(Ordering::SeqCst)))
            .filter(|(_, n)| *n > 0)
            .collect();
        keys.sort();
        keys
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Transport for MemTransport {
    fn kind(&self) -> BackendKind {
        BackendKind::Mem
    }

    fn publisher(&self, topic: &Topic, _qos: Qos) -> Result<Box<dyn Publisher>, TransportError> {
        check_publishable(topic)?;
        let state = self.topic_state(topic);
        state.publishers.fetch_add(1, Ordering::SeqCst);
        Ok(Box::new(MemPublisher {
            topic: topic.clone(),
            key: topic.key().into(),
            state,
            signal: self.bus.signal.clone(),
        }))
    }

    fn subscriber(&self, topic: &Topic, depth: usize) -> Result<Box<dyn Subscriber>, TransportError> {
        self.subscribe(topic, depth, None)
    }

    fn subscriber_admitting(
        &self,
        topic: &Topic,
        depth: usize,
        admit: Admit,
    ) -> Result<Box<dyn Subscriber>, TransportError> {
        self.subscribe(topic, depth, Some(admit))
    }
}

impl MemTransport {
    fn subscribe(
        &self,
        topic: &Topic,
        depth: usize,
        admit: Option<Admit>,
    ) -> Result<Box<dyn Subscriber>, TransportError> {
        check_depth(depth)?;
        let sub = Arc::new(SubState {
            depth,
            queue: Mutex::new(Queue::default()),
            admit,
        });
        let topic_state = match topic.is_pattern() {
            true => {
                self.add_pattern(topic, &sub);
                None
            }
            false => {
                let state = self.topic_state(topic);
                lock(&state.subscribers).push(Arc::downgrade(&sub));
                Some(state)
            }
        };
        Ok(Box::new(MemSubscriber {
            topic: topic.clone(),
            topic_state,
            bus: self.clone(),
            sub,
            signal: self.bus.signal.clone(),
        }))
    }
}

#[derive(Debug)]
struct MemPublisher {
    topic: Topic,
    /// The topic's key, shared by the messages queued (no copy per message).
    key: Arc<str>,
    state: Arc<TopicState>,
    signal: Arc<Signal>,
}

impl Publisher for MemPublisher {
    fn topic(&self) -> &Topic {
        &self.topic
    }

    fn send_as(&mut self, bytes: &[u8], _encoding: Encoding) -> Result<(), TransportError> {
        check_payload(bytes)?;
        let mut subs = self.state.subscribers.lock().unwrap_or_else(|e| e.into_inner());
        subs.retain(|w| w.strong_count() > 0);
        for sub in subs.iter().filter_map(Weak::upgrade) {
            let admitted = sub.admit.as_ref().is_none_or(|admit| admit(bytes));
            let mut q = sub.queue.lock().unwrap_or_else(|e| e.into_inner());
            if !admitted {
                q.refused += 1;
                continue;
            }
            if q.items.len() >= sub.depth {
                q.items.pop_front();
                q.dropped += 1;
            }
            q.items.push_back((Arc::clone(&self.key), bytes.to_vec()));
        }
        drop(subs);
        self.signal.notify();
        Ok(())
    }

    fn has_subscribers(&self) -> Result<bool, TransportError> {
        let subs = self.state.subscribers.lock().unwrap_or_else(|e| e.into_inner());
        Ok(subs.iter().any(|w| w.strong_count() > 0))
    }
}

impl Drop for MemPublisher {
    fn drop(&mut self) {
        self.state.publishers.fetch_sub(1, Ordering::SeqCst);
        self.signal.notify();
    }
}

#[derive(Debug)]
struct MemSubscriber {
    topic: Topic,
    /// `None` for a pattern.
    topic_state: Option<Arc<TopicState>>,
    bus: MemTransport,
    sub: Arc<SubState>,
    signal: Arc<Signal>,
}

impl Subscriber for MemSubscriber {
    fn topic(&self) -> &Topic {
        &self.topic
    }

    fn try_recv_keyed(&mut self) -> Result<Option<crate::Keyed>, TransportError> {
        Ok(self
            .sub
            .queue
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .items
            .pop_front())
    }

    fn has_pending(&self) -> Result<bool, TransportError> {
        Ok(!self
            .sub
            .queue
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .items
            .is_empty())
    }

    fn dropped(&self) -> u64 {
        self.sub.queue.lock().unwrap_or_else(|e| e.into_inner()).dropped
    }

    fn refused(&self) -> u64 {
        self.sub.queue.lock().unwrap_or_else(|e| e.into_inner()).refused
    }

    fn publishers(&mut self) -> Result<usize, TransportError> {
        Ok(match &self.topic_state {
            Some(state) => state.publishers.load(Ordering::SeqCst),
            None => self.bus.live_keys(&self.topic).iter().map(|(_, n)| n).sum(),
        })
    }

    fn live_keys(&mut self) -> Result<Vec<String>, TransportError> {
        Ok(self.bus.live_keys(&self.topic).into_iter().map(|(k, _)| k).collect())
    }

    fn wait_handle(&self) -> WaitHandle<'_> {
        WaitHandle(WaitInner::Signal(&self.signal))
    }
}
