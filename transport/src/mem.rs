//! In-process backend: for tests and `--transport mem` (agents as threads of one process).
//!
//! A [`MemTransport`] is a handle on one bus; clones share it (hand one clone to each
//! in-process agent). Every subscriber has its own bounded queue: a full queue drops its oldest
//! message and counts it. One condition variable per bus wakes [`crate::wait_any`].

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, Weak};

use crate::{
    BackendKind, Encoding, Publisher, Qos, Signal, Subscriber, Topic, Transport, TransportError, WaitHandle, WaitInner,
    check_depth, check_payload,
};

#[derive(Debug, Default)]
struct Queue {
    items: VecDeque<Vec<u8>>,
    dropped: u64,
}

#[derive(Debug)]
struct SubState {
    depth: usize,
    queue: Mutex<Queue>,
}

#[derive(Debug, Default)]
struct TopicState {
    subscribers: Mutex<Vec<Weak<SubState>>>,
    publishers: AtomicUsize,
}

#[derive(Debug, Default)]
struct Bus {
    topics: Mutex<HashMap<String, Arc<TopicState>>>,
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
        topics.entry(topic.key().to_string()).or_default().clone()
    }
}

impl Transport for MemTransport {
    fn kind(&self) -> BackendKind {
        BackendKind::Mem
    }

    fn publisher(&self, topic: &Topic, _qos: Qos) -> Result<Box<dyn Publisher>, TransportError> {
        let state = self.topic_state(topic);
        state.publishers.fetch_add(1, Ordering::SeqCst);
        Ok(Box::new(MemPublisher {
            topic: topic.clone(),
            state,
            signal: self.bus.signal.clone(),
        }))
    }

    fn subscriber(&self, topic: &Topic, depth: usize) -> Result<Box<dyn Subscriber>, TransportError> {
        check_depth(depth)?;
        let state = self.topic_state(topic);
        let sub = Arc::new(SubState {
            depth,
            queue: Mutex::new(Queue::default()),
        });
        state
            .subscribers
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(Arc::downgrade(&sub));
        Ok(Box::new(MemSubscriber {
            topic: topic.clone(),
            topic_state: state,
            sub,
            signal: self.bus.signal.clone(),
        }))
    }
}

#[derive(Debug)]
struct MemPublisher {
    topic: Topic,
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
            let mut q = sub.queue.lock().unwrap_or_else(|e| e.into_inner());
            if q.items.len() >= sub.depth {
                q.items.pop_front();
                q.dropped += 1;
            }
            q.items.push_back(bytes.to_vec());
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
    topic_state: Arc<TopicState>,
    sub: Arc<SubState>,
    signal: Arc<Signal>,
}

impl Subscriber for MemSubscriber {
    fn topic(&self) -> &Topic {
        &self.topic
    }

    fn try_recv(&mut self) -> Result<Option<Vec<u8>>, TransportError> {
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

    fn publishers(&mut self) -> Result<usize, TransportError> {
        Ok(self.topic_state.publishers.load(Ordering::SeqCst))
    }

    fn wait_handle(&self) -> WaitHandle<'_> {
        WaitHandle(WaitInner::Signal(&self.signal))
    }
}
