//! Numbers that sum up a closed-loop run the way the paper's figures are
//! read: does the proxy leave the robot, does the robot snap back after a
//! push on the link, does it come to rest, what force does it settle at.

use super::{Sample, Scenario};

/// How far a run is followed after a link event ends [s].
pub const SNAP_WINDOW_S: f64 = 2.0;
/// Position band for "at rest" [rad].
pub const SETTLE_TOL_RAD: f64 = 1e-3;
/// The largest RMS of the torque and of the measured force about their
/// means over the last half second "at rest" may have [Nm]: ten times the
/// shipped scenarios' sensor noise (σ = 0.01 Nm; the torque that follows
/// it, under 0.02 Nm), so that noise is rest and a contact that still
/// bounces or swings is not.
pub const SETTLE_TOL_NM: f64 = 0.1;

/// Whether and when a run came to rest after its last event.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Settle {
    /// The position stays in its band from this long after the last
    /// event on [s], and the torque and force do not swing.
    At(f64),
    /// The position still moves at the end of the run.
    Moving,
    /// The position rests, but the torque or the force still swings: an
    /// RMS over [`SETTLE_TOL_NM`] in the last half second (a contact
    /// bouncing or chattering).
    Oscillating,
}

impl std::fmt::Display for Settle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Settle::At(s) => write!(f, "{s:.3}"),
            Settle::Moving => f.write_str("moving"),
            Settle::Oscillating => f.write_str("swinging"),
        }
    }
}
/// Length of the tail over which the final force band is taken [s].
pub const FINAL_WINDOW_S: f64 = 1.0;

/// The motion after one link event (`link_force` or `link_hold`) ends.
#[derive(Clone, Debug, PartialEq)]
pub struct SnapBack {
    /// `link_force[i]` or `link_hold[i]`.
    pub event: String,
    /// When the event ended [s].
    pub end_s: f64,
    /// How far the robot moved back after release [rad]. After a link force:
    /// the largest reversal against the push, measured from the farthest
    /// point reached. After a hold: how far it moved towards where the proxy
    /// was at release. 0 when it did not move back at all.
    pub distance_rad: f64,
}

/// A run's summary.
#[derive(Clone, Debug, PartialEq)]
pub struct Metrics {
    /// max |q_x − q_s| [rad].
    pub peak_separation_rad: f64,
    /// max |τ| [Nm].
    pub peak_torque_nm: f64,
    /// One entry per link event, in time order.
    pub snap_backs: Vec<SnapBack>,
    /// When the robot came to rest after the last event: within
    /// [`SETTLE_TOL_RAD`] of its final position, its torque and measured
    /// force not swinging ([`SETTLE_TOL_NM`]).
    pub settle: Settle,
    /// (min, max) of the measured force over the last [`FINAL_WINDOW_S`] [Nm].
    pub final_force_nm: (f64, f64),
    /// RMS of the measured force about its mean over the same window [Nm]:
    /// how much the contact force oscillates.
    pub final_force_rms_nm: f64,
    /// How often the link left the surface after touching it (true contact,
    /// not the sensor's reading): bounces.
    pub contact_losses: usize,
}

