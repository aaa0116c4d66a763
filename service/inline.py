"""When a lone HTTP request is answered on the event loop itself, without the hop to a worker thread and back.

A ``/predict`` normally decodes in a worker thread (:meth:`service.predict.Predictor.answer_async`), so the
event loop stays free to accept and parse other requests while frames are decoded and the model runs. For one
robot asking at 4 Hz there is nothing else to do meanwhile, and the two thread hand-offs (waking an idle worker,
then the idle event loop) are what the request pays for: 0.3-0.7 ms per request for the small
model on a 2-vCPU VM (``bench/run.py http``, docs/benchmarks.md). :class:`InlineGate` lets such a request run
inline when all of these hold:

- the model is fast: its warm-up batch-1 run took at most ``Settings.inline_max_ms`` (the event loop is
  blocked for that long plus the decode; 0 turns inline answering off), so a ResNet-50 never runs inline;
- the request is small: a declared ``Content-Length`` of at most :data:`MAX_BODY_BYTES` (six camera-sized JPEGs,
  base64 included; a request of six 16-megapixel frames, allowed by the input limits, decodes in a thread);
- no other HTTP inference request is in flight, counted from each request's arrival at the route (its
  headers read: a request whose body is still arriving counts);
- none has overlapped another for :data:`COOLDOWN_S`: once traffic is concurrent, every request takes the
  thread path (decode overlapping inference, micro-batching) until it has been sequential for that long.

A request that passes yields once to the event loop before deciding (``Predictor.answer_async``), so that
requests arriving in the same burst reach the count first and send the whole burst to the threads.
Everything here runs on the event loop thread only: no locks.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

#: Seconds without overlapping requests before lone ones run inline again.
COOLDOWN_S = 1.0
#: Largest request body (bytes, as declared by Content-Length) that may be decoded on the event loop.
MAX_BODY_BYTES = 512 * 1024


class InlineGate:
    """In-flight count and overlap memory of one predictor's HTTP requests (event loop thread only)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.in_flight = 0
        self._overlap_at = -float("inf")  # time.monotonic() of the last request that found another in flight

    @contextmanager
    def track(self) -> Iterator[None]:
        """Counts the request in flight for the ``with`` block (the route's whole handling)."""
        self.enter()
        try:
            yield
        finally:
            self.leave()

    def enter(self) -> None:
        """A request arrived at the route."""
        self.in_flight += 1
        if self.in_flight > 1:
            self._overlap_at = time.monotonic()

    def leave(self) -> None:
        """A request that :meth:`enter`-ed is done (answered or failed)."""
        self.in_flight -= 1

    def allows(self, body_bytes: int | None) -> bool:
        """Whether the request now in flight, of ``body_bytes`` (None: not declared), alone, may run inline."""
        return (self.enabled and body_bytes is not None and body_bytes <= MAX_BODY_BYTES and self.in_flight == 1
                and time.monotonic() - self._overlap_at >= COOLDOWN_S)
