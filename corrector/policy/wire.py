"""msgpack-numpy codec, byte-compatible with openpi's `openpi_client.msgpack_numpy`.

We keep our own copy because `openpi-client` pins numpy<2. Arrays and numpy scalars travel as msgpack
maps with bytes keys (msgpack's default `use_bin_type=True` packs `bytes` as bin, `str` as str):

    np.ndarray -> {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": a.shape}
    np.generic -> {b"__npgeneric__": True, b"data": x.item(), b"dtype": x.dtype.str}

Everything else is plain msgpack. `tobytes()` is C order, so non-contiguous and Fortran arrays arrive
C-contiguous. As in openpi, `np.float64` scalars are Python floats to msgpack (a subclass) and arrive
as `float`, and `np.str_` arrives as `str`. Unpacked arrays are zero-copy, read-only views of the
received frame.

Only plain numeric, bool and string dtypes cross the wire. Object (kind "O"), void/structured ("V")
and complex ("c") dtypes are refused when packing (as openpi does) and also when unpacking (openpi
does not check: an "|O" array built from wire bytes would hold raw pointers). Nothing here unpickles.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

# Frame-size cap, both directions (server: requests; client: metadata and replies). The largest valid
# frame is an observation: two uint8 views of 224 x 224 x 3 (openpi's LIBERO input: agent view, wrist)
# plus state (8,), prompt, the privileged/* keys and msgpack's tags, which stay under 64 KiB
# (tests/test_policy_ws.py packs a maximal observation against this bound). A reply (H, 7) float64 is
# 56 bytes a row.
IMAGE_BYTES = 224 * 224 * 3
LARGEST_OBSERVATION_BYTES = 2 * IMAGE_BYTES + 64 * 1024
# 8x headroom (~2.9 MB): a schema of four views at 448 x 448 still fits, while a multi-GB frame is
# refused from its header, before the server buffers any of it.
DEFAULT_MAX_FRAME_BYTES = 8 * LARGEST_OBSERVATION_BYTES

_REFUSED_KINDS = {
    "O": "object arrays would need pickle; send a numeric array, or a str / list of str",
    "V": "structured or void arrays have no portable layout; send each field as its own array",
    "c": "complex arrays are not supported by openpi; send the real and imaginary parts as two float arrays",
}


class _RefusedDtype(ValueError):
    """Raised inside msgpack's `default` hook; `packb` adds where in the object it was."""

    def __init__(self, obj: np.ndarray | np.generic):
        super().__init__(_refusal(obj.dtype))
        self.obj = obj


def _refusal(dtype: np.dtype) -> str:
    return f"dtype {dtype} (kind {dtype.kind!r}) cannot cross the wire: {_REFUSED_KINDS[dtype.kind]}"


def _encode(obj: Any) -> dict:
    """msgpack `default` hook: numpy arrays and scalars to openpi's tagged maps."""
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED_KINDS:
        raise _RefusedDtype(obj)
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(
        f"cannot pack {type(obj).__module__}.{type(obj).__qualname__}: send numpy arrays or scalars, "
        "str, bytes, int, float, bool, None, lists and dicts with str keys "
        "(convert JAX arrays with np.asarray first)"
    )


def _path_to(root: Any, target: Any, path: str = "obj") -> str | None:
    """Where `target` sits inside nested dicts/lists of `root`, as `obj['key'][0]`; None if not found."""
    if root is target:
        return path
    children = root.items() if isinstance(root, dict) else enumerate(root) if isinstance(root, (list, tuple)) else ()
    for key, child in children:
        found = _path_to(child, target, f"{path}[{key!r}]")
        if found is not None:
            return found
    return None


def packb(obj: Any) -> bytes:
    """Serialize `obj` (nested dicts/lists of numpy arrays, scalars, str, ...) to one msgpack frame.

    Raises ValueError naming the offending entry, e.g. "cannot pack obj['observation/state']: dtype
    complex64 (kind 'c') cannot cross the wire: ...", and TypeError for types msgpack cannot carry.
    """
    try:
        return msgpack.packb(obj, default=_encode)
    except _RefusedDtype as e:
        where = _path_to(obj, e.obj) or f"a {type(e.obj).__name__}"
        raise ValueError(f"cannot pack {where}: {e}") from None


def _wire_dtype(tag: Any) -> np.dtype:
    # A list or dict here would make np.dtype build a structured dtype; only dtype strings are valid.
    if not isinstance(tag, str):
        raise ValueError(
            f"wire array has dtype tag {tag!r} of type {type(tag).__name__}; expected a dtype string such as '<f4'"
        )
    try:
        dtype = np.dtype(tag)
    except TypeError as e:
        raise ValueError(f"wire array has unknown dtype {tag!r}") from e
    if dtype.kind in _REFUSED_KINDS:
        raise ValueError(f"refusing wire array: {_refusal(dtype)}")
    return dtype


def _decode(obj: dict) -> Any:
    """msgpack `object_hook`: openpi's tagged maps back to numpy; other maps pass through."""
    if b"__ndarray__" in obj:
        dtype, data, shape = _wire_dtype(obj.get(b"dtype")), obj.get(b"data"), obj.get(b"shape")
        if not isinstance(data, bytes):
            raise ValueError(f"wire array has data of type {type(data).__name__}; expected bytes")
        if not (isinstance(shape, list) and all(isinstance(n, int) and n >= 0 for n in shape)):
            raise ValueError(f"wire array has shape {shape!r}; expected a list of non-negative ints")
        try:
            return np.ndarray(buffer=data, dtype=dtype, shape=shape)
        except TypeError as e:  # numpy's message for a buffer that does not match dtype x shape
            raise ValueError(
                f"wire array of dtype {dtype} and shape {tuple(shape)} does not fit its {len(data)} data bytes: {e}"
            ) from e
    if b"__npgeneric__" in obj:
        dtype, value = _wire_dtype(obj.get(b"dtype")), obj.get(b"data")
        try:
            return dtype.type(value)
        except (TypeError, ValueError) as e:
            raise ValueError(f"wire scalar {value!r} is not a valid {dtype}: {e}") from e
    return obj


def unpackb(data: bytes) -> Any:
    """Deserialize one msgpack frame made by `packb` or by openpi. Raises ValueError for refused dtypes
    and malformed array maps."""
    return msgpack.unpackb(data, object_hook=_decode)