/// Sums up `run`, a simulation of `scenario`.
pub fn metrics(run: &[Sample], scenario: &Scenario) -> Metrics {
    let sc = scenario.get();
    let peak_separation_rad = run
        .iter()
        .map(|s| (s.q_x - s.measured.q_s).abs())
        .fold(0.0, f64::max);
    let peak_torque_nm = run.iter().map(|s| s.tau.abs()).fold(0.0, f64::max);

    // Link events as (label, start, end, direction of the push or None for a hold).
    let mut events: Vec<(String, f64, f64, Option<f64>)> = sc
        .link_force
        .iter()
        .enumerate()
        .map(|(i, e)| {
            (
                format!("link_force[{i}]"),
                e.start_s,
                e.end_s,
                Some(e.value.signum()),
            )
        })
        .chain(
            sc.link_hold
                .iter()
                .enumerate()
                .map(|(i, h)| (format!("link_hold[{i}]"), h.start_s, h.end_s, None)),
        )
        .collect();
    events.sort_by(|a, b| a.2.total_cmp(&b.2));
    let snap_backs = events
        .iter()
        .map(|(label, _, end, push)| {
            let next_start = events
                .iter()
                .map(|e| e.1)
                .filter(|&s| s >= *end)
                .fold(end + SNAP_WINDOW_S, f64::min);
            let after: Vec<&Sample> = run
                .iter()
                .filter(|s| s.t >= *end && s.t < next_start)
                .collect();
            let distance_rad = match (after.first(), push) {
                (None, _) => 0.0,
                // After a push: the largest reversal against the push, from
                // the farthest point the robot reached.
                (Some(_), Some(d)) => {
                    let mut farthest = f64::NEG_INFINITY;
                    after.iter().fold(0.0, |worst: f64, s| {
                        farthest = farthest.max(d * s.measured.q_s);
                        worst.max(farthest - d * s.measured.q_s)
                    })
                }
                // After a hold: how far the robot chases the proxy.
                (Some(first), None) => {
                    let q1 = first.measured.q_s;
                    let towards = (first.q_x - q1).signum();
                    after
                        .iter()
                        .map(|s| towards * (s.measured.q_s - q1))
                        .fold(0.0, f64::max)
                }
            };
            SnapBack {
                event: label.clone(),
                end_s: *end,
                distance_rad,
            }
        })
        .collect();

    let last_event_end = sc
        .sensor_force
        .iter()
        .chain(&sc.link_force)
        .chain(&sc.force_command)
        .map(|e| e.end_s)
        .chain(sc.link_hold.iter().map(|h| h.end_s))
        .fold(0.0, f64::max);
    let settle = settle(run, last_event_end);

    let t_end = run.last().map_or(0.0, |s| s.t);
    let tail: Vec<f64> = run
        .iter()
        .filter(|s| s.t >= t_end - FINAL_WINDOW_S)
        .map(|s| s.measured.f)
        .collect();
    let final_force_nm = tail
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &f| {
            (lo.min(f), hi.max(f))
        });
    let n = tail.len().max(1) as f64;
    let mean = tail.iter().sum::<f64>() / n;
    let final_force_rms_nm = (tail.iter().map(|f| (f - mean).powi(2)).sum::<f64>() / n).sqrt();
    let contact_losses = run
        .windows(2)
        .filter(|w| w[0].truth.f_contact > 0.0 && w[1].truth.f_contact == 0.0)
        .count();
    Metrics {
        peak_separation_rad,
        peak_torque_nm,
        snap_backs,
        settle,
        final_force_nm,
        final_force_rms_nm,
        contact_losses,
    }
}

/// When, after `from_s`, q_s stays within [`SETTLE_TOL_RAD`] of its final
/// value (not at rest if the last half second leaves half the band), with
/// τ and f not swinging over that half second.
fn settle(run: &[Sample], from_s: f64) -> Settle {
    let Some(last) = run.last() else {
        return Settle::Moving;
    };
    let tail: Vec<&Sample> = run.iter().filter(|s| s.t >= last.t - 0.5).collect();
    let rms = |v: &dyn Fn(&Sample) -> f64| {
        let n = tail.len().max(1) as f64;
        let mean = tail.iter().map(|s| v(s)).sum::<f64>() / n;
        (tail.iter().map(|s| (v(s) - mean).powi(2)).sum::<f64>() / n).sqrt()
    };
    let q_end = last.measured.q_s;
    let off = |s: &Sample, band: f64| (s.measured.q_s - q_end).abs() > band;
    if tail.iter().any(|s| off(s, SETTLE_TOL_RAD / 2.0)) {
        return Settle::Moving;
    }
    if rms(&|s| s.tau) > SETTLE_TOL_NM || rms(&|s| s.measured.f) > SETTLE_TOL_NM {
        return Settle::Oscillating;
    }
    let last_out = run
        .iter()
        .rev()
        .find(|s| off(s, SETTLE_TOL_RAD))
        .map_or(0.0, |s| s.t);
    Settle::At((last_out - from_s).max(0.0))
}
