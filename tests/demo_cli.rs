//! `tbac demo` and `tbac plot` on the three-joint arm, `config/arm3.toml`,
//! as a user runs them: every joint in one daemon loop, each against its
//! own simulated servo in lock-step, equal to its own offline run; every
//! joint drawn.

// Helpers outside #[test] functions unwrap too: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use tbac::config::{load_daemon, load_scenario};
use tbac::sim::simulate;
use tbac::wire::DaemonState;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn path(rel: &str) -> PathBuf {
    Path::new(ROOT).join(rel)
}

fn tbac(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tbac"))
        .current_dir(ROOT)
        .args(args)
        .output()
        .unwrap()
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// A scenario in which nothing happens: the joint is held still, for
/// `duration_s` [s].
fn still(dir: &Path, duration_s: f64) -> PathBuf {
    let path = dir.join("still.toml");
    std::fs::write(
        &path,
        format!("duration_s = {duration_s}\n[plant]\ninertia = 3.2\ndamping = 2.0\n"),
    )
    .unwrap();
    path
}

/// `tbac demo --config config/arm3.toml` with these `--scenario`
/// arguments, and `extra`, writing `demo.csv` and `demo.svg` in `dir`.
fn demo(dir: &Path, scenarios: &[String], extra: &[&str]) -> Output {
    let (csv, svg) = (dir.join("demo.csv"), dir.join("demo.svg"));
    let mut args = vec![
        "demo",
        "--config",
        "config/arm3.toml",
        "--csv",
        csv.to_str().unwrap(),
        "--plot",
        svg.to_str().unwrap(),
    ];
    for s in scenarios {
        args.extend(["--scenario", s.as_str()]);
    }
    args.extend_from_slice(extra);
    tbac(&args)
}

/// The telemetry's rows of joint `name`: its numeric columns (t, qs, qx,
/// tau, f, fd, tau_star, saturated, state, fault_code, latency_us).
fn rows_of(csv: &Path, name: &str) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        tbac::daemon::telemetry::HEADER.join(",")
    );
    lines
        .filter(|l| l.ends_with(&format!(",{name}")))
        .map(|l| {
            let cells: Vec<&str> = l.split(',').collect();
            cells[..cells.len() - 1]
                .iter()
                .map(|x| x.parse().unwrap())
                .collect()
        })
        .collect()
}

