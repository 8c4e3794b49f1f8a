"""Where the work of an experiment matrix or a training sweep runs: here, or on Ray.

Who does what: the caller (``testbed.drive.experiment``, ``testbed.rl.sweep``) cuts its work
into :class:`Task` s, each a module-level function and its arguments with the CPUs it needs,
and hands them to an executor; the executor runs them and calls the caller's ``on_result``
in the caller's thread as each one ends, so every result is written by one process, the
driver, in one place (the matrix's ``cells/*.jsonl``, a sweep's run folders).

- ``local`` (the default): a pool of worker processes or threads on this machine, ``workers``
  at a time (``--workers`` / ``--jobs``), or the caller's own thread. Its tasks share the
  driver's file system: they write their results where the driver reads them.
- ``ray``: each task is a Ray task (``ray.remote`` with its ``num_cpus``), on a local Ray
  instance started here or on the cluster at ``address``. Its tasks may run on another host:
  what they make comes back as their return value (:func:`pack_folder` for a folder), never
  through a path the driver and the worker would have to share. A task whose worker died is
  run again by Ray (``max_retries``); the caller's results are keyed, so a task run twice is
  counted once. Ray is the optional extra ``cluster``; without it, ``--executor ray`` is one
  line naming what to install.

Ctrl-C (or SIGTERM) in the driver stops both the same way: queued tasks never start, running
ones are asked to stop (a local pool by the caller's ``abort``; Ray by ``ray.cancel``, which
raises KeyboardInterrupt inside the task, as Ctrl-C does in a process of its own), and the
driver waits for them to end before it re-raises, so what finished is kept and nothing runs on.
"""

from __future__ import annotations

import concurrent.futures as cf
import io
import logging
import multiprocessing as mp
import os
import signal
import tarfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from testbed.errors import UserError
from testbed.extras import MissingExtra, install_hint
from testbed.interrupts import StopSignals

__all__ = ["EXECUTORS", "Task", "Executor", "LocalExecutor", "RayExecutor", "make_executor", "pack_folder",
           "unpack_folder", "require_ray"]

EXECUTORS = ("local", "ray")
#: seconds between two looks at the running tasks (the caller's progress ``tick`` runs as often)
POLL_S = 0.5
#: seconds cancelled tasks have to unwind (a networked test stops its ``ldt run``: up to a minute) before the
#: driver gives up waiting on them
STOP_GRACE_S = 75.0
#: how often Ray runs a task again whose worker died (a killed process, a lost node); an exception the task
#: raised itself is not retried: it is the caller's to log or raise, as with the local executor
MAX_RETRIES = 3


@dataclass(frozen=True)
class Task:
    """One unit of work: ``fn(*args)`` in a worker, needing ``num_cpus`` cores for itself."""

    key: str
    """Names the task in errors and in Ray's task list; unique within one ``run``."""
    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()
    num_cpus: float = 1.0
    stream: bool = False
    """``fn`` is a generator: each value it yields is a result of its own (``on_result`` per value). Ray
    streams them back as they come (a Ray generator task); a local pool hands them over at the task's end."""


OnResult = Callable[[Task, Any], None]
OnError = Callable[[Task, BaseException], None]


class Executor:
    """Runs tasks and hands each one's return value to ``on_result`` in the calling thread as it ends."""

    kind: str = ""
    #: True when a task may run on another host: it must return what it makes, not leave it on a path
    remote: bool = False

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def put(self, value: Any) -> Any:
        """``value`` as a task argument shared by many tasks (Ray: stored once in its object store)."""
        return value

    def run(self, tasks: Sequence[Task], on_result: OnResult, tick: Callable[[], None] | None = None,
            on_error: OnError | None = None, on_start: Callable[[Task], None] | None = None) -> None:
        """Run every task; ``on_result(task, value)`` for each as it ends, ``tick()`` every ``POLL_S``.

        A task that raised: ``on_error(task, exc)`` when given (the others go on), else the other
        tasks are stopped and the exception is raised here. ``on_start(task)``: before a task starts,
        where the executor knows it (the inline pool)."""
        raise NotImplementedError


