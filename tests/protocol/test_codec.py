"""Property tests of the array codec: round trips, and every bad input refused with a wire code."""

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from koopmanflow.protocol import (ALLOWED_DTYPES, BAD_REQUEST, TOO_LARGE, Limits, ProtocolError, packb, unpackb)

DTYPES = st.sampled_from([np.dtype(d) for d in ALLOWED_DTYPES])
ARRAYS = DTYPES.flatmap(lambda dt: hnp.arrays(dt, hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5)))
SCALARS = st.none() | st.booleans() | st.integers(-2**63, 2**63 - 1) | st.floats(allow_nan=False) | st.text(max_size=8)
MESSAGES = st.recursive(SCALARS | ARRAYS, lambda inner: st.lists(inner, max_size=4)
                        | st.dictionaries(st.text(max_size=6), inner, max_size=4), max_leaves=10)


def same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and (
            a.tobytes() == b.tobytes())
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return a == b


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(MESSAGES)
def test_round_trip_is_exact(msg):
    assert same(msg, unpackb(packb(msg)))


@settings(max_examples=60, deadline=None)
@given(ARRAYS)
def test_non_contiguous_and_big_endian_arrays_round_trip_by_value(a):
    t = a.T  # a transposed (Fortran-order) view
    out = unpackb(packb({"x": t, "b": a.astype(a.dtype.newbyteorder(">"))}))
    np.testing.assert_array_equal(out["x"], t)
    np.testing.assert_array_equal(out["b"], a)
    assert out["b"].dtype == a.dtype.newbyteorder("<")


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_never_raise_anything_but_protocol_errors(buf):
    try:
        unpackb(buf)
    except ProtocolError as e:
        assert e.code in (BAD_REQUEST, TOO_LARGE)


@settings(max_examples=80, deadline=None)
@given(MESSAGES, st.data())
def test_truncated_messages_are_bad_requests(msg, data):
    buf = packb(msg)
    cut = data.draw(st.integers(0, len(buf) - 1))
    with pytest.raises(ProtocolError) as ei:
        unpackb(buf[:cut])
    assert ei.value.code == BAD_REQUEST


@pytest.mark.parametrize("bad", [np.array([object()]), np.array(["a", "b"]), np.zeros(3, np.complex64),
                                 np.array([b"x"]), np.zeros(2, "datetime64[s]")])
def test_disallowed_dtypes_are_refused_at_encode(bad):
    with pytest.raises(ProtocolError) as ei:
        packb({"x": bad})
    assert ei.value.code == BAD_REQUEST and "allowed dtypes" in ei.value.message


def test_unknown_dtype_code_and_bad_headers_are_refused_at_decode():
    ok = packb(np.zeros(2, np.float32))
    ext = msgpack.unpackb(ok, ext_hook=lambda c, d: (c, d))
    code, data = ext
    cases = {
        "dtype code": bytes([200]) + data[1:],  # not in the allow-list (e.g. a peer trying object arrays)
        "size": data[:-1],  # payload shorter than shape * itemsize
        "header": data[:3],  # shape truncated
        "ndim": bytes([10, 40]) + data[2:],
    }
    for what, d in cases.items():
        with pytest.raises(ProtocolError) as ei:
            unpackb(msgpack.packb(msgpack.ExtType(code, d)))
        assert ei.value.code in (BAD_REQUEST, TOO_LARGE), what
    with pytest.raises(ProtocolError):
        unpackb(msgpack.packb(msgpack.ExtType(42, b"x")))  # not our extension


def test_oversized_message_is_too_large_before_decoding():
    buf = packb({"x": np.zeros(10_000, np.float32)})
    with pytest.raises(ProtocolError) as ei:
        unpackb(buf, Limits(max_message_bytes=1000))
    assert ei.value.code == TOO_LARGE and "limit" in ei.value.message


def test_decoded_arrays_are_zero_copy_read_only_views():
    out = unpackb(packb({"x": np.arange(6, dtype=np.float32).reshape(2, 3)}))["x"]
    assert not out.flags.writeable and out.shape == (2, 3) and out[1, 2] == 5


def test_numpy_scalars_become_plain_numbers():
    assert unpackb(packb({"a": np.float32(1.5), "b": np.int64(3), "c": np.bool_(True)})) == {"a": 1.5, "b": 3, "c": True}
