"""Writes ``tests/vectors/v2/extended.json`` (run once, at its release; never regenerated).

The second set of released v2 vectors (proto/SPEC.md section 6.7): every v2 behaviour the SPEC
names that the first set did not exercise. Valid runs: the ``ar'`` escape, the cap ``k = 20``,
early and late frames, a FAP section whose residuals change in predicted frames, and a v1 stream
decoded after a v2 one. Broken frames: one per error text that applies to version 2, with the
cases that fix the order of the checks (the three predictor errors: presence, then "cannot be
predicted", then "of another model"). Frames the encoder refuses to write are built bit by bit.
Each broken case names the error it is built to give, and this script stops if the reference
decoder gives another.

Every case decodes with the file's ``fap_predictor`` unless it says ``"predictor": false`` (none)
or gives a predictor of its own (an object of the same form).

    .venv/bin/python tests/vectors/generate_v2_extended.py
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from proto.bits import BitWriter, RiceState  # noqa: E402
from proto.quantisation import FapPredictor  # noqa: E402
from proto.wire import DecoderState, QuantisedFrame, decode_frame, encode_frame  # noqa: E402

OUT = Path(__file__).parent / "v2" / "extended.json"
MODEL = bytes.fromhex("0be21f0b2ae7f5a6")
T0 = 1_765_000_000_000_000
MAX_VALUE = (1 << 23) - 1
# The predictor of tests/vectors/v2/vectors.json: open_jaw from alpha_1, lip stretch from
# alpha_2, head pitch and yaw from r_x and -r_y (weights in 1/65536).
PREDICTOR = FapPredictor(
    numbers=(3, 6, 48, 49),
    weights=(
        (98304, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),
        (0, -40000, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),
        (0, 0, 0, 0, 0, 0, 0, 0, 0, 30000, 0, 0),
        (0, 0, 0, 0, 0, 0, 0, 0, 0, 0, -30000, 0),
    ),
    bias=(131072, 0, 0, 0),
)
# A predictor of a model with 2 articulatory parameters (rows of 8): "of another model".
OTHER_MODEL = FapPredictor(numbers=(3, 4), weights=((65536,) + (0,) * 7, (0, 65536) + (0,) * 6), bias=(0, 0))
# One that lacks FAP 4 and has rows of another model too: "cannot be predicted" comes first.
OTHER_AND_LACKING = FapPredictor(numbers=(3,), weights=((65536,) + (0,) * 7,), bias=(0,))
ZEROS = (0,) * 12


def key(
    values: tuple[int, ...],
    *,
    second: tuple[bool, ...] = (),
    faps: tuple[int, ...] = (),
    numbers: tuple[int, ...] = (3, 6, 48, 49),
    timestamp_us: int = T0,
) -> QuantisedFrame:
    return QuantisedFrame(
        key=True,
        sequence=1000,
        timestamp_us=timestamp_us,
        period_100us=400,
        confidence=200,
        model_id=MODEL,
        values=values,
        n_alpha=len(values) - 6,
        fap_numbers=numbers if faps else (),
        faps=faps,
        version=2,
        second_order=second or (False,) * len(values),
    )


def following(frame: QuantisedFrame, values: tuple[int, ...], **changes: Any) -> QuantisedFrame:
    fields: dict[str, Any] = {"timestamp_us": frame.timestamp_us + 40_000, **changes}
    out = replace(frame, key=False, sequence=(frame.sequence + 1) % (1 << 32), values=values)
    return replace(out, **fields)


def run(frames: Sequence[QuantisedFrame]) -> list[str]:
    out, state = [], None
    for frame in frames:
        data, state = encode_frame(frame, None if frame.key else state, fap_predictor=PREDICTOR)
        out.append(data.hex())
    return out


def decoded(hex_frames: list[str]) -> list[dict[str, Any]]:
    out, state = [], None
    for h in hex_frames:
        frame, state = decode_frame(bytes.fromhex(h), state, fap_predictor=PREDICTOR)
        d = asdict(frame)
        d["model_id"] = frame.model_id.hex()
        for name in ("values", "fap_numbers", "faps", "second_order"):
            d[name] = list(d[name])
        out.append(d)
    return out


def v2_key_bits(
    *,
    n_alpha: int = 6,
    period: int = 400,
    timestamp_us: int = T0,
    values: Callable[[BitWriter], None] | None = None,
    faps: Callable[[BitWriter], None] | None = None,
) -> str:
    """A v2 key frame written field by field: ``values`` writes the values (12 ``se(0)`` by
    default), ``faps`` everything after them (``F = 1`` when given)."""
    w = BitWriter()
    w.u(0b01, 2)
    w.u(int(faps is not None), 1)
    w.u(1000, 32)
    w.u(timestamp_us, 56)
    w.u(period, 16)
    w.u(int.from_bytes(MODEL, "big"), 64)
    w.u(n_alpha, 4)
    w.u(200, 8)
    for _ in range(max(n_alpha, 1) + 6):
        w.u(0, 1)
    if values is None:
        for _ in range(max(n_alpha, 1) + 6):
            w.se(0)
    else:
        values(w)
    if faps is not None:
        faps(w)
    return w.to_bytes().hex()


def v2_predicted_bits(
    *, sequence: int = 1001, deviation_ms: int | None = None, residuals: Callable[[BitWriter], None]
) -> str:
    """A v2 predicted frame: header, then whatever ``residuals`` writes."""
    w = BitWriter()
    w.u(0b00, 2)
    w.u(sequence % 16, 4)
    w.u(int(deviation_ms is not None), 1)
    if deviation_ms is not None:
        w.se(deviation_ms)
    w.u(0, 1)
    residuals(w)
    return w.to_bytes().hex()


def zero_residuals(states: Sequence[tuple[int, int]] = ((4, 1),) * 12) -> Callable[[BitWriter], None]:
    """Residuals of 0 coded with ``ar'`` in the states ``(A, N)`` given (fresh by default)."""

    def write(w: BitWriter) -> None:
        for a, n in states:
            state = RiceState(tight=True)
            state.a, state.n = a, n
            w.ar(0, state)

    return write


