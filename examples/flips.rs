use tbac::config::parse_controller;
use tbac::control::{Input, State, Variant};
fn main() {
    let base = parse_controller(include_str!("../config/paper.toml")).unwrap().validate().unwrap();
    for v in Variant::ALL {
        let g = base.with_variant(v);
        let (m_r, b_r) = (3.2, 2.0);
        let (mut q, mut vel) = (0.0, 0.0);
        let mut s = State::at_rest(q).unwrap();
        let (mut sat, mut flips, mut last) = (0, 0, false);
        let mut line = String::new();
        for k in 0..2000 {
            let f = if (100..600).contains(&k) { 2.0 } else { 0.0 };
            let f_e = if (900..1400).contains(&k) { -20.0 } else { 0.0 };
            let (n, d) = s.step(&g, Input { q_s: q, f, f_d: 0.0 }).unwrap();
            s = n;
            sat += usize::from(d.saturated);
            if d.saturated != last { flips += 1; last = d.saturated; }
            if k % 50 == 0 { line.push(if d.saturated { 'S' } else { '.' }); }
            vel += g.period_s() * (d.tau + f + f_e - b_r * vel) / m_r;
            q += g.period_s() * vel;
        }
        println!("{v}: sat {sat} flips {flips} {line}");
    }
}
