//! The agent's event loop over a bus: the body of the `coloc-agent` program, and of the
//! simulator's in-process (`mem`) agent threads.
//!
//! # Topics (run `RUN`, this agent `ID`)
//!
//! | topic | direction | what |
//! |---|---|---|
//! | `coloc/RUN/ID/sensors` | world/phone → agent | [`Sensors`] |
//! | `coloc/RUN/P/belief` for each peer P (a field agent: `coloc/RUN/*/belief`) | peer → agent | belief summaries (and start-up pings) |
//! | `coloc/RUN/ID/belief` | agent → peers | its summary after every step (cooperating agents only) |
//! | `coloc/RUN/ID/estimate` | agent → world | [`coloc_proto::EstimateReport`] after every step |
//! | `coloc/RUN/ID/control` | agent → world | `Hello`, `Done`, `Bye` |
//! | `coloc/RUN/world/control` | world → agents | `Shutdown` |
//!
//! # Lockstep (`--lockstep`, the simulator)
//!
//! 1. Start-up: wait until the world subscribes to the agent's control topic; publish a presence
//!    ping (`Control::Hello` on the belief topic) every 20 ms until a message from every peer has
//!    been heard (so every peer-to-peer subscription is known to work); then send `Hello` to the
//!    world, and keep pinging until the first batch (the world starts only when every agent has
//!    said `Hello`, i.e. when every agent has heard every other).
//! 2. Every tick the world sends each agent one batch (`tick`, `active`). For an active batch of
//!    tick k, if the agent processed tick k − 1 itself, it first waits until it holds every
//!    peer's summary of tick k − 1 (**the barrier**). A peer that does not deliver within
//!    `peer_timeout`, whose belief publisher vanished, or that reappears as a new incarnation (a
//!    start-up ping with another incarnation id) is **marked lost**: not waited for until a
//!    summary from it arrives again. Then it steps its filter with the summaries
//!    [`Inbox::deliver`] hands over, publishes its summary (an empty one for an inactive batch)
//!    and its estimate, and sends `Done{tick}`.
//! 3. On `Shutdown` it sends `Bye` with its [`NodeStats`], waits (at most 2 s) until the world
//!    closes its control topic, and returns.
//! 4. **Pauses**: an agent that answered and has had no next batch for [`RECALL_AFTER`] says
//!    `Hello` on its control topic every [`RECALL_EVERY`]; a world that still waits for its
//!    answer sends the batch again (a process stopped past zenoh's link lease loses what was
//!    in flight on its links). A batch of a tick already stepped is answered again (estimate
//!    and `Done`, in new envelopes), never stepped twice.
//!
//! Because every agent publishes a summary every tick and the barrier waits for exactly the
//! summaries of the previous tick, each filter fuses the same summaries as the in-process
//! [`coloc_filter::Group`], whatever the transport or the scheduling: the results are
//! byte-identical.
//!
//! # Free-running (the field)
//!
//! Step on every sensor batch with the newest summaries received so far (held `delay_ms`
//! first, when the spec asks for it); no barrier, no `Done`. With local cooperation
//! (`filter.peer_max_fused`) and its peers' tags in the spec, a simulation's agent subscribes to
//! a peer's summaries only while it wants them ([`Follow`]), not to every listed peer. A field agent
//! ([`NodeOptions::field`]) has no world at all: nothing vanishes or goes silent; it runs until
//! [`NodeOptions::stop`] is raised (SIGINT / SIGTERM in `coloc-agent --site`), then sends `Bye`
//! with its statistics and stays 300 ms for zenoh to deliver it. It takes binary or JSON
//! batches, writes its estimates and control messages as JSON, publishes a
//! [`coloc_proto::Status`] on `coloc/RUN/ID/status` once a second, and moves its peers'
//! summaries onto its own sensor clock before fusing them (`field.rs`). It has no peer list: it
//! subscribes to every agent's belief topic (`coloc/RUN/*/belief`), takes a peer from its first
//! summary (which names the tags its user wears, so the filter knows whose tag it hears), sees
//! each peer's presence in its belief publisher's liveliness token, and forgets a peer whose
//! token went (checked with every status).
//!
//! # Leaving
//!
//! `Shutdown` ends the loop. So does a world that vanished, checked every second while idle: for
//! an agent process of a lockstep run ([`NodeOptions::world_parent`]) its parent, the world,
//! ended; for an agent thread its control topic has no publisher left. And a world that went
//! silent for `world_timeout` (60 s by default, so a world process paused that long is waited
//! for): the agent never outlives its world by more than that. Undecodable messages and messages of the wrong kind
//! or sender are counted and skipped. Every wait and timeout reads the injected [`Clock`].

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use coloc_filter::{Agent, Inbox};
use coloc_proto::{
    Control, Message, MessageKey, MessagePublisher, MessageSubscriber, NodeStats, Origin, ProtoError, Sensors, Stream,
    add_counts, agent_of_key,
};
use coloc_transport::{MAX_DEPTH, Qos, Subscriber, Transport, wait_any};
use coloc_types::{BeliefSummary, TagId, UserId};
use std::collections::HashMap;
use thiserror::Error;

