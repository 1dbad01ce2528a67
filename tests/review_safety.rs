//! Review of the monitor, the joint cycle and the run loop: each test a
//! scenario a fresh review found, the safe behaviour asserted.

// Helpers outside #[test] functions unwrap and panic too: that fails the test.
#![allow(clippy::unwrap_used, clippy::panic)]

use std::path::Path;
use tbac::config::{DaemonConfig, RawDaemon};
use tbac::daemon::JointLoop;
use tbac::wire::{DaemonState, EncoderSample, ForceSample};

const T: f64 = 0.001;

/// config/vcan.toml with `edit` applied to its text.
fn vcan(edit: impl Fn(String) -> String) -> DaemonConfig {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = edit(std::fs::read_to_string(root.join("config/vcan.toml")).unwrap());
    RawDaemon::parse(&text).unwrap().validate(root).unwrap()
}

/// Feeds a force sample of `f_nm` and an encoder sample at `q_rad`, both
/// with `counter`, then runs one stepping cycle; the torque sent [Nm].
fn step(j: &mut JointLoop, q_rad: f64, f_nm: f64, counter: u64) -> f64 {
    let l = *j.layouts();
    let (force, _) = l
        .force
        .encode(&ForceSample {
            force_nm: f_nm,
            status: 0,
            counter: Some(counter),
        })
        .unwrap();
    let enc = l
        .encoder
        .encode(&EncoderSample {
            position_rad: q_rad,
            velocity_rad_s: Some(0.0),
            status: 0,
            counter: Some(counter),
        })
        .unwrap();
    j.accept(&force, None).unwrap();
    j.accept(&enc, None).unwrap();
    j.cycle(counter, None, false, None, true)
        .unwrap()
        .record
        .tau
}

#[test]
fn a_soft_start_ramps_in_after_a_reset_the_cycle_after_a_torque_fault() {
    // soft_start over 50 ms; a torque-side fault (the rate) leaves every
    // input healthy, so a reset in the next cycle is taken at once, with
    // 2 Nm on the sensor. The force must still ramp in from zero: inside
    // cPABC's dead band (0.2 Nm) for the first cycles, so zero torque.
    let cfg = vcan(|t| {
        t.replacen("torque_rate_max = 20000.0", "torque_rate_max = 1000.0", 1)
            .replacen(
                "reset_with_force = \"refuse\"",
                "reset_with_force = \"soft_start\"\nsoft_start_s = 0.05",
                1,
            )
    });
    let mut j = JointLoop::new(&cfg.joints[0], T);
    let mut k = 0u64;
    // Running long past the soft start's 50 cycles.
    while k < 200 {
        k += 1;
        step(&mut j, 0.0, 0.0, k);
    }
    assert_eq!(j.monitor().state(), DaemonState::Running);
    // A jump of 1 mrad in one period: the torque's rate latches.
    k += 1;
    step(&mut j, 0.001, 0.0, k);
    assert!(
        matches!(
            j.monitor().fault(),
            Some(tbac::safety::Fault::TorqueRate(_))
        ),
        "{:?}",
        j.monitor().fault()
    );
    // The reset at the start of the next cycle (the run loop weighs
    // resets before the joints' cycles), a 2 Nm hand on the sensor.
    j.reset().unwrap();
    let mut after = Vec::new();
    for _ in 0..5 {
        k += 1;
        after.push(step(&mut j, 0.001, 2.0, k));
    }
    assert_eq!(
        j.monitor().state(),
        DaemonState::Running,
        "{:?} {after:?}",
        j.monitor().fault()
    );
    assert!(after.iter().all(|t| t.abs() < 1e-9), "{after:?}");
}

/// config/examples/odrive.toml's joint: the ODrive's estimates asked by
/// an RTR, the Net F/T's sample (two frames) by a request; its loop.
fn odrive() -> JointLoop {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/examples");
    let text = std::fs::read_to_string(dir.join("odrive.toml")).unwrap();
    let cfg = RawDaemon::parse(&text).unwrap().validate(&dir).unwrap();
    JointLoop::new(&cfg.joints[0], cfg.period_s)
}

