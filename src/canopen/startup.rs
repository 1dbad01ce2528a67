//! The start-up of a CiA 402 drive for cyclic synchronous torque, as a
//! CANopen master does it before any torque: boot-up, SDO configuration,
//! the mode read back, NMT start. The power state machine
//! ([`super::cia402`]) takes over from there, in the loop.
//!
//! [`Startup`] is sans-IO, like [`super::sdo::SdoClient`] which it drives:
//! the caller sends what [`Startup::poll_transmit`] gives, feeds every
//! frame to [`Startup::handle`], calls [`Startup::handle_timeout`] at
//! [`Startup::deadline`], and reads [`Startup::outcome`]. Every wait has
//! a bound, every failure names the step, the object and the reason
//! (an SDO abort code in words, a value that does not fit).
//!
//! The sequence, from [`DriveSetup`]:
//! 1. NMT reset communication and the boot-up message (or, with
//!    [`Boot::Wait`], a boot-up or heartbeat of a drive already up, then
//!    NMT enter pre-operational so that its PDOs may be mapped);
//! 2. device type 0x1000 is a CiA 402 drive, 0x6502 lists CST (bit 9),
//!    identity 0x1018:01, and the rated torque 0x6076 is the configured
//!    one (it scales the torque: a drive set up otherwise is refused);
//! 3. modes of operation 0x6060 = 10 (CST), interpolation period 0x60C2
//!    (ms, exponent −3), heartbeat producer time 0x1017;
//! 4. each PDO: COB-ID invalid (bit 31; a TPDO's with bit 30, no RTR),
//!    transmission type, mapping
//!    count 0, the entries, the count, COB-ID valid;
//! 5. modes of operation display 0x6061 reads 10, within a bound (drives
//!    take time to switch: a common failure of open masters);
//! 6. NMT start.

use super::sdo::{Address, Done, Request, SdoClient, SdoError, Value};
use super::{NmtCommand, NmtState, NodeId, Pdo, heartbeat};
use crate::wire::Frame;
use std::time::Duration;

/// Modes of operation value of cyclic synchronous torque.
pub const CST: i8 = 10;

/// How the drive's boot is awaited.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Boot {
    /// Send NMT reset communication, then await the boot-up message: the
    /// drive's communication objects start from its defaults.
    ResetCommunication,
    /// Await a boot-up message or a heartbeat (a drive already up), then
    /// NMT enter pre-operational.
    Wait,
}

/// What the master configures in the drive: validated by the daemon's
/// configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriveSetup {
    /// The drive's node id.
    pub node: NodeId,
    /// How its boot is awaited.
    pub boot: Boot,
    /// The RPDO carrying controlword 0x6040 and target torque 0x6071.
    pub rpdo: Pdo,
    /// The TPDO carrying statusword 0x6041, position actual 0x6064 and
    /// torque actual 0x6077.
    pub tpdo_state: Pdo,
    /// The TPDO carrying velocity actual 0x606C.
    pub tpdo_velocity: Pdo,
    /// PDO transmission type: 1 ..= 240, synchronous, every n-th SYNC.
    pub transmission: u8,
    /// The cycle time [ms] written to 0x60C2 (1 ..= 255).
    pub period_ms: u8,
    /// The drive's heartbeat producer time 0x1017 [ms]; 0 = none.
    pub heartbeat_ms: u16,
    /// The motor's rated torque [mNm], the unit of 0x6071/0x6077 (per
    /// mille of it): configured, since it decides what torque comes out,
    /// and checked against the drive's 0x6076.
    pub rated_torque_mnm: u32,
}

/// An object mapped into a PDO: address and length in bits.
const RPDO_MAP: [(u16, u8, u8); 2] = [(0x6040, 0, 16), (0x6071, 0, 16)];
const TPDO_STATE_MAP: [(u16, u8, u8); 3] = [(0x6041, 0, 16), (0x6064, 0, 32), (0x6077, 0, 16)];
const TPDO_VELOCITY_MAP: [(u16, u8, u8); 1] = [(0x606C, 0, 32)];

