//! CANopen (CiA 301) and its drive profile CiA 402, as far as the master
//! of a servo drive in cyclic synchronous torque mode needs them.
//!
//! Pure, like [`crate::wire`]: frames in, typed messages out, and state
//! machines that are told the time (control cycles, or a [`Duration`]
//! since their start) rather than read a clock. No I/O: the daemon's
//! runner moves the frames ([`startup::Startup`] before the loop, the
//! loop itself after).
//!
//! - this module: node ids and the predefined connection set's COB-IDs,
//!   NMT commands, SYNC, heartbeat and EMCY messages;
//! - [`sdo`]: SDO expedited and segmented transfers, abort codes in words;
//! - [`cia402`]: the drive's power state machine, seen from the master;
//! - [`drive`]: one drive as the control loop sees it: PDOs ⇄ samples and
//!   commands, heartbeat and emergencies;
//! - [`startup`]: the start-up sequence, from boot-up to NMT start, as a
//!   sans-IO state machine with timeouts and retries.
//!
//! Why not a crate: the Rust CANopen stacks are young (`canopen-rs` went
//! from 0.1 to 0.6 within months, one maintainer, CiA 402 not wired) and
//! are built around an object dictionary and a node of their own, while a
//! master of one drive needs a handful of fixed-size codecs (each a few
//! bytes, table-tested here against CiA 301's definitions) and state
//! machines that fit the daemon's own timing and error types.
//!
//! [`Duration`]: std::time::Duration

pub mod cia402;
pub mod drive;
pub mod sdo;
pub mod startup;

use crate::wire::{Frame, FrameId};

/// Why a CANopen frame was not understood.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum CanOpenError {
    /// The payload is shorter or longer than the service's.
    #[error("frame {id}: {got} bytes, expected {expected}")]
    Length {
        /// Identifier.
        id: FrameId,
        /// What the service sends.
        expected: &'static str,
        /// What came.
        got: usize,
    },
    /// A heartbeat with a state CiA 301 does not define.
    #[error("frame {id}: heartbeat state {state:#04x} is not an NMT state")]
    NmtState {
        /// Identifier.
        id: FrameId,
        /// The state byte.
        state: u8,
    },
    /// An SDO reply whose command specifier is not one a server sends.
    #[error("frame {id}: SDO command {command:#04x} is not a reply")]
    SdoCommand {
        /// Identifier.
        id: FrameId,
        /// The command byte.
        command: u8,
    },
}

/// A CANopen node id, 1 ..= 127.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct NodeId(u8);

impl NodeId {
    /// `n` if it is a valid node id.
    pub fn new(n: u8) -> Option<NodeId> {
        (1..=127).contains(&n).then_some(NodeId(n))
    }

    /// The id.
    pub fn get(self) -> u8 {
        self.0
    }

    fn cob(self, base: u32) -> FrameId {
        FrameId::standard(base.saturating_add(u32::from(self.0)))
    }

    /// Its emergency messages (0x080 + node).
    pub fn emcy(self) -> FrameId {
        self.cob(0x080)
    }

    /// Its transmit PDO `k` (1 ..= 4): 0x180, 0x280, 0x380, 0x480 + node.
    pub fn tpdo(self, k: Pdo) -> FrameId {
        self.cob(u32::from(k.0).saturating_mul(0x100).saturating_add(0x080))
    }

    /// Its receive PDO `k` (1 ..= 4): 0x200, 0x300, 0x400, 0x500 + node.
    pub fn rpdo(self, k: Pdo) -> FrameId {
        self.cob(u32::from(k.0).saturating_mul(0x100).saturating_add(0x100))
    }

    /// Its SDO replies (server → client, 0x580 + node).
    pub fn sdo_reply(self) -> FrameId {
        self.cob(0x580)
    }

    /// Its SDO requests (client → server, 0x600 + node).
    pub fn sdo_request(self) -> FrameId {
        self.cob(0x600)
    }