use crate::clock::Clock;
use crate::field::Field;
use crate::report::estimate_report;
use crate::spec::{AgentSpec, SpecError};

/// How the agent runs.
#[derive(Debug, Clone)]
pub struct NodeOptions {
    /// The run token (topic namespace).
    pub run: String,
    /// Lockstep with a world (the simulator) rather than free-running.
    pub lockstep: bool,
    /// Lockstep: how long to wait for a peer's summary of the previous tick before marking the
    /// peer lost.
    pub peer_timeout: Duration,
    /// Leave when nothing came from the world (batches or control) for this long; `None`:
    /// never (a field agent waiting for its phone).
    pub world_timeout: Option<Duration>,
    /// Lockstep start-up: how long to wait for the world and to hear every peer.
    pub startup_timeout: Duration,
    /// Lockstep: this agent restarts into a running world: say `Hello` once the live peers are
    /// heard, without insisting on every peer.
    pub rejoin: bool,
    /// Tells this run of the agent from an earlier one that had the same id (the process id for
    /// an agent process): a peer that pings with a new incarnation has restarted.
    pub incarnation: u32,
    /// The field: no world (no `Shutdown` to wait for, no world to vanish); the agent runs until
    /// `stop` is raised.
    pub field: bool,
    /// The floor frame a field agent's JSON estimates name.
    pub frame: String,
    /// Raised (by a signal handler, a test) to end the loop: the agent says `Bye` and returns
    /// [`ExitReason::Stopped`].
    pub stop: Option<Arc<AtomicBool>>,
    /// Tags what the agent sends and checks what it takes: a run's secret key, or the public
    /// one (integrity only; JSON accepted).
    pub key: MessageKey,
    /// Lockstep agent processes: the process id of the world, their parent. While it lives, a
    /// world gone from the bus is taken as paused (zenoh drops a stopped process after its
    /// 10 s link lease) and waited for up to `world_timeout`; `None` (agent threads, whose
    /// world cannot pause alone): a world gone from the bus is gone.
    pub world_parent: Option<u32>,
}

impl NodeOptions {
    /// Defaults for a lockstep run named `run`.
    pub fn lockstep(run: &str) -> Self {
        NodeOptions {
            run: run.to_string(),
            lockstep: true,
            peer_timeout: Duration::from_secs(5),
            world_timeout: Some(Duration::from_secs(60)),
            startup_timeout: Duration::from_secs(60),
            rejoin: false,
            incarnation: std::process::id(),
            field: false,
            frame: String::new(),
            stop: None,
            key: MessageKey::public(),
            world_parent: None,
        }
    }

    /// A field agent of `run`: free-running, no world, until `stop` is raised; its estimates
    /// are in the floor frame `frame`.
    pub fn field(run: &str, stop: Arc<AtomicBool>, frame: &str) -> Self {
        NodeOptions {
            lockstep: false,
            world_timeout: None,
            field: true,
            frame: frame.to_string(),
            stop: Some(stop),
            ..Self::lockstep(run)
        }
    }

    fn stop_requested(&self) -> bool {
        self.stop.as_ref().is_some_and(|s| s.load(Ordering::Relaxed))
    }
}

/// Why the loop ended without an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExitReason {
    /// The world said `Shutdown`.
    Shutdown,
    /// The world's control topic has no publisher any more (the world process is gone).
    WorldVanished,
    /// Nothing came from the world for `world_timeout`.
    WorldSilent,
    /// [`NodeOptions::stop`] was raised (a field agent's SIGINT / SIGTERM).
    Stopped,
}

/// What the agent did.
#[derive(Debug, Clone)]
pub struct NodeReport {
    /// How it ended.
    pub exit: ExitReason,
    /// What it sent and lost.
    pub stats: NodeStats,
}

