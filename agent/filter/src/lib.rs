//! coloc-filter: one pedestrian's localization filter, and the paper's centralized reference.
//!
//! The core is pure and deterministic: [`Agent::step`] takes one batch of sensor samples and the
//! peers' latest belief summaries and returns the estimate, the clusters of the belief, the
//! summary to publish and what the filter had to recover from. No I/O, no clock, no threads
//! (its `clippy.toml` refuses them); randomness comes from seeded ChaCha streams ([`stream`]).
//!
//! - Motion: pedestrian dead reckoning (step detection, Weinberg length, tilt-compensated compass
//!   with the §4.3 ellipse correction) or a random walk; each particle carries its own compass
//!   bias.
//! - Updates: anchor RSS (log-distance path loss, robust), ranges (Wi-Fi RTT), and RSS of a peer's
//!   tag against that peer's [`BeliefSummary`](coloc_types::BeliefSummary); walls kill particles
//!   (map matching).
//! - Estimate: the paper's greedy clusters (§2.7); the summary is the heaviest of them.
//! - Exchange: an [`Inbox`] decides which peer summaries a step fuses (the lockstep rule); a
//!   [`Group`] steps N agents through their inboxes in one process.
//! - [`CentralFilter`]: one filter over every user (the paper's, and a per-user block variant),
//!   the reference the agents are measured against.

#![deny(missing_docs)]

mod agent;
mod belief;
mod centralized;
mod clustering;
mod compass;
mod config;
mod events;
mod evidence;
mod fast_math;
mod floor_map;
mod geometry;
mod group;
mod hearing;
mod inbox;
mod joint;
mod known;
mod likelihood;
mod link_memory;
mod lookup;
mod motion;
mod output;
mod particles;
mod path_loss;
mod pdr;
mod rng;

pub use agent::Agent;
pub use belief::summarize;
pub use centralized::{CentralConfig, CentralFilter, CentralOutput, CentralResampling};
pub use clustering::{Cluster, ClusterSeed};
pub use config::{
    AgentConfig, ConfigError, Cooperation, DoubleCounting, FilterConfig, MAX_PARTICLES, Variant, validate_filter,
};
pub use fast_math::upper_tail;
pub use floor_map::{FLOOR_CELL_M, FloorMap, FloorSpec, MapError};
pub use geometry::{dist_m, segments_intersect};
pub use group::{AgentStep, Group};
pub use inbox::{Delivery, DeliveryError, Inbox};
pub use joint::UserBelief;
pub use likelihood::RangeModel;
pub use link_memory::Coherence;
pub use motion::{StepEvent, replay_steps};
pub use output::{AgentOutput, Recovery, RecoveryKind};
pub use path_loss::{FitError, MIN_DIST_M, PathLossFit, PathLossModel, fit_path_loss};
pub use pdr::{GRAVITY_MPS2, Step, StepDetector, StepDetectorConfig, weinberg_step_length_m};
pub use rng::{Stream, stream};
