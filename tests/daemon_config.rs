//! The daemon's configuration: one test per semantic rule, the exit codes
//! of `tbacd --check-config`, and arbitrary TOML never panics the validator.

// Helpers outside #[test] functions unwrap too: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

#[path = "support/examples.rs"]
mod examples;

use examples::odrive_example;
use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use std::path::Path;
use std::process::Command;
use tbac::config::{ConfigError, RawDaemon, load_daemon};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn example() -> String {
    std::fs::read_to_string(Path::new(ROOT).join("config/tbacd.toml")).unwrap()
}

/// `tbacd --check-config path`: its exit code, stdout and stderr.
fn check_file(path: &Path) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_tbacd"))
        .arg("--check-config")
        .arg(path)
        .output()
        .unwrap();
    (
        out.status.code().unwrap(),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

/// Writes `text` (and optionally a DBC beside it) and runs the checker.
fn check(text: &str, dbc: Option<&str>) -> (i32, String, String) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tbacd.toml");
    std::fs::write(&path, text).unwrap();
    if let Some(d) = dbc {
        std::fs::write(dir.path().join("drive.dbc"), d).unwrap();
    }
    check_file(&path)
}

/// The example with `from` replaced by `to` must be refused (exit 1) with a
/// message containing `needle`.
fn refused(from: &str, to: &str, needle: &str) {
    let text = example();
    assert!(text.contains(from), "the example has no {from:?}");
    let (code, _, err) = check(&text.replacen(from, to, 1), None);
    assert_eq!(code, 1, "{from} -> {to}: {err}");
    assert!(err.contains(needle), "{from} -> {to}: {err}");
}

#[test]
fn the_examples_are_valid() {
    for file in ["config/tbacd.toml", "config/vcan.toml"] {
        let (code, out, err) = check(
            &std::fs::read_to_string(Path::new(ROOT).join(file)).unwrap(),
            None,
        );
        assert_eq!(code, 0, "{file}: {err}");
        assert!(
            out.contains("Nm") && out.contains("rad") && out.contains("valid"),
            "{out}"
        );
    }
}

#[test]
fn torque_set_must_contain_zero() {
    refused(
        "torque_min = -7.5",
        "torque_min = 1.0",
        "controller.torque_min = 1",
    );
    refused(
        "torque_max = 7.5",
        "torque_max = -1.0",
        "controller.torque_max = -1",
    );
}

#[test]
fn hard_limits_must_contain_the_torque_set() {
    refused(
        "torque_max = 8.0",
        "torque_max = 7.0",
        "safety.torque_max = 7",
    );
    refused(
        "torque_min = -8.0",
        "torque_min = -7.0",
        "safety.torque_min = -7",
    );
}

#[test]
fn gains_are_checked() {
    refused("kp = 20000.0", "kp = -1.0", "controller.kp = -1");
    refused(
        "variant = \"cPABC\"",
        "variant = \"cX\"",
        "controller.variant",
    );
}

#[test]
fn the_period_must_match_the_controller() {
    refused(
        "period_s = 0.001           # must",
        "period_s = 0.002 #",
        "controller.period_s = 0.001: must equal realtime.period_s",
    );
}

#[test]
fn priority_is_1_to_99() {
    refused("priority = 80", "priority = 0", "realtime.priority = 0");
    refused("priority = 80", "priority = 100", "realtime.priority = 100");
}

#[test]
fn other_realtime_and_safety_rules() {
    refused(
        "trigger = \"timer\"",
        "trigger = \"clock\"",
        "realtime.trigger",
    );
    refused(
        "sample_deadline_s = 0.0006",
        "sample_deadline_s = 0.002",
        "realtime.sample_deadline_s",
    );
    refused(
        "fault_reaction = \"zero\"",
        "fault_reaction = \"ramp\"",
        "safety.ramp_s",
    );
    refused(
        "encoder_stale_cycles = 3",
        "encoder_stale_cycles = 0",
        "safety.encoder_stale_cycles = 0",
    );
    refused(
        "position_max = 2.5",
        "position_max = -3.0",
        "safety.position_max = -3",
    );
    refused("interface = \"can0\"", "interface = \"\"", "bus.interface");
    refused("fd = true", "fd = false", "needs bus.fd = true");
    for bytes in ["100", "2147483648"] {
        refused(
            "# receive_buffer_bytes = 1048576",
            &format!("receive_buffer_bytes = {bytes}"),
            &format!("bus.receive_buffer_bytes = {bytes}"),
        );
    }
    refused("level = \"info\"", "level = \"loud\"", "logging.level");
}

#[test]
fn the_frame_trigger_takes_either_sample() {
    let frame = example().replacen("trigger = \"timer\"", "trigger = \"frame\"", 1);
    let with = |sample: &str| {
        check(
            &frame.replacen(
                "trigger_sample = \"encoder\"",
                &format!("trigger_sample = {sample:?}"),
                1,
            ),
            None,
        )
    };
    let (code, out, err) = with("force");
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("trigger frame (force sample)"), "{out}");
    let (code, _, err) = with("torque");
    assert_eq!(code, 1);
    assert!(
        err.contains("realtime.trigger_sample = \"torque\""),
        "{err}"
    );
}

#[test]
fn the_start_policy_is_one_of_three_and_enabled_warns() {
    refused(
        "start = \"on_reset\"",
        "start = \"auto\"",
        "realtime.start = \"auto\": must be \"on_reset\", \"always_reset\" or \"enabled\"",
    );
    for (policy, says) in [
        (
            "always_reset",
            "start: always_reset (every start needs a reset)",
        ),
        ("enabled", "start: enabled"),
    ] {
        let text = example().replacen("start = \"on_reset\"", &format!("start = {policy:?}"), 1);
        let (code, out, _) = check(&text, None);
        assert_eq!(code, 0);
        assert!(out.contains(says), "{out}");
    }
    // Absent, it is on_reset; a relative state directory starts at the file.
    let text = example().replacen("start = \"on_reset\"", "", 1).replacen(
        "# state_dir = \"/var/lib/tbac\"",
        "state_dir = \"st\"",
        1,
    );
    let cfg = RawDaemon::parse(&text)
        .unwrap()
        .validate(Path::new("/etc/tbac"))
        .unwrap();
    assert_eq!(cfg.start, tbac::config::daemon::StartPolicy::OnReset);
    assert_eq!(cfg.state_dir.as_deref(), Some(Path::new("/etc/tbac/st")));
    assert!(cfg.warnings.is_empty(), "{:?}", cfg.warnings);
    let text = example().replacen("start = \"on_reset\"", "start = \"enabled\"", 1);
    let cfg = RawDaemon::parse(&text)
        .unwrap()
        .validate(Path::new(ROOT))
        .unwrap();
    assert!(
        cfg.warnings
            .iter()
            .any(|w| w.contains("enables the joints by itself"))
    );
}