/// Why the agent could not run.
#[derive(Debug, Error)]
pub enum NodeError {
    /// A bad spec.
    #[error(transparent)]
    Spec(#[from] SpecError),
    /// The protocol or the bus failed.
    #[error(transparent)]
    Proto(#[from] ProtoError),
    /// No world subscribed to the agent's control topic in time.
    #[error("no world subscribed to run {run:?} within {timeout_s:.0} s: is the simulator running with that run?")]
    NoWorld {
        /// The run token.
        run: String,
        /// How long it waited, s.
        timeout_s: f64,
    },
    /// Some peers were never heard during start-up.
    #[error("agent {agent}: did not hear peers {unheard:?} within {timeout_s:.0} s")]
    PeersUnheard {
        /// This agent.
        agent: u32,
        /// The peers not heard.
        unheard: Vec<u32>,
        /// How long it waited, s.
        timeout_s: f64,
    },
}

impl From<coloc_transport::TransportError> for NodeError {
    fn from(e: coloc_transport::TransportError) -> Self {
        NodeError::Proto(e.into())
    }
}

const PING_EVERY: Duration = Duration::from_millis(20);
const LIVENESS_EVERY: Duration = Duration::from_secs(1);
const PEER_LIVENESS_EVERY: Duration = Duration::from_millis(100);
const IDLE_WAIT: Duration = Duration::from_millis(200);
/// Lockstep: an agent that answered a batch and has had no next one for this long says `Hello`
/// (again every [`RECALL_EVERY`]): if the world still waits for its answer, the answer or the
/// batch was lost (a process paused past zenoh's link lease loses what was in flight), and the
/// world sends the batch again. A world waiting for a slow peer ignores it.
const RECALL_AFTER: Duration = Duration::from_secs(2);
const RECALL_EVERY: Duration = Duration::from_secs(1);
/// Longest stay after `Bye` (see [`Node::linger`]).
const LINGER: Duration = Duration::from_secs(2);
/// A field agent's stay after `Bye`: zenoh sends asynchronously, and a session closed at once
/// can drop the last message.
const FIELD_FLUSH: Duration = Duration::from_millis(300);

#[derive(Debug)]
struct PeerPort {
    user: UserId,
    sub: MessageSubscriber,
    heard: bool,
    incarnation: Option<u32>,
    lost: bool,
}

/// A free-running agent with local cooperation that knows its peers' tags subscribes to a
/// peer's summaries when it starts wanting them and drops the subscription once it has not
/// wanted them for `linger_ns` of its batches' time (`filter.peer_max_age_s`: an older summary
/// is not fused anyway), so what it receives grows with the peers it fuses, not with the crowd.
#[derive(Debug)]
struct Follow {
    wearer: HashMap<TagId, UserId>,
    /// The stamp of the last batch that wanted each followed peer.
    wanted_at_ns: HashMap<UserId, u64>,
    linger_ns: u64,
    /// What the dropped subscriptions counted (for the statistics).
    dropped: Retired,
}

/// The counts of subscriptions that were dropped.
#[derive(Debug, Default)]
struct Retired {
    bytes_received: u64,
    transport_dropped: u64,
    rejected_by_reason: std::collections::BTreeMap<&'static str, u64>,
}

#[derive(Debug)]
struct Node<'a> {
    me: UserId,
    opts: &'a NodeOptions,
    transport: &'a dyn Transport,
    follow: Option<Follow>,
    clock: &'a dyn Clock,
    delay: Duration,
    agent: Agent,
    inbox: Inbox,
    world: MessageSubscriber,
    sensors: MessageSubscriber,
    peers: Vec<PeerPort>,
    belief: Option<MessagePublisher>,
    estimate: MessagePublisher,
    control: MessagePublisher,
    batches: VecDeque<Sensors>,
    /// Free-running with a delay: summaries held until their release time.
    held: VecDeque<(Duration, BeliefSummary)>,
    shutdown: bool,
    last_from_world: Duration,
    world_seen: bool,
    /// Lockstep: when the last `Done` went out, and when the agent last asked for the next batch
    /// (see [`RECALL_AFTER`]).
    answered_at: Option<Duration>,
    recalled_at: Duration,
    prev: Option<(u64, u64)>,
    /// Lockstep: the estimate sent for the tick of `prev`, sent again when the world repeats
    /// that tick's batch (its first answer was lost).
    last_estimate: Option<coloc_proto::EstimateReport>,
    started: bool,
    stats: NodeStats,
    /// Messages that decoded but were of the wrong kind or sender, by reason.
    mismatched: std::collections::BTreeMap<&'static str, u64>,
    last_ping: Option<Duration>,
    /// A field agent's status and clocks, with its status publisher.
    field: Option<(Field, MessagePublisher)>,
    /// A cooperating field agent: every agent's belief topic (peers discovered).
    discovery: Option<MessageSubscriber>,
}

/// Runs the agent of `spec` over `transport` until the world shuts it down or vanishes; every
/// wait and timeout reads `clock`.
pub fn run_node(
    spec: &AgentSpec,
    transport: &dyn Transport,
    opts: &NodeOptions,
    clock: &dyn Clock,
) -> Result<NodeReport, NodeError> {
    let mut node = Node::open(spec, transport, opts, clock)?;
    if opts.lockstep {
        node.start_lockstep()?;
    } else {
        node.send_control(node.hello())?;
    }
    let exit = node.run_loop()?;
    node.fill_stats();
    if matches!(exit, ExitReason::Shutdown | ExitReason::Stopped) {
        let stats = node.stats.clone();
        node.send_control(Control::Bye { agent: node.me, stats })?;
        node.fill_stats();
        if exit == ExitReason::Shutdown {
            node.linger()?;
        } else {
            std::thread::sleep(node.clock.real_wait(FIELD_FLUSH));
        }
    }
    Ok(NodeReport {
        exit,
        stats: node.stats,
    })
}

impl<'a> Node<'a> {
    fn open(
        spec: &AgentSpec,
        t: &'a dyn Transport,
        opts: &'a NodeOptions,
        clock: &'a dyn Clock,
    ) -> Result<Self, NodeError> {
        let agent = spec.build_agent()?;
        let me = spec.user;
        let (run, key) = (opts.run.as_str(), &opts.key);
        let mine = Origin::Agent(me);
        // The world's topic first, our sensors next, the peers last: the world's matching on
        // our sensors topic then implies its control topic reaches us too.
        let world = MessageSubscriber::open(t, run, Origin::World, Stream::Control, MAX_DEPTH, key)?;
        let sensors = MessageSubscriber::open(t, run, mine, Stream::Sensors, MAX_DEPTH, key)?;
        let follow = spec.cooperation.as_ref().and_then(|c| {
            let every_peer_known = c.peers.iter().all(|u| c.peer_tags.contains_key(u));
            (!opts.lockstep && !opts.field && spec.filter.peer_max_fused > 0 && every_peer_known).then(|| Follow {
                wearer: c
                    .peer_tags
                    .iter()
                    .flat_map(|(&u, tags)| tags.iter().map(move |&t| (t, u)))
                    .collect(),
                wanted_at_ns: HashMap::new(),
                linger_ns: (spec.filter.peer_max_age_s.max(0.0) * 1e9) as u64,
                dropped: Retired::default(),
            })
        });
        // A field agent discovers its peers (below), a following one subscribes as it wants
        // them; a listed one is not subscribed twice.
        let peer_ids = if opts.field || follow.is_some() {
            Vec::new()
        } else {
            spec.peer_ids()
        };
        let mut peers = Vec::with_capacity(peer_ids.len());
        for &user in &peer_ids {
            peers.push(PeerPort {
                user,
                sub: MessageSubscriber::open(t, run, Origin::Agent(user), Stream::Belief, MAX_DEPTH, key)?,
                heard: false,
                incarnation: None,
                lost: false,
            });
        }
        let belief = match spec.cooperation {
            // In lockstep a summary is part of the tick's result: it blocks on a congested
            // link rather than drop (free-running, a newer one supersedes a dropped one).
            Some(_) => {
                let qos = if opts.lockstep {
                    Qos::Reliable
                } else {
                    Stream::Belief.qos()
                };
                let inner = t.publisher(&coloc_proto::topic(run, mine, Stream::Belief)?, qos)?;
                Some(MessagePublisher::new(inner, mine, key))
            }
            None => None,
        };
        // A field agent speaks JSON to phones, scripts and monitors; peers keep the binary form.
        // JSON carries no tag, so an agent with a secret key speaks binary only.
        let out = |stream| -> Result<MessagePublisher, NodeError> {
            let p = MessagePublisher::open(t, run, mine, stream, mine, key)?;
            Ok(if opts.field && !key.is_secret() {
                p.json(me, &opts.frame)
            } else {
                p
            })
        };
        let field = match opts.field {
            true => Some((Field::new(clock.now(), &peer_ids), out(Stream::Status)?)),
            false => None,
        };
        let discovery = match (opts.field, &spec.cooperation) {
            (true, Some(_)) => Some(MessageSubscriber::every_agent(t, run, Stream::Belief, MAX_DEPTH, key)?),
            _ => None,
        };
        Ok(Node {
            me,
            opts,
            transport: t,
            follow,
            clock,
            delay: Duration::from_secs_f64(spec.delivery.delay_ms * 1e-3),
            agent,
            inbox: Inbox::new(me, &peer_ids, spec.delivery),
            world,
            sensors,
            peers,
            belief,
            estimate: out(Stream::Estimate)?,
            control: out(Stream::Control)?,
            batches: VecDeque::new(),
            held: VecDeque::new(),
            shutdown: false,
            last_from_world: clock.now(),
            world_seen: false,
            answered_at: None,
            recalled_at: Duration::ZERO,
            prev: None,
            last_estimate: None,
            started: false,
            stats: NodeStats::default(),
            mismatched: Default::default(),
            last_ping: None,
            field,
            discovery,
        })
    }

