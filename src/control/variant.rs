//! The controller family and the modifications each member carries.

use std::fmt;
use std::str::FromStr;

/// One member of the controller family compared in the paper.
///
/// The "o" members of the paper (`cOo`, `cPo`, `cPBo`, `cPABCo`) are not
/// separate variants: they are these with `inertia_ff = 0` (M = 0).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Variant {
    /// Conventional admittance control, the baseline: the implicit-Euler
    /// discretisation (38) of (15) with the ordinary saturated PID (49). The
    /// proxy ignores saturation, so it runs away from the robot while the
    /// torque is saturated, and the integrator keeps integrating.
    CO,
    /// The proposed controller, algorithm (37).
    CP,
    /// cP with Modification A (proxy Coulomb friction): (37a) replaced by (52).
    CPA,
    /// cP with Modification B (no saturation-induced kinetic energy): (37i)
    /// replaced by (54).
    CPB,
    /// cPB with Modification C (pre-saturation acceleration feed-forward):
    /// algorithm (65) with F_x = 0.
    CPBC,
    /// All three modifications, algorithm (65); the paper's recommendation.
    CPABC,
}

impl Variant {
    /// Every variant, in the order the paper introduces them.
    pub const ALL: [Variant; 6] = [
        Variant::CO,
        Variant::CP,
        Variant::CPA,
        Variant::CPB,
        Variant::CPBC,
        Variant::CPABC,
    ];

    /// The name used in configuration files and on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            Variant::CO => "cO",
            Variant::CP => "cP",
            Variant::CPA => "cPA",
            Variant::CPB => "cPB",
            Variant::CPBC => "cPBC",
            Variant::CPABC => "cPABC",
        }
    }

    /// Whether the proxy is kept consistent with the bounded torque (every
    /// member but the baseline cO).
    pub const fn is_bounded(self) -> bool {
        !matches!(self, Variant::CO)
    }

    /// Modification A: the proxy has Coulomb friction F_x, (52).
    pub const fn has_proxy_friction(self) -> bool {
        matches!(self, Variant::CPA | Variant::CPABC)
    }

    /// Modification B: saturation may only dissipate the proxy's velocity, (54).
    pub const fn has_dissipative_velocity(self) -> bool {
        matches!(self, Variant::CPB | Variant::CPBC | Variant::CPABC)
    }

    /// Modification C: the acceleration feed-forward uses the pre-saturation
    /// acceleration, (64).
    pub const fn has_presaturation_feedforward(self) -> bool {
        matches!(self, Variant::CPBC | Variant::CPABC)
    }
}

impl fmt::Display for Variant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A variant name that is not one of [`Variant::ALL`].
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("unknown controller variant {given:?}; valid variants are cO, cP, cPA, cPB, cPBC, cPABC")]
pub struct UnknownVariant {
    /// The name that was given.
    pub given: String,
}

impl FromStr for Variant {
    type Err = UnknownVariant;

    /// Parses a variant name, ignoring ASCII case (`cpabc` is `cPABC`).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Variant::ALL
            .into_iter()
            .find(|v| v.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| UnknownVariant {
                given: s.to_owned(),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_ignore_case() {
        for v in Variant::ALL {
            assert_eq!(v.name().parse::<Variant>(), Ok(v));
            assert_eq!(v.name().to_ascii_uppercase().parse::<Variant>(), Ok(v));
            assert_eq!(v.to_string(), v.name());
        }
    }

    #[test]
    fn unknown_name_lists_the_valid_ones() {
        let err = "cPX".parse::<Variant>().unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("\"cPX\""), "{msg}");
        for v in Variant::ALL {
            assert!(msg.contains(v.name()), "{msg}");
        }
        assert!("".parse::<Variant>().is_err());
        assert!(" cP".parse::<Variant>().is_err());
    }

    #[test]
    fn modifications_match_the_paper() {
        use Variant::*;
        let table = [
            // (variant, bounded, A, B, C)
            (CO, false, false, false, false),
            (CP, true, false, false, false),
            (CPA, true, true, false, false),
            (CPB, true, false, true, false),
            (CPBC, true, false, true, true),
            (CPABC, true, true, true, true),
        ];
        for (v, bounded, a, b, c) in table {
            assert_eq!(v.is_bounded(), bounded, "{v}");
            assert_eq!(v.has_proxy_friction(), a, "{v}");
            assert_eq!(v.has_dissipative_velocity(), b, "{v}");
            assert_eq!(v.has_presaturation_feedforward(), c, "{v}");
        }
    }
}
