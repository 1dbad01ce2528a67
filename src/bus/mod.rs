//! The CAN bus as a small trait, and its implementations: SocketCAN, an
//! in-process loopback, and two wrappers, a seeded fault injector and a
//! tracer that writes the `candump -l` log format.
//!
//! A bus sends frames and receives [`Event`]s within a deadline; the
//! controller's error frames come out as typed [`BusFault`]s, not as data.
//! Errors map onto a small [`ErrorKind`]: retry next cycle, or fatal.

#![warn(clippy::arithmetic_side_effects)]

mod faults;
mod loopback;
mod socketcan;
mod trace;

pub use faults::{FaultInjector, Faults};
pub use loopback::{Loopback, loopback};
pub use socketcan::{SocketCan, event as socketcan_event};
pub use trace::Tracer;

use crate::safety::BusFault;
use crate::wire::Frame;
use std::time::{Duration, SystemTime};

/// What a receive call got.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Event {
    /// A data frame, with the time the kernel received it (SocketCAN's
    /// `SO_TIMESTAMPNS`; the send time on the loopback), if known. It is
    /// CLOCK_REALTIME, which may be stepped either way: the daemon bounds
    /// every difference of these it decides on by the cycles that passed.
    Frame(Frame, Option<SystemTime>),
    /// The controller reported an error condition.
    Fault(BusFault),
}

/// Whether an error is worth retrying.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorKind {
    /// Transient (no buffer space, interrupted): try again next cycle.
    Retry,
    /// The bus is gone (closed, interface down): stop.
    Fatal,
}

/// A bus operation failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum BusError {
    /// The transmit queue is full (ENOBUFS).
    #[error("no buffer space to send (ENOBUFS)")]
    NoBuffers,
    /// The other end or the interface is gone.
    #[error("the bus is closed")]
    Closed,
    /// Another OS error.
    #[error("bus I/O error: {0:?} (os error {1})")]
    Io(std::io::ErrorKind, i32),
}

impl BusError {
    /// Retry or fatal.
    pub fn kind(&self) -> ErrorKind {
        match self {
            BusError::NoBuffers => ErrorKind::Retry,
            BusError::Closed => ErrorKind::Fatal,
            BusError::Io(k, _) => match k {
                std::io::ErrorKind::Interrupted | std::io::ErrorKind::WouldBlock => {
                    ErrorKind::Retry
                }
                _ => ErrorKind::Fatal,
            },
        }
    }
}

impl From<std::io::Error> for BusError {
    fn from(e: std::io::Error) -> BusError {
        match e.raw_os_error() {
            Some(code) if code == nix::errno::Errno::ENOBUFS as i32 => BusError::NoBuffers,
            Some(code)
                if code == nix::errno::Errno::ENETDOWN as i32
                    || code == nix::errno::Errno::ENODEV as i32 =>
            {
                BusError::Closed
            }
            code => BusError::Io(e.kind(), code.unwrap_or(0)),
        }
    }
}

/// A CAN bus.
pub trait Bus {
    /// Sends one frame.
    fn send(&mut self, frame: &Frame) -> Result<(), BusError>;

    /// Waits at most `timeout` for one event; `None` when none came.
    fn recv(&mut self, timeout: Duration) -> Result<Option<Event>, BusError>;

    /// Opens the bus again after it failed (the interface went away and
    /// came back); nothing to do for a bus that cannot fail that way.
    fn reopen(&mut self) -> Result<(), BusError> {
        Ok(())
    }
}

impl<B: Bus + ?Sized> Bus for Box<B> {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        (**self).send(frame)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Event>, BusError> {
        (**self).recv(timeout)
    }

    fn reopen(&mut self) -> Result<(), BusError> {
        (**self).reopen()
    }
}
