//! The offline commands of the `tbac` binary, as functions over paths,
//! readers and writers: the binary only parses arguments.

pub mod demo;
pub mod figure;
pub mod joints;
pub mod plot;
pub mod sim;
pub mod step;
