"""Reading C3D files with ezc3d in worker processes: a crash there is an error here.

Why. ezc3d is C++. On a corrupt file it can segfault, allocate gigabytes or
loop, and in the calling process any of these loses the trial (and the
operator's session) with it. :mod:`facestream.calibration.c3d_check` turns
the usual corruptions into precise errors first; this module is the
guarantee for whatever gets past it. Every call of ezc3d runs in a worker
process, and what can go wrong there comes back as one ``MarkerFileError``
line naming the file:

* a native crash: ``FILE: ezc3d crashed reading it (signal 11, SIGSEGV)``;
* a memory blow-up: ``FILE: ezc3d used more than 2048 MB reading it`` (the
  worker's address space is capped with ``RLIMIT_AS``, so ezc3d meets
  ``bad_alloc`` instead of the machine meeting the OOM killer);
* a hang: ``FILE: ezc3d took more than 25 s reading it`` (the worker arms a
  real-time timer whose default action ends the process even inside native
  code; the caller also gives up after the same time plus a grace period
  and kills the worker).

How. One ``concurrent.futures.ProcessPoolExecutor`` on a forkserver context
(never ``fork``: the caller may have threads), created on first use and
reused for every file, so reading 50 sentences costs one process start. The
forkserver preloads this module (numpy and ezc3d), so a new worker is a
fork, not an interpreter start. Workers return plain records
(:class:`~facestream.calibration.marker_types.RawMarkers` of numpy arrays and
strings), never ezc3d objects. When a worker dies or hangs, the pool is
dropped (its workers killed) and each file that was in flight is read again
alone in a fresh single-worker pool: the one that fails alone is the culprit,
and the exit status of its worker names the signal. Reads that succeed are
not repeated, and the next call gets a fresh pool.

The limits are module constants (:data:`WORKER_MEMORY_LIMIT_MB`,
:data:`WORKER_TIMEOUT_S`, :data:`WORKER_TIMEOUT_S_PER_MB`,
:data:`WORKER_COUNT`), read when a pool is made; :class:`C3DWorkerPool` takes
them as arguments too. POSIX only (forkserver).
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import replace
from multiprocessing.context import ForkServerContext, ForkServerProcess
from pathlib import Path
from typing import TypeVar, cast

import numpy as np
from facestream.calibration.marker_types import MarkerFileError, RawMarkers

__all__ = [
    "C3DWorkerPool",
    "shared_pool",
    "WORKER_COUNT",
    "WORKER_MEMORY_LIMIT_MB",
    "WORKER_TIMEOUT_S",
    "WORKER_TIMEOUT_S_PER_MB",
]

WORKER_MEMORY_LIMIT_MB = 2048
WORKER_TIMEOUT_S = 25.0
# ezc3d reads about 25 MB/s on a laptop core; allow ten times longer.
WORKER_TIMEOUT_S_PER_MB = 0.4
WORKER_COUNT = max(1, min(4, os.cpu_count() or 1))
# The caller's own wait beyond the worker's timer, before it kills the worker.
_GRACE_S = 5.0

A = TypeVar("A")
R = TypeVar("R")

# ----------------------------------------------------------------- worker side


# True in a pool worker (set by _init_worker). There the worker is itself the
# guard, so shared_pool() reads C3D files in the worker's own process: a
# function run in the pool (a whole sentence load, calibration/gram.py) may
# go through the ordinary reader instead of starting a pool of its own.
_IN_WORKER = False


def _init_worker(memory_limit_mb: int) -> None:
    """Limit the worker: address space capped, the timer's signal fatal, ^C left to the caller."""
    import resource

    global _IN_WORKER
    _IN_WORKER = True

    signal.signal(signal.SIGALRM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import ezc3d  # noqa: F401  (preloaded by the forkserver; imported before the cap)

    limit = memory_limit_mb * 2**20
    _, hard = resource.getrlimit(resource.RLIMIT_AS)
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))


