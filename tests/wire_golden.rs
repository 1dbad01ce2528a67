//! The default bus layout pinned byte for byte, round trips, refusals, and
//! arbitrary bytes never panic a decoder.

// Helpers outside #[test] functions unwrap and panic too: that fails the test.
#![allow(clippy::unwrap_used, clippy::panic)]

use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use std::collections::BTreeMap;
use tbac::wire::{
    DaemonState, EncoderSample, ForceAssembler, ForceSample, Frame, FrameId, Layouts, ResetRequest,
    Status, Telemetry, TorqueCommand, WireError,
};

fn l() -> Layouts {
    Layouts::default_fd()
}

/// One golden frame of `tests/fixtures/golden_frames.json`, shared with
/// `tests/dbc_interop.py`, which checks the same bytes with cantools.
#[derive(serde::Deserialize)]
struct Fixture {
    message: String,
    id: u32,
    data: String,
    signals: BTreeMap<String, f64>,
}

fn fixtures() -> Vec<Fixture> {
    serde_json::from_str(include_str!("fixtures/golden_frames.json")).unwrap()
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The fixture's values encoded by the daemon's layout.
fn encode(fx: &Fixture) -> Frame {
    let v = |name: &str| fx.signals[name];
    let l = l();
    match fx.message.as_str() {
        "Encoder" => l
            .encoder
            .encode(&EncoderSample {
                position_rad: v("Position"),
                velocity_rad_s: Some(v("Velocity")),
                status: v("EncoderStatus") as u64,
                counter: Some(v("EncoderCounter") as u64),
            })
            .unwrap(),
        "Force" => {
            l.force
                .encode(&ForceSample {
                    force_nm: v("Force"),
                    status: v("ForceStatus") as u64,
                    counter: Some(v("ForceCounter") as u64),
                })
                .unwrap()
                .0
        }
        "TorqueCommand" => l
            .torque
            .encode(&TorqueCommand {
                torque_nm: v("Torque"),
                enable: v("Enable") != 0.0,
                counter: v("TorqueCounter") as u64,
            })
            .unwrap(),
        "Status" => l
            .status
            .encode(&Status {
                state: [
                    DaemonState::Starting,
                    DaemonState::Running,
                    DaemonState::Fault,
                    DaemonState::Stopped,
                ][v("State") as usize],
                fault_code: v("FaultCode") as u8,
                cycle: v("Cycle") as u32,
            })
            .unwrap(),
        "Telemetry" => l
            .telemetry
            .unwrap()
            .encode(&Telemetry {
                q_x: v("ProxyPosition"),
                tau_star: v("TauStar"),
                saturated: v("Saturated") != 0.0,
            })
            .unwrap(),
        "ResetRequest" => l
            .reset
            .unwrap()
            .encode(&ResetRequest {
                counter: Some(v("ResetCounter") as u64),
            })
            .unwrap(),
        other => panic!("no message {other}"),
    }
}

/// The fixture's bytes decoded by the daemon's layout, by signal name.
fn decode(fx: &Fixture) -> BTreeMap<String, f64> {
    let bytes: Vec<u8> = (0..fx.data.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&fx.data[i..i + 2], 16).unwrap())
        .collect();
    let f = Frame::new(FrameId::standard(fx.id), &bytes).unwrap();
    let l = l();
    let named = |pairs: &[(&str, f64)]| pairs.iter().map(|(k, v)| ((*k).to_owned(), *v)).collect();
    match fx.message.as_str() {
        "Encoder" => {
            let s = l.encoder.decode(&f).unwrap();
            named(&[
                ("Position", s.position_rad),
                ("Velocity", s.velocity_rad_s.unwrap()),
                ("EncoderStatus", s.status as f64),
                ("EncoderCounter", s.counter.unwrap() as f64),
            ])
        }
        "Force" => {
            let s = ForceAssembler::default()
                .feed(&l.force, &f)
                .unwrap()
                .unwrap();
            named(&[
                ("Force", s.force_nm),
                ("ForceStatus", s.status as f64),
                ("ForceCounter", s.counter.unwrap() as f64),
            ])
        }
        "TorqueCommand" => {
            let c = l.torque.decode(&f).unwrap();
            named(&[
                ("Torque", c.torque_nm),
                ("Enable", f64::from(u8::from(c.enable))),
                ("TorqueCounter", c.counter as f64),
            ])
        }
        "Status" => {
            let s = l.status.decode(&f).unwrap();
            named(&[
                ("State", s.state as u8 as f64),
                ("FaultCode", f64::from(s.fault_code)),
                ("Cycle", f64::from(s.cycle)),
            ])
        }
        "Telemetry" => {
            let t = l.telemetry.unwrap().decode(&f).unwrap();
            named(&[
                ("ProxyPosition", t.q_x),
                ("TauStar", t.tau_star),
                ("Saturated", f64::from(u8::from(t.saturated))),
            ])
        }
        "ResetRequest" => {
            let r = l.reset.unwrap().decode(&f).unwrap();
            named(&[("ResetCounter", r.counter.unwrap() as f64)])
        }
        other => panic!("no message {other}"),
    }
}

