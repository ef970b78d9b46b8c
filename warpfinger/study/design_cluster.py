"""Where the designs of a study run, and how their results are kept.

In this process one after the other (``workers=0``), on an embedded Dask LocalCluster of
single-threaded worker processes, or on a running cluster by address. Tasks return their
files as bytes and the client writes them (no shared file system assumed): each file
atomically, then ``designs/<id>/design.json``, which marks the design finished. A rerun
skips the designs whose ``design.json`` holds their digest (resolved scene, source hash,
options) and redoes the others; a worker lost mid-design is rescheduled by Dask.
"""

from __future__ import annotations

from dataclasses import dataclass
import json
import math
from pathlib import Path
import sys
import time

import numpy as np

from warpfinger.run.cluster import check_versions as _check_versions, connect
from warpfinger.study import design as _design
from warpfinger.study.design import EVENT_TOPIC, Design, DesignError, StudyOptions

__all__ = ["Execution", "finished", "store", "run_designs", "check_versions"]

_DESIGN_JSON = "design.json"


# --- Execution --------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class Execution:
    """Where designs run.

    Attributes:
        workers: Processes of the embedded LocalCluster (one thread each); 0 runs every
            design in this process, one after the other.
        scheduler: ``tcp://HOST:PORT`` or a scheduler file of a running cluster.
        timeout_s: Wall-clock limit per design [s], None for none.
        retries: Reruns of a task that raised (a lost worker is rescheduled by Dask).
        dashboard: Start the LocalCluster's dashboard (and print its address).
    """

    workers: int = 1
    scheduler: str | None = None
    timeout_s: float | None = None
    retries: int = 2
    dashboard: bool = True


def finished(out: Path, design: Design) -> dict | None:
    """The stored result of ``design`` if it finished (ok or invalid) with this digest."""
    path = out / "designs" / design.id / _DESIGN_JSON
    try:
        stored = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if stored.get("digest") != design.digest or stored.get("status") not in ("ok", "invalid"):
        return None
    return stored


def store(out: Path, design: Design, result: dict) -> dict:
    """Write a design's files, then its design.json (the mark that it is finished)."""
    from warpfinger.run.atomic import write_bytes, write_text

    folder = out / "designs" / design.id
    (folder / _DESIGN_JSON).unlink(missing_ok=True)
    for rel, data in result["files"].items():
        write_bytes(folder / rel, data)
    for sub in ("run", "sweep"):   # files of an earlier attempt this result does not hold
        for path in sorted((folder / sub).rglob("*")) if (folder / sub).is_dir() else []:
            rel = path.relative_to(folder).as_posix()
            if path.is_file() and not path.name.startswith(".") and rel not in result["files"]:
                path.unlink()
    record = {"id": design.id, "digest": design.digest, "values": design.values,
              "status": result["status"], "message": result["message"],
              "metrics": result["metrics"], "wall_s": result["wall_s"],
              "source_hash": result.get("source_hash"), "overrides": list(design.overrides),
              "scene_toml": design.scene_toml}
    write_text(folder / _DESIGN_JSON, json.dumps(record, indent=2) + "\n")
    return record


def _task(design: Design, scene: tuple, options: StudyOptions) -> dict:
    name, path, text = scene
    return {"id": design.id, "digest": design.digest,
            "scene": (name, None if path is None else str(path), text),
            "overrides": list(design.overrides), "options": options.results_key()}


def _failed(design: Design, message: str, wall: float = math.nan) -> dict:
    return {"id": design.id, "digest": design.digest, "status": "failed", "message": message,
            "metrics": {}, "files": {}, "wall_s": wall}


