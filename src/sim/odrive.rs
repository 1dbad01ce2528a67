//! A simulated ODrive axis (CANSimple, firmware 0.5.x): the vendor device
//! in front of the simulated joint that `tbac-sim --profile odrive` puts
//! on the bus.
//!
//! Sans-IO, like [`super::cia402`]: [`Axis::handle`] takes a frame and may
//! answer; [`Axis::advance_to`] is time passing (the plant's, handed in,
//! never read), which sends the cyclic heartbeat and lets the watchdog and
//! the scenario's faults act.
//!
//! The protocol, from ODrive's `docs/can-protocol.rst`, its DBC
//! `tools/odrive-cansimple.dbc` (VERSION "0.5.6") and
//! `Firmware/communication/can/can_simple.cpp` at tag `fw-v0.5.6`: the
//! identifier is `node << 5 | command`, every value little-endian.
//!
//! | command | id | payload |
//! |---|---|---|
//! | Heartbeat (axis → master) | 0x01 | u32 axis error, u8 axis state, u8 motor error flag, u8 encoder error flag, u8 controller error flag with the trajectory-done flag in bit 7 |
//! | Set_Axis_State | 0x07 | u32 requested state (1 idle, 8 closed loop) |
//! | Get_Encoder_Estimates | 0x09 | RTR; answered with f32 position [turns], f32 velocity [turns/s] |
//! | Set_Controller_Mode | 0x0B | i32 control mode (1 torque), i32 input mode (1 passthrough) |
//! | Set_Input_Torque | 0x0E | f32 torque [Nm] |
//! | Clear_Errors | 0x18 | none |
//!
//! As the firmware does, any frame to the axis feeds its watchdog. Where
//! this model is stricter than the firmware: closed loop is entered only
//! once the controller mode is torque with passthrough input (the firmware
//! enters it in any mode), else the axis stays idle with INVALID_STATE;
//! any requested state but idle and closed loop is refused the same way
//! (the firmware would run a calibration); a torque that is not finite is
//! ignored. The joint is direct drive: turns = rad / 2π.

use crate::bus::{Bus, Event};
use crate::sim::ati;
use crate::sim::servo::{ServeError, Servo};
use crate::sim::{Measurement, Scenario};
use crate::wire::{Frame, FrameId};
use std::f64::consts::TAU;
use std::time::{Duration, Instant};

/// Heartbeat, axis → master.
pub const HEARTBEAT: u32 = 0x01;
/// Set_Axis_State.
pub const SET_AXIS_STATE: u32 = 0x07;
/// Get_Encoder_Estimates: asked by a remote frame.
pub const GET_ENCODER_ESTIMATES: u32 = 0x09;
/// Set_Controller_Mode.
pub const SET_CONTROLLER_MODE: u32 = 0x0B;
/// Set_Input_Torque.
pub const SET_INPUT_TORQUE: u32 = 0x0E;
/// Clear_Errors.
pub const CLEAR_ERRORS: u32 = 0x18;

/// AXIS_STATE_IDLE.
pub const IDLE: u32 = 1;
/// AXIS_STATE_CLOSED_LOOP_CONTROL.
pub const CLOSED_LOOP: u32 = 8;
/// CONTROL_MODE_TORQUE_CONTROL.
pub const TORQUE_CONTROL: i32 = 1;
/// CONTROL_MODE_POSITION_CONTROL, the firmware's default.
pub const POSITION_CONTROL: i32 = 3;
/// INPUT_MODE_PASSTHROUGH.
pub const PASSTHROUGH: i32 = 1;

/// AXIS_ERROR_INVALID_STATE (bit 0, `odrive-interface.yaml` of 0.5.6): a
/// state was requested the axis cannot enter.
pub const INVALID_STATE: u32 = 0x1;
/// AXIS_ERROR_MOTOR_FAILED (bit 6): the scenario's `error_at_s`.
pub const MOTOR_FAILED: u32 = 0x40;
/// AXIS_ERROR_WATCHDOG_TIMER_EXPIRED (bit 11).
pub const WATCHDOG_TIMER_EXPIRED: u32 = 0x800;

/// The heartbeat's period, the firmware's default `heartbeat_rate_ms` [s].
pub const HEARTBEAT_PERIOD_S: f64 = 0.1;

