"""Run the independent cells of a sweep on Ray, or one after another, with retries and progress lines.

A cell is one unit of work named by a key (for Table 3: train one (algorithm, scenario, seed) run and
evaluate it, `flightgnn.table3.run_cell`). `run_cells(cells, work, ...)` calls `work(cell, report)` once
per cell and returns an `Outcome` per key; `work` reports its progress through `report(kind, message,
**data)` and returns a result (a dict; its "summary" goes into the cell's end line).

Two executors, the same contract:
- `ray=None`: in this process, one cell after another; a cell that raises is a failed outcome and the
  next cell runs.
- `ray="local"` (a Ray started here on 127.0.0.1 with `local_cpus` CPUs, or the cores Ray finds it may
  use; a small object store, no dashboard) or `ray=ADDRESS` (an existing cluster: "auto", "HOST:PORT"):
  each cell is a Ray task that asks for `cpus_per_cell` CPUs, so Ray never runs more cells on a node than
  it has cores, with the thread environment to match (`thread_env`; torch's own thread count is the work's
  to set). A Ray that this process has already started or joined is used as it is.

Fault tolerance. A task whose worker process dies (killed, out of memory, its node lost) is retried by
Ray up to `retries` times; the work is written to resume — a Table 3 cell continues from its own last
checkpoint (the trainers' exact `--resume`). An exception raised by the work itself is not retried: it
fails for good, and its outcome holds the error and traceback. Cells are independent: one failing or
being retried never stops the others.

Progress. Every event (a cell's start, checkpoints and end, or its failure) is an `Event` handed to
`on_event` in this process as it happens; `progress_line` formats it as one line. Start events are
numbered: attempt 2 is the first retry. On Ray the events travel through `_Reports`, an actor that holds no
CPU; a cell hands them over without waiting, because a task blocked in `ray.get` gives its CPUs back to
Ray, which would start another cell on them (measured: two 2-CPU cells at once on a 2-CPU node).
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import sys
import threading
import time
import traceback
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

Report = Callable[..., None]  # report(kind, message, **data)
Work = Callable[[Any, Report], Any]  # work(cell, report) -> result

LOCAL_OBJECT_STORE_BYTES = 100 * 1024**2  # the cells pass small results only (~100 kB of episode arrays)
_POLL_S = 0.1  # how often the driver collects events and finished cells
_ANSI = re.compile(r"\x1b\[[0-9;]*m")  # Ray colours its remote tracebacks
INTERRUPTED = "stopped (Ctrl-C or SIGTERM) before it finished; run the sweep again to resume it"
NOT_STARTED = "the sweep was stopped before this cell started; run the sweep again to run it"


@dataclass(frozen=True)
class Event:
    """Something that happened to one cell: kind "start" | "checkpoint" | "evaluate" | "end" | "failed"
    (or any other the work reports); attempt counts the cell's starts (2 = first retry)."""

    cell: str
    kind: str
    message: str = ""
    time: float = 0.0  # unix time, s
    pid: int = 0
    host: str = ""
    attempt: int = 0
    data: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Outcome:
    """How a cell ended: status "done" (with the work's result), "failed" (with the reason and detail) or
    "interrupted" (the sweep was stopped with Ctrl-C or SIGTERM; the cell resumes when it runs again)."""

    status: str
    result: Any = None
    reason: str = ""
    detail: str = ""  # traceback of a failure
    attempts: int = 0


def progress_line(event: Event) -> str:
    """One line: "2026-12-16 14:02:11 RMAPPO/hard/1M/seed0 start (attempt 2, pid 1234 on node3): ..."."""
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(event.time or time.time()))
    where = []
    if event.kind == "start" and event.attempt:
        where.append(f"attempt {event.attempt}")
    if event.pid:
        where.append(f"pid {event.pid} on {event.host}" if event.host else f"pid {event.pid}")
    at = f" ({', '.join(where)})" if where else ""
    return f"{when} {event.cell} {event.kind}{at}" + (f": {event.message}" if event.message else "")


def thread_env(cpus: int) -> dict[str, str]:
    """Environment for a worker that owns `cpus` cores: OpenMP/MKL pools of that size, OpenMP threads that
    sleep instead of spinning when they wait (as `flightgnn` sets; spinning starves a shared node)."""
    return {"OMP_NUM_THREADS": str(cpus), "MKL_NUM_THREADS": str(cpus), "OMP_WAIT_POLICY": "PASSIVE"}


