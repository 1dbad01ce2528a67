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
