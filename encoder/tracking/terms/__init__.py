"""Data terms of the tracker: one module per kind of appearance model.

A data term turns one frame into the residuals ``D^a(p) - D^s(p)`` of the paper's ``eps`` (section
4) as a function of ``p = [alpha, t, r]``, and, when it knows it, their Jacobian. The tracker
(:class:`encoder.tracking.tracker.Tracker`) only sums squares, adds the priors and runs a solver:
it does not know what a descriptor is. A new appearance model is one new module here that defines
its term and registers it for its appearance class with :func:`register`.

Contract of a term (:class:`DataTerm`): ``typical_cost``, the mean squared residual at the
training answers (the confidence's reference), and ``frame(image, start)``, the
:class:`Objective` of one frame, prepared once (filtering, smoothing) around the start.
"""

from __future__ import annotations

# The built-in terms register themselves with the registry of terms.base when imported.
from encoder.tracking.terms import local, texture
from encoder.tracking.terms.base import DataTerm, Objective, data_term_for, frozen, register

__all__ = ["DataTerm", "Objective", "data_term_for", "frozen", "local", "register", "texture"]
