"""The runs of a campaign as tasks on dask.distributed; each finished run handed to a callback at once.

By default a ``LocalCluster`` of ``workers`` single-threaded worker processes, scheduler and workers bound to
127.0.0.1 only, no dashboard; ``scheduler`` (``tcp://HOST:PORT``) uses an existing cluster instead, whose
workers must be able to import this package. A run whose task raises, or whose worker dies, is submitted once
more (``MAX_ATTEMPTS`` = 2 in all) and then reported as failed with the error; the campaign goes on. On the
LocalCluster the scheduler's own retry of tasks on a dead worker is off (``allowed-failures`` 0) and a worker
holds one run at a time (``worker-saturation`` 1.0), so a run is tried exactly twice and a dying worker seldom
takes another run with it (one the scheduler had just handed it is retried like any other); an existing
scheduler keeps its setting (Dask's default retries a dead worker's task 3 times) and this retry comes on top.

The rows do not depend on which worker ran what, nor in which order: a run is a pure function of its spec.
``serial`` runs everything in this process, one after another, with the same retry (for debugging).
"""

from __future__ import annotations

import logging
import time
import uuid
import warnings
from collections.abc import Callable
from dataclasses import dataclass

from sitl.campaigns.spec import RunSpec

MAX_ATTEMPTS = 2
POLL_S = 0.1
CONNECT_TIMEOUT_S = 30.0
CLOSE_TIMEOUT_S = 30.0
ERROR_MAX_CHARS = 500

Task = Callable[[RunSpec], dict]
OnDone = Callable[[int, RunSpec, dict | None, str | None, int], None]


class EngineError(RuntimeError):
    """The cluster could not be reached or started, or the campaign ran past its deadline."""


@dataclass(frozen=True)
class EngineConfig:
    """Where runs execute: ``workers`` LocalCluster processes (>= 1), or the cluster at ``scheduler``, or in this
    process (``serial``); ``deadline_s`` bounds the whole campaign's wall time (None: no bound)."""

    workers: int = 1
    scheduler: str | None = None
    serial: bool = False
    deadline_s: float | None = None

    def __post_init__(self) -> None:
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"workers must be an integer >= 1, got {self.workers!r}")
        if self.scheduler is not None and not self.scheduler.startswith(("tcp://", "tls://", "inproc://")):
            raise ValueError(f"--scheduler must be an address like tcp://127.0.0.1:8786, got {self.scheduler!r}")
        if self.deadline_s is not None and not self.deadline_s > 0:
            raise ValueError("deadline_s must be > 0")


def error_text(exc: BaseException) -> str:
    """An exception as one short line: 'Type: message'."""
    text = f"{type(exc).__name__}: {exc}".replace("\r", " ").replace("\n", " ")
    return text[:ERROR_MAX_CHARS]


def run_serial(todo: list[tuple[int, RunSpec]], task: Task, on_done: OnDone) -> None:
    """Every run in this process, in order, each tried up to ``MAX_ATTEMPTS`` times."""
    for index, spec in todo:
        for attempt in range(1, MAX_ATTEMPTS + 1):
            try:
                row = task(spec)
            except Exception as exc:  # a run that raises is retried, then recorded as failed
                if attempt == MAX_ATTEMPTS:
                    on_done(index, spec, None, error_text(exc), attempt)
            else:
                on_done(index, spec, row, None, attempt)
                break


def _local_cluster(workers: int):
    import dask
    from distributed import LocalCluster

    # Workers' own logs are silenced: a run's error goes into its row (and the progress tally), not a traceback
    # over the progress bar. One task per worker thread at a time (saturation 1.0): when a worker dies, the run
    # it was flying is the suspect; allowed-failures 0: that run's retry is ours (MAX_ATTEMPTS), not Dask's.
    with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                          "distributed.scheduler.worker-saturation": 1.0}):
        with warnings.catch_warnings():  # the HTTP endpoint (loopback too) takes another port when 8787 is busy
            warnings.filterwarnings("ignore", message="Port .* is already in use", category=UserWarning)
            return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                scheduler_port=0, dashboard_address=None, silence_logs=logging.CRITICAL)


def connect(cfg: EngineConfig):
    """(client, cluster or None): a client of a new loopback LocalCluster or of ``cfg.scheduler``."""
    from distributed import Client

    try:
        if cfg.scheduler is None:
            cluster = _local_cluster(cfg.workers)
            client = Client(cluster, timeout=CONNECT_TIMEOUT_S)
            return client, cluster
        client = Client(cfg.scheduler, timeout=CONNECT_TIMEOUT_S)
        client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
        return client, None
    except (OSError, TimeoutError) as exc:
        where = cfg.scheduler or "a LocalCluster on 127.0.0.1"
        raise EngineError(f"cannot reach {where}: {error_text(exc)}") from None


def close(client, cluster) -> None:
    """Close the client and, when we started it, the cluster (bounded waits)."""
    try:
        client.close(timeout=CLOSE_TIMEOUT_S)
    finally:
        if cluster is not None:
            cluster.close(timeout=CLOSE_TIMEOUT_S)


def run_dask(todo: list[tuple[int, RunSpec]], task: Task, on_done: OnDone, client,
             deadline_s: float | None = None, clock=time.monotonic) -> None:
    """Submit every run to ``client``'s cluster; hand each to ``on_done`` as it finishes (retrying once).

    Polls every ``POLL_S`` (so Ctrl-C is honoured at once); EngineError when ``deadline_s`` passes first
    (the runs not finished are cancelled, the finished ones are already with ``on_done``)."""
    from distributed import as_completed

    token = uuid.uuid4().hex[:8]
    meta: dict[str, tuple[int, RunSpec, int]] = {}

    def submit(index: int, spec: RunSpec, attempt: int):
        fut = client.submit(task, spec, key=f"campaign-run-{spec.run_id}-a{attempt}-{token}", pure=False)
        meta[fut.key] = (index, spec, attempt)
        return fut

    futures = [submit(i, s, 1) for i, s in todo]
    ac = as_completed(futures)
    t_end = None if deadline_s is None else clock() + deadline_s
    try:
        while not ac.is_empty():
            batch = ac.next_batch(block=False)
            if not batch:
                if t_end is not None and clock() > t_end:
                    raise EngineError(f"campaign deadline of {deadline_s:g} s passed with runs unfinished")
                time.sleep(POLL_S)
                continue
            for fut in batch:
                index, spec, attempt = meta.pop(fut.key)
                if fut.status == "finished":
                    on_done(index, spec, fut.result(), None, attempt)
                elif attempt < MAX_ATTEMPTS:
                    ac.add(submit(index, spec, attempt + 1))
                else:
                    exc = fut.exception()
                    on_done(index, spec, None, error_text(exc) if exc is not None else fut.status, attempt)
                fut.release()
    finally:
        for fut in ac.futures:
            fut.cancel()
