//! `tbac step` as a user runs it: a process, a config file, CSV on stdin.

// Helpers outside #[test] functions unwrap too: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

use std::io::Write;
use std::process::{Command, Output, Stdio};
use tbac::config::parse_controller;
use tbac::control::{Input, State, Variant};

const PAPER: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/config/paper.toml");

fn tbac_step(config: &str, variant: Option<&str>, stdin: &str) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_tbac"));
    cmd.args(["step", "--config", config]);
    if let Some(v) = variant {
        cmd.args(["--variant", v]);
    }
    let mut child = cmd
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // A run refused before it reads stdin closes the pipe: not an error here.
    let _ = child.stdin.take().unwrap().write_all(stdin.as_bytes());
    child.wait_with_output().unwrap()
}

fn config_file(text: &str) -> tempfile::NamedTempFile {
    let mut f = tempfile::NamedTempFile::new().unwrap();
    f.write_all(text.as_bytes()).unwrap();
    f
}

/// A trace that pushes hard enough to saturate, then lets go.
fn trace() -> (String, Vec<Input>) {
    let mut csv = String::from("qs,f,fd\n");
    let mut inputs = Vec::new();
    for k in 0..400 {
        let t = f64::from(k) * 1e-3;
        let q_s = 0.1 + 0.02 * (7.0 * t).sin();
        let f = if (100..200).contains(&k) {
            30.0
        } else {
            0.5 * (3.0 * t).cos()
        };
        let f_d = if k > 300 { -1.0 / 3.0 } else { 0.0 };
        csv.push_str(&format!("{q_s},{f},{f_d}\n"));
        inputs.push(Input { q_s, f, f_d });
    }
    (csv, inputs)
}

#[test]
fn output_matches_the_library_bit_for_bit_for_every_variant() {
    let (csv, inputs) = trace();
    let base = parse_controller(&std::fs::read_to_string(PAPER).unwrap())
        .unwrap()
        .validate()
        .unwrap();
    for v in Variant::ALL {
        let out = tbac_step(PAPER, Some(v.name()), &csv);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = String::from_utf8(out.stdout).unwrap();
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some("tau,qx,ux,a"));
        let g = base.with_variant(v);
        let mut s = State::at_rest(inputs[0].q_s).unwrap();
        let mut saturated = 0;
        for (line, &i) in lines.by_ref().zip(&inputs) {
            let (n, d) = s.step(&g, i).unwrap();
            s = n;
            saturated += usize::from(d.saturated);
            let got: Vec<f64> = line.split(',').map(|x| x.parse().unwrap()).collect();
            let want = [d.tau, d.q_x, d.u_x, d.a];
            assert_eq!(got.len(), 4);
            for (g, w) in got.iter().zip(want) {
                assert_eq!(g.to_bits(), w.to_bits(), "{v}: {line}");
            }
        }
        assert_eq!(text.lines().count(), inputs.len() + 1);
        assert!(saturated > 10, "{v}: the trace should saturate");
    }
}

#[test]
fn variant_override_changes_the_controller() {
    let (csv, _) = trace();
    let cpabc = tbac_step(PAPER, None, &csv).stdout;
    let co = tbac_step(PAPER, Some("co"), &csv).stdout;
    assert_eq!(tbac_step(PAPER, Some("CPABC"), &csv).stdout, cpabc);
    assert_ne!(co, cpabc);
}

#[test]
fn unknown_variant_lists_the_valid_ones() {
    let out = tbac_step(PAPER, Some("cPX"), "qs,f,fd\n0,0,0\n");
    assert!(!out.status.success());
    let err = String::from_utf8(out.stderr).unwrap();
    // The flag is to blame, not the file.
    assert!(
        err.contains("--variant: unknown controller variant \"cPX\""),
        "{err}"
    );
    assert!(err.contains("cO, cP, cPA, cPB, cPBC, cPABC"), "{err}");
    assert!(out.stdout.is_empty());
    // The paper's "o" names are taken, as `tbac sim` takes them: M = 0.
    let (csv, _) = trace();
    let cpo = tbac_step(PAPER, Some("cPo"), &csv);
    assert!(cpo.status.success());
    assert_ne!(cpo.stdout, tbac_step(PAPER, Some("cP"), &csv).stdout);
}

#[test]
fn bad_config_is_refused_by_key() {
    let paper = std::fs::read_to_string(PAPER).unwrap();
    let unknown = config_file(&paper.replace("kd =", "kdd ="));
    let out = tbac_step(unknown.path().to_str().unwrap(), None, "qs,f,fd\n0,0,0\n");
    assert!(!out.status.success());
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("kdd"), "{err}");

    let invalid = config_file(
        &paper
            .replace("period_s = 0.001", "period_s = -0.001")
            .replace("torque_min = -7.5", "torque_min = 1.0"),
    );
    let out = tbac_step(invalid.path().to_str().unwrap(), None, "qs,f,fd\n0,0,0\n");
    assert!(!out.status.success());
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("controller.period_s = -0.001"), "{err}");
    assert!(err.contains("controller.torque_min = 1"), "{err}");

    let out = tbac_step("/nonexistent/tbac.toml", None, "");
    assert!(!out.status.success());
    assert!(
        String::from_utf8(out.stderr)
            .unwrap()
            .contains("/nonexistent/tbac.toml")
    );
}

#[test]
fn a_larger_file_with_other_tables_is_accepted() {
    let paper = std::fs::read_to_string(PAPER).unwrap();
    let daemon = config_file(&format!(
        "{paper}\n[bus]\ninterface = \"can0\"\n\n[safety]\nhard_torque_max = 9.0\n"
    ));
    let out = tbac_step(daemon.path().to_str().unwrap(), None, "qs,f,fd\n0,0,0\n");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn a_bad_row_fails_the_run_with_its_line_and_no_output() {
    let (mut csv, _) = trace();
    csv.push_str("0.1,inf,0\n");
    let out = tbac_step(PAPER, None, &csv);
    assert!(!out.status.success());
    assert!(
        out.stdout.is_empty(),
        "partial output must not be passed off"
    );
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("line 402: f = inf is not finite"), "{err}");
}
