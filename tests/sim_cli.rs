//! `tbac sim` and `tbac compare` as a user runs them.

// Helpers outside #[test] functions unwrap too: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use tbac::config::{load_controller, load_scenario};
use tbac::sim::simulate;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn path(rel: &str) -> PathBuf {
    Path::new(ROOT).join(rel)
}

fn tbac(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tbac"))
        .args(args)
        .output()
        .unwrap()
}

/// `tbac sim` with the paper's gains on `scenario`, writing `csv`.
fn sim(scenario: &Path, csv: &Path, extra: &[&str]) -> Output {
    let config = path("config/paper.toml");
    let mut args = vec![
        "sim",
        "--config",
        config.to_str().unwrap(),
        "--scenario",
        scenario.to_str().unwrap(),
        "--csv",
        csv.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    tbac(&args)
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn sim_writes_the_run_as_csv_bit_for_bit_and_plots_it() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("run.csv");
    let scenario = path("config/scenarios/exp3.toml");
    for name in ["run.svg", "run.png"] {
        let plot = dir.path().join(name);
        let out = sim(
            &scenario,
            &csv,
            &["--variant", "cpa", "--plot", plot.to_str().unwrap()],
        );
        assert!(out.status.success(), "{}", stderr(&out));
    }
    assert!(
        std::fs::read_to_string(dir.path().join("run.svg"))
            .unwrap()
            .contains("<svg")
    );
    assert!(
        std::fs::read(dir.path().join("run.png"))
            .unwrap()
            .starts_with(b"\x89PNG")
    );

    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert!(lines.next().unwrap().starts_with("t,qs,qx,tau,f,fd,"));
    let gains = load_controller(&path("config/paper.toml"), Some("cPA"), None).unwrap();
    let run = simulate(&gains, &load_scenario(&scenario).unwrap()).unwrap();
    assert_eq!(run.len(), 8000);
    let mut rows = 0;
    for (line, s) in lines.zip(&run) {
        let v: Vec<f64> = line.split(',').map(|x| x.parse().unwrap()).collect();
        let want = [
            s.t,
            s.measured.q_s,
            s.q_x,
            s.tau,
            s.measured.f,
            s.measured.f_d,
        ];
        for (got, want) in v.iter().zip(want) {
            assert_eq!(got.to_bits(), want.to_bits(), "{line}");
        }
        rows += 1;
    }
    assert_eq!(rows, run.len());

    // The paper's "o" names work here too: cPAo is cPA with M = 0.
    let out = sim(&scenario, &csv, &["--variant", "cPAo"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_ne!(std::fs::read_to_string(&csv).unwrap(), text);
}

#[test]
fn compare_prints_a_row_per_variant_including_the_o_members() {
    let out = tbac(&[
        "compare",
        "--config",
        path("config/paper.toml").to_str().unwrap(),
        "--scenario",
        path("config/scenarios/exp1.toml").to_str().unwrap(),
        "--variants",
        "cO,cP,cPABCo",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let table = String::from_utf8(out.stdout).unwrap();
    let rows: Vec<&str> = table
        .lines()
        .skip(2)
        .take_while(|l| !l.is_empty())
        .collect();
    assert_eq!(rows.len(), 3, "{table}");
    assert!(
        table.contains("\nlosses: times the link left the surface"),
        "{table}"
    );
    for (row, label) in rows.iter().zip(["cO ", "cP ", "cPABCo "]) {
        assert!(row.starts_with(label), "{table}");
    }
    assert!(
        table.lines().next().unwrap().contains("snap link_force[0]"),
        "{table}"
    );
}

/// The settle column of `variants` on `scenario`, in order.
fn settles(scenario: &str, variants: &str) -> Vec<String> {
    let out = tbac(&[
        "compare",
        "--config",
        path("config/paper.toml").to_str().unwrap(),
        "--scenario",
        path(scenario).to_str().unwrap(),
        "--variants",
        variants,
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let table = String::from_utf8(out.stdout).unwrap();
    table
        .lines()
        .skip(2)
        .take_while(|l| !l.is_empty())
        .map(|l| l.split_whitespace().nth(3).unwrap().to_owned())
        .collect()
}

#[test]
fn a_contact_that_swings_or_bounces_is_not_settled() {
    // Experiment II: cO swings ±4.5 Nm on the sponge at rest; cPABC rests.
    let exp2 = settles("config/scenarios/exp2.toml", "cO,cPABC");
    assert_eq!(exp2[0], "swinging");
    assert!(exp2[1].parse::<f64>().is_ok(), "{exp2:?}");
    // Experiment V: cPABC bounces on the board to the end.
    assert_eq!(settles("config/scenarios/exp5.toml", "cPABC"), ["swinging"]);
    // Experiment I: cO's proxy still runs away at the end.
    assert_eq!(settles("config/scenarios/exp1.toml", "cO"), ["moving"]);
}

#[test]
fn help_works_however_it_is_asked_for() {
    for args in [
        &["--help"][..],
        &["help"],
        &["help", "--help"],
        &["help", "sim"],
        &["sim", "--help"],
    ] {
        let out = tbac(args);
        assert!(out.status.success(), "{args:?}: {}", stderr(&out));
        assert!(
            String::from_utf8_lossy(&out.stdout).contains("Usage: tbac"),
            "{args:?}"
        );
    }
}

#[test]
fn an_event_outside_the_run_is_warned_about() {
    let dir = tempfile::tempdir().unwrap();
    let short = dir.path().join("short.toml");
    let text = std::fs::read_to_string(path("config/scenarios/exp1.toml")).unwrap();
    std::fs::write(
        &short,
        text.replacen("duration_s = 10.0", "duration_s = 5.0", 1),
    )
    .unwrap();
    let out = sim(&short, &dir.path().join("x.csv"), &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    let err = stderr(&out);
    assert!(
        err.contains("link_hold[0]: start_s = 6.5 is not before duration_s = 5: it never happens"),
        "{err}"
    );
    // The shipped scenario as it is: no warning.
    let out = sim(
        &path("config/scenarios/exp1.toml"),
        &dir.path().join("y.csv"),
        &[],
    );
    assert_eq!(stderr(&out), "");
}

#[test]
fn bad_inputs_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("x.csv");
    let bad = dir.path().join("bad.toml");
    let exp1 = path("config/scenarios/exp1.toml");
    let text = std::fs::read_to_string(&exp1).unwrap();

    std::fs::write(&bad, text.replace("rise_s = 0.1", "rise = 0.1")).unwrap();
    let out = sim(&bad, &csv, &[]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("rise"), "{}", stderr(&out));
    assert!(!csv.exists());

    std::fs::write(&bad, text.replace("inertia = 3.2 ", "inertia = -3.2 ")).unwrap();
    let out = sim(&bad, &csv, &[]);
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(err.contains("plant.inertia = -3.2"), "{err}");

    let out = tbac(&[
        "compare",
        "--config",
        path("config/paper.toml").to_str().unwrap(),
        "--scenario",
        exp1.to_str().unwrap(),
        "--variants",
        "cO,cQ",
    ]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("\"cQ\""), "{}", stderr(&out));

    let jpg = dir.path().join("x.jpg");
    let out = sim(&exp1, &csv, &["--plot", jpg.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains(".svg or .png"), "{}", stderr(&out));
    assert!(!csv.exists(), "a bad plot name fails before any work");
}

#[test]
fn demo_runs_the_daemon_loop_against_the_simulated_servo() {
    let dir = tempfile::tempdir().unwrap();
    let (csv, png) = (dir.path().join("demo.csv"), dir.path().join("demo.png"));
    let out = Command::new(env!("CARGO_BIN_EXE_tbac"))
        .current_dir(ROOT)
        .args([
            "demo",
            "--csv",
            csv.to_str().unwrap(),
            "--plot",
            png.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("10001 cycles (0 without their trigger), 0 records dropped"),
        "{}",
        stderr(&out)
    );
    let text = std::fs::read_to_string(&csv).unwrap();
    assert!(text.starts_with("t,qs,qx,tau,f,fd,"));
    assert_eq!(text.lines().count(), 10002);
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));

    // tbac plot reads the daemon's telemetry like tbac sim's CSV.
    let svg = dir.path().join("again.svg");
    let out = Command::new(env!("CARGO_BIN_EXE_tbac"))
        .current_dir(ROOT)
        .args([
            "plot",
            csv.to_str().unwrap(),
            "--scenario",
            "config/scenarios/exp1.toml",
        ])
        .args([
            "--config",
            "config/paper.toml",
            "--out",
            svg.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(std::fs::read_to_string(&svg).unwrap().contains("<svg"));
}

/// `tbac-sim --profile` must agree with the daemon's configuration: a
/// simulated drive of another kind would only ever time out.
#[test]
fn tbac_sim_refuses_a_profile_the_daemon_config_does_not_have() {
    let run = |config: &str, profile: &str| {
        Command::new(env!("CARGO_BIN_EXE_tbac-sim"))
            .args(["--config", path(config).to_str().unwrap()])
            .args([
                "--scenario",
                path("config/scenarios/exp1.toml").to_str().unwrap(),
            ])
            .args(["--profile", profile, "--iface", "no-such-can"])
            .output()
            .unwrap()
    };
    let out = run("config/cia402.toml", "stream");
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("--profile stream: ")
            && stderr(&out).contains("config/cia402.toml says its drive is cia402"),
        "{}",
        stderr(&out)
    );
    // The right one gets as far as the bus.
    let out = run("config/cia402.toml", "cia402");
    assert!(
        stderr(&out).contains("cannot open no-such-can"),
        "{}",
        stderr(&out)
    );
    let out = run("config/vcan.toml", "cia402");
    assert!(
        stderr(&out).contains("says its drive is stream"),
        "{}",
        stderr(&out)
    );
}
