"""tbac's end-to-end CRC, written apart from the daemon's Rust (which uses
the `crc` crate): CRC-16/CCITT-FALSE (AUTOSAR E2E Profile 5) over the
payload with the CRC's two bytes taken as zero, then the frame's
identifier as 4 bytes little-endian (bit 31 set for an extended id, as
SocketCAN's CAN_EFF_FLAG); stored little-endian where the
message's `<name>Crc` signal of config/tbac.dbc sits."""


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, not reflected, no xor out."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


assert crc16(b"123456789") == 0x29B1, "not CRC-16/CCITT-FALSE"


def _offset(msg) -> int:
    sig = msg.get_signal_by_name(msg.name + "Crc")
    assert sig.length == 16 and sig.start % 8 == 0 and sig.byte_order == "little_endian"
    return sig.start // 8


def crc_of(msg, data: bytes) -> int:
    """The CRC `data` of cantools message `msg` should carry."""
    off = _offset(msg)
    body = bytearray(data)
    body[off:off + 2] = b"\0\0"
    data_id = msg.frame_id | (1 << 31 if msg.is_extended_frame else 0)
    return crc16(bytes(body) + data_id.to_bytes(4, "little"))


def seal(msg, signals: dict) -> bytes:
    """`signals` encoded by cantools, with the CRC in place."""
    name = msg.name + "Crc"
    data = msg.encode({**signals, name: 0})
    return msg.encode({**signals, name: crc_of(msg, data)})


def check(msg, data: bytes) -> bool:
    """Whether `data` carries the right CRC."""
    off = _offset(msg)
    return int.from_bytes(data[off:off + 2], "little") == crc_of(msg, data)
