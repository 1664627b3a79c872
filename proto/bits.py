"""Bit-level writing and reading (MSB first) and the variable-length codes of the wire format.

Codes (specified in ``proto/SPEC.md``):

``u(n)``
    ``n``-bit unsigned integer, most significant bit first.
``ue``
    Unsigned Exp-Golomb of order 0: ``z`` zero bits, then ``x + 1`` in ``z + 1`` bits, where
    ``z = bit_length(x + 1) - 1``. At most 32 leading zeros are accepted.
``se``
    Signed Exp-Golomb: ``ue`` of the zig-zag map ``v >= 0 -> 2v``, ``v < 0 -> -2v - 1``.
``ar``
    Adaptive Rice code of a zig-zag mapped residual, with the integer state of
    :class:`RiceState` (JPEG-LS style): quotient ``u >> k`` in unary (ones, then a zero),
    then the ``k`` low bits; quotients of 12 or more are escaped as 12 ones then ``ue(u)``.
"""

from __future__ import annotations

__all__ = ["BitReader", "BitWriter", "RiceState", "TruncatedError", "unzigzag", "zigzag"]

MAX_EG_ZEROS = 32
RICE_ESCAPE = 12
RICE_RESET = 32
RICE_INITIAL_A = 4
RICE_MAX_K = 20


class TruncatedError(ValueError):
    """The bitstream ended before a field was complete."""


def zigzag(value: int) -> int:
    """Signed to unsigned: 0, -1, 1, -2, 2 ... -> 0, 1, 2, 3, 4 ..."""
    return 2 * value if value >= 0 else -2 * value - 1


def unzigzag(code: int) -> int:
    """Inverse of :func:`zigzag`."""
    return code >> 1 if code % 2 == 0 else -((code + 1) >> 1)


class BitWriter:
    """Accumulate bits MSB first; :meth:`to_bytes` pads the last byte with zeros."""

    def __init__(self) -> None:
        self._value = 0
        self._n = 0

    @property
    def n_bits(self) -> int:
        return self._n

    def u(self, value: int, n: int) -> None:
        if n < 0 or value < 0 or value >> n:
            raise ValueError(f"value {value} does not fit in {n} bits")
        self._value = (self._value << n) | value
        self._n += n

    def ue(self, value: int) -> None:
        if value < 0:
            raise ValueError(f"ue needs a non-negative value, got {value}")
        x = value + 1
        length = x.bit_length()
        if length - 1 > MAX_EG_ZEROS:
            raise ValueError(f"value {value} is too large for ue")
        self.u(0, length - 1)
        self.u(x, length)

    def se(self, value: int) -> None:
        self.ue(zigzag(value))

    def ar(self, value: int, state: RiceState) -> None:
        u = zigzag(value)
        k = state.k
        q = u >> k
        if q < RICE_ESCAPE:
            self.u((1 << q) - 1, q)
            self.u(0, 1)
            self.u(u & ((1 << k) - 1), k)
        else:
            self.u((1 << RICE_ESCAPE) - 1, RICE_ESCAPE)
            self.ue(u)
        state.update(u)

    def to_bytes(self) -> bytes:
        pad = (-self._n) % 8
        total = self._n + pad
        return (self._value << pad).to_bytes(total // 8, "big")


class BitReader:
    """Read bits MSB first from ``data``; reading past the end raises :class:`TruncatedError`."""

    def __init__(self, data: bytes) -> None:
        self._value = int.from_bytes(data, "big")
        self._total = 8 * len(data)
        self._pos = 0

    @property
    def remaining(self) -> int:
        return self._total - self._pos

    def u(self, n: int) -> int:
        if n > self.remaining:
            raise TruncatedError("truncated")
        shift = self._total - self._pos - n
        self._pos += n
        return (self._value >> shift) & ((1 << n) - 1)

    def ue(self) -> int:
        zeros = 0
        while self.u(1) == 0:
            zeros += 1
            if zeros > MAX_EG_ZEROS:
                raise ValueError("exp-golomb code with too many leading zeros")
        return ((1 << zeros) | self.u(zeros)) - 1

    def se(self) -> int:
        return unzigzag(self.ue())

    def ar(self, state: RiceState) -> int:
        k = state.k
        q = 0
        while q < RICE_ESCAPE and self.u(1) == 1:
            q += 1
        u = self.ue() if q == RICE_ESCAPE else (q << k) | self.u(k)
        state.update(u)
        return unzigzag(u)

    def padding_is_zero(self) -> bool:
        """Whether the bits left (fewer than 8) are all zero."""
        n = self.remaining
        return n < 8 and self.u(n) == 0


class RiceState:
    """Adaptive Rice parameter (integer arithmetic only, identical in every implementation).

    ``k`` is the smallest ``k <= 20`` with ``N << k >= A`` (wire v1), or with ``tight`` (wire v2)
    the smallest with ``16 (N << k) >= 11 A``: a Golomb parameter near ``0.69`` times the mean,
    the optimum for geometric residuals (1.6 bits a frame less on the tracked benchmark sequence).
    After each value ``u``: ``A += u``, ``N += 1``, and when ``N`` reaches 32 both are halved
    (``A >>= 1``, ``N >>= 1``). Every key frame resets ``A = 4``, ``N = 1``.
    """

    __slots__ = ("a", "n", "tight")

    def __init__(self, *, tight: bool = False) -> None:
        self.a = RICE_INITIAL_A
        self.n = 1
        self.tight = tight

    @property
    def k(self) -> int:
        k = 0
        scale, threshold = (16, 11 * self.a) if self.tight else (1, self.a)
        while scale * (self.n << k) < threshold and k < RICE_MAX_K:
            k += 1
        return k

    def update(self, u: int) -> None:
        self.a += u
        self.n += 1
        if self.n >= RICE_RESET:
            self.a >>= 1
            self.n >>= 1