/// What a read's value must be.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Check {
    /// Anything: kept for the report.
    Keep,
    /// These bits must be set (as `value & mask == value`) .
    Bits(u32, &'static str),
    /// The low 16 bits must be (device type's profile number).
    Low16(u16, &'static str),
    /// Must be this value, within a bound, asked every [`POLL`].
    Await(u32, Duration),
    /// Must be the configuration's `key` (a value in `unit`).
    Equal(u32, &'static str, &'static str),
}

/// One step of the sequence.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Step {
    Nmt(NmtCommand),
    Write(&'static str, Address, Value),
    Read(&'static str, Address, Check),
}

impl Step {
    /// The step in words.
    fn what(&self) -> &'static str {
        match self {
            Step::Nmt(_) => "an NMT command",
            Step::Write(what, ..) | Step::Read(what, ..) => what,
        }
    }
}

/// How often a value awaited is read again.
pub const POLL: Duration = Duration::from_millis(10);

/// What the start-up found out.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Started {
    /// 0x1000.
    pub device_type: u32,
    /// 0x1018:01.
    pub vendor_id: u32,
    /// The rated torque [mNm] the drive reports (0x6076), equal to the
    /// configuration's.
    pub rated_torque_mnm: u32,
}

/// Why the start-up failed.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum StartupError {
    /// No boot-up (or heartbeat) in time.
    #[error("{node}: no boot-up message (0x{:03X}) within {waited:?}", 0x700 + u32::from(node.get()))]
    NoBootUp {
        /// The drive.
        node: NodeId,
        /// How long it was awaited.
        waited: Duration,
    },
    /// The drive kept booting again while it was being configured (each
    /// boot-up undoes what was written, and the configuration starts over,
    /// at most [`REBOOTS_MAX`] times): the NMT start is not sent to it.
    #[error(
        "{node}: booted again (a boot-up message) during its configuration more than {max} times, the last at {what}: the start is refused",
        max = REBOOTS_MAX
    )]
    Rebooted {
        /// The drive.
        node: NodeId,
        /// The step under way at the last, in words.
        what: &'static str,
    },
    /// An SDO transfer failed.
    #[error("{node}: {what}: {source}")]
    Sdo {
        /// The drive.
        node: NodeId,
        /// The step, in words.
        what: &'static str,
        /// Why.
        source: SdoError,
    },
    /// A value read does not fit.
    #[error("{node}: {what} ({address}) is {got} ({got:#x}): {why}")]
    Value {
        /// The drive.
        node: NodeId,
        /// The step, in words.
        what: &'static str,
        /// The entry.
        address: Address,
        /// What it was.
        got: u32,
        /// What it should be, in words.
        why: String,
    },
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Phase {
    /// Awaiting the boot-up until then.
    Boot(Duration),
    /// Step `k` under way (an SDO transfer, or the next to start).
    Step(usize),
    /// Step `k` is read again at the time (a value awaited).
    Again(usize, Duration),
    Finished,
}

/// The start-up sequence of one drive. See the module doc.
#[derive(Clone, Debug)]
pub struct Startup {
    setup: DriveSetup,
    steps: Vec<Step>,
    phase: Phase,
    boot_timeout: Duration,
    sdo: SdoClient,
    transmit: Vec<Frame>,
    /// When the current awaited read began.
    awaiting_since: Option<Duration>,
    started: Started,
    outcome: Option<Result<Started, StartupError>>,
    /// Boot-ups seen during the configuration, each a start over.
    reboots: u8,
}

/// The most boot-ups during the configuration that start it over before
/// the start is refused.
pub const REBOOTS_MAX: u8 = 3;

