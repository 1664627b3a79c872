"""Writes ``tests/vectors/v1/extended.json`` (run once, at its release; never regenerated).

The second set of released v1 vectors (proto/SPEC.md section 5): the long-code escape, the cap
k = 20, the halving of the adaptive state after 31 predicted frames, a run of 70 frames (the
6-bit sequence wraps), and one broken frame per error text of section 3, including the cases
that fix the order of checks. Frames that the encoder refuses to write are built bit by bit.

    .venv/bin/python tests/vectors/generate_v1_extended.py
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from proto.bits import BitWriter  # noqa: E402
from proto.wire import DecoderState, QuantisedFrame, decode_frame, encode_frame  # noqa: E402

OUT = Path(__file__).parent / "v1" / "extended.json"
MODEL = bytes.fromhex("0be21f0b2ae7f5a6")
T0 = 1_765_000_000_000_000


def key(values: tuple[int, ...], *, sequence: int = 0, faps: dict[int, int] | None = None) -> QuantisedFrame:
    faps = faps or {}
    return QuantisedFrame(
        key=True,
        sequence=sequence,
        timestamp_us=T0,
        period_100us=400,
        confidence=200,
        model_id=MODEL,
        values=values,
        n_alpha=len(values) - 6,
        fap_numbers=tuple(sorted(faps)),
        faps=tuple(faps[n] for n in sorted(faps)),
    )


def run(frames: list[QuantisedFrame]) -> list[str]:
    out, state = [], None
    for frame in frames:
        data, state = encode_frame(frame, None if frame.key else state)
        out.append(data.hex())
    return out


def following(frame: QuantisedFrame, values: tuple[int, ...], **changes: object) -> QuantisedFrame:
    return replace(
        frame,
        key=False,
        sequence=(frame.sequence + 1) % (1 << 32),
        timestamp_us=frame.timestamp_us + 40_000,
        values=values,
        **changes,
    )


def decoded(hex_frames: list[str]) -> list[dict[str, object]]:
    out, state = [], None
    for h in hex_frames:
        frame, state = decode_frame(bytes.fromhex(h), state)
        d = asdict(frame)
        d["model_id"] = frame.model_id.hex()
        d["values"], d["fap_numbers"], d["faps"] = (
            list(frame.values),
            list(frame.fap_numbers),
            list(frame.faps),
        )
        out.append(d)
    return out


def valid_cases() -> list[dict[str, object]]:
    cases = []
    # Long code: a residual of 1000 against a fresh state (k = 2): q = 2000 >> 2 >= 12, escaped.
    k0 = key((0,) * 12)
    cases.append(
        ("long-code-escape", "ar escape: 12 ones then ue(u)", [k0, following(k0, (1000,) + (0,) * 11)])
    )
    # k cap: u = zz(8,000,000) = 16,000,000 makes A = 16,000,004 > N * 2^20 with N = 2, so k = 20.
    big = following(k0, (8_000_000,) + (0,) * 11)
    capped = following(big, (8_000_000 - 3_000_000,) + (0,) * 11)
    cases.append(("rice-k-cap", "k is capped at 20 (A > N * 2^20)", [k0, big, capped]))
    # Halving and the sequence wrap: 70 predicted frames after a key frame, slowly moving values.
    frames = [key((5, -3, 2, 0, 1, 0, 10, -500, 7000, 5, -3, 0), sequence=4_294_967_270)]
    for i in range(1, 71):
        prev = frames[-1]
        values = tuple(v + ((i * (j + 3)) % 5 - 2) for j, v in enumerate(prev.values))
        frames.append(following(prev, values, confidence=200 if i % 9 else 180 + i))
    cases.append(("run-of-70", "N reaches 32 (halving) twice; sequence wraps 2^32 and mod 64", frames))
    # A run with FAPs whose state also halves.
    f0 = key((0,) * 12, faps={3: 100, 48: -20, 53: 7})
    frames = [f0]
    for i in range(1, 40):
        prev = frames[-1]
        faps = tuple(q + (i % 3 - 1) for q in prev.faps)
        frames.append(following(prev, prev.values, faps=faps))
    cases.append(("fap-run-of-40", "FAP residual states halve too", frames))
    out = []
    for name, note, fs in cases:
        hex_frames = run(fs)
        out.append({"name": name, "note": note, "frames": hex_frames, "decoded": decoded(hex_frames)})
    return out


def key_bits(
    w: BitWriter,
    *,
    n_alpha: int = 6,
    period: int = 400,
    c: int = 1,
    f: int = 0,
    values: tuple[int, ...] | None = None,
) -> None:
    """Byte 0 and a key frame's fields up to its values (bit by bit, any value)."""
    w.u(0xF1, 8)
    w.u(1, 1)
    w.u(f, 1)
    w.u(c, 1)
    w.u(7, 32)
    w.u(T0, 56)
    w.u(period, 16)
    w.u(int.from_bytes(MODEL, "big"), 64)
    w.u(n_alpha, 4)
    w.u(200, 8)
    for v in values if values is not None else (0,) * (n_alpha + 6):
        w.se(v)