def mask(numbers: Sequence[int]) -> Callable[[BitWriter], None]:
    """``P = 0``, the 68-bit mask of ``numbers``, then no residuals."""

    def write(w: BitWriter) -> None:
        w.u(0, 1)
        for n in range(1, 69):
            w.u(int(n in numbers), 1)
        w.ue(0)

    return write


def sparse(*fields: tuple[str, int]) -> Callable[[BitWriter], None]:
    """``P = 1``, then the sparse code's fields as given: ``("ue", x)`` or ``("se", x)``."""

    def write(w: BitWriter) -> None:
        w.u(1, 1)
        for code, value in fields:
            getattr(w, code)(value)

    return write


def valid_cases() -> list[dict[str, Any]]:
    cases: list[tuple[str, str, list[QuantisedFrame]]] = []
    k = key(ZEROS)
    # The escape: a residual of 5000 with k = 2 (fresh state) is q = 2500 >= 12.
    p1 = following(k, (5000,) + ZEROS[1:])
    cases.append(
        ("v2-escape", "a residual past 12 << k: 12 ones, then ue(u)", [k, p1, following(p1, p1.values)])
    )
    # The cap: u = zz(2 * MAX_VALUE) makes A about 33.5 million at N = 2; the next k is 20.
    low = key((-MAX_VALUE,) + ZEROS[1:])
    high = following(low, (MAX_VALUE,) + ZEROS[1:])
    capped = following(high, (MAX_VALUE - 3_000_000,) + ZEROS[1:])
    cases.append(("v2-rice-k-cap", "A = 33554432, N = 2: k capped at 20", [low, high, capped]))
    # Early and late frames: time deviations of -39, +1 and +250 ms (T = 1).
    frames = [key(ZEROS)]
    for deviation_us in (-39_000, 1_000, 250_000, 0):
        prev = frames[-1]
        frames.append(following(prev, prev.values, timestamp_us=prev.timestamp_us + 40_000 + deviation_us))
    cases.append(("v2-time-deviations", "T = 1 with se(-39), se(1), se(250), then on time", frames))
    # FAP residuals that change in predicted frames: d = e - e_prev, both signs, and back to 0.
    kf = key((2, 10, 0, 0, 0, 0, 0, 0, 9000, 50, -40, 0), faps=(5 + 3, -6, 23, 18 - 2))
    frames = [kf]
    for extra in ((3, 0, 0, -2), (0, 1, 0, -2), (0, 1, -5, 0), (0, 0, 0, 0)):
        prev = frames[-1]
        faps = tuple(
            p + e for p, e in zip(PREDICTOR.predict(prev.values, kf.fap_numbers), extra, strict=True)
        )
        frames.append(following(prev, prev.values, faps=faps))
    cases.append(("v2-fap-residual-changes", "key frame residuals (3, 0, 0, -2), then changes", frames))
    # FAP 3 clamped at its I max by the prediction (1080), then at 0 (unidirectional).
    kf = key((800, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0), faps=(1080,), numbers=(3,))
    frames = [kf, following(kf, (-100,) + ZEROS[1:], faps=(0,))]
    cases.append(("v2-fap-prediction-clamped", "pred_3 = clamp(1202) = 1080, then clamp(-148) = 0", frames))
    out = [
        {"name": name, "note": note, "frames": run(fs), "decoded": decoded(run(fs))}
        for name, note, fs in cases
    ]
    # A v1 stream after a v2 one: each version's key frame starts its own stream.
    v1_key = "f1a000007d00c8a842c0ea000032017c43e1655cfeb4cd90725e15007d0000dac459a0"
    v1_predicted = "f114d000008008"
    mixed = [*run([k, p1]), v1_key, v1_predicted, run([k])[0]]
    out.append(
        {
            "name": "v2-then-v1",
            "note": "v2 key and predicted frames, then SPEC 4.1 and 4.2 (v1), then a v2 key frame",
            "frames": mixed,
            "decoded": decoded(mixed),
        }
    )
    return out


