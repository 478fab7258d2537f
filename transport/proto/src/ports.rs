//! Message-level ports over the byte-level ones: encode on send (filling the envelope's sender
//! and sequence number), decode on receive, count bytes and rejected messages.

use std::time::{Duration, Instant};

use std::collections::BTreeMap;
use std::sync::Arc;

use coloc_transport::{Admit, Encoding, Publisher, Subscriber, Topic, Transport, TransportError, wait_any};
use coloc_types::UserId;

use crate::codec::{self, CodecError, Header};
use crate::json::encode_json_into;
use crate::key::{MessageKey, TAG_LEN};
use crate::topics::{Origin, Stream, topic};
use crate::{Message, ProtoError};

/// How many of the latest envelopes a subscriber remembers to refuse their replays: at a
/// message per tick of 0.5 s, the last 34 minutes of a topic.
const REPLAY_WINDOW: usize = 4096;

/// Sends [`Message`]s on one topic with consecutive sequence numbers (from 0): binary
/// envelopes, or JSON ([`MessagePublisher::json`]).
#[derive(Debug)]
pub struct MessagePublisher {
    inner: Box<dyn Publisher>,
    sender: Origin,
    key: MessageKey,
    /// JSON: the agent whose topic this is, and the floor frame of estimates.
    json: Option<(UserId, String)>,
    next_seq: u64,
    buf: Vec<u8>,
    bytes_sent: u64,
    messages_sent: u64,
}

impl MessagePublisher {
    /// A publisher of `sender` on the `stream` topic of `scope` in run `run`, with the stream's
    /// quality of service, tagging its envelopes with `key`.
    pub fn open(
        transport: &dyn Transport,
        run: &str,
        scope: Origin,
        stream: Stream,
        sender: Origin,
        key: &MessageKey,
    ) -> Result<Self, ProtoError> {
        let inner = transport.publisher(&topic(run, scope, stream)?, stream.qos())?;
        Ok(Self::new(inner, sender, key))
    }

    /// Wraps `inner`; envelopes name `sender` and are tagged with `key`.
    pub fn new(inner: Box<dyn Publisher>, sender: Origin, key: &MessageKey) -> Self {
        Self {
            inner,
            sender,
            key: key.clone(),
            json: None,
            next_seq: 0,
            buf: Vec::with_capacity(512),
            bytes_sent: 0,
            messages_sent: 0,
        }
    }

    /// From now on, sends the JSON form of the messages (`crate::json`, encoding
    /// `application/json`) on the topic of `agent`, estimates in the floor frame `frame`.
    pub fn json(mut self, agent: UserId, frame: &str) -> Self {
        self.json = Some((agent, frame.to_string()));
        self
    }

    /// Encodes `msg` (envelope timestamp `stamp_ns`) and sends it; returns the encoded size.
    pub fn send(&mut self, msg: &Message, stamp_ns: u64) -> Result<usize, ProtoError> {
        let header = Header::for_message(msg, self.sender, self.next_seq, stamp_ns);
        self.buf.clear();
        match &self.json {
            Some((agent, frame)) => {
                encode_json_into(&header, msg, *agent, frame, &mut self.buf)?;
                self.inner.send_as(&self.buf, Encoding::Json)?;
            }
            None => {
                codec::encode_into(&header, msg, &self.key, &mut self.buf)?;
                self.inner.send(&self.buf)?;
            }
        }
        self.next_seq += 1;
        self.messages_sent += 1;
        self.bytes_sent += self.buf.len() as u64;
        Ok(self.buf.len())
    }

    /// Bytes sent so far (envelopes included).
    pub fn bytes_sent(&self) -> u64 {
        self.bytes_sent
    }

    /// Messages sent so far.
    pub fn messages_sent(&self) -> u64 {
        self.messages_sent
    }

    /// The byte-level publisher (for `has_subscribers`, `wait_for_subscribers`).
    pub fn inner(&self) -> &dyn Publisher {
        self.inner.as_ref()
    }
}

