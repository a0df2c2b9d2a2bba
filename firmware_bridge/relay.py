"""A lossy UDP relay for fault injection between the bridge and its autopilots (tests, bring-up drills).

`LossyRelay([server_addr, ...])` opens one local port per server (an autopilot's UDP port); a client (the
bridge, `udpout:127.0.0.1:<relay port>`) talks through it. Each datagram, in either direction, is dropped
with probability `loss`, delayed by `delay_s` while a delay burst is on (order is kept), or dropped during
a blackout of that pair. `inject_garbage` sends random bytes to either side. Optionally every forwarded
datagram is recorded (direction, bytes) so a test can decode what the bridge really sent. Times are seconds
of `clock`: wall seconds by default, vehicle seconds on the `timebase.PacedClock` of a flight in this
process (then the relay is one of the loops that clock waits for). One thread, `start()`/`stop()` or a
`with` block.
"""

from __future__ import annotations

import heapq
import itertools
import socket
import threading
from dataclasses import dataclass

import numpy as np

from firmware_bridge.timebase import ScaledClock

TO_SERVER, TO_CLIENT = "to_server", "to_client"
_POLL_S = 0.05  # seconds (of the clock) between two looks at stop()


@dataclass
class _Pair:
    server_addr: tuple[str, int]
    listen: socket.socket  # the client talks to this one
    upstream: socket.socket  # we talk to the server from this one
    client_addr: tuple[str, int] | None = None
    blackout_until: float = 0.0


class LossyRelay:
    def __init__(self, server_addrs: list[tuple[str, int]], *, loss: float = 0.0, seed: int = 0,
                 record: bool = False, host: str = "127.0.0.1", clock: ScaledClock | None = None):
        if not 0.0 <= loss < 1.0:
            raise ValueError(f"loss must be in [0, 1), got {loss}")
        self.loss = loss
        self.clock = clock or ScaledClock()
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self.pairs: list[_Pair] = []
        for addr in server_addrs:
            listen = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            listen.bind((host, 0))
            upstream = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            upstream.bind((host, 0))
            for s in (listen, upstream):
                s.setblocking(False)
            self.pairs.append(_Pair(tuple(addr), listen, upstream))
        self._delay_s = 0.0
        self._delay_until = 0.0
        self._queue: list = []  # (due, seq, socket, data, addr)
        self._seq = itertools.count()
        self._last_due = 0.0
        self.record = record
        self.recorded: list[tuple[int, str, bytes]] = []  # (pair index, direction, datagram)
        self.counts = {"forwarded": 0, "dropped": 0, "delayed": 0, "blacked_out": 0, "garbage": 0}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def ports(self) -> list[int]:
        """The relay port of each server, for the client's connection strings."""
        return [p.listen.getsockname()[1] for p in self.pairs]

    # ------------------------------------------------------------------ faults
    def delay_burst(self, delay_s: float, duration_s: float) -> None:
        """Delay every datagram by `delay_s` for the next `duration_s` seconds."""
        with self._lock:
            self._delay_s, self._delay_until = delay_s, self.clock.now() + duration_s

    def blackout(self, index: int, duration_s: float) -> None:
        """Drop everything of pair `index`, both ways, for `duration_s` seconds."""
        with self._lock:
            self.pairs[index].blackout_until = self.clock.now() + duration_s

    def inject_garbage(self, index: int, direction: str, size: int = 64) -> None:
        """Random bytes to the server (direction TO_SERVER) or to the client (TO_CLIENT) of pair `index`.

        Half of the payloads start with a MAVLink 2 magic byte, so they look like a packet header."""
        pair = self.pairs[index]
        with self._lock:
            data = bytearray(self._rng.integers(0, 256, size=size, dtype=np.uint8).tobytes())
            if self._rng.random() < 0.5:
                data[0] = 0xFD
        if direction == TO_SERVER:
            pair.upstream.sendto(bytes(data), pair.server_addr)
        elif pair.client_addr is not None:
            pair.listen.sendto(bytes(data), pair.client_addr)
        self.counts["garbage"] += 1

    # ------------------------------------------------------------------ loop
    def start(self) -> "LossyRelay":
        self._thread = threading.Thread(target=self._run, name="lossy-relay", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for p in self.pairs:
            p.listen.close()
            p.upstream.close()

    def __enter__(self) -> "LossyRelay":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        sockets = {}
        for i, p in enumerate(self.pairs):
            sockets[p.listen] = (i, TO_SERVER)
            sockets[p.upstream] = (i, TO_CLIENT)
        with self.clock.loop(list(sockets)) as loop:
            while not self._stop.is_set():
                until = self.clock.now() + _POLL_S
                if self._queue:
                    until = min(until, self._queue[0][0])
                try:
                    readable = loop.wait(until)
                except (OSError, ValueError):
                    return
                for sock in readable:
                    i, direction = sockets[sock]
                    self._receive(sock, i, direction)
                self._flush(self.clock.now())

    def _receive(self, sock: socket.socket, i: int, direction: str) -> None:
        pair = self.pairs[i]
        while True:
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, OSError):
                return
            now = self.clock.now()
            if direction == TO_SERVER:
                pair.client_addr = addr
                out, dest = pair.upstream, pair.server_addr
            else:
                if addr != pair.server_addr or pair.client_addr is None:
                    continue
                out, dest = pair.listen, pair.client_addr
            with self._lock:
                if now < pair.blackout_until:
                    self.counts["blacked_out"] += 1
                    continue
                if self._rng.random() < self.loss:
                    self.counts["dropped"] += 1
                    continue
                delay = self._delay_s if now < self._delay_until else 0.0
            if self.record:
                self.recorded.append((i, direction, data))
            if delay > 0 or self._queue:
                self.counts["delayed"] += delay > 0
                # a datagram never overtakes one queued before it
                due = max(now + delay, self._last_due)
                self._last_due = due
                heapq.heappush(self._queue, (due, next(self._seq), out, data, dest))
            else:
                self._send(out, data, dest)

    def _flush(self, now: float) -> None:
        while self._queue and self._queue[0][0] <= now:
            _, _, out, data, dest = heapq.heappop(self._queue)
            self._send(out, data, dest)

    def _send(self, out: socket.socket, data: bytes, dest) -> None:
        try:
            out.sendto(data, dest)
            self.counts["forwarded"] += 1
        except OSError:
            pass