class LocalExecutor(Executor):
    """This machine: ``workers`` spawned processes (``pool="process"``), threads (``"thread"``), or the
    calling thread itself (``"inline"``: Ctrl-C reaches the task directly).

    ``initializer(*initargs)`` sets up each worker process. On a stop, ``abort()`` is called first
    (the caller's way to tell its running tasks: an event they watch), then, with
    ``terminate_grace_s``, the worker processes get SIGTERM and, that many seconds later, SIGKILL."""

    kind = "local"

    def __init__(self, workers: int, pool: str = "process", initializer: Callable[..., None] | None = None,
                 initargs: tuple[Any, ...] = (), abort: Callable[[], None] | None = None,
                 terminate_grace_s: float | None = None, poll_s: float = POLL_S) -> None:
        if pool not in ("process", "thread", "inline"):
            raise ValueError(f"pool {pool!r}: process, thread or inline")
        self.workers, self.pool, self.initializer, self.initargs = workers, pool, initializer, initargs
        self.abort, self.terminate_grace_s, self.poll_s = abort, terminate_grace_s, poll_s

    def run(self, tasks: Sequence[Task], on_result: OnResult, tick: Callable[[], None] | None = None,
            on_error: OnError | None = None, on_start: Callable[[Task], None] | None = None) -> None:
        if not tasks:
            return
        if self.pool == "inline":
            for t in tasks:
                if on_start is not None:
                    on_start(t)
                try:
                    value = t.fn(*t.args)
                    for v in (value if t.stream else (value,)):
                        on_result(t, v)
                except Exception as exc:  # noqa: BLE001 - the caller's on_error decides
                    if on_error is None:
                        raise
                    on_error(t, exc)
                if tick is not None:
                    tick()
            return
        n = min(self.workers, len(tasks))
        if self.pool == "process":
            pool: cf.Executor = cf.ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn"),
                                                       initializer=self.initializer, initargs=self.initargs)
        else:
            pool = cf.ThreadPoolExecutor(max_workers=n, thread_name_prefix="task")
        stop_signals = StopSignals(signal.SIGTERM).install()  # `kill` stops the tasks as Ctrl-C does
        futures: dict[cf.Future, Task] = {}
        try:
            futures = {(pool.submit(_drain, t.fn, t.args) if t.stream else pool.submit(t.fn, *t.args)): t
                       for t in tasks}
            pending = set(futures)
            while pending:
                finished, pending = cf.wait(pending, timeout=self.poll_s, return_when=cf.FIRST_COMPLETED)
                for f in finished:
                    exc = f.exception()
                    if exc is None:
                        t = futures[f]
                        for v in (f.result() if t.stream else (f.result(),)):
                            on_result(t, v)
                    elif on_error is not None and isinstance(exc, Exception):
                        on_error(futures[f], exc)
                    else:
                        raise exc
                if tick is not None:
                    tick()
        except BaseException:
            self._stop(pool, futures)
            raise
        finally:
            stop_signals.restore()
        pool.shutdown(wait=True)

    def _stop(self, pool: cf.Executor, futures: dict[cf.Future, Task]) -> None:
        procs = list((getattr(pool, "_processes", None) or {}).values())
        for f in futures:  # queued tasks never start (before the running ones are told: none takes their place)
            f.cancel()
        if self.abort is not None:
            self.abort()  # running tasks end after their current step
        if self.terminate_grace_s is not None:
            for proc in procs:
                proc.terminate()
            for proc in procs:  # a worker deaf to SIGTERM (stuck in C code) does not hold the stop
                proc.join(timeout=self.terminate_grace_s)
                if proc.is_alive():
                    proc.kill()
        pool.shutdown(wait=True, cancel_futures=True)


def _drain(fn: Callable[..., Any], args: tuple[Any, ...]) -> list[Any]:
    """A stream task in a local worker process: its values as one list (a generator cannot travel back)."""
    return list(fn(*args))


def require_ray(command: str = "--executor ray") -> Any:
    """The ``ray`` module, or :class:`MissingExtra`: one line naming the extra to install."""
    try:
        import ray
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] != "ray":
            raise
        raise MissingExtra(f"{command} needs the 'cluster' extra (ray not installed): "
                           f"{install_hint('cluster')}") from None
    return ray


