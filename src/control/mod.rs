//! The torque-bounded admittance controllers of Kikuuwe's paper as pure
//! discrete-time steps: the baseline cO and the proposed cP family.
//!
//! This module does no I/O, reads no clock, allocates nothing and cannot
//! panic. A step is a function of the validated [`Gains`], the previous
//! [`State`] and one [`Input`] sample; it returns the next state and the
//! [`Diagnostics`] a tuner looks at. Time enters only as the period T inside
//! the gains: the caller decides when a step happens.
//!
//! Equation numbers refer to the paper (R. Kikuuwe, "Torque-Bounded
//! Admittance Control Realized by a Set-Valued Algebraic Feedback", IEEE
//! T-RO). Every member of the family shares the pre-saturation proxy update
//! (37a–b) and the PID history term (37c); they differ in the three places
//! the modifications touch, which [`Variant`] names.

mod gains;
mod variant;

pub use gains::{GainError, GainParams, Gains};
pub use variant::{UnknownVariant, Variant};

use crate::math::{dzn, proj, proj_towards_zero};

/// The controller's memory between two steps. All fields are finite: the
/// constructors refuse anything else and [`State::step`] never commits a
/// non-finite value.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct State {
    q_x: f64,
    u_x: f64,
    a: f64,
    q_s_prev: f64,
}

/// One sample of the controller's inputs at step k.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Input {
    /// q_s(k), the measured joint position [rad].
    pub q_s: f64,
    /// f(k), the force measured by the force sensor [Nm].
    pub f: f64,
    /// f_d(k), the force command [Nm].
    pub f_d: f64,
}

/// What one step produced, for the drive and for a tuner.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Diagnostics {
    /// τ(k), the torque command [Nm]; always inside 𝓕.
    pub tau: f64,
    /// τ*(k), the torque before projection onto 𝓕 [Nm].
    pub tau_star: f64,
    /// Whether τ* was outside 𝓕, so τ was clipped to a bound.
    pub saturated: bool,
    /// q_x(k), the proxy position [rad].
    pub q_x: f64,
    /// u_x(k), the proxy velocity [rad/s].
    pub u_x: f64,
    /// a(k), the integral of q_x − q_s [rad s].
    pub a: f64,
}

/// Why a step was refused. The state is untouched in every case.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum StepError {
    /// An input was NaN or infinite.
    #[error("input {name} = {value} is not finite")]
    NonFiniteInput {
        /// `q_s`, `f` or `f_d`.
        name: &'static str,
        /// The value given.
        value: f64,
    },
    /// The inputs are finite but so large for these gains that the result
    /// overflowed.
    #[error(
        "the step overflowed: inputs too large for these gains (q_s = {q_s} rad, f = {f} Nm, f_d = {f_d} Nm)"
    )]
    Overflow {
        /// q_s(k) [rad].
        q_s: f64,
        /// f(k) [Nm].
        f: f64,
        /// f_d(k) [Nm].
        f_d: f64,
    },
}

impl Input {
    /// The error naming the first non-finite field. Kept out of line: the
    /// step's hot path only tests that all three are finite.
    #[cold]
    fn non_finite(self) -> StepError {
        let (name, value) = [("q_s", self.q_s), ("f", self.f), ("f_d", self.f_d)]
            .into_iter()
            .find(|(_, v)| !v.is_finite())
            .unwrap_or(("q_s", self.q_s));
        StepError::NonFiniteInput { name, value }
    }
}

impl State {
    /// The state at rest at `q_s` [rad]: q_x = q_s, u_x = 0, a = 0 and the
    /// previous measurement q_s. Starting here gives τ* = 0 for a robot at
    /// rest with no force, so the controller starts bumplessly. `None` when
    /// `q_s` is not finite.
    pub fn at_rest(q_s: f64) -> Option<State> {
        State::from_parts(q_s, 0.0, 0.0, q_s)
    }

    /// A state from its parts: q_x [rad], u_x [rad/s], a [rad s] and the
    /// previous measured position q_s(k−1) [rad]. `None` unless all finite.
    pub fn from_parts(q_x: f64, u_x: f64, a: f64, q_s_prev: f64) -> Option<State> {
        let s = State {
            q_x,
            u_x,
            a,
            q_s_prev,
        };
        s.is_finite().then_some(s)
    }

    /// q_x, the proxy position [rad].
    pub fn q_x(&self) -> f64 {
        self.q_x
    }

    /// u_x, the proxy velocity [rad/s].
    pub fn u_x(&self) -> f64 {
        self.u_x
    }

    /// a, the integral of q_x − q_s [rad s].
    pub fn a(&self) -> f64 {
        self.a
    }

    /// q_s of the previous step [rad].
    pub fn q_s_prev(&self) -> f64 {
        self.q_s_prev
    }

