//! The bus over a SocketCAN interface (`can0`, `vcan0`), through the
//! `socketcan` crate: a CAN FD or classic raw socket whose kernel filters
//! pass exactly the identifiers in use (nothing from before they were set
//! is kept), with error frames switched on so that bus-off and
//! error-passive arrive as [`BusFault`]s.

use super::{Bus, BusError, Event};
use crate::safety::BusFault;
use crate::wire::{Frame, FrameId};
use socketcan::{
    CanAnyFrame, CanFdFrame, CanFdSocket, CanFilter, CanFrame, CanSocket, EmbeddedFrame,
    ExtendedId, Id, Socket, SocketOptions, StandardId,
};
use std::time::Duration;

// linux/can.h and linux/can/error.h
const CAN_EFF_FLAG: u32 = 0x8000_0000;
const CAN_RTR_FLAG: u32 = 0x4000_0000;
const CAN_SFF_MASK: u32 = 0x0000_07FF;
const CAN_EFF_MASK: u32 = 0x1FFF_FFFF;
const CAN_ERR_CRTL: u32 = 0x0000_0004;
const CAN_ERR_BUSOFF: u32 = 0x0000_0040;
const CAN_ERR_CRTL_RX_PASSIVE: u8 = 0x10;
const CAN_ERR_CRTL_TX_PASSIVE: u8 = 0x20;
const CAN_ERR_MASK_ALL: u32 = 0x1FFF_FFFF;

enum Raw {
    Classic(CanSocket),
    Fd(CanFdSocket),
}

/// A SocketCAN bus.
pub struct SocketCan {
    socket: Raw,
}

impl std::fmt::Debug for SocketCan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self.socket {
            Raw::Classic(_) => "SocketCan(classic)",
            Raw::Fd(_) => "SocketCan(fd)",
        })
    }
}

impl SocketCan {
    /// Opens `interface` (CAN FD if `fd`) receiving only `ids`. The
    /// filters are set once, here; nothing is reconfigured while running.
    pub fn open(interface: &str, fd: bool, ids: &[FrameId]) -> Result<SocketCan, std::io::Error> {
        let filters: Vec<CanFilter> = ids
            .iter()
            .map(|id| {
                if id.extended {
                    CanFilter::new(
                        id.id | CAN_EFF_FLAG,
                        CAN_EFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG,
                    )
                } else {
                    CanFilter::new(id.id, CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG)
                }
            })
            .collect();
        // The socket is bound (and receiving everything) before the
        // filters are set: what it queued in between is discarded.
        let socket = if fd {
            let s = CanFdSocket::open(interface)?;
            s.set_filters(&filters)?;
            s.set_error_filter(CAN_ERR_MASK_ALL)?;
            while s.read_frame_timeout(Duration::ZERO).is_ok() {}
            Raw::Fd(s)
        } else {
            let s = CanSocket::open(interface)?;
            s.set_filters(&filters)?;
            s.set_error_filter(CAN_ERR_MASK_ALL)?;
            while s.read_frame_timeout(Duration::ZERO).is_ok() {}
            Raw::Classic(s)
        };
        Ok(SocketCan { socket })
    }

    /// Sets the socket's receive buffer to `bytes`: past the system's
    /// limit where the process may (CAP_NET_ADMIN), else up to it; returns
    /// the size it took (the kernel reports twice that, its bookkeeping
    /// included). For a reader that must not drop frames while it is held
    /// up: the kernel's default holds a few hundred frames, and a full
    /// queue drops the newest.
    pub fn set_receive_buffer(&self, bytes: usize) -> Result<usize, std::io::Error> {
        use nix::sys::socket::{getsockopt, setsockopt, sockopt};
        let fd: &dyn std::os::fd::AsFd = match &self.socket {
            Raw::Classic(s) => s,
            Raw::Fd(s) => s,
        };
        setsockopt(&fd.as_fd(), sockopt::RcvBufForce, &bytes)
            .or_else(|_| setsockopt(&fd.as_fd(), sockopt::RcvBuf, &bytes))
            .and_then(|()| getsockopt(&fd.as_fd(), sockopt::RcvBuf))
            .map(|doubled| doubled / 2)
            .map_err(std::io::Error::from)
    }
}