/// The identifier of `command` for axis `node` (0 … 63).
pub fn id(node: u8, command: u32) -> FrameId {
    FrameId::standard(u32::from(node) << 5 | command)
}

/// Faults the simulated axis shows, from the scenario's `[drive.odrive]`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AxisFaults {
    /// At this time [s] the axis fails ([`MOTOR_FAILED`]) and idles.
    pub error_at_s: Option<f64>,
    /// Closed loop is never entered ([`INVALID_STATE`]).
    pub refuse_closed_loop: bool,
    /// From this time [s] no heartbeat.
    pub heartbeat_stop_at_s: Option<f64>,
}

impl AxisFaults {
    /// The faults a validated scenario's `[drive.odrive]` asks for.
    pub fn of(scenario: &Scenario) -> AxisFaults {
        let Some(o) = &scenario.get().drive.odrive else {
            return AxisFaults::default();
        };
        AxisFaults {
            error_at_s: o.error_at_s,
            refuse_closed_loop: o.refuse_closed_loop,
            heartbeat_stop_at_s: o.heartbeat_stop_at_s,
        }
    }
}

/// The simulated axis. See the module doc.
#[derive(Clone, Debug)]
pub struct Axis {
    node: u8,
    state: u32,
    error: u32,
    control_mode: i32,
    input_mode: i32,
    input_torque_nm: f32,
    /// The axis's time [s]: the last [`Axis::advance_to`].
    t_s: f64,
    beat: super::Beat,
    /// The heartbeat by the device's own clock, in lock-step.
    wall_beat: super::Beat,
    /// When a frame to the axis last came [s].
    heard_s: f64,
    watchdog_s: f64,
    faults: AxisFaults,
    error_done: bool,
    /// The estimates an RTR is answered with: [turns], [turns/s].
    estimates: (f32, f32),
    torque_commands: u64,
}

impl Axis {
    /// Axis `node`, idle, without errors, in the firmware's default
    /// controller mode (position control, input passthrough), its watchdog
    /// idling it after `watchdog_s` [s] in closed loop without a frame.
    pub fn new(node: u8, watchdog_s: f64, faults: AxisFaults) -> Axis {
        Axis {
            node,
            state: IDLE,
            error: 0,
            control_mode: POSITION_CONTROL,
            input_mode: PASSTHROUGH,
            input_torque_nm: 0.0,
            t_s: 0.0,
            beat: super::Beat::default(),
            wall_beat: super::Beat::default(),
            heard_s: 0.0,
            watchdog_s,
            faults,
            error_done: false,
            estimates: (0.0, 0.0),
            torque_commands: 0,
        }
    }

    /// The identifiers of the data frames the axis hears.
    pub fn hears(&self) -> [FrameId; 4] {
        [
            SET_AXIS_STATE,
            SET_CONTROLLER_MODE,
            SET_INPUT_TORQUE,
            CLEAR_ERRORS,
        ]
        .map(|c| id(self.node, c))
    }

    /// The identifier of the remote frame it answers.
    pub fn answers(&self) -> FrameId {
        id(self.node, GET_ENCODER_ESTIMATES)
    }

    /// Its node id.
    pub fn node(&self) -> u8 {
        self.node
    }

    /// The axis state (1 idle, 8 closed loop).
    pub fn state(&self) -> u32 {
        self.state
    }

    /// The axis error bits.
    pub fn error(&self) -> u32 {
        self.error
    }

    /// Set_Input_Torque frames received.
    pub fn torque_commands(&self) -> u64 {
        self.torque_commands
    }

    /// The torque applied to the joint now [Nm]: the input torque in closed
    /// loop in torque control with passthrough input, else 0.
    pub fn torque_nm(&self) -> f64 {
        let applies = self.state == CLOSED_LOOP
            && self.control_mode == TORQUE_CONTROL
            && self.input_mode == PASSTHROUGH;
        if applies {
            f64::from(self.input_torque_nm)
        } else {
            0.0
        }
    }

    /// Whether `f` is a Set_Input_Torque for this axis.
    pub fn is_torque_command(&self, f: &Frame) -> bool {
        !f.is_remote() && f.id == id(self.node, SET_INPUT_TORQUE)
    }

    /// The joint is at `position_rad`, moving at `velocity_rad_s`: what
    /// the next Get_Encoder_Estimates says.
    pub fn set_estimates(&mut self, position_rad: f64, velocity_rad_s: f64) {
        self.estimates = ((position_rad / TAU) as f32, (velocity_rad_s / TAU) as f32);
    }