#[test]
fn every_problem_is_reported_at_once() {
    let text = example()
        .replacen("priority = 80", "priority = 0", 1)
        .replacen("kd = 140.0", "kd = -1.0", 1)
        .replacen("torque_max = 8.0", "torque_max = 1.0", 1);
    let (code, _, err) = check(&text, None);
    assert_eq!(code, 1);
    for needle in ["realtime.priority", "controller.kd", "safety.torque_max"] {
        assert!(err.contains(needle), "{err}");
    }
}

#[test]
fn parse_errors_exit_2_and_name_the_key() {
    let (code, _, err) = check(&example().replacen("kp =", "kpp =", 1), None);
    assert_eq!((code, err.contains("kpp")), (2, true), "{err}");
    let (code, _, err) = check(
        &example().replacen("priority = 80", "priority = \"high\"", 1),
        None,
    );
    assert_eq!((code, err.contains("priority")), (2, true), "{err}");
    let (code, _, err) = check(&example().replacen("[safety]", "[safetyy]", 1), None);
    assert_eq!((code, err.contains("safetyy")), (2, true), "{err}");
    // A missing table is the file's shape too, whichever it is: named,
    // with no position pointing at a comment.
    let without = |table: &str, next: &str| {
        let text = example();
        let (a, b) = (text.find(table).unwrap(), text.find(next).unwrap());
        format!("{}{}", &text[..a], &text[b..])
    };
    for (table, next, says) in [
        ("[bus]", "[realtime]", "no [bus] table: required"),
        (
            "[controller]",
            "[safety]",
            "no [controller] table: required (one joint needs",
        ),
        ("[safety]", "[frames]", "no [safety] table: required"),
    ] {
        let (code, _, err) = check(&without(table, next), None);
        assert_eq!((code, err.contains(says)), (2, true), "{table}: {err}");
        assert!(!err.contains("line 1, column 1"), "{err}");
    }
    let out = Command::new(env!("CARGO_BIN_EXE_tbacd"))
        .args(["--check-config", "/no/such/file.toml"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/no/such/file.toml"));
}

#[test]
fn the_stability_condition_warns() {
    // K (B + B_r) > L M_r fails with a huge integral gain.
    let text = example().replacen("ki = 6000.0", "ki = 2e6", 1);
    let (code, out, err) = check(&text, None);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("warning") && out.contains("K(B + B_r) > L M_r"),
        "{out}"
    );
}

/// The example's single joint as two `[[joint]]` entries, the second with
/// its identifiers shifted by `offset`.
fn two_joints(offset: u32) -> String {
    let text = example();
    let (head, tail) = text.split_at(text.find("[controller]").unwrap());
    let joint = |name: &str, off: u32| {
        tail.replace(
            "[controller]",
            &format!("[[joint]]\nname = \"{name}\"\n[joint.controller]"),
        )
        .replace("[safety]", "[joint.safety]")
        .replace("[frames]", "[joint.frames]")
        .replace("[plant]", "[joint.plant]")
        .replace("id_offset = 0", &format!("id_offset = {off}"))
    };
    format!("{head}{}\n{}", joint("shoulder", 0), joint("elbow", offset))
}

#[test]
fn several_joints_are_representable_and_need_distinct_ids() {
    let (code, out, err) = check(&two_joints(1), None);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("joint shoulder:") && out.contains("joint elbow:"),
        "{out}"
    );
    assert!(out.contains("0x111"), "{out}");
    let (code, _, err) = check(&two_joints(0), None);
    assert_eq!(code, 1);
    assert!(err.contains("identifier used twice"), "{err}");
    // Both forms at once is an error.
    let both = format!("{}\n{}", two_joints(1), "[safety]\n");
    assert_ne!(check(&both, None).0, 0);
}

const SHIPPED_DBC: &str = include_str!("../config/tbac.dbc");

#[test]
fn layouts_from_a_dbc_by_name() {
    // The shipped DBC under other names.
    let dbc = SHIPPED_DBC
        .replace("BO_ 272 Encoder:", "BO_ 273 Servo_Feedback:")
        // The value type first: after " Position :" it would name a
        // message 272 that is gone (cantools refuses that file).
        .replace("272 Position", "273 Angle")
        .replace(" Position :", " Angle :")
        .replace("SIG_VALTYPE_ 272 Velocity", "SIG_VALTYPE_ 273 Velocity");
    let text = example()
        .replacen("id_offset = 0 ", "dbc = \"drive.dbc\"\nid_offset = 0 ", 1)
        .replacen("[plant]", "[frames.encoder]\nmessage = \"Servo_Feedback\"\nposition = \"Angle\"\nvelocity = \"Velocity\"\n\n[plant]", 1);
    let (code, out, err) = check(&text, Some(&dbc));
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("frame encoder: id 0x111"), "{out}");
    // The names leave the message's counter out: said, not silent.
    assert!(
        format!("{out}{err}").contains("frames.encoder: message \"Servo_Feedback\" has a signal \"EncoderCounter\" that looks like a counter, but frames.encoder.counter does not name it"),
        "{out}{err}"
    );
    let (_, out, err) = check(
        &text.replacen(
            "velocity = \"Velocity\"",
            "velocity = \"Velocity\"\ncounter = \"EncoderCounter\"",
            1,
        ),
        Some(&dbc),
    );
    assert!(
        !format!("{out}{err}").contains("looks like a counter"),
        "{out}{err}"
    );
    // A name that is not there.
    let (code, _, err) = check(
        &text.replace("position = \"Angle\"", "position = \"Angel\""),
        Some(&dbc),
    );
    assert_eq!(code, 1);
    assert!(err.contains("frames.dbc") && err.contains("Angel"), "{err}");
    // A missing DBC file.
    let (code, _, err) = check(&text, None);
    assert_eq!(code, 1);
    assert!(
        err.contains("frames.dbc") && err.contains("cannot read"),
        "{err}"
    );
}

#[test]
fn reset_frames_are_heard_only_when_asked_for() {
    // Off by default: no reset frame, and a DBC without one is fine.
    let (code, out, err) = check(&example(), None);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("resets: SIGUSR1 (realtime.reset_by_frame = false)"),
        "{out}"
    );
    assert!(!out.contains("frame reset"), "{out}");
    let on = example().replacen("reset_by_frame = false", "reset_by_frame = true", 1);
    let (code, out, err) = check(&on, None);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("frame reset: id 0x160 8 bytes [counter 0|8@1+ (1,0), crc 48|16@1+ (1,0)]"),
        "{out}"
    );
    assert!(
        out.contains("resets: SIGUSR1, or any joint's reset frame, for the arm"),
        "{out}"
    );
    // A DBC without the message: named, with the key to set.
    let without: String = SHIPPED_DBC
        .lines()
        // Its CRC too, which would otherwise be Telemetry's last signal.
        .filter(|l| {
            !l.contains("352") && !l.contains("ResetCounter") && !l.contains("ResetRequestCrc")
        })
        .collect::<Vec<_>>()
        .join("\n");
    let dbc = |t: &str| t.replacen("id_offset = 0 ", "dbc = \"drive.dbc\"\nid_offset = 0 ", 1);
    let (code, _, err) = check(&dbc(&example()), Some(&without));
    assert_eq!(code, 0, "{err}");
    let (code, _, err) = check(&dbc(&on), Some(&without));
    assert_eq!(code, 1);
    assert!(
        err.contains("frames.dbc") && err.contains("ResetRequest"),
        "{err}"
    );
    // Its names, but the frames not heard: a contradiction.
    let named = example().replacen(
        "[plant]",
        "[frames.reset]\nmessage = \"ResetRequest\"\n\n[plant]",
        1,
    );
    let (code, _, err) = check(&named, None);
    assert_eq!(code, 1);
    assert!(
        err.contains("frames.reset") && err.contains("realtime.reset_by_frame = true"),
        "{err}"
    );
}

