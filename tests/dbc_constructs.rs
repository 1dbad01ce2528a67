//! Every DBC construct cantools supports, read by tbac and by cantools (the
//! field's reference reader, asked through tests/dbc_cantools.py), with
//! what tbac does with each:
//!
//! | construct | tbac |
//! |---|---|
//! | plain signals, Intel and Motorola, signed, scaled | supported: equal to cantools on every sample frame |
//! | extended ids (`BO_` with bit 31) | supported: the 29-bit id, equal to cantools |
//! | a standard id over 11 bits | refused, in cantools' words |
//! | `SIG_VALTYPE_` float32 / float64 | supported: equal to cantools (non-finite values refused by tbac's decoder) |
//! | `VAL_` tables | read (raw values equal to cantools); those of signals tbac writes are checked against its codes |
//! | multiplexing (`M`, `m<n>`) | the multiplexer and plain signals supported; a multiplexed signal refused for every role, by name |
//! | extended multiplexing (`m<n>M`, `SG_MUL_VAL_`) | the same: loaded, its multiplexed signals refused by name |
//! | `BA_` frame formats (`VFrameFormat` CAN FD), other attributes | loaded; the attribute is not read: the message's length decides, and `bus.fd` must allow it |
//! | comments (`CM_`) | loaded, not read |
//! | a signal beyond its message | refused, in cantools' words |
//! | repeated message or signal names | refused naming both (cantools warns and keeps the last) |
//!
//! cantools is required: the test fails loudly without it (.ci/run
//! installs it before `cargo test`).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use serde_json::{Value, json};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use tbac::wire::dbc::{self, DbcError, Names};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/dbc")
        .join(name)
}

/// cantools' answer about `dbc` and `frames` (message name, payload).
fn cantools(dbc: &Path, frames: &[(&str, Vec<u8>)]) -> Value {
    let have = Command::new("python3")
        .args(["-c", "import cantools"])
        .status()
        .map(|s| s.success());
    assert!(
        matches!(have, Ok(true)),
        "python3 with cantools is required for this test: python3 -m pip install cantools (.ci/run installs it before cargo test)"
    );
    let ask = json!({
        "dbc": dbc,
        "frames": frames
            .iter()
            .map(|(m, d)| json!([m, d.iter().map(|b| format!("{b:02x}")).collect::<String>()]))
            .collect::<Vec<_>>(),
    });
    let mut child = Command::new("python3")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/dbc_cantools.py"))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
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

/// Deterministic sample payloads of `len` bytes (xorshift64).
fn samples(len: usize, n: usize, seed: u64) -> Vec<Vec<u8>> {
    let mut x = seed | 1;
    (0..n)
        .map(|_| {
            (0..len)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    (x >> 24) as u8
                })
                .collect()
        })
        .collect()
}

const MESSAGES: [&str; 6] = [
    "MuxEncoder",
    "ExtMux",
    "Extended",
    "Floats",
    "Valued",
    "FdFrame",
];

