"""Build a speaker model from an enrolment corpus: guided PCA geometry (appearance comes with
the tracking work). Pure computation over an already-read corpus; no file I/O here."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from encoder.corpus import EnrolmentCorpus
from encoder.metrics import rms_3d_error
from encoder.modelling.alignment import align_rigidly
from encoder.modelling.guided_pca import DEFAULT_STEPS, GuidedStep, fit_guided_pca
from proto.artifact import SpeakerModel
from proto.contract import DEFAULT_NEUTRAL_POSE, SpeakerContract
from proto.geometry import fit_alpha_least_squares, shape_from_alpha
from proto.quantisation import derive_steps
from proto.speaker import model_fap_predictor

__all__ = ["GeometryReport", "build_geometric_model", "model_mesh"]

BUILDER_VERSION = "geometry-1"


@dataclass(frozen=True, slots=True)
class GeometryReport:
    """Quality figures of a geometric model build.

    Attributes
    ----------
    parameter_names
        The guided steps.
    variance_explained
        Cumulative fraction of the training variance explained after each parameter.
    training_rms_cm
        RMS 3D reconstruction error of the training visemes by least-squares inversion, cm.
    n_visemes
        Training postures used.
    """

    parameter_names: tuple[str, ...]
    variance_explained: tuple[float, ...]
    training_rms_cm: float
    n_visemes: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "parameter_names": list(self.parameter_names),
            "variance_explained": [round(v, 6) for v in self.variance_explained],
            "training_rms_cm": round(self.training_rms_cm, 6),
            "n_visemes": self.n_visemes,
        }


def model_mesh(
    corpus: EnrolmentCorpus, mean_shape: NDArray[np.float64]
) -> tuple[NDArray[np.int32], NDArray[np.float64]]:
    """Triangles and UVs: the corpus mesh, or a Delaunay triangulation of the frontal view of
    the mean shape when the corpus has none (UVs then span the mean shape's x-y extent)."""
    if corpus.triangles is not None and corpus.uv is not None:
        return corpus.triangles, corpus.uv
    from scipy.spatial import Delaunay

    xy = mean_shape[:, :2]
    triangles = Delaunay(xy).simplices.astype(np.int32)
    uv = (xy - xy.min(axis=0)) / np.maximum(np.ptp(xy, axis=0), 1e-9)
    return triangles, uv


def _step_metadata(step: GuidedStep) -> dict[str, Any]:
    return {
        "name": step.name,
        "groups": list(step.groups),
        "axes": step.axes,
        "sign_axis": step.sign_axis,
        "sign": step.sign,
    }


def _training_shapes(corpus: EnrolmentCorpus, index: NDArray[np.intp], *, align: bool) -> NDArray[np.float64]:
    """The visemes' points ``(n, P, 3)`` the model is trained on, rigidly aligned on the
    ``rigid`` group with ``align``."""
    shapes = corpus.visemes.points[index]
    if align:
        groups = corpus.point_groups
        if len(groups.get("rigid", ())) < 3:
            raise ValueError("align=True needs a point group 'rigid' with at least 3 points")
        shapes, _, _ = align_rigidly(shapes, rigid_points=groups["rigid"])
    return np.asarray(shapes, dtype=np.float64)


def build_geometric_model(
    corpus: EnrolmentCorpus,
    *,
    steps: Sequence[GuidedStep] = DEFAULT_STEPS,
    viseme_indices: Sequence[int] | None = None,
    align: bool = False,
) -> tuple[SpeakerModel, GeometryReport]:
    """Guided-PCA speaker model of ``corpus`` (paper section 2).

    Parameters
    ----------
    corpus
        A validated enrolment corpus.
    steps
        Guided PCA steps (default ``jaw1, lips1, lips2, lips3, jaw2, lar1``).
    viseme_indices
        Train on these visemes only (e.g. a 44/11 split); default all.
    align
        Rigidly align the visemes on the ``rigid`` point group first (for corpora whose points
        are in a capture frame rather than exactly in the head frame).

    Returns
    -------
    model, report
    """
    index = np.arange(len(corpus.visemes.labels)) if viseme_indices is None else np.asarray(viseme_indices)
    groups = corpus.point_groups
    shapes = _training_shapes(corpus, index, align=align)
    gpca = fit_guided_pca(shapes, point_groups=groups, steps=steps)
    alpha = fit_alpha_least_squares(X0=gpca.X0, M_X=gpca.M_X, shape=shapes)
    rebuilt = shape_from_alpha(X0=gpca.X0, M_X=gpca.M_X, alpha=alpha)
    training_rms = float(np.sqrt(np.mean(rms_3d_error(rebuilt, shapes) ** 2)))
    report = GeometryReport(
        parameter_names=gpca.parameter_names,
        variance_explained=tuple(float(v) for v in gpca.variance_explained),
        training_rms_cm=training_rms,
        n_visemes=len(index),
    )
    triangles, uv = model_mesh(corpus, gpca.X0)
    labels = [corpus.visemes.labels[i] for i in index]
    neutral_alpha = alpha[labels.index("neutral")] if "neutral" in labels else np.zeros(len(steps))
    model = SpeakerModel(
        speaker_id=corpus.speaker_id,
        intrinsics=corpus.intrinsics,
        point_names=corpus.point_names,
        point_groups=groups,
        feature_points=corpus.feature_points,
        triangles=triangles,
        uv=uv,
        X0=gpca.X0,
        M_X=gpca.M_X,
        parameter_names=gpca.parameter_names,
        alpha_training=alpha,
        fapu_cm=dict(corpus.fapu_cm),
        metadata={
            "builder": BUILDER_VERSION,
            "geometry": report.to_dict(),
            "steps": [_step_metadata(s) for s in steps],
            "aligned": align,
            "viseme_labels": labels,
        },
        # The rest posture (FAPs are displacements from it) and the wire quantisation steps; the
        # enrolment build adds the pose (encoder/modelling/speaker.py).
        contract=SpeakerContract(
            neutral_alpha=np.round(neutral_alpha, 9),
            neutral_pose=np.asarray(DEFAULT_NEUTRAL_POSE),
            steps=derive_steps(X0=gpca.X0, M_X=gpca.M_X),
        ),
    )
    # The integer FAP predictor of wire v2 (proto/SPEC.md 6.4), stored so that every decoder
    # predicts the same integers; absent when the corpus lacks a FAPU.
    predictor = model_fap_predictor(model)
    if predictor is not None:
        model = replace(model, contract=replace(model.contract, fap_predictor=predictor))
    return model, report