fn id_of(frame: &Frame) -> Option<Id> {
    if frame.id.extended {
        ExtendedId::new(frame.id.id).map(Id::Extended)
    } else {
        u16::try_from(frame.id.id)
            .ok()
            .and_then(StandardId::new)
            .map(Id::Standard)
    }
}

fn frame_id(id: Id) -> FrameId {
    match id {
        Id::Standard(s) => FrameId::standard(u32::from(s.as_raw())),
        Id::Extended(e) => FrameId {
            id: e.as_raw(),
            extended: true,
        },
    }
}

/// The bus fault an error frame reports.
fn fault(bits: u32, data: &[u8]) -> BusFault {
    let passive = data
        .get(1)
        .is_some_and(|d| d & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE) != 0);
    if bits & CAN_ERR_BUSOFF != 0 {
        BusFault::BusOff
    } else if bits & CAN_ERR_CRTL != 0 && passive {
        BusFault::ErrorPassive
    } else {
        BusFault::ErrorFrame
    }
}

fn event(frame: CanAnyFrame) -> Option<Event> {
    match frame {
        CanAnyFrame::Normal(f) => Frame::new(frame_id(f.id()), f.data()).map(Event::Frame),
        CanAnyFrame::Fd(f) => Frame::new(frame_id(f.id()), f.data()).map(Event::Frame),
        CanAnyFrame::Error(e) => Some(Event::Fault(fault(e.error_bits(), e.data()))),
        CanAnyFrame::Remote(_) => None,
    }
}

impl Bus for SocketCan {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        let id = id_of(frame).ok_or(BusError::Io(std::io::ErrorKind::InvalidInput, 0))?;
        let invalid = BusError::Io(std::io::ErrorKind::InvalidInput, 0);
        match &self.socket {
            Raw::Fd(s) if frame.payload().len() > 8 => {
                let f = CanFdFrame::new(id, frame.payload()).ok_or(invalid)?;
                s.write_frame(&f)?;
            }
            Raw::Fd(s) => {
                let f = CanFrame::new(id, frame.payload()).ok_or(invalid)?;
                s.write_frame(&f)?;
            }
            Raw::Classic(s) => {
                let f = CanFrame::new(id, frame.payload()).ok_or(invalid)?;
                s.write_frame(&f)?;
            }
        }
        Ok(())
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Event>, BusError> {
        let read = match &self.socket {
            Raw::Fd(s) => s.read_frame_timeout(timeout),
            Raw::Classic(s) => s.read_frame_timeout(timeout).map(CanAnyFrame::from),
        };
        match read {
            Ok(f) => Ok(event(f)),
            Err(e)
                if e.kind() == std::io::ErrorKind::TimedOut
                    || e.kind() == std::io::ErrorKind::WouldBlock =>
            {
                Ok(None)
            }
            Err(e) => Err(e.into()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_frames_map_to_faults() {
        assert_eq!(fault(CAN_ERR_BUSOFF, &[0; 8]), BusFault::BusOff);
        assert_eq!(
            fault(
                CAN_ERR_CRTL,
                &[0, CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 0, 0]
            ),
            BusFault::ErrorPassive
        );
        assert_eq!(fault(CAN_ERR_CRTL, &[0; 8]), BusFault::ErrorFrame);
        assert_eq!(fault(0x08, &[]), BusFault::ErrorFrame);
    }

    #[test]
    fn ids_convert_both_ways() {
        for id in [
            FrameId::standard(0x7FF),
            FrameId {
                id: 0x1FFF_FFFF,
                extended: true,
            },
        ] {
            let f = Frame::new(id, &[]).unwrap();
            assert_eq!(frame_id(id_of(&f).unwrap()), id);
        }
        assert!(id_of(&Frame::new(FrameId::standard(0x800), &[]).unwrap()).is_none());
    }

    #[test]
    fn opening_a_missing_interface_fails_cleanly() {
        // Here the kernel may have no CAN at all; either way, no panic.
        assert!(SocketCan::open("nosuchcan0", true, &[FrameId::standard(0x110)]).is_err());
    }
}
