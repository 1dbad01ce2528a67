//! The three set-valued building blocks of the paper, as the single-valued
//! functions (4), (5) and (54) that implicit Euler turns them into. Written
//! with comparisons rather than `f64::clamp`, which panics on a bad
//! interval: nothing that uses them may panic.

/// proj onto [lo, hi] (4), for lo ≤ hi.
pub fn proj(x: f64, lo: f64, hi: f64) -> f64 {
    if x > hi {
        hi
    } else if x < lo {
        lo
    } else {
        x
    }
}

/// proj onto co{0, end}, the segment from 0 to `end` (54).
pub fn proj_towards_zero(x: f64, end: f64) -> f64 {
    if end >= 0.0 {
        proj(x, 0.0, end)
    } else {
        proj(x, end, 0.0)
    }
}

/// dzn over [−w, w] (5), for w ≥ 0; the identity when w = 0.
pub fn dzn(x: f64, w: f64) -> f64 {
    if x > w {
        x - w
    } else if x < -w {
        x + w
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn helpers() {
        assert_eq!(proj(2.0, -1.0, 1.0), 1.0);
        assert_eq!(proj(-2.0, -1.0, 1.0), -1.0);
        assert_eq!(proj(0.5, -1.0, 1.0), 0.5);
        assert_eq!(dzn(2.0, 0.5), 1.5);
        assert_eq!(dzn(-2.0, 0.5), -1.5);
        assert_eq!(dzn(0.3, 0.5), 0.0);
        assert_eq!(dzn(1e-300, 0.0), 1e-300);
        assert_eq!(dzn(0.0, 0.0), 0.0);
        assert_eq!(proj_towards_zero(2.0, 1.0), 1.0);
        assert_eq!(proj_towards_zero(-2.0, 1.0), 0.0);
        assert_eq!(proj_towards_zero(0.5, -1.0), 0.0);
        assert_eq!(proj_towards_zero(-0.5, -1.0), -0.5);
    }
}
