//! One CiA 402 drive in cyclic synchronous torque mode, as the control
//! loop sees it once [`super::startup`] has run: its TPDOs decoded into
//! the joint's encoder sample (increments → rad, rad/s), its RPDO encoded
//! from the monitor's command (Nm → per mille of the rated torque, the
//! controlword from [`PowerMachine`]), its heartbeat watched and its
//! emergencies taken as faults. Pure and allocation-free: the loop feeds
//! frames and cycles.
//!
//! The statusword is read twice: its power state by [`PowerMachine`]
//! (Fault, an unexpected state: what [`Cia402::observe`] reports as a
//! [`DriveError`]), and all of it by the monitor as the sample's status,
//! through the joint's status masks (`drive.status_*`: the warning bit 7
//! by default, bit 12 "follows the command value" where required).

#![warn(clippy::arithmetic_side_effects)]

use super::cia402::{DriveFault, PowerMachine, Stop};
use super::startup::DriveSetup;
use super::{Emergency, NmtState, heartbeat};
use crate::wire::{EncoderSample, Frame, FrameId, WireError};
use std::f64::consts::TAU;

/// A drive of the `cia402` profile, validated by the configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriveConfig {
    /// What the start-up configures.
    pub setup: DriveSetup,
    /// Encoder increments per motor revolution (0x6064 and 0x606C).
    pub increments_per_rev: u32,
    /// Motor revolutions per joint revolution (and joint torque per motor
    /// torque).
    pub gear_ratio: f64,
    /// The drive's heartbeat may be missing this many cycles (0: not
    /// watched).
    pub heartbeat_timeout_cycles: u32,
    /// The most cycles one power state transition may take.
    pub state_change_cycles: u32,
    /// How the drive is taken down on a fault.
    pub on_fault: Stop,
    /// How the drive is taken down at the daemon's stop.
    pub at_stop: Stop,
    /// Start-up bounds [s]: the boot-up, each SDO reply, the mode switch.
    pub boot_timeout_s: f64,
    /// [s].
    pub sdo_timeout_s: f64,
    /// Times an SDO request is sent again.
    pub sdo_retries: u8,
    /// [s].
    pub mode_timeout_s: f64,
}

impl DriveConfig {
    /// Joint radians per encoder increment.
    pub fn rad_per_increment(&self) -> f64 {
        TAU / (f64::from(self.increments_per_rev) * self.gear_ratio)
    }

    /// Joint torque [Nm] per unit of 0x6071 (one per mille of the rated
    /// motor torque, through the gear).
    pub fn nm_per_unit(&self) -> f64 {
        f64::from(self.setup.rated_torque_mnm) * self.gear_ratio / 1e6
    }

    /// The joint torques [Nm] the target torque (int16) can carry.
    pub fn torque_range(&self) -> (f64, f64) {
        let mnm = f64::from(self.setup.rated_torque_mnm) * self.gear_ratio;
        (
            f64::from(i16::MIN) * mnm / 1e6,
            f64::from(i16::MAX) * mnm / 1e6,
        )
    }

    /// Every identifier of the drive's, by what it carries.
    pub fn ids(&self) -> [(&'static str, FrameId); 8] {
        let (n, s) = (self.setup.node, &self.setup);
        [
            ("RPDO (controlword, target torque)", n.rpdo(s.rpdo)),
            (
                "TPDO (statusword, position, torque actual)",
                n.tpdo(s.tpdo_state),
            ),
            ("TPDO (velocity actual)", n.tpdo(s.tpdo_velocity)),
            ("heartbeat", n.heartbeat()),
            ("EMCY", n.emcy()),
            ("SDO request", n.sdo_request()),
            ("SDO reply", n.sdo_reply()),
            ("NMT", super::NMT),
        ]
    }

    /// An RPDO with controlword Disable voltage and zero torque: what a
    /// path that cannot run the state machine (a panic) sends.
    pub fn halt_frame(&self) -> Frame {
        Frame::fixed(self.setup.node.rpdo(self.setup.rpdo), [0; 4])
    }

    /// The identifiers the loop receives from the drive.
    pub fn receives(&self) -> [FrameId; 4] {
        let n = self.setup.node;
        [
            n.tpdo(self.setup.tpdo_state),
            n.tpdo(self.setup.tpdo_velocity),
            n.heartbeat(),
            n.emcy(),
        ]
    }
}

/// Why the loop stops trusting the drive.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DriveError {
    /// Its power state machine.
    #[error("{0}")]
    Power(DriveFault),
    /// An emergency message.
    #[error("{0}")]
    Emergency(Emergency),
    /// No heartbeat for so many cycles.
    #[error("no heartbeat for {0} cycles")]
    HeartbeatLost(u32),
    /// The heartbeat says the drive left Operational (a reset, a stop).
    #[error("the drive's heartbeat says {0}")]
    Nmt(NmtState),
}

