//! coloc-lab: runs of the simulated world — the experiment runner behind `coloc-sim run`.
//!
//! A run ([`run`], [`run_with`]) calibrates the radio on the scenario's calibration walk, then
//! for every seed simulates the world once and runs every requested [`Mode`] and variant on it:
//! the individual or decentralized agents in this process (a `coloc_filter::Group`) or as a
//! fleet of agent processes or threads over a transport ([`Exec`]), the centralized filter in
//! this process. Every estimate is scored against the truth and against the posterior
//! Cramér–Rao bound; the run writes `summary.json`, `errors.csv` and SVG plots.

mod bound;
mod crlb;
mod error;
mod exec;
mod experiment;
mod fleet;
mod grid;
mod inproc;
mod job;
mod lost;
pub mod metrics;
mod mode;
mod outcome;
mod output;
pub mod plots;
pub mod scale;
mod seed;
mod setup;
mod shares;
mod step_errors;

pub use error::LabError;
pub use exec::{
    AgentProgram, AgentThread, Exec, ExecError, Kill, Perturb, TransportChoice, ZENOH_CLIENTS_FROM, ZenohAgents,
};
pub use experiment::{RunOptions, RunReport, run, run_with, work_units};
pub use grid::window;
pub use mode::Mode;
pub use outcome::{AgentBytes, ErrorRow, FreeRunOutcome, ModeOutcome, Outage, SeedOutcome, TransportOutcome};
pub use output::{Incomplete, ResultEntry, Summary, errors_csv, latency_table, paired_difference, table};
pub use setup::{RadioFits, calibrate};
