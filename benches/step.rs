//! Cost of one controller step, per variant, against the cO baseline.
//!
//! Every variant steps over the same 2000-sample input trace, recorded from a
//! closed loop (a 3.2 kg m² joint pushed on the sensor, then on the link)
//! so that saturated and free steps are mixed as on a robot. Criterion
//! measures each; the summary printed at the end gives ns per step and the
//! ratio to cO from this same run, since absolute times drift on shared
//! machines.

use criterion::{BenchmarkId, Criterion, Throughput};
use std::hint::black_box;
use std::path::PathBuf;
use tbac::config::parse_controller;
use tbac::control::{Gains, Input, State, Variant};

const GROUP: &str = "step";

fn paper() -> Gains {
    parse_controller(include_str!("../config/paper.toml"))
        .and_then(|raw| Ok(raw.validate()))
        .ok()
        .and_then(Result::ok)
        .unwrap_or_else(|| unreachable!("config/paper.toml is valid"))
}

/// Inputs recorded from cP in closed loop with the plant (16): a push on
/// the sensor (free motion), a push on the link (saturation), rest.
fn trace(g: &Gains) -> (Vec<Input>, f64) {
    let (m_r, b_r) = (3.2, 2.0);
    let (mut q, mut v) = (0.0, 0.0);
    let mut s = State::at_rest(q).unwrap_or_else(|| unreachable!());
    let mut inputs = Vec::with_capacity(2000);
    let mut saturated = 0;
    for k in 0..2000 {
        let f = if (100..600).contains(&k) { 2.0 } else { 0.0 };
        let f_e = if (900..1400).contains(&k) { -20.0 } else { 0.0 };
        let i = Input { q_s: q, f, f_d: 0.0 };
        let Ok((n, d)) = s.step(g, i) else { unreachable!("the trace is finite") };
        s = n;
        saturated += usize::from(d.saturated);
        inputs.push(i);
        v += g.period_s() * (d.tau + f + f_e - b_r * v) / m_r;
        q += g.period_s() * v;
    }
    let fraction = saturated as f64 / inputs.len() as f64;
    (inputs, fraction)
}

fn run_trace(g: &Gains, inputs: &[Input]) -> f64 {
    let mut s = State::at_rest(inputs[0].q_s).unwrap_or_else(|| unreachable!());
    let mut sum = 0.0;
    for &i in inputs {
        if let Ok((n, d)) = s.step(g, black_box(i)) {
            s = n;
            sum += d.tau;
        }
    }
    sum
}

fn bench(c: &mut Criterion, base: &Gains, inputs: &[Input]) {
    let mut group = c.benchmark_group(GROUP);
    group.throughput(Throughput::Elements(inputs.len() as u64));
    for v in Variant::ALL {
        let g = base.with_variant(v);
        group.bench_with_input(BenchmarkId::from_parameter(v), inputs, |b, inputs| {
            b.iter(|| run_trace(black_box(&g), inputs));
        });
    }
    group.finish();
}

/// Mean time of one iteration [ns] from criterion's saved estimates.
fn mean_ns(variant: Variant) -> Option<f64> {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target"));
    let path = target
        .join("criterion")
        .join(GROUP)
        .join(variant.name())
        .join("new/estimates.json");
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(path).ok()?).ok()?;
    json["mean"]["point_estimate"].as_f64()
}

fn main() {
    let base = paper();
    let (inputs, saturated) = trace(&base);
    let mut c = Criterion::default().configure_from_args();
    bench(&mut c, &base, &inputs);
    c.final_summary();

    let Some(baseline) = mean_ns(Variant::CO) else {
        return; // `--test` or a filtered run: nothing to summarise.
    };
    let n = inputs.len() as f64;
    println!(
        "\nstep cost on a {}-sample trace, {:.0}% of steps saturated (cP), this run:",
        inputs.len(),
        saturated * 100.0
    );
    println!("{:<7} {:>10} {:>8}", "variant", "ns/step", "vs cO");
    for v in Variant::ALL {
        if let Some(ns) = mean_ns(v) {
            println!("{:<7} {:>10.2} {:>7.2}x", v.name(), ns / n, ns / baseline);
        }
    }
}
