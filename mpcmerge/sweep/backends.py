"""Where the cells of a sweep run: a local process pool or Ray, in chunks of cells of one event."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from mpcmerge.exceptions import ConfigError, WorkerError
from mpcmerge.sweep.store import _plain

if TYPE_CHECKING:
    import pandas as pd

    from mpcmerge.data.events import MergeEvent
    from mpcmerge.sim.closed_loop import ScenarioConfig
    from mpcmerge.sweep.spec import Cell

_DISTRIBUTED_HINT = 'the Ray backend needs Ray: pip install "mpcmerge[distributed]"'

Backend = Literal["process", "ray"]
"""Where the cells run: a local process pool or Ray."""

_LightCell = tuple[
    str,
    str,
    str,
    float,
    "ScenarioConfig | None",
    str | None,
    str | None,
    float | None,
    tuple[tuple[str, float], ...],
    str | None,
]
"""What a worker needs of a cell besides its event: key, planner, predictor, t_p, placement,
model, style model, prediction interval, parameter values, data folder (the recorded traffic an
interaction-aware predictor reads)."""

_WORKER_READY = False


def _prepare_worker(neural: bool) -> None:
    """Before a worker's first chunk with a transformer cell: one torch thread.

    The workers already share the cores. The flag is set only then: a worker whose first chunks
    had no transformer cell limits torch before its first one all the same (it used to run it on
    torch's default threads, so that a row depended on which worker took which chunk).
    """
    global _WORKER_READY  # noqa: PLW0603 - a per-process flag
    if neural and not _WORKER_READY:
        import torch

        torch.set_num_threads(1)
        _WORKER_READY = True


def _run_chunk(
    shared: tuple[MergeEvent, pd.DataFrame], cells: Sequence[_LightCell], worker: bool = True
) -> list[dict[str, Any]]:
    """Run cells of one event; one JSON-able record per cell (``cell``, parameters, row)."""
    from mpcmerge.sim.evaluate import EpisodeTask, run_task

    event, track = shared
    if worker:
        _prepare_worker(any(c[2] == "transformer" for c in cells))
    out = []
    for key, planner, predictor, horizon, cfg, model, style, interval, params, data in cells:
        task = EpisodeTask(
            event=event,
            hdv_track=track,
            planner=planner,
            predictor=predictor,
            horizon_s=horizon,
            model_path=model,
            scenario_config=cfg,
            style_model_path=style,
            prediction_interval_s=interval,
            data_folder=data,
        )
        row, _ = run_task(task)
        rec: dict[str, Any] = {"cell": key}
        rec.update(params)
        rec.update({k: _plain(v) for k, v in row.items()})
        out.append(rec)
    return out


@dataclass
class _Chunk:
    event_id: int
    shared: tuple[MergeEvent, pd.DataFrame]
    cells: list[_LightCell]


def _chunks(cells: Sequence[Cell], batch_size: int) -> list[_Chunk]:
    """Cells grouped by event (in first-seen order), at most ``batch_size`` per chunk."""
    by_event: dict[int, list[Cell]] = {}
    for c in cells:
        by_event.setdefault(c.event_id, []).append(c)
    out = []
    for eid, group in by_event.items():
        t = group[0].task
        for i in range(0, len(group), batch_size):
            light: list[_LightCell] = [
                (
                    c.key,
                    c.task.planner,
                    c.task.predictor,
                    float(c.task.horizon_s),
                    c.task.scenario_config,
                    c.task.model_path,
                    c.task.style_model_path,
                    c.task.prediction_interval_s,
                    c.params,
                    None if c.task.data_folder is None else str(c.task.data_folder),
                )
                for c in group[i : i + batch_size]
            ]
            out.append(_Chunk(eid, (t.event, t.hdv_track), light))
    return out


def _run_process(
    chunks: Sequence[_Chunk], workers: int, on_done: Callable[[list[dict[str, Any]]], None]
) -> None:
    if workers <= 1 or len(chunks) <= 1:
        # one torch thread, as in the workers: the same rows whatever the worker count (and more
        # threads spin against the other jobs on shared cores)
        limit: Any = contextlib.nullcontext()
        if any(c[2] == "transformer" for ch in chunks for c in ch.cells):
            from mpcmerge.prediction.models.fit import thread_limit

            limit = thread_limit(1)
        with limit:
            for ch in chunks:
                on_done(_run_chunk(ch.shared, ch.cells, worker=False))
        return
    _pool_map(_run_chunk, [(ch.shared, ch.cells) for ch in chunks], workers, on_done)


def _init_pool_worker() -> None:
    """In each pool worker: SIGTERM ends it.

    A handler inherited by fork (the CLI's raises KeyboardInterrupt) would turn it into an
    exception inside a task, and a worker the broken pool terminates would live on, holding the
    driver's exit.
    """
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _pool_map(
    fn: Callable[..., Any],
    arguments: Sequence[tuple[Any, ...]],
    workers: int,
    on_done: Callable[[Any], None],
    *,
    spawn: bool = False,
) -> None:
    """``fn(*args)`` for every ``args`` in a process pool, ``on_done`` with each result as it ends.

    At most two tasks per worker are queued at a time; ``spawn``: fresh interpreters (for code that
    is not fork-safe, such as libsumo).

    Raises
    ------
    WorkerError
        If a worker process dies (killed, out of memory, a crash in native code). The results
        that had finished by then have gone to ``on_done``; the tasks in flight are lost.
    """
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    todo = iter(arguments)
    pending: set[Future[Any]] = set()
    ctx = mp.get_context("spawn") if spawn else None
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_pool_worker) as pool:
        try:

            def submit() -> None:
                args = next(todo, None)
                if args is not None:
                    pending.add(pool.submit(fn, *args))

            for _ in range(2 * workers):  # a queue of one task per worker keeps every worker busy
                submit()
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                failed = [f for f in finished if f.exception() is not None]
                for fut in finished:  # every result that finished is kept, even when another failed
                    pending.discard(fut)
                    if fut.exception() is None:
                        on_done(fut.result())
                if failed:
                    failed[0].result()  # raises its exception
                for _ in finished:
                    submit()
        except BrokenProcessPool as exc:
            pool.shutdown(wait=False, cancel_futures=True)
            raise WorkerError(
                "a worker process died before returning its result (killed by a signal, out of memory "
                "or a crash); the results finished before it are kept"
            ) from exc
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise ConfigError(f"{_DISTRIBUTED_HINT} ({exc})") from exc
    return ray


@contextlib.contextmanager
def _ray_session(workers: int | None, address: str | None) -> Iterator[Any]:
    """Ray for the ``with`` block, started here unless the caller already did.

    A local instance of ``workers`` CPUs, or the cluster at ``address``; shut down on leaving if
    started here.
    """
    ray = _import_ray()
    import threading

    owned = not ray.is_initialized()
    main_thread = threading.current_thread() is threading.main_thread()
    before = signal.getsignal(signal.SIGTERM) if owned and main_thread else None
    if owned:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        options: dict[str, Any] = {"include_dashboard": False, "logging_level": logging.WARNING}
        if address:
            ray.init(address=address, **options)  # the cluster's own resources
        else:
            ray.init(num_cpus=workers or os.cpu_count() or 1, **options)
        if callable(
            before
        ):  # keep the caller's SIGTERM handler (the CLI's stops like Ctrl-C), not Ray's abort
            signal.signal(signal.SIGTERM, before)
    try:
        yield ray
    finally:
        if owned:
            ray.shutdown()
        if before is not None:
            signal.signal(signal.SIGTERM, before)


def _ray_drain(
    ray: Any, submit: Callable[[], Any | None], window: int, on_done: Callable[[Any], None]
) -> None:
    """Keep ``window`` tasks in flight: ``submit`` starts the next one (``None``: nothing left).

    A task whose worker dies is retried by Ray (``max_retries``, 3 by default); when its retries
    run out a :class:`~mpcmerge.exceptions.WorkerError` is raised.
    """
    pending: list[Any] = []

    def more() -> None:
        ref = submit()
        if ref is not None:
            pending.append(ref)

    for _ in range(window):
        more()
    died = tuple(
        getattr(ray.exceptions, n)
        for n in ("WorkerCrashedError", "NodeDiedError", "LocalRayletDiedError", "OwnerDiedError")
        if hasattr(ray.exceptions, n)
    )
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                try:
                    result = ray.get(ref)
                except died as exc:
                    raise WorkerError(
                        f"a Ray worker died and its task ran out of retries ({type(exc).__name__}); "
                        "the results finished before it are kept"
                    ) from exc
                on_done(result)
                more()
    except BaseException:
        for ref in pending:
            with contextlib.suppress(Exception):
                ray.cancel(ref)
        raise


def _run_ray(
    chunks: Sequence[_Chunk],
    workers: int | None,
    address: str | None,
    on_done: Callable[[list[dict[str, Any]]], None],
) -> None:
    with _ray_session(workers, address) as ray:
        cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
        remote = ray.remote(num_cpus=1)(_run_chunk)
        # chunks not yet submitted per event: its object is dropped after the last one
        left: dict[int, int] = {}
        for ch in chunks:
            left[ch.event_id] = left.get(ch.event_id, 0) + 1
        shared: dict[int, Any] = {}
        todo = iter(chunks)

        def submit() -> Any | None:
            ch = next(todo, None)
            if ch is None:
                return None
            if ch.event_id not in shared:  # the event and its track go to the object store once
                shared[ch.event_id] = ray.put(ch.shared)
            ref = remote.remote(shared[ch.event_id], ch.cells)
            left[ch.event_id] -= 1
            if not left[ch.event_id]:
                del shared[ch.event_id]
            return ref

        _ray_drain(ray, submit, 2 * (workers if workers is not None else cpus), on_done)


def _ray_map(
    fn: Callable[..., Any],
    arguments: Sequence[tuple[Any, ...]],
    workers: int | None,
    address: str | None,
    on_done: Callable[[Any], None],
) -> None:
    """``fn(*args)`` for every ``args`` as Ray tasks of one CPU each, ``on_done`` with each result."""
    with _ray_session(workers, address) as ray:
        cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
        remote = ray.remote(num_cpus=1)(fn)
        todo = iter(arguments)

        def submit() -> Any | None:
            args = next(todo, None)
            return None if args is None else remote.remote(*args)

        _ray_drain(ray, submit, 2 * (workers if workers is not None else cpus), on_done)
