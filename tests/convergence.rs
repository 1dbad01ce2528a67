//! As T → 0 the discrete controller cP (37) converges to the continuous
//! controller it discretises, written as the ODE (28); implicit Euler is a
//! first-order method, so the error should shrink roughly linearly in T.
//!
//! The inputs are prescribed smooth functions of time (open loop), chosen so
//! that τ saturates at both ends of an asymmetric 𝓕 and is free in between.

// Helpers outside #[test] functions unwrap too: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

use tbac::control::{GainParams, Gains, Input, State, Variant};

const DURATION_S: f64 = 2.0;

fn params(period_s: f64) -> GainParams {
    GainParams {
        period_s,
        kp: 2000.0,
        kd: 60.0,
        ki: 500.0,
        inertia_ff: 1.0,
        proxy_inertia: 0.5,
        proxy_damping: 1.0,
        proxy_friction: 0.0,
        torque_min: -3.0,
        torque_max: 4.0,
    }
}

/// q_s(t) [rad], its first and second derivatives.
fn q_s(t: f64) -> (f64, f64, f64) {
    let w = 2.0 * std::f64::consts::PI * 0.7;
    let a = 0.05;
    (
        a * (1.0 - (w * t).cos()),
        a * w * (w * t).sin(),
        a * w * w * (w * t).cos(),
    )
}

/// (f(t), f_d(t)) [Nm]: the force that makes the free proxy follow q_s
/// exactly, plus two smooth pushes that saturate τ, one to each bound.
fn force(t: f64) -> (f64, f64) {
    let p = params(1.0);
    let (_, dq, ddq) = q_s(t);
    let bump = |t0: f64, t1: f64| {
        if t > t0 && t < t1 {
            (std::f64::consts::PI * (t - t0) / (t1 - t0)).sin().powi(2)
        } else {
            0.0
        }
    };
    let follow = p.proxy_inertia * ddq + p.proxy_damping * dq;
    (follow + 6.0 * bump(0.3, 0.8) - 6.0 * bump(1.2, 1.7), 0.0)
}

/// The right-hand side of (28) for y = (q_x, q̇_x, a).
fn ode(p: &GainParams, t: f64, y: [f64; 3]) -> [f64; 3] {
    let [q_x, v_x, a] = y;
    let (q, dq, _) = q_s(t);
    let (f, f_d) = force(t);
    let pid = p.kp * (q_x - q) + p.kd * (v_x - dq) + p.ki * a;
    let tau = (p.inertia_ff * (f + f_d - p.proxy_damping * v_x) / p.proxy_inertia + pid)
        .clamp(p.torque_min, p.torque_max);
    [v_x, (tau - pid) / p.inertia_ff, q_x - q]
}

/// q_x(t) [rad] at multiples of `every` [s], by RK4 with a step of 1 µs.
fn reference(every: f64) -> Vec<f64> {
    let p = params(1.0);
    let h = 1e-6;
    let per = (every / h).round() as usize;
    let mut y = [0.0, 0.0, 0.0];
    let mut out = vec![y[0]];
    let steps = (DURATION_S / h).round() as usize;
    for n in 0..steps {
        let t = n as f64 * h;
        let add =
            |y: [f64; 3], k: [f64; 3], c: f64| [y[0] + c * k[0], y[1] + c * k[1], y[2] + c * k[2]];
        let k1 = ode(&p, t, y);
        let k2 = ode(&p, t + h / 2.0, add(y, k1, h / 2.0));
        let k3 = ode(&p, t + h / 2.0, add(y, k2, h / 2.0));
        let k4 = ode(&p, t + h, add(y, k3, h));
        for i in 0..3 {
            y[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        if (n + 1) % per == 0 {
            out.push(y[0]);
        }
    }
    out
}

/// Largest |q_x − q_x,ref| over the run at period `t` [s], compared at
/// multiples of `every` [s]; also the fraction of saturated steps.
fn error(period_s: f64, every: f64, reference: &[f64]) -> (f64, f64) {
    let g = Gains::new(Variant::CP, params(period_s)).unwrap();
    let per = (every / period_s).round() as usize;
    let mut s = State::at_rest(q_s(0.0).0).unwrap();
    let (mut worst, mut saturated) = (0.0f64, 0usize);
    let steps = (DURATION_S / period_s).round() as usize;
    for k in 1..=steps {
        let t = k as f64 * period_s;
        let (f, f_d) = force(t);
        let (n, d) = s
            .step(
                &g,
                Input {
                    q_s: q_s(t).0,
                    f,
                    f_d,
                },
            )
            .unwrap();
        s = n;
        saturated += usize::from(d.saturated);
        if k % per == 0 {
            worst = worst.max((s.q_x() - reference[k / per]).abs());
        }
    }
    (worst, saturated as f64 / steps as f64)
}

#[test]
fn cp_converges_to_the_ode_linearly_in_t() {
    let every = 0.004;
    let reference = reference(every);
    let periods = [0.004, 0.002, 0.001, 0.0005];
    let results: Vec<(f64, f64)> = periods
        .iter()
        .map(|&t| error(t, every, &reference))
        .collect();
    for (t, (e, sat)) in periods.iter().zip(&results) {
        eprintln!(
            "T = {t} s: max |q_x - q_x,ode| = {e:.3e} rad, saturated {:.0}% of steps",
            sat * 100.0
        );
    }
    // The run mixes saturated and free motion.
    for &(_, sat) in &results {
        assert!(sat > 0.1 && sat < 0.9, "saturated fraction {sat}");
    }
    // Halving T roughly halves the error: first order.
    for w in results.windows(2) {
        let ratio = w[0].0 / w[1].0;
        assert!(
            (1.6..2.6).contains(&ratio),
            "error ratio {ratio} when halving T"
        );
    }
    assert!(results[3].0 < 1e-3, "error at T = 0.5 ms: {}", results[3].0);
}
