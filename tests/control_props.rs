//! Property tests for the controller mathematics: the claims of the paper
//! that hold for every gain and every input, checked against references
//! written here straight from the equations, independently of `src/control`.

// Helpers outside #[test] functions unwrap too: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use tbac::control::{GainParams, Gains, Input, State, Variant};

/// Realistic gains for one joint, with the corner cases the paper allows:
/// M = 0 (the "o" variants), M_x = 0 (pure damper proxy), asymmetric 𝓕,
/// T from 0.5 to 4 ms.
fn gains_params() -> impl Strategy<Value = GainParams> {
    (
        0.0005..0.004f64,
        prop_oneof![Just(0.0), 10.0..1e5f64],
        prop_oneof![Just(0.0), 1.0..1e3f64],
        prop_oneof![Just(0.0), 10.0..1e5f64],
        prop_oneof![Just(0.0), 0.01..10.0f64],
        prop_oneof![Just(0.0), 0.01..2.0f64],
        0.01..10.0f64,
        prop_oneof![Just(0.0), 0.01..2.0f64],
        -20.0..0.0f64,
        0.0..20.0f64,
    )
        .prop_map(
            |(
                period_s,
                kp,
                kd,
                ki,
                inertia_ff,
                proxy_inertia,
                proxy_damping,
                proxy_friction,
                lo,
                hi,
            )| {
                GainParams {
                    period_s,
                    // K^ > 0 is a validation rule; keep K away from 0 when B = L = 0.
                    kp: if kd == 0.0 && ki == 0.0 {
                        kp.max(10.0)
                    } else {
                        kp
                    },
                    kd,
                    ki,
                    inertia_ff,
                    proxy_inertia,
                    proxy_damping,
                    proxy_friction,
                    torque_min: lo,
                    torque_max: hi,
                }
            },
        )
}

/// Forces for a closed-loop run: f on the sensor, f_d commanded and f_e on
/// the link, each piecewise constant, plus the plant (M_r [kg m²], B_r
/// [Nm s/rad]) and its start position [rad]. Pushes on the link saturate
/// the torque; the rest of the time the robot follows the proxy.
#[derive(Clone, Debug)]
struct Trace {
    plant: (f64, f64),
    q0: f64,
    forces: Vec<(f64, f64, f64)>,
}

fn trace() -> impl Strategy<Value = Trace> {
    (
        (0.5..5.0f64, 0.0..5.0f64),
        -3.0..3.0f64,
        prop::collection::vec(
            (
                -10.0..10.0f64,
                -3.0..3.0f64,
                -40.0..40.0f64,
                0..12u8,
                1..60usize,
            ),
            2..12,
        ),
    )
        .prop_map(|(plant, q0, segments)| {
            let (mut f, mut f_d, mut f_e) = (0.0, 0.0, 0.0);
            let mut forces = Vec::new();
            for (nf, nfd, nfe, what, len) in segments {
                match what {
                    0..=2 => f = nf,
                    3 => f_d = nfd,
                    4 | 5 => f_e = nfe,
                    _ => (f, f_e) = (0.0, 0.0),
                }
                forces.extend(std::iter::repeat_n((f, f_d, f_e), len));
            }
            Trace { plant, q0, forces }
        })
}

/// One step of the implicit-Euler discretisation of the conventional
/// controller: (38) for `v_x = 0`, and of (66) (with proxy Coulomb friction)
/// for `v_x = T F_x/(M_x + B_x T)`. Returns (τ, q_x, u_x, a).
fn conventional(p: &GainParams, v_x: f64, s: &State, i: Input) -> (f64, f64, f64, f64) {
    let t = p.period_s;
    let free =
        (p.proxy_inertia * s.u_x() + t * (i.f + i.f_d)) / (p.proxy_inertia + p.proxy_damping * t);
    let u = if free > v_x {
        free - v_x
    } else if free < -v_x {
        free + v_x
    } else {
        0.0
    };
    let q_x = s.q_x() + t * u;
    let a = s.a() + t * (q_x - i.q_s);
    let tau = p.inertia_ff * (u - s.u_x()) / t
        + p.kp * (q_x - i.q_s)
        + p.kd * (t * u - (i.q_s - s.q_s_prev())) / t
        + p.ki * a;
    (tau, q_x, u, a)
}

