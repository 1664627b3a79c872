"""AES-128 block encryption and AES-CTR (FIPS 197, NIST SP 800-38A), in the standard library only.

The SFrame cipher suites of :mod:`proto.sframe` need AES in counter mode; none of facecodec's
dependencies provides it. Frames are a few bytes (one or two AES blocks each), so a table-driven
Python implementation costs tens of microseconds a frame. Only encryption of blocks is needed
(counter mode decrypts by encrypting the counter).

Not constant-time (table look-ups indexed by secret bytes): acceptable for our threat model (a
router and outsiders who see frames, not code running beside the encoder), and written down in
``docs/deploy.md``.
"""

from __future__ import annotations

__all__ = ["AES128", "aes_ctr"]


def _xtime(a: int) -> int:
    a <<= 1
    return (a ^ 0x11B) if a & 0x100 else a


def _sbox() -> list[int]:
    # The multiplicative inverse in GF(2^8) followed by the affine map (FIPS 197, 5.1.1).
    exp, log = [0] * 255, [0] * 256
    x = 1
    for i in range(255):
        exp[i], log[x] = x, i
        x ^= _xtime(x)  # multiply by the generator 3
    box = [0] * 256
    for a in range(256):
        inv = 0 if a == 0 else exp[(255 - log[a]) % 255]
        s = inv
        for shift in range(1, 5):
            s ^= ((inv << shift) | (inv >> (8 - shift))) & 0xFF
        box[a] = s ^ 0x63
    return box


_SBOX = _sbox()
# T-tables: SubBytes, ShiftRows and MixColumns of one byte in one column, as a 32-bit word.
_T0 = [(_xtime(s) << 24) | (s << 16) | (s << 8) | (_xtime(s) ^ s) for s in _SBOX]
_T1 = [((t >> 8) | (t << 24)) & 0xFFFFFFFF for t in _T0]
_T2 = [((t >> 16) | (t << 16)) & 0xFFFFFFFF for t in _T0]
_T3 = [((t >> 24) | (t << 8)) & 0xFFFFFFFF for t in _T0]
_RCON = [0x01, 0x02, 0x04, 0x08, 0x10, 0x20, 0x40, 0x80, 0x1B, 0x36]


class AES128:
    """The AES-128 block cipher, encryption direction, with its round keys expanded once.

    Parameters
    ----------
    key
        16 bytes.
    """

    __slots__ = ("_rk",)

    def __init__(self, key: bytes) -> None:
        if len(key) != 16:
            raise ValueError(f"AES-128 key: expected 16 bytes, got {len(key)}")
        w = [int.from_bytes(key[4 * i : 4 * i + 4], "big") for i in range(4)]
        for i in range(4, 44):
            t = w[i - 1]
            if i % 4 == 0:
                t = ((t << 8) & 0xFFFFFFFF) | (t >> 24)  # RotWord
                t = (
                    (_SBOX[t >> 24] << 24)
                    | (_SBOX[(t >> 16) & 0xFF] << 16)
                    | (_SBOX[(t >> 8) & 0xFF] << 8)
                    | _SBOX[t & 0xFF]
                ) ^ (_RCON[i // 4 - 1] << 24)
            w.append(w[i - 4] ^ t)
        self._rk = w

    def encrypt_block(self, block: bytes) -> bytes:
        """One 16-byte block encrypted (FIPS 197, 5.1)."""
        if len(block) != 16:
            raise ValueError(f"AES block: expected 16 bytes, got {len(block)}")
        rk = self._rk
        s0 = int.from_bytes(block[0:4], "big") ^ rk[0]
        s1 = int.from_bytes(block[4:8], "big") ^ rk[1]
        s2 = int.from_bytes(block[8:12], "big") ^ rk[2]
        s3 = int.from_bytes(block[12:16], "big") ^ rk[3]
        t0, t1, t2, t3 = _T0, _T1, _T2, _T3
        for r in range(1, 10):
            k = 4 * r
            n0 = t0[s0 >> 24] ^ t1[(s1 >> 16) & 0xFF] ^ t2[(s2 >> 8) & 0xFF] ^ t3[s3 & 0xFF] ^ rk[k]
            n1 = t0[s1 >> 24] ^ t1[(s2 >> 16) & 0xFF] ^ t2[(s3 >> 8) & 0xFF] ^ t3[s0 & 0xFF] ^ rk[k + 1]
            n2 = t0[s2 >> 24] ^ t1[(s3 >> 16) & 0xFF] ^ t2[(s0 >> 8) & 0xFF] ^ t3[s1 & 0xFF] ^ rk[k + 2]
            n3 = t0[s3 >> 24] ^ t1[(s0 >> 16) & 0xFF] ^ t2[(s1 >> 8) & 0xFF] ^ t3[s2 & 0xFF] ^ rk[k + 3]
            s0, s1, s2, s3 = n0, n1, n2, n3
        sb = _SBOX
        out = bytearray(16)
        for i, (a, b, c, d) in enumerate(
            ((s0, s1, s2, s3), (s1, s2, s3, s0), (s2, s3, s0, s1), (s3, s0, s1, s2))
        ):
            word = (
                (sb[a >> 24] << 24) | (sb[(b >> 16) & 0xFF] << 16) | (sb[(c >> 8) & 0xFF] << 8) | sb[d & 0xFF]
            ) ^ rk[40 + i]
            out[4 * i : 4 * i + 4] = word.to_bytes(4, "big")
        return bytes(out)


def aes_ctr(cipher: AES128, initial_counter: bytes, data: bytes) -> bytes:
    """``data`` XOR the AES-CTR key stream from ``initial_counter`` (16 bytes, incremented as a
    128-bit big-endian integer per block, SP 800-38A B.1); encrypts and decrypts alike."""
    if len(initial_counter) != 16:
        raise ValueError(f"AES-CTR counter block: expected 16 bytes, got {len(initial_counter)}")
    counter = int.from_bytes(initial_counter, "big")
    out = bytearray(len(data))
    for start in range(0, len(data), 16):
        stream = cipher.encrypt_block(counter.to_bytes(16, "big"))
        counter = (counter + 1) & ((1 << 128) - 1)
        chunk = data[start : start + 16]
        out[start : start + len(chunk)] = bytes(x ^ y for x, y in zip(chunk, stream, strict=False))
    return bytes(out)
