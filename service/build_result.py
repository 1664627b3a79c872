"""What one build process reports: the one result type the build worker writes
(``result.json``) and the build runner reads, and what the runner says of a process that
reported nothing (a limit reached, a crash).

Pure: the standard library.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Literal

__all__ = ["BuildResult", "FailureKind"]

#: Why a build failed: its memory limit, a corpus the reader refused, the quality gate, a limit
#: the runner enforces (time) or a process that died, or an internal error.
FailureKind = Literal["memory", "corpus", "quality", "limit", "internal"]
_KINDS = ("memory", "corpus", "quality", "limit", "internal")


@dataclass(frozen=True, slots=True)
class BuildResult:
    """The outcome of one build.

    Attributes
    ----------
    succeeded
        A model was built and written (``model.fcmodel`` beside ``result.json``).
    version_id
        The model's version id (succeeded only).
    report
        The build report (JSON object): the geometry, the gate's checks, ...; for a quality
        refusal, the report of the checks that refused.
    kind, error
        Why it failed, and the message the job shows (failed only).
    peak_rss_mb
        The build process's peak resident memory, when it reported.
    """

    succeeded: bool
    version_id: str | None = None
    report: Mapping[str, Any] | None = None
    kind: FailureKind | None = None
    error: str | None = None
    peak_rss_mb: float | None = None

    def __post_init__(self) -> None:
        if self.succeeded and (self.version_id is None or self.report is None):
            raise ValueError("build result: a success needs its version_id and report")
        if not self.succeeded and (self.kind not in _KINDS or not self.error):
            raise ValueError(f"build result: a failure needs a kind in {list(_KINDS)} and an error")
        if self.report is not None:
            object.__setattr__(self, "report", MappingProxyType(dict(self.report)))

    @classmethod
    def failure(
        cls, kind: FailureKind, error: str, *, report: Mapping[str, Any] | None = None
    ) -> BuildResult:
        """A failed build."""
        return cls(succeeded=False, kind=kind, error=error, report=report)

    @property
    def refused_by_the_gate(self) -> bool:
        """The quality gate refused the corpus (an administrator may override it)."""
        return self.kind == "quality"

    def to_json(self) -> dict[str, Any]:
        """``result.json``'s object."""
        out: dict[str, Any] = {"state": "succeeded" if self.succeeded else "failed"}
        for name in ("version_id", "kind", "error", "peak_rss_mb"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        if self.report is not None:
            out["report"] = dict(self.report)
        return out

    @classmethod
    def from_json(cls, data: Any) -> BuildResult:
        """Parse :meth:`to_json`'s object.

        Raises
        ------
        ValueError
            Not an object, or a field missing or of the wrong type (named).
        """
        if not isinstance(data, Mapping):
            raise ValueError("build result: not a JSON object")
        state = data.get("state")
        if state not in ("succeeded", "failed"):
            raise ValueError(f"build result: state {state!r} is not 'succeeded' or 'failed'")
        report = data.get("report")
        if report is not None and not isinstance(report, Mapping):
            raise ValueError("build result: report is not an object")
        peak = data.get("peak_rss_mb")
        if peak is not None and not isinstance(peak, int | float):
            raise ValueError("build result: peak_rss_mb is not a number")
        for name in ("version_id", "kind", "error"):
            if data.get(name) is not None and not isinstance(data[name], str):
                raise ValueError(f"build result: {name} is not a string")
        return cls(
            succeeded=state == "succeeded",
            version_id=data.get("version_id"),
            report=report,
            kind=data.get("kind"),
            error=data.get("error"),
            peak_rss_mb=None if peak is None else float(peak),
        )