    fn hello(&self) -> Control {
        Control::Hello {
            agent: self.me,
            incarnation: self.opts.incarnation,
        }
    }

    fn send_control(&mut self, c: Control) -> Result<(), NodeError> {
        self.control.send(&Message::Control(c), self.clock.wall_ns())?;
        Ok(())
    }

    fn ping(&mut self) -> Result<(), NodeError> {
        let now = self.clock.now();
        if self.last_ping.is_some_and(|t| now.saturating_sub(t) < PING_EVERY) {
            return Ok(());
        }
        self.last_ping = Some(now);
        let hello = Message::Control(self.hello());
        let stamp = self.clock.wall_ns();
        if let Some(b) = self.belief.as_mut() {
            b.send(&hello, stamp)?;
        }
        Ok(())
    }

    /// Polls until `publisher` sees a subscriber or `timeout` passes (clock time).
    fn wait_for_world(&self, timeout: Duration) -> Result<bool, NodeError> {
        let deadline = self.clock.now() + timeout;
        loop {
            if self.control.inner().has_subscribers()? {
                return Ok(true);
            }
            let now = self.clock.now();
            if now >= deadline {
                return Ok(false);
            }
            std::thread::sleep(self.clock.real_wait(Duration::from_millis(1)));
        }
    }

    fn start_lockstep(&mut self) -> Result<(), NodeError> {
        let started = self.clock.now();
        let timeout = self.opts.startup_timeout;
        if !self.wait_for_world(timeout)? {
            return Err(NodeError::NoWorld {
                run: self.opts.run.clone(),
                timeout_s: timeout.as_secs_f64(),
            });
        }
        loop {
            self.ping()?;
            self.pump()?;
            if self.shutdown || !self.batches.is_empty() {
                break;
            }
            let unheard: Vec<u32> = self.peers.iter().filter(|p| !p.heard).map(|p| p.user.0).collect();
            if unheard.is_empty() {
                break;
            }
            let elapsed = self.clock.now().saturating_sub(started);
            if self.opts.rejoin && elapsed >= Duration::from_secs(1) {
                // Peers that stay silent may be dead; the barrier marks them lost if so.
                break;
            }
            if elapsed >= timeout {
                return Err(NodeError::PeersUnheard {
                    agent: self.me.0,
                    unheard,
                    timeout_s: timeout.as_secs_f64(),
                });
            }
            self.wait(PING_EVERY)?;
        }
        self.send_control(self.hello())
    }