def _call(fn: Callable[..., Any], args: tuple[Any, ...]) -> Any:
    """What every Ray task runs: the task's own function (one remote function for all of them); an argument
    stored with :meth:`Executor.put` arrives as its value (Ray resolves only top-level references itself)."""
    import ray

    return fn(*(ray.get(a) if isinstance(a, ray.ObjectRef) else a for a in args))


def _call_stream(fn: Callable[..., Any], args: tuple[Any, ...]) -> Any:
    """``_call`` for a stream task: a generator, so Ray runs it as a generator task, each value sent on yield."""
    import ray

    # a plain loop, not ``yield from``: Ray drives this generator with send(), which a mere iterator lacks
    for value in fn(*(ray.get(a) if isinstance(a, ray.ObjectRef) else a for a in args)):  # noqa: UP028
        yield value


class RayExecutor(Executor):
    """Ray: the cluster at ``address`` (``ray://host:10001``, ``host:6379``, ``auto``), or a local instance
    of ``num_cpus`` CPUs started here (None: this machine's cores) and shut down on exit. A Ray
    connection the process already has (``ray.is_initialized()``) is used and left open.

    ``temp_dir``: the local instance's session folder (Ray's ``_temp_dir``; its default is
    ``/tmp/ray``). Every node needs the same ldt-testbed installed (its workers import the task
    functions by name); a local instance's workers get this interpreter's import path."""

    kind = "ray"
    remote = True

    def __init__(self, address: str | None = None, num_cpus: int | None = None, max_retries: int = MAX_RETRIES,
                 temp_dir: str | Path | None = None, poll_s: float = POLL_S, stop_grace_s: float = STOP_GRACE_S
                 ) -> None:
        self.address, self.num_cpus, self.max_retries = address, num_cpus, max_retries
        self.temp_dir = None if temp_dir is None else str(temp_dir)
        self.poll_s, self.stop_grace_s = poll_s, stop_grace_s
        self._ray: Any = None
        self._owns = False

    def __enter__(self) -> RayExecutor:
        ray = self._ray = require_ray()
        if not ray.is_initialized():
            import testbed

            # a local instance's workers import the task functions as this interpreter does (a checkout
            # without an install included); on a cluster, each node's own install does
            path = os.pathsep.join(p for p in (str(Path(testbed.__file__).resolve().parents[1]),
                                               os.environ.get("PYTHONPATH", "")) if p)
            kw: dict[str, Any] = {"include_dashboard": False, "logging_level": logging.WARNING,
                                  "log_to_driver": False}
            if self.address is None:
                kw |= {"num_cpus": self.num_cpus, "runtime_env": {"env_vars": {"PYTHONPATH": path}}}
                if self.temp_dir is not None:
                    kw["_temp_dir"] = self.temp_dir
            try:
                ray.init(address=self.address, **kw)
            except ConnectionError as exc:
                raise UserError(f"--address {self.address}: no Ray cluster there ({exc})") from None
            self._owns = True
        return self

    def __exit__(self, *exc: object) -> None:
        if self._owns and self._ray is not None:
            self._ray.shutdown()
            self._owns = False

    def put(self, value: Any) -> Any:
        return self._ray.put(value)

    def largest_node_cpus(self) -> float:
        """The CPUs of the largest live node: a task needing more can never be placed."""
        return max((float(n.get("Resources", {}).get("CPU", 0.0)) for n in self._ray.nodes() if n.get("Alive")),
                   default=0.0)

    def run(self, tasks: Sequence[Task], on_result: OnResult, tick: Callable[[], None] | None = None,
            on_error: OnError | None = None, on_start: Callable[[Task], None] | None = None) -> None:
        if not tasks:
            return
        ray = self._ray
        most = self.largest_node_cpus()
        big = max(tasks, key=lambda t: t.num_cpus)
        if 0 < most < big.num_cpus:
            # Ray would queue it for ever, waiting for a node that large (a cluster of no CPU yet, an
            # autoscaling one whose head does no work, is left to add nodes)
            raise UserError(f"task {big.key} needs {big.num_cpus:g} CPUs; the largest node of the Ray cluster has "
                            f"{most:g} (give a smaller --cpus-per-test, or a cluster with larger nodes)")
        plain, stream = ray.remote(_call), ray.remote(_call_stream)
        refs = {(stream if t.stream else plain).options(num_cpus=t.num_cpus, max_retries=self.max_retries,
                                                        retry_exceptions=False, name=t.key).remote(t.fn, t.args): t
                for t in tasks}
        stop_signals = StopSignals(signal.SIGTERM).install()
        try:
            while refs:
                ready, _ = ray.wait(list(refs), num_returns=1, timeout=self.poll_s)
                if ready:  # and every other one done by now
                    ready, _ = ray.wait(list(refs), num_returns=len(refs), timeout=0)
                for ref in ready:
                    t = refs[ref]
                    if t.stream:  # a generator: its next value is there, or its end
                        try:
                            item = next(ref)
                        except StopIteration:
                            refs.pop(ref)
                            continue
                    else:
                        refs.pop(ref)
                        item = ref
                    try:
                        value = ray.get(item)
                    except ray.exceptions.RayError as exc:
                        refs.pop(ref, None)
                        err = _cause(ray, exc, t, self.max_retries)
                        if on_error is None or not isinstance(err, Exception):
                            raise err from None
                        on_error(t, err)
                    else:
                        on_result(t, value)
                if tick is not None:
                    tick()
        except BaseException:
            for ref in refs:  # queued: never started; running: KeyboardInterrupt inside the task
                ray.cancel(ref, force=False)
            if refs:
                ray.wait(list(refs), num_returns=len(refs), timeout=self.stop_grace_s)
            raise
        finally:
            stop_signals.restore()


