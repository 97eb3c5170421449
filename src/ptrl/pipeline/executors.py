"""Where the pipeline's tasks run: `local` (this process, or a pool of spawned processes) or `ray`.

A task is a module-level function of `ptrl.pipeline.tasks` with picklable arguments. It reads and
writes only the run folder, through the stage cache, so it may run in any process on any machine
that sees that folder. Both executors treat failures alike:
- a task whose process dies (SIGKILL, out of memory, a lost node) is run again, at most `retries`
  times, and resumes from the stage's checkpoint;
- a Python exception inside a task is not retried (it would fail again), and neither is dying
  one time too many: both come back as a failed `Outcome` with the error text, and the other
  tasks go on;
- a ptrl error (a bad config, a bad file) stops the job at once, since every task would hit it.
"""
from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import multiprocessing as mp
import secrets
import socket
import sys
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any, Protocol

from tqdm.auto import tqdm

from ptrl.errors import ConfigError, PtrlError

__all__ = ["EXECUTORS", "Executor", "LocalExecutor", "Outcome", "RayExecutor", "Task", "make_executor"]

EXECUTORS = ("local", "ray")


@dataclasses.dataclass
class Task:
    """One unit of work: `fn(*args)`, and what it needs of a machine (Ray's resource requests)."""

    name: str  # shown in progress lines, e.g. "pt/seed0"
    fn: Callable[..., Any]
    args: tuple
    cpus: float = 1
    gpus: float = 0


@dataclasses.dataclass
class Outcome:
    """What became of a task: its value, or the error of its last attempt."""

    name: str
    value: Any = None
    error: str | None = None
    attempts: int = 1

    @property
    def ok(self) -> bool:
        return self.error is None


class Executor(Protocol):
    """Runs tasks and returns one Outcome per task, in order."""

    name: str

    def run(self, tasks: Sequence[Task], desc: str) -> list[Outcome]: ...


def make_executor(name: str, *, workers: int = 1, address: str | None = None, retries: int = 1,
                  log: Callable[[str], None] | None = None) -> Executor:
    """`local` (`workers` processes) or `ray` (a cluster at `address`, "auto", or a new local one)."""
    if name == "local":
        if address:
            raise ConfigError("--address is for the ray executor", field="--address", found=address,
                              expected="--executor ray")
        return LocalExecutor(workers, retries, log)
    if name == "ray":
        return RayExecutor(address, retries, log=log)
    raise ConfigError("unknown executor", field="--executor", found=repr(name), expected=" or ".join(EXECUTORS))


def _say(log: Callable[[str], None] | None) -> Callable[[str], None]:
    return log or (lambda msg: print(msg, file=sys.stderr, flush=True))


def _bar(total: int, desc: str) -> Any:
    return tqdm(total=total, desc=desc, unit="task", dynamic_ncols=True) if sys.stderr.isatty() else None


# ---------------------------------------------------------------------------------------- local
class LocalExecutor:
    """This machine: tasks in this process (one worker, or a single task), else in `workers` spawned
    processes, longest first (the order given). A worker that dies breaks its whole pool, so the
    unfinished tasks then run again, each in a pool of its own."""

    name = "local"

    def __init__(self, workers: int = 1, retries: int = 1, log: Callable[[str], None] | None = None) -> None:
        self.workers, self.retries, self.log = max(1, int(workers)), int(retries), _say(log)

    def run(self, tasks: Sequence[Task], desc: str) -> list[Outcome]:
        if not tasks:
            return []
        if self.workers == 1 or len(tasks) == 1:
            return [self._inline(t) for t in tasks]
        outcomes: list[Outcome | None] = [None] * len(tasks)
        attempts = [0] * len(tasks)
        todo = list(range(len(tasks)))
        bar = _bar(len(tasks), desc)
        try:
            todo = self._pool_round(tasks, todo, attempts, outcomes, bar)
            while todo:  # after a worker died, rerun each task alone: one that kills its worker harms no other
                todo = [j for i in todo for j in self._pool_round(tasks, [i], attempts, outcomes, bar)]
        finally:
            if bar is not None:
                bar.close()
        return outcomes  # type: ignore[return-value]

    def _inline(self, task: Task) -> Outcome:
        try:
            return Outcome(task.name, task.fn(*task.args, log=self.log))
        except PtrlError:
            raise
        except Exception:  # noqa: BLE001  (reported as the task's failure; the other tasks go on)
            self.log(f"[{task.name}] failed:\n{traceback.format_exc()}")
            return Outcome(task.name, error=traceback.format_exc())

    def _pool_round(self, tasks: Sequence[Task], todo: list[int], attempts: list[int],
                    outcomes: list[Outcome | None], bar: Any) -> list[int]:
        """Submit `todo` to a fresh pool; return the tasks to run again (their worker died)."""
        again: list[int] = []
        with cf.ProcessPoolExecutor(max_workers=min(self.workers, len(todo)),
                                    mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(tasks[i].fn, *tasks[i].args): i for i in todo}
            for i in todo:
                attempts[i] += 1
            for fut in cf.as_completed(futures):
                i = futures[fut]
                try:
                    outcomes[i] = Outcome(tasks[i].name, fut.result(), attempts=attempts[i])
                except PtrlError:
                    for f in futures:
                        f.cancel()
                    raise
                except BrokenProcessPool:  # a worker died (SIGKILL, OOM): every unfinished task of this pool
                    if attempts[i] <= self.retries:
                        again.append(i)
                        self.log(f"[{tasks[i].name}] its worker process died; running it again "
                                 f"(attempt {attempts[i] + 1} of {self.retries + 1})")
                        continue
                    outcomes[i] = Outcome(tasks[i].name, error="its worker process died (killed or out of memory) "
                                          f"{attempts[i]} times", attempts=attempts[i])
                except Exception as exc:  # noqa: BLE001
                    text = "".join(traceback.format_exception(exc))
                    self.log(f"[{tasks[i].name}] failed:\n{text}")
                    outcomes[i] = Outcome(tasks[i].name, error=text, attempts=attempts[i])
                if bar is not None:
                    bar.update(1)
        return sorted(again)


