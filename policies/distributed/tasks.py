"""One function over many items, in this process, on a process pool, or as Ray tasks.

Evaluation sweeps, tactile data shards and imitation demonstrations are all a list of
independent, seeded pieces of work. :meth:`Backend.map` runs ``function(item)`` for each and
yields ``(index, result)`` as each finishes, in whatever order they finish: the caller keys
what it keeps by the item, never by the order, so the results do not depend on the backend,
the number of workers or the order the tasks were handed out in (``order_seed`` shuffles it, so
a test can show that, and a sweep can spread its slow tasks).

- ``process`` with one worker runs the items in this process, in order.
- ``process`` with more runs them in spawned processes (``concurrent.futures``), each of which
  exits when this process is gone (:func:`exit_with_parent`).
- ``ray`` runs each item as a Ray task of one CPU (:mod:`policies.distributed.ray_runtime` says
  on which instance), at most ``workers`` in flight; a task whose worker dies (killed, out of
  memory, its node lost) is run again up to ``retries`` times. An exception raised by the
  function itself is not retried: it reaches the caller as it would locally.

``function`` and the items must pickle (module-level functions, ``functools.partial`` of
them, dataclasses); under ``process`` with workers a script must call this under ``if __name__
== "__main__":`` (spawn re-imports the main module).
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from collections.abc import Callable, Generator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from estimation.validate import check_int
from policies.distributed.ray_runtime import check_backend, ray_session

__all__ = ["Backend", "exit_with_parent"]

T = TypeVar("T")
R = TypeVar("R")


@dataclass(frozen=True)
class Backend:
    """Where the tasks run (see the module docstring).

    Attributes:
        name: ``process`` or ``ray``.
        workers: Tasks that run at once: the pool's processes, or Ray tasks in flight (and the
            CPUs of a local Ray instance). On a cluster, set it to the cores to use.
        address: The Ray cluster to join (``ray`` only); None joins the instance this process
            is connected to, or starts a local one.
        order_seed: Hand the tasks out in an order shuffled by this seed; None keeps the
            given order.
        retries: ``ray``: how often a task whose worker died is run again.

    Raises:
        ValueError: For an unknown name, an address without ``ray``, or a count out of range.
    """

    name: str = "process"
    workers: int = 1
    address: str | None = None
    order_seed: int | None = None
    retries: int = 3

    def __post_init__(self) -> None:
        check_backend(self.name, self.address)
        check_int("workers", self.workers, 1)
        check_int("retries", self.retries, 0)
        if self.order_seed is not None:
            check_int("order_seed", self.order_seed, 0)

    def map(
        self, function: Callable[[T], R], items: Sequence[T]
    ) -> Generator[tuple[int, R], None, None]:
        """Runs ``function`` on every item; yields ``(index into items, result)`` as each ends.

        Raises:
            Whatever ``function`` raises (the first such error; the tasks not yet started are
            cancelled). RuntimeError: Ray is asked for and missing, or a task's worker died
            more than ``retries`` times.
        """
        order = list(range(len(items)))
        if self.order_seed is not None:
            order = [int(i) for i in np.random.default_rng(self.order_seed).permutation(order)]
        if not order:
            return
        if self.name == "ray":
            yield from self._map_ray(function, items, order)
        elif self.workers == 1 or len(order) == 1:
            for index in order:
                yield index, function(items[index])
        else:
            yield from self._map_pool(function, items, order)

    def _map_pool(
        self, function: Callable[[T], R], items: Sequence[T], order: list[int]
    ) -> Generator[tuple[int, R], None, None]:
        pool = ProcessPoolExecutor(
            max_workers=min(self.workers, len(order)),
            mp_context=multiprocessing.get_context("spawn"),
            initializer=exit_with_parent,
            initargs=(os.getpid(),),
        )
        try:
            futures: dict[Future, int] = {
                pool.submit(function, items[index]): index for index in order
            }
            for future in as_completed(futures):
                index = futures.pop(future)  # drops the finished result once handed on
                yield index, future.result()
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown()

    def _map_ray(
        self, function: Callable[[T], R], items: Sequence[T], order: list[int]
    ) -> Generator[tuple[int, R], None, None]:
        with ray_session(self.address, num_cpus=self.workers) as ray:
            remote = ray.remote(_call).options(num_cpus=1, max_retries=self.retries)
            shared = ray.put(function)  # sent once, not with every task
            waiting = list(order)
            running: dict[Any, int] = {}
            try:
                while waiting or running:
                    while waiting and len(running) < self.workers:
                        index = waiting.pop(0)
                        running[remote.remote(shared, items[index])] = index
                    ready, _ = ray.wait(list(running), num_returns=1)
                    index = running.pop(ready[0])
                    yield index, _ray_result(ray, ready[0])
            finally:
                for ref in running:
                    ray.cancel(ref, force=True)


def _call(function: Callable[[T], R], item: T) -> R:
    """A Ray task's body: the function on one item."""
    return function(item)


def _ray_result(ray: Any, ref: Any) -> Any:
    """The task's result; its own exception as itself, Ray's failures as RuntimeError."""
    from ray.exceptions import RayError, RayTaskError, WorkerCrashedError

    try:
        return ray.get(ref)
    except RayTaskError as error:
        raise error.as_instanceof_cause() from None
    except WorkerCrashedError as error:
        raise RuntimeError(
            f"a Ray task's worker died on every try (Backend.retries times again): {error}"
        ) from None
    except RayError as error:  # out of memory, objects or nodes lost, the cluster gone
        raise RuntimeError(f"Ray could not run a task: {type(error).__name__}: {error}") from None


def exit_with_parent(parent_pid: int, poll_s: float = 0.5) -> None:
    """A worker's initializer: exits the worker once ``parent_pid`` is gone.

    A pool's workers outlive a driver killed with SIGKILL (nothing runs in it to stop them);
    each then sits idle holding its world and models. A daemon thread checks the parent
    every ``poll_s`` and ends the worker at once when it has gone.
    """

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()
