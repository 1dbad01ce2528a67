//! End-to-end protection of a frame, as AUTOSAR E2E does it: the sender
//! writes a CRC over the payload and a data id, the receiver checks it.
//! A frame corrupted on the way, or sent on another identifier than it was
//! made for, fails the check and is refused before anything is decoded.
//!
//! The CRC runs over the payload with its own bytes taken as zero, then
//! the data id: the frame's identifier as 4 bytes, little-endian, with bit
//! 31 set for an extended (29-bit) identifier, as SocketCAN's
//! `CAN_EFF_FLAG` marks it (so a frame copied onto another identifier, or
//! from standard 0x110 onto extended 0x110, fails; a standard id's data id
//! is the identifier alone, as before). It is stored little-endian
//! at a byte offset. The algorithms are the E2E profiles' own, from the
//! `crc` crate's catalogue:
//!
//! | kind | width | catalogue | AUTOSAR | check("123456789") |
//! |---|---|---|---|---|
//! | `Crc8SaeJ1850` | 1 | CRC-8/SAE-J1850 | Profile 1 | 0x4B |
//! | `Crc8H2f` | 1 | CRC-8/AUTOSAR (0x2F) | Profile 2 | 0xDF |
//! | `Crc16` | 2 | CRC-16/IBM-3740 (CCITT-FALSE) | Profile 5 | 0x29B1 |
//! | `Crc32` | 4 | CRC-32/AUTOSAR (P4) | Profile 4 | 0x1697D06A |
//!
//! A CRC says nothing of freshness: a replayed frame carries a valid one.
//! The rolling counter ([`super::Sequence`]) and the monitor's plausibility
//! checks do that part.

use super::FrameId;
use super::MAX_PAYLOAD;
use crc::{CRC_8_AUTOSAR, CRC_8_SAE_J1850, CRC_16_IBM_3740, CRC_32_AUTOSAR, Crc, Table};

// Slice-by-16 tables (built at compile time): a frame's CRC is most of
// the cost of decoding it.
const CRC8_SAE_J1850: Crc<u8, Table<16>> = Crc::<u8, Table<16>>::new(&CRC_8_SAE_J1850);
const CRC8_H2F: Crc<u8, Table<16>> = Crc::<u8, Table<16>>::new(&CRC_8_AUTOSAR);
const CRC16: Crc<u16, Table<16>> = Crc::<u16, Table<16>>::new(&CRC_16_IBM_3740);
const CRC32: Crc<u32, Table<16>> = Crc::<u32, Table<16>>::new(&CRC_32_AUTOSAR);

/// The CRC algorithm.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CrcKind {
    /// CRC-8 SAE J1850 (E2E Profile 1).
    Crc8SaeJ1850,
    /// CRC-8H2F (E2E Profile 2).
    Crc8H2f,
    /// CRC-16/CCITT-FALSE (E2E Profile 5): the default for CAN FD frames.
    Crc16,
    /// CRC-32 P4 (E2E Profile 4).
    Crc32,
}

impl CrcKind {
    /// Its width [bytes].
    pub fn width(self) -> usize {
        match self {
            CrcKind::Crc8SaeJ1850 | CrcKind::Crc8H2f => 1,
            CrcKind::Crc16 => 2,
            CrcKind::Crc32 => 4,
        }
    }
}

/// A message's end-to-end protection: the CRC's kind and where it sits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct E2e {
    /// The algorithm.
    pub kind: CrcKind,
    /// First byte of the CRC in the payload.
    pub offset: u8,
}

impl E2e {
    /// Whether the CRC lies inside a payload of `len` bytes.
    pub fn fits(&self, len: usize) -> bool {
        usize::from(self.offset) + self.kind.width() <= len
    }

