"""The process's connection to Ray: imported on first use, joined or started, shared.

``connect`` joins the Ray this process already uses, a cluster at an address, or starts a
local instance that listens on 127.0.0.1 only, without the dashboard; each caller that gets
a share of a local instance this module started gives it back with ``disconnect``, and the
last share shuts it down. A Ray this module did not start is never shut down. ``import_ray``
imports ray on first use (``pip install "dgtorch[ray]"``), so that a local instance is
loopback-only. Ray's control plane is not a security boundary: see docs/ray.md.

``dgtorch.distributed`` (``RayTask``) and ``dgtorch.sweep`` hold their shares through here;
the names are importable from ``dgtorch.distributed`` too.
"""

from __future__ import annotations

import ipaddress
import os
import socket
import sys
import threading
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from types import ModuleType

__all__ = ["LOOPBACK_ENV", "connect", "disconnect", "import_ray", "machine_cores", "parse_address"]

LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"  # "0" when ray is imported: a local Ray uses 127.0.0.1
RAY_EXTRA = 'pip install "dgtorch[ray]" (in a checkout: pip install -e ".[ray]")'


class _Session:
    """Whether this module started the running Ray instance, and how many holders share it."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.started = False
        self.shares = 0


_SESSION = _Session()


def import_ray() -> ModuleType:
    """The ``ray`` module, imported on first use.

    On its first import in the process, ``LOOPBACK_ENV`` is set to ``"0"`` during the import
    (unless set already), so that a local instance started later advertises and listens on
    127.0.0.1 instead of the machine's network address (Ray reads it once, at import).

    Raises:
        ImportError: ray is not installed (naming the extra to install).
    """
    if "ray" in sys.modules:
        return sys.modules["ray"]
    previous = os.environ.get(LOOPBACK_ENV)
    if previous is None:
        os.environ[LOOPBACK_ENV] = "0"
    try:
        import ray
    except ImportError as error:
        raise ImportError(f"evaluation on Ray needs ray, which is not installed: {RAY_EXTRA}") from error
    finally:
        if previous is None:
            os.environ.pop(LOOPBACK_ENV, None)
    return ray


def machine_cores() -> int:
    """The CPU cores this process may use (the default ``num_cpus`` of a local instance)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def connect(address: str | None = None, num_cpus: int | None = None, timeout_s: float = 10.0) -> bool:
    """Connect this process to Ray; reuses the connection it already has.

    Args:
        address: ``None`` (or ``"local"``): the Ray this process is connected to, else a new
            local instance that listens on 127.0.0.1 only, without the dashboard
            (``RAY_ADDRESS`` is not read: pass it here). Otherwise a running cluster: its head
            node's ``"host:port"`` (this machine must be one of its nodes), ``"ray://host:port"``
            (Ray Client) or ``"auto"``; joined, never started.
        num_cpus: CPUs of a new local instance (default: ``machine_cores()``); only without
            ``address``.
        timeout_s: how long to try the address's port before calling it unreachable.

    Returns:
        True when the Ray now connected to is a local instance this module started (by this
        call or an earlier one): the caller holds a share of it and gives it back with
        ``disconnect()``, which shuts the instance down with its last share.

    Raises:
        ImportError: ray is not installed.
        ConnectionError: the address cannot be reached or Ray cannot connect to it (named).
        RuntimeError: already connected to another cluster, or a local instance would not be
            loopback-only (``ray`` was imported before ``import_ray``).
        ValueError: a malformed address, or ``num_cpus`` with an address.
    """
    if address == "local":
        address = None
    if address is not None and num_cpus is not None:
        raise ValueError("num_cpus sizes a local Ray instance: it cannot be given with an address")
    if num_cpus is not None and int(num_cpus) < 1:
        raise ValueError(f"num_cpus must be >= 1, got {num_cpus}")
    ray = import_ray()
    with _SESSION.lock:
        if not ray.is_initialized():
            _SESSION.started, _SESSION.shares = False, 0
        if address is None:
            if not ray.is_initialized():
                _start_local(ray, machine_cores() if num_cpus is None else int(num_cpus))
        else:
            _join(ray, address, timeout_s)
        if _SESSION.started:
            _SESSION.shares += 1
        return _SESSION.started