#[test]
fn every_construct_is_read_as_cantools_reads_it_or_refused_by_name() {
    let path = fixture("constructs.dbc");
    let text = std::fs::read_to_string(&path).unwrap();
    dbc::check(&text).unwrap();
    let texts = [text];
    let mut frames = Vec::new();
    for (i, name) in MESSAGES.iter().enumerate() {
        let m = dbc::message(&texts, name).unwrap();
        for (k, mut data) in samples(usize::from(m.msg.len), 48, 0x9E37_79B9 + i as u64)
            .into_iter()
            .enumerate()
        {
            // Every page of the multiplexers (cantools refuses a frame of a
            // page its DBC does not describe).
            match *name {
                "MuxEncoder" => data[0] = (k % 2) as u8,
                "ExtMux" => (data[0], data[1]) = (1, 2),
                _ => {}
            }
            frames.push((*name, data));
        }
    }
    let answer = cantools(&path, &frames);
    assert!(answer.get("error").is_none(), "{answer}");
    let mut compared = 0;
    for name in MESSAGES {
        let m = dbc::message(&texts, name).unwrap();
        let meta = &answer["messages"][name];
        assert_eq!(meta["id"], json!(m.msg.id.id), "{name}");
        assert_eq!(meta["extended"], json!(m.msg.id.extended), "{name}");
        assert_eq!(meta["length"], json!(m.msg.len), "{name}");
        let theirs: Vec<&str> = meta["multiplexed"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        for (signal, _, multiplexed) in &m.signals {
            assert_eq!(
                *multiplexed,
                theirs.contains(&signal.as_str()),
                "{name}.{signal}"
            );
            if *multiplexed {
                assert!(
                    matches!(m.signal(signal), Err(DbcError::Multiplexed { .. })),
                    "{name}.{signal} is refused"
                );
            }
        }
    }
    for ((name, data), decoded) in frames.iter().zip(answer["decoded"].as_array().unwrap()) {
        assert!(
            decoded.get("error").is_none(),
            "{name} {data:02x?}: {decoded}"
        );
        let m = dbc::message(&texts, name).unwrap();
        // Every signal tbac accepts, on every frame: equal to cantools.
        for (signal, _, _) in &m.signals {
            let Ok(s) = m.signal(signal) else { continue };
            let ours = s
                .with_range(f64::NEG_INFINITY, f64::INFINITY)
                .decode("sample", data);
            match (&decoded[signal.as_str()], ours) {
                // Equal to the last bits or so: cantools scales in its own
                // order of operations (-103817 × 0.001 is -103.817 there,
                // one ulp from tbac's product).
                (Value::Number(n), Ok(v)) => {
                    let theirs = n.as_f64().unwrap();
                    assert!(
                        (theirs - v).abs() <= 4.0 * f64::EPSILON * theirs.abs().max(v.abs()),
                        "{name}.{signal} {data:02x?}: {theirs} vs {v}"
                    );
                }
                // Non-finite: cantools gives it, tbac refuses it.
                (Value::String(_), Err(tbac::wire::WireError::NonFinite { .. })) => {}
                (theirs, ours) => panic!("{name}.{signal} {data:02x?}: {theirs} vs {ours:?}"),
            }
            compared += 1;
        }
    }
    assert!(compared > 600, "{compared}");

    // Extended ids serve as a layout's message; a multiplexed signal does
    // not, by name.
    let both = [texts[0].clone(), dbc::SHIPPED.to_owned()];
    let mut n = Names {
        encoder: [
            Some("Extended".into()),
            Some("IntelS".into()),
            None,
            None,
            None,
        ],
        ..Names::default()
    };
    let l = dbc::layouts(&both, &n, None).unwrap();
    assert!(l.encoder.msg.id.extended && l.encoder.msg.id.id == 0x0CF0_0401);
    n.encoder[0] = Some("MuxEncoder".into());
    n.encoder[1] = Some("Temperature".into());
    assert_eq!(
        dbc::layouts(&both, &n, None).unwrap_err().to_string(),
        "signal \"Temperature\" of message \"MuxEncoder\" is multiplexed (m…): tbac reads every frame of a message alike, so it cannot take a signal that only some pages carry; map a signal every frame carries"
    );
    // The multiplexer itself and the plain signals of a multiplexed
    // message are taken.
    n.encoder[0] = Some("ExtMux".into());
    n.encoder[1] = Some("Plain".into());
    assert!(dbc::layouts(&both, &n, None).is_ok());
    // VAL_ is read as written.
    assert_eq!(
        dbc::value_table(&texts, "Valued", "Mode"),
        [(0, "off".into()), (1, "on".into()), (2, "fault".into())]
    );
}

#[test]
fn files_cantools_refuses_are_refused_in_its_words() {
    for file in ["standard_id_too_wide.dbc", "signal_outside.dbc"] {
        let path = fixture(file);
        let ours = dbc::check(&std::fs::read_to_string(&path).unwrap())
            .unwrap_err()
            .to_string();
        let theirs = cantools(&path, &[]);
        let theirs = theirs["error"].as_str().unwrap_or_default();
        assert!(theirs.contains(&ours), "{file}: {ours:?} vs {theirs:?}");
    }
    // Repeated names: cantools keeps the last (with a warning), a reader
    // keeping the first would read another frame: refused.
    let path = fixture("duplicate_names.dbc");
    let theirs = cantools(&path, &[]);
    assert_eq!(
        theirs["messages"]["Encoder"]["id"],
        json!(0x111),
        "{theirs}"
    );
    assert_eq!(
        dbc::check(&std::fs::read_to_string(&path).unwrap())
            .unwrap_err()
            .to_string(),
        "message name \"Encoder\" is used twice in one DBC file (ids 0x110 and 0x111): rename one"
    );
}

#[test]
fn every_shipped_dbc_passes_the_file_checks_and_cantools_reads_it() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    for file in [
        "config/tbac.dbc",
        "config/examples/odrive.dbc",
        "config/examples/ati-netft.dbc",
        "config/examples/cubemars-mit.dbc",
    ] {
        let path = root.join(file);
        dbc::check(&std::fs::read_to_string(&path).unwrap())
            .unwrap_or_else(|e| panic!("{file}: {e}"));
        let theirs = cantools(&path, &[]);
        assert!(theirs.get("error").is_none(), "{file}: {theirs}");
    }
}
