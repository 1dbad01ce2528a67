//! One signal in a CAN payload, as a DBC file describes it: where its bits
//! are, how they encode a number, and how that number maps to a physical
//! value. Decoding and encoding touch only the payload slice; nothing is
//! allocated.

use super::WireError;

/// Bit numbering and byte order, as DBC's `@1` and `@0`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ByteOrder {
    /// Little-endian (`@1`): `start_bit` is the least significant bit, and
    /// the value runs up through the payload.
    Intel,
    /// Big-endian (`@0`): `start_bit` is the most significant bit in DBC's
    /// sawtooth numbering (bit 7 of byte 0 is 7, bit 0 of byte 1 is 8, …).
    Motorola,
}

/// How the raw bits encode a number.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// Unsigned integer of `length` bits.
    Unsigned,
    /// Two's-complement integer of `length` bits.
    Signed,
    /// IEEE 754 binary32; `length` must be 32.
    Float32,
    /// IEEE 754 binary64; `length` must be 64.
    Float64,
}

/// A signal: physical = raw · scale + offset, valid on [min, max].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Signal {
    /// DBC start bit (see [`ByteOrder`]).
    pub start_bit: u16,
    /// Bits, 1 … 64.
    pub length: u8,
    /// Byte order.
    pub order: ByteOrder,
    /// Encoding of the raw value.
    pub kind: Kind,
    /// Scale (DBC factor).
    pub scale: f64,
    /// Offset.
    pub offset: f64,
    /// Smallest valid physical value (−∞ for none).
    pub min: f64,
    /// Largest valid physical value (+∞ for none).
    pub max: f64,
}

impl Signal {
    /// An Intel-order signal with no range, scale 1 and offset 0.
    pub const fn plain(start_bit: u16, length: u8, kind: Kind) -> Signal {
        Signal {
            start_bit,
            length,
            order: ByteOrder::Intel,
            kind,
            scale: 1.0,
            offset: 0.0,
            min: f64::NEG_INFINITY,
            max: f64::INFINITY,
        }
    }

    /// The same signal valid only on [min, max].
    pub const fn with_range(self, min: f64, max: f64) -> Signal {
        Signal { min, max, ..self }
    }

    /// Bits to walk: the length, never more than a u64 holds (a longer
    /// signal does not [`fit`](Self::fits), but must not panic either).
    fn bits(&self) -> u32 {
        u32::from(self.length).min(64)
    }

    /// All-ones in the signal's low `bits()` bits.
    fn ones(&self) -> u64 {
        u64::MAX.checked_shr(64 - self.bits()).unwrap_or(0)
    }

    /// The payload bit (byte · 8 + bit, LSB 0) of each signal bit, from the
    /// least significant; `None` where the signal leaves a payload of
    /// `len` bytes.
    fn position(&self, i: u32, len: usize) -> Option<usize> {
        let n = self.bits();
        let start = u32::from(self.start_bit);
        let pos = match self.order {
            ByteOrder::Intel => start + i,
            ByteOrder::Motorola => {
                // Walk from the MSB (at start) down to bit i from the LSB:
                // within a byte towards bit 0, then on to bit 7 of the next.
                let from_msb = n - 1 - i;
                let (byte, bit) = (start / 8, start % 8);
                let k = from_msb as i64 - bit as i64;
                if k <= 0 {
                    byte * 8 + (bit - from_msb)
                } else {
                    let k = k as u32;
                    let next = byte + k.div_ceil(8);
                    next * 8 + (8 - (k - 1) % 8 - 1)
                }
            }
        } as usize;
        (pos < len * 8).then_some(pos)
    }

    /// Whether every bit lies inside a payload of `len` bytes, and the kind
    /// and length agree.
    pub fn fits(&self, len: usize) -> bool {
        let kind_ok = match self.kind {
            Kind::Float32 => self.length == 32,
            Kind::Float64 => self.length == 64,
            Kind::Unsigned | Kind::Signed => (1..=64).contains(&self.length),
        };
        kind_ok && (0..self.bits()).all(|i| self.position(i, len).is_some())
    }

    /// The payload bits the signal occupies, as a mask over 64 bytes.
    pub fn mask(&self, len: usize) -> [u64; 8] {
        let mut mask = [0u64; 8];
        for i in 0..self.bits() {
            if let Some(p) = self.position(i, len.min(64)) {
                mask[p / 64] |= 1 << (p % 64);
            }
        }
        mask
    }

