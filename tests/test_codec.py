"""The compiled codec against cantools' own encode/decode, bit for bit (hypothesis).

The reference is cantools itself: values clamped to the DBC range, encoded with
`Message.encode(strict=False)`, the ssmp checksum written into its byte by the rule of
the DBC comment (computed here, independently of the codec); decoded with
`Message.decode(decode_choices=False)`. Every message of every DBC in dbc/ is compiled.
"""

from __future__ import annotations

import math
import struct

import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbc import dbc_path
from ssmp_ctrl.protocol.codec import CodecError, compile_message

DBCS = ["ssmp.dbc", "ssmp-packed.dbc", "ssmp-fd.dbc", "odrive-cansimple.dbc"]
MESSAGES = [
    (name, m)
    for name in DBCS
    for m in cantools.database.load_file(str(dbc_path(name)), strict=True).messages
    if m.signals
]
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _checksum_signal(m: cantools.database.Message) -> str | None:
    return "Checksum" if any(s.name == "Checksum" for s in m.signals) else None


def _reference_checksum(frame_id: int, data: bytes | bytearray, byte: int) -> int:
    """The DBC comment's rule: 0xFF XOR (sum of the other payload bytes + ID bytes) mod 256."""
    total = (frame_id & 0xFF) + (frame_id >> 8) + sum(b for i, b in enumerate(data) if i != byte)
    return 0xFF ^ (total % 256)


def _value(s: cantools.database.Signal) -> st.SearchStrategy:
    """Physical values over and beyond the signal's range (beyond: clamped)."""
    raw_lo, raw_hi = (
        (-(2 ** (s.length - 1)), 2 ** (s.length - 1) - 1) if s.is_signed else (0, 2**s.length - 1)
    )  # without a DBC range: the field's own (nothing to clamp)
    if s.is_float:
        raw_lo, raw_hi = -3.0e38, 3.0e38
    lo = s.minimum if s.minimum is not None else raw_lo * s.scale + s.offset
    hi = s.maximum if s.maximum is not None else raw_hi * s.scale + s.offset
    span = hi - lo
    if s.is_float:
        edge = st.sampled_from([lo, hi, 0.0, -0.0])
        f32 = st.floats(lo, hi).map(lambda x: struct.unpack("<f", struct.pack("<f", x))[0])
        return st.one_of(edge, f32, st.floats(lo, hi))
    if s.scale == 1 and s.offset == 0:
        if s.minimum is None or s.maximum is None:
            return st.integers(int(lo), int(hi))
        beyond = st.integers(int(lo - span) - 1, int(hi + span) + 1)
        return st.one_of(st.integers(int(lo), int(hi)), beyond)
    inside = st.floats(lo, hi, allow_nan=False)
    beyond = st.floats(lo - span, hi + span, allow_nan=False)
    steps = st.integers(-(2 ** (s.length - 1)), 2**s.length).map(lambda r: r * s.scale + s.offset)
    return st.one_of(inside, beyond, steps)


def _clamped(s: cantools.database.Signal, v):
    """What the codec promises to encode for `v`: the value clamped to the DBC range, and
    an integer signal's raw value (by cantools' own conversion) saturated at its field's
    ends, where cantools itself would raise OverflowError."""
    lo = s.minimum if s.minimum is not None else v
    hi = s.maximum if s.maximum is not None else v
    v = min(max(v, lo), hi)
    if s.is_float:
        return v
    raw_lo, raw_hi = (
        (-(2 ** (s.length - 1)), 2 ** (s.length - 1) - 1) if s.is_signed else (0, 2**s.length - 1)
    )
    raw = s.conversion.numeric_scaled_to_raw(v)
    if raw < raw_lo:
        return s.conversion.raw_to_scaled(raw_lo)
    if raw > raw_hi:
        return s.conversion.raw_to_scaled(raw_hi)
    return v


def _same(a, b) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        if type(a) is not type(b):
            return False
        return struct.pack("<d", a) == struct.pack("<d", b) or (math.isnan(a) and math.isnan(b))
    return type(a) is type(b) and a == b