#[test]
fn a_dbc_needs_a_telemetry_message_only_when_telemetry_goes_on_the_bus() {
    let without: String = SHIPPED_DBC
        .lines()
        .filter(|l| !l.contains(" 336") && !l.contains("336 ") && !l.contains(": 16 TBACD\n"))
        .filter(|l| {
            !["ProxyPosition", "TauStar", "Saturated", "TelemetryCrc"]
                .iter()
                .any(|s| l.contains(s))
        })
        .collect::<Vec<_>>()
        .join("\n");
    assert!(!without.contains("Telemetry:"), "{without}");
    let dbc = |t: &str| t.replacen("id_offset = 0 ", "dbc = \"drive.dbc\"\nid_offset = 0 ", 1);
    let (code, out, err) = check(&dbc(&example()), Some(&without));
    assert_eq!(code, 0, "{err}");
    assert!(!out.contains("frame telemetry"), "{out}");
    let on = example().replacen("bus = false ", "bus = true ", 1);
    let (code, _, err) = check(&dbc(&on), Some(&without));
    assert_eq!(code, 1);
    assert!(
        err.contains("frames.dbc") && err.contains("Telemetry"),
        "{err}"
    );
    let (code, out, err) = check(&on, None);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("frame telemetry: id 0x150"), "{out}");
    let named = example().replacen(
        "[plant]",
        "[frames.telemetry]\nmessage = \"Telemetry\"\nq_x = \"ProxyPosition\"\ntau_star = \"TauStar\"\nsaturated = \"Saturated\"\n\n[plant]",
        1,
    );
    let (code, _, err) = check(&named, None);
    assert_eq!(code, 1);
    assert!(
        err.contains("frames.telemetry") && err.contains("telemetry.bus = true"),
        "{err}"
    );
}

#[test]
fn the_torque_signal_must_carry_the_hard_limits() {
    let text = example().replacen("id_offset = 0 ", "dbc = \"drive.dbc\"\nid_offset = 0 ", 1);
    // int16 in mNm carries ±32.767 Nm: a ±50 Nm torque set and ±60 Nm
    // hard limits do not fit, and both keys are named with the range.
    let mnm = SHIPPED_DBC
        .replace(
            " SG_ Torque : 0|64@1- (1,0) [-10000|10000]",
            " SG_ Torque : 0|16@1- (0.001,0) [-32.768|32.767]",
        )
        .replace("SIG_VALTYPE_ 304 Torque : 2;\n", "");
    let wide = text
        .replacen("torque_min = -7.5", "torque_min = -50.0", 1)
        .replacen("torque_max = 7.5", "torque_max = 50.0", 1)
        .replacen("torque_min = -8.0", "torque_min = -60.0", 1)
        .replacen("torque_max = 8.0", "torque_max = 60.0", 1);
    let (code, _, err) = check(&wide, Some(&mnm));
    assert_eq!(code, 1, "{err}");
    for key in ["safety.torque_min = -60", "safety.torque_max = 60"] {
        assert!(
            err.contains(&format!(
                "{key}: beyond what frames.torque's torque signal carries, [-32.768, 32.767] Nm"
            )),
            "{err}"
        );
    }
    // Within it: accepted.
    assert_eq!(check(&text, Some(&mnm)).0, 0);
    // A DBC range narrower than the limits is refused too.
    let narrow = SHIPPED_DBC.replace("[-10000|10000] \"Nm\" SERVO", "[-3|3] \"Nm\" SERVO");
    let (code, _, err) = check(&text, Some(&narrow));
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("[-3, 3] Nm"), "{err}");
}

#[test]
fn counters_and_crcs_are_checked() {
    refused(
        "max_delta_counter = 3 ",
        "max_delta_counter = 0 ",
        "frames.max_delta_counter = 0: must be 1 … 127",
    );
    refused(
        "max_delta_counter = 3 ",
        "max_delta_counter = 128 ",
        "frames.max_delta_counter = 128",
    );
    refused(
        "# crc8 = \"sae_j1850\"",
        "crc8 = \"crc8\"",
        "frames.crc8 = \"crc8\": must be",
    );
    // An 8-bit CRC in a DBC: SAE J1850, or H2F when asked.
    let text = example().replacen("id_offset = 0 ", "dbc = \"drive.dbc\"\nid_offset = 0 ", 1);
    let crc8 = SHIPPED_DBC.replace(" SG_ EncoderCrc : 112|16@1+", " SG_ EncoderCrc : 112|8@1+");
    let (code, out, err) = check(&text, Some(&crc8));
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("crc 112|8@1+ (1,0)], CRC-8 SAE J1850"),
        "{out}"
    );
    let h2f = text.replacen("# crc8 = \"sae_j1850\"", "crc8 = \"h2f\"", 1);
    let (_, out, _) = check(&h2f, Some(&crc8));
    assert!(out.contains("crc 112|8@1+ (1,0)], CRC-8H2F"), "{out}");
    // A CRC that is not a byte-aligned little-endian field is refused.
    let odd = SHIPPED_DBC.replace(" SG_ EncoderCrc : 112|16@1+", " SG_ EncoderCrc : 113|15@1+");
    let (code, _, err) = check(&text, Some(&odd));
    assert_eq!(code, 1);
    assert!(
        err.contains("\"EncoderCrc\": a CRC must be unsigned"),
        "{err}"
    );
}