fn v_x(p: &GainParams) -> f64 {
    p.period_s * p.proxy_friction / (p.proxy_inertia + p.proxy_damping * p.period_s)
}

/// One step of `variant` transcribed line by line from the paper: (37),
/// with (37a) replaced by (52) for A, (37i) by (54) for B and (37d–h) by
/// (64) for C, i.e. (65); cO is (38) with τ projected as in (49). Returns
/// (τ*, τ, q_x, u_x, a).
fn literal(variant: Variant, p: &GainParams, s: &State, i: Input) -> (f64, f64, f64, f64, f64) {
    let proj = |x: f64, lo: f64, hi: f64| x.max(lo).min(hi);
    let t = p.period_s;
    let (m, mx, bx) = (p.inertia_ff, p.proxy_inertia, p.proxy_damping);
    let (f_lo, f_hi) = (p.torque_min, p.torque_max);
    let k_hat = p.kp + p.kd / t + p.ki * t;
    let (q_prev, u_prev, a_prev, qs_prev) = (s.q_x(), s.u_x(), s.a(), s.q_s_prev());
    if !variant.is_bounded() {
        let (tau_star, q_x, u_x, a) = conventional(p, 0.0, s, i);
        return (tau_star, proj(tau_star, f_lo, f_hi), q_x, u_x, a);
    }
    // (37a) / (52)
    let mut u_star = (mx * u_prev + t * (i.f + i.f_d)) / (mx + bx * t);
    if variant.has_proxy_friction() {
        let v = t * p.proxy_friction / (mx + bx * t);
        u_star -= proj(u_star, -v, v);
    }
    // (37b), (37c)
    let q_x_star = q_prev + t * u_star;
    let phi_b = p.kd * (q_prev - qs_prev) / t - p.ki * a_prev;
    // (37d–h) / (64a–e)
    let (tau_star, tau, q_x) = if variant.has_presaturation_feedforward() {
        let phi_a = proj(m * (u_star - u_prev) / t, f_lo, f_hi);
        let q_s_star = i.q_s + (phi_b - phi_a) / k_hat;
        let tau_star = k_hat * (q_x_star - q_s_star);
        let tau = proj(tau_star, f_lo, f_hi);
        (tau_star, tau, q_s_star + tau / k_hat)
    } else {
        let a_hat = k_hat + m / (t * t);
        let phi_a = m * (i.q_s - q_prev - t * u_prev) / (t * t);
        let q_s_star = i.q_s + (phi_b - phi_a) / a_hat;
        let tau_star = a_hat * (q_x_star - q_s_star);
        let tau = proj(tau_star, f_lo, f_hi);
        (tau_star, tau, q_s_star + tau / a_hat)
    };
    // (37i) / (54)
    let mut u_x = (q_x - q_prev) / t;
    if variant.has_dissipative_velocity() {
        u_x = proj(u_x, u_star.min(0.0), u_star.max(0.0));
    }
    // (37j)
    let a = a_prev + t * (q_x - i.q_s);
    (tau_star, tau, q_x, u_x, a)
}

/// The pre-saturation proxy velocity u_x* (37a / 52).
fn u_star(p: &GainParams, friction: bool, s: &State, i: Input) -> f64 {
    let (_, _, u, _) = conventional(p, if friction { v_x(p) } else { 0.0 }, s, i);
    u
}

/// |x − y| within round-off of quantities of magnitude `scale`.
fn close(x: f64, y: f64, scale: f64) -> bool {
    (x - y).abs() <= 1e-9 * (scale + x.abs() + y.abs()) + 1e-12
}

/// Round-off scale of positions [rad]: with `close`, about 1e-15 of them.
fn pos_scale(s: &State, i: Input) -> f64 {
    1e-6 * (s.q_x().abs() + i.q_s.abs() + 1.0)
}

/// Round-off scale of velocities [rad/s]: a position's round-off over T.
fn vel_scale(g: &Gains, s: &State, i: Input) -> f64 {
    pos_scale(s, i) / g.period_s()
}

/// Round-off scale of τ [Nm]: the loop gain times a position's round-off.
fn tau_scale(g: &Gains, s: &State, i: Input) -> f64 {
    (g.loop_gain() + g.k_hat()) * pos_scale(s, i)
}