/// Feeds the ODrive's estimates at 0 rad (if `encoder`) and the Net F/T's
/// sample `counter` of `f_nm` (if given), answering this tick's requests.
fn answer(j: &mut JointLoop, encoder: bool, force: Option<(f64, u64)>) {
    let l = *j.layouts();
    if encoder {
        let e = l
            .encoder
            .encode(&EncoderSample {
                position_rad: 0.0,
                velocity_rad_s: Some(0.0),
                status: 0,
                counter: None,
            })
            .unwrap();
        j.accept(&e, None).unwrap();
    }
    if let Some((f_nm, counter)) = force {
        let (a, b) = l
            .force
            .encode(&ForceSample {
                force_nm: f_nm,
                status: 0,
                counter: Some(counter),
            })
            .unwrap();
        for f in [a, b.unwrap()] {
            j.accept(&f, None).unwrap();
        }
    }
}

#[test]
fn a_tare_is_weighed_by_the_newest_force_sample_not_one_before_it() {
    use tbac::safety::{Fault, StartLatch, TareRefused};
    // A joint whose devices answer requests: a tick in which only the
    // force answered is a watchdog tick, and the answer waits for the
    // cycle that steps on it. The tare (SIGUSR2, or a reset's) must not
    // be weighed by the sample before it: a hand of 5 Nm came in it.
    let mut j = odrive();
    let mut k = 0u64;
    while j.monitor().state() != DaemonState::Running {
        assert!(k < 50, "{:?}", j.monitor().fault());
        k += 1;
        j.asked();
        answer(&mut j, true, Some((0.0, k)));
        assert!(j.sampled());
        j.cycle(k, None, false, None, true).unwrap();
    }
    j.latch(Fault::Start(StartLatch::Policy));
    k += 1;
    j.asked();
    answer(&mut j, true, Some((0.0, k)));
    j.cycle(k, None, false, None, true).unwrap();
    assert_eq!(j.monitor().may_tare(), Ok(()), "faulted, torque off, 0 Nm");
    // The force answers with 5 Nm on it, the encoder is late: a tick.
    k += 1;
    j.asked();
    answer(&mut j, false, Some((5.0, k)));
    assert!(!j.sampled());
    j.cycle(k, None, false, None, false).unwrap();
    let tare = j.monitor().may_tare();
    assert!(
        matches!(
            tare,
            Err(TareRefused::ForceStale | TareRefused::ForceActing { .. })
        ),
        "{tare:?}"
    );
    assert!(j.monitor().tare_force().is_err());
}

/// A bus that plays a script: frames stamped with the kernel's time, and
/// pauses of the loop's thread (a machine holding the loop up in its
/// wait). Silent once played out (the wait is slept).
struct Script(std::collections::VecDeque<Step>);

enum Step {
    Frame(tbac::wire::Frame, std::time::SystemTime),
    Stall(std::time::Duration),
    /// Nothing queued, once.
    Gap,
}

impl tbac::bus::Bus for Script {
    fn send(&mut self, _: &tbac::wire::Frame) -> Result<(), tbac::bus::BusError> {
        Ok(())
    }

    fn recv(
        &mut self,
        timeout: std::time::Duration,
    ) -> Result<Option<tbac::bus::Event>, tbac::bus::BusError> {
        loop {
            match self.0.pop_front() {
                Some(Step::Stall(d)) => std::thread::sleep(d),
                Some(Step::Gap) => return Ok(None),
                Some(Step::Frame(f, at)) => return Ok(Some(tbac::bus::Event::Frame(f, Some(at)))),
                None => {
                    std::thread::sleep(timeout);
                    return Ok(None);
                }
            }
        }
    }
}

#[test]
fn a_frame_loop_held_up_does_not_read_a_true_motion_as_too_fast() {
    // Lock-step (frame mode), the joint moving at 0.8 rad/s, one sample a
    // millisecond by the kernel's clock. The loop is held up for 30 ms (a
    // machine's hiccup): the frames queue, and the cycle after it acts on
    // the newest (24 mrad on, 30 ms later by the kernel's clock and by its
    // counter, and by the loop's own monotonic clock too). That is
    // 0.8 rad/s: no fault. Bounded by the cycles alone (2 + 1 or 2
    // periods) it would read 6 rad/s or more, over velocity_max = 4.
    for stalled_before_force in [true, false] {
        held_up(stalled_before_force);
    }
}

