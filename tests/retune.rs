//! Bumpless live retuning: a joint holding a load, its gains changed while
//! it holds. The rule ([`State::reseated`]): at the step of the change
//! the integral is re-seated so that τ* is the one the old gains would
//! have given; the new gains then act from that state on. Shown here in
//! closed loop, on the controller alone and through the daemon's own
//! per-joint cycle (`JointLoop::retune`, what a SIGHUP reaches).

// Helpers outside #[test] functions unwrap too: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

use std::path::Path;
use tbac::config::daemon::Joint;
use tbac::config::load_daemon;
use tbac::control::{GainParams, Gains, Input, State};
use tbac::daemon::JointLoop;
use tbac::sim::servo::Servo;
use tbac::sim::{RawScenario, Scenario, World};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// The change's step: 1.5 s, long after the load came.
const AT: usize = 1500;

/// A load on the link the sensor does not see (gravity, a spring): −3 Nm
/// from 0.1 s on, held for 3 s.
fn loaded() -> Scenario {
    RawScenario::parse(
        "duration_s = 3.0\n[plant]\ninertia = 3.2\ndamping = 2.0\n\
         [[link_force]]\nstart_s = 0.1\nend_s = 3.0\nvalue = -3.0\nrise_s = 0.2\n",
    )
    .unwrap()
    .validate()
    .unwrap()
}

/// config/vcan.toml's joint.
fn joint() -> Joint {
    load_daemon(&Path::new(ROOT).join("config/vcan.toml"))
        .unwrap()
        .joints
        .remove(0)
}

/// Stiffer and with twice the integral: a retune a tuner might try.
fn stiffer(g: &Gains) -> Gains {
    let p = *g.params();
    Gains::new(
        g.variant(),
        GainParams {
            kp: 1.5 * p.kp,
            kd: 1.2 * p.kd,
            ki: 2.0 * p.ki,
            ..p
        },
    )
    .unwrap()
}

/// How a retune seats the state the new gains start from: the state, the
/// old and new gains and the step's input.
type Seat = fn(State, &Gains, &Gains, Input) -> State;

/// The controller alone on the plant, `retune` deciding the state the
/// new gains start from at step [`AT`]: τ of every step [Nm].
fn run(gains: &Gains, retune: Option<Seat>) -> Vec<f64> {
    let new = stiffer(gains);
    let mut world = World::new(&loaded(), gains.period_s()).unwrap();
    let mut state: Option<State> = None;
    let mut g = *gains;
    let mut taus = Vec::new();
    for k in 0..world.steps() as usize {
        let m = world.measure();
        let input = Input {
            q_s: m.q_s,
            f: m.f,
            f_d: m.f_d,
        };
        let mut s = state.unwrap_or_else(|| State::at_rest(m.q_s).unwrap());
        if k == AT
            && let Some(seat) = retune
        {
            s = seat(s, &g, &new, input);
            g = new;
        }
        let (next, d) = s.step(&g, input).unwrap();
        state = Some(next);
        taus.push(d.tau);
        world.advance(d.tau);
    }
    taus
}

/// |τ(AT) − τ(AT − 1)| [Nm].
fn jump(taus: &[f64]) -> f64 {
    (taus[AT] - taus[AT - 1]).abs()
}

#[test]
fn a_retune_under_load_moves_the_torque_no_more_than_the_step_without_it() {
    let gains = joint().gains;
    let kept = run(&gains, None);
    // Holding the load: the integral carries the static torque.
    assert!((kept[AT] - 3.0).abs() < 0.01, "{}", kept[AT]);
    let bumpless = run(&gains, Some(State::reseated));
    let naive = run(&gains, Some(|s, _, _, _| s));
    assert!(
        jump(&bumpless) <= jump(&kept) + 1e-9,
        "bumpless {} vs unchanged {}",
        jump(&bumpless),
        jump(&kept)
    );
    // Swapping the gains under the old state would kick by L' a − L a:
    // the doubled integral's share of the static torque.
    assert!(jump(&naive) > 0.3, "naive {}", jump(&naive));
    // After the change the new gains hold the load as well: no
    // transient larger than a tenth of the static torque.
    let settled = bumpless[AT..AT + 200]
        .iter()
        .map(|t| (t - kept[AT]).abs())
        .fold(0.0, f64::max);
    assert!(settled < 0.1 * kept[AT].abs(), "{settled}");
    eprintln!(
        "torque step at the change: unchanged {:.2e} Nm, bumpless {:.2e} Nm, naive {:.3} Nm",
        jump(&kept),
        jump(&bumpless),
        jump(&naive)
    );
}

#[test]
fn the_daemons_cycle_retunes_bumplessly_and_takes_only_stricter_limits() {
    let joint = joint();
    // The daemon's cycle against the simulated servo, in lock-step, the
    // retune asked for (as a SIGHUP's reaches it) before cycle AT.
    let run = |retune: bool| -> Vec<f64> {
        let mut servo = Servo::new(&loaded(), 0.001, joint.layouts).unwrap();
        let mut j = JointLoop::new(&joint, 0.001);
        let mut taus = Vec::new();
        for k in 0..servo.world().steps() {
            for f in servo.measurement().unwrap().into_iter().flatten() {
                let _ = j.accept(&f, None);
            }
            if retune && k as usize == AT {
                let mut tighter = joint.safety;
                tighter.torque_max -= 0.25;
                j.retune(stiffer(&joint.gains), tighter).unwrap();
            }
            let out = j.cycle(k, None, false, None, true).unwrap();
            taus.push(out.record.tau);
            if let Some(t) = &out.torque {
                let _ = servo.receive(t);
            }
            servo.advance();
        }
        taus
    };
    let (kept, retuned) = (run(false), run(true));
    // The daemon starts a cycle later than the controller alone (its
    // first cycle waits for fresh inputs): compare at the change itself.
    assert!((kept[AT] - 3.0).abs() < 0.01, "{}", kept[AT]);
    assert!(
        jump(&retuned) <= jump(&kept) + 1e-9,
        "retuned {} vs unchanged {}",
        jump(&retuned),
        jump(&kept)
    );
    assert_eq!(kept[..AT], retuned[..AT]);
    // Looser limits are refused by name, and nothing changes.
    let mut j = JointLoop::new(&joint, 0.001);
    let mut looser = joint.safety;
    looser.torque_max += 1.0;
    assert_eq!(
        j.retune(joint.gains, looser),
        Err("torque_max"),
        "a looser hard limit"
    );
    assert_eq!(j.monitor().limits(), &joint.safety);
}