/// Runs `g` in closed loop with the plant (16), M_r q̈ = τ + f + f_e − B_r q̇,
/// integrated with fine semi-implicit Euler sub-steps, and calls `check`
/// with the previous state, the input, the next state and the diagnostics.
fn run<F: FnMut(&Gains, &State, Input, &State, &tbac::control::Diagnostics)>(
    g: &Gains,
    trace: &Trace,
    mut check: F,
) {
    const SUB: u32 = 10;
    let (m_r, b_r) = trace.plant;
    let dt = g.period_s() / f64::from(SUB);
    let (mut q, mut v) = (trace.q0, 0.0);
    let mut s = State::at_rest(q).unwrap();
    for &(f, f_d, f_e) in &trace.forces {
        let i = Input { q_s: q, f, f_d };
        let (n, d) = s.step(g, i).unwrap();
        check(g, &s, i, &n, &d);
        s = n;
        for _ in 0..SUB {
            v += dt * (d.tau + f + f_e - b_r * v) / m_r;
            q += dt * v;
        }
    }
}

proptest! {
    // A fixed seed: CI runs the same cases every time, and a failure
    // reproduces on any machine.
    #![proptest_config(ProptestConfig {
        cases: 256,
        rng_seed: RngSeed::Fixed(0x7bac_2026),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    /// Every variant agrees with the paper's algorithm transcribed line by
    /// line, step after step along a closed-loop run, to round-off. (The
    /// step is written differently, so that the free proxy update stays
    /// exact and the saturated one avoids cancellation; this proves the
    /// rewriting changed nothing but rounding.)
    #[test]
    fn every_variant_is_the_papers_algorithm(p in gains_params(), tr in trace()) {
        for variant in Variant::ALL {
            let g = Gains::new(variant, p).unwrap();
            run(&g, &tr, |g, s, i, n, d| {
                let (tau_star, tau, q_x, u_x, a) = literal(variant, &p, s, i);
                let scale = tau_scale(g, s, i);
                assert!(close(d.tau_star, tau_star, scale), "{variant} tau* {} vs {tau_star}", d.tau_star);
                assert!(close(d.tau, tau, scale), "{variant} tau {} vs {tau}", d.tau);
                assert!(close(n.q_x(), q_x, pos_scale(s, i)), "{variant} q_x {} vs {q_x}", n.q_x());
                assert!(close(n.u_x(), u_x, vel_scale(g, s, i)), "{variant} u_x {} vs {u_x}", n.u_x());
                assert!(close(n.a(), a, pos_scale(s, i)), "{variant} a {} vs {a}", n.a());
            });
        }
    }

    /// Retuning at any step of a closed-loop run, to any other gains of
    /// the same period and any variant: the state re-seated by
    /// `State::reseated` gives, under the new gains, the τ* the old gains
    /// would have given (to round-off), so τ does not jump but for the new
    /// 𝓕's projection. (Not to a pure damper, K = L = 0: it has no static
    /// torque to carry the old one.)
    #[test]
    fn retuning_keeps_the_torque_of_the_step(p in gains_params(), q in gains_params(), tr in trace()) {
        let q = GainParams { period_s: p.period_s, ..q };
        prop_assume!(q.kp > 0.0 || q.ki > 0.0);
        for (from, to) in Variant::ALL.into_iter().zip(Variant::ALL.into_iter().rev()) {
            let (old, new) = (Gains::new(from, p).unwrap(), Gains::new(to, q).unwrap());
            run(&old, &tr, |g, s, i, _, d| {
                let (_, e) = s.reseated(g, &new, i).step(&new, i).unwrap();
                let scale = tau_scale(g, s, i) + tau_scale(&new, s, i);
                assert!(close(e.tau_star, d.tau_star, scale), "{from}->{to}: {} vs {}", e.tau_star, d.tau_star);
                let bounded = d.tau_star.clamp(q.torque_min, q.torque_max);
                assert!(close(e.tau, bounded, scale), "{from}->{to}: {} vs {bounded}", e.tau);
            });
        }
    }

    /// Where τ* ∈ 𝓕, cP is exactly (38) and cPA is exactly (66).
    #[test]
    fn unsaturated_cp_is_the_conventional_controller(p in gains_params(), tr in trace()) {
        for (variant, vx) in [(Variant::CP, 0.0), (Variant::CPA, v_x(&p))] {
            let g = Gains::new(variant, p).unwrap();
            run(&g, &tr, |g, s, i, n, d| {
                if !d.saturated {
                    let (tau, q_x, u_x, a) = conventional(&p, vx, s, i);
                    let scale = tau_scale(g, s, i);
                    assert!(close(d.tau, tau, scale), "{variant} tau {} vs {tau}", d.tau);
                    assert!(close(n.q_x(), q_x, pos_scale(s, i)), "{variant} q_x {} vs {q_x}", n.q_x());
                    assert!(close(n.u_x(), u_x, vel_scale(g, s, i)), "{variant} u_x {} vs {u_x}", n.u_x());
                    assert!(close(n.a(), a, pos_scale(s, i)), "{variant} a {} vs {a}", n.a());
                }
            });
        }
    }

    /// Where τ* ∈ 𝓕 and the feed-forward M (u_x* − u_x(k−1))/T of (64a) is
    /// not clipped, cPABC is exactly (66) and cPBC exactly (38): Modification
    /// C changes nothing while nothing saturates. (The paper states this for
    /// τ* ∈ 𝓕; (65d) also projects the feed-forward term on its own, so a
    /// feed-forward larger than 𝓕 is a saturation too.)
    #[test]
    fn unsaturated_cpabc_is_the_conventional_controller_with_friction(
        p in gains_params(), tr in trace()
    ) {
        for (variant, vx) in [(Variant::CPABC, v_x(&p)), (Variant::CPBC, 0.0)] {
            let g = Gains::new(variant, p).unwrap();
            run(&g, &tr, |g, s, i, n, d| {
                let ff = p.inertia_ff * (u_star(&p, vx > 0.0, s, i) - s.u_x()) / p.period_s;
                if !d.saturated && ff >= p.torque_min && ff <= p.torque_max {
                    let (tau, q_x, u_x, a) = conventional(&p, vx, s, i);
                    let scale = tau_scale(g, s, i);
                    assert!(close(d.tau, tau, scale), "{variant} tau {} vs {tau}", d.tau);
                    assert!(close(n.q_x(), q_x, pos_scale(s, i)));
                    assert!(close(n.u_x(), u_x, vel_scale(g, s, i)));
                    assert!(close(n.a(), a, pos_scale(s, i)));
                }
            });
        }
    }

    /// cO is (38) with τ projected onto 𝓕: its proxy never sees saturation.
    #[test]
    fn co_is_the_saturated_conventional_controller(p in gains_params(), tr in trace()) {
        let g = Gains::new(Variant::CO, p).unwrap();
        run(&g, &tr, |g, s, i, n, d| {
            let (tau, q_x, u_x, a) = conventional(&p, 0.0, s, i);
            let clipped = tau.clamp(p.torque_min, p.torque_max);
            assert!(close(d.tau_star, tau, tau_scale(g, s, i)));
            assert!(close(d.tau, clipped, tau_scale(g, s, i)));
            assert!(close(n.q_x(), q_x, pos_scale(s, i)));
            assert!(close(n.u_x(), u_x, vel_scale(g, s, i)));
            assert!(close(n.a(), a, pos_scale(s, i)));
        });
    }

    /// τ ∈ 𝓕 always; when saturated, τ sits on the bound τ* crossed and the
    /// algebraic loop holds: τ = (K̂ + M/T²)(q_x − q_s*) for cP, cPA, cPB
    /// and τ = K̂ (q_x − q_s*) for the C variants.
    #[test]
    fn torque_is_bounded_and_the_loop_holds(p in gains_params(), tr in trace()) {
        for variant in Variant::ALL {
            let g = Gains::new(variant, p).unwrap();
            run(&g, &tr, |g, s, i, n, d| {
                assert!(d.tau >= p.torque_min && d.tau <= p.torque_max, "{variant} {}", d.tau);
                assert_eq!(d.saturated, d.tau_star < p.torque_min || d.tau_star > p.torque_max);
                if d.saturated {
                    let bound = if d.tau_star > p.torque_max { p.torque_max } else { p.torque_min };
                    assert_eq!(d.tau, bound);
                }
                if !variant.is_bounded() || !d.saturated {
                    return;
                }
                let t = p.period_s;
                let k_hat = p.kp + p.kd / t + p.ki * t;
                let phi_b = p.kd * (s.q_x() - s.q_s_prev()) / t - p.ki * s.a();
                let (phi_a, loop_gain) = if variant.has_presaturation_feedforward() {
                    let u = u_star(&p, variant.has_proxy_friction(), s, i);
                    let ff = p.inertia_ff * (u - s.u_x()) / t;
                    (ff.clamp(p.torque_min, p.torque_max), k_hat)
                } else {
                    (p.inertia_ff * (i.q_s - s.q_x() - t * s.u_x()) / (t * t), k_hat + p.inertia_ff / (t * t))
                };
                let q_s_star = i.q_s + (phi_b - phi_a) / loop_gain;
                let loop_tau = loop_gain * (n.q_x() - q_s_star);
                assert!(close(d.tau, loop_tau, tau_scale(g, s, i)), "{variant} {} vs {loop_tau}", d.tau);
            });
        }
    }

    /// Modification B: saturation only takes kinetic energy from the proxy:
    /// u_x(k) ∈ co{0, u_x*(k)}.
    #[test]
    fn b_variants_only_dissipate(p in gains_params(), tr in trace()) {
        for variant in [Variant::CPB, Variant::CPBC, Variant::CPABC] {
            let g = Gains::new(variant, p).unwrap();
            run(&g, &tr, |_, s, i, n, _| {
                let u = u_star(&p, variant.has_proxy_friction(), s, i);
                // The reference u_x* may differ from the step's by round-off.
                let eps = 1e-12 * (1.0 + u.abs());
                assert!(
                    n.u_x() >= u.min(0.0) - eps && n.u_x() <= u.max(0.0) + eps,
                    "{variant} {} not in co(0, {u})", n.u_x()
                );
                assert!(n.u_x() == 0.0 || n.u_x().signum() == u.signum());
            });
        }
    }

    /// Modification A: a proxy at rest with |f + f_d| < F_x stays at rest
    /// (unless the saturated loop moves it along with the robot).
    #[test]
    fn a_variants_hold_a_resting_proxy(p in gains_params(), q in -3.0..3.0f64, frac in -0.99..0.99f64) {
        prop_assume!(p.proxy_friction > 0.0);
        for variant in [Variant::CPA, Variant::CPABC] {
            let g = Gains::new(variant, p).unwrap();
            let mut s = State::at_rest(q).unwrap();
            for _ in 0..200 {
                let (n, d) = s.step(&g, Input { q_s: q, f: frac * p.proxy_friction, f_d: 0.0 }).unwrap();
                assert!(!d.saturated);
                assert_eq!((n.q_x(), n.u_x()), (q, 0.0), "{variant}");
                s = n;
            }
        }
        // Without friction the same force moves the proxy.
        if frac.abs() > 0.01 {
            let g = Gains::new(Variant::CP, p).unwrap();
            let (n, _) = State::at_rest(q).unwrap().step(&g, Input { q_s: q, f: frac * p.proxy_friction, f_d: 0.0 }).unwrap();
            assert!(n.u_x() != 0.0);
        }
    }

    /// Any input, however extreme: no panic, and either a refusal or a
    /// finite state with τ ∈ 𝓕.
    #[test]
    fn extreme_inputs_never_poison_the_state(
        p in gains_params(),
        inputs in prop::collection::vec((any::<f64>(), any::<f64>(), any::<f64>()), 1..50),
    ) {
        for variant in Variant::ALL {
            let g = Gains::new(variant, p).unwrap();
            let mut s = State::at_rest(0.0).unwrap();
            for &(q_s, f, f_d) in &inputs {
                // A refusal is fine; an accepted step must be sound.
                if let Ok((n, d)) = s.step(&g, Input { q_s, f, f_d }) {
                    assert!(d.tau >= p.torque_min && d.tau <= p.torque_max);
                    assert!(n.q_x().is_finite() && n.u_x().is_finite() && n.a().is_finite());
                    assert!(!d.tau_star.is_nan());
                    s = n;
                }
            }
        }
    }
}
