//! The start-up of the joints before the real-time loop exists: the
//! sans-IO [`Startup`] of each CiA 402 drive run over the daemon's bus, one
//! drive after the other; then each joint's devices get their `at_start`
//! frames in order, each awaiting its reply where one is configured, and
//! their `tare` once a fresh force sample says the sensor is unloaded
//! ([`start`]). Nothing in it enables a drive: that is the loop's power
//! state machine, once the joint may start.
//!
//! The whole start-up is bounded ([`StartBound`], the sum of every bound a
//! step has, plus a margin), so that a device that keeps answering with
//! nonsense cannot hold the daemon in "starting" while `WATCHDOG=1` follows
//! the start-up's progress. Every way out but a finished start (an error,
//! the bound, a stop request) stands the devices down first
//! ([`stand_down`]): zero torque, then every device's `at_stop` frames, so
//! that no `at_start` frame already sent (an ODrive's closed loop) stays in
//! effect. Time comes in from the caller (`now`).

use super::{DeviceStartError, Notifier, Requests, ServiceError};
use crate::bus::{Bus, BusError, ErrorKind, Event};
use crate::canopen::SyncProducer;
use crate::canopen::startup::Startup;
use crate::config::DaemonConfig;
use crate::config::daemon::{Joint, Trigger};
use crate::daemon::JointLoop;
use crate::daemon::run::BusLoop;
use crate::safety::{TareRefused, tare_force};
use crate::wire::ForceAssembler;
use crossbeam::queue::ArrayQueue;
use sd_notify::NotifyState;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// The longest single wait: a stop request is seen at least this often.
const WAIT_MAX: Duration = Duration::from_millis(50);

/// How long a tare at start waits for a fresh force sample within
/// `safety.tare_force_max` [s].
pub const TARE_WAIT: Duration = Duration::from_secs(1);

/// How often SYNC goes out while a tare at start awaits a sample (a
/// sensor that samples on SYNC). The sensor's `each_cycle` request goes
/// out once: a device owes one answer per request, and the loop refuses
/// an answer to no request of its own, so answers to several requests
/// asked here, coming after the one taken, would fault the joint at its
/// first cycle (seen on vcan: asked every 10 ms, answered after 20 ms).
const TARE_ASK_EVERY: Duration = Duration::from_millis(10);

/// The most frames dropped from the receive queue before a tare's wait
/// for a fresh sample.
const STALE_FRAMES_MAX: usize = 4096;

/// SDO transfers counted per CiA 402 drive in [`StartBound`]: more than a
/// drive's configuration has (its reads, its writes, its PDO mapping).
const SDO_TRANSFERS_MAX: u32 = 64;

/// Added to the sum of the steps' bounds: the sends and the logging
/// between the waits.
const START_MARGIN: Duration = Duration::from_secs(1);

/// How a start-up ended, when it did not fail.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Begun {
    /// Every drive and device started: the loop may run.
    Started,
    /// A stop was requested: the devices were stood down, nothing was
    /// enabled, the loop must not run.
    Stopped,
}

/// The bound on the whole start-up: the sum of every step's own bound
/// (each drive's boot, its SDO transfers with their retries and its mode
/// change; each `at_start` reply; each tare's wait for a force sample)
/// and [`START_MARGIN`], from the start.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StartBound {
    /// When the start-up began.
    pub since: Instant,
    /// How long it may take.
    pub within: Duration,
}

impl StartBound {
    /// The bound for `config`'s start-up, begun at `now`.
    pub fn new(config: &DaemonConfig, now: Instant) -> StartBound {
        let s = |x: f64| Duration::try_from_secs_f64(x).unwrap_or(Duration::MAX);
        let mut within = START_MARGIN;
        for j in &config.joints {
            if let Some(d) = &j.drive {
                let sdo = s(d.sdo_timeout_s)
                    .saturating_mul(u32::from(d.sdo_retries).saturating_add(1))
                    .saturating_mul(SDO_TRANSFERS_MAX);
                within = within
                    .saturating_add(s(d.boot_timeout_s))
                    .saturating_add(s(d.mode_timeout_s))
                    .saturating_add(sdo);
            }
            for d in [&j.drive_device, &j.sensor_device] {
                for (_, within_s) in d.commands.at_start.iter().filter_map(|s| s.expect.as_ref()) {
                    within = within.saturating_add(s(*within_s));
                }
                if !d.commands.tare.is_empty() {
                    within = within.saturating_add(TARE_WAIT);
                }
            }
        }
        StartBound { since: now, within }
    }