    /// The bytes the signal spans in a payload of `len` bytes, first and
    /// last, and where its least significant bit lies in them read as one
    /// number (little-endian for Intel, big-endian for Motorola); `None`
    /// if it leaves the payload.
    fn span(&self, len: usize) -> Option<(usize, usize, u32)> {
        let (n, start) = (self.bits().max(1), u32::from(self.start_bit));
        let (first, bit) = (start / 8, start % 8);
        let (last, shift) = match self.order {
            ByteOrder::Intel => ((start + n - 1) / 8, bit),
            ByteOrder::Motorola => {
                // The MSB at `bit` of the first byte, then down through
                // the next bytes: contiguous in the big-endian number.
                let last = first + n.saturating_sub(bit + 1).div_ceil(8);
                (last, 8 * (last - first) + bit + 1 - n)
            }
        };
        let (first, last) = (first as usize, last as usize);
        (last < len).then_some((first, last, shift))
    }

    /// The bytes `first..=last` of `data` as one number in the signal's
    /// byte order (at most 9 bytes: 64 bits and a partial byte).
    fn word(&self, data: &[u8], first: usize, last: usize) -> u128 {
        let bytes = data.get(first..=last).unwrap_or(&[]).iter();
        match self.order {
            ByteOrder::Intel => bytes.rev().fold(0, |w, &b| w << 8 | u128::from(b)),
            ByteOrder::Motorola => bytes.fold(0, |w, &b| w << 8 | u128::from(b)),
        }
    }

    /// The raw bits of the signal in `data`. A signal that leaves the
    /// payload (which validation refuses) is read bit by bit, its missing
    /// bits zero.
    fn get(&self, data: &[u8]) -> u64 {
        match self.span(data.len()) {
            Some((first, last, shift)) => {
                (self.word(data, first, last) >> shift) as u64 & self.ones()
            }
            None => (0..self.bits()).fold(0u64, |raw, i| match self.position(i, data.len()) {
                Some(p) if data[p / 8] & (1 << (p % 8)) != 0 => raw | (1 << i),
                _ => raw,
            }),
        }
    }

    /// Writes the raw bits of the signal into `data`, leaving the others.
    /// A signal that leaves the payload is written bit by bit, where it
    /// is inside.
    fn put(&self, data: &mut [u8], raw: u64) {
        let Some((first, last, shift)) = self.span(data.len()) else {
            for i in 0..self.bits() {
                if let Some(p) = self.position(i, data.len()) {
                    if raw & (1 << i) != 0 {
                        data[p / 8] |= 1 << (p % 8);
                    } else {
                        data[p / 8] &= !(1 << (p % 8));
                    }
                }
            }
            return;
        };
        let mask = u128::from(self.ones()) << shift;
        let word = self.word(data, first, last) & !mask | u128::from(raw & self.ones()) << shift;
        let bytes = (last - first + 1) as u32;
        for (k, b) in data[first..=last].iter_mut().enumerate() {
            let k = k as u32;
            let from_lsb = match self.order {
                ByteOrder::Intel => k,
                ByteOrder::Motorola => bytes - 1 - k,
            };
            *b = (word >> (8 * from_lsb)) as u8;
        }
    }

    /// The raw integer range of the signal (for integer kinds).
    fn raw_range(&self) -> (f64, f64) {
        let n = self.bits() as i32;
        match self.kind {
            Kind::Unsigned => (0.0, 2f64.powi(n) - 1.0),
            Kind::Signed => (-(2f64.powi(n - 1)), 2f64.powi(n - 1) - 1.0),
            Kind::Float32 => (-f64::from(f32::MAX), f64::from(f32::MAX)),
            Kind::Float64 => (f64::MIN, f64::MAX),
        }
    }

    /// The physical value in `data`; the signal must [`fit`](Self::fits).
    /// A non-finite value or one outside [min, max] is an error naming
    /// `name`.
    pub fn decode(&self, name: &'static str, data: &[u8]) -> Result<f64, WireError> {
        let physical = self.physical(self.get(data));
        if !physical.is_finite() {
            return Err(WireError::NonFinite { signal: name });
        }
        if physical < self.min || physical > self.max {
            return Err(WireError::OutOfRange {
                signal: name,
                value: physical,
                min: self.min,
                max: self.max,
            });
        }
        Ok(physical)
    }

    /// The physical value of raw bits, unchecked.
    fn physical(&self, raw: u64) -> f64 {
        let value = match self.kind {
            Kind::Unsigned => raw as f64,
            Kind::Signed => {
                let shift = 64 - self.bits();
                (raw.checked_shl(shift).unwrap_or(0) as i64)
                    .checked_shr(shift)
                    .unwrap_or(0) as f64
            }
            Kind::Float32 => f64::from(f32::from_bits(raw as u32)),
            Kind::Float64 => f64::from_bits(raw),
        };
        value * self.scale + self.offset
    }