#[test]
fn signals_must_fit_and_not_overlap() {
    let text = example().replacen("id_offset = 0 ", "dbc = \"drive.dbc\"\nid_offset = 0 ", 1);
    let overlap = SHIPPED_DBC.replace(
        " SG_ EncoderStatus : 96|8@1+",
        " SG_ EncoderStatus : 100|8@1+",
    );
    let (code, _, err) = check(&text, Some(&overlap));
    assert_eq!(code, 1, "{err}");
    // Refused with the file, as cantools refuses it.
    assert!(
        err.contains(
            "frames.dbc = \"drive.dbc\": The signals EncoderCounter and EncoderStatus are overlapping in message Encoder"
        ),
        "{err}"
    );
    let too_long = SHIPPED_DBC.replace(
        " SG_ ForceCounter : 72|8@1+",
        " SG_ ForceCounter : 124|8@1+",
    );
    let (code, _, err) = check(&text, Some(&too_long));
    assert_eq!(code, 1, "{err}");
    // Refused with the file, as cantools refuses it.
    assert!(
        err.contains(
            "frames.dbc = \"drive.dbc\": The signal ForceCounter does not fit in message Force"
        ),
        "{err}"
    );
}

/// Keys the validator knows, to build TOML that gets past the parser.
fn toml_value() -> impl Strategy<Value = String> {
    prop_oneof![
        any::<f64>().prop_map(|v| if v.is_finite() {
            format!("{v:?}")
        } else {
            "nan".to_owned()
        }),
        any::<i32>().prop_map(|v| v.to_string()),
        "[a-z]{0,6}".prop_map(|s| format!("{s:?}")),
        Just("true".to_owned()),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 256,
        rng_seed: RngSeed::Fixed(0x7bac_0004),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    /// Arbitrary text never panics the parser or the validator.
    #[test]
    fn arbitrary_text_never_panics(text in "\\PC{0,400}") {
        if let Ok(raw) = RawDaemon::parse(&text) {
            let _ = raw.validate(Path::new("."));
        }
    }

    /// The example with any one value replaced never panics, and a refusal
    /// always says something.
    #[test]
    fn any_value_anywhere_never_panics(line in 0usize..80, value in toml_value()) {
        let text = example();
        let lines: Vec<String> = text
            .lines()
            .enumerate()
            .map(|(i, l)| match l.split_once('=') {
                Some((k, _)) if i == line && !l.starts_with('#') => format!("{k}= {value}"),
                _ => l.to_owned(),
            })
            .collect();
        if let Ok(raw) = RawDaemon::parse(&lines.join("\n"))
            && let Err(problems) = raw.validate(Path::new(ROOT).join("config").as_path())
        {
            prop_assert!(!problems.is_empty() && problems.iter().all(|p| !p.is_empty()));
        }
    }
}

#[test]
fn load_daemon_reports_kinds() {
    assert!(matches!(
        load_daemon(Path::new("/no/such")),
        Err(ConfigError::Read { .. })
    ));
    let c = load_daemon(&Path::new(ROOT).join("config/vcan.toml")).unwrap();
    assert_eq!(c.interface, "vcan0");
    assert_eq!(c.joints.len(), 1);
}

fn cia402() -> String {
    std::fs::read_to_string(Path::new(ROOT).join("config/cia402.toml")).unwrap()
}

#[test]
fn a_cia402_drive_prints_its_cob_ids_and_scalings() {
    let (code, out, err) = check(&cia402(), None);
    assert_eq!(code, 0, "{err}");
    for line in [
        "drive: CiA 402 node 5, cyclic synchronous torque, SYNC every 1 ms",
        "RPDO (controlword, target torque): id 0x205",
        "TPDO (statusword, position, torque actual): id 0x185",
        "TPDO (velocity actual): id 0x285",
        "heartbeat: id 0x705",
        "EMCY: id 0x085",
        "SDO request: id 0x605",
        "SDO reply: id 0x585",
        "0.001 Nm at the joint, [-32.768, 32.767] Nm",
        "lost after 300 cycles",
    ] {
        assert!(out.contains(line), "{line}: {out}");
    }
    // The drive's PDOs replace the stream frames.
    assert!(!out.contains("frame encoder") && !out.contains("frame torque"));
    let cfg = load_daemon(&Path::new(ROOT).join("config/cia402.toml")).unwrap();
    let d = cfg.joints[0].drive.unwrap();
    assert_eq!(d.setup.rated_torque_mnm, 1000);
    assert_eq!(d.heartbeat_timeout_cycles, 300);
    assert_eq!(d.state_change_cycles, 500);
    assert_eq!(
        cfg.joints[0].inputs(),
        [0x185, 0x285, 0x705, 0x085, 0x585, 0x120].map(tbac::wire::FrameId::standard)
    );
}

#[test]
fn every_cia402_problem_is_reported_at_once() {
    let text = cia402()
        .replacen("trigger = \"timer\"", "trigger = \"frame\"", 1)
        .replacen("node_id = 5", "node_id = 0", 1)
        .replacen("rated_torque_nm = 1.0", "rated_torque_nm = 1.0005", 1)
        .replacen("increments_per_rev = 4096", "increments_per_rev = 0", 1)
        .replacen("gear_ratio = 1.0", "gear_ratio = -2.0", 1)
        .replacen("tpdo = [1, 2]", "tpdo = [2, 2]", 1)
        .replacen("transmission_type = 1", "transmission_type = 254", 1)
        .replacen("heartbeat_timeout_s = 0.3", "heartbeat_timeout_s = 0.05", 1)
        .replacen("boot = \"reset_communication\"", "boot = \"reset\"", 1)
        .replacen("on_fault = \"quick_stop\"", "on_fault = \"halt\"", 1)
        .replacen("sdo_timeout_s = 0.1", "sdo_timeout_s = 0.0", 1);
    let (code, _, err) = check(&text, None);
    assert_eq!(code, 1, "{err}");
    for needle in [
        "realtime.trigger = \"frame\": a CiA 402 drive needs \"timer\"",
        "drive.node_id = Some(0): required: 1 … 127",
        "drive.rated_torque_nm = Some(1.0005): required: > 0 [Nm], whole mNm",
        "drive.increments_per_rev = Some(0)",
        "drive.gear_ratio = -2",
        "drive.tpdo = [2, 2]: must be two distinct PDOs",
        "drive.transmission_type = 254",
        "drive.heartbeat_timeout_s = 0.05: must be longer than one heartbeat",
        "drive.boot = \"reset\"",
        "drive.on_fault = \"halt\"",
        "drive.sdo_timeout_s = 0",
    ] {
        assert!(err.contains(needle), "{needle}: {err}");
    }
}

#[test]
fn the_drive_table_is_checked_against_the_rest() {
    // The hard limits must fit the target torque's int16 per mille.
    let text = cia402().replacen("rated_torque_nm = 1.0", "rated_torque_nm = 0.2", 1);
    let (code, _, err) = check(&text, None);
    assert_eq!(code, 1);
    assert!(
        err.contains("safety.torque_max = 8: beyond what the drive's target torque carries")
            && err.contains("[-6.5536, 6.5534] Nm"),
        "{err}"
    );
    // A whole number of ms for 0x60C2.
    let text = cia402()
        .replace("period_s = 0.001 ", "period_s = 0.0005 ")
        .replacen(
            "sample_deadline_s = 0.0006",
            "sample_deadline_s = 0.0003",
            1,
        );
    let (code, _, err) = check(&text, None);
    assert_eq!(code, 1);
    assert!(
        err.contains("realtime.period_s = 0.0005: a CiA 402 drive needs a whole number of ms"),
        "{err}"
    );
    // Only CANopen's SYNC.
    let text = cia402().replacen("sync_id = 0x080", "sync_id = 0x081", 1);
    let (_, _, err) = check(&text, None);
    assert!(
        err.contains("frames.sync_id = 0x081: a CiA 402 drive takes CANopen's SYNC"),
        "{err}"
    );
    // The stream profile takes no drive keys.
    let text = cia402().replacen("profile = \"cia402\"", "profile = \"stream\"", 1);
    let (_, _, err) = check(&text, None);
    assert!(
        err.contains(
            "drive.profile = \"stream\": the other drive keys are for profile = \"cia402\""
        ),
        "{err}"
    );
    let text = cia402().replacen("profile = \"cia402\"", "profile = \"odrive\"", 1);
    let (_, _, err) = check(&text, None);
    assert!(
        err.contains("drive.profile = \"odrive\": must be \"stream\" or \"cia402\""),
        "{err}"
    );
    // A drive id another frame uses: node 0x40's EMCY is 0x0C0... and its
    // TPDO1 0x1C0; the force frame moved there collides.
    let text = cia402().replacen("sync_id = 0x080", "sync_id = 0x080\nid_offset = 0x65", 1);
    let (_, _, err) = check(&text, None);
    assert!(err.contains("identifier used twice"), "{err}");
}

#[test]
fn status_bits_have_meanings_for_both_profiles() {
    // Stream: every bit of the encoder frame's 8-bit status is a fault by
    // default; warnings and required bits on request.
    let (code, out, err) = check(&example(), None);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("drive status bits: fault 0xff, warning 0x0, required 0x0"),
        "{out}"
    );
    let text = format!(
        "{}\n[drive]\nstatus_fault = 0x0F\nstatus_warning = 0x30\nstatus_required = 0x80\n",
        example()
    );
    let (code, out, err) = check(&text, None);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("drive status bits: fault 0xf, warning 0x30, required 0x80"),
        "{out}"
    );
    // CiA 402: the statusword's warning bit 7; Fault is the power machine's.
    let (code, out, err) = check(&cia402(), None);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("drive status bits: fault 0x0, warning 0x80, required 0x0"),
        "{out}"
    );
    // Every problem at once: too wide for the status, a bit with two
    // meanings.
    let text = cia402().replacen(
        "at_stop = \"shutdown\"",
        "at_stop = \"shutdown\"\nstatus_fault = 0x10008\nstatus_warning = 0x88\nstatus_required = 0x1008",
        1,
    );
    let (code, _, err) = check(&text, None);
    assert_eq!(code, 1, "{err}");
    for needle in [
        "drive.status_fault = 0x10008: must fit the 16-bit status (mask 0xffff)",
        "drive.status_warning = 0x88: shares bits 0x8 with status_fault 0x10008",
        "drive.status_required = 0x1008: shares bits 0x8 with status_fault 0x10008: a required bit would always fault",
    ] {
        assert!(err.contains(needle), "{needle}: {err}");
    }
    let text = format!("{}\n[drive]\nstatus_warning = 0x100\n", example());
    let (_, _, err) = check(&text, None);
    assert!(
        err.contains("drive.status_warning = 0x100: must fit the 8-bit status (mask 0xff)"),
        "{err}"
    );
}