impl Startup {
    /// Begins at `now`: `boot_timeout` for the boot-up, each SDO reply
    /// awaited `sdo_timeout` and asked again `retries` times, the mode
    /// awaited for `mode_timeout`.
    pub fn new(
        setup: DriveSetup,
        boot_timeout: Duration,
        sdo_timeout: Duration,
        retries: u8,
        mode_timeout: Duration,
        now: Duration,
    ) -> Startup {
        let mut s = Startup {
            setup,
            steps: steps(&setup, mode_timeout),
            phase: Phase::Boot(now.saturating_add(boot_timeout)),
            boot_timeout,
            sdo: SdoClient::new(setup.node, sdo_timeout, retries),
            transmit: Vec::new(),
            awaiting_since: None,
            started: Started::default(),
            outcome: None,
            reboots: 0,
        };
        if setup.boot == Boot::ResetCommunication {
            s.transmit
                .push(NmtCommand::ResetCommunication.frame(Some(setup.node)));
        }
        s
    }

    /// The frames to send now, in order.
    pub fn poll_transmit(&mut self) -> Option<Frame> {
        if let Some(f) = self.sdo.poll_transmit() {
            self.transmit.push(f);
        }
        (!self.transmit.is_empty()).then(|| self.transmit.remove(0))
    }

    /// When [`Startup::handle_timeout`] is due.
    pub fn deadline(&self) -> Option<Duration> {
        match self.phase {
            Phase::Boot(until) | Phase::Again(_, until) => Some(until),
            Phase::Step(_) => self.sdo.deadline(),
            Phase::Finished => None,
        }
    }

    /// The end: what was found, or why it failed; `None` while under way.
    /// Frames may still be waiting in [`Startup::poll_transmit`] (the NMT
    /// start, an abort): send them.
    pub fn outcome(&self) -> Option<&Result<Started, StartupError>> {
        self.outcome.as_ref()
    }

    /// Takes a frame from the bus.
    pub fn handle(&mut self, frame: &Frame, now: Duration) {
        match self.phase {
            Phase::Boot(_) if frame.id == self.setup.node.heartbeat() => {
                let up = matches!(
                    (self.setup.boot, heartbeat(frame)),
                    (_, Ok(NmtState::BootUp)) | (Boot::Wait, Ok(_))
                );
                if up {
                    if self.setup.boot == Boot::Wait {
                        self.transmit
                            .push(NmtCommand::EnterPreOperational.frame(Some(self.setup.node)));
                    }
                    self.next(0, now);
                }
            }
            // A boot-up mid-configuration: the drive reset, and with it
            // the mapping and settings written so far. Start over (a
            // power-on boot-up still queued before the reset's is one),
            // a bounded number of times.
            Phase::Step(k) | Phase::Again(k, _)
                if frame.id == self.setup.node.heartbeat()
                    && heartbeat(frame) == Ok(NmtState::BootUp) =>
            {
                if self.reboots < REBOOTS_MAX {
                    self.reboots = self.reboots.saturating_add(1);
                    (self.started, self.awaiting_since) = (Started::default(), None);
                    self.next(0, now);
                } else {
                    self.fail(StartupError::Rebooted {
                        node: self.setup.node,
                        what: self.steps.get(k).map_or("the last step", Step::what),
                    });
                }
            }
            Phase::Step(k) => {
                if let Some(done) = self.sdo.handle(frame, now) {
                    self.finished(k, done, now);
                }
            }
            _ => {}
        }
    }

    /// The time has come for the deadline.
    pub fn handle_timeout(&mut self, now: Duration) {
        match self.phase {
            Phase::Boot(until) if now >= until => self.fail(StartupError::NoBootUp {
                node: self.setup.node,
                waited: self.boot_timeout,
            }),
            Phase::Again(k, until) if now >= until => self.next(k, now),
            Phase::Step(k) => {
                if let Some(done) = self.sdo.handle_timeout(now) {
                    self.finished(k, done, now);
                }
            }
            _ => {}
        }
    }

