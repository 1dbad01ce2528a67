//! SDO transfers (CiA 301 7.2.4), the client's side: expedited download
//! and upload, segmented upload (a value longer than 4 bytes, such as a
//! device name), abort codes in words, and [`SdoClient`], one transfer at
//! a time with a timeout and retries, told the time by its caller.
//!
//! Every transfer ends, whatever the server sends: a segmented upload is
//! bounded in bytes ([`SEGMENTED_MAX`]) and segments ([`SEGMENTS_MAX`];
//! a segment before the last carries data), must bring the size it
//! indicated, and the whole transfer, retries included, ends within
//! [`SdoClient::transfer_limit`].

use super::{CanOpenError, NodeId};
use crate::wire::Frame;
use std::time::Duration;

/// An object dictionary entry: index and sub-index.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Address {
    /// Index.
    pub index: u16,
    /// Sub-index.
    pub sub: u8,
}

impl Address {
    /// `index:sub`.
    pub const fn new(index: u16, sub: u8) -> Address {
        Address { index, sub }
    }

    fn bytes(self) -> [u8; 3] {
        let [lo, hi] = self.index.to_le_bytes();
        [lo, hi, self.sub]
    }

    fn of(payload: &[u8]) -> Address {
        Address::new(u16::from_le_bytes([payload[1], payload[2]]), payload[3])
    }
}

impl std::fmt::Display for Address {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "0x{:04X}:{:02X}", self.index, self.sub)
    }
}

/// A value of 1 to 4 bytes, as an expedited transfer carries it
/// (little-endian).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Value {
    bytes: [u8; 4],
    len: u8,
}

impl Value {
    /// An UNSIGNED8.
    pub fn u8(v: u8) -> Value {
        Value::of(&[v])
    }

    /// An INTEGER8.
    pub fn i8(v: i8) -> Value {
        Value::of(&v.to_le_bytes())
    }

    /// An UNSIGNED16.
    pub fn u16(v: u16) -> Value {
        Value::of(&v.to_le_bytes())
    }

    /// An UNSIGNED32.
    pub fn u32(v: u32) -> Value {
        Value::of(&v.to_le_bytes())
    }

    /// The first 1 to 4 bytes of `b` (a longer or empty slice is cut or
    /// padded to what fits: callers pass 1 ..= 4 bytes).
    fn of(b: &[u8]) -> Value {
        let len = b.len().clamp(1, 4);
        let mut bytes = [0; 4];
        bytes[..b.len().min(4)].copy_from_slice(&b[..b.len().min(4)]);
        Value {
            bytes,
            len: len as u8,
        }
    }

    /// Its bytes.
    pub fn bytes(&self) -> &[u8] {
        &self.bytes[..usize::from(self.len)]
    }

    /// Read as unsigned (zero-extended).
    pub fn unsigned(&self) -> u32 {
        u32::from_le_bytes(self.bytes)
    }

    /// Read as signed (sign-extended from its length).
    pub fn signed(&self) -> i32 {
        let shift = 32 - 8 * u32::from(self.len);
        ((self.unsigned() << shift) as i32) >> shift
    }
}

/// What a client asks of a server.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Request {
    /// Write a value (expedited download).
    Download(Address, Value),
    /// Read a value (upload; the server chooses expedited or segmented).
    Upload(Address),
}

impl Request {
    /// The entry it is about.
    pub fn address(&self) -> Address {
        match *self {
            Request::Download(a, _) | Request::Upload(a) => a,
        }
    }

    /// Its initiate frame to `node`.
    pub fn frame(&self, node: NodeId) -> Frame {
        let mut p = [0u8; 8];
        p[1..4].copy_from_slice(&self.address().bytes());
        match self {
            Request::Download(_, v) => {
                // ccs 1, n = 4 − len, expedited, size indicated.
                p[0] = 0x20 | ((4 - v.len) << 2) | 0x02 | 0x01;
                p[4..4 + v.bytes().len()].copy_from_slice(v.bytes());
            }
            Request::Upload(_) => p[0] = 0x40,
        }
        Frame::fixed(node.sdo_request(), p)
    }
}