def bits(build) -> str:  # type: ignore[no-untyped-def]
    w = BitWriter()
    build(w)
    return w.to_bytes().hex()


def error_cases() -> list[dict[str, object]]:
    good_key = run([key((0,) * 12)])[0]
    fap_key = run([key((0,) * 12, faps={3: 5})])[0]
    k0 = key((0,) * 12)
    predicted = run([k0, following(k0, (1,) + (0,) * 11)])[1]
    cases: list[tuple[str, str, list[str]]] = []
    cases.append(("too-long", "4097 bytes", [good_key + "00" * (4097 - len(good_key) // 2)]))
    cases.append(("key-without-confidence", "K = 1, C = 0", [bits(lambda w: key_bits(w, c=0))]))
    cases.append(
        ("empty-fap-mask", "F = 1, no mask bit set", [bits(lambda w: (key_bits(w, f=1), w.u(0, 68)))])
    )
    cases.append(
        (
            "fap-1-carried",
            "mask bit of FAP 1 set",
            [bits(lambda w: (key_bits(w, f=1), w.u(1 << 67, 68), w.se(0)))],
        )
    )
    limit = (1 << 23) - 1
    cases.append(
        (
            "key-value-too-large",
            "a key value of 2^23",
            [bits(lambda w: key_bits(w, values=(limit + 1,) + (0,) * 11))],
        )
    )
    near = run([key((limit,) + (0,) * 11)])[0]

    def past_limit(w: BitWriter) -> None:
        # predicted frame after `near`: residual +1 -> reconstructed 2^23 (fresh state, k = 2)
        w.u(0xF1, 8)
        w.u(0b000, 3)
        w.u(1, 6)
        w.se(0)
        w.u(0b010, 3)  # ar(1): u = 2, q = 0 -> '0', low bits '10'
        for _ in range(11):
            w.u(0b000, 3)

    cases.append(
        (
            "reconstructed-value-too-large",
            "the limit applies to reconstructed values",
            [near, bits(past_limit)],
        )
    )

    def early(w: BitWriter) -> None:
        w.u(0xF1, 8)
        w.u(0b000, 3)
        w.u(1, 6)
        w.se(-42)  # 1000 us + 40 ms - 42 ms: before the epoch

    early_key = run([replace(key((0,) * 12), timestamp_us=1000)])[0]
    cases.append(
        ("timestamp-before-epoch", "a predicted frame's timestamp below 0", [early_key, bits(early)])
    )

    def fap_set_and_gap(w: BitWriter) -> None:
        w.u(0xF1, 8)
        w.u(0b010, 3)  # F = 1 after a key frame without FAPs, and a wrong sequence_low
        w.u(9, 6)

    cases.append(
        ("fap-set-before-gap", "F mismatch is checked before the sequence", [good_key, bits(fap_set_and_gap)])
    )
    cases.append(("fap-set-mismatch", "predicted F = 0 after a key frame with FAPs", [fap_key, predicted]))
    # Order of checks: a range error is found when the field is read, truncation after it.
    cases.append(
        (
            "count-before-period",
            "n_alpha = 0 and period = 0: the count is checked first",
            [bits(lambda w: key_bits(w, n_alpha=0, period=0, values=()))],
        )
    )
    big_then_cut = bits(lambda w: key_bits(w, values=(limit + 1,) + (0,) * 11))[:-8]
    cases.append(
        (
            "truncation-before-value-range",
            "values are range-checked after the frame's last field",
            [big_then_cut],
        )
    )
    cases.append(
        (
            "value-range-before-length",
            "a value beyond 2^23 - 1 and a byte too many",
            [bits(lambda w: key_bits(w, values=(limit + 1,) + (0,) * 11)) + "00"],
        )
    )
    out = []
    for name, note, frames in cases:
        state: DecoderState | None = None
        try:
            for h in frames:
                _, state = decode_frame(bytes.fromhex(h), state)
        except ValueError as exc:
            error = f"{type(exc).__name__}: {exc}"
        else:
            raise SystemExit(f"{name}: decoded without an error")
        out.append({"name": name, "note": note, "frames": frames, "error": error})
    return out


def main() -> None:
    if OUT.exists():
        raise SystemExit(f"{OUT} is released: never regenerated")
    OUT.write_text(
        json.dumps({"version": 1, "frames": valid_cases(), "errors": error_cases()}, indent=1) + "\n"
    )
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
