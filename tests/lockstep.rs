//! The daemon's loop, unchanged, against the simulated servo and sensor
//! over the in-process bus, in lock-step: the run is the offline `tbac sim`
//! run bit for bit. The bus and the loop add nothing.

// Helpers outside #[test] functions unwrap too: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

use crossbeam::queue::ArrayQueue;
use std::path::Path;
use std::time::Duration;
use tbac::bus::{Loopback, loopback};
use tbac::config::daemon::TriggerSample;
use tbac::config::{DaemonConfig, RawDaemon, load_scenario};
use tbac::control::Variant;
use tbac::daemon::run::{BusLoop, Control, RunStats};
use tbac::daemon::{JointLoop, Record};
use tbac::sim::servo::Servo;
use tbac::sim::simulate;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// config/vcan.toml as shipped, with another variant.
fn config(variant: Variant) -> DaemonConfig {
    let text = std::fs::read_to_string(Path::new(ROOT).join("config/vcan.toml")).unwrap();
    let text = text.replacen(
        "variant = \"cPABC\"",
        &format!("variant = \"{}\"", variant.name()),
        1,
    );
    RawDaemon::parse(&text)
        .unwrap()
        .validate(Path::new(ROOT))
        .unwrap()
}

/// Runs the loop, driven by `drive`, against the lock-step servo on
/// `scenario`; returns the records, the loop's counters and the steps.
fn against_servo(
    cfg: &DaemonConfig,
    scenario: &tbac::sim::Scenario,
    drive: impl FnOnce(&mut BusLoop<'_, Loopback>, &Control, u64) -> RunStats,
) -> (Vec<Record>, RunStats, u64) {
    let joint = &cfg.joints[0];
    let (daemon_end, mut servo_end) = loopback();
    let mut servo = Servo::new(scenario, cfg.period_s, joint.layouts).unwrap();
    let steps = servo.world().steps();
    let records = ArrayQueue::new(usize::try_from(steps).unwrap() + 16);
    let control = Control::default();
    let stats = std::thread::scope(|s| {
        // The servo's end outlives the loop: the loop's last status frame
        // goes out after the servo has had its last command.
        let servo_end = &mut servo_end;
        let served =
            s.spawn(move || servo.serve_lockstep(servo_end, Duration::from_secs(5), |_| {}));
        let mut l = BusLoop::new(
            daemon_end,
            vec![JointLoop::new(joint, cfg.period_s)],
            &records,
        );
        let stats = drive(&mut l, &control, steps);
        assert_eq!(served.join().unwrap().unwrap(), steps);
        stats
    });
    let recs: Vec<Record> = std::iter::from_fn(|| records.pop()).collect();
    (recs, stats, steps)
}

fn run(exp: u32, variant: Variant) -> (Vec<Record>, Vec<tbac::sim::Sample>) {
    let cfg = config(variant);
    let scenario =
        load_scenario(&Path::new(ROOT).join(format!("config/scenarios/exp{exp}.toml"))).unwrap();
    let offline = simulate(&cfg.joints[0].gains, &scenario).unwrap();
    let (recs, stats, steps) = against_servo(&cfg, &scenario, |l, control, steps| {
        l.run(
            control,
            Duration::from_secs(5),
            TriggerSample::Encoder,
            Some(steps),
        )
        .unwrap()
    });
    assert_eq!(stats.cycles, steps + 1, "{stats:?}");
    assert_eq!(stats.silent_cycles, 0);
    (recs, offline)
}

#[test]
fn lockstep_over_the_bus_is_the_offline_run_bit_for_bit() {
    for exp in [1, 3] {
        for v in [Variant::CO, Variant::CP, Variant::CPB, Variant::CPABC] {
            let (recs, offline) = run(exp, v);
            assert_eq!(recs.len(), offline.len() + 1, "exp{exp} {v}");
            for (r, s) in recs.iter().zip(&offline) {
                let same = [
                    (r.q_s, s.measured.q_s),
                    (r.q_x, s.q_x),
                    (r.tau, s.tau),
                    (r.f, s.measured.f),
                    (r.tau_star, s.tau_star),
                ]
                .iter()
                .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "exp{exp} {v} cycle {}: {r:?} vs {s:?}", r.cycle);
                assert_eq!(r.fault_code, 0, "exp{exp} {v}: {r:?}");
            }
            // On the way out: stopped, zero torque.
            let last = recs.last().unwrap();
            assert_eq!(last.tau, 0.0);
            assert_eq!(last.state, tbac::wire::DaemonState::Stopped);
        }
    }
}

/// Timer mode: the loop's own 1 ms clock paces the run; the servo answers
/// each torque command with the next measurement at once, so every tick
/// finds its samples waiting.
#[test]
fn timer_mode_runs_end_to_end() {
    let cfg = config(Variant::CPABC);
    let text = "duration_s = 0.5\n[plant]\ninertia = 3.2\ndamping = 2.0\n\
                [[sensor_force]]\nstart_s = 0.1\nend_s = 0.4\nvalue = 0.3\n";
    let scenario = tbac::sim::RawScenario::parse(text)
        .unwrap()
        .validate()
        .unwrap();
    let offline = simulate(&cfg.joints[0].gains, &scenario).unwrap();
    let period = Duration::from_secs_f64(cfg.period_s);
    let (recs, stats, steps) = against_servo(&cfg, &scenario, |l, control, steps| {
        let stats = l
            .run_timer(control, period, period * 6 / 10, None, Some(steps))
            .unwrap();
        assert_eq!(l.timing.wakeup_ns.len(), steps, "a wake-up per tick");
        stats
    });
    assert_eq!(stats.cycles, steps + 1);
    assert!(recs.iter().all(|r| r.tau.abs() <= 8.0));
    if stats.missed_ticks == 0 && stats.silent_cycles == 0 {
        // Nothing late: the same run as offline.
        for (r, s) in recs.iter().zip(&offline) {
            assert_eq!(r.tau.to_bits(), s.tau.to_bits(), "cycle {}", r.cycle);
        }
    } else {
        eprintln!("timer mode on a busy machine: {stats:?}");
    }
}