    /// What is left of it at `now`; the timeout error, naming what was
    /// being done, once nothing is.
    pub fn left(&self, now: Instant, doing: &str) -> Result<Duration, ServiceError> {
        let left = self
            .within
            .saturating_sub(now.saturating_duration_since(self.since));
        if left.is_zero() {
            return Err(ServiceError::StartTimeout {
                within_s: self.within.as_secs_f64(),
                doing: doing.to_owned(),
            });
        }
        Ok(left)
    }
}

/// Starts every drive, then every device, of `config` on `bus`, within
/// [`StartBound`]. On anything but a finished start (an error, the bound,
/// a stop request, also one that came just after the last step) the
/// devices are stood down ([`stand_down`]) before it returns.
pub fn start<B: Bus>(
    bus: &mut B,
    config: &DaemonConfig,
    requests: &Requests,
    notifier: &mut impl Notifier,
    now: &dyn Fn() -> Instant,
) -> Result<Begun, ServiceError> {
    let bound = StartBound::new(config, now());
    let begun = start_drives(bus, config, requests, notifier, &bound, now)
        .and_then(|b| match b {
            Begun::Started => start_devices(bus, config, requests, notifier, &bound, now),
            Begun::Stopped => Ok(b),
        })
        .map(|b| {
            if requests.stop.load(Ordering::Acquire) {
                Begun::Stopped
            } else {
                b
            }
        });
    if !begun.as_ref().is_ok_and(|b| *b == Begun::Started) {
        match &begun {
            Ok(_) => tracing::info!("stop requested during the start-up: devices stood down"),
            Err(e) => tracing::error!("start-up failed, devices stood down: {e}"),
        }
        stand_down(bus, config);
    }
    begun
}

/// A borrowed bus, for a [`BusLoop`] that only sends the way-out frames.
struct Borrowed<'b, B>(&'b mut B);

impl<B: Bus> Bus for Borrowed<'_, B> {
    fn send(&mut self, frame: &crate::wire::Frame) -> Result<(), BusError> {
        self.0.send(frame)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Event>, BusError> {
        self.0.recv(timeout)
    }

    fn reopen(&mut self) -> Result<(), BusError> {
        self.0.reopen()
    }
}

/// The way out of a start-up that did not finish: what the loop sends on
/// its way out ([`BusLoop::zeros`]): zero torque with enable off,
/// `safety.zero_repeat_cycles` times, counters advancing, then every
/// device's `at_stop` frames. Best effort: the bus may be what failed.
pub fn stand_down<B: Bus>(bus: &mut B, config: &DaemonConfig) {
    let joints = config
        .joints
        .iter()
        .map(|j| JointLoop::new(j, config.period_s))
        .collect();
    // Nothing is recorded on the way out; the queue only satisfies the
    // loop's signature.
    let records = ArrayQueue::new(1);
    let mut l = BusLoop::new(Borrowed(bus), joints, &records).configured(config);
    if let Err(e) = l.zeros(0) {
        tracing::error!("start-up stand-down: {e}");
    }
}