/// A byte-level subscriber for messages `key` takes. Under a secret key only what it verifies
/// may enter the queue, so a flood of anything else never pushes out a message that counts;
/// under the public key anyone can make a valid message, and everything is queued (and judged,
/// reason by reason, when read).
fn subscribe(
    transport: &dyn Transport,
    topic: &Topic,
    depth: usize,
    key: &MessageKey,
) -> Result<Box<dyn Subscriber>, TransportError> {
    if !key.is_secret() {
        return transport.subscriber(topic, depth);
    }
    let key = key.clone();
    let admit: Admit = Arc::new(move |bytes: &[u8]| codec::authentic(bytes, &key));
    transport.subscriber_admitting(topic, depth, admit)
}

/// Receives [`Message`]s on one topic, binary or JSON. Messages that do not decode are skipped
/// and counted ([`MessageSubscriber::rejected`], by reason in
/// [`MessageSubscriber::rejected_by_reason`], [`MessageSubscriber::last_error`]), never a panic.
#[derive(Debug)]
pub struct MessageSubscriber {
    inner: Box<dyn Subscriber>,
    key: MessageKey,
    /// Tags of the last [`REPLAY_WINDOW`] envelopes taken: one seen again is a replay.
    seen: std::collections::HashSet<[u8; TAG_LEN]>,
    seen_order: std::collections::VecDeque<[u8; TAG_LEN]>,
    rejected: u64,
    by_reason: BTreeMap<&'static str, u64>,
    last_error: Option<CodecError>,
    /// The envelope bytes of the messages taken.
    bytes_received: u64,
}

impl MessageSubscriber {
    /// A subscriber on the `stream` topic of `scope` in run `run`, holding at most `depth`
    /// unread messages, taking those `key` verifies.
    pub fn open(
        transport: &dyn Transport,
        run: &str,
        scope: Origin,
        stream: Stream,
        depth: usize,
        key: &MessageKey,
    ) -> Result<Self, ProtoError> {
        Ok(Self::new(
            subscribe(transport, &topic(run, scope, stream)?, depth, key)?,
            key,
        ))
    }

    /// A subscriber on the `stream` topics of every agent of run `run` (a pattern: mem and
    /// zenoh only).
    pub fn every_agent(
        transport: &dyn Transport,
        run: &str,
        stream: Stream,
        depth: usize,
        key: &MessageKey,
    ) -> Result<Self, ProtoError> {
        let pattern = crate::topics::every_agent(run, stream)?;
        Ok(Self::new(subscribe(transport, &pattern, depth, key)?, key))
    }

    /// Wraps `inner`; takes the messages `key` verifies.
    pub fn new(inner: Box<dyn Subscriber>, key: &MessageKey) -> Self {
        Self {
            inner,
            key: key.clone(),
            seen: std::collections::HashSet::new(),
            seen_order: std::collections::VecDeque::new(),
            rejected: 0,
            by_reason: BTreeMap::new(),
            last_error: None,
            bytes_received: 0,
        }
    }

    /// The next decodable message, if one is queued; never blocks. A message whose sender may
    /// not publish under its key ([`crate::topics::may_send_on`]: `coloc/RUN/2/belief` saying it
    /// is from agent 1, the world's control from an agent, an estimate of agent 2 from the
    /// world) is refused as `wrong-agent`: where the network does not check who publishes where
    /// (no access control), the key is the only claim the body can be held to.
    pub fn try_recv(&mut self) -> Result<Option<(Header, Message)>, ProtoError> {
        while let Some((key, bytes)) = self.inner.try_recv_keyed()? {
            match crate::json::decode_any(&bytes, &self.key) {
                Ok((h, m)) => {
                    let refusal = if !crate::topics::may_send_on(&key, h.sender) {
                        "wrong-agent"
                    } else if !self.first_time(&bytes) {
                        "replayed"
                    } else {
                        self.bytes_received += bytes.len() as u64;
                        return Ok(Some((h, m)));
                    };
                    self.rejected += 1;
                    *self.by_reason.entry(refusal).or_default() += 1;
                }
                Err(e) => {
                    self.rejected += 1;
                    *self.by_reason.entry(e.reason()).or_default() += 1;
                    self.last_error = Some(e);
                }
            }
        }
        Ok(None)
    }

