"""The msgpack-numpy codec against openpi's wire format (hand-written bytes) and its refusals."""

import msgpack
import numpy as np
import pytest

from corrector.policy import wire

# openpi's encoding, written out: fixmap header, bin keys (c4 len ...), str values (a0|len ...),
# shape as a msgpack array (90|len ...), np.generic data as its Python item (cb = float64).
UINT8_PAIR = b"\x84\xc4\x0b__ndarray__\xc3\xc4\x04data\xc4\x02\x01\x02\xc4\x05dtype\xa3|u1\xc4\x05shape\x91\x02"
FLOAT32_SCALAR = (
    b"\x83"
    b"\xc4\x0d__npgeneric__\xc3"
    b"\xc4\x04data\xcb\x3f\xf8\x00\x00\x00\x00\x00\x00"  # 1.5 as a float64
    b"\xc4\x05dtype\xa3<f4"
)
BOOL_SCALAR = b"\x83\xc4\x0d__npgeneric__\xc3\xc4\x04data\xc3\xc4\x05dtype\xa3|b1"
OBSERVATION = (
    b"\x82"
    b"\xa6prompt\xa4pick"
    b"\xb1observation/state"  # str of 17 bytes
    b"\x84\xc4\x0b__ndarray__\xc3"
    b"\xc4\x04data\xc4\x08\x00\x00\x00\x3f\x00\x00\x80\xbf"  # 0.5, -1.0 as little-endian float32
    b"\xc4\x05dtype\xa3<f4"
    b"\xc4\x05shape\x91\x02"
)
INT32_2X3 = (
    b"\x84\xc4\x0b__ndarray__\xc3"
    b"\xc4\x04data\xc4\x18" + np.arange(6, dtype="<i4").tobytes() + b"\xc4\x05dtype\xa3<i4"
    b"\xc4\x05shape\x92\x02\x03"
)


def _array_frame(dtype: str, data: bytes, shape: bytes = b"\x91\x01") -> bytes:
    """An openpi array map with an arbitrary dtype tag, as a malicious peer could send it."""
    tag = dtype.encode()
    return (
        b"\x84\xc4\x0b__ndarray__\xc3\xc4\x04data\xc4"
        + bytes([len(data)])
        + data
        + b"\xc4\x05dtype"
        + bytes([0xA0 | len(tag)])
        + tag
        + b"\xc4\x05shape"
        + shape
    )


@pytest.mark.parametrize(
    "obj, frame",
    [
        (np.array([1, 2], np.uint8), UINT8_PAIR),
        (np.float32(1.5), FLOAT32_SCALAR),
        (np.bool_(True), BOOL_SCALAR),
        ({"prompt": "pick", "observation/state": np.array([0.5, -1.0], np.float32)}, OBSERVATION),
        (np.arange(6, dtype=np.int32).reshape(2, 3), INT32_2X3),
    ],
    ids=["uint8-array", "float32-scalar", "bool-scalar", "observation", "int32-2x3"],
)
def test_bytes_match_openpi_format(obj, frame):
    assert wire.packb(obj) == frame
    back = wire.unpackb(frame)
    if isinstance(obj, dict):
        assert back["prompt"] == "pick"
        back, obj = back["observation/state"], obj["observation/state"]
    assert type(back) is type(obj) and back.dtype == obj.dtype
    assert np.shape(back) == np.shape(obj) and np.array_equal(back, obj)