def _run_guarded(fn: Callable[[A], R], arg: A, timeout_s: float) -> tuple[str, R | str]:
    """Call ``fn(arg)`` under the timer; ("ok", result), ("memory", text) or ("error", text)."""
    signal.setitimer(signal.ITIMER_REAL, timeout_s)
    try:
        return "ok", fn(arg)
    except MemoryError:
        return "memory", "MemoryError"
    except Exception as exc:  # ezc3d raises bare RuntimeError/IOError on bad files
        text = " ".join(str(exc).split()) or type(exc).__name__
        return ("memory" if "bad_alloc" in text else "error"), text
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)


def parse_c3d(path: str) -> RawMarkers:
    """Read a C3D file's 3D points with ezc3d (in a worker; the caller checks the file first).

    Parameters
    ----------
    path : str
        Absolute path (the worker's working folder may differ from the caller's).

    Returns
    -------
    RawMarkers
        Positions ``(n_frames, n_markers, 3)`` in the file's units, NaN where
        the residual is negative; no warnings (the caller adds its own).
    """
    import ezc3d

    c = ezc3d.c3d(path, extract_forceplat_data=False)
    params = c["parameters"]
    point = params.get("POINT", {})
    try:
        rate_hz = float(np.ravel(point["RATE"]["value"])[0])
    except (KeyError, IndexError):
        raise ValueError("no POINT:RATE parameter") from None
    labels = [str(s).strip() for s in point.get("LABELS", {}).get("value", [])]
    # Vendors split long label lists over LABELS2, LABELS3...
    for extra in sorted(k for k in point if k.startswith("LABELS") and k != "LABELS"):
        labels += [str(s).strip() for s in point[extra]["value"]]
    pts = np.asarray(c["data"]["points"], dtype=np.float64)  # (4, n_markers, n_frames)
    n_markers = pts.shape[1]
    if len(labels) < n_markers:
        labels += [f"marker_{i + 1}" for i in range(len(labels), n_markers)]
    labels = labels[:n_markers]
    units_v = point.get("UNITS", {}).get("value", ["mm"])
    units = str(units_v[0]).strip() if len(units_v) else "mm"
    analog = np.ravel(params.get("ANALOG", {}).get("USED", {}).get("value", [0]))
    return RawMarkers(
        path=Path(path),
        format="c3d",
        labels=tuple(labels),
        rate_hz=rate_hz,
        positions=np.ascontiguousarray(np.transpose(pts[:3], (2, 1, 0))),
        units=units or "mm",
        first_frame=int(c["header"]["points"]["first_frame"]) + 1,
        analog_channels=int(analog[0]) if len(analog) else 0,
    )


# ----------------------------------------------------------------- caller side


class _WorkerContext(ForkServerContext):
    """The forkserver context, keeping the processes it starts (exit codes, kills)."""

    def __init__(self) -> None:
        super().__init__()
        self.started: list[ForkServerProcess] = []

    def Process(  # type: ignore[override]  # noqa: N802  (the executor calls ctx.Process)
        self, target: Callable[..., object], args: tuple[object, ...]
    ) -> ForkServerProcess:
        p = ForkServerProcess(target=target, args=args)
        self.started.append(p)
        return p


class _Executor:
    """One ProcessPoolExecutor and the worker processes it started."""

    def __init__(self, max_workers: int, memory_limit_mb: int) -> None:
        self.context = _WorkerContext()
        # Global to the process's one forkserver, and only heeded before it
        # starts: workers forked from it find the main module (imported once,
        # as multiprocessing does, instead of once per worker), numpy and
        # ezc3d loaded.
        self.context.set_forkserver_preload(["__main__", __name__, "ezc3d"])
        self.pool = ProcessPoolExecutor(
            max_workers, self.context, initializer=_init_worker, initargs=(memory_limit_mb,)
        )

    def kill(self) -> None:
        for p in self.context.started:
            if p.exitcode is None:
                p.kill()
        for p in self.context.started:
            p.join(1.0)
        # The workers are gone, so this returns at once; it releases the queues.
        self.pool.shutdown(wait=True, cancel_futures=True)


