//! The messages of the protocol: what travels between the world (or a phone), the agents and
//! whoever watches them. Samples, summaries and estimates are the vocabulary's own types
//! (`coloc-types`); this module adds only what the protocol itself needs (tick numbers,
//! per-step counters, control). Encoded only by [`crate::codec`].

use std::collections::BTreeMap;

use coloc_types::{BeliefSummary, Estimate, P2, SensorBatch, UserId};
use serde::{Deserialize, Serialize};

/// The sensor samples the world (or a phone) sends to one agent for one tick.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Sensors {
    /// Lockstep: the tick number (the agent answers with `Control::Done` for it). Free-running:
    /// the sender's batch counter (informational).
    pub tick: u64,
    /// False: the user is not walking yet (a lockstep world sends such a batch, without
    /// samples, to a user before their start). The agent does not step its filter; it publishes
    /// an empty belief summary (so its peers' barrier does not wait for it) and `Done`.
    pub active: bool,
    /// The samples.
    pub batch: SensorBatch,
}

/// An agent's estimate for one step, plus what its filter did during that step.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EstimateReport {
    /// The estimate.
    pub estimate: Estimate,
    /// Steps detected during this step of the filter.
    pub steps: u32,
    /// Times the filter recovered from a degenerate state during this step.
    pub recoveries: u32,
    /// Sensor samples rejected (NaN, out of range) during this step.
    pub rejected_samples: u32,
    /// Peer readings fused against a peer's summary during this step.
    pub peer_updates: u32,
    /// Readings of worn tags that could not be used during this step.
    pub unused_readings: u32,
    /// Bytes of the belief-summary envelope published for this step (0: none published).
    pub summary_bytes: u32,
    /// Time spent inside the filter's step, ns (wall clock of the agent).
    pub filter_ns: u64,
    /// The peer summaries the step was given, in the order given: with the step's sensor batch,
    /// all a replay needs to step the same filter to the same estimate.
    pub peer_summaries: Vec<SummaryRef>,
}

/// Which summary a step was given: its sender, its own sequence number and its stamp as the
/// receiver used it (a field agent moves peers' stamps onto its own clock).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SummaryRef {
    /// The peer.
    pub agent: UserId,
    /// [`BeliefSummary::seq`].
    pub seq: u64,
    /// The stamp the filter saw, ns.
    pub stamp_ns: u64,
}

/// What an agent process sent and lost, reported when it leaves ([`Control::Bye`]).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct NodeStats {
    /// Envelope bytes sent on the belief topic (summaries and presence pings).
    pub belief_bytes: u64,
    /// Envelope bytes sent on the estimate topic.
    pub estimate_bytes: u64,
    /// Envelope bytes sent on the agent's control topic.
    pub control_bytes: u64,
    /// Filter steps taken.
    pub steps: u64,
    /// Received messages that did not decode or were of an unexpected kind.
    pub rejected_messages: u64,
    /// Messages the transport reported lost on this agent's subscriptions.
    pub transport_dropped: u64,
    /// Peer summaries dropped on purpose (`--loss`).
    pub summaries_lost: u64,
    /// Times a peer was marked lost (barrier timeout or its publisher vanished).
    pub peers_marked_lost: u32,
    /// `rejected_messages` by reason (`unauthenticated`, `replayed`, `wrong-agent`,
    /// `implausible`, …).
    pub rejected_by_reason: std::collections::BTreeMap<String, u64>,
    /// Peer summaries handed to the filter's inbox.
    pub summaries_received: u64,
    /// Envelope bytes taken from the belief topics: the summaries and the start-up pings.
    pub belief_bytes_received: u64,
    /// The agent process's peak resident memory (its own `VmHWM`), kB; 0 where unknown.
    pub peak_resident_kb: u64,
}

/// Adds `counts` (reason, count) into `into`, leaving out zeros: how refusals counted in
/// several places (subscriptions, agents, runs) are summed by reason.
pub fn add_counts<R: AsRef<str>>(
    into: &mut std::collections::BTreeMap<String, u64>,
    counts: impl IntoIterator<Item = (R, u64)>,
) {
    for (reason, n) in counts {
        if n > 0 {
            *into.entry(reason.as_ref().to_string()).or_default() += n;
        }
    }
}

