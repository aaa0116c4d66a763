"""One robot's stream state (:mod:`service.stream`): its 4 Hz sampling clock and its window of slot embeddings."""

from __future__ import annotations

import math
from collections import deque

import numpy as np

#: Fraction of a slot by which a frame may come early and still open the slot (jitter tolerance).
EARLY = 0.15
#: Time bases a robot's frames can carry.
ARRIVAL = "arrival"
HEADER = "header"


class RobotWindow:
    """One robot's sampling clock and its window of the last τP slot embeddings."""

    def __init__(self, n_frames: int, dt: float) -> None:
        self.n_frames = n_frames
        self.dt = dt
        self.embeddings: deque[np.ndarray] = deque(maxlen=n_frames)  # each (E,)
        self.t0: float | None = None
        self.timebase: str | None = None
        self.last_slot = -1
        self.pending_slot = -1  # highest slot already claimed by a frame in flight (dedupe before decode)
        self.held = 0
        self.last_arrival: float | None = None
        self.goal: np.ndarray | None = None
        self.velocity: np.ndarray | None = None  # (τP, 2), sent with the goal to a model that takes it
        self.stale = False
        self.warned_no_goal = False
        self.waiting = False  # the newest slot went unanswered for want of a goal: the first goal answers it
        self.last_stamp = 0.0  # the newest taken frame's stamp (a goal's late answer carries it)
        self.generation = 0  # bumped by every reset: frames claimed before it are not pushed after it

    def reset(self) -> None:
        """Forget the history (the goal holds)."""
        self.generation += 1
        self.embeddings.clear()
        self.t0 = None
        self.timebase = None
        self.last_slot = -1
        self.pending_slot = -1
        self.held = 0
        self.waiting = False

    @property
    def full(self) -> bool:
        """True once τP slots are in the window."""
        return len(self.embeddings) == self.n_frames

    def claim(self, t: float, timebase: str) -> int | None:
        """Slot for a frame at time ``t``, or None when its slot is already taken (drop it)."""
        if self.t0 is None or timebase != self.timebase:
            self.reset()
            self.t0, self.timebase = t, timebase
            self.pending_slot = 0
            return 0
        slot = math.floor((t - self.t0) / self.dt + EARLY)
        newest = max(self.last_slot, self.pending_slot)
        if slot <= newest:
            if slot < newest - self.n_frames:  # the clock went backwards (a replayed bag, a restarted sim)
                self.reset()
                self.t0, self.timebase = t, timebase
                self.pending_slot = 0
                return 0
            return None
        self.pending_slot = slot
        return slot

    def push(self, slot: int, embedding: np.ndarray) -> None:
        """Add the embedding of ``slot``; missed slots since the last one hold the previous embedding."""
        gap = slot - self.last_slot - 1
        if self.last_slot >= 0 and gap >= self.n_frames:
            self.embeddings.clear()  # nothing of the old window is recent enough to hold
        elif self.last_slot >= 0 and gap > 0 and self.embeddings:
            for _ in range(gap):
                self.embeddings.append(self.embeddings[-1])
            self.held += gap
        self.embeddings.append(embedding)
        self.last_slot = slot

    def window(self) -> np.ndarray:
        """(τP, E) embeddings, oldest first."""
        return np.stack(list(self.embeddings))
