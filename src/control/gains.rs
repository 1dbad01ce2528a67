//! Controller parameters: the numbers a user writes, and the validated form
//! the step trusts, with every constant of the algorithm computed once.

use super::Variant;
use std::fmt;

/// The controller's parameters as written in the `[controller]` table, in SI
/// units. Field names are the configuration keys. Nothing here is checked:
/// [`Gains::new`] does that.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GainParams {
    /// T, the control period [s].
    pub period_s: f64,
    /// K, proportional gain [Nm/rad].
    pub kp: f64,
    /// B, derivative gain [Nm s/rad].
    pub kd: f64,
    /// L, integral gain [Nm/(rad s)].
    pub ki: f64,
    /// M, acceleration feed-forward inertia [kg m²]; 0 gives the paper's "o" variants.
    pub inertia_ff: f64,
    /// M_x, proxy inertia [kg m²].
    pub proxy_inertia: f64,
    /// B_x, proxy damping [Nm s/rad].
    pub proxy_damping: f64,
    /// F_x, proxy Coulomb friction [Nm]; used only by cPA and cPABC.
    pub proxy_friction: f64,
    /// Lower end of the torque set 𝓕 [Nm], ≤ 0.
    pub torque_min: f64,
    /// Upper end of the torque set 𝓕 [Nm], ≥ 0.
    pub torque_max: f64,
}

/// One broken rule: the key, the value it has, and the rule it breaks.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
#[error("{field} = {value}: {rule}")]
pub struct GainError {
    /// The configuration key at fault.
    pub field: &'static str,
    /// Its value.
    pub value: f64,
    /// The rule it breaks.
    pub rule: &'static str,
}

/// How many rules [`GainParams::violations`] checks; a fixed bound so that
/// validation, like the step, needs no allocation.
const RULES: usize = 14;

impl GainParams {
    /// Every rule these parameters break, in key order. Rules that relate
    /// several keys are checked only when each key is valid on its own, so
    /// one bad value is reported once.
    pub fn violations(&self) -> impl Iterator<Item = GainError> + use<> {
        let p = *self;
        let nonneg = |field, value: f64| {
            rule(
                value.is_finite() && value >= 0.0,
                field,
                value,
                "must be finite and >= 0",
            )
        };
        let mut rules: [Option<GainError>; RULES] = [
            rule(
                p.period_s.is_finite() && p.period_s > 0.0,
                "period_s",
                p.period_s,
                "must be finite and > 0 [s]",
            ),
            nonneg("kp", p.kp),
            nonneg("kd", p.kd),
            nonneg("ki", p.ki),
            nonneg("inertia_ff", p.inertia_ff),
            nonneg("proxy_inertia", p.proxy_inertia),
            nonneg("proxy_damping", p.proxy_damping),
            nonneg("proxy_friction", p.proxy_friction),
            rule(
                p.torque_min.is_finite() && p.torque_min <= 0.0,
                "torque_min",
                p.torque_min,
                "must be finite and <= 0 (the torque set [torque_min, torque_max] must contain 0)",
            ),
            rule(
                p.torque_max.is_finite() && p.torque_max >= 0.0,
                "torque_max",
                p.torque_max,
                "must be finite and >= 0 (the torque set [torque_min, torque_max] must contain 0)",
            ),
            None,
            None,
            None,
            None,
        ];
        if rules.iter().all(Option::is_none) {
            let d = Derived::of(&p);
            let [.., proxy, loop_gain, overflow, proxy_overflow] = &mut rules;
            *proxy = rule(
                d.proxy_den > 0.0,
                "proxy_inertia",
                p.proxy_inertia,
                "proxy_inertia + proxy_damping * period_s must be > 0 (M_x + B_x T > 0)",
            );
            *loop_gain = rule(
                d.k_hat > 0.0,
                "kp",
                p.kp,
                "kp, kd and ki must not all be 0 (K^ = K + B/T + L T must be > 0)",
            );
            *overflow = rule(
                d.k_hat.is_finite() && d.a_hat.is_finite() && d.m_over_t.is_finite(),
                "period_s",
                p.period_s,
                "too small for these gains: K^ = K + B/T + L T or K^ + M/T^2 overflows",
            );
            *proxy_overflow = rule(
                d.proxy_den <= 0.0 || (d.u_gain.is_finite() && d.v_x.is_finite()),
                "proxy_damping",
                p.proxy_damping,
                "M_x + B_x T too small: T/(M_x + B_x T) overflows",
            );
        }
        rules.into_iter().flatten()
    }
}

/// `None` when `ok`, else the error naming `field`, `value` and `rule`.
fn rule(ok: bool, field: &'static str, value: f64, rule: &'static str) -> Option<GainError> {
    (!ok).then_some(GainError { field, value, rule })
}

