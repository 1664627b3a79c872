"""Writes ``tests/vectors/v2/vectors.json`` (run once, at its release; never regenerated).

Version 2 frames (proto/SPEC.md section 6): the worked examples of section 6.5, a run of 40
frames with second-order prediction, timing deviations and confidence changes, a run with a
FAP section predicted through the small FAP predictor stored in the file, and broken frames.

    .venv/bin/python tests/vectors/generate_v2.py
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from proto.bits import BitWriter  # noqa: E402
from proto.quantisation import FapPredictor  # noqa: E402
from proto.wire import DecoderState, QuantisedFrame, decode_frame, encode_frame  # noqa: E402

OUT = Path(__file__).parent / "v2" / "vectors.json"
MODEL = bytes.fromhex("0be21f0b2ae7f5a6")
T0 = 1_765_000_000_000_000
# A small predictor over 6 alpha + 6 pose values: open_jaw from alpha_1, lip stretch from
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


def key(
    values: tuple[int, ...],
    *,
    second: tuple[bool, ...] = (),
    faps: tuple[int, ...] = (),
    numbers: tuple[int, ...] = (3, 6, 48, 49),
) -> QuantisedFrame:
    numbers = numbers if faps else ()
    return QuantisedFrame(
        key=True,
        sequence=1000,
        timestamp_us=T0,
        period_100us=400,
        confidence=200,
        model_id=MODEL,
        values=values,
        n_alpha=len(values) - 6,
        fap_numbers=numbers,
        faps=faps,
        version=2,
        second_order=second or (False,) * len(values),
    )


def following(frame: QuantisedFrame, values: tuple[int, ...], **changes: object) -> QuantisedFrame:
    fields: dict[str, object] = {"timestamp_us": frame.timestamp_us + 40_000, **changes}
    out = replace(frame, key=False, sequence=(frame.sequence + 1) % (1 << 32), values=values)
    return replace(out, **fields)  # type: ignore[arg-type]


def run(frames: list[QuantisedFrame]) -> list[str]:
    out, state = [], None
    for frame in frames:
        data, state = encode_frame(frame, None if frame.key else state, fap_predictor=PREDICTOR)
        out.append(data.hex())
    return out


def decoded(hex_frames: list[str]) -> list[dict[str, object]]:
    out, state = [], None
    for h in hex_frames:
        frame, state = decode_frame(bytes.fromhex(h), state, fap_predictor=PREDICTOR)
        d = asdict(frame)
        d["model_id"] = frame.model_id.hex()
        for name in ("values", "fap_numbers", "faps", "second_order"):
            d[name] = list(d[name])
        out.append(d)
    return out


def valid_cases() -> list[dict[str, object]]:
    k = key((3, -2, 0, 1, 0, 0, 10, -500, 7000, 5, -3, 0), second=(False,) * 6 + (True,) * 6)
    p1 = following(k, (4, -2, 0, 1, 0, 0, 10, -499, 7000, 5, -3, 1))
    p2 = following(p1, (4, -2, 0, 1, 0, 0, 10, -498, 7000, 5, -3, 2))
    cases = [("spec-6.5", "SPEC.md section 6.5: key frame, then two predicted frames", [k, p1, p2])]
    frames = [k]
    for i in range(1, 41):
        prev = frames[-1]
        values = tuple(v + ((i * (j + 2)) % 5 - 2) + (i if j >= 6 else 0) for j, v in enumerate(prev.values))
        changes: dict[str, object] = {}
        if i % 7 == 0:
            changes["timestamp_us"] = prev.timestamp_us + 40_000 + 3000  # 3 ms late
        if i % 11 == 0:
            changes["confidence"] = 0  # held
        frames.append(following(prev, values, **changes))
    cases.append(("run-of-40", "second-order pose, timing deviations, confidence changes", frames))
    kf = key((2, 10, 0, 0, 0, 0, 0, 0, 9000, 50, -40, 0), faps=(5, -6, 23, 18))
    frames = [kf]
    for i in range(1, 30):
        prev = frames[-1]
        values = tuple(v + (i % 3 - 1) * (j in (0, 1, 9, 10)) for j, v in enumerate(prev.values))
        from_values = PREDICTOR.predict(values, prev.fap_numbers)
        extra = (0, 0, 1 if i % 4 == 0 else 0, 0)
        faps = tuple(p + e for p, e in zip(from_values, extra, strict=True))
        frames.append(following(prev, values, faps=faps))
    cases.append(("faps-predicted", "FAP section against the file's predictor (P = 1)", frames))
    subset = key((2, 10, 0, 0, 0, 0, 0, 0, 9000, 50, -40, 0), faps=(5, 20), numbers=(3, 48))
    frames = [subset]
    for i in range(1, 6):
        prev = frames[-1]
        values = tuple(v + (j == 9) * i for j, v in enumerate(prev.values))
        predicted = PREDICTOR.predict(values, prev.fap_numbers)
        faps = tuple(p + (n == 48) for n, p in zip(prev.fap_numbers, predicted, strict=True))
        frames.append(following(prev, values, faps=faps))
    cases.append(("faps-subset", "two of the predictor's FAPs: the mask is sent (P = 0)", frames))
    return [
        {"name": name, "note": note, "frames": run(fs), "decoded": decoded(run(fs))}
        for name, note, fs in cases
    ]


def error_cases() -> list[dict[str, object]]:
    k = key((0,) * 12)
    good = run([k, following(k, (1,) + (0,) * 11)])
    v1_key = "f1a000007d00c8a842c0ea000032017c43e1655cfeb4cd90725e15007d0000dac459a0"

    def gap(w: BitWriter) -> None:
        w.u(0b00, 2)
        w.u((1001 + 3) % 16, 4)  # three frames lost
        w.u(0, 1)
        w.u(0, 1)
        for _ in range(12):
            w.u(0b000, 3)

    w = BitWriter()
    gap(w)
    cases = [
        ("v2-predicted-first", "a v2 predicted frame with no key frame", [good[1]]),
        ("v2-after-v1-key", "a v2 predicted frame after a v1 key frame", [v1_key, good[1]]),
        ("v2-gap", "sequence_low skips 3 frames (mod 16)", [good[0], w.to_bytes().hex()]),
        ("v2-truncated", "key frame cut after 10 bytes", [good[0][:20]]),
        ("v2-trailing-byte", "one byte too many", [good[0] + "00"]),
    ]
    fap_key = run([key((2, 10, 0, 0, 0, 0, 0, 0, 9000, 50, -40, 0), faps=(5, -6, 23, 18))])[0]
    cases.append(("v2-faps-without-predictor", "decoded with no predictor", [fap_key]))
    out = []
    for name, note, frames in cases:
        state: DecoderState | None = None
        try:
            for h in frames:
                predictor = None if name == "v2-faps-without-predictor" else PREDICTOR
                _, state = decode_frame(bytes.fromhex(h), state, fap_predictor=predictor)
        except ValueError as exc:
            error = f"{type(exc).__name__}: {exc}"
        else:
            raise SystemExit(f"{name}: decoded without an error")
        out.append(
            {
                "name": name,
                "note": note,
                "frames": frames,
                "error": error,
                "predictor": name != "v2-faps-without-predictor",
            }
        )
    return out


def main() -> None:
    if OUT.exists():
        raise SystemExit(f"{OUT} is released: never regenerated")
    predictor = PREDICTOR.to_json()
    OUT.write_text(
        json.dumps(
            {"version": 2, "fap_predictor": predictor, "frames": valid_cases(), "errors": error_cases()},
            indent=1,
        )
        + "\n"
    )
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
