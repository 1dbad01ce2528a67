//! Review of the DBC reading (issue 21's fixes, their neighbours): each
//! file is also read by cantools, the field's reference reader, through
//! tests/dbc_cantools.py; tbac refuses what cantools refuses or reads
//! otherwise.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use serde_json::{Value, json};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use tbac::wire::dbc;

#[path = "support/examples.rs"]
mod examples;

/// A DBC of `messages` after a minimal header, written to a file of the
/// test's own.
fn file(name: &str, messages: &str) -> (PathBuf, String) {
    let text = format!("VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n{messages}");
    let dir = std::env::temp_dir().join(format!("tbac-review-wire-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, &text).unwrap();
    (path, text)
}

/// cantools' answer about `dbc` (no frames): `{"error": …}` or its
/// messages.
fn cantools(dbc: &Path) -> Value {
    let mut child = Command::new("python3")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/dbc_cantools.py"))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3 with cantools is required (.ci/run installs it)");
    let ask = json!({"dbc": dbc, "frames": []});
    child
        .stdin
        .take()
        .unwrap()
        .write_all(ask.to_string().as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn a_29_bit_id_without_the_flag_is_refused_after_another_statement_on_its_line() {
    // The parser takes statements one after another on a line: `Big`
    // would be read as 0x400, another device's frame.
    let (path, text) = file(
        "same_line.dbc",
        "BO_ 272 Encoder: 8 A\n SG_ Position : 0|32@1- (1,0) [0|0] \"\" A BO_ 217056256 Big: 8 A\n SG_ X : 0|8@1+ (1,0) [0|0] \"\" A\n",
    );
    let theirs = cantools(&path);
    let theirs = theirs["error"].as_str().unwrap_or_default();
    let ours = dbc::check(&text).unwrap_err().to_string();
    assert_eq!(
        ours,
        "Standard frame id 0xcf00400 is more than 11 bits in message Big"
    );
    assert!(theirs.contains(&ours), "{ours:?} vs {theirs:?}");
    // A comment or string that says `BO_ 217056256 X:` is not a message.
    let (path, text) = file(
        "in_comment.dbc",
        "BO_ 272 Encoder: 8 A\n SG_ Position : 0|32@1- (1,0) [0|0] \"\" A\n\n// BO_ 217056256 Old: 8 A\nCM_ BO_ 272 \"was \\\"BO_ 217056256 Big: 8 A\\\"\";\n",
    );
    assert!(cantools(&path).get("error").is_none());
    dbc::check(&text).unwrap();
}

#[test]
fn a_value_type_or_table_for_no_defined_message_is_refused_as_cantools_does() {
    // 65808 is 0x10110: no message; the parser cut it to 0x110, so tbac
    // read Encoder.Position as a float64 (cantools: "unused SIG_VALTYPE_
    // entries"), and a VAL_ of 0x10140 as Status.State's table.
    for (name, entry, words) in [
        (
            "valtype.dbc",
            "SIG_VALTYPE_ 65808 Position : 2;",
            "unused SIG_VALTYPE_ entries in DBC: SIG_VALTYPE_ 65808 Position",
        ),
        (
            "val.dbc",
            "VAL_ 65808 Position 2 \"running\" ;",
            "unused VAL_ entries in DBC: VAL_ 65808 Position",
        ),
        (
            "val_signal.dbc",
            "VAL_ 272 Nope 2 \"running\" ;",
            "unused VAL_ entries in DBC: VAL_ 272 Nope",
        ),
    ] {
        let (path, text) = file(
            name,
            &format!(
                "BO_ 272 Encoder: 8 A\n SG_ Position : 0|64@1- (1,0) [0|0] \"\" A\n\n{entry}\n"
            ),
        );
        let theirs = cantools(&path);
        let theirs = theirs["error"].as_str().unwrap_or_default();
        let head = words.split(':').next().unwrap();
        assert!(theirs.contains(head), "{name}: cantools says {theirs:?}");
        let ours = dbc::check(&text).unwrap_err().to_string();
        assert!(ours.starts_with(words), "{name}: {ours}");
        let m = dbc::message(&[text], "Encoder");
        assert!(m.is_err(), "{name}: {m:?}");
    }
    // The entries of a defined message and signal, extended ids included,
    // are read.
    let (path, text) = file(
        "used.dbc",
        "BO_ 2364539905 Ext: 8 A\n SG_ F : 0|32@1- (1,0) [0|0] \"\" A\n\nSIG_VALTYPE_ 2364539905 F : 1;\nVAL_ 2364539905 F 0 \"zero\" ;\n",
    );
    assert!(cantools(&path).get("error").is_none());
    dbc::check(&text).unwrap();
}

#[test]
fn overlapping_signals_are_refused_as_cantools_does_but_between_pages() {
    // A watched `Fault` inside the position: both read from one byte.
    for (name, signals, words) in [
        (
            "overlap.dbc",
            " SG_ Position : 0|32@1- (1,0) [0|0] \"\" A\n SG_ Fault : 24|8@1+ (1,0) [0|0] \"\" A\n",
            "The signals Fault and Position are overlapping in message Encoder",
        ),
        (
            "page_overlap.dbc",
            " SG_ Page M : 0|8@1+ (1,0) [0|0] \"\" A\n SG_ P0 m0 : 8|32@1- (1,0) [0|0] \"\" A\n SG_ Plain : 32|8@1+ (1,0) [0|0] \"\" A\n",
            "The signals Plain and P0 are overlapping in message Encoder",
        ),
    ] {
        let (path, text) = file(name, &format!("BO_ 272 Encoder: 8 A\n{signals}"));
        let theirs = cantools(&path);
        let theirs = theirs["error"].as_str().unwrap_or_default();
        assert!(theirs.contains(words), "{name}: cantools says {theirs:?}");
        assert_eq!(dbc::check(&text).unwrap_err().to_string(), words, "{name}");
    }
    // Pages of a multiplexer share their bits.
    let (path, text) = file(
        "pages.dbc",
        "BO_ 272 Encoder: 8 A\n SG_ Page M : 0|8@1+ (1,0) [0|0] \"\" A\n SG_ P0 m0 : 8|32@1- (1,0) [0|0] \"\" A\n SG_ P1 m1 : 8|32@1- (1,0) [0|0] \"\" A\n SG_ Plain : 48|8@1+ (1,0) [0|0] \"\" A\n",
    );
    assert!(cantools(&path).get("error").is_none());
    dbc::check(&text).unwrap();
}

#[test]
fn two_messages_of_one_id_are_refused_naming_both() {
    // cantools keeps the last for the id: a frame of 0x110 is `Other`'s
    // temperature to it, `Encoder`'s position to tbac.
    let (path, text) = file(
        "dupid.dbc",
        "BO_ 272 Encoder: 8 A\n SG_ Position : 0|32@1- (1,0) [0|0] \"\" A\n\nBO_ 272 Other: 8 A\n SG_ Temp : 0|16@1- (1,0) [0|0] \"\" A\n",
    );
    let theirs = cantools(&path);
    assert_eq!(theirs["messages"]["Other"]["id"], json!(0x110), "{theirs}");
    assert_eq!(
        dbc::check(&text).unwrap_err().to_string(),
        "message id 0x110 is used twice in one DBC file (Encoder and Other): a reader by id reads one as the other (cantools keeps the last); give each its own"
    );
    // A standard and an extended 0x110 are two identifiers.
    let (_, text) = file(
        "two_kinds.dbc",
        "BO_ 272 Encoder: 8 A\n SG_ Position : 0|32@1- (1,0) [0|0] \"\" A\n\nBO_ 2147483920 Other: 8 A\n SG_ Temp : 0|16@1- (1,0) [0|0] \"\" A\n",
    );
    dbc::check(&text).unwrap();
}

/// `config/arm3.toml` on its own clock, with `sync_id` set per joint
/// (`None`: left out) by name.
fn arm_on_a_timer(syncs: [Option<&str>; 3]) -> String {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(root.join("config/arm3.toml")).unwrap();
    let mut text = text.replacen("trigger = \"frame\" ", "trigger = \"timer\" ", 1);
    for (offset, sync) in ["0x000", "0x100", "0x200"].iter().zip(syncs) {
        if let Some(id) = sync {
            let line = format!("id_offset = {offset}");
            assert!(text.contains(&line), "{line}");
            text = text.replacen(&line, &format!("sync_id = {id}\n{line}"), 1);
        }
    }
    text
}

#[test]
fn every_joint_must_take_the_one_sync_the_daemon_sends() {
    let validate = |text: &str| {
        tbac::config::RawDaemon::parse(text).unwrap().validate(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("config")
                .as_path(),
        )
    };
    // The same SYNC for all, or none: as before.
    validate(&arm_on_a_timer([None, None, None])).unwrap();
    validate(&arm_on_a_timer([
        Some("0x080"),
        Some("0x080"),
        Some("0x080"),
    ]))
    .unwrap();
    // The loop sends the first joint's SYNC only: the elbow's 0x081 (or a
    // SYNC for the elbow alone) would never go out, and its drive, which
    // answers a SYNC, would never send a sample.
    for syncs in [
        [Some("0x080"), Some("0x081"), Some("0x080")],
        [None, Some("0x080"), None],
    ] {
        let e = validate(&arm_on_a_timer(syncs)).unwrap_err();
        assert!(
            e.iter().any(|e| e.contains("frames.sync_id")
                && e.contains("elbow")
                && e.contains("one SYNC")),
            "{syncs:?}: {e:?}"
        );
    }
}

#[test]
fn in_lock_step_no_sync_is_sent_and_the_joints_sync_ids_may_differ() {
    // "frame" sends no SYNC: nothing awaits one.
    let text = arm_on_a_timer([None, Some("0x081"), None]).replacen(
        "trigger = \"timer\" ",
        "trigger = \"frame\" ",
        1,
    );
    tbac::config::RawDaemon::parse(&text)
        .unwrap()
        .validate(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("config")
                .as_path(),
        )
        .unwrap();
}

/// `config/tbacd.toml` reading its layout from `dbc` (tbac.dbc changed).
fn validate_with_dbc(name: &str, dbc: &str) -> Result<tbac::config::DaemonConfig, Vec<String>> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let (path, _) = file(name, "");
    std::fs::write(&path, dbc).unwrap();
    let text = std::fs::read_to_string(root.join("config/tbacd.toml"))
        .unwrap()
        .replacen(
            "id_offset = 0 ",
            &format!("dbc = {:?}\nid_offset = 0 ", path.display().to_string()),
            1,
        );
    tbac::config::RawDaemon::parse(&text)
        .unwrap()
        .validate(root.join("config").as_path())
}

#[test]
fn the_status_signals_must_carry_every_code_the_daemon_writes() {
    let shipped =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/tbac.dbc"))
            .unwrap();
    validate_with_dbc("status_ok.dbc", &shipped).unwrap();
    // A 1-bit state says 0, "starting", for the fault (2); a 4-bit fault
    // code says 4 (no fresh encoder sample) for 20 (another joint
    // faulted); a scaled or signed one reads otherwise.
    for (name, from, to, key) in [
        (
            "state_bit.dbc",
            " SG_ State : 0|8@1+ (1,0)",
            " SG_ State : 0|1@1+ (1,0)",
            "frames.status.state",
        ),
        (
            "code_nibble.dbc",
            " SG_ FaultCode : 8|8@1+ (1,0)",
            " SG_ FaultCode : 8|4@1+ (1,0)",
            "frames.status.fault_code",
        ),
        (
            "code_scaled.dbc",
            " SG_ FaultCode : 8|8@1+ (1,0)",
            " SG_ FaultCode : 8|8@1+ (0.5,0)",
            "frames.status.fault_code",
        ),
        (
            "code_signed.dbc",
            " SG_ FaultCode : 8|8@1+ (1,0)",
            " SG_ FaultCode : 8|5@1- (1,0)",
            "frames.status.fault_code",
        ),
    ] {
        assert!(shipped.contains(from), "{from}");
        let e = validate_with_dbc(name, &shipped.replacen(from, to, 1)).unwrap_err();
        assert!(
            e.iter().any(|e| e.starts_with(key) && e.contains("codes")),
            "{name}: {e:?}"
        );
    }
    // Five bits hold every fault code (up to 22).
    let five = shipped.replacen(
        " SG_ FaultCode : 8|8@1+ (1,0)",
        " SG_ FaultCode : 8|5@1+ (1,0)",
        1,
    );
    validate_with_dbc("code_five.dbc", &five).unwrap();
}

#[test]
fn a_split_force_pairs_by_counters_of_one_width_only() {
    // With a counter in both frames the halves pair by equal counters: an
    // 8-bit one in A and the 16-bit sample number in B agree only until
    // A's wraps (256 samples), and every sample after would be refused.
    let dir = std::env::temp_dir().join(format!("tbac-review-split-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = examples::odrive_example(&dir);
    let ati = dir.join("ati-netft.dbc");
    let dbc = std::fs::read_to_string(&ati).unwrap();
    let from = " SG_ Ty : 48|16@1- (0.001,0) [-32.768|32.767] \"Nm\" Master";
    assert!(dbc.contains(from));
    let validate = |b_bits: u8| {
        let with_a = dbc
            .replacen(
                from,
                " SG_ Ty : 48|8@1- (0.1,0) [-12.8|12.7] \"Nm\" Master\n SG_ SeqA : 56|8@1+ (1,0) [0|0] \"\" Master",
                1,
            )
            .replacen(
                " SG_ SampleNumber : 48|16@1+ (1,0) [0|65535]",
                &format!(" SG_ SampleNumber : 48|{b_bits}@1+ (1,0) [0|0]"),
                1,
            );
        std::fs::write(&ati, with_a).unwrap();
        let text = text.replacen(
            "message = \"SampleA\"",
            "message = \"SampleA\"\ncounter = \"SeqA\"",
            1,
        );
        tbac::config::RawDaemon::parse(&text)
            .unwrap()
            .validate(&dir)
    };
    let e = validate(16).unwrap_err();
    assert!(
        e.iter()
            .any(|e| e.starts_with("frames.force_b.counter") && e.contains("8 bits")),
        "{e:?}"
    );
    // Counters of one width pair for ever.
    validate(8).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