    /// What a decoder reads back once `value` is encoded: rounded to the
    /// resolution, saturated at the raw type's range (not checked against
    /// [min, max]). A non-finite value is returned as it is.
    pub fn on_wire(&self, value: f64) -> f64 {
        let mut data = [0u8; super::MAX_PAYLOAD];
        if !self.fits(data.len()) || self.encode("on_wire", &mut data, value).is_err() {
            return value;
        }
        self.physical(self.get(&data))
    }

    /// The physical values the signal can carry: its raw type's range
    /// through scale and offset, within [min, max].
    pub fn carries(&self) -> (f64, f64) {
        let (lo, hi) = self.raw_range();
        let (a, b) = (lo * self.scale + self.offset, hi * self.scale + self.offset);
        (a.min(b).max(self.min), a.max(b).min(self.max))
    }

    /// The raw integer of an integer signal (counters, status bits).
    pub fn decode_raw(&self, data: &[u8]) -> u64 {
        self.get(data)
    }

    /// Writes `value` into `data`. Integers are rounded and saturate at the
    /// raw type's range, never wrap; floats saturate at their largest
    /// finite value. A non-finite value is refused: nothing is written.
    pub fn encode(&self, name: &'static str, data: &mut [u8], value: f64) -> Result<(), WireError> {
        if !value.is_finite() {
            return Err(WireError::NonFinite { signal: name });
        }
        let (lo, hi) = self.raw_range();
        let raw = ((value - self.offset) / self.scale).clamp(lo, hi);
        let bits = match self.kind {
            Kind::Unsigned => raw.round().clamp(lo, hi) as u64,
            Kind::Signed => {
                let r = raw.round().clamp(lo, hi) as i64;
                (r as u64) & self.ones()
            }
            Kind::Float32 => u64::from((raw as f32).to_bits()),
            Kind::Float64 => raw.to_bits(),
        };
        self.put(data, bits);
        Ok(())
    }

    /// Writes a raw integer (counters, status bits), masked to the length.
    pub fn encode_raw(&self, data: &mut [u8], raw: u64) {
        self.put(data, raw & self.ones());
    }
}