    /// Starts step `k` (or finishes after the last).
    fn next(&mut self, k: usize, now: Duration) {
        let Some(&step) = self.steps.get(k) else {
            self.phase = Phase::Finished;
            self.outcome = Some(Ok(self.started));
            return;
        };
        match step {
            Step::Nmt(c) => {
                self.transmit.push(c.frame(Some(self.setup.node)));
                self.next(k + 1, now);
            }
            Step::Write(_, a, v) => {
                self.sdo.begin(Request::Download(a, v), now);
                self.phase = Phase::Step(k);
            }
            Step::Read(_, a, _) => {
                self.sdo.begin(Request::Upload(a), now);
                self.phase = Phase::Step(k);
            }
        }
    }

    /// Step `k`'s transfer ended.
    fn finished(&mut self, k: usize, done: Result<Done, SdoError>, now: Duration) {
        let (what, address, check) = match self.steps[k] {
            Step::Write(what, address, _) => (what, address, None),
            Step::Read(what, address, check) => (what, address, Some(check)),
            // NMT steps have no transfer.
            Step::Nmt(_) => return self.next(k + 1, now),
        };
        let node = self.setup.node;
        let bytes = match done {
            Err(source) => return self.fail(StartupError::Sdo { node, what, source }),
            Ok(Done::Written(_)) => return self.next(k + 1, now),
            Ok(Done::Read(_, bytes)) => bytes,
        };
        let got = match bytes.len() {
            1..=4 => {
                let mut b = [0u8; 4];
                b[..bytes.len()].copy_from_slice(&bytes);
                u32::from_le_bytes(b)
            }
            n => {
                return self.fail(StartupError::Value {
                    node,
                    what,
                    address,
                    got: 0,
                    why: format!("{n} bytes, expected 1 to 4"),
                });
            }
        };
        let bad = |why: String| StartupError::Value {
            node,
            what,
            address,
            got,
            why,
        };
        match check {
            Some(Check::Low16(want, why)) if got & 0xFFFF != u32::from(want) => {
                return self.fail(bad(why.into()));
            }
            Some(Check::Bits(bits, why)) if got & bits != bits => {
                return self.fail(bad(why.into()));
            }
            Some(Check::Equal(want, key, unit)) if got != want => {
                return self.fail(bad(format!("{key} says {want} {unit}")));
            }
            Some(Check::Await(want, within)) if got != want => {
                let since = *self.awaiting_since.get_or_insert(now);
                if now.saturating_sub(since) >= within {
                    return self.fail(bad(format!("expected {want} within {within:?}")));
                }
                self.phase = Phase::Again(k, now.saturating_add(POLL));
                return;
            }
            _ => {}
        }
        self.awaiting_since = None;
        match address {
            Address { index: 0x1000, .. } => self.started.device_type = got,
            Address {
                index: 0x1018,
                sub: 1,
            } => self.started.vendor_id = got,
            Address { index: 0x6076, .. } => self.started.rated_torque_mnm = got,
            _ => {}
        }
        self.next(k + 1, now);
    }

    fn fail(&mut self, e: StartupError) {
        self.phase = Phase::Finished;
        self.outcome = Some(Err(e));
    }
}