#[test]
fn three_joints_in_one_loop_each_equal_their_offline_run() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let hold = still(d, 9.0);
    let runs = [
        ("shoulder", path("config/scenarios/exp1.toml")),
        ("elbow", path("config/scenarios/exp3.toml")),
        ("wrist", hold),
    ];
    let args: Vec<String> = runs
        .iter()
        .map(|(n, p)| format!("{n}={}", p.display()))
        .collect();
    let out = demo(d, &args, &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    let err = stderr(&out);
    // The run lasts the shortest scenario, Experiment III's 8 s; nothing
    // is dropped, missed or faulted.
    assert!(
        err.contains("8001 cycles (0 without their trigger), 0 records dropped")
            && err.contains("joints shoulder, elbow, wrist;"),
        "{err}"
    );
    assert!(
        !err.contains("without the joint's sample") && !err.contains("faulted"),
        "{err}"
    );

    let cfg = load_daemon(&path("config/arm3.toml")).unwrap();
    let period_s = cfg.period_s;
    for (k, (name, scenario)) in runs.iter().enumerate() {
        assert_eq!(cfg.joints[k].name, *name);
        let mut offline =
            simulate(&cfg.joints[k].gains, &load_scenario(scenario).unwrap()).unwrap();
        offline.truncate(8000);
        let rows = rows_of(&d.join("demo.csv"), name);
        // Offline step 0 is the joint's first cycle running; the rows
        // carry their cycle (t / T), so decimated rows find their step.
        let running = f64::from(DaemonState::Running as u8);
        let first = rows.iter().position(|r| r[8] == running).unwrap();
        let cycle = |r: &[f64]| (r[0] / period_s).round() as usize;
        let c0 = cycle(&rows[first]);
        let mut compared = 0;
        for r in &rows[first..] {
            let Some(s) = offline.get(cycle(r) - c0) else {
                continue;
            };
            let want = [s.measured.q_s, s.q_x, s.tau, s.measured.f];
            for (got, want) in r[1..5].iter().zip(want) {
                assert!(
                    (got - want).abs() <= 1e-9 * (1.0 + want.abs()),
                    "{name} cycle {}: {r:?} vs {want}",
                    cycle(r)
                );
            }
            compared += 1;
        }
        // The demo writes every cycle's record.
        assert_eq!(compared, offline.len(), "{name}");
    }
    // Each joint ran its own gains: the elbow's cPA saturated at its own
    // 5 Nm in Experiment III's push, the shoulder's at 7.5 Nm in I's.
    let peak = |name| {
        rows_of(&d.join("demo.csv"), name)
            .iter()
            .map(|r| r[3].abs())
            .fold(0.0, f64::max)
    };
    assert_eq!(peak("shoulder"), 7.5);
    assert_eq!(peak("elbow"), 5.0);
    assert_eq!(peak("wrist"), 0.0);

    // Every joint is drawn, with its bounds and its events named.
    let svg = std::fs::read_to_string(d.join("demo.svg")).unwrap();
    for label in [
        "shoulder · cPABC",
        "elbow · cPA",
        "wrist · cPABC",
        "F bounds",
        "sensor force (A)",
        "link force (B)",
        "link held (C)",
    ] {
        assert!(svg.contains(label), "{label}");
    }
    assert!(!svg.contains("force command"));

    // tbac plot splits the telemetry by joint, each with its scenario.
    let again = d.join("again.svg");
    let plot = |extra: &[&str]| {
        let mut a: Vec<String> = vec![
            "plot".into(),
            d.join("demo.csv").to_str().unwrap().to_owned(),
            "--config".into(),
            "config/arm3.toml".into(),
            "--out".into(),
            again.to_str().unwrap().to_owned(),
        ];
        a.extend(extra.iter().map(|s| (*s).to_owned()));
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        tbac(&a)
    };
    let scenario_args: Vec<&str> = args.iter().flat_map(|a| ["--scenario", a]).collect();
    let out = plot(&scenario_args);
    assert!(out.status.success(), "{}", stderr(&out));
    let svg = std::fs::read_to_string(&again).unwrap();
    for label in ["demo · shoulder", "demo · elbow", "demo · wrist"] {
        assert!(svg.contains(label), "{label}");
    }
    // One joint, its scenario alone.
    let out = plot(&[
        "--joint",
        "elbow",
        "--scenario",
        "elbow=config/scenarios/exp3.toml",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let svg = std::fs::read_to_string(&again).unwrap();
    assert!(svg.contains("demo · elbow") && !svg.contains("demo · wrist"));
    assert!(
        !svg.contains("link held (C)"),
        "Experiment III holds nothing"
    );
    // A joint without a scenario is named.
    let out = plot(&["--scenario", "elbow=config/scenarios/exp3.toml"]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("no --scenario shoulder=FILE for joint \"shoulder\""),
        "{}",
        stderr(&out)
    );
    let out = plot(&[
        "--joint",
        "knee",
        "--scenario",
        "config/scenarios/exp1.toml",
    ]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains(
            "--joint \"knee\": no rows of that joint; the file has \"shoulder\", \"elbow\", \"wrist\""
        ),
        "{}",
        stderr(&out)
    );
}

#[test]
fn one_joint_of_the_arm_runs_alone_with_the_variant_given() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = demo(
        d,
        &["config/scenarios/exp3.toml".to_owned()],
        &["--joint", "elbow", "--variant", "cpabc"],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stderr(&out).contains("joints elbow;"), "{}", stderr(&out));
    let text = std::fs::read_to_string(d.join("demo.csv")).unwrap();
    assert_eq!(text.lines().count(), 1 + 8001);
    assert!(text.lines().skip(1).all(|l| l.ends_with(",elbow")));
    let svg = std::fs::read_to_string(d.join("demo.svg")).unwrap();
    assert!(svg.contains("elbow · cPABC"));
}

#[test]
fn a_joint_without_a_scenario_or_an_unknown_one_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let exp1 = "config/scenarios/exp1.toml";
    let cases: [(Vec<String>, &[&str], &str); 4] = [
        (
            vec![format!("shoulder={exp1}"), format!("elbow={exp1}")],
            &[],
            "no --scenario wrist=FILE for joint \"wrist\"",
        ),
        (
            vec![format!("knee={exp1}")],
            &[],
            "--scenario knee=config/scenarios/exp1.toml: no joint \"knee\"; there are \"shoulder\", \"elbow\", \"wrist\"",
        ),
        (
            vec![exp1.to_owned()],
            &["--joint", "knee"],
            "--joint \"knee\": no such joint; the configuration has \"shoulder\", \"elbow\", \"wrist\"",
        ),
        (
            vec![exp1.to_owned()],
            &["--variant", "cQ"],
            "--variant: unknown controller variant \"cQ\"",
        ),
    ];
    for (scenarios, extra, want) in cases {
        let out = demo(d, &scenarios, extra);
        assert!(!out.status.success(), "{want}");
        assert!(stderr(&out).contains(want), "{}", stderr(&out));
        assert!(
            !d.join("demo.csv").exists(),
            "{want}: fails before any work"
        );
    }
}

#[test]
fn the_demo_runs_from_any_directory_on_its_built_in_defaults() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_tbac"))
        .current_dir(dir.path())
        .args(["demo", "--plot", "demo.svg"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let csv = std::fs::read_to_string(dir.path().join("demo.csv")).unwrap();
    assert!(csv.lines().count() > 1000, "{csv}");
    assert!(dir.path().join("demo.svg").exists());
    // A file that is not a shipped example is still looked for here.
    let out = Command::new(env!("CARGO_BIN_EXE_tbac"))
        .current_dir(dir.path())
        .args(["demo", "--config", "config/mine.toml"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("cannot read config/mine.toml"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