/// The constants of the algorithm, computed from valid parameters.
#[derive(Clone, Copy, Debug)]
struct Derived {
    proxy_den: f64,
    u_keep: f64,
    u_gain: f64,
    v_x: f64,
    k_hat: f64,
    a_hat: f64,
    m_over_t: f64,
}

impl Derived {
    fn of(p: &GainParams) -> Derived {
        let t = p.period_s;
        let proxy_den = p.proxy_inertia + p.proxy_damping * t;
        let k_hat = p.kp + p.kd / t + p.ki * t;
        Derived {
            proxy_den,
            u_keep: p.proxy_inertia / proxy_den,
            u_gain: t / proxy_den,
            v_x: t * p.proxy_friction / proxy_den,
            k_hat,
            a_hat: k_hat + p.inertia_ff / (t * t),
            m_over_t: p.inertia_ff / t,
        }
    }
}

/// Validated parameters of one variant, with the constants of its algorithm
/// precomputed. The only way to build one is [`Gains::new`], so the step can
/// trust every field: all finite, T > 0, M_x + B_x T > 0, the loop gain > 0
/// and torque_min ≤ 0 ≤ torque_max.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Gains {
    pub(super) variant: Variant,
    params: GainParams,
    /// T [s].
    pub(super) t: f64,
    /// B/T [Nm/rad] and L [Nm/(rad s)], for φ_b (37c).
    pub(super) kd_over_t: f64,
    pub(super) ki: f64,
    /// M/T [kg m²/s].
    pub(super) m_over_t: f64,
    /// (30): u_x* = u_keep · u_x(k−1) + u_gain · (f + f_d), with
    /// u_keep = M_x/(M_x + B_x T) and u_gain = T/(M_x + B_x T).
    pub(super) u_keep: f64,
    pub(super) u_gain: f64,
    /// Half-width of 𝓥_x (53) [rad/s]; 0 for variants without Modification A,
    /// which makes dzn the identity.
    pub(super) v_x: f64,
    /// The gain G of the algebraic loop: K̂ + M/T² for cO, cP, cPA and cPB
    /// (37e, 37f, 37h), K̂ for the C variants (64b, 64c, 64e) [Nm/rad].
    loop_gain: f64,
    /// G T [Nm s/rad], the torque per proxy velocity, and its inverse.
    pub(super) loop_gain_t: f64,
    pub(super) inv_loop_gain_t: f64,
    pub(super) k_hat: f64,
    /// 𝓕 = [torque_min, torque_max] [Nm].
    pub(super) torque_min: f64,
    pub(super) torque_max: f64,
}

impl Gains {
    /// Validates `params` for `variant` and precomputes the constants.
    /// Returns the first broken rule; [`GainParams::violations`] lists all.
    pub fn new(variant: Variant, params: GainParams) -> Result<Gains, GainError> {
        match params.violations().next() {
            Some(e) => Err(e),
            None => Ok(Gains::build(variant, params)),
        }
    }

    /// The same parameters for another variant. Infallible: no rule depends
    /// on the variant.
    pub fn with_variant(&self, variant: Variant) -> Gains {
        Gains::build(variant, self.params)
    }

    /// Precomputes the constants of `params`, which must be valid.
    fn build(variant: Variant, params: GainParams) -> Gains {
        let p = params;
        let d = Derived::of(&p);
        let loop_gain = if variant.has_presaturation_feedforward() {
            d.k_hat
        } else {
            d.a_hat
        };
        Gains {
            variant,
            params,
            t: p.period_s,
            kd_over_t: p.kd / p.period_s,
            ki: p.ki,
            m_over_t: d.m_over_t,
            u_keep: d.u_keep,
            u_gain: d.u_gain,
            v_x: if variant.has_proxy_friction() {
                d.v_x
            } else {
                0.0
            },
            loop_gain,
            loop_gain_t: loop_gain * p.period_s,
            inv_loop_gain_t: 1.0 / (loop_gain * p.period_s),
            k_hat: d.k_hat,
            torque_min: p.torque_min,
            torque_max: p.torque_max,
        }
    }

    /// The variant these gains run.
    pub fn variant(&self) -> Variant {
        self.variant
    }

    /// The parameters as given.
    pub fn params(&self) -> &GainParams {
        &self.params
    }

    /// T, the control period [s].
    pub fn period_s(&self) -> f64 {
        self.t
    }

    /// K̂ = K + B/T + L T [Nm/rad], the discrete PID's stiffness (29).
    pub fn k_hat(&self) -> f64 {
        self.k_hat
    }