def _cause(ray: Any, exc: BaseException, task: Task, retries: int) -> BaseException:
    """The exception a Ray task raised itself (a UserError stays one line), or one naming a lost task."""
    if isinstance(exc, ray.exceptions.RayTaskError) and exc.cause is not None:
        return exc.cause
    if isinstance(exc, ray.exceptions.TaskCancelledError):
        return KeyboardInterrupt(f"task {task.key} cancelled")
    return UserError(f"task {task.key}: lost {retries + 1} times on the Ray cluster ({type(exc).__name__}: "
                     f"{str(exc).splitlines()[0] if str(exc) else ''})")


def make_executor(kind: str, workers: int, address: str | None = None, **local: Any) -> Executor:
    """``--executor KIND``: ``local`` with ``workers`` side by side (``local``: LocalExecutor's options), or
    ``ray`` at ``address`` (None: a local instance of this machine's cores; on Ray, what runs side by side
    is what the CPUs the tasks declare allow, not ``workers``)."""
    if kind not in EXECUTORS:
        raise UserError(f"--executor {kind!r}: allowed: {', '.join(EXECUTORS)}")
    if kind == "local":
        if address is not None:
            raise UserError("--address applies to --executor ray only")
        return LocalExecutor(workers, **local)
    require_ray()
    return RayExecutor(address=address)


def pack_folder(folder: str | Path) -> bytes:
    """``folder``'s files as a gzipped tar (the names relative to it): how a remote task's folder travels."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        tar.add(str(folder), arcname=".")
    return buf.getvalue()


def unpack_folder(data: bytes, dest: str | Path) -> Path:
    """:func:`pack_folder`'s bytes into ``dest`` (made). Only plain files and folders inside ``dest`` are
    written: a member naming ``..`` or an absolute path, a link or a device is refused before anything is
    written (and tarfile's ``data`` filter stands behind that)."""
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    try:
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
            for m in tar.getmembers():
                parts = PurePosixPath(m.name).parts
                if m.name.startswith("/") or ".." in parts or not (m.isfile() or m.isdir()):
                    raise tarfile.TarError(f"member {m.name!r}: only files and folders inside it")
            tar.extractall(dest, filter="data")
    except (tarfile.TarError, OSError) as exc:
        raise UserError(f"{dest}: a task's folder could not be unpacked ({exc})") from None
    return dest