#[test]
fn the_fault_scope_is_arm_unless_asked_and_named_in_words() {
    let (code, out, err) = check(&example(), None);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("fault scope: arm (a fault on any joint stops every joint"),
        "{out}"
    );
    let text = example().replacen("fault_scope = \"arm\"", "fault_scope = \"joint\"", 1);
    let (_, out, _) = check(&text, None);
    assert!(
        out.contains("fault scope: joint (a fault stops its own joint only)"),
        "{out}"
    );
    let text = example().replacen("fault_scope = \"arm\"", "fault_scope = \"axis\"", 1);
    let (code, _, err) = check(&text, None);
    assert_eq!(code, 1);
    assert!(
        err.contains("realtime.fault_scope = \"axis\": must be \"arm\""),
        "{err}"
    );
}

/// The bus budget against a hand calculation (worst-case stuffing; see
/// src/config/budget.rs): config/cia402.toml at 1 Mbit/s, FD data at
/// 2 Mbit/s, 1 kHz. Classic frames, 11-bit ids, 47 + 8n + ⌊(33 + 8n)/4⌋
/// bits: SYNC (0 bytes) 55, RPDO (4) 95, TPDO state (8) 135, TPDO
/// velocity (4) 95, status (8) 135, the heartbeat (1) 65 every 100
/// cycles; the 16-byte FD force frame 33 bits at 1 Mbit/s and 194 at
/// 2 Mbit/s, 130 µs. 645.65 µs of 1000: 65 %.
#[test]
fn the_bus_load_is_the_worst_case_and_a_full_bus_is_refused() {
    let at = |rates: &str| cia402().replacen("fd = true ", &format!("{rates}\nfd = true "), 1);
    let (code, out, err) = check(&at("bitrate = 1000000\ndata_bitrate = 2000000"), None);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains(
            "bus load: 65 % of 1 / 2 Mbit/s at 1000 Hz, worst case (limit 80 %; 7 frames a cycle"
        ),
        "{out}"
    );
    // At 500 kbit/s the classic frames take twice as long: 1193.65 µs.
    let (code, _, err) = check(&at("bitrate = 500000\ndata_bitrate = 2000000"), None);
    assert_eq!(code, 1);
    assert!(
        err.contains("bus.load_max_percent = 80: one cycle's frames take 119 % of the 0.001 s period")
            && err.contains("the longest: joint: status 270.0 µs, joint: TPDO (state) 270.0 µs, joint: RPDO 190.0 µs"),
        "{err}"
    );
    // The limit is the user's: 65 % is too much under 60.
    let (code, _, err) = check(
        &at("bitrate = 1000000\ndata_bitrate = 2000000\nload_max_percent = 60"),
        None,
    );
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("bus.load_max_percent = 60: one cycle's frames take 65 %"),
        "{err}"
    );
    // Without a bit rate (vcan), nothing to check.
    let (_, out, _) = check(&cia402(), None);
    assert!(
        out.contains("bus load: not checked (no bus.bitrate)"),
        "{out}"
    );
    // The rates themselves.
    let (_, _, err) = check(&at("bitrate = 2000000\ndata_bitrate = 1000000"), None);
    assert!(
        err.contains("bus.bitrate = 2000000: must be 10000 … 1000000"),
        "{err}"
    );
    assert!(
        err.contains("bus.data_bitrate = 1000000: CAN FD's data phase"),
        "{err}"
    );
}