/// The steps after the boot, from `setup`.
fn steps(setup: &DriveSetup, mode_timeout: Duration) -> Vec<Step> {
    let mut s = vec![
        Step::Read(
            "device type",
            Address::new(0x1000, 0),
            Check::Low16(
                402,
                "not a CiA 402 drive (profile number 402 in the low 16 bits)",
            ),
        ),
        Step::Read(
            "supported drive modes",
            Address::new(0x6502, 0),
            Check::Bits(1 << 9, "cyclic synchronous torque (bit 9) is not supported"),
        ),
        Step::Read("vendor id", Address::new(0x1018, 1), Check::Keep),
    ];
    s.extend([
        Step::Read(
            "motor rated torque",
            Address::new(0x6076, 0),
            Check::Equal(setup.rated_torque_mnm, "drive.rated_torque_nm", "mNm"),
        ),
        Step::Write(
            "modes of operation: cyclic synchronous torque",
            Address::new(0x6060, 0),
            Value::i8(CST),
        ),
        Step::Write(
            "interpolation time period value",
            Address::new(0x60C2, 1),
            Value::u8(setup.period_ms),
        ),
        Step::Write(
            "interpolation time period index (ms)",
            Address::new(0x60C2, 2),
            Value::i8(-3),
        ),
        Step::Write(
            "heartbeat producer time",
            Address::new(0x1017, 0),
            Value::u16(setup.heartbeat_ms),
        ),
    ]);
    let node = setup.node;
    for (pdo, transmit, map) in [
        (setup.rpdo, false, &RPDO_MAP[..]),
        (setup.tpdo_state, true, &TPDO_STATE_MAP[..]),
        (setup.tpdo_velocity, true, &TPDO_VELOCITY_MAP[..]),
    ] {
        // A TPDO's COB-ID also says "no RTR" (bit 30): the drive sends it
        // on SYNC only, and some drives refuse RTR-able TPDOs.
        let cob = if transmit {
            node.tpdo(pdo).id | 0x4000_0000
        } else {
            node.rpdo(pdo).id
        };
        let comm = pdo.communication(transmit);
        let mapping = pdo.mapping(transmit);
        s.push(Step::Write(
            "PDO COB-ID, invalid while mapped",
            Address::new(comm, 1),
            Value::u32(cob | 0x8000_0000),
        ));
        s.push(Step::Write(
            "PDO transmission type",
            Address::new(comm, 2),
            Value::u8(setup.transmission),
        ));
        s.push(Step::Write(
            "PDO mapping count, cleared",
            Address::new(mapping, 0),
            Value::u8(0),
        ));
        for (i, &(index, sub, bits)) in map.iter().enumerate() {
            s.push(Step::Write(
                "PDO mapping entry",
                Address::new(mapping, i as u8 + 1),
                Value::u32(u32::from(index) << 16 | u32::from(sub) << 8 | u32::from(bits)),
            ));
        }
        s.push(Step::Write(
            "PDO mapping count",
            Address::new(mapping, 0),
            Value::u8(map.len() as u8),
        ));
        s.push(Step::Write(
            "PDO COB-ID, valid",
            Address::new(comm, 1),
            Value::u32(cob),
        ));
    }
    s.push(Step::Read(
        "modes of operation display",
        Address::new(0x6061, 0),
        Check::Await(CST as u32, mode_timeout),
    ));
    s.push(Step::Nmt(NmtCommand::Start));
    s
}

#[cfg(test)]
pub(crate) mod tests {
    use super::super::sdo::AbortCode;
    use super::*;
    use std::collections::HashMap;

    const MS: Duration = Duration::from_millis(1);

    /// Node 5, RPDO1, TPDO1 and 2, synchronous, 1 ms, heartbeat 100 ms,
    /// 1.5 Nm rated: the drive of the canopen and sim unit tests.
    pub(crate) fn setup() -> DriveSetup {
        DriveSetup {
            node: NodeId::new(5).unwrap(),
            boot: Boot::ResetCommunication,
            rpdo: Pdo::new(1).unwrap(),
            tpdo_state: Pdo::new(1).unwrap(),
            tpdo_velocity: Pdo::new(2).unwrap(),
            transmission: 1,
            period_ms: 1,
            heartbeat_ms: 100,
            rated_torque_mnm: 1500,
        }
    }

    /// A minimal SDO server over a map of values, written apart from the
    /// client: answers expedited requests, aborts for missing entries and
    /// for the entries in `refuse`; the mode display follows the mode
    /// after `mode_lag` reads.
    struct Server {
        od: HashMap<(u16, u8), u32>,
        refuse: Option<(u16, u8)>,
        mode_lag: u32,
        log: Vec<(u8, u16, u8, u32)>,
        nmt: Vec<[u8; 2]>,
    }

