//! A bus wrapper that misbehaves on purpose, reproducibly: received frames
//! are dropped, delayed, duplicated, corrupted or reordered, and sent
//! frames dropped, each with its own probability, from a seeded RNG. The
//! daemon's fault handling is tested through it.

use super::{Bus, BusError, Event};
use crate::wire::Frame;
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use std::time::Duration;

/// Probabilities (0 … 1) of each misbehaviour, per frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Faults {
    /// A received frame vanishes.
    pub drop: f64,
    /// A received frame is held back for `delay_calls` receive calls.
    pub delay: f64,
    /// How long a delayed frame is held, in receive calls.
    pub delay_calls: u32,
    /// A received frame comes twice.
    pub duplicate: f64,
    /// A received frame has a bit flipped or loses its last byte.
    pub corrupt: f64,
    /// A received frame is swapped with the next.
    pub reorder: f64,
    /// A sent frame vanishes.
    pub drop_sent: f64,
    /// Seed of the dice.
    pub seed: u64,
}

/// Frames held back at once; more are delivered at once instead.
const HELD: usize = 16;

/// The misbehaving bus around `inner`.
#[derive(Debug)]
pub struct FaultInjector<B> {
    inner: B,
    faults: Faults,
    rng: ChaCha8Rng,
    /// Frames held back, with the receive calls left before delivery.
    held: [Option<(Event, u32)>; HELD],
}

impl<B: Bus> FaultInjector<B> {
    /// Wraps `inner`.
    pub fn new(inner: B, faults: Faults) -> FaultInjector<B> {
        FaultInjector {
            inner,
            rng: ChaCha8Rng::seed_from_u64(faults.seed),
            faults,
            held: [None; HELD],
        }
    }

    /// Holds `event` back for `calls` receive calls; delivers it now if
    /// there is no room.
    fn hold(&mut self, event: Event, calls: u32) -> Option<Event> {
        match self.held.iter_mut().find(|h| h.is_none()) {
            Some(slot) => {
                *slot = Some((event, calls));
                None
            }
            None => Some(event),
        }
    }

    fn chance(&mut self, p: f64) -> bool {
        p > 0.0 && self.rng.random_bool(p.min(1.0))
    }
}

impl<B: Bus> Bus for FaultInjector<B> {
    fn reopen(&mut self) -> Result<(), BusError> {
        self.inner.reopen()
    }

    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        if self.chance(self.faults.drop_sent) {
            return Ok(());
        }
        self.inner.send(frame)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Event>, BusError> {
        // A held frame whose time has come goes first.
        for slot in &mut self.held {
            if let Some((event, 0)) = *slot {
                *slot = None;
                return Ok(Some(event));
            }
        }
        for (_, calls) in self.held.iter_mut().flatten() {
            *calls = calls.saturating_sub(1);
        }
        let event = self.inner.recv(timeout)?;
        let Some(Event::Frame(frame, at)) = event else {
            return Ok(event);
        };
        let f = self.faults;
        if self.chance(f.drop) {
            return Ok(None);
        }
        let mut frame = frame;
        if self.chance(f.corrupt) {
            let len = frame.payload().len();
            if len > 0 && self.rng.random_bool(0.5) {
                let shorter = len.saturating_sub(1);
                frame = Frame::new(frame.id, &frame.payload()[..shorter]).unwrap_or(frame);
            } else if len > 0 {
                let mut bytes = [0u8; crate::wire::MAX_PAYLOAD];
                bytes[..len].copy_from_slice(frame.payload());
                let bit = self.rng.random_range(0..len.saturating_mul(8));
                bytes[bit / 8] ^= 1 << (bit % 8);
                frame = Frame::new(frame.id, &bytes[..len]).unwrap_or(frame);
            }
        }
        let event = Event::Frame(frame, at);
        if self.chance(f.delay) {
            return Ok(self.hold(event, f.delay_calls));
        }
        if self.chance(f.reorder) {
            return Ok(self.hold(event, 1));
        }
        if self.chance(f.duplicate) {
            // The copy comes on the next call.
            if let Some(now) = self.hold(event, 0) {
                return Ok(Some(now));
            }
        }
        Ok(Some(event))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::loopback;
    use crate::wire::FrameId;

    fn frames(n: u8) -> Vec<Frame> {
        (0..n)
            .map(|i| Frame::new(FrameId::standard(0x100), &[i, 0, 0, 0]).unwrap())
            .collect()
    }

    /// Sends `n` numbered frames through a wrapped loopback and returns the
    /// payloads received.
    fn run(faults: Faults, n: u8) -> Vec<Vec<u8>> {
        let (mut tx, rx) = loopback();
        let mut rx = FaultInjector::new(rx, faults);
        let mut got = Vec::new();
        for f in frames(n) {
            tx.send(&f).unwrap();
            if let Some(Event::Frame(g, _)) = rx.recv(Duration::from_millis(5)).unwrap() {
                got.push(g.payload().to_vec());
            }
        }
        for _ in 0..64 {
            if let Some(Event::Frame(g, _)) = rx.recv(Duration::ZERO).unwrap() {
                got.push(g.payload().to_vec());
            }
        }
        got
    }

    #[test]
    fn no_faults_is_transparent() {
        let got = run(Faults::default(), 50);
        assert_eq!(
            got,
            frames(50)
                .iter()
                .map(|f| f.payload().to_vec())
                .collect::<Vec<_>>()
        );
    }

    #[test]
    fn each_misbehaviour_and_reproducibility() {
        let all = |p| Faults {
            seed: 3,
            delay_calls: 3,
            ..p
        };
        let dropped = run(
            all(Faults {
                drop: 0.5,
                ..Faults::default()
            }),
            100,
        );
        assert!(
            dropped.len() > 20 && dropped.len() < 80,
            "{}",
            dropped.len()
        );
        assert_eq!(
            dropped,
            run(
                all(Faults {
                    drop: 0.5,
                    ..Faults::default()
                }),
                100
            ),
            "seeded"
        );
        let dup = run(
            all(Faults {
                duplicate: 1.0,
                ..Faults::default()
            }),
            10,
        );
        assert_eq!(dup.len(), 20);
        let bad = run(
            all(Faults {
                corrupt: 1.0,
                ..Faults::default()
            }),
            20,
        );
        assert!(
            bad.iter()
                .enumerate()
                .all(|(i, p)| p.len() == 3 || p != &[i as u8, 0, 0, 0])
        );
        let late = run(
            all(Faults {
                delay: 1.0,
                ..Faults::default()
            }),
            10,
        );
        assert_eq!(late.len(), 10);
        let swapped = run(
            all(Faults {
                reorder: 0.5,
                ..Faults::default()
            }),
            40,
        );
        assert_eq!(swapped.len(), 40);
        assert!(
            swapped.windows(2).any(|w| w[0][0] > w[1][0]),
            "something was reordered"
        );
    }
}