def disconnect() -> bool:
    """Give back one share of the local instance ``connect`` started; the last share shuts it
    down. A Ray this module did not start (yours, a cluster) is never shut down.

    Returns:
        True when this call shut the local instance down.
    """
    with _SESSION.lock:
        if not _SESSION.started or _SESSION.shares == 0:
            return False
        _SESSION.shares -= 1
        if _SESSION.shares > 0:
            return False
        _SESSION.started = False
        import_ray().shutdown()
        return True


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return host == "localhost"


def _start_local(ray: ModuleType, num_cpus: int) -> None:
    """``ray.init`` of a new local instance on 127.0.0.1, without the dashboard."""
    node_ip = ray.util.get_node_ip_address()
    if not _is_loopback(node_ip):
        raise RuntimeError(f"a local Ray instance would listen on {node_ip}, not only on 127.0.0.1: ray was "
                           f"imported before dgtorch.distributed.import_ray() could set {LOOPBACK_ENV}=0. Set "
                           f"{LOOPBACK_ENV}=0 in the environment, or import ray through import_ray() first, or "
                           f"start Ray yourself (ray.init(...)) and it will be used as it is")
    # Ray runs its workers at niceness 15 by default, so that they yield to its own servers;
    # on a machine that also runs other work (another run, a test) that starved them: a
    # sweep's runs took 25x longer. The workers of a local instance run at the caller's 0.
    ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, _system_config={"worker_niceness": 0})
    _SESSION.started = True
    host = ray.get_runtime_context().gcs_address.rpartition(":")[0]
    if not _is_loopback(host):
        _SESSION.started = False
        ray.shutdown()
        raise RuntimeError(f"the local Ray instance listened on {host}, not 127.0.0.1; it was shut down")


def parse_address(address: str) -> tuple[str, int] | None:
    """``"host:port"`` or ``"ray://host:port"`` -> ``(host, port)``; ``"auto"`` -> None.

    Raises:
        ValueError: anything else.
    """
    text = address.strip()
    if text.startswith("ray://"):
        text = text[len("ray://"):]
    if text == "auto":
        return None
    host, colon, port = text.rpartition(":")
    if not colon or not host or not port.isdigit():
        raise ValueError(f"Ray address {address!r} is not 'host:port', 'ray://host:port' or 'auto'")
    return host.strip("[]"), int(port)


def _join(ray: ModuleType, address: str, timeout_s: float) -> None:
    """Connect to the cluster at ``address``, after checking that its port answers."""
    where = parse_address(address)
    if ray.is_initialized():
        current = ray.get_runtime_context().gcs_address
        if where is None or current == f"{where[0]}:{where[1]}":
            return
    if where is not None:
        try:
            socket.create_connection(where, timeout=timeout_s).close()
        except OSError as error:
            raise ConnectionError(f"cannot reach the Ray cluster at address {address!r}: {error} (is its head "
                                  f"node running, `ray start --head`, and is {where[0]}:{where[1]} reachable "
                                  f"from this machine, on a trusted network?)") from error
    if ray.is_initialized():
        raise RuntimeError(f"this process is already connected to Ray at {ray.get_runtime_context().gcs_address}, "
                           f"not {address!r}: pass address=None to use it, or ray.shutdown() first")
    try:
        ray.init(address=address)
    except Exception as error:  # noqa: BLE001 (Ray raises many kinds; all mean the same here)
        raise ConnectionError(f"connecting to the Ray cluster at address {address!r} failed: "
                              f"{type(error).__name__}: {error}") from error
