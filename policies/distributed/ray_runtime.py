"""Ray, when it is asked for: importing it, and a session on a cluster or a local instance.

Ray is the optional ``ray`` extra (``pip install -e ".[ray]"``); nothing imports it unless a
command runs with ``--backend ray``. :func:`ray_session` joins the instance this process is
already connected to (a test's ``ray.init(num_cpus=2)``), the cluster at ``address`` (or
``$RAY_ADDRESS``; ``ray start --head`` prints it, ``"auto"`` finds one started on this
machine), or starts a local instance with as many CPUs as the run has workers, and shuts down
only what it started.
On a cluster every node needs this package installed (the same version), as the workers import
it by name.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType

__all__ = ["BACKENDS", "check_backend", "check_reachable", "import_ray", "ray_session"]

#: Where a job's tasks can run: this machine's process pool, or Ray.
BACKENDS = ("process", "ray")

INSTALL_HINT = 'pip install -e ".[ray]"  (Ray 2.x: ray>=2.30,<3)'


def check_backend(backend: str, address: str | None) -> None:
    """ValueError for an unknown backend, or an address without ``ray``."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}: use one of {', '.join(BACKENDS)}")
    if address is not None and backend != "ray":
        raise ValueError("--address names a Ray cluster: add --backend ray")
    if address is not None and (not isinstance(address, str) or not address.strip()):
        raise ValueError(f"--address must be a Ray address such as 10.0.0.1:6379, got {address!r}")


def check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """RuntimeError, at once, for a ``host:port`` that nothing listens on.

    ``ray.init`` waits a minute or more for an address it cannot reach; a TCP connection to the
    cluster's port tells sooner. ``auto``, and addresses without a port, are left to Ray.
    """
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as error:
        raise RuntimeError(
            f"cannot reach the Ray cluster at {address}: {error} (start one with `ray start "
            "--head`, which prints the address to pass)"
        ) from None


def import_ray() -> ModuleType:
    """The ``ray`` module, or RuntimeError with the command that installs it."""
    try:
        import ray
    except ImportError as error:
        raise RuntimeError(
            f"--backend ray needs Ray, which is not installed ({error}): {INSTALL_HINT}"
        ) from None
    return ray


@contextmanager
def ray_session(address: str | None = None, num_cpus: int = 2) -> Iterator[ModuleType]:
    """Ray, initialised for the block (see the module docstring).

    Args:
        address: A running cluster's address; None for the instance this process is connected
            to, or else a new local one.
        num_cpus: The CPUs of a new local instance (unused when joining a cluster).

    Yields:
        The ``ray`` module.

    Raises:
        RuntimeError: Without Ray, or for a cluster that cannot be reached.
    """
    ray = import_ray()
    started = False
    if not ray.is_initialized():
        # Workers' own output (pybullet's banner on every start) stays in Ray's logs.
        options = {
            "include_dashboard": False,
            "logging_level": logging.WARNING,
            "log_to_driver": False,
        }
        address = address or os.environ.get("RAY_ADDRESS") or None
        try:
            if address is None:
                ray.init(num_cpus=num_cpus, **options)
            else:
                ray.init(address=address, **options)
        except (ConnectionError, ValueError, RuntimeError) as error:
            if address is None:
                raise RuntimeError(f"cannot start a local Ray instance: {error}") from error
            raise RuntimeError(
                f"cannot reach the Ray cluster at {address}: {error} (start one with "
                "`ray start --head`, which prints the address to pass)"
            ) from error
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()
