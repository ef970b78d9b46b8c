"""The distributed engine parallel work runs on: Dask's ``distributed``.

``simulate``'s cases side by side, ``reproduce`` (which simulates through it) and
``design`` use one executor: an embedded ``LocalCluster`` of single-threaded worker
processes by default, or a running cluster by address (``tcp://HOST:PORT``) or
scheduler file. Workers must run the client's warpfinger source (:func:`check_versions`);
results come back to the client, which writes every file.
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

from warpfinger.errors import WarpfingerError

__all__ = ["ClusterError", "connect", "check_versions", "source_hash"]


class ClusterError(WarpfingerError):
    """A cluster that cannot be reached or runs other warpfinger source."""


@functools.lru_cache(maxsize=1)
def source_hash() -> str:
    """SHA-256 over warpfinger's source files (package, kernels, scenes), names included.

    Computed once per process, so one job compares every worker against one version.
    """
    import importlib.util

    roots = [("warpfinger", Path(__file__).resolve().parents[1])]
    for name in ("warpfinger.kernels", "warpfinger.scenes"):
        spec = importlib.util.find_spec(name)
        for loc in (spec.submodule_search_locations or []) if spec else []:
            if Path(loc).resolve() != roots[0][1] / name.split(".")[1]:
                roots.append((name.replace(".", "/"), Path(loc).resolve()))
    h = hashlib.sha256()
    for label, root in roots:
        for path in sorted(root.rglob("*")):
            if path.suffix in (".py", ".toml") and "__pycache__" not in path.parts:
                h.update(f"{label}/{path.relative_to(root).as_posix()}\0".encode())
                h.update(path.read_bytes() + b"\0")
    return h.hexdigest()


def _worker_hash() -> str:
    from warpfinger.run.cluster import source_hash as worker_source_hash

    return worker_source_hash()


def check_versions(client, here: str | None = None, error=ClusterError) -> None:
    """Refuse workers whose warpfinger source differs from ``here`` (the client's) with one
    line, raising ``error``; the client is closed first."""
    here = source_hash() if here is None else here
    try:
        hashes = client.run(_worker_hash)
    except Exception as exc:   # a worker without warpfinger fails to import the function
        client.close()
        raise error(f"the workers cannot run warpfinger ({type(exc).__name__}: {exc}): "
                    "install the same warpfinger on every worker") from None
    bad = {addr: h for addr, h in hashes.items() if h != here}
    if bad:
        addr, h = min(bad.items())
        client.close()
        raise error(f"worker {addr} runs other warpfinger source (hash {h[:12]}, here "
                    f"{here[:12]}; {len(bad)} of {len(hashes)} workers differ): install "
                    "the same version on every worker")


class connect:
    """A Dask client, as a context manager: to ``scheduler`` (an address or a scheduler
    file), else to a new LocalCluster of ``workers`` single-threaded processes, closed on
    exit.

    Args:
        workers: LocalCluster size (ignored with ``scheduler``).
        scheduler: ``tcp://HOST:PORT`` or the path of a scheduler file, or None.
        dashboard: Start the LocalCluster's dashboard.
        error: The exception class for an unreachable cluster or other workers' source.
        here: The source hash workers must match (default :func:`source_hash`).
    """

    def __init__(self, workers: int = 1, scheduler: str | None = None, *,
                 dashboard: bool = False, error=ClusterError, here: str | None = None):
        self.workers, self.scheduler, self.dashboard = workers, scheduler, dashboard
        self.error, self.here = error, here
        self.cluster = self.client = None

    def __enter__(self):
        import dask
        from distributed import Client, LocalCluster

        try:
            if self.scheduler is not None:
                if Path(self.scheduler).is_file():
                    self.client = Client(scheduler_file=self.scheduler, timeout="20s")
                else:
                    self.client = Client(self.scheduler, timeout="20s")
                self.client.wait_for_workers(1, timeout=60)
            else:
                # One task per worker at a time: none waits behind another on a busy worker.
                with dask.config.set({"distributed.scheduler.worker-saturation": 1.0}):
                    self.cluster = LocalCluster(
                        n_workers=self.workers, threads_per_worker=1, processes=True,
                        dashboard_address=":0" if self.dashboard else None,
                        silence_logs=40)
                self.client = Client(self.cluster)
        except (OSError, TimeoutError) as exc:
            self.__exit__(None, None, None)
            where = self.scheduler or "a local cluster"
            raise self.error(f"cannot reach {where}: {exc}") from None
        try:
            check_versions(self.client, self.here, self.error)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self.client

    def __exit__(self, *exc):
        for thing in (self.client, self.cluster):
            if thing is not None:
                try:
                    thing.close()
                except Exception:   # closing after a failure must not hide it
                    pass
        return False