/// What a frame was to the drive.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum DriveFrame {
    /// A fresh position (and the velocity last received).
    Sample(EncoderSample),
    /// Another of the drive's frames (velocity, heartbeat, emergency).
    Other,
    /// Not the drive's.
    NotMine,
}

/// The loop's side of one drive. See the module doc.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cia402 {
    cfg: DriveConfig,
    power: PowerMachine,
    /// This cycle's statusword, if a TPDO brought one.
    statusword: Option<u16>,
    velocity_rad_s: Option<f64>,
    /// Cycles since the last heartbeat (the start-up saw the boot-up).
    heartbeat_age: u32,
    /// A fault the frames brought, for the next [`Cia402::observe`].
    pending: Option<DriveError>,
    /// Whether the heartbeat's loss was reported.
    lost_reported: bool,
    /// Whether a heartbeat has said Operational since the start.
    operational: bool,
}

impl Cia402 {
    /// The drive of `cfg`, stopped until enabled.
    pub fn new(cfg: DriveConfig) -> Cia402 {
        Cia402 {
            cfg,
            power: PowerMachine::new(cfg.state_change_cycles, cfg.on_fault),
            statusword: None,
            velocity_rad_s: None,
            heartbeat_age: 0,
            pending: None,
            lost_reported: false,
            operational: false,
        }
    }

    /// Takes a frame: a sample, another of the drive's frames, or not the
    /// drive's; a PDO of the wrong length is refused.
    pub fn accept(&mut self, frame: &Frame) -> Result<DriveFrame, WireError> {
        let [state, velocity, beat, emcy] = self.cfg.receives();
        let p = frame.payload();
        let length = |expected: u8| WireError::WrongLength {
            id: frame.id,
            expected,
            got: p.len(),
        };
        let scale = self.cfg.rad_per_increment();
        if frame.id == state {
            let &[s0, s1, q0, q1, q2, q3, _, _] = p else {
                return Err(length(8));
            };
            let sw = u16::from_le_bytes([s0, s1]);
            self.statusword = Some(sw);
            let q = i32::from_le_bytes([q0, q1, q2, q3]);
            return Ok(DriveFrame::Sample(EncoderSample {
                position_rad: f64::from(q) * scale,
                velocity_rad_s: self.velocity_rad_s,
                status: u64::from(sw),
                counter: None,
            }));
        }
        if frame.id == velocity {
            let &[v0, v1, v2, v3] = p else {
                return Err(length(4));
            };
            self.velocity_rad_s = Some(f64::from(i32::from_le_bytes([v0, v1, v2, v3])) * scale);
            return Ok(DriveFrame::Other);
        }
        if frame.id == beat {
            match heartbeat(frame) {
                Ok(s) => {
                    self.heartbeat_age = 0;
                    self.lost_reported = false;
                    // A heartbeat sent before the drive took the NMT start
                    // may come after it: leaving Operational counts once
                    // the drive has said it is there.
                    if s == NmtState::Operational {
                        self.operational = true;
                    } else if self.operational {
                        self.pending = self.pending.or(Some(DriveError::Nmt(s)));
                    }
                }
                Err(_) => return Err(length(1)),
            }
            return Ok(DriveFrame::Other);
        }
        if frame.id == emcy {
            let e = Emergency::decode(frame).map_err(|_| length(8))?;
            if !e.is_reset() {
                self.pending = self.pending.or(Some(DriveError::Emergency(e)));
            }
            return Ok(DriveFrame::Other);
        }
        Ok(DriveFrame::NotMine)
    }

