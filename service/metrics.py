"""The service's metrics, through the Prometheus client library.

One :class:`prometheus_client.CollectorRegistry` per app (no process-global state, so tests and
several apps in one process do not share counters). Every label value is from a bounded set: the
HTTP method is one of :data:`HTTP_METHODS` or ``other`` (2,000 made-up methods made 4,000 series
before), the route is the matched route's template or ``unmatched``, the status a number; server
errors (500) are counted too, also when the handler raised. ``GET /metrics`` needs a key of its
own (``--metrics-key-file``) or, without one, the admin key.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

__all__ = ["CONTENT_TYPE", "HTTP_METHODS", "Metrics"]

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
HTTP_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})


class _Gauges(Collector):
    """Current values read when scraped (table rows, queue length)."""

    def __init__(self) -> None:
        self.source: Callable[[], Mapping[str, float]] | None = None

    def collect(self) -> Iterator[GaugeMetricFamily]:
        if self.source is None:
            return
        for name, value in sorted(self.source().items()):
            yield GaugeMetricFamily(f"facecodec_{name}", f"Current {name.replace('_', ' ')}.", value=value)


class Metrics:
    """HTTP requests (by method, route template and status) and their durations, finished builds
    by state and their durations, zenoh model queries by outcome, and scraped gauges."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self._requests = Counter(
            "facecodec_http_requests",
            "HTTP requests.",
            ["method", "route", "status"],
            registry=self.registry,
        )
        self._request_seconds = Histogram(
            "facecodec_http_request_seconds",
            "Time spent answering HTTP requests.",
            ["method", "route"],
            buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0),
            registry=self.registry,
        )
        self._builds = Counter(
            "facecodec_builds", "Finished model builds.", ["state"], registry=self.registry
        )
        self._build_seconds = Histogram(
            "facecodec_build_seconds",
            "Time spent building models.",
            buckets=(1, 2, 5, 10, 20, 60, 120, 300),
            registry=self.registry,
        )
        self._zenoh_queries = Counter(
            "facecodec_zenoh_queries",
            "Model queries answered over zenoh.",
            ["outcome"],
            registry=self.registry,
        )
        self._gauges = _Gauges()
        self.registry.register(self._gauges)

    def set_gauges(self, source: Callable[[], Mapping[str, float]]) -> None:
        """Where the scraped gauges come from (called at each scrape)."""
        self._gauges.source = source

    def request(self, method: str, route: str, status: int, seconds: float) -> None:
        method = method if method in HTTP_METHODS else "other"
        self._requests.labels(method=method, route=route, status=str(int(status))).inc()
        self._request_seconds.labels(method=method, route=route).observe(seconds)

    def build(self, state: str, seconds: float) -> None:
        self._builds.labels(state=state).inc()
        self._build_seconds.observe(seconds)

    def zenoh_query(self, outcome: str) -> None:
        self._zenoh_queries.labels(outcome=outcome).inc()

    def render(self) -> bytes:
        """The exposition (Prometheus text format 0.0.4)."""
        return generate_latest(self.registry)
