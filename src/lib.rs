//! tbac: torque-bounded admittance control for a robot joint.
//!
//! The crate is layered so that the mathematics can be trusted on its own:
//!
//! - [`control`]: the controller family of Kikuuwe's paper as pure steps
//!   (no I/O, no clock, no allocation, no panics);
//! - [`math`]: proj, dzn and the projection onto a segment, shared by the
//!   controller and the simulated plant;
//! - [`config`]: the TOML configuration, read in two stages (raw serde
//!   structs, then validated types the core trusts);
//! - [`tools`]: the offline commands of the `tbac` binary, as library
//!   functions over readers and writers so they can be tested in-process.

pub mod config;
pub mod control;
pub mod math;
pub mod sim;
pub mod tools;
pub mod wire;