    /// One cycle's checks, before the monitor's: the statusword that came,
    /// the heartbeat's age, an emergency. A fault is reported once.
    pub fn observe(&mut self) -> Option<DriveError> {
        let power = self.power.observe(self.statusword.take());
        let limit = self.cfg.heartbeat_timeout_cycles;
        self.heartbeat_age = self.heartbeat_age.saturating_add(1);
        let age = self.heartbeat_age;
        let lost = limit > 0 && age > limit && !self.lost_reported;
        self.lost_reported |= lost;
        // An emergency first: it says why the state machine went to Fault.
        let fault = self
            .pending
            .take()
            .or(power.map(DriveError::Power))
            .or(lost.then_some(DriveError::HeartbeatLost(age)));
        if fault.is_some() {
            self.power.stop(self.cfg.on_fault);
        }
        fault
    }

    /// Whether the drive may be given torque (Operation enabled, wanted).
    pub fn ready(&self) -> bool {
        self.power.torque_allowed()
    }

    /// Walks the drive up to Operation enabled.
    pub fn enable(&mut self) {
        self.power.enable();
    }

    /// Takes the drive down: on a fault (`fault`) or at the stop.
    pub fn stop(&mut self, fault: bool) {
        self.power.stop(if fault {
            self.cfg.on_fault
        } else {
            self.cfg.at_stop
        });
    }

    /// A fault reset: a rising edge of controlword bit 7 if the drive is
    /// in Fault; the heartbeat's loss may be reported again.
    pub fn reset(&mut self) {
        self.power.reset_fault();
        self.lost_reported = false;
    }

    /// `torque_nm` as the target torque carries it: rounded to the unit,
    /// saturated at the int16 range.
    pub fn on_wire(&self, torque_nm: f64) -> f64 {
        f64::from(self.units(torque_nm)) * self.cfg.nm_per_unit()
    }

    fn units(&self, torque_nm: f64) -> i16 {
        // `as` saturates (and maps NaN to 0).
        (torque_nm / self.cfg.nm_per_unit()).round() as i16
    }

    /// The target torque this cycle's RPDO carries for `torque_nm`: its
    /// units if `enable` and the drive is in Operation enabled, else 0.
    fn target(&self, torque_nm: f64, enable: bool) -> i16 {
        if enable && self.ready() {
            self.units(torque_nm)
        } else {
            0
        }
    }

    /// The torque [Nm] this cycle's RPDO carries for `torque_nm` (what a
    /// decoder of it reads back): 0 unless `enable` and the drive is in
    /// Operation enabled, as [`Cia402::command`] sends it; a fault's ramp
    /// included.
    pub fn carries(&self, torque_nm: f64, enable: bool) -> f64 {
        f64::from(self.target(torque_nm, enable)) * self.cfg.nm_per_unit()
    }

    /// This cycle's RPDO: the controlword, and the torque if `enable` and
    /// the drive is in Operation enabled, else 0.
    pub fn command(&mut self, torque_nm: f64, enable: bool) -> Frame {
        let cw = self.power.controlword();
        let target = self.target(torque_nm, enable);
        let [c0, c1] = cw.to_le_bytes();
        let [t0, t1] = target.to_le_bytes();
        Frame::fixed(
            self.cfg.setup.node.rpdo(self.cfg.setup.rpdo),
            [c0, c1, t0, t1],
        )
    }
}

#[cfg(test)]
mod tests {
    use super::super::cia402::controlword::*;
    use super::*;

    fn config() -> DriveConfig {
        DriveConfig {
            setup: DriveSetup {
                rated_torque_mnm: 1000,
                ..super::super::startup::tests::setup()
            },
            increments_per_rev: 4096,
            gear_ratio: 2.0,
            heartbeat_timeout_cycles: 300,
            state_change_cycles: 100,
            on_fault: Stop::QuickStop,
            at_stop: Stop::Shutdown,
            boot_timeout_s: 5.0,
            sdo_timeout_s: 0.1,
            sdo_retries: 2,
            mode_timeout_s: 1.0,
        }
    }

    fn tpdo(statusword: u16, increments: i32) -> Frame {
        let [s0, s1] = statusword.to_le_bytes();
        let [q0, q1, q2, q3] = increments.to_le_bytes();
        Frame::fixed(FrameId::standard(0x185), [s0, s1, q0, q1, q2, q3, 0, 0])
    }