/// The abort frame a client sends to end a transfer with `code`.
pub fn abort_frame(node: NodeId, address: Address, code: AbortCode) -> Frame {
    let mut p = [0u8; 8];
    p[0] = 0x80;
    p[1..4].copy_from_slice(&address.bytes());
    p[4..].copy_from_slice(&code.0.to_le_bytes());
    Frame::fixed(node.sdo_request(), p)
}

/// The upload segment request with toggle bit `toggle`.
fn segment_request(node: NodeId, toggle: bool) -> Frame {
    let mut p = [0u8; 8];
    p[0] = 0x60 | (u8::from(toggle) << 4);
    Frame::fixed(node.sdo_request(), p)
}

/// What a server answers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reply {
    /// The download was done.
    Downloaded(Address),
    /// An expedited upload's value.
    Uploaded(Address, Value),
    /// A segmented upload begins: the size, if the server says it.
    UploadSegmented(Address, Option<u32>),
    /// One upload segment: toggle bit, up to 7 data bytes, last or not.
    Segment {
        /// The toggle bit.
        toggle: bool,
        /// The data bytes (the first `len`).
        data: [u8; 7],
        /// How many are data.
        len: u8,
        /// Whether it is the last segment.
        last: bool,
    },
    /// The server aborted the transfer.
    Abort(Address, AbortCode),
}

impl Reply {
    /// Decodes a server's 8-byte reply.
    pub fn decode(frame: &Frame) -> Result<Reply, CanOpenError> {
        let p = frame.payload();
        if p.len() != 8 {
            return Err(CanOpenError::Length {
                id: frame.id,
                expected: "8",
                got: p.len(),
            });
        }
        let command = p[0];
        Ok(match command >> 5 {
            3 if command == 0x60 => Reply::Downloaded(Address::of(p)),
            2 => {
                let (expedited, sized) = (command & 0x02 != 0, command & 0x01 != 0);
                let address = Address::of(p);
                if expedited {
                    let len = if sized {
                        4 - ((command >> 2) & 0x03)
                    } else {
                        4
                    };
                    Reply::Uploaded(address, Value::of(&p[4..4 + usize::from(len)]))
                } else {
                    let size = u32::from_le_bytes([p[4], p[5], p[6], p[7]]);
                    Reply::UploadSegmented(address, sized.then_some(size))
                }
            }
            0 => {
                let mut data = [0u8; 7];
                data.copy_from_slice(&p[1..]);
                Reply::Segment {
                    toggle: command & 0x10 != 0,
                    data,
                    len: 7 - ((command >> 1) & 0x07),
                    last: command & 0x01 != 0,
                }
            }
            4 if command == 0x80 => Reply::Abort(
                Address::of(p),
                AbortCode(u32::from_le_bytes([p[4], p[5], p[6], p[7]])),
            ),
            _ => {
                return Err(CanOpenError::SdoCommand {
                    id: frame.id,
                    command,
                });
            }
        })
    }
}

/// An SDO abort code (CiA 301 table 22).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AbortCode(pub u32);

impl AbortCode {
    /// The client's own: the server did not answer in time.
    pub const TIMEOUT: AbortCode = AbortCode(0x0504_0000);
    /// The client's own: a reply that does not fit the transfer.
    pub const COMMAND: AbortCode = AbortCode(0x0504_0001);
    /// The client's own: a segment's toggle bit did not alternate.
    pub const TOGGLE: AbortCode = AbortCode(0x0503_0000);
    /// The client's own: a value too long for the client.
    pub const OUT_OF_MEMORY: AbortCode = AbortCode(0x0504_0005);
    /// The client's own: a segmented upload brought more bytes than its
    /// indicated size.
    pub const LENGTH_HIGH: AbortCode = AbortCode(0x0607_0012);
    /// The client's own: a segmented upload ended short of its indicated
    /// size.
    pub const LENGTH_LOW: AbortCode = AbortCode(0x0607_0013);