    /// Its heartbeat and boot-up message (0x700 + node).
    pub fn heartbeat(self) -> FrameId {
        self.cob(0x700)
    }
}

impl std::fmt::Display for NodeId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "node {}", self.0)
    }
}

/// A PDO number, 1 ..= 4 (the predefined connection set's).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Pdo(u8);

impl Pdo {
    /// `k` if it is 1 ..= 4.
    pub fn new(k: u8) -> Option<Pdo> {
        (1..=4).contains(&k).then_some(Pdo(k))
    }

    /// The number.
    pub fn get(self) -> u8 {
        self.0
    }

    /// Its communication parameter object: 0x1400 (receive) or 0x1800
    /// (transmit) + k − 1.
    pub fn communication(self, transmit: bool) -> u16 {
        let base: u16 = if transmit { 0x1800 } else { 0x1400 };
        base.saturating_add(u16::from(self.0.saturating_sub(1)))
    }

    /// Its mapping object: 0x1600 (receive) or 0x1A00 (transmit) + k − 1.
    pub fn mapping(self, transmit: bool) -> u16 {
        let base: u16 = if transmit { 0x1A00 } else { 0x1600 };
        base.saturating_add(u16::from(self.0.saturating_sub(1)))
    }
}

/// The SYNC message's identifier.
pub const SYNC: FrameId = FrameId::standard(0x080);

/// The NMT service's identifier.
pub const NMT: FrameId = FrameId::standard(0x000);

/// CiA 301's SYNC producer: a frame per cycle, empty, or with the counter
/// that runs 1 ..= `overflow` (the producer's 0x1019, 2 … 240) and starts
/// again at 1, for drives whose PDOs start at a given count (0x1800:06).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SyncProducer {
    id: FrameId,
    overflow: u8,
    count: u8,
}

impl SyncProducer {
    /// SYNCs with identifier `id`; `overflow` 0: without the counter.
    pub fn new(id: FrameId, overflow: u8) -> SyncProducer {
        SyncProducer {
            id,
            overflow,
            count: 0,
        }
    }

    /// The next SYNC.
    pub fn frame(&mut self) -> Frame {
        if self.overflow == 0 {
            return Frame::fixed(self.id, []);
        }
        self.count = if self.count >= self.overflow {
            1
        } else {
            self.count.saturating_add(1)
        };
        Frame::fixed(self.id, [self.count])
    }
}

/// NMT node control commands (CiA 301 7.2.8.3.1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NmtCommand {
    /// Start remote node: to Operational.
    Start = 0x01,
    /// Stop remote node: to Stopped.
    Stop = 0x02,
    /// Enter pre-operational.
    EnterPreOperational = 0x80,
    /// Reset node (the application too).
    ResetNode = 0x81,
    /// Reset communication: the communication objects to their defaults,
    /// then a boot-up message.
    ResetCommunication = 0x82,
}

impl NmtCommand {
    /// The command's frame for `node`, or for every node if `None`.
    pub fn frame(self, node: Option<NodeId>) -> Frame {
        Frame::fixed(NMT, [self as u8, node.map_or(0, NodeId::get)])
    }
}

/// An NMT state as a heartbeat reports it (CiA 301 7.2.8.3.2).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NmtState {
    /// The boot-up message: the node has just (re)started its
    /// communication and is now pre-operational.
    BootUp,
    /// Stopped: no PDOs, no SDOs.
    Stopped,
    /// Operational: PDOs exchanged.
    Operational,
    /// Pre-operational: SDOs, no PDOs.
    PreOperational,
}

impl std::fmt::Display for NmtState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            NmtState::BootUp => "boot-up",
            NmtState::Stopped => "stopped",
            NmtState::Operational => "operational",
            NmtState::PreOperational => "pre-operational",
        })
    }
}