/// Starts every CiA 402 drive of `config` on `bus`, in order. Returns at
/// the first failure (naming the joint, the step, the object and the
/// reason), at the bound, or early on a stop request.
fn start_drives<B: Bus>(
    bus: &mut B,
    config: &DaemonConfig,
    requests: &Requests,
    notifier: &mut impl Notifier,
    bound: &StartBound,
    now: &dyn Fn() -> Instant,
) -> Result<Begun, ServiceError> {
    for j in &config.joints {
        let Some(d) = &j.drive else {
            continue;
        };
        let status = format!(
            "starting: joint {}: CiA 402 drive {}: boot-up, SDO configuration, NMT start",
            j.name, d.setup.node
        );
        tracing::info!("{status}");
        notifier.notify(&[NotifyState::Status(&status)]);
        let t0 = now();
        let mut st = Startup::new(
            d.setup,
            Duration::from_secs_f64(d.boot_timeout_s),
            Duration::from_secs_f64(d.sdo_timeout_s),
            d.sdo_retries,
            Duration::from_secs_f64(d.mode_timeout_s),
            Duration::ZERO,
        );
        let bus_error = |error| ServiceError::StartupBus {
            joint: j.name.clone(),
            error,
        };
        let doing = format!("joint {}: starting CiA 402 drive {}", j.name, d.setup.node);
        loop {
            if requests.stop.load(Ordering::Acquire) {
                return Ok(Begun::Stopped);
            }
            while let Some(f) = st.poll_transmit() {
                bus.send(&f).map_err(bus_error)?;
            }
            if let Some(outcome) = st.outcome() {
                let started = outcome.clone().map_err(|error| ServiceError::Startup {
                    joint: j.name.clone(),
                    error,
                })?;
                tracing::info!(
                    "joint {}: drive {} started in {:.3} s: device type {:#010x}, vendor id {:#010x}, rated torque {} mNm",
                    j.name,
                    d.setup.node,
                    now().saturating_duration_since(t0).as_secs_f64(),
                    started.device_type,
                    started.vendor_id,
                    started.rated_torque_mnm
                );
                break;
            }
            let left = bound.left(now(), &doing)?;
            notifier.notify(&[NotifyState::Watchdog]);
            let elapsed = now().saturating_duration_since(t0);
            let wait = st
                .deadline()
                .map_or(WAIT_MAX, |d| d.saturating_sub(elapsed))
                .min(WAIT_MAX)
                .min(left);
            match bus.recv(wait) {
                Ok(Some(Event::Frame(f, _))) => {
                    st.handle(&f, now().saturating_duration_since(t0));
                }
                Ok(_) => {}
                Err(e) if e.kind() == ErrorKind::Retry => {}
                Err(e) => return Err(bus_error(e)),
            }
            st.handle_timeout(now().saturating_duration_since(t0));
        }
    }
    Ok(Begun::Started)
}