    /// The CRC of `payload` (its CRC bytes taken as zero) for frame `id`.
    /// The payload must [`fit`](Self::fits) the CRC.
    pub fn compute(&self, id: FrameId, payload: &[u8]) -> u32 {
        // One run over a copy: the payload, its CRC bytes zeroed, then the
        // data id.
        let mut buf = [0u8; MAX_PAYLOAD + 4];
        let len = payload.len().min(MAX_PAYLOAD);
        buf[..len].copy_from_slice(&payload[..len]);
        let (start, end) = self.span();
        if let Some(gap) = buf.get_mut(start..end.min(len)) {
            gap.fill(0);
        }
        buf[len..len + 4].copy_from_slice(&data_id(id).to_le_bytes());
        let data = &buf[..len + 4];
        match self.kind {
            CrcKind::Crc8SaeJ1850 => u32::from(CRC8_SAE_J1850.checksum(data)),
            CrcKind::Crc8H2f => u32::from(CRC8_H2F.checksum(data)),
            CrcKind::Crc16 => u32::from(CRC16.checksum(data)),
            CrcKind::Crc32 => CRC32.checksum(data),
        }
    }

    /// Writes the CRC of frame `id` into `payload`.
    pub fn seal(&self, id: FrameId, payload: &mut [u8]) {
        let crc = self.compute(id, payload).to_le_bytes();
        let (start, end) = self.span();
        if let Some(slot) = payload.get_mut(start..end) {
            slot.copy_from_slice(&crc[..end - start]);
        }
    }

    /// The CRC `payload` carries and the one it should, if they differ.
    pub fn check(&self, id: FrameId, payload: &[u8]) -> Result<(), (u32, u32)> {
        let (start, end) = self.span();
        let mut got = [0u8; 4];
        if let Some(stored) = payload.get(start..end) {
            got[..end - start].copy_from_slice(stored);
        }
        let (got, want) = (u32::from_le_bytes(got), self.compute(id, payload));
        if got == want {
            Ok(())
        } else {
            Err((got, want))
        }
    }

    fn span(&self) -> (usize, usize) {
        let start = usize::from(self.offset);
        (start, start + self.kind.width())
    }
}

/// The identifier as the CRC covers it: bit 31 tells extended from
/// standard (the 29 bits never reach it).
fn data_id(id: FrameId) -> u32 {
    const EXTENDED: u32 = 1 << 31;
    if id.extended { id.id | EXTENDED } else { id.id }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_profiles_check_values() {
        // The catalogue's check values, so the algorithms are the named ones.
        assert_eq!(CRC8_SAE_J1850.checksum(b"123456789"), 0x4B);
        assert_eq!(CRC8_H2F.checksum(b"123456789"), 0xDF);
        assert_eq!(CRC16.checksum(b"123456789"), 0x29B1);
        assert_eq!(CRC32.checksum(b"123456789"), 0x1697_D06A);
    }

    #[test]
    fn sealed_frames_pass_and_any_change_fails() {
        let id = FrameId::standard(0x110);
        for kind in [
            CrcKind::Crc8SaeJ1850,
            CrcKind::Crc8H2f,
            CrcKind::Crc16,
            CrcKind::Crc32,
        ] {
            let e = E2e { kind, offset: 10 };
            assert!(e.fits(16) && !e.fits(10));
            let mut p = [0x5Au8; 16];
            e.seal(id, &mut p);
            assert_eq!(e.check(id, &p), Ok(()));
            // Another identifier: the data id differs; so does the same
            // number as an extended identifier.
            assert!(e.check(FrameId::standard(0x111), &p).is_err(), "{kind:?}");
            let extended = FrameId {
                id: 0x110,
                extended: true,
            };
            assert!(e.check(extended, &p).is_err(), "{kind:?} extended");
            let mut q = p;
            e.seal(extended, &mut q);
            assert_eq!(e.check(extended, &q), Ok(()));
            assert!(e.check(id, &q).is_err(), "{kind:?} standard");
            for bit in 0..128 {
                let mut q = p;
                q[bit / 8] ^= 1 << (bit % 8);
                assert!(e.check(id, &q).is_err(), "{kind:?} bit {bit}");
            }
        }
    }
}
