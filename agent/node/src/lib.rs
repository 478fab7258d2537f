//! coloc-agent: one user's agent as a process on a network — the `coloc-agent` program.
//!
//! - [`AgentSpec`]: everything an agent needs to build its filter, as JSON (the simulator writes
//!   one per agent; in the field it is written by hand).
//! - [`run_node`]: the event loop over a bus: lockstep with a simulated world, or free-running
//!   in the field (the protocol is described at the top of `agent/node/src/runtime.rs`).
//! - [`Clock`]: the loop's only source of time, injected ([`SystemClock`] in the program,
//!   [`ManualClock`] in tests).
//! - [`Site`]: what every agent of a building shares (floor, anchors, radio, filter, users), as
//!   TOML.
//! - [`AgentArgs`] and [`status`]: the command line, shared by the `coloc-agent` binary and
//!   `coloc-sim agent`.

mod cli;
mod clock;
mod field;
mod floor_plan;
mod memory;
mod report;
mod runtime;
mod site;
mod spec;

pub use cli::{AgentArgs, CliError, field_spec, status};
pub use clock::{Clock, ManualClock, SystemClock};
pub use floor_plan::{FloorPlan, FloorPlanError, LocalFrame, parse_floor_geojson, point_in_ring};
pub use memory::{peak_resident_kb, reset_peak_resident};
pub use report::estimate_report;
pub use runtime::{ExitReason, NodeError, NodeOptions, NodeReport, run_node};
pub use site::{Site, SiteError, SiteRadio, SiteUser, SiteZenoh};
pub use spec::{AgentSpec, AnchorSpec, CooperationSpec, MapSpec, SpecError};
