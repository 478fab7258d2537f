//! coloc-world: the simulated world — scenario files and what happens in them.
//!
//! - [`Scenario`]: the TOML schema (`deny_unknown_fields`, units in the keys) and its
//!   validation; every error names the file, the line and the key ([`ScenarioError`]).
//! - [`simulate`]: the users walk their routes step by step; each phone's accelerometer and
//!   magnetometer and each reader's RFID readings are generated from physics and the
//!   scenario's radio, each purpose on its own seeded stream ([`World`]).
//!
//! It produces the vocabulary's samples (`coloc-types`) and knows nothing of agents,
//! transports or runs.

mod cosine;
mod scenario;
mod world;

pub use scenario::{
    AnchorSection, CalibrationSection, EarthFieldSection, MAX_RUNS, RadioSection, RunSection, Scenario, ScenarioError,
    SensorsSection, UserSection,
};
pub use world::{
    NEAR_FIELD_M, UserRecording, Walk, World, link_mean_dbm, reading_sigma_db, simulate, simulate_on, stamp_ns,
};
