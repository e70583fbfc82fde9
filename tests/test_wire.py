"""The wire codec, byte for byte against the real `openpi_client.msgpack_numpy` (principle 6)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from openpi_client import msgpack_numpy as openpi

from proxy import wire
from proxy.errors import WireError
from proxy.guidance import Decision
from proxy.payloads import make_observation
from proxy.session import Session, Timing

ACCEPTED_DTYPES = [
    "|u1",
    "|i1",
    "<u2",
    "<i2",
    "<i4",
    "<u4",
    "<i8",
    "<u8",
    "<f2",
    "<f4",
    "<f8",
    "|b1",
    ">f8",
    ">i4",
    "<U3",
    "|S4",
    "<M8[s]",
    "<m8[ms]",
]


def _arrays():
    dtypes = st.sampled_from(ACCEPTED_DTYPES).map(np.dtype)
    return hnp.arrays(dtypes, hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5))


scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(allow_nan=False),
    st.text(max_size=20),
    st.binary(max_size=20),
    st.builds(np.float32, st.floats(width=32, allow_nan=False)),
    st.builds(np.int64, st.integers(-(2**63), 2**63 - 1)),
    st.builds(np.bool_, st.booleans()),
    st.builds(np.float64, st.floats(allow_nan=False)),
)
values = st.recursive(
    st.one_of(scalars, _arrays()),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=12,
)


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, dict):
        return isinstance(b, dict) and list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, list) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b or (isinstance(a, np.generic) and a == b)


@settings(max_examples=300, deadline=None)
@given(values)
def test_pack_is_byte_identical_to_openpi(value):
    assert wire.packb(value) == openpi.packb(value)


@settings(max_examples=300, deadline=None)
@given(values)
def test_unpack_agrees_with_openpi(value):
    frame = openpi.packb(value)
    ours, theirs = wire.unpackb(frame), openpi.unpackb(frame)
    assert _same(theirs, ours)


@pytest.mark.parametrize("payload", ["libero", "aloha", "droid"])
def test_robot_payloads_round_trip_byte_for_byte(payload):
    obs = make_observation(payload, seed=3)
    frame = openpi.Packer().pack(obs)
    assert wire.packb(obs) == frame
    again = wire.unpackb(frame)
    assert wire.packb(again) == frame
    for value in again.values():
        if isinstance(value, np.ndarray):
            assert not value.flags.writeable  # openpi's decoded arrays are read-only too


@pytest.mark.parametrize(
    "value",
    [
        np.zeros(3, dtype=np.complex128),
        np.complex64(1j),
        np.array([object()], dtype=object),
        np.zeros(2, dtype=[("a", "<f4")]),
    ],
)
def test_refused_dtypes_are_refused_like_openpi(value):
    with pytest.raises(ValueError):
        openpi.packb(value)
    with pytest.raises(WireError, match="unsupported dtype"):
        wire.packb(value)


def test_unknown_types_are_refused():
    with pytest.raises(WireError, match="cannot encode"):
        wire.packb({"x": object()})


def _array_map(dtype="<f4", shape=(2,), data=b"\0" * 8):
    """An observation whose one value is an ndarray map, built by hand so it can be wrong."""
    array = {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": list(shape)}
    return msgpack.packb({"x": array})


@pytest.mark.parametrize(
    "frame, message",
    [
        (b"\xc1", "malformed msgpack"),
        (b"\x82\xa1a", "malformed msgpack"),
        (msgpack.packb({1: 2}), "int is not allowed for map key"),
        (_array_map(dtype="|O8"), "unsupported dtype"),
        (_array_map(dtype="<c8"), "unsupported dtype"),
        (_array_map(dtype="nonsense"), "malformed ndarray map"),
        (_array_map(shape=(3,)), "needs 12 bytes, data has 8"),
        (_array_map(shape=(-1,)), "not a list of sizes"),
        (_array_map(data="text"), "not bytes"),
        (msgpack.packb({"x": {b"__ndarray__": True}}), "malformed ndarray map"),
        (msgpack.packb({"x": {b"__npgeneric__": True, b"data": 1, b"dtype": "<c8"}}), "unsupported dtype"),
    ],
)
def test_bad_frames_raise_wire_error_with_a_reason(frame, message):
    with pytest.raises(WireError, match=message):
        wire.unpackb(frame)
    with pytest.raises(WireError):
        wire.split_observation(frame)


def test_split_needs_a_map_and_nothing_after_it():
    with pytest.raises(WireError, match="not a msgpack map"):
        wire.split_observation(msgpack.packb([1, 2]))
    with pytest.raises(WireError, match="trailing bytes"):
        wire.split_observation(msgpack.packb({"a": 1}) + b"\x01")
    with pytest.raises(WireError, match="not a numpy value"):
        wire.split_observation(openpi.packb(np.zeros(2)))
    with pytest.raises(WireError, match="empty"):
        wire.split_observation(b"")
    with pytest.raises(WireError, match="binary frame"):
        wire.split_observation("text")


def test_split_without_side_channel_forwards_the_same_bytes():
    frame = openpi.packb(make_observation("libero", seed=1))
    split = wire.split_observation(frame)
    assert split.forward is frame
    assert split.side == {}
    assert tuple(split.observation) == ("observation/image", "observation/wrist_image", "observation/state", "prompt")


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(st.booleans(), st.text(max_size=6), values), max_size=20, unique_by=lambda t: (t[0], t[1])),
)
def test_split_is_byte_identical_to_packing_the_stripped_dict(entries):
    obs = {("reguide/" + k if side else "k" + k): v for side, k, v in entries}
    split = wire.split_observation(openpi.packb(obs))
    kept = {k: v for k, v in obs.items() if not k.startswith("reguide/")}
    assert split.forward == openpi.packb(kept)
    assert list(split.observation) == list(kept) and all(_same(kept[k], split.observation[k]) for k in kept)
    assert set(split.side) == {k for k in obs if k.startswith("reguide/")}
    assert all(_same(obs[k], split.side[k]) for k in split.side)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.text(max_size=6), values), max_size=12, unique_by=lambda t: t[0]), values,
       st.integers(0, 12))
def test_patching_an_entry_is_byte_identical_to_packing_the_changed_dict(entries, new, where):
    """`wire.patch_entry`, which makes a relayed reply's server_timing the session's own without
    decoding the reply: the bytes of decoding it, setting the entry and packing it again."""
    result = {"k" + k: v for k, v in entries}
    items = list(result.items())
    items.insert(min(where, len(items)), ("server_timing", {"infer_ms": 1.5, "prev_total_ms": 9.0}))
    frame = openpi.packb(dict(items))
    changed = dict(items) | {"server_timing": new}
    assert wire.patch_entry(frame, "server_timing", lambda old: new) == openpi.packb(changed)
    assert wire.patch_entry(openpi.packb(result), "server_timing", lambda old: new) == openpi.packb(result)


def test_patching_an_entry_of_a_frame_that_is_not_a_map_fails_with_a_reason():
    with pytest.raises(WireError):
        wire.patch_entry(openpi.packb([1, 2]), "server_timing", lambda old: old)
    with pytest.raises(WireError):
        wire.patch_entry(openpi.packb({"server_timing": {"a": 1}})[:-3], "server_timing", lambda old: old)


@pytest.mark.parametrize("n", [0, 15, 16, 65535, 65536])
def test_map_header_matches_msgpack(n):
    assert wire.map_header(n) == msgpack.packb({i: 0 for i in range(n)}, strict_types=False)[: len(wire.map_header(n))]


@settings(max_examples=2000, deadline=None)
@given(st.binary(max_size=256))
def test_fuzz_decoder_raises_only_wire_error(data):
    for decode in (wire.unpackb, wire.split_observation):
        try:
            decode(data)
        except WireError:
            pass


@settings(max_examples=500, deadline=None)
@given(values, st.data())
def test_fuzz_mutated_frames_raise_only_wire_error(value, data):
    frame = bytearray(openpi.packb({"v": value}))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(frame) - 1))
        frame[i] = data.draw(st.integers(0, 255))
    try:
        wire.split_observation(bytes(frame))
    except WireError:
        pass


def test_a_new_step_of_the_same_robot_matches_the_layout_and_a_changed_frame_does_not():
    first = make_observation("libero", seed=0)
    layout = wire.FrameLayout.of(openpi.packb(first))
    step = make_observation("libero", seed=1)  # new pixels and joint values
    assert layout.matches(openpi.packb(step)) and openpi.packb(step) != openpi.packb(first)
    changed = [
        {**step, "prompt": "put the mug on the plate"},
        {**step, "observation/state": step["observation/state"].astype(np.float32)},
        {**step, "observation/state": np.zeros(9)},
        {**step, "observation/image": step["observation/image"].view(np.int8)},  # same bytes, other dtype
        {**step, "extra": 1},
    ]
    for obs in changed:
        assert not layout.matches(openpi.packb(obs))


def _mutate_inside_and_outside_array_data(frame: bytes, data) -> bytes:
    spans = wire._array_data_spans(frame)
    out = bytearray(frame)
    for _ in range(data.draw(st.integers(1, 4))):
        if spans and data.draw(st.booleans()):
            a, b = data.draw(st.sampled_from(spans))
            if b == a:
                continue
            i = data.draw(st.integers(a, b - 1))
        else:
            i = data.draw(st.integers(0, len(out) - 1))
        out[i] = data.draw(st.integers(0, 255))
    return bytes(out)


@settings(max_examples=500, deadline=None)
@given(st.dictionaries(st.text(max_size=8), values, max_size=4), st.data())
def test_a_frame_that_matches_a_layout_decodes_as_surely_as_the_frame_it_came_from(obs, data):
    frame = openpi.packb(obs)
    layout = wire.FrameLayout.of(frame)
    assert layout is not None and layout.matches(frame)
    mutated = _mutate_inside_and_outside_array_data(frame, data)
    if layout.matches(mutated):
        split = wire.split_observation(mutated)  # raises if the layout let through a frame openpi cannot decode
        assert split.forward is mutated and not split.side


def test_session_decodes_the_first_frame_and_lets_its_successors_through_by_layout():
    session = Session(1, "test")
    first = session.prepare(openpi.packb(make_observation("libero", seed=0)))
    assert first.observation is not None
    frame = openpi.packb(make_observation("libero", seed=1))
    step = session.prepare(frame)
    assert step.forward is frame and step.observation is None and session.requests == 2
    bad = openpi.packb(make_observation("libero", seed=1)).replace(b"<f8", b"<c8")  # same size, complex dtype
    with pytest.raises(WireError, match="unsupported dtype"):
        session.prepare(bad)


class _FailingEngine:
    """An engine with a bug: it asks for the policy, then fails on the chunk."""

    wants_first_frame = False

    def observe(self, side):
        return Decision(True, None, {"mode": "policy", "cause": "policy"})

    def on_chunk(self, chunk):
        raise RuntimeError("a bug in the engine")


def test_an_engine_failure_answers_with_the_policy_chunk_and_relays_the_rest_unguided(caplog):
    session = Session(1, "test", engine=_FailingEngine())
    actions = np.arange(14, dtype=np.float64).reshape(2, 7)
    reply = openpi.packb({"actions": actions})
    split = session.prepare(openpi.packb(make_observation("libero", seed=0)))
    assert session.observe(split).query
    with caplog.at_level("ERROR", logger="reguide.proxy"):
        out = openpi.unpackb(session.finish(reply, split, Timing(1.0, 0.1)))
    assert np.array_equal(out["actions"], actions)   # the policy's own chunk, not lost
    assert out["reguide"]["mode"] == "passthrough" and "engine failed in on_chunk" in out["reguide"]["cause"]
    assert "guidance_error" in caplog.text and "a bug in the engine" in caplog.text
    split = session.prepare(openpi.packb(make_observation("libero", seed=1)))
    assert session.observe(split) is None                # the rest of the session is relayed
    out = openpi.unpackb(session.finish(reply, split, Timing(1.0, 0.1)))
    assert np.array_equal(out["actions"], actions) and "guidance stopped" in out["reguide"]["cause"]
