"""The CiA 402 PDOs through the one compiled codec (`drivers.cia402.PdoLayout`), bit for
bit against canopen, where the layout comes from (its `PdoVariable.raw` packs the map's
data), and against cantools' encode/decode of the same layout (`pdo_message`).

Maps: the driver's own (RPDO 0x6040 + 0x6071; TPDO1 0x6041 + 0x6064 + 0x6077; TPDO2
0x606C) and arbitrary ones drawn by hypothesis from the SIL drive's EDS: any sequence of
its mappable numeric objects up to 64 bits, so odd offsets and widths are covered."""

from __future__ import annotations

import canopen
import pytest
from canopen.objectdictionary import ODVariable, datatypes
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.cia402 import RPDO, TPDOS, PdoLayout, eds_path, pdo_message

OD = canopen.import_od(str(eds_path()), 1)
NUMERIC = {
    datatypes.INTEGER8: (True, 8), datatypes.UNSIGNED8: (False, 8),
    datatypes.INTEGER16: (True, 16), datatypes.UNSIGNED16: (False, 16),
    datatypes.INTEGER32: (True, 32), datatypes.UNSIGNED32: (False, 32),
}  # fmt: skip
OBJECTS = sorted(
    obj.index
    for obj in OD.values()
    if isinstance(obj, ODVariable) and obj.data_type in NUMERIC and obj.index >= 0x6000
)
SETTINGS = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _pdo(indices: tuple[int, ...], cob_id: int = 0x181):
    node = canopen.RemoteNode(1, OD)
    canopen.Network().add_node(node)
    pdo = node.tpdo[1]
    pdo.clear()
    for index in indices:
        pdo.add_variable(index)
    pdo.cob_id = cob_id
    return pdo


def _values(indices: tuple[int, ...]) -> st.SearchStrategy:
    parts = []
    for index in indices:
        signed, bits = NUMERIC[OD[index].data_type]
        lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
        parts.append(st.integers(lo, hi))
    return st.tuples(*parts)


def _maps() -> st.SearchStrategy:
    def fits(indices: tuple[int, ...]) -> bool:
        return sum(NUMERIC[OD[i].data_type][1] for i in indices) <= 64

    return (
        st.lists(st.sampled_from(OBJECTS), min_size=1, max_size=6, unique=True)
        .map(tuple)
        .filter(fits)
    )


DRIVER_MAPS = [RPDO[2], *(objects for _, _, objects in TPDOS)]


def _check_encode(indices: tuple[int, ...], values: tuple[int, ...]) -> None:
    pdo = _pdo(indices)
    for var, value in zip(pdo.map, values):
        var.raw = value  # canopen packs it into pdo.data
    layout = PdoLayout.of(pdo)
    assert layout.indices == indices and layout.size == len(pdo.data)
    ours = bytes(layout.codec.encode(*values))
    assert ours == bytes(pdo.data)
    message = pdo_message(pdo)
    names = [s.name for s in message.signals]
    assert ours == message.encode(dict(zip(names, values)), strict=True)


def _check_decode(indices: tuple[int, ...], payload: bytes) -> None:
    pdo = _pdo(indices)
    layout = PdoLayout.of(pdo)
    pdo.data = bytearray(payload)
    assert layout.codec.decode(payload) == tuple(var.raw for var in pdo.map)
    message = pdo_message(pdo)
    want = message.decode(payload, decode_choices=False)
    assert layout.codec.decode(payload) == tuple(want[s.name] for s in message.signals)


@pytest.mark.parametrize("indices", DRIVER_MAPS, ids=lambda t: "+".join(f"{i:04X}" for i in t))
@SETTINGS
@given(data=st.data())
def test_the_driver_pdos_encode_as_canopen_and_cantools(indices, data) -> None:
    _check_encode(indices, data.draw(_values(indices)))


@pytest.mark.parametrize("indices", DRIVER_MAPS, ids=lambda t: "+".join(f"{i:04X}" for i in t))
@SETTINGS
@given(data=st.data())
def test_the_driver_pdos_decode_as_canopen_and_cantools(indices, data) -> None:
    size = (sum(NUMERIC[OD[i].data_type][1] for i in indices) + 7) // 8
    _check_decode(indices, data.draw(st.binary(min_size=size, max_size=size)))


@SETTINGS
@given(data=st.data())
def test_any_map_of_the_eds_round_trips_as_canopen_packs_it(data) -> None:
    indices = data.draw(_maps())
    _check_encode(indices, data.draw(_values(indices)))
    size = (sum(NUMERIC[OD[i].data_type][1] for i in indices) + 7) // 8
    _check_decode(indices, data.draw(st.binary(min_size=size, max_size=size)))


def test_a_value_beyond_its_object_saturates() -> None:
    """canopen refuses an out-of-range value (struct.error); the codec saturates, as for
    every DBC signal without a range: +40000 in INTEGER16 0x6071 is +32767, no wrap."""
    layout = PdoLayout.of(_pdo(RPDO[2], 0x201))
    assert layout.codec.decode(layout.codec.encode(0x000F, 40000)) == (0x000F, 32767)
    assert layout.codec.decode(layout.codec.encode(-1, -40000)) == (0, -32768)