    impl Server {
        fn new() -> Server {
            let od = [
                ((0x1000, 0), 0x0002_0192),
                ((0x6502, 0), 1 << 9 | 1 << 3),
                ((0x1018, 1), 0x0000_00FB),
                ((0x6076, 0), 1500),
                ((0x6061, 0), 0),
            ];
            Server {
                od: od.into_iter().collect(),
                refuse: None,
                mode_lag: 0,
                log: Vec::new(),
                nmt: Vec::new(),
            }
        }

        fn answer(&mut self, f: &Frame) -> Option<Frame> {
            let node = NodeId::new(5).unwrap();
            if f.id.id == 0 {
                self.nmt.push([f.payload()[0], f.payload()[1]]);
                return (f.payload()[0] == 0x82)
                    .then(|| Frame::new(node.heartbeat(), &[0]).unwrap());
            }
            if f.id != node.sdo_request() {
                return None;
            }
            let p = f.payload();
            let (index, sub) = (u16::from_le_bytes([p[1], p[2]]), p[3]);
            let value = u32::from_le_bytes([p[4], p[5], p[6], p[7]]);
            self.log.push((p[0], index, sub, value));
            let mut r = [0u8; 8];
            r[1..4].copy_from_slice(&p[1..4]);
            let abort = |r: &mut [u8; 8], code: u32| {
                r[0] = 0x80;
                r[4..].copy_from_slice(&code.to_le_bytes());
            };
            match p[0] {
                0x40 => {
                    if (index, sub) == (0x6061, 0) {
                        if self.mode_lag > 0 {
                            self.mode_lag -= 1;
                        } else {
                            let mode = self.od.get(&(0x6060, 0)).copied().unwrap_or(0);
                            self.od.insert((0x6061, 0), mode);
                        }
                    }
                    match self.od.get(&(index, sub)) {
                        Some(v) => {
                            r[0] = 0x43;
                            r[4..].copy_from_slice(&v.to_le_bytes());
                        }
                        None => abort(&mut r, 0x0602_0000),
                    }
                }
                0x23 | 0x27 | 0x2B | 0x2F => {
                    if self.refuse == Some((index, sub)) {
                        abort(&mut r, 0x0800_0022);
                    } else {
                        let n = 4 - ((p[0] >> 2) & 3);
                        let mask = if n == 4 { u32::MAX } else { (1 << (8 * n)) - 1 };
                        self.od.insert((index, sub), value & mask);
                        r[0] = 0x60;
                    }
                }
                _ => return None,
            }
            Some(Frame::new(node.sdo_reply(), &r).unwrap())
        }
    }

    /// Runs the start-up against `server` (answers 1 ms later; time jumps
    /// to each deadline when nothing is in flight); the outcome, and the
    /// time it took.
    fn run(s: &mut Startup, server: &mut Server) -> (Result<Started, StartupError>, Duration) {
        let mut now = Duration::ZERO;
        for _ in 0..10_000 {
            let mut replies = Vec::new();
            while let Some(f) = s.poll_transmit() {
                replies.extend(server.answer(&f));
            }
            if let Some(o) = s.outcome() {
                return (o.clone(), now);
            }
            now += MS;
            if replies.is_empty() {
                now = now.max(s.deadline().unwrap_or(now));
                s.handle_timeout(now);
            }
            for r in replies {
                s.handle(&r, now);
            }
        }
        panic!("never finished");
    }

    fn startup(setup: DriveSetup) -> Startup {
        Startup::new(setup, 100 * MS, 20 * MS, 2, 50 * MS, Duration::ZERO)
    }