/// [`a_frame_loop_held_up_does_not_read_a_true_motion_as_too_fast`], the
/// loop held up before the force sample or between it and the encoder's.
fn held_up(stalled_before_force: bool) {
    use std::time::{Duration, SystemTime};
    use tbac::daemon::run::{BusLoop, Control};
    let cfg = vcan(|t| t);
    let joint = &cfg.joints[0];
    let l = joint.layouts;
    let t0 = SystemTime::UNIX_EPOCH + Duration::from_secs(1_700_000_000);
    let mut steps = std::collections::VecDeque::new();
    let pair = |k: u64| {
        let at = t0 + Duration::from_millis(k);
        let q = 0.8e-3 * k as f64;
        let (f, _) = l
            .force
            .encode(&ForceSample {
                force_nm: 0.0,
                status: 0,
                counter: Some(k),
            })
            .unwrap();
        let e = l
            .encoder
            .encode(&EncoderSample {
                position_rad: q,
                velocity_rad_s: Some(0.8),
                status: 0,
                counter: Some(k),
            })
            .unwrap();
        [Step::Frame(f, at), Step::Frame(e, at)]
    };
    for k in 1..=300 {
        steps.extend(pair(k));
        steps.push_back(Step::Gap);
    }
    // Held up in the wait before the next frame: after it, the loop's
    // first frame is the force (a watchdog tick for the silence runs,
    // then the cycle), or, held up between the two, the encoder (the
    // cycle at once).
    let [force, encoder] = pair(301);
    if stalled_before_force {
        steps.push_back(Step::Stall(Duration::from_millis(30)));
        steps.extend([force, encoder]);
    } else {
        steps.push_back(force);
        steps.push_back(Step::Stall(Duration::from_millis(30)));
        steps.push_back(encoder);
    }
    for k in 302..=330 {
        steps.extend(pair(k));
    }
    steps.push_back(Step::Gap);
    for k in 331..=340 {
        steps.extend(pair(k));
        steps.push_back(Step::Gap);
    }
    let records = crossbeam::queue::ArrayQueue::new(1024);
    let mut run = BusLoop::new(
        Script(steps),
        vec![JointLoop::new(joint, cfg.period_s)],
        &records,
    )
    .configured(&cfg);
    let control = Control::default();
    run.run(
        &control,
        Duration::from_secs_f64(cfg.period_s),
        tbac::config::daemon::TriggerSample::Encoder,
        Some(300 + 1 + 10),
    )
    .unwrap();
    let records: Vec<_> = std::iter::from_fn(|| records.pop()).collect();
    let faults: Vec<_> = records
        .into_iter()
        .filter(|r| r.fault_code != 0)
        .map(|r| (r.cycle, r.fault_code))
        .collect();
    assert!(faults.is_empty(), "{stalled_before_force}: {faults:?}");
}

