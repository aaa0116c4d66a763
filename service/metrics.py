"""Prometheus metrics of one service instance (its own registry, so several apps can share a process).

Names follow Prometheus practice: ``vanp_`` prefix, base units (seconds), ``_total`` counters,
low-cardinality labels only (route templates and status codes, never request ids).
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

LATENCY_BUCKETS = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128)


class ServiceMetrics:
    """Request counts by status, latency histograms, batch sizes, model load time and readiness."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "vanp_http_requests", "HTTP requests by route and status code", ["route", "method", "status"], registry=r
        )
        self.latency = Histogram(
            "vanp_http_request_duration_seconds", "HTTP request latency by route", ["route"],
            buckets=LATENCY_BUCKETS, registry=r,
        )
        self.inference = Histogram(
            "vanp_inference_duration_seconds", "onnxruntime run time per batch", buckets=LATENCY_BUCKETS, registry=r
        )
        self.queue_wait = Histogram(
            "vanp_queue_wait_seconds", "time a request waited for its batch to start", buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.batch_size = Histogram("vanp_batch_size", "requests per inference batch", buckets=BATCH_BUCKETS, registry=r)
        self.queue_depth = Gauge("vanp_queue_depth", "requests waiting for inference", registry=r)
        self.predict_path = Counter("vanp_http_predict_path", "HTTP /predict requests by where they were decoded "
                                    "(inline: on the event loop, service/inline.py; thread: a worker thread)", ["path"],
                                    registry=r)
        self.input_errors = Counter("vanp_input_errors", "requests refused for bad input, by field", ["field"],
                                    registry=r)
        self.model_load = Gauge("vanp_model_load_seconds", "seconds to load the model (sessions + contract)",
                                registry=r)
        self.model_warmup = Gauge("vanp_model_warmup_seconds", "seconds of the warm-up run", registry=r)
        self.max_batch = Gauge("vanp_max_batch", "largest micro-batch in use (after autotuning)", registry=r)
        self.ready = Gauge("vanp_model_ready", "1 when the model is loaded and warmed up", registry=r)
        self.model = Info("vanp_model", "the served model", registry=r)
        self.reloads = Counter("vanp_model_reloads", "hot reloads by result (ok: swapped; failed: the old model "
                               "kept serving)", ["result"], registry=r)

    def observe_request(self, route: str, method: str, status: int, seconds: float) -> None:
        """Count one finished HTTP request."""
        self.requests.labels(route=route, method=method, status=str(status)).inc()
        self.latency.labels(route=route).observe(seconds)

    def render(self) -> bytes:
        """The Prometheus text exposition."""
        return generate_latest(self.registry)
