//! Wire types: what travels between the world, the phones and the agents.
//!
//! Plain serde structs, deliberately separate from the scenario and filter types of the other
//! crates (this module depends on no workspace crate). They are encoded only by
//! [`crate::codec`]. Units are in the field names; time is `u64` nanoseconds.
//!
//! Belief clusters are `f32` on purpose (bandwidth). The filter side quantizes its summaries to
//! `f32` itself before using or publishing them, so the in-process and multi-process paths see
//! identical numbers.

use serde::{Deserialize, Serialize};

/// One accelerometer sample (device frame, m/s², gravity included).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WireAccel {
    /// Sample time, ns.
    pub stamp_ns: u64,
    /// Specific force along x, y, z, m/s².
    pub accel_mps2: [f64; 3],
}

/// One magnetometer sample (device frame, µT).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WireMag {
    /// Sample time, ns.
    pub stamp_ns: u64,
    /// Field along x, y, z, µT.
    pub mag_ut: [f64; 3],
}

/// One active-RFID reading: reader `reader` heard tag `tag` on its two antennas.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WireRfid {
    /// Reading time, ns.
    pub stamp_ns: u64,
    /// Reader number (the phone-side reader that heard the tag).
    pub reader: u8,
    /// Tag id (anchor tag or a peer's worn tag).
    pub tag: u32,
    /// RSS per antenna (index 0 = antenna A, 1 = antenna B), dBm; `None` = that antenna heard nothing.
    pub rss_dbm: [Option<f64>; 2],
}

/// The sensor samples the world (or a phone) sends to one agent for one tick.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SensorBatch {
    /// Lockstep: the tick number (the agent answers with `Control::Done` for it). Free-running:
    /// the sender's batch counter (informational).
    pub tick: u64,
    /// False: the user is not walking yet (a lockstep world sends such a batch, without
    /// samples, to a user before their start). The agent does not step its filter; it publishes
    /// an empty belief summary (so its peers' barrier does not wait for it) and `Done`.
    pub active: bool,
    /// End of the tick the batch covers, ns.
    pub stamp_ns: u64,
    /// Accelerometer samples, in time order.
    pub accel: Vec<WireAccel>,
    /// Magnetometer samples, in time order.
    pub mag: Vec<WireMag>,
    /// RFID readings, in time order.
    pub rfid: Vec<WireRfid>,
    /// Ranges to anchors (e.g. Wi-Fi RTT), in time order.
    pub ranges: Vec<WireRange>,
}

/// A measured distance to an anchor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WireRange {
    /// Measurement time, ns.
    pub stamp_ns: u64,
    /// The anchor's id.
    pub tag: u32,
    /// Measured distance, m.
    pub range_m: f64,
}

/// One Gaussian cluster of a belief summary.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WireCluster {
    /// Cluster weight (the weights of a summary sum to 1 up to rounding).
    pub weight: f32,
    /// Cluster mean, metres (x, y).
    pub mean_m: [f32; 2],
    /// Cluster covariance, m²: xx, xy, yy.
    pub cov_m2: [f32; 3],
}

/// A compressed belief an agent publishes to its peers.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BeliefSummary {
    /// Publishing agent id.
    pub agent: u32,
    /// Publisher-side sequence number of the summary.
    pub seq: u64,
    /// Time the belief refers to, ns.
    pub stamp_ns: u64,
    /// Clusters, heaviest first.
    pub clusters: Vec<WireCluster>,
}

/// An agent's position estimate for one tick, plus what its filter did during that step.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// Agent id.
    pub agent: u32,
    /// Time of the estimate, ns.
    pub stamp_ns: u64,
    /// Estimated position, metres (x, y).
    pub position_m: [f64; 2],
    /// Radius around the estimate holding 90 % of the belief, m (infinite: no belief).
    pub credible90_m: f64,
    /// The clusters the estimate came from.
    pub clusters: Vec<WireCluster>,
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
}

/// What an agent process sent and lost, reported when it leaves ([`Control::Bye`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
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
}

/// Control messages of a lockstep run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Control {
    /// An agent process is up and subscribed (on the agent's control topic). Also sent on its
    /// belief topic as a presence ping during start-up, so peers can tell their subscription
    /// to it works; belief subscribers ignore it.
    Hello {
        /// Agent id.
        agent: u32,
        /// Its OS process id.
        pid: u32,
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
        agent: u32,
        /// Tick number.
        tick: u64,
    },
    /// An agent is leaving.
    Bye {
        /// Agent id.
        agent: u32,
        /// What it sent and lost.
        stats: NodeStats,
    },
    /// The world ends the run: every agent exits.
    Shutdown,
}