    /// CiA 301's words for the code.
    pub fn meaning(self) -> &'static str {
        match self.0 {
            0x0503_0000 => "toggle bit not alternated",
            0x0504_0000 => "SDO protocol timed out",
            0x0504_0001 => "command specifier not valid or unknown",
            0x0504_0002 => "invalid block size",
            0x0504_0003 => "invalid sequence number",
            0x0504_0004 => "CRC error",
            0x0504_0005 => "out of memory",
            0x0601_0000 => "unsupported access to an object",
            0x0601_0001 => "attempt to read a write-only object",
            0x0601_0002 => "attempt to write a read-only object",
            0x0602_0000 => "object does not exist in the object dictionary",
            0x0604_0041 => "object cannot be mapped to the PDO",
            0x0604_0042 => "the objects to be mapped would exceed the PDO length",
            0x0604_0043 => "general parameter incompatibility",
            0x0604_0047 => "general internal incompatibility in the device",
            0x0606_0000 => "access failed due to a hardware error",
            0x0607_0010 => "data type does not match: length of service parameter does not match",
            0x0607_0012 => "data type does not match: length of service parameter too high",
            0x0607_0013 => "data type does not match: length of service parameter too low",
            0x0609_0011 => "sub-index does not exist",
            0x0609_0030 => "invalid value for parameter",
            0x0609_0031 => "value of parameter written too high",
            0x0609_0032 => "value of parameter written too low",
            0x0609_0036 => "maximum value is less than minimum value",
            0x060A_0023 => "resource not available: SDO connection",
            0x0800_0000 => "general error",
            0x0800_0020 => "data cannot be transferred or stored to the application",
            0x0800_0021 => {
                "data cannot be transferred or stored to the application because of local control"
            }
            0x0800_0022 => {
                "data cannot be transferred or stored to the application because of the present device state"
            }
            0x0800_0023 => "no object dictionary is present",
            0x0800_0024 => "no data available",
            _ => "not a code CiA 301 defines",
        }
    }
}

impl std::fmt::Display for AbortCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:#010x}: {}", self.0, self.meaning())
    }
}

/// Why a transfer failed.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SdoError {
    /// The server aborted it (or the client did, for `code`).
    #[error("SDO {address} aborted, {code}")]
    Abort {
        /// The entry.
        address: Address,
        /// Why.
        code: AbortCode,
    },
    /// No reply within the timeout, `tries` times.
    #[error("SDO {address}: no reply after {tries} tries of {timeout:?}")]
    Timeout {
        /// The entry.
        address: Address,
        /// How many times the request went out.
        tries: u8,
        /// The wait for each.
        timeout: Duration,
    },
    /// The whole transfer, retries and segments included, took longer
    /// than its bound: a server that keeps answering without ever
    /// finishing (empty segments, say) is not waited on for ever.
    #[error("SDO {address}: not done within {limit:?} (the transfer's bound)")]
    TooLong {
        /// The entry.
        address: Address,
        /// The bound.
        limit: Duration,
    },
}

/// How a transfer ended well.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Done {
    /// The value was written.
    Written(Address),
    /// The value read: 1 to 4 bytes (expedited) or more (segmented).
    Read(Address, Vec<u8>),
}

/// Largest value a segmented upload may bring: the client refuses more.
pub const SEGMENTED_MAX: usize = 1024;

/// Most segments one upload may take: [`SEGMENTED_MAX`] bytes in full
/// 7-byte segments. Every segment but the last must carry data, so a
/// server that sends empty ones is refused at the first.
pub const SEGMENTS_MAX: usize = SEGMENTED_MAX.div_ceil(7);

/// A whole transfer's bound, in reply timeouts per try: retries and
/// segments included, it ends within `(retries + 1) × TRANSFER_TIMEOUTS
/// × timeout`, whatever the server sends.
pub const TRANSFER_TIMEOUTS: u32 = 4;

#[derive(Clone, Debug)]
struct Active {
    request: Request,
    /// When the transfer began, for its whole bound.
    began: Duration,
    /// When the last frame went out.
    sent_at: Duration,
    tries: u8,
    /// A segmented upload under way.
    segments: Option<Segments>,
}

/// A segmented upload's progress.
#[derive(Clone, Debug)]
struct Segments {
    /// The toggle expected next.
    toggle: bool,
    /// The bytes so far.
    bytes: Vec<u8>,
    /// Segments so far.
    count: usize,
    /// The size the server indicated, if it did.
    size: Option<u32>,
}

