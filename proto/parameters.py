"""The face parameters ``p = [alpha, t, r]`` (paper eq. 1): the one type that the tracker fits,
the wire quantises and carries, and the decoder renders.

``alpha`` are the ``n_alpha`` articulatory parameters; ``t`` the translation (cm) and ``r`` the
rotation vector (rad) of the head in the camera frame (``docs/conventions.md``,
:mod:`proto.camera`). As one vector (:attr:`FaceParameters.vector`, recordings, benchmarks) the
order is ``[alpha_1 .. alpha_n, t_x, t_y, t_z, r_x, r_y, r_z]``.

Pure: numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from proto._arrays import frozen_array

F64 = NDArray[np.float64]

__all__ = ["FaceParameters"]


@dataclass(frozen=True, slots=True)
class FaceParameters:
    """``p = [alpha, t, r]`` (paper eq. 1): articulatory parameters, translation (cm) and rotation
    vector (radians), camera from head (see :mod:`proto.camera`). Read-only arrays."""

    alpha: F64
    translation: F64
    rotation: F64

    def __post_init__(self) -> None:
        a = np.asarray(self.alpha)
        object.__setattr__(self, "alpha", frozen_array(a, dtype=np.float64, shape=(a.size,), name="alpha"))
        object.__setattr__(
            self,
            "translation",
            frozen_array(self.translation, dtype=np.float64, shape=(3,), name="translation"),
        )
        object.__setattr__(
            self,
            "rotation",
            frozen_array(self.rotation, dtype=np.float64, shape=(3,), name="rotation"),
        )

    @property
    def n_alpha(self) -> int:
        """Number of articulatory parameters."""
        return int(self.alpha.size)

    @property
    def pose(self) -> F64:
        """``(6,)`` ``[t, r]``."""
        return np.concatenate([self.translation, self.rotation])

    @property
    def vector(self) -> F64:
        """``(n_alpha + 6,)`` ``[alpha, t, r]``."""
        return np.concatenate([self.alpha, self.translation, self.rotation])

    @classmethod
    def from_pose(cls, alpha: ArrayLike, pose: ArrayLike) -> FaceParameters:
        """From ``alpha`` and a ``(6,)`` pose ``[t, r]``."""
        p = np.asarray(pose, dtype=np.float64)
        return cls(alpha=np.asarray(alpha, dtype=np.float64), translation=p[:3], rotation=p[3:])

    @classmethod
    def from_vector(cls, vector: ArrayLike) -> FaceParameters:
        """From one ``(n_alpha + 6,)`` vector ``[alpha, t, r]``.

        Raises
        ------
        ValueError
            Fewer than 7 values.
        """
        v = np.ravel(np.asarray(vector, dtype=np.float64))
        if v.size < 7:
            raise ValueError(f"a parameter vector has n_alpha + 6 >= 7 values, got {v.size}")
        return cls(alpha=v[:-6], translation=v[-6:-3], rotation=v[-3:])
