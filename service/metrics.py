"""Prometheus text exposition of the service's counters (format 0.0.4, rendered by hand: a
dozen series do not need the client library)."""

from __future__ import annotations

import threading
from collections import defaultdict
from collections.abc import Mapping

__all__ = ["Metrics"]


def _labels(pairs: Mapping[str, str]) -> str:
    def esc(v: str) -> str:
        return v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")

    return "{" + ",".join(f'{k}="{esc(v)}"' for k, v in sorted(pairs.items())) + "}"


class Metrics:
    """Thread-safe counters: HTTP requests (by method, route template and status), their
    durations, finished builds by state and their durations."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._requests: dict[tuple[str, str, str], int] = defaultdict(int)
        self._request_seconds: dict[tuple[str, str], float] = defaultdict(float)
        self._builds: dict[str, int] = defaultdict(int)
        self._build_seconds = 0.0
        self._zenoh_queries: dict[str, int] = defaultdict(int)

    def request(self, method: str, route: str, status: int, seconds: float) -> None:
        with self._lock:
            self._requests[(method, route, str(status))] += 1
            self._request_seconds[(method, route)] += seconds

    def build(self, state: str, seconds: float) -> None:
        with self._lock:
            self._builds[state] += 1
            self._build_seconds += seconds

    def zenoh_query(self, outcome: str) -> None:
        with self._lock:
            self._zenoh_queries[outcome] += 1

    def render(self, gauges: Mapping[str, float]) -> str:
        """The exposition text; ``gauges`` are current values (rows, queue length)."""
        lines: list[str] = []
        with self._lock:
            lines += [
                "# HELP facecodec_http_requests_total HTTP requests.",
                "# TYPE facecodec_http_requests_total counter",
            ]
            for (method, route, status), n in sorted(self._requests.items()):
                lines.append(
                    "facecodec_http_requests_total"
                    f"{_labels({'method': method, 'route': route, 'status': status})} {n}"
                )
            lines += [
                "# HELP facecodec_http_request_seconds_total Time spent answering HTTP requests.",
                "# TYPE facecodec_http_request_seconds_total counter",
            ]
            for (method, route), s in sorted(self._request_seconds.items()):
                lines.append(
                    "facecodec_http_request_seconds_total"
                    f"{_labels({'method': method, 'route': route})} {s:.6f}"
                )
            lines += [
                "# HELP facecodec_builds_total Finished model builds.",
                "# TYPE facecodec_builds_total counter",
            ]
            for state, n in sorted(self._builds.items()):
                lines.append(f"facecodec_builds_total{_labels({'state': state})} {n}")
            lines += [
                "# HELP facecodec_build_seconds_total Time spent building models.",
                "# TYPE facecodec_build_seconds_total counter",
                f"facecodec_build_seconds_total {self._build_seconds:.6f}",
                "# HELP facecodec_zenoh_queries_total Model queries answered over zenoh.",
                "# TYPE facecodec_zenoh_queries_total counter",
            ]
            for outcome, n in sorted(self._zenoh_queries.items()):
                lines.append(f"facecodec_zenoh_queries_total{_labels({'outcome': outcome})} {n}")
        for name, value in sorted(gauges.items()):
            lines += [f"# TYPE facecodec_{name} gauge", f"facecodec_{name} {value}"]
        return "\n".join(lines) + "\n"
