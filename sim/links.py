"""A command link with seeded, whole-tick lateness (a fidelity profile's `timing` component).

`LateLink.push(key, due_tick, payload)` takes a command that would apply at `due_tick` (its lockstep delay
already counted); with probability `late_probability` it is late by 1..`max_extra_ticks` more ticks
(uniform), drawn per command from the link's own Generator. `pop(tick)` gives the newest command due by
`tick` that is newer (by key) than the last one given, or None; older ones it overtook are dropped
(counted), as a real link's receiver drops a command that arrives after a newer one. Deterministic for a
seed: the draws follow the sequence of pushes, which lockstep fixes. The uniforms are drawn UNIFORM_BLOCK at
a time (one Generator call: the same values, in order); a late command's lateness is drawn after its own
uniform, from the Generator put back to just after it, so the stream is the one a draw per push makes.
"""

from __future__ import annotations

import numpy as np

from sim.errors import SimError

UNIFORM_BLOCK = 256  # pushes' uniforms drawn at once


def _key(item: tuple[int, int, object]) -> int:
    return item[1]


class LateLink:
    """Whole-tick lateness of one link (see the module docstring)."""

    def __init__(self, late_probability: float, max_extra_ticks: int, rng: np.random.Generator) -> None:
        if not 0.0 <= late_probability <= 1.0 or max_extra_ticks < 1:
            raise SimError(
                f"late_probability must be in [0, 1] and max_extra_ticks >= 1, got {late_probability}, "
                f"{max_extra_ticks}"
            )
        self.late_probability, self.max_extra_ticks, self._rng = late_probability, int(max_extra_ticks), rng
        self._queue: list[tuple[int, int, object]] = []  # (release tick, key, payload)
        self._last_key: int | None = None
        self.late = 0  # commands delayed beyond their lockstep tick
        self.dropped = 0  # commands overtaken by a newer one
        self._uniforms: list[float] = []  # the block's uniforms, the next at _next; the Generator's state
        self._next = UNIFORM_BLOCK  # before the block in _block_state (None: no block drawn)
        self._block_state: dict | None = None

    def push(self, key: int, due_tick: int, payload: object) -> int:
        """Queue a command (key: the tick it answers); returns the tick it is released at."""
        i = self._next
        if i == UNIFORM_BLOCK:
            self._block_state = self._rng.bit_generator.state
            self._uniforms = self._rng.random(UNIFORM_BLOCK).tolist()  # as UNIFORM_BLOCK calls of random()
            i = 0
        self._next = i + 1
        release = due_tick
        if self._uniforms[i] < self.late_probability:
            self._rng.bit_generator.state = self._block_state  # to just after this command's uniform
            self._rng.random(i + 1)
            release += 1 + int(self._rng.integers(self.max_extra_ticks))
            self._next, self._block_state = UNIFORM_BLOCK, None  # the next push draws a block from here
            self.late += 1
        self._queue.append((release, key, payload))
        return release

    def _rng_state(self) -> dict:
        """The Generator's state as if each push had drawn its own uniform (the block's taken)."""
        if self._block_state is None:
            return self._rng.bit_generator.state
        rng = np.random.Generator(type(self._rng.bit_generator)())
        rng.bit_generator.state = self._block_state
        rng.random(self._next)
        return rng.bit_generator.state

    def pop(self, tick: int) -> object | None:
        """The newest command released by `tick` (None: none new)."""
        queue = self._queue
        if not queue:
            return None
        if len(queue) == 1:  # the usual case (a command each tick, popped each tick): no lists built
            if queue[0][0] > tick:
                return None
            _, key, payload = queue.pop()
        else:
            due = [item for item in queue if item[0] <= tick]
            if not due:
                return None
            self._queue = [item for item in queue if item[0] > tick]
            _, key, payload = max(due, key=_key)
            self.dropped += len(due) - 1
        if self._last_key is not None and key <= self._last_key:
            self.dropped += 1
            return None
        self._last_key = key
        return payload

    def state(self) -> dict:
        """What decides the releases to come (for checkpoints): the queue, the last key, the counters and
        the Generator's state."""
        return {
            "queue": [(int(r), int(k), list(p) if p is not None else None) for r, k, p in self._queue],
            "last_key": self._last_key,
            "late": self.late,
            "dropped": self.dropped,
            "rng": self._rng_state(),
        }

    def set_state(self, state: dict) -> None:
        self._queue = [(int(r), int(k), p) for r, k, p in state["queue"]]
        self._last_key = state["last_key"]
        self.late, self.dropped = int(state["late"]), int(state["dropped"])
        self._rng.bit_generator.state = state["rng"]
        self._next, self._block_state = UNIFORM_BLOCK, None
