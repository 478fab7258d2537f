//! coloc-agent: one pedestrian's localization filter.
//!
//! The core is pure and deterministic: [`Agent::step`] takes a batch of sensor samples and the
//! peers' latest belief summaries and returns the estimate, the clusters of the belief, the summary
//! to publish and what the filter had to recover from. No I/O, no clock, no threads; randomness
//! comes from a seeded ChaCha stream owned by the agent.

pub mod agent;
pub mod belief;
pub mod clustering;
pub mod compass;
pub mod floor_map;
pub mod geometry;
pub mod ids;
pub mod joint;
pub mod likelihood;
pub mod motion;
pub mod node;
pub mod particles;
pub mod path_loss;
pub mod pdr;
pub mod rng;

pub use agent::{
    Agent, AgentConfig, AgentInput, AgentOutput, Cooperation, DoubleCounting, FilterConfig, RangeReading, Variant,
};
pub use belief::{BeliefSummary, SummaryCluster};
pub use clustering::Cluster;
pub use floor_map::FloorMap;
pub use ids::{TagId, UserId};
pub use likelihood::RangeModel;
pub use path_loss::PathLossModel;