def error_cases() -> list[dict[str, Any]]:
    good = run([key(ZEROS), following(key(ZEROS), (1,) + ZEROS[1:])])
    fap_key = run([key((2, 10, 0, 0, 0, 0, 0, 0, 9000, 50, -40, 0), faps=(5, -6, 23, 18))])[0]
    v1_predicted = "f114d000008008"
    cases: list[tuple[str, str, list[str], Any, str]] = [
        (
            "v2-too-long",
            "4097 bytes",
            ["40" + "00" * 4096],
            True,
            "WireFormatError: length mismatch: 4097 bytes exceeds the 4096-byte limit",
        ),
        (
            "v2-zero-parameters",
            "n_alpha = 0",
            [v2_key_bits(n_alpha=0)],
            True,
            "WireFormatError: value out of range: parameter count",
        ),
        (
            "v2-zero-period",
            "period = 0",
            [v2_key_bits(period=0)],
            True,
            "WireFormatError: value out of range: period",
        ),
        (
            "v2-count-before-period",
            "n_alpha = 0 and period = 0: the count first",
            [v2_key_bits(n_alpha=0, period=0)],
            True,
            "WireFormatError: value out of range: parameter count",
        ),
        (
            "v2-long-exp-golomb",
            "a key value with 33 leading zeros",
            [v2_key_bits(values=lambda w: w.u(0, 33))],
            True,
            "WireFormatError: value out of range: exp-golomb code with too many leading zeros",
        ),
        (
            "v2-key-value-too-large",
            "se(2^23) in a key frame",
            [v2_key_bits(values=lambda w: [w.se(1 << 23), *[w.se(0) for _ in range(11)]])],
            True,
            "WireFormatError: value out of range: parameter",
        ),
        (
            "v2-empty-fap-mask",
            "F = 1, P = 0, no mask bit",
            [v2_key_bits(faps=mask(()))],
            True,
            "WireFormatError: value out of range: empty FAP mask",
        ),
        (
            "v2-fap-1-carried",
            "mask bits of FAPs 1 and 3",
            [v2_key_bits(faps=mask((1, 3)))],
            True,
            "WireFormatError: value out of range: FAP 1 cannot be carried",
        ),
        (
            "v2-fap-2-carried",
            "mask bits of FAPs 2 and 3",
            [v2_key_bits(faps=mask((2, 3)))],
            True,
            "WireFormatError: value out of range: FAP 2 cannot be carried",
        ),
        (
            "v2-fap-without-predictor-mask",
            "P = 0, mask {4}, no predictor: presence first",
            [v2_key_bits(faps=mask((4,)))],
            False,
            "WireFormatError: value out of range: a v2 FAP section needs the speaker model's FAP predictor",
        ),
        (
            "v2-fap-cannot-be-predicted",
            "P = 0, mask {3, 4}: the file's predictor lacks FAP 4",
            [v2_key_bits(faps=mask((3, 4)))],
            True,
            "WireFormatError: value out of range: FAP 4 cannot be predicted",
        ),
        (
            "v2-predictor-of-another-model",
            "mask {3}, a predictor with rows of 8 values",
            [v2_key_bits(faps=mask((3,)))],
            OTHER_MODEL,
            "WireFormatError: value out of range: the FAP predictor is of another model",
        ),
        (
            "v2-cannot-be-predicted-before-other-model",
            "mask {3, 4}, a predictor of another model lacking FAP 4",
            [v2_key_bits(faps=mask((3, 4)))],
            OTHER_AND_LACKING,
            "WireFormatError: value out of range: FAP 4 cannot be predicted",
        ),
        (
            "v2-fap-residual-count",
            "P = 1 (4 FAPs), 5 non-zero residuals",
            [v2_key_bits(faps=sparse(("ue", 5)))],
            True,
            "WireFormatError: value out of range: FAP residual count",
        ),
        (
            "v2-fap-residual-index",
            "one residual at position 4 of 4",
            [v2_key_bits(faps=sparse(("ue", 1), ("ue", 4), ("se", 1)))],
            True,
            "WireFormatError: value out of range: FAP residual index",
        ),
        (
            "v2-fap-residual-index-second",
            "residuals at 2, then at 2 + 1 + 1 = 4 of 4",
            [v2_key_bits(faps=sparse(("ue", 2), ("ue", 2), ("se", 1), ("ue", 1), ("se", 1)))],
            True,
            "WireFormatError: value out of range: FAP residual index",
        ),
        (
            "v2-zero-fap-residual",
            "a residual of 0 in the sparse code",
            [v2_key_bits(faps=sparse(("ue", 1), ("ue", 0), ("se", 0)))],
            True,
            "WireFormatError: value out of range: zero FAP residual",
        ),
        (
            "v2-fap-i-max-key",
            "open_jaw: pred 2 + residual 1079 = 1081 > I max 1080",
            [v2_key_bits(faps=sparse(("ue", 1), ("ue", 0), ("se", 1079)))],
            True,
            "WireFormatError: value out of range: FAP 3",
        ),
        (
            "v2-fap-i-max-predicted",
            "open_jaw: 1080 at the key frame, then a change of +1",
            [
                v2_key_bits(faps=sparse(("ue", 1), ("ue", 0), ("se", 1078))),
                v2_predicted_bits(residuals=lambda w: [zero_residuals()(w), w.ue(1), w.ue(0), w.se(1)]),
            ],
            True,
            "WireFormatError: value out of range: FAP 3",
        ),
        (
            "v2-fap-residual-count-predicted",
            "a predicted frame's sparse code with 5 of 4",
            [fap_key, v2_predicted_bits(residuals=lambda w: [zero_residuals()(w), w.ue(5)])],
            True,
            "WireFormatError: value out of range: FAP residual count",
        ),
        (
            "v2-timestamp-negative",
            "key frame at 0 us, then a deviation of -41 ms",
            [v2_key_bits(timestamp_us=0), v2_predicted_bits(deviation_ms=-41, residuals=zero_residuals())],
            True,
            "WireFormatError: value out of range: timestamp",
        ),
        (
            "v2-timestamp-past-end",
            "key frame 10 ms before 2^56 - 1, then on time",
            [v2_key_bits(timestamp_us=(1 << 56) - 10_001), v2_predicted_bits(residuals=zero_residuals())],
            True,
            "WireFormatError: value out of range: timestamp",
        ),
        (
            "v2-gap-before-timestamp",
            "a sequence gap and a bad timestamp: the gap first",
            [
                v2_key_bits(timestamp_us=0),
                v2_predicted_bits(sequence=1003, deviation_ms=-41, residuals=zero_residuals()),
            ],
            True,
            "StreamGapError: sequence gap: expected 9 (mod 16), got 11, 2 frames lost",
        ),
        (
            "v2-reconstructed-value-too-large",
            "second order: 2 (2^23 - 5) - (2^23 - 10) = 2^23, residual 0",
            run([key((MAX_VALUE - 9,) + ZEROS[1:], second=(True,) + (False,) * 11)])[:1]
            + [
                v2_predicted_bits(
                    residuals=lambda w: [
                        w.ar(5, RiceState(tight=True)),
                        *[w.ar(0, RiceState(tight=True)) for _ in range(11)],
                    ]
                ),
                v2_predicted_bits(sequence=1002, residuals=zero_residuals(((14, 2),) + ((4, 2),) * 11)),
            ],
            True,
            "WireFormatError: value out of range: parameter",
        ),
        (
            "v2-long-exp-golomb-escape",
            "an ar' escape whose ue has 33 leading zeros",
            [good[0], v2_predicted_bits(residuals=lambda w: [w.u((1 << 12) - 1, 12), w.u(0, 33)])],
            True,
            "WireFormatError: value out of range: exp-golomb code with too many leading zeros",
        ),
        (
            "v2-truncation-before-value-range",
            "se(2^23) in a key frame cut before its last value",
            [v2_key_bits(values=lambda w: [w.se(1 << 23), *[w.se(0) for _ in range(10)]])],
            True,
            "WireFormatError: truncated frame",
        ),
        (
            "v2-value-range-before-length",
            "se(2^23) and a byte too many",
            [v2_key_bits(values=lambda w: [w.se(1 << 23), *[w.se(0) for _ in range(11)]]) + "00"],
            True,
            "WireFormatError: value out of range: parameter",
        ),
        (
            "v1-predicted-after-v2-key",
            "SPEC 4.2 (v1) after a v2 key frame",
            [good[0], v1_predicted],
            True,
            "StreamGapError: predicted frame without a key frame",
        ),
        (
            "v2-truncated-predicted",
            "a predicted frame cut in its residuals",
            [good[0], good[1][:4]],
            True,
            "WireFormatError: truncated frame",
        ),
    ]
    out = []
    for name, note, frames, predictor, expected in cases:
        given = PREDICTOR if predictor is True else None if predictor is False else predictor
        state: DecoderState | None = None
        try:
            for h in frames:
                _, state = decode_frame(bytes.fromhex(h), state, fap_predictor=given)
        except ValueError as exc:
            error = f"{type(exc).__name__}: {exc}"
        else:
            raise SystemExit(f"{name}: decoded without an error")
        if error != expected:
            raise SystemExit(f"{name}: built to give {expected!r}, the reference decoder gives {error!r}")
        out.append(
            {
                "name": name,
                "note": note,
                "frames": frames,
                "error": error,
                "predictor": predictor if isinstance(predictor, bool) else predictor.to_json(),
            }
        )
    return out


def main() -> None:
    if OUT.exists():
        raise SystemExit(f"{OUT} is released: never regenerated")
    document = {
        "version": 2,
        "fap_predictor": PREDICTOR.to_json(),
        "frames": valid_cases(),
        "errors": error_cases(),
    }
    OUT.write_text(json.dumps(document, indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
