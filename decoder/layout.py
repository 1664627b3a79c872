"""The meeting layout and the videos the decoder writes.

The layout is a canvas of one fixed size (default 1280x720) for the whole meeting: speakers are
placed in a grid (sorted by name) whose cell count and shape are chosen to make the tiles as
large as possible, and each delegate image is scaled into its cell keeping its aspect ratio
(letterboxed, centred). A meeting video therefore keeps one frame size whoever joins or leaves,
and shows every speaker present.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["CANVAS", "Cell", "VideoFile", "VideoWriteError", "compose", "layout_cells"]

CANVAS = (1280, 720)
CANVAS_GREY = 30
HELD_RGB = (255, 176, 0)


@dataclass(frozen=True, slots=True)
class Cell:
    """Where one speaker's tile lands on the canvas: pixel columns ``x:x + width``, rows
    ``y:y + height``."""

    x: int
    y: int
    width: int
    height: int


def layout_cells(n: int, *, canvas: tuple[int, int] = CANVAS, tile_aspect: float = 4 / 3) -> list[Cell]:
    """The tiles of ``n`` speakers on a ``canvas = (width, height)``: the grid (columns x rows)
    that gives the largest tile of aspect ``tile_aspect`` (width / height), each tile centred in
    its grid cell. Row-major order."""
    if n <= 0:
        return []
    width, height = canvas
    best: tuple[float, int, int] = (0.0, 1, n)
    for cols in range(1, n + 1):
        rows = math.ceil(n / cols)
        scale = min(width / cols / tile_aspect, height / rows)  # tile height that fits
        if scale > best[0]:
            best = (scale, cols, rows)
    tile_h, cols, rows = best
    th = int(tile_h)
    tw = min(int(tile_h * tile_aspect), width // cols)
    cell_w, cell_h = width // cols, height // rows
    cells = []
    for i in range(n):
        r, c = divmod(i, cols)
        cells.append(Cell(c * cell_w + (cell_w - tw) // 2, r * cell_h + (cell_h - th) // 2, tw, th))
    return cells


def render_downscale(n: int, *, source: tuple[int, int], canvas: tuple[int, int] = CANVAS) -> int:
    """The coarsest integer downscale of a ``source = (width, height)`` delegate that still has at
    least the pixels of its tile when ``n`` speakers share the ``canvas`` (1 for a large tile):
    rendering more pixels than the tile shows is wasted (at 16 speakers in 1280x720 the tile is
    240x180, so a 640x480 delegate is rendered at 320x240)."""
    cells = layout_cells(n, canvas=canvas, tile_aspect=source[0] / source[1])
    if not cells:
        return 1
    cell = cells[0]
    return max(1, min(source[0] // max(cell.width, 1), source[1] // max(cell.height, 1)))


def compose(
    tiles: dict[str, NDArray[np.uint8]],
    *,
    canvas: tuple[int, int] = CANVAS,
    labels: bool = True,
    held: Collection[str] = (),
) -> NDArray[np.uint8]:
    """The meeting layout ``(height, width, 3)`` uint8 RGB of the delegate images ``tiles``
    (speaker name -> ``(h, w, 3)`` uint8 RGB), names written in each tile's corner. The tiles of
    ``held`` speakers (the encoder lost the face; the delegate holds its last good posture) get
    an amber frame and "held" after the name."""
    width, height = canvas
    out = np.full((height, width, 3), CANVAS_GREY, dtype=np.uint8)
    if not tiles:
        cv2.putText(
            out, "waiting for speakers", (20, height // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.9, (200, 200, 200), 2
        )
        return out
    names = sorted(tiles)
    first = tiles[names[0]]
    cells = layout_cells(len(names), canvas=canvas, tile_aspect=first.shape[1] / first.shape[0])
    for name, cell in zip(names, cells, strict=True):
        tile = tiles[name]
        if tile.shape[:2] != (cell.height, cell.width):
            tile = np.asarray(
                cv2.resize(tile, (cell.width, cell.height), interpolation=cv2.INTER_AREA), np.uint8
            )
        out[cell.y : cell.y + cell.height, cell.x : cell.x + cell.width] = tile
        if name in held:
            # Inset by half the line width: the frame stays inside the tile.
            cv2.rectangle(
                out,
                (cell.x + 2, cell.y + 2),
                (cell.x + cell.width - 3, cell.y + cell.height - 3),
                HELD_RGB,
                4,
            )
        if labels:
            scale = max(0.4, min(0.9, cell.height / 500))
            cv2.putText(
                out,
                f"{name} (held)" if name in held else name,
                (cell.x + 8, cell.y + int(34 * scale)),
                cv2.FONT_HERSHEY_SIMPLEX,
                scale,
                (255, 255, 255),
                2,
            )
    return out


class VideoWriteError(OSError):
    """A video could not be opened or a frame could not be written; the message says why."""


class VideoFile:
    """An MPEG-4 (mp4v) video written with OpenCV (no H.264 encoder in the OpenCV wheel).

    The frame size is fixed by the first frame; a frame of another size raises
    :class:`VideoWriteError` (OpenCV itself would only log a warning and drop it).
    """

    def __init__(self, path: Path, *, fps: float) -> None:
        self.path, self.fps = path, fps
        self._writer: cv2.VideoWriter | None = None
        self._size: tuple[int, int] | None = None
        self.frames = 0

    def write(self, image_rgb: NDArray[np.uint8]) -> None:
        h, w = image_rgb.shape[:2]
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter.fourcc(*"mp4v"), self.fps, (w, h))
            if not self._writer.isOpened():
                raise VideoWriteError(f"{self.path}: OpenCV cannot open an mp4v video of {w}x{h} here")
            self._size = (w, h)
        if (w, h) != self._size:
            opened = self._size or (0, 0)
            raise VideoWriteError(
                f"{self.path}: frame {self.frames} is {w}x{h} but the video was opened at "
                f"{opened[0]}x{opened[1]}; every frame of a video must have one size"
            )
        self._writer.write(cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