/// DBC's notation: `start|length@order sign (scale,offset)`, the sign
/// `+` or `-` for integers and `f32` or `f64` for IEEE floats, e.g.
/// `64|32@1 f32 (1,0)` or `0|16@0- (0.001,0)`.
impl std::fmt::Display for Signal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let order = match self.order {
            ByteOrder::Intel => 1,
            ByteOrder::Motorola => 0,
        };
        let kind = match self.kind {
            Kind::Unsigned => "+",
            Kind::Signed => "-",
            Kind::Float32 => " f32",
            Kind::Float64 => " f64",
        };
        write!(
            f,
            "{}|{}@{order}{kind} ({},{})",
            self.start_bit, self.length, self.scale, self.offset
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn what_goes_on_the_wire_and_what_a_signal_carries() {
        // int16 in mNm: ±32.767 Nm at 1 mNm.
        let mnm = Signal {
            scale: 0.001,
            ..Signal::plain(0, 16, Kind::Signed)
        };
        assert_eq!(mnm.on_wire(1.23449), 1.234);
        assert_eq!(mnm.on_wire(50.0), 32.767);
        assert_eq!(mnm.on_wire(-50.0), -32.768);
        assert_eq!(mnm.carries(), (-32.768, 32.767));
        assert_eq!(mnm.with_range(-3.0, 3.0).carries(), (-3.0, 3.0));
        let f64 = Signal::plain(0, 64, Kind::Float64);
        assert_eq!(f64.on_wire(0.1), 0.1);
        assert!(f64.on_wire(f64::NAN).is_nan());
        assert_eq!(
            Signal::plain(0, 32, Kind::Float32).on_wire(0.1),
            f64::from(0.1f32)
        );
    }

    fn motorola(start_bit: u16, length: u8) -> Signal {
        Signal {
            order: ByteOrder::Motorola,
            ..Signal::plain(start_bit, length, Kind::Unsigned)
        }
    }

    #[test]
    fn intel_bits() {
        // 12 bits from bit 4: the low nibble of the value in the high nibble
        // of byte 0, the rest in byte 1.
        let s = Signal::plain(4, 12, Kind::Unsigned);
        let mut d = [0u8; 8];
        s.encode_raw(&mut d, 0xABC);
        assert_eq!(d[..2], [0xC0, 0xAB]);
        assert_eq!(s.decode_raw(&d), 0xABC);
    }

    #[test]
    fn motorola_bits_follow_dbc_numbering() {
        // DBC: a 16-bit big-endian signal with start bit 7 is bytes 0..2, MSB first.
        let s = motorola(7, 16);
        let mut d = [0u8; 8];
        s.encode_raw(&mut d, 0x1234);
        assert_eq!(d[..2], [0x12, 0x34]);
        // Start bit 3, 12 bits: the low nibble of byte 0 then byte 1.
        let s = motorola(3, 12);
        let mut d = [0u8; 8];
        s.encode_raw(&mut d, 0xABC);
        assert_eq!(d[..2], [0x0A, 0xBC]);
        // Within one byte: start bit 5, 3 bits are bits 5..=3.
        let s = motorola(5, 3);
        let mut d = [0u8; 8];
        s.encode_raw(&mut d, 0b101);
        assert_eq!(d[0], 0b0010_1000);
        assert!(motorola(7, 64).fits(8));
        assert!(!motorola(7, 65).fits(16));
        assert!(!motorola(0, 16).fits(1));
    }

    #[test]
    fn signed_scaled_and_saturating() {
        let s = Signal {
            scale: 0.01,
            offset: 1.0,
            ..Signal::plain(0, 16, Kind::Signed)
        };
        let mut d = [0u8; 8];
        s.encode("x", &mut d, -2.5).unwrap();
        assert_eq!(s.decode("x", &d).unwrap(), -2.5);
        s.encode("x", &mut d, 1e9).unwrap();
        assert_eq!(s.decode_raw(&d), 0x7FFF);
        s.encode("x", &mut d, -1e9).unwrap();
        assert_eq!(s.decode_raw(&d), 0x8000);
        assert!(s.encode("x", &mut d, f64::NAN).is_err());
        assert_eq!(s.decode_raw(&d), 0x8000, "a refused value writes nothing");
    }

    #[test]
    fn floats_round_trip_and_non_finite_is_refused() {
        let s = Signal::plain(0, 64, Kind::Float64);
        let mut d = [0u8; 8];
        s.encode("q", &mut d, 0.123_456_789_012_345_67).unwrap();
        assert_eq!(s.decode("q", &d).unwrap(), 0.123_456_789_012_345_67);
        d = f64::NAN.to_le_bytes();
        assert_eq!(s.decode("q", &d), Err(WireError::NonFinite { signal: "q" }));
        let s = Signal::plain(8, 32, Kind::Float32).with_range(-10.0, 10.0);
        let mut d = [0u8; 8];
        s.encode("f", &mut d, 2.5).unwrap();
        assert_eq!(d[1..5], 2.5f32.to_le_bytes());
        s.encode("f", &mut d, 11.0).unwrap();
        assert!(matches!(
            s.decode("f", &d),
            Err(WireError::OutOfRange { .. })
        ));
        assert!(!Signal::plain(0, 16, Kind::Float32).fits(8));
    }

    #[test]
    fn masks_show_overlap() {
        let a = Signal::plain(0, 12, Kind::Unsigned).mask(8);
        let b = Signal::plain(12, 4, Kind::Unsigned).mask(8);
        let c = motorola(7, 8).mask(8);
        assert_eq!(a[0] & b[0], 0);
        assert_ne!(a[0] & c[0], 0);
    }

    #[test]
    fn the_word_at_a_time_path_reads_and_writes_the_bits_dbc_numbering_names() {
        // Against the bit-by-bit definition ([`Signal::position`]) for
        // every signal that fits a 16-byte payload, in both orders.
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        for order in [ByteOrder::Intel, ByteOrder::Motorola] {
            for start_bit in 0..128u16 {
                for length in 1..=64u8 {
                    let s = Signal {
                        order,
                        ..Signal::plain(start_bit, length, Kind::Unsigned)
                    };
                    if !s.fits(16) {
                        assert!(s.span(16).is_none(), "{s:?}");
                        continue;
                    }
                    let data: Vec<u8> = (0..16).map(|_| next() as u8).collect();
                    let want = (0..s.bits()).fold(0u64, |raw, i| {
                        let p = s.position(i, 16).unwrap();
                        raw | u64::from(data[p / 8] >> (p % 8) & 1) << i
                    });
                    assert_eq!(s.get(&data), want, "{s:?}");
                    let raw = next() & s.ones();
                    let mut put = data.clone();
                    s.put(&mut put, raw);
                    let mut bitwise = data.clone();
                    for i in 0..s.bits() {
                        let p = s.position(i, 16).unwrap();
                        bitwise[p / 8] &= !(1 << (p % 8));
                        bitwise[p / 8] |= ((raw >> i & 1) as u8) << (p % 8);
                    }
                    assert_eq!(put, bitwise, "{s:?}");
                }
            }
        }
    }
}