    /// The stiffness of the algebraic loop [Nm/rad]: K̂ + M/T² (37h) or, for
    /// the C variants, K̂ (64e). τ = loop_gain · (q_x − q_s*) when saturated.
    pub fn loop_gain(&self) -> f64 {
        self.loop_gain
    }

    /// The dead-zone half-width V_x = T F_x/(M_x + B_x T) of (53) [rad/s];
    /// 0 for variants without proxy friction.
    pub fn v_x(&self) -> f64 {
        self.v_x
    }

    /// 𝓕 = [torque_min, torque_max] [Nm].
    pub fn torque_bounds(&self) -> (f64, f64) {
        (self.torque_min, self.torque_max)
    }
}

impl fmt::Display for Gains {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let p = &self.params;
        write!(
            f,
            "{} T={} s K={} Nm/rad B={} Nm s/rad L={} Nm/(rad s) M={} kg m^2 \
             Mx={} kg m^2 Bx={} Nm s/rad Fx={} Nm F=[{}, {}] Nm",
            self.variant,
            p.period_s,
            p.kp,
            p.kd,
            p.ki,
            p.inertia_ff,
            p.proxy_inertia,
            p.proxy_damping,
            p.proxy_friction,
            p.torque_min,
            p.torque_max
        )
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// The parameters of the paper's Section IV.
    pub(crate) fn paper() -> GainParams {
        GainParams {
            period_s: 0.001,
            kp: 20000.0,
            kd: 140.0,
            ki: 6000.0,
            inertia_ff: 3.0,
            proxy_inertia: 0.2,
            proxy_damping: 0.2,
            proxy_friction: 0.2,
            torque_min: -7.5,
            torque_max: 7.5,
        }
    }

    #[test]
    fn paper_constants() {
        let g = Gains::new(Variant::CP, paper()).unwrap();
        // K^ = 20000 + 140/0.001 + 6000*0.001
        assert!((g.k_hat() - 160_006.0).abs() < 1e-9);
        assert!((g.loop_gain() - (160_006.0 + 3.0e6)).abs() < 1e-6);
        assert_eq!(g.v_x(), 0.0);
        let g = Gains::new(Variant::CPABC, paper()).unwrap();
        assert!((g.loop_gain() - 160_006.0).abs() < 1e-9);
        let vx = 0.001 * 0.2 / (0.2 + 0.2 * 0.001);
        assert!((g.v_x() - vx).abs() < 1e-18);
        assert_eq!(g.with_variant(Variant::CO).variant(), Variant::CO);
    }

    fn broken(p: GainParams) -> Vec<(&'static str, String)> {
        p.violations().map(|e| (e.field, e.to_string())).collect()
    }

    #[test]
    fn each_rule_names_field_value_and_rule() {
        let mut p = paper();
        p.period_s = 0.0;
        assert_eq!(broken(p)[0].0, "period_s");
        assert!(broken(p)[0].1.contains("period_s = 0: must be"));
        let mut p = paper();
        p.kd = -1.0;
        p.torque_min = 0.5;
        p.torque_max = f64::NAN;
        let b = broken(p);
        assert_eq!(
            b.iter().map(|e| e.0).collect::<Vec<_>>(),
            ["kd", "torque_min", "torque_max"]
        );
        assert!(b[0].1.contains("kd = -1"));
        assert!(b[2].1.contains("NaN"));
        assert_eq!(Gains::new(Variant::CP, p).unwrap_err().field, "kd");
    }

    #[test]
    fn cross_rules() {
        let mut p = paper();
        p.proxy_inertia = 0.0;
        p.proxy_damping = 0.0;
        assert_eq!(broken(p).len(), 1);
        assert_eq!(broken(p)[0].0, "proxy_inertia");
        // M_x = 0 is fine with B_x > 0.
        p.proxy_damping = 1.0;
        assert!(broken(p).is_empty());

        let mut p = paper();
        (p.kp, p.kd, p.ki) = (0.0, 0.0, 0.0);
        assert_eq!(broken(p)[0].0, "kp");

        let mut p = paper();
        p.period_s = 1e-200;
        assert_eq!(broken(p)[0].0, "period_s");

        // An empty interior (F = {0}) and an asymmetric set are both allowed.
        let mut p = paper();
        (p.torque_min, p.torque_max) = (0.0, 0.0);
        assert!(broken(p).is_empty());
        (p.torque_min, p.torque_max) = (-1.0, 9.0);
        assert!(broken(p).is_empty());
    }

    #[test]
    fn infinities_are_refused() {
        for v in [f64::INFINITY, f64::NEG_INFINITY, f64::NAN] {
            let mut p = paper();
            p.inertia_ff = v;
            assert_eq!(broken(p).len(), 1, "{v}");
        }
    }
}