@pytest.mark.parametrize("m", [m for _, m in MESSAGES], ids=lambda m: m.name)
@SETTINGS
@given(data=st.data())
def test_encode_is_cantools_encode_of_the_clamped_values(m, data) -> None:
    cs = _checksum_signal(m)
    codec = compile_message(m, checksum_signal=cs)
    values = {n: data.draw(_value(m.get_signal_by_name(n)), label=n) for n in codec.names}
    got = codec.encode(*(values[n] for n in codec.names))
    clamped = {n: _clamped(m.get_signal_by_name(n), v) for n, v in values.items()}
    if cs is not None:
        clamped[cs] = 0
    want = bytearray(m.encode(clamped, strict=False, scaling=True))
    if cs is not None:
        byte = codec.checksum_byte
        want[byte] = _reference_checksum(m.frame_id, want, byte)
    assert bytes(got) == bytes(want), (values, got.hex(), want.hex())


@pytest.mark.parametrize("m", [m for _, m in MESSAGES], ids=lambda m: m.name)
@SETTINGS
@given(data=st.data())
def test_decode_is_cantools_decode(m, data) -> None:
    cs = _checksum_signal(m)
    codec = compile_message(m, checksum_signal=cs)
    payload = bytearray(data.draw(st.binary(min_size=m.length, max_size=m.length)))
    if cs is not None:
        payload[codec.checksum_byte] = _reference_checksum(m.frame_id, payload, codec.checksum_byte)
    got = codec.decode(bytes(payload))
    want = m.decode(bytes(payload), decode_choices=False, scaling=True)
    assert len(got) == len(codec.names)
    for n, v in zip(codec.names, got):
        assert _same(v, want[n]), (n, v, want[n])


@pytest.mark.parametrize("m", [m for _, m in MESSAGES if _checksum_signal(m)], ids=lambda m: m.name)
@SETTINGS
@given(data=st.data())
def test_a_wrong_checksum_or_length_is_refused(m, data) -> None:
    codec = compile_message(m, checksum_signal="Checksum")
    payload = bytearray(data.draw(st.binary(min_size=m.length, max_size=m.length)))
    good = _reference_checksum(m.frame_id, payload, codec.checksum_byte)
    payload[codec.checksum_byte] = data.draw(st.integers(0, 255).filter(lambda b: b != good))
    with pytest.raises(CodecError, match="checksum"):
        codec.decode(bytes(payload))
    n = data.draw(st.integers(0, 64).filter(lambda n: n != m.length))
    with pytest.raises(CodecError, match="DLC"):
        codec.decode(bytes(n))


def test_the_checksum_depends_on_the_configured_id() -> None:
    m = cantools.database.load_file(str(dbc_path())).get_message_by_name("SSMP_TorqueCmd_W1")
    a = compile_message(m, 0x101, "Checksum")
    b = compile_message(m, 0x111, "Checksum")
    payload = a.encode(1.5, 1, 3)
    assert payload[:3] == b.encode(1.5, 1, 3)[:3] and payload[3] != b.encode(1.5, 1, 3)[3]
    with pytest.raises(CodecError):
        b.decode(payload)


def test_counters_wrap_only_through_the_caller() -> None:
    """Counter is a 4-bit field clamped to [0, 15] like every signal: 16 saturates at 15
    (the protocol's encoders pass `counter & 0xF`, so a counter wraps, never saturates)."""
    m = cantools.database.load_file(str(dbc_path())).get_message_by_name("SSMP_TorqueCmd_W1")
    c = compile_message(m, checksum_signal="Checksum", order=("Torque", "Enable", "Counter"))
    assert [c.decode(c.encode(0.0, 1, k))[2] for k in (0, 7, 15, 16, 99)] == [0, 7, 15, 15, 15]


def test_what_cannot_be_compiled_is_refused_at_load() -> None:
    big = cantools.database.can.Message(
        0x123, "Big", 8,
        [cantools.database.can.Signal("S", start=7, length=16, byte_order="big_endian")],
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"Big\.S: big-endian"):
        compile_message(big)


def test_a_value_beyond_a_field_without_range_saturates_not_wraps() -> None:
    """ODrive's Set_Input_Pos has signed 16-bit feed-forwards of 1 mNm and 1 mrev/s and
    no DBC range: +33 Nm is the field's +32.767 Nm, not a wrapped −32.536 Nm."""
    db = cantools.database.load_file(str(dbc_path("odrive-cansimple.dbc")))
    c = compile_message(db.get_message_by_name("Axis0_Set_Input_Pos"))
    assert c.names == ("Input_Pos", "Vel_FF", "Torque_FF")
    assert c.decode(c.encode(1.0, -40.0, 33.0)) == pytest.approx((1.0, -32.768, 32.767))