    fn subscribers(&self) -> Vec<&dyn Subscriber> {
        let mut subs: Vec<&dyn Subscriber> = vec![self.world.inner(), self.sensors.inner()];
        subs.extend(self.peers.iter().map(|p| p.sub.inner()));
        subs.extend(self.discovery.as_ref().map(MessageSubscriber::inner));
        subs
    }

    /// Every subscription, for the counts of what they refused.
    fn subscriptions(&self) -> impl Iterator<Item = &MessageSubscriber> {
        [&self.world, &self.sensors]
            .into_iter()
            .chain(self.peers.iter().map(|p| &p.sub))
            .chain(self.discovery.as_ref())
    }

    fn wait(&self, timeout: Duration) -> Result<bool, NodeError> {
        Ok(wait_any(&self.subscribers(), self.clock.real_wait(timeout))?)
    }

    /// Drains every subscription: control, batches, peer summaries.
    fn pump(&mut self) -> Result<(), NodeError> {
        while let Some((_, m)) = self.world.try_recv()? {
            self.heard_world();
            match m {
                Message::Control(Control::Shutdown) => self.shutdown = true,
                Message::Control(_) => {}
                _ => self.refuse("wrong-kind"),
            }
        }
        while let Some((h, m)) = self.sensors.try_recv()? {
            self.heard_world();
            let refused = match (&m, h.sender) {
                (Message::Sensors(_), Origin::Agent(u)) if u != self.me => Some("wrong-agent"),
                (Message::Sensors(_), _) => None,
                _ => Some("wrong-kind"),
            };
            match (m, refused) {
                (Message::Sensors(b), None) => {
                    if let Some((f, _)) = self.field.as_mut() {
                        f.on_batch(self.clock.now(), self.clock.wall_ns(), &b.batch);
                    }
                    self.batches.push_back(b);
                }
                (_, reason) => self.refuse(reason.unwrap_or("wrong-kind")),
            }
        }
        let received = self.pump_peers()?;
        self.stats.summaries_received += received.len() as u64;
        let now = self.clock.now();
        for s in received {
            if !self.opts.lockstep && !self.delay.is_zero() {
                self.held.push_back((now + self.delay, s));
            } else {
                self.inbox.receive(s);
            }
        }
        while self.held.front().is_some_and(|(t, _)| *t <= now) {
            if let Some((_, s)) = self.held.pop_front() {
                self.inbox.receive(s);
            }
        }
        Ok(())
    }

    fn heard_world(&mut self) {
        self.last_from_world = self.clock.now();
        self.world_seen = true;
    }

    /// The summaries the peers sent since the last call; notes their start-up pings.
    fn pump_peers(&mut self) -> Result<Vec<BeliefSummary>, NodeError> {
        let mut received = Vec::new();
        let mut answer_ping = false;
        for p in &mut self.peers {
            while let Some((h, m)) = p.sub.try_recv()? {
                if h.sender != Origin::Agent(p.user) {
                    *self.mismatched.entry("wrong-agent").or_default() += 1;
                    continue;
                }
                match m {
                    Message::Belief(mut b) if b.user == p.user => {
                        p.heard = true;
                        p.lost = false;
                        if let Some((f, _)) = self.field.as_mut() {
                            b.stamp_ns = f.on_summary(self.clock.now(), p.user, h.stamp_ns, b.stamp_ns);
                        }
                        received.push(b);
                    }
                    Message::Control(Control::Hello { agent, incarnation }) if agent == p.user => {
                        p.heard = true;
                        if self.started {
                            // A peer starting after us (a restart) waits to hear from us.
                            answer_ping = true;
                            if p.incarnation.is_some_and(|old| old != incarnation) && !p.lost {
                                // A new incarnation: its predecessor's summaries stop.
                                p.lost = true;
                                self.stats.peers_marked_lost += 1;
                            }
                        }
                        p.incarnation = Some(incarnation);
                    }
                    Message::Belief(_) | Message::Control(Control::Hello { .. }) => {
                        *self.mismatched.entry("wrong-agent").or_default() += 1;
                    }
                    _ => *self.mismatched.entry("wrong-kind").or_default() += 1,
                }
            }
        }
        if answer_ping {
            self.ping()?;
        }
        self.pump_discovered(&mut received)?;
        Ok(received)
    }

