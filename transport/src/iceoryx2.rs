//! iceoryx2 backend: zero-copy shared memory between processes on one host.
//!
//! - One `ipc::Service` pair per topic: a publish-subscribe service of `[u8]` slices with a
//!   `u64` user header (the publisher's sequence number), and an event service of the same name
//!   whose notifier the publisher triggers after each send. Subscribers block on the event
//!   listener (one subscriber) or a `WaitSet` of listeners (several): event-driven, no spinning.
//! - Every service is opened or created by one private function (`open_services`), the single place holding the
//!   limits ([`Limits::for_agents`]): a topic every agent reads ([`crate::Audience::Every`]) is
//!   sized by [`IceoryxOptions::max_agents`], one read by one process by [`FEW`] (iceoryx2
//!   requires an opener's settings to be compatible with the creator's, so every process of a
//!   run must pass the same `max_agents`).
//! - Payloads are slices: a publisher starts with room for [`INITIAL_SLICE_BYTES`] (a belief
//!   summary fits) and grows its
//!   data segment by powers of two for larger messages (up to [`crate::MAX_PAYLOAD_BYTES`]).
//!   Shared memory per publisher ≈ max_subscribers × (depth + 1) × largest slice.
//! - The explicit default [`Config`] is used for every node and service, so no iceoryx2 config
//!   file changes coloc's services. One exception inside iceoryx2: removing a dead node whose
//!   details cannot be read (e.g. one still starting in another process) falls back to its
//!   global config, which looks for config files and, finding none, warns "No config file was
//!   loaded" on stderr; [`IceoryxTransport::new`] therefore loads that global config once with
//!   iceoryx2's log level at `Error`, and leaves it there unless `IOX2_LOG_LEVEL` says otherwise.
//!   Signal handling is disabled (`SignalHandlingMode::Disabled`): the process owner decides
//!   about Ctrl-C.
//! - Start-up cleanup: [`IceoryxTransport::new`] lists all nodes (`Node::list`) and removes the
//!   stale resources of dead ones (a crashed or killed process), so a new run can start.
//!   [`crate::Subscriber::publishers`] runs the same cleanup before counting, which is how a
//!   killed publisher is detected.
//! - Drops: services use safe overflow (a full subscriber buffer overwrites its oldest sample,
//!   publishers never block). iceoryx2 does not report the overwrite, so each sample carries
//!   its publisher's sequence number in the user header and the subscriber counts gaps per
//!   publisher id, when the next sample from that publisher is received. A publisher that did
//!   not exist yet when the subscriber was created is counted from its sequence number 0; for
//!   one that already existed, its first sample read only sets the baseline (so overwrites
//!   before a subscriber's first read of an older publisher are not counted).

use std::rc::Rc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use ::iceoryx2::node::NodeView;
use ::iceoryx2::port::listener::Listener;
use ::iceoryx2::port::notifier::Notifier;
use ::iceoryx2::port::publisher::Publisher as IoxPublisher;
use ::iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use ::iceoryx2::prelude::*;
use ::iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use ::iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::{
    Audience, BackendKind, Encoding, GapCounter, IceoryxOptions, MAX_DEPTH, Publisher, Qos, Subscriber, Topic,
    Transport, TransportError, WaitHandle, WaitInner, check_depth, check_payload, check_publishable,
};

/// The listener type [`crate::wait_any`] blocks on.
pub type IceListener = Listener<ipc::Service>;

type PubId = ::iceoryx2::identifiers::UniquePublisherId;

/// Initial slice capacity of a publisher, bytes (grows by powers of two beyond).
pub const INITIAL_SLICE_BYTES: usize = 1024;

const EVENT_DATA: usize = 0;
const EVENT_PUBLISHER_DROPPED: usize = 1;
const EVENT_PUBLISHER_DEAD: usize = 2;

/// A iceoryx2 failure while doing `context`.
fn ice<E: Into<crate::BoxError>>(context: impl Into<String>) -> impl FnOnce(E) -> TransportError {
    TransportError::backend(BackendKind::Iceoryx2, context)
}