/// Sends every joint's devices their `at_start` frames, in order (the
/// drive's, then the sensor's), awaiting each configured reply within its
/// bound, then each device's `tare` once [`await_tare_force`] allows it.
/// Returns at the first reply that does not come (naming the joint, the
/// step, the frame, the reply and what the awaited message said instead),
/// at a refused tare, at the bound, or early on a stop request (looked at
/// before every frame).
fn start_devices<B: Bus>(
    bus: &mut B,
    config: &DaemonConfig,
    requests: &Requests,
    notifier: &mut impl Notifier,
    bound: &StartBound,
    now: &dyn Fn() -> Instant,
) -> Result<Begun, ServiceError> {
    // In `timer` mode with `frames.sync_id` a sensor may sample on SYNC
    // (a synchronous TPDO): a tare's wait sends it, as the loop will.
    let mut sync = match config.trigger {
        Trigger::Timer { sync_counter, .. } => config.joints[0]
            .layouts
            .sync
            .map(|id| SyncProducer::new(id, sync_counter)),
        Trigger::Frame { .. } => None,
    };
    for j in &config.joints {
        let bus_error = |error| ServiceError::StartupBus {
            joint: j.name.clone(),
            error,
        };
        for (device, d) in [("drive", &j.drive_device), ("sensor", &j.sensor_device)] {
            for (step, s) in d.commands.at_start.iter().enumerate() {
                if requests.stop.load(Ordering::Acquire) {
                    return Ok(Begun::Stopped);
                }
                tracing::info!("joint {}: {device} at_start[{step}]: {}", j.name, s.command);
                bus.send(&s.command.frame).map_err(bus_error)?;
                let Some((expect, within_s)) = &s.expect else {
                    continue;
                };
                let status = format!(
                    "starting: joint {}: {device} at_start[{step}]: awaiting {}",
                    j.name, expect.what
                );
                notifier.notify(&[NotifyState::Status(&status)]);
                let t0 = now();
                let step_bound = Duration::try_from_secs_f64(*within_s).unwrap_or(Duration::MAX);
                let mut last = None;
                loop {
                    if requests.stop.load(Ordering::Acquire) {
                        return Ok(Begun::Stopped);
                    }
                    let all = bound.left(now(), &status)?;
                    let left = step_bound.saturating_sub(now().saturating_duration_since(t0));
                    if left.is_zero() {
                        return Err(ServiceError::DeviceStart(Box::new(DeviceStartError {
                            joint: j.name.clone(),
                            device,
                            step,
                            command: s.command.what.clone(),
                            expected: expect.what.clone(),
                            within_s: *within_s,
                            last,
                        })));
                    }
                    notifier.notify(&[NotifyState::Watchdog]);
                    match bus.recv(left.min(WAIT_MAX).min(all)) {
                        Ok(Some(Event::Frame(f, _))) if expect.matches(&f) => {
                            tracing::info!(
                                "joint {}: {device}: {} after {:.3} s",
                                j.name,
                                expect.what,
                                now().saturating_duration_since(t0).as_secs_f64()
                            );
                            break;
                        }
                        Ok(Some(Event::Frame(f, _))) if f.id == expect.msg.id => {
                            last = expect.instead(&f).or(last);
                        }
                        Ok(_) => {}
                        Err(e) if e.kind() == ErrorKind::Retry => {}
                        Err(e) => return Err(bus_error(e)),
                    }
                }
            }
            if d.commands.tare.is_empty() {
                continue;
            }
            if await_tare_force(bus, j, &mut sync, requests, notifier, bound, now)?
                == Begun::Stopped
            {
                return Ok(Begun::Stopped);
            }
            for t in &d.commands.tare {
                tracing::info!("joint {}: {device} tare: {t}", j.name);
                bus.send(&t.frame).map_err(bus_error)?;
            }
        }
    }
    Ok(Begun::Started)
}