@st.composite
def _layouts(draw) -> cantools.database.Message:
    """A little-endian message of random signals: gaps, bit fields sharing bytes, whole
    aligned 8/16/32/64-bit fields, signed and unsigned, floats (aligned or not), the
    identity, integer and fractional conversions; 1 to 64 bytes."""
    length = draw(st.sampled_from([1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 64]))
    signals: list[cantools.database.Signal] = []
    bit = 0
    while len(signals) < 12:
        bit += draw(st.integers(0, 9))
        room = 8 * length - bit
        if room <= 0:
            break
        if draw(st.booleans()):  # whole bytes of a natural size where it fits
            bit += -bit % 8
            sizes = [n for n in (8, 16, 32, 64) if n <= 8 * length - bit]
            if not sizes:
                break
            size = draw(st.sampled_from(sizes))
        else:
            size = draw(st.integers(1, min(room, 64)))
        is_float = size in (32, 64) and draw(st.integers(0, 3)) == 0
        scaled = not is_float and size <= 32  # wider: raw values beyond a double's 53 bits
        scale = draw(st.sampled_from([1, 1, 0.5, 0.01, 3])) if scaled else 1
        offset = draw(st.sampled_from([0, 0, -5.5, 10])) if scaled else 0
        conversion = cantools.database.conversion.BaseConversion.factory(
            scale=scale, offset=offset, is_float=is_float
        )
        signed = not is_float and draw(st.booleans())
        signals.append(
            cantools.database.can.Signal(
                f"S{len(signals)}", start=bit, length=size, is_signed=signed, conversion=conversion
            )
        )
        bit += size
    if not signals:
        signals.append(cantools.database.can.Signal("S0", start=0, length=1))
    return cantools.database.can.Message(0x123, "Synthetic", length, signals, is_fd=length > 8)


def _with_checksum(
    m: cantools.database.Message, wanted: bool
) -> tuple[cantools.database.Message, str | None]:
    """`m` with a Checksum signal in its first byte no signal uses, if `wanted` and there
    is one (the ssmp rule: tests/test_codec.py's `_reference_checksum`)."""
    used = {b for s in m.signals for b in range(s.start // 8, (s.start + s.length - 1) // 8 + 1)}
    free = [b for b in range(m.length) if b not in used]
    if not wanted or not free:
        return m, None
    checksum = cantools.database.can.Signal("Checksum", start=8 * free[0], length=8)
    message = cantools.database.can.Message(
        m.frame_id, m.name, m.length, [*m.signals, checksum], is_fd=m.is_fd
    )
    return message, "Checksum"


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_any_layout_encodes_and_decodes_as_cantools(data) -> None:
    """Beyond the DBCs of dbc/: the struct layout of byte-aligned containers (bit fields
    in a shared container, whole fields) and the shift-and-mask fallback, on layouts
    drawn at random, with and without a checksum byte, against cantools (the checksum
    written into cantools' bytes by the rule, `_reference_checksum`)."""
    m = data.draw(_layouts(), label="layout")
    m, cs = _with_checksum(m, data.draw(st.booleans(), label="checksum"))
    codec = compile_message(m, checksum_signal=cs)
    values = {n: data.draw(_value(m.get_signal_by_name(n)), label=n) for n in codec.names}
    got = codec.encode(*(values[n] for n in codec.names))
    clamped = {n: _clamped(m.get_signal_by_name(n), v) for n, v in values.items()}
    want = bytearray(m.encode(clamped | ({cs: 0} if cs else {}), strict=False, scaling=True))
    if cs:
        want[codec.checksum_byte] = _reference_checksum(m.frame_id, want, codec.checksum_byte)
    assert bytes(got) == bytes(want), (values, got.hex(), want.hex())
    payload = bytearray(data.draw(st.binary(min_size=m.length, max_size=m.length), label="payload"))
    if cs:
        byte = codec.checksum_byte
        payload[byte] = _reference_checksum(m.frame_id, payload, byte)
    decoded = m.decode(payload, decode_choices=False, scaling=True)
    for n, v in zip(codec.names, codec.decode(payload), strict=True):
        assert _same(v, decoded[n]), (n, v, decoded[n])