/// The limits of a service, derived from `max_agents` and who reads the topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Publishers per topic: the owner, a restarted owner whose dead predecessor is not yet
    /// cleaned up, and tools — [`FEW`].
    pub max_publishers: usize,
    /// Subscribers per topic: read by every agent, every agent, the world and a recorder —
    /// `max_agents + 2`; read by one process, it, a restarted one and tools — [`FEW`].
    pub max_subscribers: usize,
    /// Nodes (one per process) per topic: the publishers' and the subscribers'.
    pub max_nodes: usize,
    /// Largest subscriber buffer: [`MAX_DEPTH`].
    pub max_buffer: usize,
    /// History kept for late subscribers: 0 (none, like every backend).
    pub history: usize,
}

/// The publishers, or the subscribers, a topic read by one process makes room for: the
/// owner (or reader), a restarted one whose dead predecessor is not cleaned up yet, a recorder
/// or monitor, and a tool.
pub const FEW: usize = 4;

impl Limits {
    /// The limits of a topic read by `audience` in a run of up to `max_agents` agents. A
    /// publisher's shared memory grows with the subscribers its service allows, so only the
    /// topics every agent reads are sized by the run.
    pub fn for_agents(max_agents: usize, audience: Audience) -> Self {
        let max_subscribers = match audience {
            Audience::Few => FEW,
            Audience::Every => max_agents.max(1) + 2,
        };
        Self {
            max_publishers: FEW,
            max_subscribers,
            max_nodes: FEW + max_subscribers,
            max_buffer: MAX_DEPTH,
            history: 0,
        }
    }
}

struct Services {
    pubsub: PubSubFactory<ipc::Service, [u8], u64>,
    event: EventFactory<ipc::Service>,
}

/// Opens or creates the pub/sub and event services of `topic` — the only place services are
/// built, so all processes agree on their settings.
fn open_services(node: &Node<ipc::Service>, topic: &Topic, max_agents: usize) -> Result<Services, TransportError> {
    let name: ServiceName = topic
        .iceoryx2_service_name()
        .try_into()
        .map_err(ice(format!("service name {:?}", topic.key())))?;
    let hint = "all processes of a run must use the same iceoryx2 version and max_agents";
    let limits = &Limits::for_agents(max_agents, topic.audience());
    let pubsub = node
        .service_builder(&name)
        .publish_subscribe::<[u8]>()
        .user_header::<u64>()
        .max_publishers(limits.max_publishers)
        .max_subscribers(limits.max_subscribers)
        .max_nodes(limits.max_nodes)
        .subscriber_max_buffer_size(limits.max_buffer)
        .subscriber_max_borrowed_samples(1)
        .history_size(limits.history)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(ice(format!("pub/sub service {} ({hint})", topic.key())))?;
    let event = node
        .service_builder(&name)
        .event()
        .max_notifiers(limits.max_publishers)
        .max_listeners(limits.max_subscribers)
        .max_nodes(limits.max_nodes)
        .event_id_max_value(EVENT_PUBLISHER_DEAD)
        .notifier_dropped_event(EventId::new(EVENT_PUBLISHER_DROPPED))
        .notifier_dead_event(EventId::new(EVENT_PUBLISHER_DEAD))
        .open_or_create()
        .map_err(ice(format!("event service {} ({hint})", topic.key())))?;
    Ok(Services { pubsub, event })
}

/// Loads iceoryx2's lazily loaded global config once per process without its warning that no
/// config file exists (coloc never relies on one: every node and service gets an explicit config).
/// iceoryx2 then logs errors only unless `IOX2_LOG_LEVEL` asks for more: its warnings are about
/// its own bookkeeping (e.g. two processes of a run closing a service at the same instant, the
/// later one finding the static storage already removed), which coloc's users cannot act on and
/// which would otherwise interleave with the CLI's output. Every failure that matters to a run
/// reaches coloc as a returned error.
fn load_global_config_quietly() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        set_log_level(LogLevel::Error);
        let _ = Config::global_config();
        set_log_level_from_env_or(LogLevel::Error);
    });
}

/// Removes the stale resources of every dead node visible under `config`; returns how many
/// nodes were cleaned.
fn cleanup_dead_nodes(config: &Config) -> Result<usize, TransportError> {
    let mut dead = Vec::new();
    Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    })
    .map_err(ice("listing nodes"))?;
    let mut cleaned = 0;
    for view in dead {
        let id = *view.id();
        match view.try_remove_stale_resources() {
            Ok(()) => cleaned += 1,
            // Another process is cleaning it, or it is gone already: fine.
            Err(e) => {
                let _ = (id, e);
            }
        }
    }
    Ok(cleaned)
}

