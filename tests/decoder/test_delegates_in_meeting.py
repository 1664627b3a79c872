"""Several delegates in one decoder: each renders as it would alone, whatever the join and leave
order (every renderer owns an OpenGL context; drawing with another one current shreds the face)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from decoder.delegate import DelegateRenderer
from decoder.layout import VideoFile, VideoWriteError, compose, layout_cells
from proto.frame_record import FrameRecord
from proto.parameters import FaceParameters
from proto.speaker import neutral_posture

# Two renders of one delegate at the same parameters are identical on llvmpipe; a little slack
# for a driver that is not bit-exact, far below what a torn mesh does (whole triangles off).
MAX_PIXEL_DIFFERENCE = 2
MAX_DIFFERENT_PIXELS = 0.001


def postures(model, n=2):
    """``n`` different parameter sets of one speaker: neutral, then jaw and lips moved."""
    alpha0, pose = neutral_posture(model)
    spread = np.asarray(model.alpha_training).std(axis=0)
    out = []
    for k in range(n):
        alpha = alpha0 + (k / max(n - 1, 1)) * spread * np.array([1.5, -1.0, 1.0, 0.5, -0.5, 0.5])
        rotation = pose[3:] + np.array([0.02, -0.03, 0.01]) * k
        out.append(FaceParameters(alpha=alpha, translation=pose[:3] + [0.2 * k, 0.0, 0.0], rotation=rotation))
    return out


@pytest.fixture(scope="module")
def alone(three_demo_delegates):
    """Each speaker's delegate rendered alone (no other renderer alive), per posture."""
    images = {}
    for name, model in three_demo_delegates.items():
        with DelegateRenderer(model) as delegate:
            images[name] = [delegate.render(p) for p in postures(model)]
    return images


def assert_same_render(got, expected, what):
    diff = np.abs(got.astype(np.int16) - expected.astype(np.int16)).max(axis=2)
    off = float((diff > MAX_PIXEL_DIFFERENCE).mean())
    assert off <= MAX_DIFFERENT_PIXELS, f"{what}: {off:.2%} of the pixels differ (max {diff.max()})"


def check_meeting(live, models, alone, step):
    """Draw everyone present in one order, then in the other, one posture each time; compare
    every delegate and every layout tile with the speaker rendered alone."""
    for k in range(len(next(iter(alone.values())))):
        order = sorted(live) if k % 2 == 0 else sorted(live, reverse=True)
        tiles = {}
        for name in order:
            tiles[name] = live[name].render(postures(models[name])[k])
            assert_same_render(tiles[name], alone[name][k], f"{name}, posture {k}, {step}")
        # The layout places each tile where the speaker's own render goes.
        canvas = compose(tiles, labels=False)
        reference = compose({n: alone[n][k] for n in tiles}, labels=False)
        for name, cell in zip(sorted(tiles), layout_cells(len(tiles)), strict=True):
            got = canvas[cell.y : cell.y + cell.height, cell.x : cell.x + cell.width]
            want = reference[cell.y : cell.y + cell.height, cell.x : cell.x + cell.width]
            assert_same_render(got, want, f"tile of {name}, posture {k}, {step}")


def test_the_three_demo_speakers_differ(three_demo_delegates, alone):
    models = list(three_demo_delegates.values())
    assert len({m.version_id for m in models}) == 3
    for a, b in itertools.combinations(models, 2):
        assert a.X0.shape != b.X0.shape or not np.allclose(a.X0, b.X0)
    names = sorted(alone)
    for name in names:
        background = np.array([40, 44, 52])
        face = (np.abs(alone[name][1].astype(int) - background).sum(axis=2) > 30).mean()
        assert face > 0.1, f"{name}: the delegate covers {face:.1%} of the image"
    for a, b in itertools.combinations(names, 2):
        assert np.abs(alone[a][1].astype(int) - alone[b][1]).mean() > 3, (a, b)


@pytest.mark.parametrize("join_order", list(itertools.permutations(range(3))))
def test_every_delegate_renders_as_alone_whatever_the_join_and_leave_order(
    join_order, three_demo_delegates, alone
):
    names = sorted(three_demo_delegates)
    for round_, leave_order in enumerate(itertools.permutations(range(3))):
        live: dict[str, DelegateRenderer] = {}

        try:
            for i in join_order:
                live[names[i]] = DelegateRenderer(three_demo_delegates[names[i]])
                if round_ == 0:  # the same joins again before each leave order
                    step = f"after {names[i]} joined (join order {join_order})"
                    check_meeting(live, three_demo_delegates, alone, step)
            for i in leave_order:
                live.pop(names[i]).close()
                if live:
                    step = f"after {names[i]} left (leave order {leave_order})"
                    check_meeting(live, three_demo_delegates, alone, step)
        finally:
            for delegate in live.values():
                delegate.close()


def test_layout_keeps_one_size_and_shows_everyone():
    red = np.zeros((480, 640, 3), np.uint8)
    red[..., 0] = 255
    assert compose({}).shape == (720, 1280, 3)
    for n in (1, 2, 3, 4, 5, 9, 16):
        names = [f"s{i:02d}" for i in range(n)]
        canvas = compose({name: red for name in names}, labels=False)
        assert canvas.shape == (720, 1280, 3)
        cells = layout_cells(n)
        assert len(cells) == n
        for cell in cells:
            assert cell.x >= 0 and cell.y >= 0 and cell.x + cell.width <= 1280 and cell.y + cell.height <= 720
            assert abs(cell.width / cell.height - 4 / 3) < 0.02
            inner = canvas[cell.y + 2 : cell.y + cell.height - 2, cell.x + 2 : cell.x + cell.width - 2]
            assert (inner[..., 0] == 255).all() and (inner[..., 1] == 0).all()
        # No two tiles overlap, and the red area is the tiles' area.
        area = sum(c.width * c.height for c in cells)
        assert (canvas[..., 0] == 255).sum() == area
    assert layout_cells(1)[0].height == 720  # one speaker fills the canvas's height
    assert layout_cells(16)[0].height >= 180
    assert compose({"a": red}, canvas=(640, 360)).shape == (360, 640, 3)