/// An SDO client for one server: one transfer at a time, each frame's
/// reply awaited for `timeout`, a request sent again up to `retries`
/// times (a segmented upload starts over), then a timeout error and an
/// abort frame to the server. Sans-IO: the caller sends what
/// [`SdoClient::poll_transmit`] gives, feeds replies to
/// [`SdoClient::handle`], and calls [`SdoClient::handle_timeout`] at
/// [`SdoClient::deadline`]; time is a [`Duration`] from any fixed start.
#[derive(Clone, Debug)]
pub struct SdoClient {
    node: NodeId,
    timeout: Duration,
    retries: u8,
    active: Option<Active>,
    transmit: Option<Frame>,
}

impl SdoClient {
    /// A client of `node`'s server.
    pub fn new(node: NodeId, timeout: Duration, retries: u8) -> SdoClient {
        SdoClient {
            node,
            timeout,
            retries,
            active: None,
            transmit: None,
        }
    }

    /// Starts `request` (replacing any transfer under way).
    pub fn begin(&mut self, request: Request, now: Duration) {
        self.transmit = Some(request.frame(self.node));
        self.active = Some(Active {
            request,
            began: now,
            sent_at: now,
            tries: 1,
            segments: None,
        });
    }

    /// The bound on one whole transfer ([`TRANSFER_TIMEOUTS`]).
    pub fn transfer_limit(&self) -> Duration {
        self.timeout
            .saturating_mul(TRANSFER_TIMEOUTS.saturating_mul(u32::from(self.retries) + 1))
    }

    /// The frame to send now, if any.
    pub fn poll_transmit(&mut self) -> Option<Frame> {
        self.transmit.take()
    }

    /// When the reply awaited is overdue, or the whole transfer is.
    pub fn deadline(&self) -> Option<Duration> {
        self.active.as_ref().map(|a| {
            (a.sent_at.saturating_add(self.timeout))
                .min(a.began.saturating_add(self.transfer_limit()))
        })
    }

    /// Whether a transfer is under way.
    pub fn busy(&self) -> bool {
        self.active.is_some()
    }

    /// Takes a frame; the transfer's end if it ended. Frames that are not
    /// this server's replies, and replies while idle, are ignored.
    pub fn handle(&mut self, frame: &Frame, now: Duration) -> Option<Result<Done, SdoError>> {
        if frame.id != self.node.sdo_reply() {
            return None;
        }
        let limit = self.transfer_limit();
        let active = self.active.as_mut()?;
        let address = active.request.address();
        if now >= active.began.saturating_add(limit) {
            return self.handle_timeout(now);
        }
        let reply = match Reply::decode(frame) {
            Ok(r) => r,
            Err(_) => return Some(self.fail(address, AbortCode::COMMAND)),
        };
        let ended = match (active.request, reply, active.segments.as_mut()) {
            (_, Reply::Abort(a, code), _) if a == address => Err(SdoError::Abort { address, code }),
            (Request::Download(..), Reply::Downloaded(a), None) if a == address => {
                Ok(Done::Written(address))
            }
            (Request::Upload(_), Reply::Uploaded(a, v), None) if a == address => {
                Ok(Done::Read(address, v.bytes().to_vec()))
            }
            (Request::Upload(_), Reply::UploadSegmented(a, size), None) if a == address => {
                if size.is_some_and(|s| s as usize > SEGMENTED_MAX) {
                    return Some(self.fail(address, AbortCode::OUT_OF_MEMORY));
                }
                active.segments = Some(Segments {
                    toggle: false,
                    bytes: Vec::new(),
                    count: 0,
                    size,
                });
                active.sent_at = now;
                self.transmit = Some(segment_request(self.node, false));
                return None;
            }
            (
                Request::Upload(_),
                Reply::Segment {
                    toggle,
                    data,
                    len,
                    last,
                },
                Some(seg),
            ) => {
                if toggle != seg.toggle {
                    return Some(self.fail(address, AbortCode::TOGGLE));
                }
                seg.bytes.extend_from_slice(&data[..usize::from(len)]);
                seg.count = seg.count.saturating_add(1);
                if seg.bytes.len() > SEGMENTED_MAX || seg.count > SEGMENTS_MAX {
                    return Some(self.fail(address, AbortCode::OUT_OF_MEMORY));
                }
                if !last {
                    // A segment that is not the last carries data, or the
                    // upload would never end.
                    if len == 0 {
                        return Some(self.fail(address, AbortCode::COMMAND));
                    }
                    seg.toggle = !toggle;
                    active.sent_at = now;
                    self.transmit = Some(segment_request(self.node, !toggle));
                    return None;
                }
                // The size the server indicated is the size it sends.
                let got = seg.bytes.len();
                match seg.size.map(|s| usize::try_from(s).unwrap_or(usize::MAX)) {
                    Some(want) if got < want => {
                        return Some(self.fail(address, AbortCode::LENGTH_LOW));
                    }
                    Some(want) if got > want => {
                        return Some(self.fail(address, AbortCode::LENGTH_HIGH));
                    }
                    _ => {}
                }
                Ok(Done::Read(address, std::mem::take(&mut seg.bytes)))
            }
            // A reply for another entry or step (a late answer to a
            // retried request): not this transfer's.
            (_, Reply::Abort(..) | Reply::Downloaded(_) | Reply::Uploaded(..), _) => return None,
            _ => return Some(self.fail(address, AbortCode::COMMAND)),
        };
        self.active = None;
        Some(ended)
    }