#[test]
fn a_timer_loop_held_up_in_its_wait_does_not_read_a_true_motion_as_too_fast() {
    use std::time::{Duration, SystemTime};
    use tbac::daemon::run::{BusLoop, Control};
    // Timer mode at 10 ms, a streaming joint moving at 2 rad/s. The loop
    // is held up for 100 ms after the tick's force sample came, in its
    // wait for the encoder's (not in its sleep to the tick): the frames
    // queue and the cycle acts on the newest, 0.2 rad on, 100 ms later by
    // the kernel's clock, the counter and the loop's monotonic clock. That
    // is 2 rad/s: no fault. Bounded by the ticks before the ones it then
    // skips (2 + 1 periods) it would read 6.7 rad/s, over velocity_max = 4.
    let cfg = vcan(|t| {
        t.replace("period_s = 0.001", "period_s = 0.01")
            .replacen("trigger = \"frame\"", "trigger = \"timer\"", 1)
            .replacen("sample_deadline_s = 0.0006", "sample_deadline_s = 0.006", 1)
            .replacen("deadline_misses_max = 3", "deadline_misses_max = 1000", 1)
    });
    let joint = &cfg.joints[0];
    let l = joint.layouts;
    let t0 = SystemTime::UNIX_EPOCH + Duration::from_secs(1_700_000_000);
    let pair = |k: u64| {
        let at = t0 + Duration::from_millis(10 * k);
        let (f, _) = l
            .force
            .encode(&ForceSample {
                force_nm: 0.0,
                status: 0,
                counter: Some(k),
            })
            .unwrap();
        let e = l
            .encoder
            .encode(&EncoderSample {
                position_rad: 0.02 * k as f64,
                velocity_rad_s: Some(2.0),
                status: 0,
                counter: Some(k),
            })
            .unwrap();
        [Step::Frame(f, at), Step::Frame(e, at)]
    };
    let mut steps = std::collections::VecDeque::new();
    for k in 1..=20 {
        steps.extend(pair(k));
        steps.push_back(Step::Gap);
    }
    let [force, encoder] = pair(21);
    steps.push_back(force);
    steps.push_back(Step::Stall(Duration::from_millis(100)));
    steps.push_back(encoder);
    for k in 22..=30 {
        steps.extend(pair(k));
    }
    steps.push_back(Step::Gap);
    for k in 31..=35 {
        steps.extend(pair(k));
        steps.push_back(Step::Gap);
    }
    let records = crossbeam::queue::ArrayQueue::new(1024);
    let mut run = BusLoop::new(
        Script(steps),
        vec![JointLoop::new(joint, cfg.period_s)],
        &records,
    )
    .configured(&cfg);
    let control = Control::default();
    run.run_timer(
        &control,
        Duration::from_secs_f64(cfg.period_s),
        Duration::from_millis(6),
        None,
        Some(20 + 1 + 5),
    )
    .unwrap();
    let records: Vec<_> = std::iter::from_fn(|| records.pop()).collect();
    assert!(
        records.iter().any(|r| r.state == DaemonState::Running),
        "{:?}",
        records.last()
    );
    let faults: Vec<_> = records
        .iter()
        .filter(|r| r.fault_code != 0)
        .map(|r| (r.cycle, r.fault_code))
        .collect();
    assert!(faults.is_empty(), "{faults:?}");
}

#[test]
fn a_start_is_weighed_by_the_newest_force_sample_not_one_before_it() {
    use tbac::safety::{Fault, StartLatch};
    // `reset_with_force = "refuse"` (odrive.toml's default): a start is
    // held back while a force acts. A joint whose devices answer
    // requests: after the reset, a tick in which only the force answered
    // (5 Nm: a hand) is a watchdog tick, the answer waiting for the cycle
    // that steps on it. The joint must not start on the sample before it,
    // nor step on the 5 Nm once it is seen.
    let mut j = odrive();
    let mut k = 0u64;
    while j.monitor().state() != DaemonState::Running {
        assert!(k < 50, "{:?}", j.monitor().fault());
        k += 1;
        j.asked();
        answer(&mut j, true, Some((0.0, k)));
        j.cycle(k, None, false, None, true).unwrap();
    }
    j.latch(Fault::Start(StartLatch::Policy));
    k += 1;
    j.asked();
    answer(&mut j, true, Some((0.0, k)));
    j.cycle(k, None, false, None, true).unwrap();
    j.reset().unwrap();
    // The force answers with 5 Nm on it, the encoder is late: a tick.
    k += 1;
    j.asked();
    answer(&mut j, false, Some((5.0, k)));
    assert!(!j.sampled());
    j.cycle(k, None, false, None, false).unwrap();
    assert_eq!(j.monitor().state(), DaemonState::Starting);
    // The encoder's answer comes: the cycle steps on the 5 Nm (it sent
    // 7.5 Nm, enabled, under the hand).
    answer(&mut j, true, None);
    assert!(j.sampled());
    let out = j.cycle(k, None, false, None, true).unwrap();
    assert_eq!(j.monitor().state(), DaemonState::Starting);
    assert_eq!(out.record.tau, 0.0);
}