/// The state a heartbeat (or boot-up) frame reports. Bit 7 is the node
/// guarding toggle, ignored.
pub fn heartbeat(frame: &Frame) -> Result<NmtState, CanOpenError> {
    let &[state] = frame.payload() else {
        return Err(CanOpenError::Length {
            id: frame.id,
            expected: "1",
            got: frame.payload().len(),
        });
    };
    Ok(match state & 0x7F {
        0x00 => NmtState::BootUp,
        0x04 => NmtState::Stopped,
        0x05 => NmtState::Operational,
        0x7F => NmtState::PreOperational,
        _ => {
            return Err(CanOpenError::NmtState {
                id: frame.id,
                state,
            });
        }
    })
}

/// An emergency message (CiA 301 7.2.7): the error code, the error
/// register (0x1001) and five manufacturer-specific bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Emergency {
    /// Error code; 0x0000 is "error reset or no error".
    pub code: u16,
    /// The error register, 0x1001.
    pub register: u8,
    /// Manufacturer-specific error field.
    pub vendor: [u8; 5],
}

impl Emergency {
    /// Decodes an EMCY frame's 8 bytes.
    pub fn decode(frame: &Frame) -> Result<Emergency, CanOpenError> {
        let &[c0, c1, register, v0, v1, v2, v3, v4] = frame.payload() else {
            return Err(CanOpenError::Length {
                id: frame.id,
                expected: "8",
                got: frame.payload().len(),
            });
        };
        Ok(Emergency {
            code: u16::from_le_bytes([c0, c1]),
            register,
            vendor: [v0, v1, v2, v3, v4],
        })
    }

    /// Whether it says the errors are gone ("error reset or no error").
    pub fn is_reset(&self) -> bool {
        self.code == 0
    }

    /// What CiA 301's table of error codes calls the code (the specific
    /// communication codes, else the class of its high byte or nibble).
    pub fn meaning(&self) -> &'static str {
        match self.code {
            0x0000..=0x00FF => "error reset or no error",
            0x8110 => "CAN overrun (objects lost)",
            0x8120 => "CAN in error passive mode",
            0x8130 => "life guard or heartbeat error",
            0x8140 => "recovered from bus off",
            0x8150 => "CAN-ID collision",
            0x8210 => "PDO not processed due to length error",
            0x8220 => "PDO length exceeded",
            0x8230 => "DAM MPDO not processed",
            0x8240 => "unexpected SYNC data length",
            0x8250 => "RPDO timeout",
            0x8100..=0x81FF => "communication",
            0x8200..=0x82FF => "protocol error",
            0x8000..=0x8FFF => "monitoring",
            0x1000..=0x1FFF => "generic error",
            0x2100..=0x21FF => "current, device input side",
            0x2200..=0x22FF => "current inside the device",
            0x2300..=0x23FF => "current, device output side",
            0x2000..=0x2FFF => "current",
            0x3100..=0x31FF => "mains voltage",
            0x3200..=0x32FF => "voltage inside the device",
            0x3300..=0x33FF => "output voltage",
            0x3000..=0x3FFF => "voltage",
            0x4100..=0x41FF => "ambient temperature",
            0x4200..=0x42FF => "device temperature",
            0x4000..=0x4FFF => "temperature",
            0x5000..=0x5FFF => "device hardware",
            0x6000..=0x6FFF => "device software",
            0x7000..=0x7FFF => "additional modules",
            0x9000..=0x9FFF => "external error",
            0xF000..=0xFEFF => "additional functions",
            0xFF00..=0xFFFF => "device specific",
            _ => "reserved",
        }
    }
}