    #[test]
    fn a_drive_is_configured_for_cst_in_order_and_started() {
        let mut server = Server::new();
        server.mode_lag = 2;
        let (outcome, _) = run(&mut startup(setup()), &mut server);
        assert_eq!(
            outcome,
            Ok(Started {
                device_type: 0x0002_0192,
                vendor_id: 0xFB,
                rated_torque_mnm: 1500
            })
        );
        assert_eq!(server.nmt, [[0x82, 5], [0x01, 5]]);
        let writes: Vec<(u16, u8, u32)> = server
            .log
            .iter()
            .filter(|w| w.0 != 0x40)
            .map(|w| (w.1, w.2, w.3))
            .collect();
        assert_eq!(
            writes[..4],
            [
                (0x6060, 0, 10),
                (0x60C2, 1, 1),
                (0x60C2, 2, 0xFD),
                (0x1017, 0, 100)
            ]
        );
        // RPDO1: invalid, sync, mapped (controlword, target torque), valid.
        assert_eq!(
            writes[4..10],
            [
                (0x1400, 1, 0x8000_0205),
                (0x1400, 2, 1),
                (0x1600, 0, 0),
                (0x1600, 1, 0x6040_0010),
                (0x1600, 2, 0x6071_0010),
                (0x1600, 0, 2),
            ]
        );
        assert_eq!(writes[10], (0x1400, 1, 0x205));
        assert_eq!(
            writes[11..19],
            [
                (0x1800, 1, 0xC000_0185),
                (0x1800, 2, 1),
                (0x1A00, 0, 0),
                (0x1A00, 1, 0x6041_0010),
                (0x1A00, 2, 0x6064_0020),
                (0x1A00, 3, 0x6077_0010),
                (0x1A00, 0, 3),
                (0x1800, 1, 0x4000_0185),
            ]
        );
        assert!(writes.contains(&(0x1A01, 1, 0x606C_0020)));
        assert_eq!(writes.last(), Some(&(0x1801, 1, 0x4000_0285)));
        // The mode display was read until it said CST.
        let reads = server.log.iter().filter(|w| w.1 == 0x6061).count();
        assert_eq!(reads, 3);
        // A drive whose rated torque is not the configured one.
        let mut server = Server::new();
        let other = DriveSetup {
            rated_torque_mnm: 800,
            ..setup()
        };
        let (outcome, _) = run(&mut startup(other), &mut server);
        assert_eq!(
            outcome.unwrap_err().to_string(),
            "node 5: motor rated torque (0x6076:00) is 1500 (0x5dc): drive.rated_torque_nm says 800 mNm"
        );
        assert_eq!(server.nmt, [[0x82, 5]], "never started");
    }

    #[test]
    fn each_failure_names_its_step_and_reason() {
        let node = NodeId::new(5).unwrap();
        // A refused write: the object and the abort code in words.
        let mut server = Server::new();
        server.refuse = Some((0x6060, 0));
        let (outcome, _) = run(&mut startup(setup()), &mut server);
        let e = outcome.unwrap_err();
        assert_eq!(
            e.to_string(),
            "node 5: modes of operation: cyclic synchronous torque: SDO 0x6060:00 aborted, \
             0x08000022: data cannot be transferred or stored to the application because of \
             the present device state"
        );
        assert_eq!(server.nmt, [[0x82, 5]], "never started");
        // Not a CiA 402 drive.
        let mut server = Server::new();
        server.od.insert((0x1000, 0), 0x0000_0191);
        let (outcome, _) = run(&mut startup(setup()), &mut server);
        assert!(
            outcome
                .unwrap_err()
                .to_string()
                .starts_with("node 5: device type (0x1000:00) is 401 (0x191): not a CiA 402 drive")
        );
        // No CST.
        let mut server = Server::new();
        server.od.insert((0x6502, 0), 1 << 3);
        let (outcome, _) = run(&mut startup(setup()), &mut server);
        assert!(outcome.unwrap_err().to_string().contains("bit 9"));
        // A missing object.
        let mut server = Server::new();
        server.od.remove(&(0x6502, 0));
        let (outcome, _) = run(&mut startup(setup()), &mut server);
        assert!(
            matches!(&outcome, Err(StartupError::Sdo { source: SdoError::Abort { code, .. }, .. })
                if *code == AbortCode(0x0602_0000)),
            "{outcome:?}"
        );
        // A mode that never switches: bounded.
        let mut server = Server::new();
        server.mode_lag = u32::MAX;
        let (outcome, t) = run(&mut startup(setup()), &mut server);
        assert!(outcome.unwrap_err().to_string().contains(
            "modes of operation display (0x6061:00) is 0 (0x0): expected 10 within 50ms"
        ));
        assert!(t < 200 * MS, "{t:?}");
        // A drive that never boots.
        let mut s = startup(setup());
        while s.poll_transmit().is_some() {}
        s.handle_timeout(99 * MS);
        assert!(s.outcome().is_none());
        s.handle_timeout(100 * MS);
        assert_eq!(
            s.outcome(),
            Some(&Err(StartupError::NoBootUp {
                node,
                waited: 100 * MS
            }))
        );
        assert_eq!(
            s.outcome().unwrap().as_ref().unwrap_err().to_string(),
            "node 5: no boot-up message (0x705) within 100ms"
        );
    }

