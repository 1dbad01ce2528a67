//! The offline commands of the `tbac` binary, as functions over readers and
//! writers: the binary only parses arguments and opens files.

pub mod demo;
pub mod plot;
pub mod sim;
pub mod step;
