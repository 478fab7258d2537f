//! coloc-sim: scenarios, the simulated world and phone sensors, runners, metrics and plots.

pub mod centralized;
pub mod crlb;
pub mod datasets;
pub mod eval;
pub mod experiment;
pub mod export;
pub mod metrics;
pub mod multiprocess;
pub mod output;
pub mod plots;
pub mod runner;
pub mod scenario;
pub mod world;
