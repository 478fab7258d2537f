//! coloc-types: the vocabulary every coloc crate speaks.
//!
//! Identifiers, one phone's sensor samples, the belief summary agents exchange and the estimate
//! an agent reports. These are the very types that travel on the wire (inside the versioned
//! envelope of `coloc-proto`), that the filter consumes and that the simulator produces: one
//! sample, one type, from the world to the estimate. Plain data with serde derives, nothing else.
//!
//! Units are in the field names; time is `u64` nanoseconds; positions are metres in the map frame.

#![deny(missing_docs)]

use serde::{Deserialize, Serialize};

/// A point or vector in the floor plane, metres.
pub type P2 = [f64; 2];

/// An RFID tag (a fixed anchor or the tag a user wears).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct TagId(pub u32);

/// A user, i.e. one agent.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct UserId(pub u32);

impl std::fmt::Display for TagId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "tag{}", self.0)
    }
}

impl std::fmt::Display for UserId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "user{}", self.0)
    }
}

/// One accelerometer sample: specific force in the phone's frame, gravity included.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AccelSample {
    /// Sample time, ns.
    pub stamp_ns: u64,
    /// x, y, z, m/s².
    pub accel_mps2: [f64; 3],
}

/// One magnetometer sample in the phone's frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MagSample {
    /// Sample time, ns.
    pub stamp_ns: u64,
    /// x, y, z, µT.
    pub mag_ut: [f64; 3],
}

/// One beacon of a tag as heard by the user's reader on its two antennas.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RfidReading {
    /// Reading time, ns.
    pub stamp_ns: u64,
    /// The tag heard (an anchor or a peer's worn tag).
    pub tag: TagId,
    /// RSS per antenna (A, B), dBm; `None`: that antenna heard nothing.
    pub rss_dbm: [Option<f64>; 2],
}

impl RfidReading {
    /// The mean over the antennas that heard the tag: the two antennas see the same shadowing,
    /// so the mean is one reading, not two independent ones.
    pub fn mean_rss_dbm(&self) -> Option<f64> {
        let heard: Vec<f64> = self.rss_dbm.iter().flatten().copied().collect();
        (!heard.is_empty()).then(|| heard.iter().sum::<f64>() / heard.len() as f64)
    }
}

/// A measured distance to the anchor whose id is `tag` (a Wi-Fi RTT responder, say).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RangeReading {
    /// Measurement time, ns.
    pub stamp_ns: u64,
    /// The anchor.
    pub tag: TagId,
    /// Measured distance, m.
    pub range_m: f64,
}

/// Everything one phone delivered since the previous batch, up to `stamp_ns`; each list in time
/// order.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SensorBatch {
    /// End of the period the batch covers, ns.
    pub stamp_ns: u64,
    /// Accelerometer samples.
    pub accel: Vec<AccelSample>,
    /// Magnetometer samples.
    pub mag: Vec<MagSample>,
    /// RFID readings.
    pub rfid: Vec<RfidReading>,
    /// Ranges to anchors (e.g. Wi-Fi RTT).
    pub ranges: Vec<RangeReading>,
}

/// One Gaussian component of a belief summary, in `f32` (bandwidth): the filter quantizes its
/// summaries itself, so a peer fuses the same numbers whether or not they crossed a process
/// boundary.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SummaryCluster {
    /// Weight; a summary's weights sum to 1 up to rounding.
    pub weight: f32,
    /// Mean, m (x, y).
    pub mean_m: [f32; 2],
    /// Covariance `[xx, xy, yy]`, m².
    pub cov_m2: [f32; 3],
}

/// The most clusters a belief summary may carry (the largest budget a filter may be given).
pub const MAX_SUMMARY_CLUSTERS: usize = 32;
/// The most tags one user may wear in a summary.
pub const MAX_SUMMARY_TAGS: usize = 16;

/// The compressed belief an agent publishes to its peers after every step.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BeliefSummary {
    /// The publishing agent.
    pub user: UserId,
    /// The tags its user wears: a receiver fuses a reading of one of them against this
    /// summary, with no list of who wears what (discovery).
    pub tags: Vec<TagId>,
    /// Counts the summaries this agent has published; a restarted agent starts again at 0.
    pub seq: u64,
    /// Time the belief refers to, ns.
    pub stamp_ns: u64,
    /// Heaviest first; empty for an agent not walking yet (or a degenerate filter).
    pub clusters: Vec<SummaryCluster>,
}

impl BeliefSummary {
    /// Why this summary cannot be a filter's belief, if it cannot: more clusters or tags than
    /// any filter publishes, a weight outside [0, 1] or weights that do not sum to 1, a
    /// non-finite or implausibly far mean (beyond 10 000 km), a negative or non-finite
    /// variance. The tolerances allow for the `f32` rounding of real summaries.
    pub fn implausible(&self) -> Option<String> {
        if self.clusters.len() > MAX_SUMMARY_CLUSTERS || self.tags.len() > MAX_SUMMARY_TAGS {
            return Some(format!(
                "{} clusters and {} tags (at most {MAX_SUMMARY_CLUSTERS} and {MAX_SUMMARY_TAGS})",
                self.clusters.len(),
                self.tags.len()
            ));
        }
        let mut total = 0.0f64;
        for (k, c) in self.clusters.iter().enumerate() {
            let w = f64::from(c.weight);
            let [xx, xy, yy] = c.cov_m2.map(f64::from);
            let far = c.mean_m.iter().any(|m| !(m.is_finite() && m.abs() < 1e7));
            // Not a correlation check: the remainder component, a difference of moments, can
            // round to a slightly indefinite matrix, which the filter copes with.
            let bad_cov = ![xx, xy, yy].iter().all(|v| v.is_finite()) || xx < -1e-3 || yy < -1e-3;
            if !(0.0..=1.0 + 1e-6).contains(&w) || far || bad_cov {
                return Some(format!("cluster {k} is not a belief's: {c:?}"));
            }
            total += w;
        }
        if !self.clusters.is_empty() && (total - 1.0).abs() > 1e-3 {
            return Some(format!("weights sum to {total}, not 1"));
        }
        None
    }
}

/// An agent's position estimate after one step.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// The agent.
    pub user: UserId,
    /// Time of the estimate, ns.
    pub stamp_ns: u64,
    /// The heaviest cluster's mean, m (x, y).
    pub position_m: P2,
    /// Radius around the estimate holding 90 % of the belief, m (infinite: no belief).
    pub credible90_m: f64,
    /// Direction of walking, rad, counter-clockwise from the map's x axis (`None`: not known,
    /// e.g. no step yet or a filter without dead reckoning).
    pub heading_rad: Option<f64>,
    /// The belief the estimate came from, as published (heaviest first).
    pub clusters: Vec<SummaryCluster>,
}