    /// Takes a frame; an answer to send, if any: the estimates for their
    /// RTR, the heartbeat at once after a Set_Axis_State (so that a master
    /// waiting for closed loop sees it).
    pub fn handle(&mut self, f: &Frame) -> Option<Frame> {
        if f.id.extended || f.id.id >> 5 != u32::from(self.node) {
            return None;
        }
        self.heard_s = self.t_s;
        let p = f.payload();
        let word = |at: usize| -> Option<[u8; 4]> { p.get(at..at + 4)?.try_into().ok() };
        match f.id.id & 0x1F {
            GET_ENCODER_ESTIMATES if f.is_remote() || p.is_empty() => {
                let (pos, vel) = self.estimates;
                let mut b = [0u8; 8];
                b[..4].copy_from_slice(&pos.to_le_bytes());
                b[4..].copy_from_slice(&vel.to_le_bytes());
                Some(Frame::fixed(self.answers(), b))
            }
            SET_AXIS_STATE => {
                self.request(u32::from_le_bytes(word(0)?));
                self.heartbeat_now()
            }
            SET_CONTROLLER_MODE => {
                self.control_mode = i32::from_le_bytes(word(0)?);
                self.input_mode = i32::from_le_bytes(word(4)?);
                None
            }
            SET_INPUT_TORQUE => {
                let nm = f32::from_le_bytes(word(0)?);
                // The firmware would take a NaN and spread it; the plant
                // does not.
                if nm.is_finite() {
                    self.input_torque_nm = nm;
                }
                self.torque_commands += 1;
                None
            }
            CLEAR_ERRORS => {
                self.error = 0;
                None
            }
            _ => None,
        }
    }

    fn request(&mut self, state: u32) {
        let ready = self.error == 0
            && !self.faults.refuse_closed_loop
            && self.control_mode == TORQUE_CONTROL
            && self.input_mode == PASSTHROUGH;
        self.state = match state {
            CLOSED_LOOP if ready => CLOSED_LOOP,
            IDLE => IDLE,
            _ => {
                self.error |= INVALID_STATE;
                IDLE
            }
        };
    }

    /// Time passes to `t_s` [s]: the scenario's error and the watchdog
    /// act (each idles the axis with its error), and the heartbeat goes out
    /// when due.
    pub fn advance_to(&mut self, t_s: f64) -> Option<Frame> {
        self.t_s = t_s;
        if super::once_at(self.faults.error_at_s, t_s, &mut self.error_done) {
            self.error |= MOTOR_FAILED;
            self.state = IDLE;
        }
        if self.state == CLOSED_LOOP && t_s - self.heard_s > self.watchdog_s + 1e-9 {
            self.error |= WATCHDOG_TIMER_EXPIRED;
            self.state = IDLE;
        }
        if self.beating() && self.beat.due(t_s, HEARTBEAT_PERIOD_S) {
            self.heartbeat_now()
        } else {
            None
        }
    }

    /// The heartbeat when due on the device's own clock at `clock_s` [s]
    /// (wall time): in lock-step the plant's time runs slower than the
    /// master's watch on the heartbeat, and a real ODrive beats by its
    /// own clock.
    pub fn beat_at(&mut self, clock_s: f64) -> Option<Frame> {
        if self.wall_beat.due(clock_s, HEARTBEAT_PERIOD_S) {
            self.heartbeat_now()
        } else {
            None
        }
    }

    fn beating(&self) -> bool {
        self.faults.heartbeat_stop_at_s.is_none_or(|t| self.t_s < t)
    }

    /// The heartbeat, unless the scenario has stopped it.
    fn heartbeat_now(&self) -> Option<Frame> {
        if !self.beating() {
            return None;
        }
        let [e0, e1, e2, e3] = self.error.to_le_bytes();
        let motor_flag = u8::from(self.error & MOTOR_FAILED != 0);
        // Controller error flag 0; trajectory done (bit 7), as the
        // firmware's controller starts and stays in torque control.
        let controller_flags = 0x80;
        Some(Frame::fixed(
            id(self.node, HEARTBEAT),
            [
                e0,
                e1,
                e2,
                e3,
                self.state as u8,
                motor_flag,
                0,
                controller_flags,
            ],
        ))
    }
}

