"""``facecodec-score`` reads the encoder's record as written before the ``format`` field and as
written now, and refuses a decoder's record with the line named."""

from pathlib import Path

import numpy as np
import pytest

from encoder.score import read_record
from proto.frame_record import FrameRecord
from proto.parameters import FaceParameters

OLD = (
    '{"sequence": 0, "capture_us": 0, "published_us": 900, "source_index": 4, "ms": 1.5, "bytes": 20, '
    '"confidence": 0.8, "lost": false, "reinitialised": false, "alpha": [0.1, 0.2], '
    '"pose": [0.0, -2.0, 28.0, 0.0, 0.01, 0.0]}'
)


def test_both_forms_of_an_encoder_record_are_read(tmp_path: Path) -> None:
    new = FrameRecord(
        end="encoder",
        sequence=1,
        parameters=FaceParameters.from_pose([0.3, 0.4], [0.0, -2.0, 28.0, 0.0, 0.0, 0.0]),
        confidence=0.9,
        source_index=5,
    )
    path = tmp_path / "enc.jsonl"
    path.write_text(OLD + "\n" + new.to_line() + "\n")
    records = read_record(path)
    assert [r.source_index for r in records] == [4, 5]
    np.testing.assert_allclose(records[0].parameters.pose, [0.0, -2.0, 28.0, 0.0, 0.01, 0.0])


def test_a_decoder_record_is_not_scored(tmp_path: Path) -> None:
    path = tmp_path / "alice.jsonl"
    decoded = FrameRecord(
        end="decoder",
        sequence=0,
        parameters=FaceParameters.from_pose([0.1, 0.2], np.zeros(6)),
        confidence=1.0,
        timestamp_us=0,
    )
    path.write_text(decoded.to_line() + "\n")
    with pytest.raises(ValueError, match=r"alice.jsonl:1: a decoder's frame record, expected the encoder's"):
        read_record(path)


def test_the_plot_has_values_on_its_axes(tmp_path: Path) -> None:
    """Both panels carry cm values in the left margin and frame numbers under the last one
    (without them the margins are blank)."""
    import cv2

    from encoder.score import plot

    rows = [
        {
            "frame": f,
            "rms_cm": 0.1 + 0.01 * (f % 7),
            "lip_width_cm": 5.0,
            "lip_width_true_cm": 5.1,
            "lip_aperture_cm": 0.5 + 0.1 * (f % 5),
            "lip_aperture_true_cm": 0.55 + 0.1 * (f % 5),
        }
        for f in range(100, 200)
    ]
    plot(rows, tmp_path / "plot.png")
    image = cv2.imread(str(tmp_path / "plot.png"))
    ink = image.min(axis=2) < 128
    assert ink[20:300, :44].any() and ink[330:500, :44].any()  # cm values of each panel
    assert ink[502:520, 50:850].any()  # frame numbers