def test_unpacks_frames_of_plain_msgpack():
    """A frame built by plain msgpack from openpi's dict layout (what openpi's Packer emits)."""
    a = np.linspace(-1, 1, 12, dtype=np.float64).reshape(3, 4)
    frame = msgpack.packb({"actions": {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": "<f8", b"shape": [3, 4]}})
    assert frame == wire.packb({"actions": a})
    np.testing.assert_array_equal(wire.unpackb(frame)["actions"], a)


@pytest.mark.parametrize(
    "a",
    [
        np.random.default_rng(0).integers(0, 256, (224, 224, 3), dtype=np.uint8),
        np.random.default_rng(1).standard_normal((10, 7)).astype(np.float32),
        np.random.default_rng(2).standard_normal((3, 5)),
        np.arange(-4, 4, dtype=np.int32),
        np.array([np.iinfo(np.int64).min, 0, np.iinfo(np.int64).max]),
        np.array([[True, False], [False, True]]),
        np.array(3.25, np.float32),  # 0-d
        np.zeros((0, 7), np.float32),
        np.arange(12, dtype=np.float32).reshape(3, 4).T,  # not C-contiguous: sent in C order
        np.arange(4, dtype=">i4"),  # byte order survives in the dtype tag
        np.array(["pick", "place"]),
    ],
    ids=[
        "uint8-image",
        "float32",
        "float64",
        "int32",
        "int64",
        "bool",
        "0d",
        "empty",
        "transposed",
        "big-endian",
        "str",
    ],
)
def test_array_round_trip(a):
    back = wire.unpackb(wire.packb({"x": a}))["x"]
    assert back.dtype == a.dtype and back.shape == a.shape
    np.testing.assert_array_equal(back, a)


@pytest.mark.parametrize("x", [np.float32(-2.5), np.int64(-7), np.int32(3), np.uint8(255), np.bool_(False)])
def test_scalar_round_trip(x):
    back = wire.unpackb(wire.packb(x))
    assert type(back) is type(x) and back == x


def test_python_values_round_trip():
    obj = {
        "prompt": "put the bowl on the plate",
        "n": 3,
        "f": 0.25,
        "ok": True,
        "none": None,
        "nested": {"list": [1, "two", 3.0]},
        "raw": b"\x00\xff",
    }
    assert wire.unpackb(wire.packb(obj)) == obj


def test_float64_and_str_subclasses_arrive_as_python_values():
    """msgpack packs np.float64 / np.str_ as float / str (they subclass them), as openpi's codec does."""
    back = wire.unpackb(wire.packb({"f": np.float64(0.1), "s": np.str_("x")}))
    assert type(back["f"]) is float and back["f"] == 0.1
    assert type(back["s"]) is str and back["s"] == "x"


@pytest.mark.parametrize(
    "bad, kind",
    [
        (np.array([object()], dtype=object), "'O'"),
        (np.zeros(2, dtype="i4,f4"), "'V'"),
        (np.zeros(2, dtype=np.complex64), "'c'"),
        (np.complex128(1 + 2j), "'c'"),
    ],
)
def test_pack_refuses_object_void_complex_and_says_where(bad, kind):
    with pytest.raises(ValueError, match=rf"cannot pack obj\['obs'\]\['observation/state'\]: dtype .* \(kind {kind}\)"):
        wire.packb({"prompt": "x", "obs": {"observation/state": bad}})


def test_pack_refuses_unknown_types():
    with pytest.raises(TypeError, match="cannot pack builtins.object"):
        wire.packb({"x": object()})


@pytest.mark.parametrize(
    "frame, match",
    [
        (_array_frame("|O", b"A" * 8), r"dtype object \(kind 'O'\)"),
        (_array_frame("|V4", b"\x00" * 4), r"kind 'V'"),
        (_array_frame("i4,f4", b"\x00" * 8), r"kind 'V'"),
        (_array_frame("<c8", b"\x00" * 8), r"dtype complex64 \(kind 'c'\)"),
        (b"\x83\xc4\x0d__npgeneric__\xc3\xc4\x04data\xa1x\xc4\x05dtype\xa2|O", r"kind 'O'"),
        # A structured dtype given as a list instead of a dtype string.
        (
            b"\x84\xc4\x0b__ndarray__\xc3\xc4\x04data\xc4\x04\x00\x00\x00\x00\xc4\x05dtype\x91\x92\xa1a\xa3<i4"
            b"\xc4\x05shape\x91\x01",
            "expected a dtype string",
        ),
        (_array_frame("|u1", b"\x01\x02", shape=b"\x91\x04"), "does not fit its 2 data bytes"),
        (_array_frame("|u1", b"\x01", shape=b"\x91\xff"), "non-negative ints"),  # shape [-1]
        (_array_frame("not-a-dtype", b"\x00"), "unknown dtype"),
    ],
    ids=[
        "object",
        "void",
        "structured",
        "complex",
        "object-scalar",
        "dtype-list",
        "short-buffer",
        "negative-shape",
        "unknown-dtype",
    ],
)
def test_unpack_refuses_dangerous_or_malformed_arrays(frame, match):
    with pytest.raises(ValueError, match=match):
        wire.unpackb(frame)
