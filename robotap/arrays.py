"""Arrays on the wire and on disk: dtype + shape + raw bytes, decoded without a copy.

Every topic payload and file that carries an array uses `NDArray`; `pack` and `unpack` are
the only two ways in and out. `unpack` returns a read-only view on the message buffer (1 MB
in about a microsecond), so a receiver that wants to write must copy.
"""

from __future__ import annotations

import msgspec
import numpy as np

# Explicit whitelist: a dtype string from the network must never reach np.dtype() unchecked
# (object dtypes would make the decoder unsafe).
ALLOWED_DTYPES = frozenset(
    {"uint8", "int8", "uint16", "int16", "uint32", "int32", "int64", "uint64",
     "float16", "float32", "float64", "bool"}
)


# Bounds every decoded array is held to (a bus peer or a file chooses these numbers).
MAX_NDIM = 8
MAX_ARRAY_BYTES = 256 * 2**20


class NDArray(msgspec.Struct, frozen=True, array_like=True):
    """An n-d array: `dtype` name (little-endian), `shape`, C-order `data`.

    Checked when made and when decoded (msgspec runs `__post_init__` on decode, so a bad
    array is a `ValidationError` of the message or file that carries it): an allowed dtype,
    at most `MAX_NDIM` non-negative dimensions, and exactly the bytes the shape needs, at
    most `MAX_ARRAY_BYTES`."""

    dtype: str
    shape: tuple[int, ...]
    # memoryview: msgspec decodes it as a view on the input buffer (no copy).
    data: memoryview

    def __post_init__(self) -> None:
        if self.dtype not in ALLOWED_DTYPES:
            raise ValueError(f"array dtype {self.dtype!r} not allowed")
        if len(self.shape) > MAX_NDIM or any(s < 0 for s in self.shape):
            raise ValueError(f"array shape {self.shape}: at most {MAX_NDIM} dimensions >= 0")
        expected = np.dtype(self.dtype).itemsize
        for s in self.shape:
            expected *= s
            if expected > MAX_ARRAY_BYTES:
                raise ValueError(f"array of shape {self.shape} {self.dtype} is over "
                                 f"{MAX_ARRAY_BYTES} bytes")
        if self.data.nbytes != expected:
            raise ValueError(f"array of shape {self.shape} {self.dtype} needs {expected} bytes, "
                             f"got {self.data.nbytes}")

    def __reduce__(self):
        # Pickled (to a worker process) with a copy of its bytes: a memoryview cannot be.
        return _ndarray_from_bytes, (self.dtype, self.shape, bytes(self.data))


def _ndarray_from_bytes(dtype: str, shape: tuple[int, ...], data: bytes) -> NDArray:
    return NDArray(dtype, shape, memoryview(data))


def pack(array: np.ndarray) -> NDArray:
    """Wrap a numpy array (any layout) as an `NDArray` (one copy only if not C-contiguous)."""
    a = np.asarray(array)
    name = a.dtype.name
    if name not in ALLOWED_DTYPES:
        raise ValueError(f"dtype {name!r} cannot travel as an NDArray; allowed: {sorted(ALLOWED_DTYPES)}")
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    a = np.ascontiguousarray(a)
    data = a.data.cast("B") if a.size else memoryview(b"")
    return NDArray(name, tuple(int(s) for s in a.shape), data)


def unpack(value: NDArray, *, what: str = "array") -> np.ndarray:
    """The numpy view of `value`; raises ValueError naming `what` if dtype/shape/bytes disagree."""
    if value.dtype not in ALLOWED_DTYPES:
        raise ValueError(f"{what}: dtype {value.dtype!r} not allowed")
    if any(s < 0 for s in value.shape):
        raise ValueError(f"{what}: negative dimension in shape {value.shape}")
    dtype = np.dtype(value.dtype)
    buf = value.data
    expected = int(np.prod(value.shape, dtype=np.int64)) * dtype.itemsize
    if len(buf) != expected:
        raise ValueError(
            f"{what}: {len(buf)} bytes for shape {value.shape} of {value.dtype} (expected {expected})"
        )
    return np.frombuffer(buf, dtype=dtype).reshape(value.shape)
