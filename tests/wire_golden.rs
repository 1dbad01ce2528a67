//! The default bus layout pinned byte for byte, round trips, refusals, and
//! arbitrary bytes never panic a decoder.

// Helpers outside #[test] functions unwrap too: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use tbac::wire::{
    DaemonState, EncoderSample, ForceAssembler, ForceSample, Frame, FrameId, Layouts, Status,
    Telemetry, TorqueCommand, WireError,
};

fn l() -> Layouts {
    Layouts::default_fd()
}

#[test]
fn golden_encoder_frame() {
    let s = EncoderSample {
        position_rad: 0.5,
        velocity_rad_s: Some(-1.25),
        status: 0x02,
        counter: Some(7),
    };
    let f = l().encoder.encode(&s).unwrap();
    assert_eq!(f.id, FrameId::standard(0x110));
    assert_eq!(
        f.payload(),
        [
            0, 0, 0, 0, 0, 0, 0xE0, 0x3F, 0, 0, 0xA0, 0xBF, 0x02, 0x07, 0, 0
        ]
    );
    assert_eq!(l().encoder.decode(&f), Ok(s));
}

#[test]
fn golden_force_frame() {
    let s = ForceSample {
        force_nm: 2.0,
        status: 1,
        counter: Some(255),
    };
    let (f, none) = l().force.encode(&s).unwrap();
    assert!(none.is_none());
    assert_eq!(f.id, FrameId::standard(0x120));
    assert_eq!(
        f.payload(),
        [0, 0, 0, 0, 0, 0, 0, 0x40, 0x01, 0xFF, 0, 0, 0, 0, 0, 0]
    );
    assert_eq!(ForceAssembler::default().feed(&l().force, &f), Ok(Some(s)));
}

#[test]
fn golden_torque_status_and_telemetry_frames() {
    let c = TorqueCommand {
        torque_nm: -7.5,
        enable: true,
        counter: 42,
    };
    let f = l().torque.encode(&c).unwrap();
    assert_eq!(f.id, FrameId::standard(0x130));
    assert_eq!(
        f.payload(),
        [0, 0, 0, 0, 0, 0, 0x1E, 0xC0, 0x01, 0x2A, 0, 0, 0, 0, 0, 0]
    );
    assert_eq!(l().torque.decode(&f), Ok(c));

    let s = Status {
        state: DaemonState::Running,
        fault_code: 0,
        cycle: 0x0102_0304,
    };
    let f = l().status.encode(&s).unwrap();
    assert_eq!(f.id, FrameId::standard(0x140));
    assert_eq!(
        f.payload(),
        [0x01, 0x00, 0x04, 0x03, 0x02, 0x01, 0x00, 0x00]
    );
    assert_eq!(l().status.decode(&f), Ok(s));

    let t = Telemetry {
        q_x: 1.0,
        tau_star: 10.0,
        saturated: true,
    };
    let tl = l().telemetry.unwrap();
    let f = tl.encode(&t).unwrap();
    assert_eq!(
        f.payload(),
        [
            0, 0, 0, 0, 0, 0, 0xF0, 0x3F, 0, 0, 0x20, 0x41, 0x01, 0, 0, 0
        ]
    );
    assert_eq!(tl.decode(&f), Ok(t));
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
    let mut bytes = good.payload().to_vec();
    bytes[..8].copy_from_slice(&f64::NAN.to_le_bytes());
    let nan = Frame::new(good.id, &bytes).unwrap();
    assert_eq!(
        enc.decode(&nan),
        Err(WireError::NonFinite {
            signal: "encoder.position"
        })
    );
    bytes[..8].copy_from_slice(&2000.0f64.to_le_bytes());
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