/// The iceoryx2 backend: one node per instance. Not `Send` (iceoryx2 ipc ports are not).
#[derive(Debug)]
pub struct IceoryxTransport {
    node: Rc<Node<ipc::Service>>,
    config: Rc<Config>,
    max_agents: usize,
    cleaned_at_start: usize,
}

impl std::fmt::Debug for Services {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Services")
    }
}

impl IceoryxTransport {
    /// Creates a node (explicit default config, signal handling disabled) and cleans up the
    /// stale resources of dead nodes.
    pub fn new(options: &IceoryxOptions) -> Result<Self, TransportError> {
        if options.max_agents == 0 {
            return Err(TransportError::ZeroMaxAgents);
        }
        let config = Config::default();
        let name = options
            .node_name
            .clone()
            .unwrap_or_else(|| format!("coloc-{}", std::process::id()));
        let node_name = NodeName::new(&name).map_err(ice(format!("node name {name:?}")))?;
        load_global_config_quietly();
        let cleaned_at_start = cleanup_dead_nodes(&config)?;
        let node = NodeBuilder::new()
            .config(&config)
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(ice(format!("creating node {name:?}")))?;
        Ok(Self {
            node: Rc::new(node),
            config: Rc::new(config),
            max_agents: options.max_agents,
            cleaned_at_start,
        })
    }

    /// The limits of `topic`'s services.
    pub fn limits(&self, topic: &Topic) -> Limits {
        Limits::for_agents(self.max_agents, topic.audience())
    }

    /// Dead nodes whose resources were removed when this transport started.
    pub fn cleaned_at_start(&self) -> usize {
        self.cleaned_at_start
    }

    /// Removes the stale resources of dead nodes now; returns how many were cleaned.
    pub fn cleanup_dead_nodes(&self) -> Result<usize, TransportError> {
        cleanup_dead_nodes(&self.config)
    }
}

impl Transport for IceoryxTransport {
    fn kind(&self) -> BackendKind {
        BackendKind::Iceoryx2
    }

    fn publisher(&self, topic: &Topic, _qos: Qos) -> Result<Box<dyn Publisher>, TransportError> {
        check_publishable(topic)?;
        let services = open_services(&self.node, topic, self.max_agents)?;
        let port = services
            .pubsub
            .publisher_builder()
            .initial_max_slice_len(INITIAL_SLICE_BYTES)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .create()
            .map_err(ice(format!("publisher on {topic}")))?;
        let notifier = services
            .event
            .notifier_builder()
            .default_event_id(EventId::new(EVENT_DATA))
            .create()
            .map_err(ice(format!("notifier on {topic}")))?;
        Ok(Box::new(IcePublisher {
            topic: topic.clone(),
            port,
            notifier,
            services,
            seq: 0,
        }))
    }

    fn subscriber(&self, topic: &Topic, depth: usize) -> Result<Box<dyn Subscriber>, TransportError> {
        check_depth(depth)?;
        if topic.is_pattern() {
            return Err(TransportError::NoPatterns(
                BackendKind::Iceoryx2,
                topic.key().to_string(),
            ));
        }
        let services = open_services(&self.node, topic, self.max_agents)?;
        let port = services
            .pubsub
            .subscriber_builder()
            .buffer_size(depth)
            .create()
            .map_err(ice(format!("subscriber on {topic}")))?;
        let listener = services
            .event
            .listener_builder()
            .create()
            .map_err(ice(format!("listener on {topic}")))?;
        // Publishers listed after our port exists: any other one starts after us, so everything
        // it sends reaches us and its losses count from sequence number 0.
        let mut older = std::collections::HashSet::new();
        services.pubsub.dynamic_config().list_publishers(|d| {
            older.insert(d.publisher_id);
            CallbackProgression::Continue
        });
        Ok(Box::new(IceSubscriber {
            topic: topic.clone(),
            key: topic.key().into(),
            port,
            older,
            listener,
            services,
            config: self.config.clone(),
            gaps: GapCounter::new(),
        }))
    }
}

struct IcePublisher {
    topic: Topic,
    port: IoxPublisher<ipc::Service, [u8], u64>,
    notifier: Notifier<ipc::Service>,
    services: Services,
    seq: u64,
}

impl std::fmt::Debug for IcePublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IcePublisher")
            .field("topic", &self.topic)
            .field("seq", &self.seq)
            .finish()
    }
}

