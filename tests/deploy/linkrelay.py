"""A user-space link with delay and loss, for kernels without `tc netem` (sch_netem not built).

    python -m tests.deploy.linkrelay TAP_A TAP_B [--seed N]

Creates two TAP devices (held open by this process: they vanish with it), prints `linkrelay: ready`, then
forwards every Ethernet frame from one to the other, each direction delayed and dropped at random as
set on stdin, one command a line:

    set DELAY_MS LOSS     e.g. `set 5 0.2`: 5 ms one way, 20 % of frames dropped, in each direction
    cut                   drop everything (a silent blackhole, like a pulled cable behind a switch)
    clear                 no delay, no loss
    stats                 print a JSON line: frames forwarded and dropped per direction
    quit

The caller moves the devices into network namespaces (`ip link set TAP netns NS`); the file descriptors
keep working there. Randomness is seeded (--seed), so a run drops the same frames given the same traffic.
"""

from __future__ import annotations

import argparse
import fcntl
import heapq
import json
import os
import random
import select
import struct
import sys
import time

TUNSETIFF = 0x400454CA
IFF_TAP = 0x0002
IFF_NO_PI = 0x1000
MAX_FRAME = 65536


def open_tap(name: str) -> int:
    """A TAP device `name` (created, non-persistent) and its file descriptor, non-blocking."""
    if len(name) > 15:
        raise ValueError(f"interface name {name!r} longer than 15 characters")
    fd = os.open("/dev/net/tun", os.O_RDWR | os.O_NONBLOCK)
    fcntl.ioctl(fd, TUNSETIFF, struct.pack("16sH", name.encode(), IFF_TAP | IFF_NO_PI))
    return fd


class Relay:
    def __init__(self, fd_a: int, fd_b: int, rng: random.Random) -> None:
        self.fds = (fd_a, fd_b)
        self.rng = rng
        self.delay_s = 0.0
        self.loss = 0.0
        self.cut = False
        self.stats = {"a_to_b": [0, 0], "b_to_a": [0, 0]}  # [forwarded, dropped]
        self._queue: list[tuple[float, int, int, bytes]] = []
        self._n = 0

    def command(self, line: str) -> str | None:
        parts = line.split()
        if not parts:
            return "ok"
        if parts[0] == "set" and len(parts) == 3:
            self.delay_s, self.loss, self.cut = float(parts[1]) / 1000.0, float(parts[2]), False
        elif parts[0] == "cut":
            self.cut = True
        elif parts[0] == "clear":
            self.delay_s, self.loss, self.cut = 0.0, 0.0, False
        elif parts[0] == "stats":
            return json.dumps(self.stats)
        elif parts[0] == "quit":
            return None
        else:
            return (
                f"error: unknown command {line.strip()!r}; valid: set DELAY_MS LOSS, cut, clear, stats, quit"
            )
        return "ok"

    def on_frame(self, src: int, frame: bytes, now: float) -> None:
        direction = "a_to_b" if src == 0 else "b_to_a"
        if self.cut or (self.loss > 0 and self.rng.random() < self.loss):
            self.stats[direction][1] += 1
            return
        self.stats[direction][0] += 1
        self._n += 1
        heapq.heappush(self._queue, (now + self.delay_s, self._n, 1 - src, frame))

    def flush(self, now: float) -> float | None:
        """Write the frames that are due; the time to the next one (None: queue empty)."""
        while self._queue and self._queue[0][0] <= now:
            _, _, dst, frame = heapq.heappop(self._queue)
            try:
                os.write(self.fds[dst], frame)
            except (BlockingIOError, OSError):
                pass  # a full device queue drops, as a real link would
        return (self._queue[0][0] - now) if self._queue else None

    def run(self, control: int) -> None:
        buf = b""
        while True:
            timeout = self.flush(time.monotonic())
            readable, _, _ = select.select([*self.fds, control], [], [], timeout)
            now = time.monotonic()
            for i, fd in enumerate(self.fds):
                if fd in readable:
                    while True:
                        try:
                            frame = os.read(fd, MAX_FRAME)
                        except BlockingIOError:
                            break
                        except OSError:
                            break
                        self.on_frame(i, frame, now)
            if control in readable:
                chunk = os.read(control, 4096)
                if not chunk:
                    return
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    reply = self.command(line.decode())
                    if reply is None:
                        return
                    print(reply, flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.deploy.linkrelay")
    parser.add_argument("tap_a")
    parser.add_argument("tap_b")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    fd_a, fd_b = open_tap(args.tap_a), open_tap(args.tap_b)
    print("linkrelay: ready", flush=True)
    Relay(fd_a, fd_b, random.Random(args.seed)).run(sys.stdin.fileno())
    return 0


if __name__ == "__main__":
    sys.exit(main())