    #[test]
    fn a_drive_already_up_is_taken_to_pre_operational_by_its_heartbeat() {
        let node = NodeId::new(5).unwrap();
        let mut s = startup(DriveSetup {
            boot: Boot::Wait,
            ..setup()
        });
        assert_eq!(s.poll_transmit(), None, "no reset");
        // Another node's heartbeat is not this drive's.
        s.handle(
            &Frame::new(NodeId::new(6).unwrap().heartbeat(), &[0x05]).unwrap(),
            MS,
        );
        assert_eq!(s.poll_transmit(), None);
        s.handle(&Frame::new(node.heartbeat(), &[0x05]).unwrap(), MS);
        assert_eq!(s.poll_transmit().unwrap().payload(), &[0x80, 5]);
        assert_eq!(
            s.poll_transmit().unwrap().payload()[..4],
            [0x40, 0x00, 0x10, 0x00]
        );
    }

    /// Runs the start-up against `server`, with a boot-up of the drive
    /// fed after each exchange in `boots`; the outcome and the server.
    fn run_with_boot_ups(boots: &[usize]) -> (Option<Result<Started, StartupError>>, Server) {
        let mut server = Server::new();
        let mut s = startup(setup());
        let node = setup().node;
        let mut now = Duration::ZERO;
        for exchange in 0..10_000 {
            let mut replies = Vec::new();
            while let Some(f) = s.poll_transmit() {
                replies.extend(server.answer(&f));
            }
            if s.outcome().is_some() {
                break;
            }
            now += MS;
            if replies.is_empty() {
                now = now.max(s.deadline().unwrap_or(now));
                s.handle_timeout(now);
            }
            for r in replies {
                s.handle(&r, now);
            }
            if boots.contains(&exchange) {
                s.handle(&Frame::new(node.heartbeat(), &[0]).unwrap(), now);
            }
        }
        (s.outcome().cloned(), server)
    }

    #[test]
    fn a_boot_up_during_the_configuration_starts_it_over_or_refuses_the_start() {
        // Issue 21 (smaller): a drive that resets in the middle of its
        // configuration has lost its mapping. Once: written again from the
        // start, then started.
        let (once, server) = run_with_boot_ups(&[8]);
        assert!(matches!(once, Some(Ok(_))), "{once:?}");
        let device_type_reads = server.log.iter().filter(|w| w.1 == 0x1000).count();
        assert_eq!(device_type_reads, 2, "read again from the start");
        assert_eq!(server.nmt, [[0x82, 5], [0x01, 5]]);
        // Again and again: refused, and never started.
        let (outcome, server) = run_with_boot_ups(&[8, 12, 16, 20]);
        let Some(Err(e @ StartupError::Rebooted { .. })) = outcome else {
            panic!("{outcome:?}");
        };
        assert!(
            e.to_string().starts_with(
                "node 5: booted again (a boot-up message) during its configuration more than 3 times, the last at "
            ),
            "{e}"
        );
        assert_eq!(server.nmt, [[0x82, 5]], "never started");
    }
}