# ---------------------------------------------------------------------------------------- ray
class RayExecutor:
    """A Ray cluster: `address` "auto" or "host:port" joins a running one, None starts a local one.

    Every task is a Ray task with the task's CPU/GPU requests, retried by Ray `retries` times when
    its worker dies. The run folder must be on a filesystem that every node mounts at the same path;
    `check_run_dir` proves that before anything runs (docs/pipeline.md, "Running on Ray").
    """

    name = "ray"

    def __init__(self, address: str | None = None, retries: int = 1, *, num_cpus: int | None = None,
                 log: Callable[[str], None] | None = None) -> None:
        try:
            import ray
        except ImportError:
            raise ConfigError("the ray executor needs Ray, an optional extra", field="--executor",
                              expected="pip install -e '.[ray]' (make venv installs it)") from None
        self.ray, self.retries, self.log = ray, int(retries), _say(log)
        if not ray.is_initialized():
            ctx = ray.init(address=address, num_cpus=num_cpus if address is None else None,
                           ignore_reinit_error=True, log_to_driver=True, configure_logging=False)
            url = getattr(ctx, "dashboard_url", None)
            where = f"cluster at {address}" if address else "a local Ray instance"
            self.log(f"ray: {where}, {int(ray.cluster_resources().get('CPU', 0))} CPUs, "
                     f"{int(ray.cluster_resources().get('GPU', 0))} GPUs"
                     + (f"; dashboard: http://{url}" if url else ""))

    def check_run_dir(self, run_dir: Path) -> None:
        """Fail now, with a clear message, if some node cannot see the run folder."""
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        token = secrets.token_hex(8)
        probe_file = Path(run_dir) / ".executor-check"
        probe_file.write_text(token)
        probe = self.ray.remote(_probe_run_dir)
        refs = {node["NodeManagerAddress"]: probe.options(
            num_cpus=0, scheduling_strategy=NodeAffinitySchedulingStrategy(node["NodeID"], soft=False)
        ).remote(str(probe_file), token) for node in self.ray.nodes() if node.get("Alive")}
        blind = [f"{addr} ({host})" for addr, (seen, host) in
                 zip(refs, self.ray.get(list(refs.values()))) if not seen]
        probe_file.unlink(missing_ok=True)
        if blind:
            raise ConfigError("the run folder is not visible from every Ray node", file=run_dir,
                              found=f"not seen on {', '.join(blind)}",
                              expected="a run folder on a filesystem all nodes mount at the same path "
                                       "(NFS, a cluster filesystem), or --executor local")

    def _fit(self, task: Task) -> tuple[float, float]:
        """The task's (CPUs, GPUs), capped at the largest node (a request no node meets would wait forever)."""
        nodes = [n.get("Resources", {}) for n in self.ray.nodes() if n.get("Alive")]
        cpus = min(task.cpus, max((r.get("CPU", 0) for r in nodes), default=1) or 1)
        if task.gpus and not any(r.get("GPU", 0) >= task.gpus for r in nodes):
            raise ConfigError("a task asks for a GPU but no Ray node has one", field="device", found=task.name,
                              expected="a cluster with GPU nodes, or device = 'cpu'")
        return cpus, task.gpus

    def run(self, tasks: Sequence[Task], desc: str) -> list[Outcome]:
        ray = self.ray
        remote = ray.remote(_call)
        refs = []
        for t in tasks:
            cpus, gpus = self._fit(t)
            refs.append(remote.options(num_cpus=cpus, num_gpus=gpus, max_retries=self.retries, retry_exceptions=False,
                                       name=t.name).remote(t.fn, t.args))
        index = {ref: i for i, ref in enumerate(refs)}
        outcomes: list[Outcome | None] = [None] * len(tasks)
        bar = _bar(len(tasks), desc)
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                i = index[done[0]]
                outcomes[i] = self._collect(tasks[i], done[0])
                if bar is not None:
                    bar.update(1)
        except PtrlError:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
        finally:
            if bar is not None:
                bar.close()
        return outcomes  # type: ignore[return-value]

    def _collect(self, task: Task, ref: Any) -> Outcome:
        try:
            return Outcome(task.name, self.ray.get(ref))
        except self.ray.exceptions.RayTaskError as exc:  # a Python exception inside the task
            cause = getattr(exc, "cause", None)
            if isinstance(cause, PtrlError):
                raise cause from None
            self.log(f"[{task.name}] failed:\n{exc}")
            return Outcome(task.name, error=str(exc))
        except self.ray.exceptions.RayError as exc:  # its worker or node died more than `retries` times
            text = f"{type(exc).__name__}: {exc}"
            self.log(f"[{task.name}] failed after {self.retries + 1} attempts: {text}")
            return Outcome(task.name, error=text, attempts=self.retries + 1)

    def shutdown(self) -> None:
        self.ray.shutdown()


def _call(fn: Callable[..., Any], args: tuple) -> Any:
    return fn(*args)


def _probe_run_dir(path: str, token: str) -> tuple[bool, str]:
    try:
        seen = Path(path).read_text() == token
    except OSError:
        seen = False
    return seen, socket.gethostname()