/// The axis and the force sensor of one joint, as [`serve`] runs them.
struct Joint<'a, B> {
    servo: &'a mut Servo,
    axis: &'a mut Axis,
    ati: Option<&'a mut ati::Sensor>,
    bus: &'a mut B,
    /// This period's measurement.
    m: Measurement,
    /// Whether a send the bus refuses is dropped (real time).
    drop_refused: bool,
    /// Lock-step: the estimates and the force sample each answered once
    /// a period.
    lockstep: bool,
    /// Whether they were, this period.
    answered: [bool; 2],
}

impl<B: Bus> Joint<'_, B> {
    fn send(&mut self, f: &Frame) -> Result<(), ServeError> {
        match self.bus.send(f) {
            Err(e) if !self.drop_refused => Err(e.into()),
            _ => Ok(()),
        }
    }

    /// A new period begins: it is measured (without the ATI sensor, the
    /// force frames of the daemon's layout go out), the axis learns its
    /// estimates and its time.
    fn begin_period(&mut self) -> Result<(), ServeError> {
        self.m = if self.ati.is_some() {
            self.servo.measure()
        } else {
            let (m, force) = self.servo.measure_force()?;
            for f in force.into_iter().flatten() {
                self.send(&f)?;
            }
            m
        };
        let v = self.servo.world().truth().v_link;
        self.axis.set_estimates(self.m.q_s, v);
        // In lock-step the heartbeat goes by the wall clock ([`serve`]).
        if let Some(h) = self.axis.advance_to(self.servo.world().time_s())
            && !self.lockstep
        {
            self.send(&h)?;
        }
        Ok(())
    }

    /// A frame for the axis or the sensor; their answers go out. In
    /// lock-step each is answered once a period: a master asks again
    /// only after a deadline it set, while its first answer is on the way
    /// (a device on its own clock would answer again alike).
    fn hear(&mut self, f: &Frame) -> Result<(), ServeError> {
        let asks = [
            f.is_remote() && f.id == id(self.axis.node(), GET_ENCODER_ESTIMATES),
            self.ati.as_ref().is_some_and(|s| {
                !f.is_remote() && f.id == s.hears() && f.payload() == [ati::REQUEST_SHORT]
            }),
        ];
        if self.lockstep && asks.iter().zip(self.answered).any(|(&a, done)| a && done) {
            return Ok(());
        }
        for (done, a) in self.answered.iter_mut().zip(asks) {
            *done |= a;
        }
        if let Some(a) = self.axis.handle(f) {
            self.send(&a)?;
        }
        if let Some(s) = self.ati.as_deref_mut() {
            let w = self.servo.world();
            let faults = w.scenario().sensor_faults(w.time_s());
            for a in s.handle(f, &self.m, faults) {
                self.send(&a)?;
            }
        }
        Ok(())
    }

    fn advance(&mut self, each: &mut impl FnMut(&Servo, &Axis)) -> Result<(), ServeError> {
        self.answered = [false; 2];
        self.servo.advance_with(self.axis.torque_nm());
        each(self.servo, self.axis);
        self.begin_period()
    }
}

