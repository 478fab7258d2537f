//! The end-to-end tests: one test binary of modules, so the workspace links it once.

mod attacks;
mod determinism;
mod faults;
mod invalid_scenarios;
mod layout;
mod one_user_joint_filter;
mod paper_replica;
mod reference;
mod rtt_venues;
mod sparse_anchors;
mod transports;
