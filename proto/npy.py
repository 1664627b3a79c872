"""Safe parsing of NumPy ``.npy`` bytes: the header is checked before any allocation.

``numpy.load`` trusts the header's shape (a 100-byte file can ask for terabytes) and can
unpickle object arrays; this reader never does either. Used for artifacts and corpora alike.
"""

from __future__ import annotations

import io
from collections.abc import Collection
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["NpyError", "parse_npy"]

SAFE_DTYPES = frozenset({"<f8", "<f4", "<i4", "<i8", "<i2", "|i1", "|u1", "<u2", "<u4", "<u8", "|b1"})


class NpyError(ValueError):
    """The bytes are not a plain numeric ``.npy`` array."""


def parse_npy(raw: bytes, *, allowed_dtypes: Collection[str] = SAFE_DTYPES) -> NDArray[Any]:
    """Parse one ``.npy`` array of a numeric little-endian dtype from ``raw``.

    Raises
    ------
    NpyError
        Bad magic, an unreadable header, a dtype outside ``allowed_dtypes`` (object arrays
        included), or a data length that does not match the header's shape.
    """
    buffer = io.BytesIO(raw)
    try:
        major, _minor = np.lib.format.read_magic(buffer)
        if major == 1:
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(buffer)
        elif major in (2, 3):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(buffer)
        else:
            raise NpyError(f"unsupported .npy version {major}")
    except NpyError:
        raise
    except Exception as exc:  # numpy raises ValueError, SyntaxError, EOFError, ... on bad headers
        raise NpyError(f"not a valid .npy header ({exc})") from None
    if dtype.hasobject:
        raise NpyError(f"dtype {dtype.str} holds Python objects (a pickle), which are never loaded")
    if dtype.str not in allowed_dtypes:
        raise NpyError(f"dtype {dtype.str} is not allowed")
    if not all(isinstance(n, int) and n >= 0 for n in shape):
        raise NpyError(f"bad shape {shape}")
    count = 1
    for n in shape:
        count *= n
    offset = buffer.tell()
    if count * dtype.itemsize != len(raw) - offset:
        raise NpyError(f"data length {len(raw) - offset} does not match shape {shape} of {dtype.str}")
    array = np.frombuffer(raw, dtype=dtype, count=count, offset=offset)
    return array.reshape(shape, order="F" if fortran else "C").copy(order="C")