    /// A field agent: the summaries of every agent but itself; a new sender is a new peer.
    fn pump_discovered(&mut self, received: &mut Vec<BeliefSummary>) -> Result<(), NodeError> {
        let Some(sub) = self.discovery.as_mut() else {
            return Ok(());
        };
        let mut arrived = Vec::new();
        while let Some(m) = sub.try_recv()? {
            arrived.push(m);
        }
        for (h, m) in arrived {
            let from = match h.sender {
                // Our own summaries come back through the pattern.
                Origin::Agent(u) if u == self.me => continue,
                Origin::Agent(u) => u,
                Origin::World => {
                    self.refuse("wrong-agent");
                    continue;
                }
            };
            match m {
                Message::Belief(mut b) if b.user == from => {
                    self.inbox.add_peer(from);
                    if let Some((f, _)) = self.field.as_mut() {
                        b.stamp_ns = f.on_summary(self.clock.now(), from, h.stamp_ns, b.stamp_ns);
                    }
                    received.push(b);
                }
                Message::Control(Control::Hello { agent, .. }) if agent == from => {}
                _ => self.refuse("wrong-agent"),
            }
        }
        Ok(())
    }

    /// Counts a message that decoded but was not for us or not of its topic's kind.
    fn refuse(&mut self, reason: &'static str) {
        *self.mismatched.entry(reason).or_default() += 1;
        if let Some((f, _)) = self.field.as_mut() {
            f.reject(reason);
        }
    }

    fn run_loop(&mut self) -> Result<ExitReason, NodeError> {
        let mut next_liveness = self.clock.now() + LIVENESS_EVERY;
        loop {
            self.pump()?;
            if self.shutdown {
                return Ok(ExitReason::Shutdown);
            }
            if self.opts.stop_requested() {
                return Ok(ExitReason::Stopped);
            }
            if let Some(b) = self.batches.pop_front() {
                self.started = true;
                self.process(b)?;
                continue;
            }
            let now = self.clock.now();
            if let Some(t) = self.opts.world_timeout
                && now.saturating_sub(self.last_from_world) >= t
            {
                return Ok(ExitReason::WorldSilent);
            }
            self.publish_status()?;
            if now >= next_liveness {
                next_liveness = now + LIVENESS_EVERY;
                if self.world_vanished()? {
                    return Ok(ExitReason::WorldVanished);
                }
            }
            self.recall_batch(now)?;
            let wait = if self.opts.lockstep && !self.started {
                self.ping()?;
                PING_EVERY
            } else if let Some((t, _)) = self.held.front() {
                t.saturating_sub(now).min(IDLE_WAIT)
            } else {
                IDLE_WAIT
            };
            self.wait(wait)?;
        }
    }

    /// Whether the world is gone: its control topic has no publisher (an agent thread), or the
    /// world, this process's parent ([`NodeOptions::world_parent`]), ended. A world process only
    /// away from the bus (paused) is waited for, up to `world_timeout` of silence.
    fn world_vanished(&mut self) -> Result<bool, NodeError> {
        if self.opts.field || !self.world_seen {
            return Ok(false);
        }
        Ok(match self.opts.world_parent {
            Some(parent) => parent != std::os::unix::process::parent_id(),
            None => self.world.inner_mut().publishers()? == 0,
        })
    }

    /// Lockstep: asks for the next batch once it is [`RECALL_AFTER`] late.
    fn recall_batch(&mut self, now: Duration) -> Result<(), NodeError> {
        let Some(answered) = self.answered_at else {
            return Ok(());
        };
        if now.saturating_sub(answered) >= RECALL_AFTER && now.saturating_sub(self.recalled_at) >= RECALL_EVERY {
            self.recalled_at = now;
            self.send_control(self.hello())?;
        }
        Ok(())
    }