/// The offline tools on a file with several joints: they say which joints
/// there are and take `--joint`.
#[test]
fn the_tools_take_one_joint_of_several_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let arm = dir.path().join("arm.toml");
    std::fs::write(&arm, two_joints(0x100)).unwrap();
    let exp1 = Path::new(ROOT).join("config/scenarios/exp1.toml");
    let csv = dir.path().join("out.csv");
    let tbac = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_tbac"))
            .args(args)
            .args(["--config", arm.to_str().unwrap()])
            .args(["--scenario", exp1.to_str().unwrap()])
            .output()
            .unwrap();
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let csv_arg = csv.to_str().unwrap();
    let (ok, err) = tbac(&["sim", "--csv", csv_arg]);
    assert!(!ok);
    assert!(
        err.contains("the file has the joints \"shoulder\", \"elbow\": choose one with --joint"),
        "{err}"
    );
    let (ok, err) = tbac(&["sim", "--csv", csv_arg, "--joint", "knee"]);
    assert!(!ok);
    assert!(
        err.contains("--joint \"knee\": no such joint; the file has \"shoulder\", \"elbow\""),
        "{err}"
    );
    let (ok, err) = tbac(&["sim", "--csv", csv_arg, "--joint", "elbow"]);
    assert!(ok, "{err}");
    assert!(std::fs::read_to_string(&csv).unwrap().lines().count() > 1000);
    // The demo runs every joint, or the one named.
    let plot = dir.path().join("demo.svg");
    let demo = ["demo", "--csv", csv_arg, "--plot", plot.to_str().unwrap()];
    // The joints in the telemetry's last column.
    let joints = || {
        let text = std::fs::read_to_string(&csv).unwrap();
        let names: std::collections::BTreeSet<String> = text
            .lines()
            .skip(1)
            .filter_map(|l| l.rsplit(',').next().map(str::to_owned))
            .collect();
        names.into_iter().collect::<Vec<_>>()
    };
    let (ok, err) = tbac(&demo);
    assert!(ok, "{err}");
    assert_eq!(joints(), ["elbow", "shoulder"]);
    let (ok, err) = tbac(&[&demo[..], &["--joint", "shoulder"]].concat());
    assert!(ok, "{err}");
    assert_eq!(joints(), ["shoulder"]);
    let (ok, err) = tbac(&[&demo[..], &["--joint", "knee"]].concat());
    assert!(!ok);
    assert!(
        err.contains(
            "--joint \"knee\": no such joint; the configuration has \"shoulder\", \"elbow\""
        ),
        "{err}"
    );
}

/// Runs the checker on a shipped file (its DBCs beside it).
fn check_shipped(path: &str) -> (i32, String, String) {
    check_file(&Path::new(ROOT).join(path))
}

#[test]
fn the_vendor_examples_are_valid_and_print_every_frame_they_send() {
    let (code, out, err) = check_shipped("config/examples/odrive.toml");
    assert_eq!(code, 0, "{err}");
    for line in [
        "drive at_start[0]: Axis0_Clear_Errors: 0x018 []",
        "drive at_start[1]: Axis0_Set_Controller_Mode (Control_Mode = 1, Input_Mode = 1): 0x00B [01 00 00 00 01 00 00 00]",
        "drive at_start[2]: Axis0_Set_Axis_State (Axis_Requested_State = 8): 0x007 [08 00 00 00 00 00 00 00]; awaits Axis0_Heartbeat with Axis_Error = 0, Axis_State = 8 within 1 s",
        "drive each_cycle[0]: Axis0_Get_Encoder_Estimates (RTR): 0x009 RTR, length 8",
        "drive on_fault[0]: Axis0_Set_Axis_State (Axis_Requested_State = 1): 0x007 [01 00 00 00 00 00 00 00]",
        "drive watches Axis0_Heartbeat (0x001): at most 175 cycles apart; Axis_Error fault 0xffffffff",
        "sensor each_cycle[0]: Request (Command = 2): 0x200 [02]",
        "sensor tare[0]: Request (Command = 4): 0x200 [04]",
        "frame encoder: id 0x009 8 bytes [position 0|32@1 f32 (6.283185307179586,0)",
        "frame force_b: id 0x206 8 bytes [force 16|16@1- (0.001,0), status 32|16@1+ (1,0), counter 48|16@1+ (1,0)]",
        "8 frames a cycle",
    ] {
        assert!(out.contains(line), "{line}: {out}");
    }
    let (code, out, err) = check_shipped("config/examples/ati-netft.toml");
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("sensor status bits: fault 0xffff"), "{out}");
}

/// config/examples/odrive.toml in a scratch directory with its DBCs, with
/// `from` replaced by `to`: the checker's exit code and stderr.
fn odrive_with(from: &str, to: &str) -> (i32, String) {
    let dir = tempfile::tempdir().unwrap();
    let text = odrive_example(dir.path());
    assert!(text.contains(from), "no {from:?}");
    let path = dir.path().join("odrive.toml");
    std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
    let (code, _, err) = check_file(&path);
    (code, err)
}

#[test]
fn device_frames_and_watches_are_refused_by_key_when_wrong() {
    for (from, to, needle) in [
        (
            "Axis_Requested_State = 8\nexpect",
            "Axis_Requested_Stat = 8\nexpect",
            "drive.commands.at_start[2].Axis_Requested_Stat = 8: message \"Axis0_Set_Axis_State\" has no signal \"Axis_Requested_Stat\"",
        ),
        (
            "message = \"Axis0_Clear_Errors\"",
            "message = \"Clear_Errors\"",
            "drive.commands.at_start[0].message = \"Clear_Errors\": no message \"Clear_Errors\" in the DBC",
        ),
        (
            "trigger = \"timer\"",
            "trigger = \"frame\"",
            "drive.commands.each_cycle = frames: are sent at the tick: they need realtime.trigger = \"timer\"",
        ),
        (
            "timeout_s = 1.0",
            "timeout_s = 0.0",
            "drive.commands.at_start[2].timeout_s = 0: must be > 0 and <= 600 [s]",
        ),
        (
            "Axis_State = { equal = 8 }",
            "Axis_State = { equal = 256 }",
            "drive.watch[0].Axis_State.equal = 0x100: must fit the 8-bit signal (mask 0xff)",
        ),
        (
            "Axis_State = { equal = 8 }",
            "Axis_State = {}",
            "drive.watch[0].Axis_State = {}: says nothing",
        ),
        (
            "Command = 2",
            "Command = 256",
            "sensor.commands.each_cycle[0].Command = 256: outside what the signal carries, [0, 255]",
        ),
        (
            "[[sensor.commands.tare]]",
            "[[drive.commands.tare]]",
            "drive.commands.tare = frames: a tare is a sensor's",
        ),
        (
            "message = \"Axis0_Get_Encoder_Estimates\"\nrtr = true",
            "id = 0x009\nrtr = true\ndata = [1]",
            "drive.commands.each_cycle[0].data = given: a remote frame carries no data",
        ),
        (
            "status_fault = 0xFFFF",
            "status_fault = 0x1FFFF",
            "sensor.status_fault = 0x1ffff: must fit the 16-bit status (mask 0xffff)",
        ),
    ] {
        let (code, err) = odrive_with(from, to);
        assert_eq!(code, 1, "{to}: {err}");
        assert!(err.contains(needle), "{to}: {needle}: {err}");
    }
}