#[test]
fn golden_frames() {
    let all = fixtures();
    assert_eq!(all.len(), 6);
    for fx in &all {
        // The CRC is the encoder's to write (and the fixture's, computed
        // apart by tests/e2e.py): it is checked in the bytes, not decoded.
        let crc = format!("{}Crc", fx.message);
        let mut values = fx.signals.clone();
        assert!(values.remove(&crc).is_some(), "{}: no {crc}", fx.message);
        let f = encode(fx);
        assert_eq!(f.id, FrameId::standard(fx.id), "{}", fx.message);
        assert_eq!(hex(f.payload()), fx.data, "{}", fx.message);
        assert_eq!(decode(fx), values, "{}", fx.message);
    }
}

#[test]
fn bad_frames_are_refused() {
    let enc = l().encoder;
    let good = enc
        .encode(&EncoderSample {
            position_rad: 0.1,
            velocity_rad_s: Some(0.0),
            status: 0,
            counter: Some(1),
        })
        .unwrap();
    let short = Frame::new(good.id, &good.payload()[..8]).unwrap();
    assert_eq!(
        enc.decode(&short),
        Err(WireError::WrongLength {
            id: good.id,
            expected: 16,
            got: 8
        })
    );
    // Any change of the bytes fails the CRC first.
    let mut bytes = good.payload().to_vec();
    bytes[..8].copy_from_slice(&f64::NAN.to_le_bytes());
    let nan = Frame::new(good.id, &bytes).unwrap();
    assert!(matches!(enc.decode(&nan), Err(WireError::Crc { id, .. }) if id == good.id));
    // Under a valid CRC (a sender that means it), the values are checked.
    let e2e = enc.msg.e2e.unwrap();
    e2e.seal(good.id, &mut bytes);
    let nan = Frame::new(good.id, &bytes).unwrap();
    assert_eq!(
        enc.decode(&nan),
        Err(WireError::NonFinite {
            signal: "encoder.position"
        })
    );
    bytes[..8].copy_from_slice(&2000.0f64.to_le_bytes());
    e2e.seal(good.id, &mut bytes);
    let far = Frame::new(good.id, &bytes).unwrap();
    assert!(matches!(
        enc.decode(&far),
        Err(WireError::OutOfRange { .. })
    ));
    let other = Frame::new(FrameId::standard(0x7FF), good.payload()).unwrap();
    assert!(matches!(enc.decode(&other), Err(WireError::UnknownId(_))));
    // A NaN torque is never encoded.
    let c = TorqueCommand {
        torque_nm: f64::NAN,
        enable: true,
        counter: 0,
    };
    assert!(l().torque.encode(&c).is_err());
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 2000,
        rng_seed: RngSeed::Fixed(0x7bac_0005),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    /// Any bytes under any configured id: a sample with finite values in
    /// range, or a refusal; never a panic.
    #[test]
    fn arbitrary_bytes_never_panic(id in prop::sample::select(vec![0x110u32, 0x120, 0x130, 0x140, 0x150, 0x7FF]),
                                   bytes in prop::collection::vec(any::<u8>(), 0..=64)) {
        let f = Frame::new(FrameId::standard(id), &bytes).unwrap();
        let l = l();
        if let Ok(s) = l.encoder.decode(&f) {
            prop_assert!(s.position_rad.is_finite() && s.position_rad.abs() <= 1000.0);
        }
        if let Ok(Some(s)) = ForceAssembler::default().feed(&l.force, &f) {
            prop_assert!(s.force_nm.is_finite());
        }
        if let Ok(c) = l.torque.decode(&f) {
            prop_assert!(c.torque_nm.is_finite());
        }
        let _ = l.status.decode(&f);
        let _ = l.telemetry.unwrap().decode(&f);
    }

    /// Encoding then decoding gives the sample back, bit for bit.
    #[test]
    fn round_trips(q in -1000.0..1000.0f64, v in -1000.0..1000.0f32, f in -1e4..1e4f64, c in any::<u8>()) {
        let l = l();
        let s = EncoderSample { position_rad: q, velocity_rad_s: Some(f64::from(v)), status: 0, counter: Some(u64::from(c)) };
        prop_assert_eq!(l.encoder.decode(&l.encoder.encode(&s).unwrap()), Ok(s));
        let t = TorqueCommand { torque_nm: f, enable: c % 2 == 0, counter: u64::from(c) };
        prop_assert_eq!(l.torque.decode(&l.torque.encode(&t).unwrap()), Ok(t));
        let fs = ForceSample { force_nm: f, status: 0, counter: Some(u64::from(c)) };
        let (frame, _) = l.force.encode(&fs).unwrap();
        prop_assert_eq!(ForceAssembler::default().feed(&l.force, &frame), Ok(Some(fs)));
    }
}