    /// A field agent's status, when one is due, with its peers' presence as the bus sees it.
    fn publish_status(&mut self) -> Result<(), NodeError> {
        let now = self.clock.now();
        if !self.field.as_ref().is_some_and(|(f, _)| f.status_due(now)) {
            return Ok(());
        }
        let mut decoding = std::collections::BTreeMap::new();
        for sub in self.subscriptions() {
            for (reason, n) in sub.rejected_by_reason() {
                *decoding.entry(reason).or_insert(0) += n;
            }
        }
        let mut alive = Vec::with_capacity(self.peers.len());
        for p in &mut self.peers {
            alive.push((p.user, p.sub.inner_mut().publishers()? > 0));
        }
        let live = match self.discovery.as_mut() {
            Some(sub) => Some(sub.inner_mut().live_keys()?),
            None => None,
        };
        let Some((f, publisher)) = self.field.as_mut() else {
            return Ok(());
        };
        for (user, is_alive) in alive {
            f.set_alive(user, is_alive);
        }
        if let Some(keys) = live {
            let (run, me) = (self.opts.run.as_str(), self.me);
            let present: Vec<UserId> = keys
                .iter()
                .filter_map(|k| agent_of_key(run, Stream::Belief, k))
                .filter(|&u| u != me)
                .collect();
            for gone in f.set_present(&present) {
                // Its token went: its last summary is no longer fused.
                self.inbox.remove_peer(gone);
            }
        }
        let status = f.status(now, &decoding);
        publisher.send(&Message::Status(status), self.clock.wall_ns())?;
        Ok(())
    }

    /// Lockstep: waits until every peer not marked lost has delivered a summary stamped at
    /// least `need_ns` (or is marked lost).
    fn barrier(&mut self, need_ns: u64) -> Result<(), NodeError> {
        let start = self.clock.now();
        let deadline = start + self.opts.peer_timeout;
        let mut next_check = start + PEER_LIVENESS_EVERY;
        loop {
            self.pump()?;
            if self.shutdown {
                return Ok(());
            }
            let missing: Vec<usize> = (0..self.peers.len())
                .filter(|&i| {
                    let p = &self.peers[i];
                    !p.lost && self.inbox.newest_stamp_ns(p.user).is_none_or(|s| s < need_ns)
                })
                .collect();
            if missing.is_empty() {
                return Ok(());
            }
            let now = self.clock.now();
            if now >= deadline {
                for i in missing {
                    self.mark_lost(i, "no summary within the barrier timeout");
                }
                return Ok(());
            }
            if now >= next_check {
                next_check = now + PEER_LIVENESS_EVERY;
                for i in missing {
                    if self.peers[i].sub.inner_mut().publishers()? == 0 {
                        self.mark_lost(i, "its belief publisher vanished");
                    }
                }
                continue;
            }
            self.wait(next_check.min(deadline) - now)?;
        }
    }

    fn mark_lost(&mut self, i: usize, why: &str) {
        let me = self.me;
        let p = &mut self.peers[i];
        if !p.lost {
            p.lost = true;
            self.stats.peers_marked_lost += 1;
            eprintln!("coloc-agent {}: peer {} marked lost: {why}", me.0, p.user.0);
        }
    }

    fn process(&mut self, b: Sensors) -> Result<(), NodeError> {
        if self.opts.lockstep && self.prev.is_some_and(|(tick, _)| b.tick <= tick) {
            return self.answer_again(b.tick);
        }
        if self.opts.lockstep
            && b.active
            && !self.peers.is_empty()
            && let Some((prev_tick, prev_ns)) = self.prev
            && prev_tick.checked_add(1) == Some(b.tick)
        {
            self.barrier(prev_ns)?;
            if self.shutdown {
                return Ok(());
            }
        }
        if b.active {
            self.follow_wanted(&b.batch)?;
        }
        let stamp_ns = b.batch.stamp_ns;
        let peers = if self.opts.lockstep {
            self.inbox.deliver(stamp_ns)
        } else {
            self.inbox.deliver_all()
        };
        self.last_estimate = None;
        if b.active {
            let t0 = self.clock.now();
            let o = self.agent.step(&b.batch, &peers);
            let filter_ns = u64::try_from(self.clock.now().saturating_sub(t0).as_nanos()).unwrap_or(u64::MAX);
            self.stats.steps += 1;
            let summary_bytes = match self.belief.as_mut() {
                Some(p) => p.send(&Message::Belief(o.summary.clone()), self.clock.wall_ns())?,
                None => 0,
            };
            if let Some((f, _)) = self.field.as_mut() {
                f.on_step(self.clock.now(), &o);
            }
            let e = estimate_report(self.me, &o, &peers, summary_bytes, filter_ns);
            self.estimate
                .send(&Message::Estimate(e.clone()), self.clock.wall_ns())?;
            self.last_estimate = Some(e);
        } else if let Some(p) = self.belief.as_mut() {
            let empty = BeliefSummary {
                user: self.me,
                tags: Vec::new(),
                seq: 0,
                stamp_ns,
                clusters: Vec::new(),
            };
            p.send(&Message::Belief(empty), self.clock.wall_ns())?;
        }
        if self.opts.lockstep {
            self.send_done(b.tick)?;
        }
        self.prev = Some((b.tick, stamp_ns));
        Ok(())
    }

