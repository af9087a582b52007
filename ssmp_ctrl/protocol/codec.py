"""DBC messages compiled to straight-line Python when the DBC is loaded.

cantools stays the source of truth: `compile_message` reads a cantools `Message`
(start bits, lengths, signedness, scale, offset, range, float or integer) and
generates one encode and one decode function for it, with every constant folded in.
Encoding clamps each signal to its DBC range in physical units (as cantools'
``strict`` check would refuse, we saturate: a wrapped int16 torque would reverse a
wheel), converts to raw exactly as cantools' conversions do (``round((v - offset) /
scale)``), saturates an integer raw value at its field's ends where the DBC range does
not keep it inside (ODrive's file gives no ranges; cantools raises OverflowError for
such a value even with ``strict=False``), and packs the raw fields: with one `struct`
when the payload splits into byte-aligned containers of 1, 2, 4 or 8 bytes (a signal
that shares its container with others is a bit field in it: SSMP_Feedback is
``<HhhBB``), else with shifts and masks into one integer; decoding unpacks and scales
each field as cantools does (``raw * scale + offset``). So the bytes and
values are the ones cantools gives, bit for bit (tests/test_codec.py checks that with
hypothesis), at a fraction of the cost: no dict, no bitstruct, no per-signal objects.

An optional checksum signal is filled in on encode and checked on decode with the
ssmp rule: 0xFF XOR (sum of the other payload bytes + both ID bytes) mod 256. With a
struct layout the encoder sums the raw values' bytes arithmetically (`_byte_sum`) and
packs once, checksum included.

Supported: little-endian (Intel) integer signals and 32/64-bit IEEE floats, not
multiplexed, in messages of up to 64 bytes (CAN FD). Anything else raises
`ValueError` naming the signal, so a DBC the codec cannot compile is refused at load
time, never mis-encoded.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cantools

_FLOAT = {32: struct.Struct("<f"), 64: struct.Struct("<d")}


class CodecError(ValueError):
    """A payload that fails its length or checksum check."""


@dataclass(frozen=True)
class CompiledMessage:
    """One DBC message as generated functions.

    `encode(*values)` takes the signals in `names` order (the checksum, if any, is not
    among them) and returns the payload as `bytes`; `decode(data)` returns
    the values in the same order, after checking length and checksum."""

    name: str
    frame_id: int
    length: int
    names: tuple[str, ...]
    checksum_byte: int | None
    encode: Callable[..., bytes]
    decode: Callable[[bytes | bytearray], tuple]
    source: str  # the generated code, for reading and debugging


def _literal(x: float | int) -> str:
    return repr(x)


def compile_message(
    message: cantools.database.Message,
    frame_id: int | None = None,
    checksum_signal: str | None = None,
    order: Sequence[str] | None = None,
) -> CompiledMessage:
    """Generate the codec of `message` sent at `frame_id` (default: the DBC's ID).

    `checksum_signal` names an 8-bit byte-aligned signal that carries the ssmp
    checksum; `order` the signals' argument order (default: by start bit)."""
    frame_id = message.frame_id if frame_id is None else frame_id
    length = message.length
    signals = {s.name: s for s in message.signals}
    checksum_byte = None
    if checksum_signal is not None:
        cs = signals[checksum_signal]
        if cs.length != 8 or cs.start % 8 or cs.byte_order != "little_endian":
            raise ValueError(f"{message.name}.{cs.name}: a checksum is one whole byte")
        checksum_byte = cs.start // 8
    names = tuple(
        order
        if order is not None
        else [s.name for s in sorted(message.signals, key=lambda s: s.start)]
    )
    names = tuple(n for n in names if n != checksum_signal)
    missing = set(signals) - set(names) - {checksum_signal}
    if missing:
        raise ValueError(f"{message.name}: signals left out of the order: {sorted(missing)}")
    for s in message.signals:
        if s.byte_order != "little_endian":
            raise ValueError(f"{message.name}.{s.name}: big-endian signals are not compiled")
        if s.multiplexer_ids or s.is_multiplexer:
            raise ValueError(f"{message.name}.{s.name}: multiplexed signals are not compiled")
        if s.is_float and s.length not in _FLOAT:
            raise ValueError(f"{message.name}.{s.name}: a float signal is 32 or 64 bits")
        if s.start + s.length > 8 * length:
            raise ValueError(f"{message.name}.{s.name}: beyond the message's {length} bytes")

    env: dict[str, object] = {"_F32": _FLOAT[32], "_F64": _FLOAT[64], "CodecError": CodecError}
    args = [f"v{i}" for i in range(len(names))]
    index = {n: i for i, n in enumerate(names)}
    enc = [f"def encode({', '.join(args)}):"]
    dec = ["def decode(data):"]
    dec.append(f"    if len(data) != {length}:")
    dec.append(f"        raise CodecError(f'{message.name}: DLC {{len(data)}}, expected {length}')")
    layout = _containers(message)
    if layout is not None:  # one struct (un)pack of byte-aligned containers does the bytes
        env["_S"] = struct.Struct(layout[0])
        targets = []
        for g, (byte0, size, sigs) in enumerate(layout[1]):
            if _whole(sigs, size):
                name = sigs[0].name
                targets.append("_cs" if name == checksum_signal else f"x{index[name]}")
                continue
            targets.append(f"w{g}")
            for sig in sigs:  # a field of the container: shift, mask, sign
                i, shift, bits = index[sig.name], sig.start - 8 * byte0, sig.length
                field = f"w{g} >> {shift}" if shift else f"w{g}"
                if shift + bits < 8 * size:
                    field = (
                        f"({field}) & {(1 << bits) - 1:#x}"
                        if shift
                        else f"{field} & {(1 << bits) - 1:#x}"
                    )
                dec.append(f"    x{i} = {field}")
                if sig.is_signed:
                    dec.append(f"    if x{i} >> {bits - 1}: x{i} -= {1 << bits:#x}")
        if targets:
            dec.insert(3, f"    {', '.join(targets)}, = _S.unpack(data)")
    else:
        enc.append("    r = 0")
        dec.append("    r = int.from_bytes(data, 'little')")
    outs = []
    for i, name in enumerate(names):
        s, v = signals[name], args[i]
        conv = s.conversion
        if type(conv).__name__ == "NamedSignalConversion":
            conv = conv._conversion  # value tables play no part: decode_choices=False
        scale, offset = conv.scale, conv.offset
        mask = (1 << s.length) - 1
        # encode: clamp in physical units, then raw as cantools' conversion computes it
        if s.minimum is not None:
            enc.append(f"    if {v} < {_literal(s.minimum)}: {v} = {_literal(s.minimum)}")
        if s.maximum is not None:
            enc.append(f"    if {v} > {_literal(s.maximum)}: {v} = {_literal(s.maximum)}")
        conv_name = type(conv).__name__
        if conv_name == "IdentityConversion":
            raw = v if s.is_float else f"round({v})"
        elif conv_name == "LinearIntegerConversion":
            env[f"_c{i}"] = conv.numeric_scaled_to_raw
            raw = f"_c{i}({v})"
        else:  # LinearConversion; v - 0 is v, also for -0.0
            raw = (
                f"({v} - {_literal(offset)}) / {_literal(scale)}"
                if offset
                else f"{v} / {_literal(scale)}"
            )
            raw = raw if s.is_float else f"round({raw})"
        if not s.is_float and not _fits(s):
            # the DBC range (if any) leaves room beyond the field: saturate the raw value
            # at the field's ends (cantools refuses such a value; wrapping it would turn
            # e.g. +33 Nm in a signed 16-bit field of 1 mNm into −32.5 Nm)
            lo_raw, hi_raw = _field(s)
            enc.append(f"    a{i} = {raw}")
            enc.append(f"    if a{i} < {lo_raw}: a{i} = {lo_raw}")
            enc.append(f"    elif a{i} > {hi_raw}: a{i} = {hi_raw}")
            raw = f"a{i}"
        if layout is not None:
            if raw != f"a{i}":
                enc.append(f"    a{i} = {raw}")
        else:
            if s.is_float:
                f = "_F32" if s.length == 32 else "_F64"
                raw = f"int.from_bytes({f}.pack({raw}), 'little')"
            enc.append(f"    r |= ({raw} & {mask:#x}) << {s.start}")
        # decode without a struct layout: shift, mask, sign
        if layout is None:
            field = f"(r >> {s.start}) & {mask:#x}" if s.start else f"r & {mask:#x}"
            dec.append(f"    x{i} = {field}")
            if s.is_float:
                f = "_F32" if s.length == 32 else "_F64"
                dec.append(f"    x{i} = {f}.unpack(x{i}.to_bytes({s.length // 8}, 'little'))[0]")
            elif s.is_signed:
                dec.append(f"    if x{i} >> {s.length - 1}: x{i} -= {1 << s.length:#x}")
        # scale as cantools does (raw * scale + offset); + 0 changes nothing but -0.0,
        # which a positive scale never gives
        if conv_name == "IdentityConversion":
            outs.append(f"x{i}")
        elif conv_name == "LinearIntegerConversion":
            outs.append(f"x{i} * {int(scale)} + {int(offset)}")
        elif offset == 0 and scale > 0:
            outs.append(f"x{i} * {_literal(scale)}")
        else:
            outs.append(f"x{i} * {_literal(scale)} + {_literal(offset)}")
    seed = (frame_id & 0xFF) + (frame_id >> 8)  # the checksum's: both ID bytes
    if layout is not None:
        fields, sums = [], []  # the pack's arguments; the byte sums of the other containers
        for g, (byte0, size, sigs) in enumerate(layout[1]):
            if _whole(sigs, size):
                sig = sigs[0]
                if sig.name == checksum_signal:
                    fields.append("_cs")
                    continue
                value = f"a{index[sig.name]}"
            else:
                parts = []
                for sig in sigs:
                    shift, m = sig.start - 8 * byte0, (1 << sig.length) - 1
                    parts.append(
                        f"((a{index[sig.name]} & {m:#x}) << {shift})"
                        if shift
                        else f"(a{index[sig.name]} & {m:#x})"
                    )
                value = " | ".join(parts)
                if checksum_byte is not None:  # used twice: the pack and the sum
                    enc.append(f"    c{g} = {value}")
                    value = f"c{g}"
            fields.append(value)
            if checksum_byte is not None:
                sums.append(_byte_sum(value, size, sigs))
        if checksum_byte is not None:
            # the checksum from the raw values, not from packed bytes: one pack
            total = " + ".join([str(seed), *sums])
            enc.append(f"    _cs = 0xFF ^ (({total}) & 0xFF)")
        enc.append(f"    return _S.pack({', '.join(fields)})")
    elif checksum_byte is not None:
        enc.append(f"    d = r.to_bytes({length}, 'little')")
        cs = f"(0xFF ^ (({seed} + sum(d)) & 0xFF))"
        enc.append(f"    return (r | {cs} << {8 * checksum_byte}).to_bytes({length}, 'little')")
    else:
        enc.append(f"    return r.to_bytes({length}, 'little')")
    if checksum_byte is not None:
        cs = "_cs" if layout is not None else f"data[{checksum_byte}]"
        dec.append(f"    if {cs} != 0xFF ^ (({seed} + sum(data) - {cs}) & 0xFF):")
        dec.append(f"        raise CodecError('{message.name}: checksum mismatch')")
    dec.append(f"    return ({', '.join(outs)}{',' if len(outs) == 1 else ''})")
    source = "\n".join(enc) + "\n\n" + "\n".join(dec) + "\n"
    exec(compile(source, f"<codec {message.name}>", "exec"), env)  # generated above
    return CompiledMessage(
        message.name,
        frame_id,
        length,
        names,
        checksum_byte,
        env["encode"],  # type: ignore[arg-type]
        env["decode"],  # type: ignore[arg-type]
        source,
    )


_INT_CODES = {8: "b", 16: "h", 32: "i", 64: "q"}


def _field(sig: cantools.database.Signal) -> tuple[int, int]:
    """The raw values an integer signal's field holds."""
    if sig.is_signed:
        return -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    return 0, (1 << sig.length) - 1


def _fits(sig: cantools.database.Signal) -> bool:
    """The clamped raw values of an integer signal stay within its field (so `struct`
    packs what the shifts and masks would); floats always do (they are clamped or raise
    alike)."""
    if sig.is_float:
        return True
    if sig.minimum is None or sig.maximum is None:
        return False
    conv = sig.conversion
    if type(conv).__name__ == "NamedSignalConversion":
        conv = conv._conversion
    lo, hi = (conv.numeric_scaled_to_raw(v) for v in (sig.minimum, sig.maximum))
    field_lo, field_hi = _field(sig)
    return field_lo <= lo <= hi <= field_hi


def _containers(
    message: cantools.database.Message,
) -> tuple[str, list[tuple[int, int, list[cantools.database.Signal]]]] | None:
    """The message as byte-aligned containers of 1, 2, 4 or 8 bytes, each holding the
    signals whose bytes overlap: a `struct` format (``x`` for unused bytes) and the
    containers (first byte, size, signals by start bit). A container that is one whole
    signal is packed as that signal (signed, unsigned or float); any other is unsigned
    and its signals are fields in it. None if a container has another size or a float
    shares one (shifts and masks on the whole payload then)."""
    groups: list[list] = []  # [first byte, end byte, signals]
    for sig in sorted(message.signals, key=lambda s: s.start):
        first, end = sig.start // 8, (sig.start + sig.length - 1) // 8 + 1
        if groups and first < groups[-1][1]:
            groups[-1][1] = max(groups[-1][1], end)
            groups[-1][2].append(sig)
        else:
            groups.append([first, end, [sig]])
    fmt, byte, out = "<", 0, []
    for first, end, sigs in groups:
        size = end - first
        if 8 * size not in _INT_CODES:
            return None
        if _whole(sigs, size):
            sig = sigs[0]
            if sig.is_float:
                code = "f" if sig.length == 32 else "d"
            else:
                code = _INT_CODES[sig.length]
                code = code if sig.is_signed else code.upper()
        elif any(s.is_float for s in sigs):
            return None
        else:
            code = _INT_CODES[8 * size].upper()
        fmt += "x" * (first - byte) + code
        byte = end
        out.append((first, size, sigs))
    return fmt + "x" * (message.length - byte), out


def _byte_sum(value: str, size: int, sigs: list[cantools.database.Signal]) -> str:
    """Python for a number equal, modulo 256 (all the checksum keeps), to the sum of the
    bytes `struct` packs a container's raw `value` into: byte k of an integer is
    ``(value >> 8k) & 0xFF``, and the mask changes nothing modulo 256, for a negative
    value (two's complement; ``>>`` is arithmetic) too."""
    if len(sigs) == 1 and sigs[0].is_float:
        return f"sum({'_F32' if sigs[0].length == 32 else '_F64'}.pack({value}))"
    return " + ".join([value, *(f"({value} >> {8 * k})" for k in range(1, size))])


def _whole(sigs: list[cantools.database.Signal], size: int) -> bool:
    """The container is one signal, all its bits."""
    return len(sigs) == 1 and sigs[0].start % 8 == 0 and sigs[0].length == 8 * size
