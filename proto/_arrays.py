"""Small helpers for read-only numpy arrays held by frozen dataclasses."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray


def frozen_array(
    value: ArrayLike,
    *,
    dtype: type[np.generic] | np.dtype[Any],
    shape: tuple[int | None, ...],
    name: str,
    finite: bool = True,
) -> NDArray[Any]:
    """Return a read-only, C-contiguous copy of ``value`` after checking its shape.

    Parameters
    ----------
    value
        Anything ``numpy.asarray`` accepts.
    dtype
        Target dtype; the value is cast (``same_kind``) to it.
    shape
        Expected shape; ``None`` matches any length on that axis.
    name
        Used in the error message.
    finite
        Refuse NaN and infinities (floating dtypes only).

    Raises
    ------
    ValueError
        With a message naming ``name`` and what is wrong.
    """
    array = np.array(value, copy=True)
    if array.dtype == object:
        raise ValueError(f"{name}: object arrays are not allowed")
    try:
        array = np.ascontiguousarray(array.astype(dtype, casting="same_kind"))
    except TypeError as exc:
        raise ValueError(f"{name}: cannot be cast from {array.dtype} to {np.dtype(dtype)}") from exc
    if array.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(array.shape, shape, strict=True)
    ):
        pretty = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {pretty}, got {array.shape}")
    if finite and np.issubdtype(array.dtype, np.floating) and not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    array.setflags(write=False)
    return array