class C3DWorkerPool:
    """Worker processes that run ezc3d (or any picklable function) for the caller.

    Parameters
    ----------
    max_workers : int
        Files read at once.
    memory_limit_mb : int
        Address-space cap of each worker, MiB.
    timeout_s, timeout_s_per_mb : float
        Time allowed for one file: ``timeout_s + timeout_s_per_mb * size_mb``.

    Examples
    --------
    >>> with C3DWorkerPool(max_workers=1) as pool:       # doctest: +SKIP
    ...     raws = pool.read([Path("s01.c3d")])
    """

    def __init__(
        self,
        *,
        max_workers: int | None = None,
        memory_limit_mb: int | None = None,
        timeout_s: float | None = None,
        timeout_s_per_mb: float | None = None,
    ) -> None:
        self.max_workers = WORKER_COUNT if max_workers is None else max_workers
        self.memory_limit_mb = memory_limit_mb or WORKER_MEMORY_LIMIT_MB
        self.timeout_s = WORKER_TIMEOUT_S if timeout_s is None else timeout_s
        self.timeout_s_per_mb = (
            WORKER_TIMEOUT_S_PER_MB if timeout_s_per_mb is None else timeout_s_per_mb
        )
        self._executor: _Executor | None = None
        self._lock = threading.Lock()

    def __enter__(self) -> C3DWorkerPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the workers (a later call starts new ones)."""
        with self._lock:
            if self._executor is not None:
                self._executor.pool.shutdown(wait=True, cancel_futures=True)
                self._executor = None

    def read(self, paths: Sequence[Path]) -> list[RawMarkers | MarkerFileError]:
        """Read C3D files with ezc3d in the workers (check them first: this does not).

        Returns
        -------
        list
            Per file, in order: its ``RawMarkers`` (``path`` as given) or the
            ``MarkerFileError`` that says why not.
        """
        sizes_mb = [_size_mb(p) for p in paths]
        out = self.map(parse_c3d, [os.path.abspath(p) for p in paths], paths, sizes_mb=sizes_mb)
        return [
            o if isinstance(o, MarkerFileError) else replace(o, path=p)
            for o, p in zip(out, paths, strict=True)
        ]

    def map(
        self,
        fn: Callable[[A], R],
        args: Sequence[A],
        sources: Sequence[Path | str],
        *,
        sizes_mb: Sequence[float] | None = None,
    ) -> list[R | MarkerFileError]:
        """Run ``fn(arg)`` in the workers for each argument; failures become errors.

        Parameters
        ----------
        fn : callable
            Picklable by reference (a module-level function).
        args : sequence
            One argument per call.
        sources : sequence of Path or str, same length
            What each call reads, named in its error.
        sizes_mb : sequence of float, optional
            Sizes of the sources, MB, for their time limits.

        Returns
        -------
        list
            Per call: its result, or a ``MarkerFileError`` when ``fn`` raised,
            ran out of memory or time, or its worker died.
        """
        sizes = list(sizes_mb) if sizes_mb is not None else [0.0] * len(args)
        limits = [self.timeout_s + self.timeout_s_per_mb * s for s in sizes]
        results: dict[int, R | MarkerFileError] = {}
        with self._lock:
            suspects = self._map_once(fn, args, sources, limits, results)
            for i in suspects:
                results[i] = self._run_alone(fn, args[i], sources[i], limits[i])
        return [results[i] for i in range(len(args))]

    # ------------------------------------------------------------------ inner

    def _map_once(
        self,
        fn: Callable[[A], R],
        args: Sequence[A],
        sources: Sequence[Path | str],
        limits: Sequence[float],
        results: dict[int, R | MarkerFileError],
    ) -> list[int]:
        """Run everything in the shared workers; the indexes to retry alone."""
        if self._executor is None:
            self._executor = _Executor(self.max_workers, self.memory_limit_mb)
        futures: list[Future[tuple[str, R | str]] | None] = []
        for a, t in zip(args, limits, strict=True):
            try:
                futures.append(self._executor.pool.submit(_run_guarded, fn, a, t))
            except BrokenProcessPool:
                futures.append(None)  # a worker died while we were submitting
        suspects = []
        for i, fut in enumerate(futures):
            try:
                if fut is None:
                    raise BrokenProcessPool("not submitted")
                # Each wait starts when the previous result came in, so it is
                # at least this call's own run time, queued or not.
                results[i] = _outcome(fut.result(timeout=limits[i] + _GRACE_S), sources[i],
                                      self.memory_limit_mb)
            except (BrokenProcessPool, TimeoutError):
                suspects.append(i)
            except Exception as exc:  # the result did not survive the trip back (pickling)
                results[i] = MarkerFileError(f"{sources[i]}: ezc3d's worker failed: {exc}")
        if suspects:
            self._executor.kill()
            self._executor = None
        return suspects

    def _run_alone(
        self, fn: Callable[[A], R], arg: A, source: Path | str, limit_s: float
    ) -> R | MarkerFileError:
        """One call in a fresh single worker, to tell which call broke the pool, and how."""
        ex = _Executor(1, self.memory_limit_mb)
        started = time.monotonic()
        try:
            return _outcome(
                ex.pool.submit(_run_guarded, fn, arg, limit_s).result(timeout=limit_s + _GRACE_S),
                source,
                self.memory_limit_mb,
            )
        except TimeoutError:
            return MarkerFileError(f"{source}: ezc3d took more than {limit_s:g} s reading it")
        except BrokenProcessPool:
            worker = ex.context.started[-1] if ex.context.started else None
            # The pool's management thread reaps the dead worker; reading its
            # exit status beside it races for the one status the forkserver
            # sends, and the loser reads EOF ("status 255"). So after it.
            ex.pool.shutdown(wait=True)
            if worker is not None:
                worker.join(1.0)
            code = worker.exitcode if worker is not None else None
            if code == -signal.SIGALRM or time.monotonic() - started >= limit_s:
                return MarkerFileError(f"{source}: ezc3d took more than {limit_s:g} s reading it")
            if code is not None and code < 0:
                name = signal.Signals(-code).name
                return MarkerFileError(
                    f"{source}: ezc3d crashed reading it (signal {-code}, {name})"
                )
            return MarkerFileError(f"{source}: ezc3d's worker exited (status {code}) reading it")
        finally:
            ex.kill()


def _outcome(
    outcome: tuple[str, R | str], source: Path | str, memory_limit_mb: int
) -> R | MarkerFileError:
    kind, value = outcome
    if kind == "ok":
        return cast(R, value)  # _run_guarded's "ok" carries fn's result
    if kind == "memory":
        return MarkerFileError(f"{source}: ezc3d used more than {memory_limit_mb} MB reading it")
    return MarkerFileError(f"{source}: ezc3d cannot read it: {value}")


def _size_mb(path: Path) -> float:
    try:
        return path.stat().st_size / 1e6
    except OSError:
        return 0.0


_shared: C3DWorkerPool | None = None
_shared_lock = threading.Lock()


class _InWorkerReader(C3DWorkerPool):
    """``read`` inside a pool worker: ezc3d in this process, under the worker's limits.

    A crash or a hang still ends only the worker; the caller's pool reports it
    for the file that was in flight.
    """

    def read(self, paths: Sequence[Path]) -> list[RawMarkers | MarkerFileError]:
        out: list[RawMarkers | MarkerFileError] = []
        for p in paths:
            try:
                out.append(replace(parse_c3d(os.path.abspath(p)), path=p))
            except MemoryError:
                out.append(MarkerFileError(f"{p}: ezc3d used more than "
                                           f"{self.memory_limit_mb} MB reading it"))
            except Exception as exc:  # ezc3d raises bare RuntimeError/IOError on bad files
                text = " ".join(str(exc).split()) or type(exc).__name__
                out.append(MarkerFileError(f"{p}: ezc3d cannot read it: {text}"))
        return out


def shared_pool() -> C3DWorkerPool:
    """The process's pool, made on first use with the module's limits.

    In a pool worker, a reader that parses in the worker's own process.
    """
    global _shared
    with _shared_lock:
        if _shared is None:
            _shared = _InWorkerReader() if _IN_WORKER else C3DWorkerPool()
        return _shared