def run_cells(cells: Mapping[str, Any], work: Work, *, ray: str | None = None, cpus_per_cell: int = 2,
              retries: int = 3, local_cpus: int | None = None, time_limit_s: float | None = None,
              on_event: Callable[[Event], None] = lambda e: print(progress_line(e), flush=True),
              on_outcome: Callable[[str, Outcome], None] = lambda key, outcome: None) -> dict[str, Outcome]:
    """Run `work(cell, report)` for every cell (keys name them); returns {key: Outcome}.

    ray: None (in this process, in order), "local" or a cluster address (see the module docstring).
    retries: Ray retries of a cell whose worker died. time_limit_s: cells still running after this many
    seconds are cancelled and fail with that reason (Ray only; None: no limit). on_outcome(key, outcome)
    is called as each cell ends, before its end event (to keep its result even if this process dies later).
    """
    if cpus_per_cell < 1:
        raise ValueError(f"cpus_per_cell must be >= 1, got {cpus_per_cell}")
    if retries < 0:
        raise ValueError(f"retries must be >= 0, got {retries}")
    if not cells:
        return {}
    if ray is None:
        return _run_here(cells, work, on_event, on_outcome)
    return _run_on_ray(cells, work, ray, cpus_per_cell, retries, local_cpus, time_limit_s, on_event, on_outcome)


class Stop:
    """Whether a stop signal came while `stopped_as_by_ctrl_c` was in force."""

    signalled: bool = False


def _handlers() -> dict:
    return {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}


def _restore(handlers: dict) -> None:
    for sig, handler in handlers.items():
        signal.signal(sig, handler if handler is not None else signal.SIG_DFL)


@contextlib.contextmanager
def stopped_as_by_ctrl_c():
    """SIGTERM (`kill`, a cluster's scheduler) stops the sweep as Ctrl-C does: the running cells are marked
    interrupted, their checkpoints kept, and the caller writes what finished. The first signal raises
    KeyboardInterrupt and sets `Stop.signalled` (so that an interrupt the work turned into another error,
    or swallowed, still stops the sweep); the ones after it are ignored until the stop is recorded. A
    SIGINT the starting shell set to be ignored (a background job's) stays ignored. (Ray's driver installs a
    SIGTERM handler of its own that exits at once, so on Ray this is entered after `ray.init`.)"""
    stop = Stop()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    before = {sig: h for sig, h in _handlers().items() if not (sig == signal.SIGINT and h is signal.SIG_IGN)}

    def handler(signum, frame):
        stop.signalled = True
        for sig in before:
            signal.signal(sig, signal.SIG_IGN)
        raise KeyboardInterrupt

    for sig in before:
        signal.signal(sig, handler)
    try:
        yield stop
    finally:
        _restore(before)


# ---------------------------------------------------------------------------------------------- in process
def _run_here(cells: Mapping[str, Any], work: Work, on_event: Callable[[Event], None],
              on_outcome: Callable[[str, Outcome], None]) -> dict[str, Outcome]:
    pid, host = os.getpid(), socket.gethostname()
    outcomes = {}

    def interrupted(key: str, attempt: int) -> None:
        for rest in list(cells)[len(outcomes):]:
            tries = attempt if rest == key else 0
            outcomes[rest] = o = Outcome("interrupted", reason=INTERRUPTED if tries else NOT_STARTED, attempts=tries)
            on_outcome(rest, o)
            on_event(Event(rest, "interrupted", o.reason, time.time()))

    with stopped_as_by_ctrl_c() as stop:
        for key, cell in cells.items():
            attempt = 0

            def report(kind: str, message: str = "", **data) -> None:
                nonlocal attempt
                attempt += kind == "start"
                on_event(Event(key, kind, message, time.time(), pid, host, attempt, data))

            try:
                try:
                    result = work(cell, report)
                except Exception:
                    if stop.signalled:  # e.g. `import mujoco` interrupted, raised as an ImportError
                        raise KeyboardInterrupt from None
                    raise
            except KeyboardInterrupt:
                interrupted(key, attempt)
                break
            except Exception as exc:  # a failed cell is reported; the others still run
                outcomes[key] = Outcome("failed", reason=_one_line(exc), detail=traceback.format_exc(),
                                        attempts=max(attempt, 1))
                on_outcome(key, outcomes[key])
                on_event(Event(key, "failed", outcomes[key].reason, time.time(), attempt=attempt))
                continue
            outcomes[key] = Outcome("done", result, attempts=max(attempt, 1))
            on_outcome(key, outcomes[key])
            on_event(Event(key, "end", _summary(result), time.time(), attempt=attempt))
            if stop.signalled:  # an interrupt the work swallowed: the cells after it do not start
                interrupted(key, 0)
                break
    return outcomes


# ---------------------------------------------------------------------------------------------- on Ray
class _Reports:
    """The events of every cell, in the order each cell sent them (a synchronous actor runs one caller's calls
    in order); the driver takes them as they come."""

    def __init__(self) -> None:
        self.events: list[Event] = []

    def put(self, event: Event) -> None:
        self.events.append(event)

    def take(self) -> list[Event]:
        events, self.events = self.events, []
        return events


def _ray_task(work: Work, key: str, cell: Any, reports) -> Any:
    """What runs in a Ray worker: the work, with its reports sent to the driver through `reports`."""
    import ray

    pid, host = os.getpid(), socket.gethostname()
    last = []  # the latest report's ref: waited for once, at the end, so every report is in before the end

    def report(kind: str, message: str = "", **data) -> None:
        last[:] = [reports.put.remote(Event(key, kind, message, time.time(), pid, host, 0, data))]

    try:
        return work(cell, report)
    finally:
        if last:
            ray.get(last[0])