def test_a_held_speaker_is_marked_in_the_layout():
    grey = np.full((480, 640, 3), 120, np.uint8)
    plain = compose({"a": grey, "b": grey}, labels=False)
    marked = compose({"a": grey, "b": grey}, labels=False, held={"b"})
    a, b = layout_cells(2)
    assert np.array_equal(
        plain[a.y : a.y + a.height, a.x : a.x + a.width], marked[a.y : a.y + a.height, a.x : a.x + a.width]
    )
    edge = marked[b.y + 1, b.x + b.width // 2]
    assert tuple(edge) == (255, 176, 0) and tuple(plain[b.y + 1, b.x + b.width // 2]) == (120, 120, 120)


def test_a_video_refuses_a_frame_of_another_size(tmp_path):
    video = VideoFile(tmp_path / "m.mp4", fps=25.0)
    video.write(np.zeros((720, 1280, 3), np.uint8))
    with pytest.raises(VideoWriteError, match=r"frame 1 is 640x480 but the video was opened at 1280x720"):
        video.write(np.zeros((480, 640, 3), np.uint8))
    video.close()
    assert video.frames == 1 and (tmp_path / "m.mp4").stat().st_size > 0


def test_the_recording_check_passes_right_delegates_and_names_broken_ones(tmp_path, three_demo_delegates):
    """What ``make demo`` checks: a decoder-style record (mp4 + JSON lines) read back and compared
    with fresh renders; a torn, empty or swapped delegate frame is named."""

    from decoder.delegate import BACKGROUND
    from decoder.recording import check_delegates, recorded_delegate_frames

    names = ["demo-a", "demo-b"]
    (tmp_path / "good").mkdir()
    for name in names:
        model = three_demo_delegates[name]
        video = VideoFile(tmp_path / "good" / f"{name}.mp4", fps=25.0)
        with DelegateRenderer(model) as delegate, open(tmp_path / "good" / f"{name}.jsonl", "w") as log:
            for sequence, p in enumerate(postures(model, 4)):
                video.write(delegate.render(p))
                record = FrameRecord(
                    end="decoder",
                    sequence=sequence,
                    parameters=p,
                    confidence=1.0,
                    timestamp_us=0,
                    rendered=True,
                )
                log.write(record.to_line() + "\n")
        video.close()
    models = {n: three_demo_delegates[n] for n in names}
    frames = {n: list(recorded_delegate_frames(tmp_path / "good", n)) for n in names}
    assert [len(f) for f in frames.values()] == [4, 4]
    checks = check_delegates(models, frames)
    for name in names:
        assert checks[name].problems == (), checks[name]
        assert checks[name].worst_difference < 4.0  # mp4v compression only

    torn = {n: list(f) for n, f in frames.items()}
    record, image = torn["demo-a"][2]
    broken = image.copy()
    broken[150:330, 200:440] = broken[150:330, 200:440][::-1, ::-1]  # a scrambled face region
    torn["demo-a"][2] = (record, broken)
    empty = np.empty_like(image)
    empty[...] = np.asarray(BACKGROUND, dtype=np.uint8)
    torn["demo-b"][1] = (torn["demo-b"][1][0], empty)
    checks = check_delegates(models, torn)
    assert any("1 of 4 delegate frames differ from a fresh render" in p for p in checks["demo-a"].problems)
    assert any("nearly empty" in p for p in checks["demo-b"].problems), checks["demo-b"]

    swapped = {
        "demo-a": frames["demo-a"],
        "demo-b": [(r, frames["demo-a"][i][1]) for i, (r, _) in enumerate(frames["demo-b"])],
    }
    checks = check_delegates(models, swapped)
    assert any("the same as another speaker's" in p for p in checks["demo-b"].problems), checks["demo-b"]


def test_delegates_built_on_the_builder_thread_render_as_ones_built_here(three_demo_delegates, alone):
    """Joins build renderers off the render loop (issue 15, item 3): a renderer built on the
    builder's thread draws on this one exactly as one built here, while others draw meanwhile."""
    import time

    from decoder.delegate import DelegateBuilder

    builder = DelegateBuilder()
    live: dict[str, DelegateRenderer] = {}
    try:
        for name, model in three_demo_delegates.items():
            builder.request(name, model, downscale=1)
        builder.request("superseded", next(iter(three_demo_delegates.values())), downscale=2)
        builder.cancel("superseded")
        deadline = time.monotonic() + 60
        while len(live) < len(three_demo_delegates) and time.monotonic() < deadline:
            for name, renderer in builder.ready():
                live[name] = renderer
            for name, renderer in live.items():  # drawing goes on while the others are built
                renderer.render(postures(three_demo_delegates[name])[0])
            time.sleep(0.005)
        assert set(live) == set(three_demo_delegates)
        check_meeting(live, three_demo_delegates, alone, "built on the builder thread")
        assert builder.ready() == []
    finally:
        builder.close()
        for renderer in live.values():
            renderer.close()