/// Serves `servo`'s joint behind `axis` (and the force sensor `ati`, else
/// the force frames of the daemon's layout, one sample per period) on
/// `bus` until the scenario's periods have run; `each` sees the servo and
/// the axis after every period. Returns the periods simulated.
///
/// Lock-step (`realtime` false): a period is a Set_Input_Torque and the
/// daemon's status frame after it, once that has said Running, in any
/// axis state (the torque
/// applied is then the axis's: zero unless in closed loop in torque
/// control), so the scenario's clock starts with the daemon's first
/// running cycle; the estimates and the force samples
/// asked for in between are those of the current period. `timeout`
/// without a frame ends the run. Real time: a period is a period of wall
/// time from the start, whatever comes; a silence of `timeout` ends it.
pub fn serve(
    servo: &mut Servo,
    axis: &mut Axis,
    ati: Option<&mut ati::Sensor>,
    bus: &mut impl Bus,
    timeout: Duration,
    realtime: bool,
    mut each: impl FnMut(&Servo, &Axis),
) -> Result<u64, ServeError> {
    let steps = servo.world().steps();
    let period = Duration::from_secs_f64(servo.world().period_s());
    let mut j = Joint {
        servo,
        axis,
        ati,
        bus,
        // Measured at once, by the first period's beginning.
        m: Measurement {
            q_s: 0.0,
            f: 0.0,
            f_saturated: false,
            f_d: 0.0,
        },
        drop_refused: realtime,
        lockstep: !realtime,
        answered: [false; 2],
    };
    j.begin_period()?;
    let (start, mut last) = (Instant::now(), Instant::now());
    let mut applied = 0u64;
    // Lock-step: the world's clock starts with the daemon's first running
    // cycle (its status frame says so), as the CiA 402 drive's does; a
    // period is a torque command and the status frame after it.
    let mut started = false;
    let mut owed = false;
    while applied < steps {
        let wait = if realtime {
            let next =
                start + period.saturating_mul(u32::try_from(applied + 1).unwrap_or(u32::MAX));
            next.saturating_duration_since(Instant::now())
        } else {
            if let Some(h) = j.axis.beat_at(start.elapsed().as_secs_f64()) {
                j.send(&h)?;
            }
            timeout
                .saturating_sub(last.elapsed())
                .min(Duration::from_millis(20))
        };
        match j.bus.recv(wait) {
            Ok(Some(Event::Frame(f, _))) => {
                last = Instant::now();
                let status = j.servo.layouts().status;
                if !realtime && f.id == status.msg.id {
                    // The cycle's torque came before its status frame.
                    started |= status
                        .decode(&f)
                        .is_ok_and(|s| s.state == crate::wire::DaemonState::Running);
                    if std::mem::take(&mut owed) {
                        if started {
                            j.advance(&mut each)?;
                            applied += 1;
                        } else {
                            // Not a period yet: asked again, it answers.
                            j.answered = [false; 2];
                        }
                    }
                    continue;
                }
                // Before the daemon's first running cycle there is no
                // period to answer once in: its start-up (a tare's force
                // sample) is answered as often as it asks.
                j.lockstep = !realtime && started;
                j.hear(&f)?;
                owed |= !realtime && j.axis.is_torque_command(&f);
            }
            Ok(Some(Event::Fault(_))) => {}
            Ok(None) if !realtime && last.elapsed() >= timeout => {
                return Err(ServeError::Silent(timeout, applied));
            }
            Ok(None) => {}
            Err(e) if !realtime => return Err(e.into()),
            // A device outlives its link: the watchdog acts.
            Err(_) => std::thread::sleep(wait),
        }
        if realtime {
            if last.elapsed() >= timeout {
                return Err(ServeError::Silent(timeout, applied));
            }
            let due = (start.elapsed().as_secs_f64() / j.servo.world().period_s()).floor() as u64;
            while applied < due.min(steps) {
                j.advance(&mut each)?;
                applied += 1;
            }
        }
    }
    Ok(applied)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(node: u8, command: u32, payload: &[u8]) -> Frame {
        Frame::new(id(node, command), payload).unwrap()
    }

    fn mode(node: u8, control: i32, input: i32) -> Frame {
        let mut b = [0u8; 8];
        b[..4].copy_from_slice(&control.to_le_bytes());
        b[4..].copy_from_slice(&input.to_le_bytes());
        frame(node, SET_CONTROLLER_MODE, &b)
    }

    fn state(node: u8, s: u32) -> Frame {
        frame(node, SET_AXIS_STATE, &s.to_le_bytes())
    }

    fn torque(node: u8, nm: f32) -> Frame {
        let mut b = [0u8; 8];
        b[..4].copy_from_slice(&nm.to_le_bytes());
        frame(node, SET_INPUT_TORQUE, &b)
    }

    #[test]
    fn closed_loop_needs_torque_mode_first_and_torque_only_applies_there() {
        let mut a = Axis::new(3, 0.1, AxisFaults::default());
        a.handle(&torque(3, 1.5));
        assert_eq!(a.torque_nm(), 0.0);
        // Closed loop asked in position control: refused, at once said.
        let hb = a.handle(&state(3, CLOSED_LOOP)).unwrap();
        assert_eq!(hb.id.id, 3 << 5 | 0x01);
        assert_eq!(hb.payload(), [0x01, 0, 0, 0, 1, 0, 0, 0x80]);
        assert_eq!((a.state(), a.error()), (IDLE, INVALID_STATE));
        // Errors cleared, torque mode, closed loop: the torque applies.
        a.handle(&frame(3, CLEAR_ERRORS, &[]));
        a.handle(&mode(3, TORQUE_CONTROL, PASSTHROUGH));
        let hb = a.handle(&state(3, CLOSED_LOOP)).unwrap();
        assert_eq!(hb.payload(), [0, 0, 0, 0, 8, 0, 0, 0x80]);
        assert_eq!(a.torque_nm(), 1.5);
        a.handle(&torque(3, f32::NAN));
        assert_eq!(a.torque_nm(), 1.5);
        // Another node's frames are not for it.
        assert_eq!(a.handle(&state(4, IDLE)), None);
        assert_eq!(a.state(), CLOSED_LOOP);
        a.handle(&state(3, IDLE));
        assert_eq!(a.torque_nm(), 0.0);
        assert_eq!(a.torque_commands(), 2);
    }

    #[test]
    fn the_rtr_is_answered_with_turns_and_turns_per_second() {
        let mut a = Axis::new(0, 0.1, AxisFaults::default());
        a.set_estimates(TAU, -std::f64::consts::PI);
        let rtr = Frame::remote(id(0, GET_ENCODER_ESTIMATES), 8).unwrap();
        let r = a.handle(&rtr).unwrap();
        // struct.pack('<ff', 1.0, -0.5)
        assert_eq!((r.id.id, r.is_remote()), (0x009, false));
        assert_eq!(
            r.payload(),
            [0x00, 0x00, 0x80, 0x3F, 0x00, 0x00, 0x00, 0xBF]
        );
    }

    #[test]
    fn the_heartbeat_beats_every_100_ms_until_stopped() {
        let mut a = Axis::new(
            1,
            0.1,
            AxisFaults {
                heartbeat_stop_at_s: Some(0.25),
                ..AxisFaults::default()
            },
        );
        let beats: Vec<usize> = (0..400)
            .filter(|&k| a.advance_to(k as f64 * 0.001).is_some())
            .collect();
        assert_eq!(beats, [0, 100, 200]);
        assert_eq!(a.handle(&state(1, IDLE)), None);
    }

    #[test]
    fn the_watchdog_and_the_scenarios_error_idle_the_axis() {
        let mut a = Axis::new(0, 0.05, AxisFaults::default());
        a.handle(&mode(0, TORQUE_CONTROL, PASSTHROUGH));
        a.handle(&state(0, CLOSED_LOOP));
        for k in 0..=50 {
            a.advance_to(k as f64 * 0.001);
        }
        assert_eq!(a.state(), CLOSED_LOOP);
        let hb = (51..=100)
            .find_map(|k| a.advance_to(k as f64 * 0.001))
            .unwrap();
        assert_eq!(hb.payload()[..5], [0x00, 0x08, 0, 0, 1]);
        assert_eq!((a.state(), a.error()), (IDLE, WATCHDOG_TIMER_EXPIRED));

        let mut a = Axis::new(
            0,
            1.0,
            AxisFaults {
                error_at_s: Some(0.01),
                ..AxisFaults::default()
            },
        );
        a.handle(&mode(0, TORQUE_CONTROL, PASSTHROUGH));
        a.handle(&state(0, CLOSED_LOOP));
        a.advance_to(0.01);
        assert_eq!((a.state(), a.error()), (IDLE, MOTOR_FAILED));
        let hb = a.handle(&state(0, CLOSED_LOOP)).unwrap();
        assert_eq!(hb.payload(), [0x41, 0, 0, 0, 1, 1, 0, 0x80]);
        // Once: cleared, it runs again.
        a.handle(&frame(0, CLEAR_ERRORS, &[]));
        a.handle(&state(0, CLOSED_LOOP));
        a.advance_to(0.02);
        assert_eq!((a.state(), a.error()), (CLOSED_LOOP, 0));
    }

    #[test]
    fn a_refusing_axis_never_closes_the_loop() {
        let mut a = Axis::new(
            0,
            0.1,
            AxisFaults {
                refuse_closed_loop: true,
                ..AxisFaults::default()
            },
        );
        a.handle(&mode(0, TORQUE_CONTROL, PASSTHROUGH));
        let hb = a.handle(&state(0, CLOSED_LOOP)).unwrap();
        assert_eq!(hb.payload()[..5], [0x01, 0, 0, 0, 1]);
    }
}