def connect_ray(ray_address: str, local_cpus: int | None = None) -> bool:
    """Start a local Ray ("local") or join a cluster (an address); True when this call did (and the caller
    shuts it down), False when this process already had one. The local Ray listens on 127.0.0.1 only."""
    if ray_address == "local" and "ray" not in sys.modules:
        # set before Ray is imported: on Linux Ray otherwise binds a local instance to the outward address;
        # and a throwaway local instance reports no usage statistics
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    if ray.is_initialized():
        return False
    if ray_address == "local":
        ray.init(address="local", num_cpus=local_cpus, include_dashboard=False,  # None: Ray counts the cores it may use
                 object_store_memory=LOCAL_OBJECT_STORE_BYTES, log_to_driver=False)
    else:
        ray.init(address=ray_address, log_to_driver=False)
    return True


def _run_on_ray(cells: Mapping[str, Any], work: Work, ray_address: str, cpus_per_cell: int, retries: int,
                local_cpus: int | None, time_limit_s: float | None, on_event: Callable[[Event], None],
                on_outcome: Callable[[str, Outcome], None]) -> dict[str, Outcome]:
    import ray

    before = _handlers()
    started = connect_ray(ray_address, local_cpus)
    reports = None
    try:
        cpus = ray.cluster_resources().get("CPU", 0)
        if cpus < cpus_per_cell:  # the tasks would wait forever
            raise ValueError(f"cpus_per_cell={cpus_per_cell}, but the Ray cluster has {cpus:g} CPUs")
        reports = ray.remote(_Reports).options(num_cpus=0).remote()
        task = ray.remote(_ray_task).options(num_cpus=cpus_per_cell, max_retries=retries, retry_exceptions=False,
                                             runtime_env={"env_vars": thread_env(cpus_per_cell)})
        pending = {task.remote(work, key, cell, reports): key for key, cell in cells.items()}
        attempts: dict[str, int] = defaultdict(int)
        outcomes: dict[str, Outcome] = {}
        deadline = None if time_limit_s is None else time.monotonic() + time_limit_s

        def drain() -> None:
            for ev in ray.get(reports.take.remote()):
                if ev.cell in outcomes:  # a cancelled cell's last reports: its end has been said
                    continue
                attempts[ev.cell] += ev.kind == "start"
                on_event(Event(ev.cell, ev.kind, ev.message, ev.time, ev.pid, ev.host, attempts[ev.cell], ev.data))

        def stop(status: str, reason: str) -> None:
            drain()
            for ref, key in pending.items():
                ray.cancel(ref, force=True)
                outcomes[key] = o = Outcome(status, reason=reason if attempts[key] else NOT_STARTED,
                                            attempts=attempts[key])
                on_outcome(key, o)
                on_event(Event(key, status, o.reason, time.time(), attempt=attempts[key]))
            pending.clear()

        with stopped_as_by_ctrl_c():
            try:
                while pending:
                    ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=_POLL_S, fetch_local=False)
                    drain()  # a task's reports are in before it returns: they come before its end
                    for ref in ready:
                        key = pending.pop(ref)
                        outcomes[key] = o = _collect(ray, ref, attempts[key], retries)
                        on_outcome(key, o)
                        on_event(Event(key, "end" if o.status == "done" else "failed",
                                       _summary(o.result) if o.status == "done" else o.reason, time.time(),
                                       attempt=attempts[key]))
                    if deadline is not None and time.monotonic() > deadline:
                        stop("failed", f"time limit of {time_limit_s:g} s reached (run the sweep again to resume it)")
                drain()
            except KeyboardInterrupt:
                stop("interrupted", INTERRUPTED)
        return outcomes
    finally:
        if reports is not None:
            ray.kill(reports)
        if started:
            ray.shutdown()
        _restore(before)  # Ray's own handlers out


def _collect(ray, ref, attempts: int, retries: int) -> Outcome:
    """The outcome of a finished task: its result, the work's own error, or the loss of its worker."""
    try:
        return Outcome("done", ray.get(ref), attempts=attempts)
    except ray.exceptions.RayTaskError as exc:  # the work raised: not retried
        cause = exc.cause if isinstance(exc.cause, BaseException) else exc
        remote_traceback = _ANSI.sub("", getattr(exc, "traceback_str", str(exc)))
        return Outcome("failed", reason=_one_line(cause), detail=remote_traceback, attempts=attempts)
    except ray.exceptions.RayError as exc:  # its worker or node died on every try
        return Outcome("failed", reason=f"worker lost on each of {retries + 1} tries ({type(exc).__name__}: "
                                        f"{_first_line(str(exc))})", detail=str(exc), attempts=attempts)


def _summary(result: Any) -> str:
    return str(result.get("summary", "")) if isinstance(result, Mapping) else ""


def _first_line(text: str) -> str:
    return next((line.strip() for line in text.splitlines() if line.strip()), "")


def _one_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {_first_line(str(exc))}"
