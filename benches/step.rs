//! Cost of one controller step, per variant, against the cO baseline.
//!
//! Each variant steps over the 2000 inputs it saw in a closed loop (a
//! 3.2 kg m² joint guided by a hand on the sensor, then pushed on the link
//! hard enough to saturate), so saturated and free steps are mixed as on a
//! robot and the state goes through exactly what it went through in the
//! loop. Two measurements of the same replay:
//!
//! - `step_latency`: each step's q_s carries a data dependency on the
//!   previous step's τ (an exact zero, τ·0, added to it), so a step cannot
//!   start before the previous torque exists. This is the daemon's case: it
//!   sends τ(k), then waits for q_s(k+1). The figure to read.
//! - `step_throughput`: the plain replay; the CPU may overlap consecutive
//!   steps wherever the state allows. This flatters the variants whose
//!   proxy does not depend on τ (cO above all) and never happens on a robot.
//!
//! The summary printed at the end gives ns per step and the ratio to cO of
//! the same run, since absolute times drift on shared machines.

// Printing the summary is what this program is for.
#![allow(clippy::print_stdout)]

mod common;

use criterion::{BenchmarkId, Criterion, Throughput};
use std::hint::black_box;

use tbac::config::parse_controller;
use tbac::control::{Gains, Input, State, Variant};

const STEPS: usize = 2000;
const MODES: [&str; 2] = ["latency", "throughput"];

fn paper() -> Gains {
    match parse_controller(include_str!("../config/paper.toml")).map(|raw| raw.validate()) {
        Ok(Ok(g)) => g,
        _ => unreachable!("config/paper.toml is valid"),
    }
}

/// The inputs `g` sees in closed loop with the plant (16), M_r = 3.2 kg m²
/// and B_r = 2 Nm s/rad: a hand on the sensor (0.3 Nm, free motion), a
/// push of 20 Nm on the link (saturation), then rest. Also the fraction of
/// saturated steps.
fn trace(g: &Gains) -> (Vec<Input>, f64) {
    let (m_r, b_r) = (3.2, 2.0);
    let (mut q, mut v) = (0.0, 0.0);
    let mut s = State::at_rest(q).unwrap_or_else(|| unreachable!());
    let mut inputs = Vec::with_capacity(STEPS);
    let mut saturated = 0;
    for k in 0..STEPS {
        let hand = std::f64::consts::PI * k.saturating_sub(100) as f64 / 600.0;
        let f = if (100..700).contains(&k) {
            0.3 * hand.sin()
        } else {
            0.0
        };
        let f_e = if (900..1300).contains(&k) { -20.0 } else { 0.0 };
        let i = Input {
            q_s: q,
            f,
            f_d: 0.0,
        };
        let Ok((n, d)) = s.step(g, i) else {
            unreachable!("the trace is finite")
        };
        s = n;
        saturated += usize::from(d.saturated);
        inputs.push(i);
        v += g.period_s() * (d.tau + f + f_e - b_r * v) / m_r;
        q += g.period_s() * v;
    }
    (inputs, saturated as f64 / STEPS as f64)
}

/// Steps `g` over `inputs`; with `serial`, each q_s waits for the previous τ.
fn replay(g: &Gains, inputs: &[Input], serial: bool) -> f64 {
    let mut s = State::at_rest(inputs[0].q_s).unwrap_or_else(|| unreachable!());
    let mut tau = 0.0;
    for &i in inputs {
        let mut i = black_box(i);
        if serial {
            // τ is finite, so τ·0 is ±0 and q_s is unchanged; the compiler
            // cannot know that, so the dependency stays.
            i.q_s += tau * 0.0;
        }
        if let Ok((n, d)) = s.step(g, i) {
            s = n;
            tau = d.tau;
        }
    }
    tau
}

fn bench(c: &mut Criterion, runs: &[(Gains, Vec<Input>, f64)]) {
    for mode in MODES {
        let mut group = c.benchmark_group(format!("step_{mode}"));
        group.throughput(Throughput::Elements(STEPS as u64));
        for (g, inputs, _) in runs {
            group.bench_with_input(
                BenchmarkId::from_parameter(g.variant()),
                inputs,
                |b, inputs| {
                    b.iter(|| replay(black_box(g), inputs, mode == "latency"));
                },
            );
        }
        group.finish();
    }
}

fn main() {
    let base = paper();
    let runs: Vec<_> = Variant::ALL
        .into_iter()
        .map(|v| {
            let g = base.with_variant(v);
            let (inputs, saturated) = trace(&g);
            (g, inputs, saturated)
        })
        .collect();
    let mut c = Criterion::default().configure_from_args();
    bench(&mut c, &runs);
    c.final_summary();

    if common::mean_ns(&format!("step_{}", MODES[0]), Variant::CO.name()).is_none() {
        return; // `--test` or a filtered run: nothing to summarise.
    }
    println!("\nstep cost over its own {STEPS}-step closed-loop trajectory, this run:");
    println!(
        "{:<8}{:>10}{:>18}{:>18}",
        "variant", "saturated", "latency ns (xcO)", "thrpt ns (xcO)"
    );
    let base: Vec<f64> = MODES
        .iter()
        .map(|m| common::mean_ns(&format!("step_{m}"), Variant::CO.name()).unwrap_or(f64::NAN))
        .collect();
    for (g, _, saturated) in &runs {
        let v = g.variant();
        let ns: Vec<f64> = MODES
            .iter()
            .map(|m| common::mean_ns(&format!("step_{m}"), v.name()).unwrap_or(f64::NAN))
            .collect();
        println!(
            "{:<8}{:>9.0}%{:>11.2} ({:.2}){:>11.2} ({:.2})",
            v.name(),
            saturated * 100.0,
            ns[0] / STEPS as f64,
            ns[0] / base[0],
            ns[1] / STEPS as f64,
            ns[1] / base[1],
        );
    }
}