    /// Whether an envelope's tag is new to this subscriber (and now remembered): a valid
    /// envelope sent again, by an outsider who recorded it, is refused as `replayed` (JSON
    /// carries no tag and is not checked).
    fn first_time(&mut self, bytes: &[u8]) -> bool {
        if crate::json::looks_like_json(bytes) || bytes.len() < TAG_LEN {
            return true;
        }
        let mut tag = [0u8; TAG_LEN];
        tag.copy_from_slice(&bytes[bytes.len() - TAG_LEN..]);
        if !self.seen.insert(tag) {
            return false;
        }
        self.seen_order.push_back(tag);
        if self.seen_order.len() > REPLAY_WINDOW
            && let Some(old) = self.seen_order.pop_front()
        {
            self.seen.remove(&old);
        }
        true
    }

    /// The next decodable message, waiting up to `timeout`.
    pub fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<(Header, Message)>, ProtoError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(m) = self.try_recv()? {
                return Ok(Some(m));
            }
            let now = Instant::now();
            if now >= deadline || !wait_any(&[self.inner.as_ref()], deadline - now)? {
                return self.try_recv();
            }
        }
    }

    /// The envelope bytes of the messages taken (decoded and admitted).
    pub fn bytes_received(&self) -> u64 {
        self.bytes_received
    }

    /// Messages that arrived but did not decode (those refused on arrival included).
    pub fn rejected(&self) -> u64 {
        self.rejected + self.inner.refused()
    }

    /// The messages that did not decode, by [`CodecError::reason`] (those refused on arrival
    /// as `unauthenticated`).
    pub fn rejected_by_reason(&self) -> BTreeMap<&'static str, u64> {
        let mut by_reason = self.by_reason.clone();
        if let n @ 1.. = self.inner.refused() {
            *by_reason.entry("unauthenticated").or_default() += n;
        }
        by_reason
    }

    /// Why the last rejected message did not decode.
    pub fn last_error(&self) -> Option<&CodecError> {
        self.last_error.as_ref()
    }

    /// The byte-level subscriber (for [`wait_any`], `dropped`, `publishers`).
    pub fn inner(&self) -> &dyn Subscriber {
        self.inner.as_ref()
    }

    /// The byte-level subscriber, mutably.
    pub fn inner_mut(&mut self) -> &mut dyn Subscriber {
        self.inner.as_mut()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Control;
    use crate::HEADER_LEN;
    use coloc_transport::Qos;
    use coloc_transport::mem::MemTransport;
    use coloc_types::UserId;

    fn key() -> MessageKey {
        crate::codec::tests::key()
    }

    #[test]
    fn typed_round_trip_and_rejects() {
        let bus = MemTransport::new();
        let me = Origin::Agent(UserId(1));
        let mut sub = MessageSubscriber::open(&bus, "typed", me, Stream::Control, 8, &key()).unwrap();
        let mut raw = bus
            .publisher(&topic("typed", me, Stream::Control).unwrap(), Qos::Reliable)
            .unwrap();
        let mut publisher = MessagePublisher::open(&bus, "typed", me, Stream::Control, me, &key()).unwrap();
        let mut outsider =
            MessagePublisher::open(&bus, "typed", me, Stream::Control, me, &MessageKey::public()).unwrap();
        let done = Message::Control(Control::Done {
            agent: UserId(1),
            tick: 5,
        });
        let n = publisher.send(&done, 77).unwrap();
        raw.send(b"garbage").unwrap();
        outsider.send(&Message::Control(Control::Shutdown), 78).unwrap();
        let n2 = publisher.send(&Message::Control(Control::Shutdown), 78).unwrap();
        let (h, m) = sub.recv_timeout(Duration::from_secs(1)).unwrap().unwrap();
        assert_eq!((h.sender, h.seq, h.stamp_ns, m), (me, 0, 77, done));
        let (h, m) = sub.try_recv().unwrap().unwrap();
        assert_eq!((h.seq, m), (1, Message::Control(Control::Shutdown)));
        // Both refused on arrival, never queued.
        assert_eq!((sub.rejected(), sub.inner().refused()), (2, 2));
        assert_eq!(sub.rejected_by_reason().get("unauthenticated"), Some(&2));
        assert_eq!(publisher.messages_sent(), 2);
        assert_eq!(publisher.bytes_sent(), (n + n2) as u64);
        assert_eq!(sub.recv_timeout(Duration::from_millis(10)).unwrap(), None);
    }

    #[test]
    fn a_flood_of_garbage_pushes_out_no_message_of_the_run() {
        let bus = MemTransport::new();
        let me = Origin::Agent(UserId(2));
        let mut sub = MessageSubscriber::open(&bus, "flood", me, Stream::Control, 4, &key()).unwrap();
        let mut raw = bus
            .publisher(&topic("flood", me, Stream::Control).unwrap(), Qos::Reliable)
            .unwrap();
        let mut real = MessagePublisher::open(&bus, "flood", me, Stream::Control, me, &key()).unwrap();
        let done = Message::Control(Control::Done {
            agent: UserId(2),
            tick: 3,
        });
        real.send(&done, 0).unwrap();
        let mut forged = crate::encode(&Header::for_message(&done, me, 9, 0), &done, &key()).unwrap();
        forged[HEADER_LEN] ^= 1;
        for i in 0..10_000u32 {
            raw.send(if i % 2 == 0 { &forged } else { b"garbage" }).unwrap();
        }
        assert_eq!(sub.try_recv().unwrap().map(|(_, m)| m), Some(done.clone()));
        assert_eq!((sub.rejected(), sub.inner().dropped()), (10_000, 0));
        // The real message recorded and sent again: a replay, refused.
        let recorded = crate::encode(&Header::for_message(&done, me, 0, 0), &done, &key()).unwrap();
        raw.send(&recorded).unwrap();
        assert_eq!(sub.try_recv().unwrap(), None);
        assert_eq!(sub.rejected_by_reason().get("replayed"), Some(&1));
    }

    #[test]
    fn a_message_under_another_agents_key_is_refused_as_wrong_agent() {
        let bus = MemTransport::new();
        let mut controls = MessageSubscriber::every_agent(&bus, "keyed", Stream::Control, 8, &key()).unwrap();
        let (one, two) = (Origin::Agent(UserId(1)), Origin::Agent(UserId(2)));
        let done = |agent| {
            Message::Control(Control::Done {
                agent: UserId(agent),
                tick: 1,
            })
        };
        // Agent 1 publishing under agent 2's key, then agent 2 under its own.
        let mut spoof = MessagePublisher::open(&bus, "keyed", two, Stream::Control, one, &key()).unwrap();
        spoof.send(&done(1), 1).unwrap();
        let mut own = MessagePublisher::open(&bus, "keyed", two, Stream::Control, two, &key()).unwrap();
        own.send(&done(2), 2).unwrap();
        let (h, m) = controls.try_recv().unwrap().expect("agent 2 own");
        assert_eq!((h.sender, m), (two, done(2)));
        assert_eq!(controls.rejected_by_reason().get("wrong-agent"), Some(&1));
        assert_eq!(controls.try_recv().unwrap(), None);
        // Under the world's key only the world speaks: an agent's Shutdown there is refused.
        let mut world = MessageSubscriber::open(&bus, "keyed", Origin::World, Stream::Control, 8, &key()).unwrap();
        let mut fake = MessagePublisher::open(&bus, "keyed", Origin::World, Stream::Control, one, &key()).unwrap();
        fake.send(&Message::Control(Control::Shutdown), 3).unwrap();
        let mut real =
            MessagePublisher::open(&bus, "keyed", Origin::World, Stream::Control, Origin::World, &key()).unwrap();
        real.send(&Message::Control(Control::Shutdown), 4).unwrap();
        let (h, _) = world.try_recv().unwrap().expect("the world's own");
        assert_eq!(
            (h.sender, world.rejected_by_reason().get("wrong-agent")),
            (Origin::World, Some(&1))
        );
    }
}