class _Progress:
    """Designs done / running / failed and the time left, one line on each change."""

    def __init__(self, total: int, skipped: int, slots: int, stream):
        self.total, self.done, self.failed, self.invalid = total, skipped, 0, 0
        self.slots, self.stream, self.walls = max(slots, 1), stream, []
        self.start = time.perf_counter()

    def say(self, text: str) -> None:
        if self.stream is not None:
            self.stream.write(f"design: {text}\n")
            self.stream.flush()

    def finish(self, record: dict, running: int) -> None:
        self.done += 1
        self.failed += record["status"] == "failed"
        self.invalid += record["status"] == "invalid"
        if math.isfinite(record.get("wall_s", math.nan)):
            self.walls.append(record["wall_s"])
        left = self.total - self.done
        eta = ""
        if self.walls and left:
            eta = f", about {_duration(np.mean(self.walls) * left / self.slots)} left"
        self.say(f"{record['id']} {record['status']}"
                 + (f" ({record['message']})" if record["message"] else "")
                 + f"; {self.done}/{self.total} done, {running} running, {self.failed} failed, "
                 f"{self.invalid} invalid{eta}")


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def run_designs(out: Path, designs: list[Design], scene: tuple, options: StudyOptions,
                execution: Execution, *, stream=sys.stderr, on_result=None) -> dict:
    """Run every unfinished design, write each result as it arrives; return all records.

    Args:
        out: The study folder (``out/designs/<id>/``).
        scene: (name, path, TOML text) of the base scene.
        on_result: Called with the records so far after each design (writes designs.csv).

    Returns:
        ``{"records": {id: record}, "ran": [ids], "skipped": [ids], "dashboard": str|None}``.
    """
    records, todo = {}, []
    for d in designs:
        stored = finished(out, d)
        (records.__setitem__(d.id, stored) if stored else todo.append(d))
    skipped = [d for d in designs if d.id in records]
    progress = _Progress(len(designs), len(skipped), execution.workers or 1, stream)
    if skipped:
        progress.say(f"{len(skipped)} design(s) finished earlier, skipped: "
                     + " ".join(d.id for d in skipped))
    info = {"records": records, "ran": [d.id for d in todo], "skipped": [d.id for d in skipped],
            "dashboard": None}

    def accept(design: Design, result: dict, running: int) -> None:
        records[design.id] = store(out, design, result)
        progress.finish(records[design.id], running)
        if on_result is not None:
            on_result(records)

    if not todo:
        return info
    if execution.workers == 0 and execution.scheduler is None:
        for d in todo:
            accept(d, _serial(d, scene, options, execution.timeout_s), 0)
        return info
    with _connect(execution, stream) as client:
        info["dashboard"] = (_dashboard(client) if execution.dashboard
                             or execution.scheduler is not None else None)
        if info["dashboard"]:
            progress.say(f"dashboard {info['dashboard']}")
        progress.slots = max(1, sum(w.get("nthreads", 1) for w in
                                    client.scheduler_info()["workers"].values()))
        _dask(client, todo, scene, options, execution, accept)
    return info


def _serial(design: Design, scene: tuple, options: StudyOptions, timeout_s) -> dict:
    """One design in this process; ``timeout_s`` by SIGALRM where the platform has it.

    The alarm repeats every 50 ms until the design stops: an exception raised while a C
    callback or a finaliser runs is dropped by Python, and one alarm could be lost so.
    """
    import signal

    task = _task(design, scene, options)
    if not timeout_s or not hasattr(signal, "setitimer"):
        return _design.run_design(task)

    def expire(signum, frame):
        signal.setitimer(signal.ITIMER_REAL, 0.05)
        raise TimeoutError(f"timed out after {timeout_s:g} s")

    old = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, timeout_s)
    try:
        return _design.run_design(task)
    except TimeoutError as exc:   # raised outside the task's own guard (say, meshing)
        signal.setitimer(signal.ITIMER_REAL, 0)
        return _failed(design, str(exc), timeout_s)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _connect(execution: Execution, stream):
    """The study's Dask client (``warpfinger.run.cluster.connect``), errors as DesignError."""
    return connect(execution.workers, execution.scheduler, dashboard=execution.dashboard,
                   error=DesignError, here=_design.source_hash())


def check_versions(client) -> None:
    """Refuse workers whose warpfinger source differs from the client's (one line)."""
    _check_versions(client, _design.source_hash(), DesignError)


def _dashboard(client) -> str | None:
    try:
        return client.dashboard_link if client.scheduler_info().get("services", {}).get(
            "dashboard") else None
    except Exception:   # no dashboard service
        return None


def _dask(client, todo: list[Design], scene: tuple, options: StudyOptions,
          execution: Execution, accept) -> None:
    """Submit every design, take results as they finish, enforce the timeout."""
    from distributed import wait

    futures = {}
    for d in todo:
        f = client.submit(_design.run_design, _task(d, scene, options),
                          key=f"design-{d.id}-{d.digest}", retries=execution.retries,
                          pure=False)
        futures[f] = d
    started: dict[str, tuple[float, str]] = {}
    pending = set(futures)
    while pending:
        try:
            done, rest = wait(list(pending), timeout=1.0, return_when="FIRST_COMPLETED")
        except TimeoutError:   # nothing finished within the second
            done, rest = (), pending
        pending = set(rest)
        for event_time, msg in client.get_events(EVENT_TOPIC):
            if isinstance(msg, dict) and msg.get("id"):
                started[msg["id"]] = (msg["start"], msg["worker"])
        running = sum(1 for f in pending if futures[f].id in started)
        for f in done:
            accept(futures[f], _result_of(f, futures[f]), running)
        if execution.timeout_s:
            _expire(client, futures, pending, started, execution.timeout_s, accept)


def _result_of(future, design: Design) -> dict:
    try:
        return future.result()
    except Exception as exc:   # KilledWorker (lost too often), or a task that kept raising
        return _failed(design, f"{type(exc).__name__}: {exc}")


def _expire(client, futures, pending: set, started: dict, timeout_s: float, accept) -> None:
    """Cancel designs running past ``timeout_s`` and restart their workers (a running
    Python task cannot be stopped otherwise)."""
    now = time.time()
    for f in list(pending):
        d = futures[f]
        if d.id in started and now - started[d.id][0] > timeout_s and f.status == "pending":
            client.cancel(f)
            try:
                client.restart_workers([started[d.id][1]])
            except Exception:   # the worker may have gone already
                pass
            pending.discard(f)
            accept(d, _failed(d, f"timed out after {timeout_s:g} s", now - started[d.id][0]),
                   len(pending))
