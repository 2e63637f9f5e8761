"""``prefdist.v1`` Tensor and Space messages <-> numpy arrays and Gymnasium spaces.

Both directions are strict: a Tensor that does not describe exactly one array (unspecified
dtype, negative dimension, byte count not equal to shape x item size) is a ValueError whose
message says what was wrong, so the server can pass it on as INVALID_ARGUMENT verbatim.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
from google.protobuf import duration_pb2, timestamp_pb2

from prefdist.v1 import common_pb2 as pb

# The wire format is little-endian whatever the host's byte order (common.proto).
_NUMPY_OF: dict[int, np.dtype] = {
    pb.D_TYPE_FLOAT32: np.dtype("<f4"),
    pb.D_TYPE_FLOAT64: np.dtype("<f8"),
    pb.D_TYPE_UINT8: np.dtype("u1"),
    pb.D_TYPE_INT32: np.dtype("<i4"),
    pb.D_TYPE_INT64: np.dtype("<i8"),
}
_DTYPE_OF: dict[np.dtype, int] = {
    np.dtype(np.float32): pb.D_TYPE_FLOAT32,
    np.dtype(np.float64): pb.D_TYPE_FLOAT64,
    np.dtype(np.uint8): pb.D_TYPE_UINT8,
    np.dtype(np.int32): pb.D_TYPE_INT32,
    np.dtype(np.int64): pb.D_TYPE_INT64,
}
INTEGER_DTYPES = frozenset({pb.D_TYPE_UINT8, pb.D_TYPE_INT32, pb.D_TYPE_INT64})
# numpy 1.x's limit (2.x allows 64): a longer shape is refused before anything is computed
# from it, and error messages that quote a shape stay short.
MAX_DIMENSIONS = 32


def dtype_name(dtype: int) -> str:
    """``D_TYPE_FLOAT32`` etc., or the number for a value this version does not know."""
    try:
        return pb.DType.Name(dtype)
    except ValueError:
        return str(dtype)


def numpy_dtype(dtype: int) -> np.dtype:
    """The numpy dtype of a wire DType (native byte order). ValueError for UNSPECIFIED."""
    if dtype == pb.D_TYPE_UNSPECIFIED:
        raise ValueError("dtype is D_TYPE_UNSPECIFIED: set it to the elements' type "
                         "(D_TYPE_FLOAT32 for observations and continuous actions)")
    if dtype not in _NUMPY_OF:
        raise ValueError(f"dtype {dtype} is not a known DType")
    return _NUMPY_OF[dtype].newbyteorder("=")


def tensor_to_numpy(tensor: pb.Tensor, name: str = "tensor") -> np.ndarray:
    """The array ``tensor`` describes (a writable copy in native byte order). ``name`` starts
    every error message, e.g. ``observations``."""
    if len(tensor.shape) > MAX_DIMENSIONS:
        raise ValueError(f"{name} has {len(tensor.shape)} dimensions in its shape, more than "
                         f"the {MAX_DIMENSIONS} an array may have")
    shape = tuple(int(d) for d in tensor.shape)
    if any(d < 0 for d in shape):
        raise ValueError(f"{name} has a negative dimension in its shape {list(shape)}")
    try:
        dtype = numpy_dtype(tensor.dtype)
    except ValueError as e:
        raise ValueError(f"{name}: {e}") from None
    # numpy cannot shape even an empty array whose other dimensions overflow its index type.
    if math.prod(d for d in shape if d) * dtype.itemsize > np.iinfo(np.intp).max:
        raise ValueError(f"{name}'s shape {list(shape)} describes more bytes than an array "
                         "can hold")
    count = math.prod(shape)
    expected = count * dtype.itemsize
    if len(tensor.data) != expected:
        raise ValueError(
            f"{name} has {len(tensor.data)} bytes of data, but shape {list(shape)} of "
            f"{dtype_name(tensor.dtype)} needs {count} x {dtype.itemsize} = {expected} bytes")
    wire = np.frombuffer(tensor.data, dtype=_NUMPY_OF[tensor.dtype], count=count)
    # frombuffer's array is a read-only view of the message; torch warns on those, and a
    # caller may want to write, so hand out a copy of its own.
    return wire.astype(dtype, copy=True).reshape(shape)


def numpy_to_tensor(array: np.ndarray | float | int) -> pb.Tensor:
    """A Tensor holding ``array``. float16 travels as float32 and bool and other integer
    types as int64 (the wire has no smaller types); complex and object arrays are refused."""
    arr = np.asarray(array)
    if arr.dtype == np.float16:
        arr = arr.astype(np.float32)
    elif arr.dtype == np.bool_ or (np.issubdtype(arr.dtype, np.integer)
                                   and arr.dtype.newbyteorder("=") not in _DTYPE_OF):
        if arr.dtype == np.uint64 and arr.size and arr.max() > np.iinfo(np.int64).max:
            raise ValueError("uint64 values above the int64 range cannot be sent")
        arr = arr.astype(np.int64)
    native = arr.dtype.newbyteorder("=")
    if native not in _DTYPE_OF:
        raise ValueError(f"arrays of dtype {arr.dtype} cannot be sent: use float32, float64, "
                         "uint8, int32 or int64")
    wire = _DTYPE_OF[native]
    data = np.ascontiguousarray(arr, dtype=_NUMPY_OF[wire]).tobytes()
    return pb.Tensor(shape=list(arr.shape), dtype=wire, data=data)


def space_to_proto(space: gym.Space) -> pb.Space:
    """A Space message for a Box or Discrete space; ValueError for anything else."""
    if isinstance(space, gym.spaces.Box):
        dtype = np.dtype(space.dtype)
        if dtype not in _DTYPE_OF:
            raise ValueError(f"Box spaces of dtype {dtype} have no wire DType: use float32, "
                             "float64, uint8, int32 or int64")
        return pb.Space(box=pb.BoxSpace(
            shape=list(space.shape), dtype=_DTYPE_OF[dtype],
            low=np.asarray(space.low, dtype=np.float64).ravel().tolist(),
            high=np.asarray(space.high, dtype=np.float64).ravel().tolist()))
    if isinstance(space, gym.spaces.Discrete):
        return pb.Space(discrete=pb.DiscreteSpace(n=int(space.n), start=int(space.start)))
    raise ValueError(f"only Box and Discrete spaces can be described, got {space}")


def space_from_proto(message: pb.Space) -> gym.Space:
    """The Gymnasium space a Space message describes; ValueError for an inconsistent one."""
    kind = message.WhichOneof("kind")
    if kind == "discrete":
        if message.discrete.n <= 0:
            raise ValueError(f"a Discrete space needs n > 0, got {message.discrete.n}")
        return gym.spaces.Discrete(int(message.discrete.n), start=int(message.discrete.start))
    if kind == "box":
        box = message.box
        shape = tuple(int(d) for d in box.shape)
        if any(d < 0 for d in shape):
            raise ValueError(f"Box space has a negative dimension in its shape {list(shape)}")
        count = math.prod(shape)
        if len(box.low) != count or len(box.high) != count:
            raise ValueError(f"Box space of shape {list(shape)} needs {count} low and high "
                             f"bounds, got {len(box.low)} and {len(box.high)}")
        dtype = numpy_dtype(box.dtype)
        # Bounds travel as doubles, which hold float32 and the integer bounds of uint8/int32
        # Boxes exactly, so casting back restores the space.
        low = np.asarray(box.low, dtype=np.float64).reshape(shape).astype(dtype)
        high = np.asarray(box.high, dtype=np.float64).reshape(shape).astype(dtype)
        return gym.spaces.Box(low=low, high=high, shape=shape, dtype=dtype)
    raise ValueError("the Space message has neither box nor discrete set")


def timestamp(seconds: float) -> timestamp_pb2.Timestamp:
    """A Unix time as a protobuf Timestamp."""
    ts = timestamp_pb2.Timestamp()
    ts.FromNanoseconds(int(seconds * 1e9))
    return ts


def duration(seconds: float) -> duration_pb2.Duration:
    """Seconds as a protobuf Duration."""
    d = duration_pb2.Duration()
    d.FromNanoseconds(int(seconds * 1e9))
    return d
