"""Re-synthesis of a speaker's textured 3D delegate from ``alpha`` and the pose.

Geometry: ``X = X0 + M_X alpha`` posed into the camera frame (:mod:`proto.geometry`).
Texture: the model's ``tex_lin`` slot (``I0 + M_I alpha`` over its surface samples), ``tex_cst``
when that is all the model has (``I0`` alone), splatted into a UV texture image through a
texel -> nearest-sample map computed once per model from the samples' UV coordinates (the
barycentric combination of their triangle's vertex UVs). A model without a texture slot is drawn
in a flat skin tone, Lambert-shaded, so that the geometry still shows. Rendering is the one
renderer, :class:`decoder.renderer.MeshRenderer`.
"""

from __future__ import annotations

from types import TracebackType
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from decoder.mouth import MouthInterior
from decoder.renderer import Lighting, MeshRenderer, boundary_edges
from proto.artifact import SpeakerModel
from proto.camera import camera_from_head
from proto.contact import lip_contact_pairs
from proto.geometry import delegate_shape
from proto.parameters import FaceParameters
from proto.speaker import neutral_posture
from proto.texture_slot import (
    BASE_TEXTURE_SIZE,
    SKIN_SLOT,
    TEXTURE_KINDS,
    TextureSlot,
    nearest_sample_map,
    parse_texture_slot,
    sample_uv,
)

__all__ = ["BACKGROUND", "DelegateBuilder", "DelegateRenderer", "TEXTURE_SLOTS"]

#: The texture slots a delegate is painted with, in order of preference: the skin-only texture,
#: else (a model built before it) the tracking texture.
TEXTURE_SLOTS = (SKIN_SLOT, *TEXTURE_KINDS)
TEXTURE_SIZE = BASE_TEXTURE_SIZE
_SAMPLE_ROW = 1024
FLAT_SKIN = (205, 160, 140)
#: The detail image is drawn on delegates rendered at most this many times coarser than the
#: camera: at full size (layouts of up to 4 speakers at 1280x720), not on the 16-speaker layout's
#: half-size delegates, where its second texture fetch tipped the 2-core decoder over (make
#: bench-meeting, 2026-12-24: p99 72-128 ms and frames skipped, against 39.5 ms without).
DETAIL_MAX_DOWNSCALE = 1
#: RGB of the pixels a delegate does not cover (an empty tile).
BACKGROUND = (40.0, 44.0, 52.0)