    /// The state to take step `input` from when the gains change from
    /// `from` to `to` at this step, so that the step's τ* under `to` is the
    /// one `from` would give: bumpless retuning. τ* is affine in the
    /// integral a (slope L) and in the proxy q_x (slope K + L T, the
    /// feed-forward and the proxy's velocity do not depend on it), so one
    /// of them is re-seated: a when `to` has an integral (L > 0), else q_x
    /// when it has a spring (K > 0, the proxy's rest point moves by the
    /// spring's share of the change). A pure damper (K = L = 0) has no
    /// static torque to carry over: the state is kept. So is `self` when
    /// either step would fail or the re-seated state would not be finite.
    /// The torque of the step is then τ* projected onto `to`'s 𝓕.
    pub fn reseated(self, from: &Gains, to: &Gains, input: Input) -> State {
        let (Ok((_, old)), Ok((_, new))) = (self.step(from, input), self.step(to, input)) else {
            return self;
        };
        let gap = old.tau_star - new.tau_star;
        let spring = to.k_hat - to.kd_over_t;
        let seated = if to.ki > 0.0 {
            State {
                a: self.a + gap / to.ki,
                ..self
            }
        } else if spring > 0.0 {
            State {
                q_x: self.q_x + gap / spring,
                ..self
            }
        } else {
            self
        };
        if seated.is_finite() { seated } else { self }
    }

    fn is_finite(&self) -> bool {
        self.q_x.is_finite()
            && self.u_x.is_finite()
            && self.a.is_finite()
            && self.q_s_prev.is_finite()
    }