#[test]
fn a_force_split_between_two_frames_is_taken_from_a_dbc() {
    // As a Robotous RFT's frames: big-endian int16 values, the fourth (Tz
    // here) split between the last byte of A and the first of B.
    let dbc = r#"VERSION ""
NS_ :
BS_:
BU_: Sensor Master
BO_ 1 RFT_A: 8 Sensor
 SG_ Fx : 7|16@0- (0.02,0) [0|0] "N" Master
 SG_ Fy : 23|16@0- (0.02,0) [0|0] "N" Master
 SG_ Fz : 39|16@0- (0.02,0) [0|0] "N" Master
 SG_ Tz_hi : 63|8@0+ (1,0) [0|0] "" Master
BO_ 2 RFT_B: 8 Sensor
 SG_ Tz_lo : 7|8@0+ (1,0) [0|0] "" Master
 SG_ Tx : 15|16@0- (0.0005,0) [0|0] "Nm" Master
 SG_ Ty : 31|16@0- (0.0005,0) [0|0] "Nm" Master
"#;
    let tables = "[frames.force]\nmessage = \"RFT_A\"\n[frames.force_b]\nmessage = \"RFT_B\"\n\
         [frames.force_split]\nhigh = \"Tz_hi\"\nlow = \"Tz_lo\"\nscale = 0.0005\n";
    let text = format!(
        "{}\n{tables}",
        example().replacen(
            "id_offset = 0 ",
            &format!(
                "dbc = [\"drive.dbc\", {:?}]\nid_offset = 0 ",
                format!("{ROOT}/config/tbac.dbc")
            ),
            1
        )
    );
    let (code, out, err) = check(&text, Some(dbc));
    assert_eq!(code, 0, "{err}");
    for line in [
        "frame force: id 0x001 8 bytes [force_bits 63|8@0+ (1,0)]",
        "frame force_b: id 0x002 8 bytes [force_bits 7|8@0+ (1,0)]",
    ] {
        assert!(out.contains(line), "{line}: {out}");
    }
    // A signal that is not there, and a split without a DBC.
    let (code, _, err) = check(
        &text.replacen("low = \"Tz_lo\"", "low = \"Tz_low\"", 1),
        Some(dbc),
    );
    assert_eq!(code, 1);
    assert!(
        err.contains("no signal \"Tz_low\" in message \"RFT_B\""),
        "{err}"
    );
    let (code, _, err) = check(&format!("{}\n{tables}", example()), None);
    assert_eq!(code, 1);
    assert!(
        err.contains("frames.force_split = a table: names signals of a DBC: needs frames.dbc"),
        "{err}"
    );
}

#[test]
fn max_delta_counter_is_bounded_by_the_second_force_frames_counter_too() {
    // Issue 21.4 / 20.3: the ODrive/Net F/T example's only counter is
    // SampleB's 16-bit sample number; 65535 would take a frame one period
    // old as 65534 lost samples.
    let (code, err) = odrive_with(
        "dbc = [\"odrive.dbc\"",
        "max_delta_counter = 65535\ndbc = [\"odrive.dbc\"",
    );
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains(
            "frames.max_delta_counter = 65535: must be 1 … 32767 (below half the range of frames.force_b's 16-bit counter)"
        ),
        "{err}"
    );
    let (code, err) = odrive_with(
        "dbc = [\"odrive.dbc\"",
        "max_delta_counter = 32767\ndbc = [\"odrive.dbc\"",
    );
    assert_eq!(code, 0, "{err}");
    // The sample number narrowed to 4 bits: 15 would take 1, 2, 3, 4, 3, 2
    // (replays after 4); 7 is the largest step.
    let dir = tempfile::tempdir().unwrap();
    let text = odrive_example(dir.path()).replacen(
        "dbc = [\"odrive.dbc\"",
        "max_delta_counter = 15\ndbc = [\"odrive.dbc\"",
        1,
    );
    let dbc = std::fs::read_to_string(dir.path().join("ati-netft.dbc")).unwrap();
    let narrowed = dbc.replacen("SampleNumber : 48|16@1+", "SampleNumber : 48|4@1+", 1);
    assert_ne!(dbc, narrowed);
    std::fs::write(dir.path().join("ati-netft.dbc"), narrowed).unwrap();
    let path = dir.path().join("odrive.toml");
    std::fs::write(&path, text).unwrap();
    let (code, _, err) = check_file(&path);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("max_delta_counter = 15: must be 1 … 7 (below half the range of frames.force_b's 4-bit counter)"),
        "{err}"
    );
}

/// The ODrive example in a scratch directory, with `dbc_edit` applied to
/// its odrive.dbc and `from` replaced by `to` in the example: loaded.
fn odrive_loaded(
    dbc_edit: impl Fn(String) -> String,
    from: &str,
    to: &str,
) -> Result<tbac::config::DaemonConfig, ConfigError> {
    let dir = tempfile::tempdir().unwrap();
    let text = odrive_example(dir.path());
    assert!(text.contains(from), "no {from:?}");
    let dbc_path = dir.path().join("odrive.dbc");
    let dbc = std::fs::read_to_string(&dbc_path).unwrap();
    std::fs::write(&dbc_path, dbc_edit(dbc)).unwrap();
    let path = dir.path().join("odrive.toml");
    std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
    load_daemon(&path)
}