/// Control messages of a lockstep run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum Control {
    /// An agent process is up and subscribed (on the agent's control topic). Also sent on its
    /// belief topic as a presence ping during start-up, so peers can tell their subscription
    /// to it works; belief subscribers ignore it.
    Hello {
        /// Agent id.
        agent: UserId,
        /// Tells this run of the agent from an earlier one with the same id (an agent process
        /// sends its OS process id): a new value means the agent restarted.
        incarnation: u32,
    },
    /// The world announces tick `tick` (its sensors are published).
    Tick {
        /// Simulated time of the tick, ns.
        stamp_ns: u64,
        /// Tick number.
        tick: u64,
    },
    /// An agent finished tick `tick` (its summary and estimate are published).
    Done {
        /// Agent id.
        agent: UserId,
        /// Tick number.
        tick: u64,
    },
    /// An agent is leaving.
    Bye {
        /// Agent id.
        agent: UserId,
        /// What it sent and lost.
        stats: NodeStats,
    },
    /// The world ends the run: every agent exits.
    Shutdown,
}

/// A field agent's health, published once a second on its `status` topic.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Status {
    /// Seconds since the agent started.
    pub uptime_s: f64,
    /// What this agent speaks.
    pub versions: Versions,
    /// The sensor input.
    pub inputs: InputStatus,
    /// Messages and samples refused since the start, by reason (`not-coloc`, `truncated`,
    /// `unsupported-version`, `malformed`, `non-finite`, `wrong-kind`, `wrong-agent`,
    /// `unknown-type`, `oversized`, `rejected-samples`…): never a crash, never silent.
    pub rejected: BTreeMap<String, u64>,
    /// Every peer heard of: its summaries received or its token seen (a field agent has no
    /// peer list).
    pub peers: Vec<PeerStatus>,
    /// The filter.
    pub filter: FilterHealth,
    /// This agent's sensor clock minus its wall clock, s (from the batches' arrival; `None`
    /// before the first batch).
    pub sensor_clock_offset_s: Option<f64>,
}

/// The versions an agent speaks.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Versions {
    /// The coloc release.
    pub coloc: String,
    /// The JSON contract's version.
    pub json: u16,
    /// The binary envelope's schema version.
    pub binary: u16,
}

/// The sensor input of a field agent.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct InputStatus {
    /// Batches taken since the start.
    pub batches: u64,
    /// Batches per second over the last status period.
    pub batches_per_s: f64,
    /// Samples (accelerometer, magnetometer, RFID, ranges) per second over the last period.
    pub samples_per_s: f64,
    /// Seconds since the last batch (`None`: none yet).
    pub last_batch_age_s: Option<f64>,
}

/// What an agent knows of one peer.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PeerStatus {
    /// The peer.
    pub agent: UserId,
    /// Whether the peer's belief publisher is present (its liveliness token, over zenoh).
    pub alive: bool,
    /// Summaries received from it.
    pub summaries: u64,
    /// Seconds since its last summary arrived (`None`: never).
    pub last_summary_age_s: Option<f64>,
    /// Readings of its tag fused against its summaries since the start.
    pub fused: u64,
    /// Seconds since one was last fused (`None`: never).
    pub last_fused_age_s: Option<f64>,
    /// Its sensor clock minus this agent's, s, estimated from the summaries' send and belief
    /// stamps (`None`: not yet). Its summaries are moved onto this agent's clock before they are
    /// fused, so a phone whose clock is off still cooperates.
    pub clock_offset_s: Option<f64>,
}

/// A filter's health.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct FilterHealth {
    /// Steps taken.
    pub steps: u64,
    /// Effective sample size over the particle count at the last step (1: all particles equal).
    pub ess_fraction: f64,
    /// Recoveries (re-seeds) since the start.
    pub recoveries: u64,
    /// Peer readings fused since the start.
    pub peer_updates: u64,
    /// Radius holding 90 % of the belief at the last step, m (`None`: no belief).
    pub radius90_m: Option<f64>,
}

/// Where a recorded user really was: a feeder replaying a log publishes it beside the sensors,
/// for whoever scores the estimates.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    /// The user.
    pub user: UserId,
    /// When, ns (the same clock as the user's sensor stamps).
    pub stamp_ns: u64,
    /// Where, m (floor frame).
    pub position_m: P2,
}

/// A decoded or to-be-encoded message body.
#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    /// Sensor samples for one agent and tick.
    Sensors(Sensors),
    /// A belief summary.
    Belief(BeliefSummary),
    /// A position estimate.
    Estimate(EstimateReport),
    /// A lockstep control message.
    Control(Control),
    /// A field agent's status.
    Status(Status),
    /// A recorded user's true position.
    Truth(Truth),
}