    /// A following agent ([`Follow`]): subscribes to the peers the step over `batch` wants
    /// that it does not hear yet (their summaries reach the steps after this one), and drops
    /// those it has not wanted for the linger time.
    fn follow_wanted(&mut self, batch: &coloc_types::SensorBatch) -> Result<(), NodeError> {
        let Some(f) = self.follow.as_mut() else {
            return Ok(());
        };
        let now_ns = batch.stamp_ns;
        for t in self.agent.wanted_peer_tags(batch).unwrap_or_default() {
            if let Some(&u) = f.wearer.get(t) {
                f.wanted_at_ns.insert(u, now_ns);
            }
        }
        let (run, key) = (self.opts.run.as_str(), &self.opts.key);
        for (&user, _) in f.wanted_at_ns.iter().filter(|&(_, &at)| at == now_ns) {
            if !self.inbox.takes(user) {
                let sub =
                    MessageSubscriber::open(self.transport, run, Origin::Agent(user), Stream::Belief, MAX_DEPTH, key)?;
                self.inbox.add_peer(user);
                self.peers.push(PeerPort {
                    user,
                    sub,
                    heard: false,
                    incarnation: None,
                    lost: false,
                });
            }
        }
        let linger_ns = f.linger_ns;
        f.wanted_at_ns.retain(|_, at| now_ns.saturating_sub(*at) <= linger_ns);
        let (inbox, held, gone) = (&mut self.inbox, &mut self.held, &mut f.dropped);
        self.peers.retain(|p| {
            let keep = f.wanted_at_ns.contains_key(&p.user);
            if !keep {
                inbox.remove_peer(p.user);
                held.retain(|(_, s)| s.user != p.user);
                gone.bytes_received += p.sub.bytes_received();
                gone.transport_dropped += p.sub.inner().dropped();
                for (reason, n) in p.sub.rejected_by_reason() {
                    *gone.rejected_by_reason.entry(reason).or_default() += n;
                }
            }
            keep
        });
        Ok(())
    }

    /// The world sent a batch again: the answer to the last one was lost (a pause), so it is
    /// sent again, in new envelopes; an older batch needs nothing.
    fn answer_again(&mut self, tick: u64) -> Result<(), NodeError> {
        if self.prev.is_none_or(|(last, _)| last != tick) {
            return Ok(());
        }
        if let Some(e) = self.last_estimate.clone() {
            self.estimate.send(&Message::Estimate(e), self.clock.wall_ns())?;
        }
        self.send_done(tick)
    }

    fn send_done(&mut self, tick: u64) -> Result<(), NodeError> {
        self.send_control(Control::Done { agent: self.me, tick })?;
        self.answered_at = Some(self.clock.now());
        Ok(())
    }

    /// Stays until the world closes its control topic (it does once it holds every `Bye`), at
    /// most [`LINGER`]. Leaving at once can take the `Bye` with us: iceoryx2 unlinks a
    /// publisher's shared memory when its process ends, and a subscriber that had not mapped it
    /// yet loses the sample ("Lost chunk").
    fn linger(&mut self) -> Result<(), NodeError> {
        let deadline = self.clock.now() + LINGER;
        while self.clock.now() < deadline && self.world.inner_mut().publishers()? > 0 {
            std::thread::sleep(self.clock.real_wait(Duration::from_millis(10)));
        }
        Ok(())
    }

    fn fill_stats(&mut self) {
        let s = &mut self.stats;
        s.belief_bytes = self.belief.as_ref().map_or(0, MessagePublisher::bytes_sent);
        s.estimate_bytes = self.estimate.bytes_sent();
        s.control_bytes = self.control.bytes_sent();
        s.summaries_lost = self.inbox.lost();
        let mut dropped = 0;
        let mut by_reason = std::collections::BTreeMap::new();
        for sub in self.subscriptions() {
            add_counts(&mut by_reason, sub.rejected_by_reason());
            dropped += sub.inner().dropped();
        }
        add_counts(&mut by_reason, self.mismatched.iter().map(|(r, &n)| (r, n)));
        add_counts(&mut by_reason, [("unknown-peer", self.inbox.unknown())]);
        let retired = self.follow.as_ref().map(|f| &f.dropped);
        if let Some(r) = retired {
            add_counts(&mut by_reason, r.rejected_by_reason.iter().map(|(r, &n)| (r, n)));
        }
        let s = &mut self.stats;
        s.transport_dropped = dropped + retired.map_or(0, |r| r.transport_dropped);
        s.rejected_messages = by_reason.values().sum();
        s.rejected_by_reason = by_reason;
        s.belief_bytes_received = (self.peers.iter().map(|p| &p.sub))
            .chain(self.discovery.as_ref())
            .map(MessageSubscriber::bytes_received)
            .sum::<u64>()
            + retired.map_or(0, |r| r.bytes_received);
        s.peak_resident_kb = crate::peak_resident_kb().unwrap_or(0);
    }
}

#[cfg(test)]
#[path = "runtime_tests.rs"]
mod tests;