#[test]
fn crc8_h2f_seals_commands_and_checks_watched_messages_too() {
    use tbac::wire::{CrcKind, E2e, Frame};
    // Issue 21.3: an 8-bit CRC in the on_fault command's message and in
    // the watched heartbeat; frames.crc8 = "h2f" must hold for both.
    let with_crcs = |d: String| {
        d.replacen(
            " SG_ Controller_Error_Flag : 56|1@1+ (1,0) [0|1] \"\" Master\n SG_ Trajectory_Done_Flag : 63|1@1+ (1,0) [0|1] \"\" Master\n",
            " SG_ Axis0_HeartbeatCrc : 56|8@1+ (1,0) [0|255] \"\" Master\n",
            1,
        )
        .replacen(
            " SG_ Axis_Requested_State : 0|32@1+ (1,0) [0|4294967295] \"\" ODrive_Axis0\n",
            " SG_ Axis_Requested_State : 0|32@1+ (1,0) [0|4294967295] \"\" ODrive_Axis0\n SG_ Axis0_Set_Axis_StateCrc : 56|8@1+ (1,0) [0|255] \"\" ODrive_Axis0\n",
            1,
        )
    };
    let config = odrive_loaded(
        with_crcs,
        "dbc = [\"odrive.dbc\"",
        "crc8 = \"h2f\"\ndbc = [\"odrive.dbc\"",
    )
    .unwrap();
    let j = &config.joints[0];
    let h2f = E2e {
        kind: CrcKind::Crc8H2f,
        offset: 7,
    };
    let j1850 = E2e {
        kind: CrcKind::Crc8SaeJ1850,
        offset: 7,
    };
    let on_fault = &j.drive_device.commands.on_fault[0].frame;
    assert_eq!(h2f.check(on_fault.id, on_fault.payload()), Ok(()));
    assert!(j1850.check(on_fault.id, on_fault.payload()).is_err());
    let mut watch = j.drive_device.watch[0].clone();
    let heartbeat = |e: E2e| {
        let mut p = [0, 0, 0, 0, 8, 0, 0, 0];
        e.seal(watch.msg.id, &mut p);
        Frame::new(watch.msg.id, &p).unwrap()
    };
    let (good, bad) = (heartbeat(h2f), heartbeat(j1850));
    assert_eq!(watch.feed(&good), Some(Ok(())));
    assert!(matches!(
        watch.feed(&bad),
        Some(Err(tbac::wire::WireError::Crc { .. }))
    ));
    // The start's awaited reply is the same heartbeat, checked the same way.
    let (expect, _) = j.drive_device.commands.at_start[2].expect.clone().unwrap();
    assert!(expect.matches(&good) && !expect.matches(&bad));
}

#[test]
fn device_frames_and_sync_id_are_validated_like_the_layouts() {
    // Issue 21.8. A 12-byte DBC message sent on_fault on classic CAN.
    let long = |d: String| {
        d.replacen(
            "BO_ 7 Axis0_Set_Axis_State: 8",
            "BO_ 7 Axis0_Set_Axis_State: 12",
            1,
        )
    };
    let err = odrive_loaded(long, "fd = false", "fd = false").unwrap_err();
    assert!(
        err.to_string().contains(
            "drive.commands.on_fault[0].message = \"Axis0_Set_Axis_State\" (12 bytes): longer than 8 bytes: needs bus.fd = true"
        ),
        "{err}"
    );
    // A raw frame too long for the bus.
    let (code, err) = odrive_with(
        "message = \"Axis0_Set_Axis_State\"\nAxis_Requested_State = 1\n[[drive.commands.at_stop]]",
        "id = 0x300\ndata = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]\n[[drive.commands.at_stop]]",
    );
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains(
            "drive.commands.on_fault[0].data = 12 bytes: longer than 8 bytes: needs bus.fd = true"
        ),
        "{err}"
    );
    // A watched signal past its message: the DBC is refused, as cantools
    // refuses it.
    let short = |d: String| d.replacen("BO_ 1 Axis0_Heartbeat: 8", "BO_ 1 Axis0_Heartbeat: 4", 1);
    let err = odrive_loaded(short, "fd = false", "fd = false").unwrap_err();
    assert!(
        err.to_string()
            .contains("The signal Axis_State does not fit in message Axis0_Heartbeat"),
        "{err}"
    );
    // A SYNC id wider than 11 bits.
    refused(
        "sync_id = 0x080",
        "sync_id = 0x900",
        "frames.sync_id = 0x900: does not fit its width",
    );
}

#[test]
fn crc_signals_not_named_message_crc_warn() {
    // Issue 21 (smaller): a vendor's `EncoderCRC` or `Checksum` leaves the
    // message unprotected (only `<message>Crc` is sealed and checked).
    let lookalikes = |d: String| {
        d.replacen(
            " SG_ Axis_Requested_State : 0|32@1+ (1,0) [0|4294967295] \"\" ODrive_Axis0\n",
            " SG_ Axis_Requested_State : 0|32@1+ (1,0) [0|4294967295] \"\" ODrive_Axis0\n SG_ Axis_State_CRC : 56|8@1+ (1,0) [0|255] \"\" ODrive_Axis0\n",
            1,
        )
        .replacen(
            "BO_ 14 Axis0_Set_Input_Torque: 8 Master\n",
            "BO_ 14 Axis0_Set_Input_Torque: 8 Master\n SG_ Checksum : 56|8@1+ (1,0) [0|255] \"\" ODrive_Axis0\n",
            1,
        )
    };
    let config = odrive_loaded(lookalikes, "fd = false", "fd = false").unwrap();
    let warnings = config.warnings.join("\n");
    for needle in [
        "frames.torque: message \"Axis0_Set_Input_Torque\" has a signal \"Checksum\" that looks like a CRC, but only a signal named \"Axis0_Set_Input_TorqueCrc\" is sealed and checked",
        "drive.commands.at_start[2]: message \"Axis0_Set_Axis_State\" has a signal \"Axis_State_CRC\" that looks like a CRC",
        "drive.commands.on_fault[0]: message \"Axis0_Set_Axis_State\" has a signal \"Axis_State_CRC\"",
    ] {
        assert!(warnings.contains(needle), "{needle}: {warnings}");
    }
    // The shipped example has none.
    let config = odrive_loaded(|d| d, "fd = false", "fd = false").unwrap();
    assert!(
        !config
            .warnings
            .iter()
            .any(|w| w.contains("looks like a CRC")),
        "{:?}",
        config.warnings
    );
}

#[test]
fn a_value_table_that_contradicts_a_watched_signals_bits_warns() {
    // Issue 21.10, second half: ODrive's VAL_ calls 64 "MOTOR_FAILED";
    // a fault mask of bit 0 alone lets it pass.
    let config = odrive_loaded(
        |d| d,
        "Axis_Error = { fault = 0xFFFFFFFF }",
        "Axis_Error = { fault = 0x1 }",
    )
    .unwrap();
    let warnings = config.warnings.join("\n");
    assert!(
        warnings.contains(
            "drive.watch[0].Axis_Error: the DBC's VAL_ calls Axis0_Heartbeat.Axis_Error = 64 \"MOTOR_FAILED\", but the configured bits let it pass (fault 0x1, required 0x0)"
        ),
        "{warnings}"
    );
    // `equal = 1` makes 0 "NONE" a fault.
    let config = odrive_loaded(
        |d| d,
        "Axis_Error = { fault = 0xFFFFFFFF }",
        "Axis_Error = { equal = 1 }",
    )
    .unwrap();
    let warnings = config.warnings.join("\n");
    assert!(
        warnings.contains("Axis0_Heartbeat.Axis_Error = 0 \"NONE\", but the configured bits make it a fault (fault 0x0, required 0x0, equal 1)"),
        "{warnings}"
    );
    // The shipped example agrees with its tables.
    let config = odrive_loaded(|d| d, "fd = false", "fd = false").unwrap();
    assert!(
        !config.warnings.iter().any(|w| w.contains("VAL_")),
        "{:?}",
        config.warnings
    );
}