    #[test]
    fn pdos_scale_through_the_gear() {
        let mut d = Cia402::new(config());
        let v = Frame::fixed(FrameId::standard(0x285), (-8192i32).to_le_bytes());
        assert_eq!(d.accept(&v), Ok(DriveFrame::Other));
        let Ok(DriveFrame::Sample(s)) = d.accept(&tpdo(0x0240, 2048)) else {
            panic!()
        };
        // 2048 increments of 4096 per motor turn, 2 motor turns per joint
        // turn: a quarter of a joint turn; -8192/s: a joint turn a second
        // backwards.
        assert!((s.position_rad - TAU / 4.0).abs() < 1e-12);
        assert!((s.velocity_rad_s.unwrap() + TAU).abs() < 1e-12);
        // The statusword is the sample's status, for the monitor's masks.
        assert_eq!((s.status, s.counter), (0x0240, None));
        // 1 per mille of 1 Nm through a gear of 2: 2 mNm.
        assert_eq!(d.on_wire(0.0031), 0.004);
        assert_eq!(d.on_wire(1e9), f64::from(i16::MAX) * 0.002);
        assert_eq!(config().torque_range(), (-65.536, 65.534));
        assert!(matches!(
            d.accept(&Frame::fixed(FrameId::standard(0x185), [0; 6])),
            Err(WireError::WrongLength { expected: 8, .. })
        ));
        assert_eq!(
            d.accept(&Frame::fixed(FrameId::standard(0x186), [0; 8])),
            Ok(DriveFrame::NotMine)
        );
    }

    #[test]
    fn torque_goes_out_only_in_operation_enabled() {
        let mut d = Cia402::new(config());
        let rpdo = |d: &mut Cia402, sw: u16, t: f64| {
            d.accept(&tpdo(sw, 0)).unwrap();
            assert_eq!(d.observe(), None);
            let f = d.command(t, true);
            assert_eq!(f.id, FrameId::standard(0x205));
            let p = f.payload();
            (
                u16::from_le_bytes([p[0], p[1]]),
                i16::from_le_bytes([p[2], p[3]]),
            )
        };
        assert_eq!(
            rpdo(&mut d, 0x0240, 1.0),
            (DISABLE_VOLTAGE, 0),
            "not enabled yet"
        );
        d.enable();
        assert_eq!(rpdo(&mut d, 0x0240, 1.0), (SHUTDOWN, 0));
        assert_eq!(rpdo(&mut d, 0x0231, 1.0), (SWITCH_ON, 0));
        assert_eq!(rpdo(&mut d, 0x0233, 1.0), (ENABLE_OPERATION, 0));
        assert_eq!(rpdo(&mut d, 0x0237, 1.0), (ENABLE_OPERATION, 500));
        assert!(d.ready());
        d.stop(false);
        assert_eq!(rpdo(&mut d, 0x0237, 1.0), (SHUTDOWN, 0));
    }

    #[test]
    fn emergencies_a_lost_heartbeat_and_a_drive_reset_are_faults() {
        let mut d = Cia402::new(config());
        let beat = |s: u8| Frame::fixed(FrameId::standard(0x705), [s]);
        // A heartbeat sent before the drive took the NMT start is no
        // fault; once it has said Operational, leaving it is.
        d.accept(&beat(0x7F)).unwrap();
        assert_eq!(d.observe(), None);
        d.accept(&beat(0x05)).unwrap();
        assert_eq!(d.observe(), None);
        // An error reset is no fault; an error is.
        let emcy = |code: u16| {
            let [c0, c1] = code.to_le_bytes();
            Frame::fixed(FrameId::standard(0x085), [c0, c1, 1, 0, 0, 0, 0, 0])
        };
        d.accept(&emcy(0)).unwrap();
        assert_eq!(d.observe(), None);
        d.accept(&emcy(0x2310)).unwrap();
        assert!(matches!(d.observe(), Some(DriveError::Emergency(e)) if e.code == 0x2310));
        assert_eq!(d.observe(), None, "once");
        // A drive that reset itself: its boot-up.
        d.accept(&beat(0x00)).unwrap();
        assert_eq!(d.observe(), Some(DriveError::Nmt(NmtState::BootUp)));
        // Silence: reported once, after 300 cycles.
        let lost: Vec<_> = (0..400).filter_map(|_| d.observe()).collect();
        assert_eq!(lost, [DriveError::HeartbeatLost(301)]);
        assert_eq!(
            DriveError::HeartbeatLost(301).to_string(),
            "no heartbeat for 301 cycles"
        );
    }
}
