"""Where a sweep's runs execute: local worker processes or a Ray cluster.

Both backends call ``on_event(kind, name, payload)`` in the driver, with ``kind`` one of
``"start"`` (payload: the env steps the run will take), ``"progress"`` (steps done), ``"done"`` (what
:func:`~safeshield.run.execute_run` returned) and ``"failed"`` (a one-line error). A run that raises,
or whose process dies, is reported ``"failed"``; the others go on.

* ``local``: one ``spawn``-ed process per run, at most ``workers`` at a time. A process per run means a
  crash (segfault, OOM kill) is pinned to the run that caused it.
* ``ray``: one Ray task per run (``num_cpus=1``), at most ``workers`` in flight, on the cluster
  ``ray.init(address)`` connects to (``address=None``: the one in ``RAY_ADDRESS`` or started by ``ray start`` on
  this machine, else a new local instance). Needs ``pip install 'safe-cbf-shields[ray]'`` and, on a cluster,
  the package installed on every node. Results travel back as task return values: no shared filesystem.
"""

from __future__ import annotations

import multiprocessing
import queue as queue_module
import traceback
from collections.abc import Callable, Sequence

from safeshield.run import RunSpec, execute_run, expected_steps

__all__ = ["BACKENDS", "run_local", "run_ray"]

Event = Callable[[str, str, object], None]


def _error_line(error: BaseException) -> str:
    where = traceback.extract_tb(error.__traceback__)
    place = f" (at {where[-1].filename.rsplit('/', 1)[-1]}:{where[-1].lineno})" if where else ""
    return f"{type(error).__name__}: {error}{place}".replace("\n", " ")


def _local_worker(spec: RunSpec, events) -> None:
    """Body of a local worker process: run ``spec`` and put its events on ``events``."""
    name = spec.name
    try:
        events.put(("start", name, expected_steps(spec)))
        payload = execute_run(spec, report=lambda steps: events.put(("progress", name, steps)))
        events.put(("done", name, payload))
    except KeyboardInterrupt:
        pass
    except BaseException as error:  # noqa: BLE001 - every failure is reported, none kills the sweep
        events.put(("failed", name, _error_line(error)))


def run_local(specs: Sequence[RunSpec], workers: int, on_event: Event) -> None:
    """Run ``specs`` in at most ``workers`` spawned processes; report through ``on_event``."""
    context = multiprocessing.get_context("spawn")
    events = context.Queue()
    pending = list(specs)
    active: dict = {}  # run name -> its worker process
    ended: set[str] = set()

    def handle(event) -> None:
        kind, name, payload = event
        if kind in ("done", "failed"):
            ended.add(name)
        on_event(kind, name, payload)

    try:
        while pending or active:
            while pending and len(active) < workers:
                spec = pending.pop(0)
                worker = context.Process(target=_local_worker, args=(spec, events), name=spec.name, daemon=True)
                worker.start()
                active[spec.name] = worker
            try:
                handle(events.get(timeout=0.2))
            except queue_module.Empty:
                pass
            for name, process in list(active.items()):
                if process.is_alive():
                    continue
                process.join()
                while name not in ended:
                    try:
                        handle(events.get(timeout=2.0))
                    except queue_module.Empty:
                        handle(("failed", name, f"worker process exited with code {process.exitcode}, no result"))
                del active[name]
        while True:
            try:
                handle(events.get_nowait())
            except queue_module.Empty:
                break
    finally:
        for running in active.values():
            running.terminate()
        for running in active.values():
            running.join(timeout=5)


def _ray_task(spec: RunSpec, events):
    events.put(("start", spec.name, expected_steps(spec)))
    return execute_run(spec, report=lambda steps: events.put(("progress", spec.name, steps)))


def run_ray(specs: Sequence[RunSpec], workers: int, on_event: Event, address: str | None = None) -> None:
    """Run ``specs`` as Ray tasks, at most ``workers`` in flight; report through ``on_event``."""
    try:
        import ray
        from ray.util.queue import Queue
    except ImportError as error:
        raise RuntimeError("--backend ray needs Ray: pip install 'safe-cbf-shields[ray]'") from error
    import logging

    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False, configure_logging=True)
    task = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
    events = Queue()
    pending = list(specs)
    futures: dict = {}

    def drain() -> None:
        while True:
            try:
                on_event(*events.get_nowait())
            except queue_module.Empty:
                return

    try:
        while pending or futures:
            while pending and len(futures) < workers:
                spec = pending.pop(0)
                futures[task.remote(spec, events)] = spec.name
            ready, _ = ray.wait(list(futures), num_returns=1, timeout=0.2)
            drain()
            for future in ready:
                name = futures.pop(future)
                try:
                    payload = ray.get(future)
                except ray.exceptions.RayTaskError as error:
                    drain()
                    cause = error.cause if getattr(error, "cause", None) is not None else error
                    on_event("failed", name, _error_line(cause) if cause is not error else str(error).splitlines()[0])
                except ray.exceptions.RayError as error:
                    drain()
                    on_event("failed", name, f"{type(error).__name__}: {str(error).splitlines()[0]}")
                else:
                    drain()
                    on_event("done", name, payload)
    finally:
        for future in futures:
            ray.cancel(future, force=True)
        events.shutdown()
        if started_here:
            ray.shutdown()


BACKENDS = ("local", "ray")