class DelegateRenderer:
    """Renders one speaker's delegate at the model camera's resolution, or ``downscale`` times
    coarser (a delegate shown in a small tile of the meeting layout).

    Parameters
    ----------
    model
        The speaker model (mesh, UVs, and ideally a ``tex_lin`` slot).
    texture_size
        Side of the UV texture image, texels.
    background
        RGB of pixels the face does not cover.
    downscale
        Render with :meth:`proto.camera.Intrinsics.downscaled` by this integer factor.
    texture_slots
        The appearance slots to paint with, in order of preference (the first the model has).
    mouth_interior
        Draw the mouth interior behind the lips (:mod:`decoder.mouth`); without it an open
        mouth shows the background, as delegates did before issue 24 (``make bench-quality``'s
        "before" figures).
    smooth_outline
        Blend the face's outline into the background (:meth:`MeshRenderer.set_mesh`'s
        ``smooth_edges``); without it the edge is a staircase of whole pixels, as before issue 24.
    """

    def __init__(
        self,
        model: SpeakerModel,
        *,
        texture_size: int = TEXTURE_SIZE,
        background: tuple[float, float, float] = BACKGROUND,
        downscale: int = 1,
        texture_slots: tuple[str, ...] = TEXTURE_SLOTS,
        mouth_interior: bool = True,
        smooth_outline: bool = True,
    ) -> None:
        self.model = model
        self._contact = lip_contact_pairs(X0=model.X0, point_groups=model.point_groups)
        self.downscale = downscale
        # A coarser delegate needs no finer texture than its pixels (256 texels at full size).
        texture_size = max(texture_size // downscale, 64)
        self._renderer = MeshRenderer(model.intrinsics.downscaled(downscale), background=background)
        self.texture_kind = next((k for k in texture_slots if k in model.appearance), None)
        # The mouth interior samples its colours from the texture's last row: only with a texture.
        with_mouth = mouth_interior and self.texture_kind is not None
        self.mouth = MouthInterior.from_model(model) if with_mouth else None
        triangles_all, uv_all = np.asarray(model.triangles), np.asarray(model.uv, dtype=np.float64)
        if self.mouth is not None:
            triangles_all = np.vstack([triangles_all, self.mouth.triangles + model.n_points])
            uv_all = np.vstack([uv_all, self.mouth.uv(texture_size)])
        self._renderer.set_mesh(
            triangles=triangles_all,
            uv=uv_all,
            smooth_edges=self._outline(mouth_drawn=self.mouth is not None) if smooth_outline else None,
        )
        self._slot: TextureSlot | None = None
        if self.texture_kind is None:
            self._renderer.set_texture(np.full((4, 4, 3), FLAT_SKIN, dtype=np.uint8))
            self._texel_sample: NDArray[np.intp] | None = None
            return
        slot = parse_texture_slot(
            model.appearance[self.texture_kind], n_triangles=len(model.triangles), n_params=model.n_params
        )
        uvs = sample_uv(slot, triangles=model.triangles, uv=model.uv)
        self._texel_sample = nearest_sample_map(uvs, texture_size)
        if slot.detail is not None and downscale <= DETAIL_MAX_DOWNSCALE:
            # The one mipmap level this delegate's size needs, prefiltered here (a delegate is
            # built anew for another size): the same texels per pixel as the full-size delegate.
            side = max(slot.detail.shape[0] // downscale, 64)
            detail = np.asarray(slot.detail)
            if side != detail.shape[0]:
                detail = np.asarray(cv2.resize(detail, (side, side), interpolation=cv2.INTER_AREA))
            self._renderer.set_detail(detail, mipmaps=False)
        # Per frame: one matrix-vector product over the flattened samples, then a nearest-texel
        # gather by cv2.remap into a preallocated texture (0.8 ms a frame with the 3-D product and
        # np.take into a fresh array). The samples are laid out as an image of rows of
        # _SAMPLE_ROW (remap's source sides must stay below 32767).
        n_samples = slot.I0.shape[0]
        self._sample_rows = -(-n_samples // _SAMPLE_ROW)
        # RGBA: the renderer uploads 4 channels without a conversion (the 4th is opaque).
        self._sample_image = np.full((self._sample_rows * _SAMPLE_ROW, 4), 255, dtype=np.uint8)
        self._map_x = (self._texel_sample % _SAMPLE_ROW).astype(np.float32)
        self._map_y = (self._texel_sample // _SAMPLE_ROW).astype(np.float32)
        self._texture_out = np.empty((texture_size, texture_size, 4), dtype=np.uint8)
        self._slot = slot
        # A texture replaced every frame is sampled without mipmaps; building them here is waste.
        self._renderer.set_texture(self.texture(neutral_posture(model)[0]), mipmaps=not self.varies)

    def _outline(self, *, mouth_drawn: bool) -> NDArray[np.int32]:
        """The face mesh's boundary edges seen against the tile's background, to blend into it
        (:meth:`MeshRenderer.set_mesh`): all of them, but the inner lips' rim when the mouth
        interior is drawn behind it."""
        edges = boundary_edges(self.model.triangles)
        if mouth_drawn:
            inner = np.isin(edges[:, :2], [int(i) for i in self.model.point_groups.get("lip_inner", ())])
            edges = edges[~inner.all(axis=1)]
        return edges

    @property
    def varies(self) -> bool:
        """Whether the texture follows ``alpha`` (``tex_lin``) rather than being constant."""
        return self._slot is not None and self._slot.kind == "tex_lin"

    def __enter__(self) -> DelegateRenderer:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        self._renderer.close()

    def texture(self, alpha: ArrayLike) -> NDArray[np.uint8]:
        """The UV texture image ``(size, size, 3)`` for ``alpha`` (the constant one for tex_cst)."""
        if self._texel_sample is None or self._slot is None:
            raise RuntimeError("this model has no texture slot")
        out: NDArray[np.uint8] = np.ascontiguousarray(self._synthesise(alpha)[..., :3])
        return out

    def _synthesise(self, alpha: ArrayLike) -> NDArray[np.uint8]:
        """:meth:`texture` as RGBA into the internal buffer (valid until the next call)."""
        if self._slot is None:
            raise RuntimeError("this model has no texture slot")
        colours = self._slot.synthesize(alpha) if self.varies else self._slot.I0
        self._sample_image[: len(colours), :3] = np.clip(colours, 0, 255)
        source = self._sample_image.reshape(self._sample_rows, _SAMPLE_ROW, 4)
        cv2.remap(source, self._map_x, self._map_y, cv2.INTER_NEAREST, dst=self._texture_out)
        if self.mouth is not None:
            self.mouth.paint(self._texture_out)
        return self._texture_out

    def render(self, parameters: FaceParameters) -> NDArray[np.uint8]:
        """The delegate's RGB image ``(height, width, 3)`` for these parameters."""
        self.draw(parameters)
        return self.read()

    def read(self) -> NDArray[np.uint8]:
        """The image of the last :meth:`draw`, ``(height, width, 3)`` uint8 RGB."""
        return self._renderer.read_rgb8()

    def draw(self, parameters: FaceParameters) -> None:
        """Queue the delegate's drawing for these parameters (see :meth:`MeshRenderer.draw`);
        :meth:`read` gives the image."""
        p = parameters
        model = self.model
        shape = delegate_shape(model, p.alpha, contact=self._contact)
        if self.mouth is not None:
            shape = np.vstack([shape, self.mouth.vertices(shape)])
        vertices = camera_from_head(shape, translation=p.translation, rotation=p.rotation)
        texture = self._synthesise(p.alpha) if self.varies else None
        lighting = (
            Lighting(direction=(0.3, -0.4, -1.0), ambient=0.4, diffuse=0.6)
            if self.texture_kind is None
            else None
        )
        self._renderer.draw(vertices=vertices, lighting=lighting, texture=texture)


class DelegateBuilder:
    """Builds :class:`DelegateRenderer` objects on a thread of its own, so that a join or a new
    layout never stalls the render loop (a renderer takes 20-100 ms to build: its OpenGL context,
    the texel map, the first texture). A renderer built here is used on the caller's thread:
    each renderer's context is made current only inside its own calls (:class:`MeshRenderer`).

    :meth:`request` asks for a renderer under a name; :meth:`ready` hands over those built since
    the last call. A newer request for a name supersedes an older one (the older renderer is
    closed when it is done).
    """

    def __init__(self) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="delegate-builder")
        self._pending: dict[str, tuple[Any, int]] = {}
        self._superseded: list[Any] = []

    def request(self, name: str, model: SpeakerModel, *, downscale: int) -> None:
        pending = self._pending.get(name)
        if pending is not None:
            if pending[1] == downscale:
                return
            self._superseded.append(pending[0])
        self._pending[name] = (self._pool.submit(DelegateRenderer, model, downscale=downscale), downscale)

    def cancel(self, name: str) -> None:
        pending = self._pending.pop(name, None)
        if pending is not None:
            self._superseded.append(pending[0])

    def ready(self) -> list[tuple[str, DelegateRenderer]]:
        """The renderers built since the last call, by name (failures are logged and dropped)."""
        import logging

        out = []
        for name, (future, _) in list(self._pending.items()):
            if not future.done():
                continue
            del self._pending[name]
            try:
                out.append((name, future.result()))
            except Exception:
                logging.getLogger("facecodec.decoder").exception("cannot build the delegate of %s", name)
        for future in list(self._superseded):
            if future.done():
                self._superseded.remove(future)
                if future.exception() is None:
                    future.result().close()
        return out

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
        for future in [f for f, _ in self._pending.values()] + self._superseded:
            if not future.cancelled() and future.exception() is None:
                future.result().close()
        self._pending.clear()
        self._superseded.clear()