    /// At or after the deadline: the request again, or the timeout (the
    /// reply's, or the whole transfer's).
    pub fn handle_timeout(&mut self, now: Duration) -> Option<Result<Done, SdoError>> {
        let deadline = self.deadline()?;
        if now < deadline {
            return None;
        }
        let limit = self.transfer_limit();
        let active = self.active.as_mut()?;
        if now >= active.began.saturating_add(limit) {
            let address = active.request.address();
            self.active = None;
            self.transmit = Some(abort_frame(self.node, address, AbortCode::TIMEOUT));
            return Some(Err(SdoError::TooLong { address, limit }));
        }
        if active.tries <= self.retries {
            active.tries = active.tries.saturating_add(1);
            active.sent_at = now;
            active.segments = None;
            self.transmit = Some(active.request.frame(self.node));
            return None;
        }
        let (address, tries) = (active.request.address(), active.tries);
        self.active = None;
        self.transmit = Some(abort_frame(self.node, address, AbortCode::TIMEOUT));
        Some(Err(SdoError::Timeout {
            address,
            tries,
            timeout: self.timeout,
        }))
    }

    /// Ends the transfer with the client's own abort, sent to the server.
    fn fail(&mut self, address: Address, code: AbortCode) -> Result<Done, SdoError> {
        self.active = None;
        self.transmit = Some(abort_frame(self.node, address, code));
        Err(SdoError::Abort { address, code })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NODE: u8 = 5;
    const MS: Duration = Duration::from_millis(1);

    fn node() -> NodeId {
        NodeId::new(NODE).unwrap()
    }

    fn reply(p: [u8; 8]) -> Frame {
        Frame::new(node().sdo_reply(), &p).unwrap()
    }

    #[test]
    fn expedited_downloads_carry_their_size() {
        let a = Address::new(0x6060, 0);
        for (v, command, data) in [
            (Value::i8(10), 0x2F, &[10u8][..]),
            (Value::u16(0x1234), 0x2B, &[0x34, 0x12]),
            (Value::u32(0x8000_0185), 0x23, &[0x85, 0x01, 0x00, 0x80]),
        ] {
            let f = Request::Download(a, v).frame(node());
            assert_eq!(f.id.id, 0x605);
            let p = f.payload();
            assert_eq!((p[0], &p[1..4]), (command, &[0x60, 0x60, 0x00][..]));
            assert_eq!(&p[4..4 + data.len()], data);
        }
        let up = Request::Upload(Address::new(0x1018, 1)).frame(node());
        assert_eq!(up.payload(), &[0x40, 0x18, 0x10, 0x01, 0, 0, 0, 0]);
    }

    #[test]
    fn replies_decode() {
        let a = Address::new(0x6061, 0);
        assert_eq!(
            Reply::decode(&reply([0x60, 0x61, 0x60, 0, 0, 0, 0, 0])),
            Ok(Reply::Downloaded(a))
        );
        // 1 byte, expedited, size indicated: 0x4F.
        let Ok(Reply::Uploaded(_, v)) = Reply::decode(&reply([0x4F, 0x61, 0x60, 0, 0xF6, 0, 0, 0]))
        else {
            panic!()
        };
        assert_eq!(
            (v.bytes(), v.signed(), v.unsigned()),
            (&[0xF6][..], -10, 0xF6)
        );
        // Expedited without a size: 4 bytes.
        let Ok(Reply::Uploaded(_, v)) = Reply::decode(&reply([0x42, 0x61, 0x60, 0, 1, 2, 3, 4]))
        else {
            panic!()
        };
        assert_eq!(v.unsigned(), 0x0403_0201);
        assert_eq!(
            Reply::decode(&reply([0x41, 0x08, 0x10, 0, 20, 0, 0, 0])),
            Ok(Reply::UploadSegmented(Address::new(0x1008, 0), Some(20)))
        );
        assert_eq!(
            Reply::decode(&reply([0x80, 0x61, 0x60, 0, 0x00, 0x00, 0x02, 0x06])),
            Ok(Reply::Abort(a, AbortCode(0x0602_0000)))
        );
        // A last segment with 3 data bytes: n = 4, c = 1, toggle 1.
        let Ok(Reply::Segment {
            toggle, len, last, ..
        }) = Reply::decode(&reply([0x19, b'a', b'b', b'c', 0, 0, 0, 0]))
        else {
            panic!()
        };
        assert_eq!((toggle, len, last), (true, 3, true));
        assert!(Reply::decode(&reply([0xC0, 0, 0, 0, 0, 0, 0, 0])).is_err());
        assert!(Reply::decode(&Frame::new(node().sdo_reply(), &[0x60]).unwrap()).is_err());
    }

    #[test]
    fn abort_codes_read_in_words() {
        assert_eq!(
            AbortCode(0x0602_0000).to_string(),
            "0x06020000: object does not exist in the object dictionary"
        );
        assert_eq!(AbortCode(0x0609_0011).meaning(), "sub-index does not exist");
        assert_eq!(
            AbortCode(0x0601_0002).meaning(),
            "attempt to write a read-only object"
        );
        assert_eq!(
            AbortCode(0x1234_5678).meaning(),
            "not a code CiA 301 defines"
        );
    }

    #[test]
    fn a_write_completes_and_an_abort_says_why() {
        let mut c = SdoClient::new(node(), 10 * MS, 2);
        let a = Address::new(0x6060, 0);
        c.begin(Request::Download(a, Value::i8(10)), Duration::ZERO);
        assert_eq!(c.poll_transmit().unwrap().payload()[0], 0x2F);
        // Another node's reply and a frame of another id are not ours.
        let other = NodeId::new(6).unwrap().sdo_reply();
        let other = Frame::new(other, &[0x60, 0x60, 0x60, 0, 0, 0, 0, 0]).unwrap();
        assert_eq!(c.handle(&other, MS), None);
        assert_eq!(
            c.handle(&reply([0x60, 0x60, 0x60, 0, 0, 0, 0, 0]), MS),
            Some(Ok(Done::Written(a)))
        );
        assert!(!c.busy());
        c.begin(Request::Download(a, Value::i8(10)), 2 * MS);
        let _ = c.poll_transmit();
        assert_eq!(
            c.handle(&reply([0x80, 0x60, 0x60, 0, 0x22, 0, 0, 0x08]), 3 * MS),
            Some(Err(SdoError::Abort {
                address: a,
                code: AbortCode(0x0800_0022)
            }))
        );
        assert_eq!(
            c.poll_transmit(),
            None,
            "the server aborted: nothing to send"
        );
    }

    #[test]
    fn a_silent_server_is_asked_again_then_given_up_with_an_abort() {
        let mut c = SdoClient::new(node(), 10 * MS, 1);
        let a = Address::new(0x1000, 0);
        c.begin(Request::Upload(a), Duration::ZERO);
        let first = c.poll_transmit().unwrap();
        assert_eq!(c.deadline(), Some(10 * MS));
        assert_eq!(c.handle_timeout(9 * MS), None);
        assert_eq!(c.poll_transmit(), None, "not yet due");
        assert_eq!(c.handle_timeout(10 * MS), None);
        assert_eq!(c.poll_transmit(), Some(first), "the request again");
        assert_eq!(
            c.handle_timeout(20 * MS),
            Some(Err(SdoError::Timeout {
                address: a,
                tries: 2,
                timeout: 10 * MS
            }))
        );
        let abort = c.poll_transmit().unwrap();
        assert_eq!(
            abort.payload(),
            &[0x80, 0x00, 0x10, 0x00, 0x00, 0x00, 0x04, 0x05]
        );
        assert!(!c.busy());
    }

    #[test]
    fn a_segmented_upload_is_gathered_with_alternating_toggles() {
        let mut c = SdoClient::new(node(), 10 * MS, 0);
        let a = Address::new(0x1008, 0);
        c.begin(Request::Upload(a), Duration::ZERO);
        let _ = c.poll_transmit();
        assert_eq!(
            c.handle(&reply([0x41, 0x08, 0x10, 0, 10, 0, 0, 0]), MS),
            None
        );
        assert_eq!(c.poll_transmit().unwrap().payload()[0], 0x60);
        assert_eq!(
            c.handle(&reply([0x00, b'd', b'r', b'i', b'v', b'e', b' ', b'X']), MS),
            None
        );
        assert_eq!(c.poll_transmit().unwrap().payload()[0], 0x70);
        // The last segment: toggle 1, 3 bytes (n = 4), c = 1.
        assert_eq!(
            c.handle(&reply([0x19, b'-', b'4', b'2', 0, 0, 0, 0]), 2 * MS),
            Some(Ok(Done::Read(a, b"drive X-42".to_vec())))
        );
        // A toggle that does not alternate aborts.
        c.begin(Request::Upload(a), 3 * MS);
        let _ = c.poll_transmit();
        let _ = c.handle(&reply([0x41, 0x08, 0x10, 0, 10, 0, 0, 0]), 3 * MS);
        let _ = c.poll_transmit();
        assert_eq!(
            c.handle(&reply([0x10, 0, 0, 0, 0, 0, 0, 0]), 4 * MS),
            Some(Err(SdoError::Abort {
                address: a,
                code: AbortCode::TOGGLE
            }))
        );
        assert_eq!(c.poll_transmit().unwrap().payload()[0], 0x80);
    }

    #[test]
    fn values_sign_extend_from_their_length() {
        assert_eq!(Value::i8(-3).signed(), -3);
        assert_eq!(Value::i8(-3).unsigned(), 0xFD);
        assert_eq!(Value::u16(0xFFFE).signed(), -2);
        assert_eq!(Value::u32(0xFFFF_FFFF).signed(), -1);
        assert_eq!(Value::u8(200).signed(), -56);
    }

    /// A client at the start of a segmented upload of `a` whose server
    /// indicates `size` (none if `None`).
    fn segmented(a: Address, size: Option<u32>, retries: u8) -> SdoClient {
        let mut c = SdoClient::new(node(), 10 * MS, retries);
        c.begin(Request::Upload(a), Duration::ZERO);
        let _ = c.poll_transmit();
        let (command, [s0, s1, s2, s3]) = match size {
            Some(n) => (0x41, n.to_le_bytes()),
            None => (0x40, [0; 4]),
        };
        let [lo, hi] = a.index.to_le_bytes();
        assert_eq!(
            c.handle(&reply([command, lo, hi, a.sub, s0, s1, s2, s3]), MS),
            None
        );
        assert_eq!(c.poll_transmit().map(|f| f.payload()[0]), Some(0x60));
        c
    }

    #[test]
    fn empty_segments_end_the_upload_with_an_abort() {
        // Issue 21.5: n = 7, c = 0 carries nothing; before, each restarted
        // the reply timer and the upload never ended.
        let a = Address::new(0x1008, 0);
        let mut c = segmented(a, None, 0);
        assert_eq!(
            c.handle(&reply([0x0E, 0, 0, 0, 0, 0, 0, 0]), 2 * MS),
            Some(Err(SdoError::Abort {
                address: a,
                code: AbortCode::COMMAND
            }))
        );
        assert_eq!(c.poll_transmit().map(|f| f.payload()[0]), Some(0x80));
        assert!(!c.busy());
    }

    #[test]
    fn a_segmented_upload_ends_within_its_segments_and_its_time() {
        let a = Address::new(0x1008, 0);
        // One byte a segment: refused past SEGMENTS_MAX segments, before
        // SEGMENTED_MAX bytes.
        let mut c = segmented(a, None, 0);
        let mut toggle = false;
        let mut end = None;
        for k in 0..SEGMENTED_MAX {
            let command = (u8::from(toggle) << 4) | (6 << 1);
            // Answered at once: the transfer's time bound is not reached.
            let now = MS + Duration::from_micros(10 * k as u64);
            if let Some(done) = c.handle(&reply([command, b'x', 0, 0, 0, 0, 0, 0]), now) {
                end = Some((k, done));
                break;
            }
            toggle = !toggle;
        }
        assert_eq!(
            end,
            Some((
                SEGMENTS_MAX,
                Err(SdoError::Abort {
                    address: a,
                    code: AbortCode::OUT_OF_MEMORY
                })
            ))
        );
        // Full segments, each answered just inside the reply timeout: the
        // whole transfer's bound (4 timeouts for one try) ends it, at
        // virtual time.
        let mut c = segmented(a, None, 0);
        assert_eq!(c.transfer_limit(), 40 * MS);
        let mut toggle = false;
        let mut now = MS;
        let mut end = None;
        for _ in 0..SEGMENTS_MAX {
            now += 9 * MS;
            assert!(c.deadline().is_some_and(|d| d <= 40 * MS));
            if c.deadline().is_some_and(|d| now >= d) {
                end = c.handle_timeout(now);
                break;
            }
            let command = u8::from(toggle) << 4;
            if let Some(done) = c.handle(&reply([command, 1, 2, 3, 4, 5, 6, 7]), now) {
                end = Some(done);
                break;
            }
            toggle = !toggle;
        }
        assert_eq!(
            end,
            Some(Err(SdoError::TooLong {
                address: a,
                limit: 40 * MS
            }))
        );
        assert!(now <= 46 * MS, "ended at {now:?}");
        assert_eq!(c.poll_transmit().map(|f| f.payload()[0]), Some(0x80));
        // Retries do not extend it past (retries + 1) × 4 timeouts.
        let c = segmented(a, None, 2);
        assert_eq!(c.transfer_limit(), 120 * MS);
    }

    #[test]
    fn a_segmented_upload_must_bring_its_indicated_size() {
        let a = Address::new(0x1008, 0);
        // 10 indicated, 3 sent (last segment, n = 4).
        let mut c = segmented(a, Some(10), 0);
        assert_eq!(
            c.handle(&reply([0x09, b'a', b'b', b'c', 0, 0, 0, 0]), 2 * MS),
            Some(Err(SdoError::Abort {
                address: a,
                code: AbortCode::LENGTH_LOW
            }))
        );
        // 2 indicated, 3 sent.
        let mut c = segmented(a, Some(2), 0);
        assert_eq!(
            c.handle(&reply([0x09, b'a', b'b', b'c', 0, 0, 0, 0]), 2 * MS),
            Some(Err(SdoError::Abort {
                address: a,
                code: AbortCode::LENGTH_HIGH
            }))
        );
        // 3 indicated, 3 sent; or none indicated.
        for size in [Some(3), None] {
            let mut c = segmented(a, size, 0);
            assert_eq!(
                c.handle(&reply([0x09, b'a', b'b', b'c', 0, 0, 0, 0]), 2 * MS),
                Some(Ok(Done::Read(a, b"abc".to_vec())))
            );
        }
    }
}
