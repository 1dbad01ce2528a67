//! The shipped unit passes `systemd-analyze verify` with no complaint.

// Helpers outside #[test] functions unwrap too: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::process::Command;

#[test]
fn the_unit_verifies_cleanly() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let unit = std::fs::read_to_string(root.join("systemd/tbacd.service")).unwrap();
    // verify checks that the executables exist: point it at the built one.
    let unit = unit.replace("/usr/local/bin/tbacd", env!("CARGO_BIN_EXE_tbacd"));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tbacd.service");
    std::fs::write(&path, unit).unwrap();
    let out = Command::new("systemd-analyze")
        .arg("verify")
        .arg(&path)
        .output()
        .expect("systemd-analyze is needed (Debian: apt-get install systemd)");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    // verify reports unknown keys and bad values as warnings, exit 0.
    let complaints: Vec<&str> = err
        .lines()
        .filter(|l| l.contains("tbacd.service"))
        .collect();
    assert!(complaints.is_empty(), "{err}");
}

#[test]
fn the_network_files_name_their_interfaces() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("systemd");
    let can0 = std::fs::read_to_string(root.join("80-can0.network")).unwrap();
    assert!(can0.contains("Name=can0") && can0.contains("BitRate=") && can0.contains("FDMode=yes"));
    let vcan = std::fs::read_to_string(root.join("80-vcan0.netdev")).unwrap();
    assert!(vcan.contains("Kind=vcan") && vcan.contains("MTUBytes=72"));
}