/// Awaits, within [`TARE_WAIT`], a force sample of joint `j`'s sensor
/// received from now on (asking for one with the sensor's `each_cycle`
/// frames once, if it has any, and `sync`, if given), its status without a
/// fault bit
/// (`sensor.status_fault`), that [`tare_force`] allows; the refusal, naming
/// the joint and the last force seen, if none comes.
fn await_tare_force<B: Bus>(
    bus: &mut B,
    j: &Joint,
    sync: &mut Option<SyncProducer>,
    requests: &Requests,
    notifier: &mut impl Notifier,
    bound: &StartBound,
    now: &dyn Fn() -> Instant,
) -> Result<Begun, ServiceError> {
    let bus_error = |error| ServiceError::StartupBus {
        joint: j.name.clone(),
        error,
    };
    let max_nm = j.safety.tare_force_max;
    let status = format!(
        "starting: joint {}: tare: awaiting a force sample within {max_nm} Nm",
        j.name
    );
    notifier.notify(&[NotifyState::Status(&status)]);
    // What the socket holds from before is not fresh: dropped, at most
    // a receive queue's worth, so that a streaming sensor cannot hold the
    // start here.
    for _ in 0..STALE_FRAMES_MAX {
        match bus.recv(Duration::ZERO) {
            Ok(Some(_)) => {}
            Ok(None) => break,
            Err(e) if e.kind() == ErrorKind::Retry => break,
            Err(e) => return Err(bus_error(e)),
        }
    }
    let t0 = now();
    let mut asm = ForceAssembler::default();
    let mut last: Option<f64> = None;
    let mut asked: Option<Instant> = None;
    loop {
        if requests.stop.load(Ordering::Acquire) {
            return Ok(Begun::Stopped);
        }
        let all = bound.left(now(), &status)?;
        let left = TARE_WAIT.saturating_sub(now().saturating_duration_since(t0));
        if left.is_zero() {
            return Err(ServiceError::StartTare {
                joint: j.name.clone(),
                why: tare_force(last, max_nm)
                    .err()
                    .unwrap_or(TareRefused::ForceStale),
            });
        }
        if asked.is_none_or(|t| now().saturating_duration_since(t) >= TARE_ASK_EVERY) {
            if asked.is_none() {
                for c in &j.sensor_device.commands.each_cycle {
                    bus.send(&c.frame).map_err(bus_error)?;
                }
            }
            if let Some(s) = sync {
                bus.send(&s.frame()).map_err(bus_error)?;
            }
            asked = Some(now());
        }
        notifier.notify(&[NotifyState::Watchdog]);
        match bus.recv(left.min(TARE_ASK_EVERY).min(all)) {
            Ok(Some(Event::Frame(f, _))) if j.layouts.force.ids().any(|id| id == f.id) => {
                // A frame that does not decode is no sample: the wait goes
                // on, and its bound decides.
                if let Ok(Some(s)) = asm.feed(&j.layouts.force, &f) {
                    // A sample whose status the sensor calls a fault
                    // (saturation) does not say the force: no sample.
                    if let Some(p) = j.safety.sensor_status.problem(s.status, true) {
                        tracing::debug!("joint {}: tare waits: sensor status {p:?}", j.name);
                        last = None;
                        continue;
                    }
                    last = Some(s.force_nm);
                    match tare_force(last, max_nm) {
                        Ok(()) => {
                            tracing::info!(
                                "joint {}: tare under {} Nm (within {max_nm} Nm)",
                                j.name,
                                s.force_nm
                            );
                            return Ok(Begun::Started);
                        }
                        Err(why) => tracing::debug!("joint {}: tare waits: {why}", j.name),
                    }
                }
            }
            Ok(_) => {}
            Err(e) if e.kind() == ErrorKind::Retry => {}
            Err(e) => return Err(bus_error(e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_start_bound_runs_out_at_virtual_time() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let Ok(config) = crate::config::load_daemon(&root.join("config/vcan.toml")) else {
            panic!("config/vcan.toml");
        };
        let t0 = Instant::now();
        let bound = StartBound::new(&config, t0);
        assert!(bound.within >= START_MARGIN);
        assert!(bound.left(t0, "x").is_ok());
        let late = t0 + bound.within;
        let e = bound.left(late, "joint j: at_start[0]").err();
        assert!(
            matches!(&e, Some(ServiceError::StartTimeout { doing, .. }) if doing == "joint j: at_start[0]"),
            "{e:?}"
        );
    }

    /// A CiA 402 drive (node 5) that boots, then answers the first SDO
    /// upload as segmented and every segment request with an empty
    /// segment (n = 7, c = 0: no data, never the last), each restarting
    /// the reply timer (issue 21, item 5).
    struct EmptySegments {
        booted: bool,
        replies: std::collections::VecDeque<crate::wire::Frame>,
    }

    impl Bus for EmptySegments {
        fn send(&mut self, f: &crate::wire::Frame) -> Result<(), BusError> {
            use crate::wire::{Frame, FrameId};
            let p = f.payload();
            if f.id != FrameId::standard(0x605) || p.len() != 8 {
                return Ok(());
            }
            let reply = match p[0] >> 5 {
                // Upload initiated: segmented, 4 bytes indicated.
                2 => [0x41, p[1], p[2], p[3], 4, 0, 0, 0],
                // A segment: empty, with the request's toggle.
                3 => [(p[0] & 0x10) | (7 << 1), 0, 0, 0, 0, 0, 0, 0],
                _ => return Ok(()),
            };
            self.replies
                .push_back(Frame::fixed(FrameId::standard(0x585), reply));
            Ok(())
        }

        fn recv(&mut self, _: Duration) -> Result<Option<Event>, BusError> {
            use crate::wire::{Frame, FrameId};
            if !std::mem::replace(&mut self.booted, true) {
                return Ok(Some(Event::Frame(
                    Frame::fixed(FrameId::standard(0x705), [0]),
                    None,
                )));
            }
            Ok(self.replies.pop_front().map(|f| Event::Frame(f, None)))
        }
    }

    /// A sensor that samples on SYNC (a synchronous TPDO), in `timer`
    /// mode with `frames.sync_id`: it answers each SYNC with a force
    /// sample, and only then.
    struct OnSync {
        sync: crate::wire::FrameId,
        force: crate::wire::ForceLayout,
        replies: std::collections::VecDeque<crate::wire::Frame>,
        sent: Vec<crate::wire::Frame>,
    }

    impl Bus for OnSync {
        fn send(&mut self, f: &crate::wire::Frame) -> Result<(), BusError> {
            self.sent.push(*f);
            if f.id == self.sync {
                let sample = crate::wire::ForceSample {
                    force_nm: 0.0,
                    status: 0,
                    counter: Some(0),
                };
                if let Ok((a, b)) = self.force.encode(&sample) {
                    self.replies.extend(std::iter::once(a).chain(b));
                }
            }
            Ok(())
        }

        fn recv(&mut self, _: Duration) -> Result<Option<Event>, BusError> {
            Ok(self.replies.pop_front().map(|f| Event::Frame(f, None)))
        }
    }

    /// Review: config/tbacd.toml (`timer`, `sync_id`) with a sensor tare
    /// and a sensor that samples on SYNC, unloaded: the start's tare gets
    /// its fresh sample (the wait sends SYNC, as the loop will) and the
    /// start finishes; it is not refused for a sample nothing asked for.
    #[test]
    fn a_start_tare_of_a_sensor_sampling_on_sync_gets_its_sample() {
        struct Quiet;
        impl Notifier for Quiet {
            fn notify(&mut self, _: &[NotifyState<'_>]) {}
        }
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let text = std::fs::read_to_string(root.join("config/tbacd.toml")).unwrap_or_default()
            + "\n[[sensor.commands.tare]]\nid = 0x300\ndata = [4]\n";
        let config = crate::config::RawDaemon::parse(&text)
            .ok()
            .and_then(|r| r.validate(root).ok())
            .unwrap_or_else(|| panic!("config/tbacd.toml with a tare"));
        let j = &config.joints[0];
        let Some(sync) = j.layouts.sync else {
            panic!("config/tbacd.toml has a sync_id");
        };
        let mut bus = OnSync {
            sync,
            force: j.layouts.force,
            replies: Default::default(),
            sent: Vec::new(),
        };
        let clock = std::cell::Cell::new(Instant::now());
        let now = || {
            clock.set(clock.get() + Duration::from_millis(1));
            clock.get()
        };
        let r = start(&mut bus, &config, &Requests::default(), &mut Quiet, &now);
        assert!(matches!(r, Ok(Begun::Started)), "{r:?}");
        assert!(
            bus.sent
                .iter()
                .any(|f| f.id.id == 0x300 && f.payload() == [4]),
            "no tare"
        );
    }

    /// Whatever the drive keeps answering, the whole start-up ends within
    /// its bound (at virtual time: each look at the clock advances it by
    /// 1 ms), with an error, and the devices are stood down.
    #[test]
    fn a_drive_that_keeps_answering_cannot_hold_the_start_past_its_bound() {
        struct Quiet;
        impl Notifier for Quiet {
            fn notify(&mut self, _: &[NotifyState<'_>]) {}
        }
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let Ok(config) = crate::config::load_daemon(&root.join("config/cia402.toml")) else {
            panic!("config/cia402.toml");
        };
        let t0 = Instant::now();
        let clock = std::cell::Cell::new(t0);
        let now = || {
            clock.set(clock.get() + Duration::from_millis(1));
            clock.get()
        };
        let mut bus = EmptySegments {
            booted: false,
            replies: Default::default(),
        };
        let bound = StartBound::new(&config, t0);
        let r = start(&mut bus, &config, &Requests::default(), &mut Quiet, &now);
        assert!(
            matches!(
                r,
                Err(ServiceError::StartTimeout { .. } | ServiceError::Startup { .. })
            ),
            "{r:?}"
        );
        let took = clock.get().saturating_duration_since(t0);
        assert!(
            took <= bound.within + Duration::from_millis(100),
            "{took:?} > {:?}",
            bound.within
        );
    }
}