impl Publisher for IcePublisher {
    fn topic(&self) -> &Topic {
        &self.topic
    }

    fn send_as(&mut self, bytes: &[u8], _encoding: Encoding) -> Result<(), TransportError> {
        check_payload(bytes)?;
        let mut sample = self.port.loan_slice_uninit(bytes.len()).map_err(ice(format!(
            "loan of {} bytes on {}",
            bytes.len(),
            self.topic
        )))?;
        *sample.user_header_mut() = self.seq;
        let sample = sample.write_from_slice(bytes);
        sample.send().map_err(ice(format!("send on {}", self.topic)))?;
        self.seq += 1;
        self.notifier
            .notify()
            .map_err(ice(format!("notify on {}", self.topic)))?;
        Ok(())
    }

    fn has_subscribers(&self) -> Result<bool, TransportError> {
        Ok(self.services.pubsub.dynamic_config().number_of_subscribers() > 0)
    }
}

struct IceSubscriber {
    topic: Topic,
    /// The topic's key, handed out with every message (iceoryx2 has no patterns).
    key: Arc<str>,
    port: IoxSubscriber<ipc::Service, [u8], u64>,
    listener: IceListener,
    services: Services,
    config: Rc<Config>,
    older: std::collections::HashSet<PubId>,
    gaps: GapCounter<PubId>,
}

impl std::fmt::Debug for IceSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IceSubscriber").field("topic", &self.topic).finish()
    }
}

impl Subscriber for IceSubscriber {
    fn topic(&self) -> &Topic {
        &self.topic
    }

    fn try_recv_keyed(&mut self) -> Result<Option<crate::Keyed>, TransportError> {
        Ok(self.try_recv()?.map(|bytes| (Arc::clone(&self.key), bytes)))
    }

    fn try_recv(&mut self) -> Result<Option<Vec<u8>>, TransportError> {
        match self.port.receive() {
            Ok(Some(sample)) => {
                let publisher = sample.header().publisher_id();
                let from_start = !self.older.contains(&publisher);
                self.gaps.observe(publisher, *sample.user_header(), from_start);
                Ok(Some(sample.payload().to_vec()))
            }
            Ok(None) => Ok(None),
            Err(e) => Err(ice(format!("receive on {}", self.topic))(e)),
        }
    }

    fn has_pending(&self) -> Result<bool, TransportError> {
        self.port
            .has_samples()
            .map_err(ice(format!("has_samples on {}", self.topic)))
    }

    fn dropped(&self) -> u64 {
        self.gaps.lost()
    }

    fn publishers(&mut self) -> Result<usize, TransportError> {
        cleanup_dead_nodes(&self.config)?;
        Ok(self.services.pubsub.dynamic_config().number_of_publishers())
    }

    fn wait_handle(&self) -> WaitHandle<'_> {
        WaitHandle(WaitInner::Iceoryx2(&self.listener))
    }
}

fn drain(listener: &IceListener) -> Result<(), TransportError> {
    listener.try_wait(|_| {}).map(|_| ()).map_err(ice("listener"))
}

/// Blocks on the listeners until `pending()` holds or `deadline` passes. Drains each
/// listener's events before checking, so an event that arrives after the check wakes us.
pub(crate) fn wait_listeners(
    listeners: &[&IceListener],
    deadline: Instant,
    mut pending: impl FnMut() -> Result<bool, TransportError>,
) -> Result<bool, TransportError> {
    loop {
        for l in listeners {
            drain(l)?;
        }
        if pending()? {
            return Ok(true);
        }
        let now = Instant::now();
        if now >= deadline {
            return Ok(false);
        }
        let remaining = (deadline - now).max(Duration::from_micros(1));
        if let [only] = listeners {
            only.timed_wait(|_| {}, remaining).map_err(ice("timed_wait"))?;
        } else {
            let waitset = WaitSetBuilder::new()
                .signal_handling_mode(SignalHandlingMode::Disabled)
                .create::<ipc::Service>()
                .map_err(ice("waitset"))?;
            let mut guards = Vec::with_capacity(listeners.len());
            for l in listeners {
                guards.push(waitset.attach_notification(*l).map_err(ice("waitset attach"))?);
            }
            waitset
                .wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, remaining)
                .map_err(ice("waitset wait"))?;
            drop(guards);
        }
    }
}