impl std::fmt::Display for Emergency {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let v = self.vendor;
        write!(
            f,
            "EMCY {:#06x} ({}), error register {:#04x}, manufacturer bytes {:02x} {:02x} {:02x} {:02x} {:02x}",
            self.code,
            self.meaning(),
            self.register,
            v[0],
            v[1],
            v[2],
            v[3],
            v[4]
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_predefined_connection_set() {
        let n = NodeId::new(5).unwrap();
        let p = |k| Pdo::new(k).unwrap();
        assert_eq!(n.emcy(), FrameId::standard(0x085));
        assert_eq!(n.tpdo(p(1)), FrameId::standard(0x185));
        assert_eq!(n.tpdo(p(4)), FrameId::standard(0x485));
        assert_eq!(n.rpdo(p(1)), FrameId::standard(0x205));
        assert_eq!(n.rpdo(p(4)), FrameId::standard(0x505));
        assert_eq!(n.sdo_reply(), FrameId::standard(0x585));
        assert_eq!(n.sdo_request(), FrameId::standard(0x605));
        assert_eq!(n.heartbeat(), FrameId::standard(0x705));
        assert_eq!(p(2).communication(false), 0x1401);
        assert_eq!(p(2).communication(true), 0x1801);
        assert_eq!(p(3).mapping(false), 0x1602);
        assert_eq!(p(3).mapping(true), 0x1A02);
        assert!(NodeId::new(0).is_none() && NodeId::new(128).is_none());
        assert!(NodeId::new(127).is_some());
        assert!(Pdo::new(0).is_none() && Pdo::new(5).is_none());
    }

    #[test]
    fn nmt_sync_and_heartbeat_frames() {
        let n = NodeId::new(5).unwrap();
        let f = NmtCommand::ResetCommunication.frame(Some(n));
        assert_eq!((f.id, f.payload()), (NMT, &[0x82, 5][..]));
        assert_eq!(NmtCommand::Start.frame(None).payload(), &[0x01, 0]);
        let mut plain = SyncProducer::new(SYNC, 0);
        assert_eq!(plain.frame().payload(), &[] as &[u8]);
        let mut counting = SyncProducer::new(SYNC, 3);
        let counts: Vec<u8> = (0..7).map(|_| counting.frame().payload()[0]).collect();
        assert_eq!(counts, [1, 2, 3, 1, 2, 3, 1]);
        let hb = |b: &[u8]| heartbeat(&Frame::new(n.heartbeat(), b).unwrap());
        assert_eq!(hb(&[0x00]), Ok(NmtState::BootUp));
        assert_eq!(hb(&[0x04]), Ok(NmtState::Stopped));
        assert_eq!(hb(&[0x85]), Ok(NmtState::Operational), "toggle bit");
        assert_eq!(hb(&[0x7F]), Ok(NmtState::PreOperational));
        assert!(matches!(hb(&[0x01]), Err(CanOpenError::NmtState { .. })));
        assert!(matches!(hb(&[]), Err(CanOpenError::Length { .. })));
    }

    #[test]
    fn emergencies_decode_and_read_in_words() {
        let n = NodeId::new(5).unwrap();
        let f = Frame::new(n.emcy(), &[0x10, 0x23, 0x03, 1, 2, 3, 4, 5]).unwrap();
        let e = Emergency::decode(&f).unwrap();
        assert_eq!(
            (e.code, e.register, e.vendor),
            (0x2310, 0x03, [1, 2, 3, 4, 5])
        );
        assert_eq!(e.meaning(), "current, device output side");
        assert_eq!(
            e.to_string(),
            "EMCY 0x2310 (current, device output side), error register 0x03, manufacturer bytes 01 02 03 04 05"
        );
        for (code, meaning) in [
            (0x0000, "error reset or no error"),
            (0x8130, "life guard or heartbeat error"),
            (0x8250, "RPDO timeout"),
            (0x8101, "communication"),
            (0x8611, "monitoring"),
            (0x4210, "device temperature"),
            (0xFF01, "device specific"),
        ] {
            let e = Emergency {
                code,
                register: 0,
                vendor: [0; 5],
            };
            assert_eq!(e.meaning(), meaning, "{code:#06x}");
        }
        assert!(Emergency::decode(&Frame::new(n.emcy(), &[0; 7]).unwrap()).is_err());
    }
}