    /// One control step k of `gains.variant()`: from the state at k−1 and
    /// the inputs at k to the state at k and the torque τ(k).
    ///
    /// Refuses non-finite inputs, and any step whose result would not be
    /// finite, with an error; `self` is a copy, so a refused step leaves the
    /// caller's state as it was.
    #[inline(always)]
    pub fn step(self, gains: &Gains, input: Input) -> Result<(State, Diagnostics), StepError> {
        if !(input.q_s.is_finite() && input.f.is_finite() && input.f_d.is_finite()) {
            return Err(input.non_finite());
        }
        let g = gains;
        let Input { q_s, f, f_d } = input;
        let prev = self;

        // (37a), or (52)/(65a) with Modification A: the pre-saturation proxy
        // velocity u_x*(k). Without A the dead zone is empty (V_x = 0) and
        // is skipped.
        let u_free = g.u_keep * prev.u_x + g.u_gain * (f + f_d);
        let u_star = if g.variant.has_proxy_friction() {
            dzn(u_free, g.v_x)
        } else {
            u_free
        };
        // The feed-forward, split by where it lives in the algebraic loop.
        // In (37d) the acceleration M (q_x − q_x(k−1) − T u_x(k−1))/T² is
        // part of the loop, whose gain is then G = K̂ + M/T², leaving the
        // fixed term −M u_x(k−1)/T. Modification C (64a) takes the
        // feed-forward M (u_x* − u_x(k−1))/T from the pre-saturation velocity
        // and projects it onto 𝓕: all of it is fixed, and G = K̂.
        let ff_fixed = if g.variant.has_presaturation_feedforward() {
            proj(g.m_over_t * (u_star - prev.u_x), g.torque_min, g.torque_max)
        } else {
            -g.m_over_t * prev.u_x
        };
        // (37c)
        let phi_b = g.kd_over_t * (prev.q_x - prev.q_s_prev) - g.ki * prev.a;
        // The PID's torque if the proxy stayed where it was.
        let held = g.k_hat * (prev.q_x - q_s) - phi_b;
        // (37b, d–f) / (64a–c) with q_s* substituted: the unbounded torque
        // τ* = G (q_x* − q_s*) = held + G T u_x* + ff_fixed. For cO this is
        // (38b) evaluated on the free proxy: one expression for the family.
        let tau_star = held + g.loop_gain_t * u_star + ff_fixed;
        // (37g)
        let tau = proj(tau_star, g.torque_min, g.torque_max);
        let saturated = tau != tau_star;
        // The proxy's velocity over the step, (q_x(k) − q_x(k−1))/T. Free, it
        // is u_x*. Saturated, the algebraic loop (37h)/(64e) pins τ to the
        // bound: τ = held + G T u + ff_fixed, so the proxy moves exactly as
        // far as the bounded torque allows. cO's proxy ignores saturation:
        // it is (15a) integrated as is, and runs away.
        //
        // Kept as a branch rather than a select: the branch predicts well
        // (saturation comes in stretches), and it keeps the free step's
        // proxy update off the chain through τ*.
        let (q_x, u_x) = if saturated && g.variant.is_bounded() {
            let u = ((tau - ff_fixed) - held) * g.inv_loop_gain_t;
            // (37i), or (54)/(65i) with Modification B: saturation may only
            // take kinetic energy out of the proxy, never put it in. (Free,
            // u = u_x* and the projection does nothing.)
            let u_x = if g.variant.has_dissipative_velocity() {
                proj_towards_zero(u, u_star)
            } else {
                u
            };
            // (37h), as q_x(k) = q_x(k−1) + T u.
            (prev.q_x + g.t * u, u_x)
        } else {
            // (37b): τ* ∈ 𝓕, so q_x = q_x* and u_x = u_x*, or cO.
            (prev.q_x + g.t * u_star, u_star)
        };
        // (37j)
        let a = prev.a + g.t * (q_x - q_s);
        let next = State {
            q_x,
            u_x,
            a,
            q_s_prev: q_s,
        };

        // τ* may be ±∞ with τ still finite; only what is committed or sent
        // must be finite.
        if !(next.is_finite() && tau.is_finite()) || tau_star.is_nan() {
            return Err(StepError::Overflow { q_s, f, f_d });
        }
        let diag = Diagnostics {
            tau,
            tau_star,
            saturated,
            q_x: next.q_x,
            u_x: next.u_x,
            a: next.a,
        };
        Ok((next, diag))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper(variant: Variant) -> Gains {
        Gains::new(variant, gains::tests::paper()).unwrap()
    }

    fn input(q_s: f64, f: f64, f_d: f64) -> Input {
        Input { q_s, f, f_d }
    }

    #[test]
    fn at_rest_without_force_stays_at_rest() {
        for v in Variant::ALL {
            let g = paper(v);
            let mut s = State::at_rest(0.3).unwrap();
            for _ in 0..100 {
                let (n, d) = s.step(&g, input(0.3, 0.0, 0.0)).unwrap();
                assert_eq!(d.tau, 0.0, "{v}");
                assert!(!d.saturated);
                s = n;
            }
            assert_eq!(s, State::at_rest(0.3).unwrap(), "{v}");
        }
    }

    #[test]
    fn first_step_by_hand_cp() {
        // At rest at 0, f = 0.1 Nm: u* = T f/(Mx + Bx T), q_x* = T u*,
        // phi_b = phi_a = 0, q_s* = 0, tau* = (K^ + M/T^2) T u*.
        let g = paper(Variant::CP);
        let (s, d) = State::at_rest(0.0)
            .unwrap()
            .step(&g, input(0.0, 0.1, 0.0))
            .unwrap();
        let u = 0.001 * 0.1 / (0.2 + 0.2 * 0.001);
        let tau = (160_006.0 + 3.0e6) * 0.001 * u;
        assert!((d.tau_star - tau).abs() < 1e-9 * tau);
        assert!(!d.saturated);
        assert!((s.q_x() - 0.001 * u).abs() < 1e-18);
        assert!((s.u_x() - u).abs() < 1e-15);
        assert!((s.a() - 0.001 * 0.001 * u).abs() < 1e-21);
    }

    #[test]
    fn saturated_torque_sits_on_the_bound_and_proxy_follows() {
        // A large force on the sensor: cP saturates and keeps the proxy at
        // tau/(K^+M/T^2) from q_s*, while cO's proxy moves freely.
        let (s_cp, d_cp) = State::at_rest(0.0)
            .unwrap()
            .step(&paper(Variant::CP), input(0.0, 1000.0, 0.0))
            .unwrap();
        assert!(d_cp.saturated);
        assert_eq!(d_cp.tau, 7.5);
        let (s_co, d_co) = State::at_rest(0.0)
            .unwrap()
            .step(&paper(Variant::CO), input(0.0, 1000.0, 0.0))
            .unwrap();
        assert!(d_co.saturated);
        assert_eq!(d_co.tau, 7.5);
        assert!(s_co.q_x() > 100.0 * s_cp.q_x());
    }

    #[test]
    fn asymmetric_bounds() {
        let mut p = *paper(Variant::CP).params();
        (p.torque_min, p.torque_max) = (-1.0, 3.0);
        for v in Variant::ALL {
            let g = Gains::new(v, p).unwrap();
            let s = State::at_rest(0.0).unwrap();
            assert_eq!(s.step(&g, input(0.0, 1e3, 0.0)).unwrap().1.tau, 3.0);
            assert_eq!(s.step(&g, input(0.0, -1e3, 0.0)).unwrap().1.tau, -1.0);
        }
    }

    #[test]
    fn non_finite_inputs_are_refused() {
        let g = paper(Variant::CPABC);
        let s = State::at_rest(0.0).unwrap();
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            for (i, name) in ["q_s", "f", "f_d"].into_iter().enumerate() {
                let mut x = [0.0; 3];
                x[i] = bad;
                let err = s.step(&g, input(x[0], x[1], x[2])).unwrap_err();
                assert!(matches!(err, StepError::NonFiniteInput { name: n, .. } if n == name));
            }
        }
        assert!(State::at_rest(f64::NAN).is_none());
        assert!(State::from_parts(0.0, f64::INFINITY, 0.0, 0.0).is_none());
    }

    #[test]
    fn overflow_is_refused() {
        for v in Variant::ALL {
            let s = State::at_rest(0.0).unwrap();
            let r = s.step(&paper(v), input(1e308, 1e308, 1e308));
            assert!(matches!(r, Err(StepError::Overflow { .. })), "{v}: {r:?}");
        }
    }
}
