"""Worker processes that hold shared data, and whether spawning them is safe here.

`SharedWorkers(function, shared, count)` spawns `count` processes, sends each
one `shared` once (the selection's folds: megabytes of histograms) and then
runs ``function(shared, *job)`` for the jobs of `map`, in parallel. What a
worker holds lives in its own loop, not in a module global, so two selections
in one process never see each other's folds.

Spawn, never fork: the trainer service fits in a worker it spawned after its
zenoh session opened, and a fork would copy that session's threads. A spawned
child first imports the parent's main script again (as ``__mp_main__``);
`can_spawn` says whether that is harmless.
"""

from __future__ import annotations

import ast
import contextlib
import multiprocessing
import os
import sys
import threading
import time
import tokenize
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.connection import Connection, wait
from types import FrameType, ModuleType
from typing import Any

from threadpoolctl import threadpool_limits

JOIN_S = 10.0  # a closing worker finishes its job in hand: then it is stopped


def can_spawn() -> bool:
    """Whether spawned children can import ``__main__`` again without redoing the caller's work.

    A script that calls the fit at its top level, outside an
    ``if __name__ == "__main__":`` block, would be run again by every child:
    each would fit the data itself, and its own pool would refuse to start
    (multiprocessing's bootstrapping RuntimeError) while the parent waits.
    Safe: a main module without a file (a notebook, ``python -c``, a REPL), a
    main module not running its top level (a spawned child, a finished
    script), or the call made from inside the ``__main__`` block.
    """
    main = sys.modules.get("__main__")
    if main is None or getattr(main, "__file__", None) is None:
        return True
    frame = _main_frame(main)
    if frame is None:
        return True
    return inside_main_block(frame.f_code.co_filename, frame.f_lineno)


def _main_frame(main: ModuleType) -> FrameType | None:
    """The frame running the main module's top level, if the main thread is in it (the
    fit may be called from another thread that the script started)."""
    frame = sys._current_frames().get(threading.main_thread().ident or -1)
    while frame is not None:
        if frame.f_globals is main.__dict__ and frame.f_code.co_name == "<module>":
            return frame
        frame = frame.f_back
    return None


def inside_main_block(path: str, line: int) -> bool:
    """Whether `line` of the Python file `path` lies in a top-level
    ``if __name__ == "__main__":`` block (an unreadable file: no)."""
    try:
        with tokenize.open(path) as source:
            tree = ast.parse(source.read())
    except (OSError, SyntaxError, UnicodeDecodeError, ValueError):
        return False
    return any(
        isinstance(node, ast.If)
        and _is_main_test(node.test)
        and node.body[0].lineno <= line <= (node.body[-1].end_lineno or line)
        for node in tree.body
    )


def _is_main_test(test: ast.expr) -> bool:
    if not (isinstance(test, ast.Compare) and len(test.ops) == 1):
        return False
    sides = {ast.dump(test.left), ast.dump(test.comparators[0])}
    name = ast.dump(ast.Name(id="__name__", ctx=ast.Load()))
    main = ast.dump(ast.Constant(value="__main__"))
    return isinstance(test.ops[0], ast.Eq) and sides == {name, main}


class SharedWorkers:
    """`count` spawned processes, each holding `shared`, running ``function(shared, *job)``.

    `function` must be importable by name (a module-level function); jobs,
    answers and exceptions travel pickled. A context manager: leaving it stops
    the workers.
    """

    def __init__(self, function: Callable[..., Any], shared: Any, count: int) -> None:
        context = multiprocessing.get_context("spawn")
        self._links: list[Connection] = []
        self._processes: list[multiprocessing.process.BaseProcess] = []
        try:
            for _ in range(count):
                mine, theirs = context.Pipe()
                process = context.Process(
                    target=_serve, args=(theirs, function, os.getpid()), name="whyte-worker"
                )
                process.start()
                theirs.close()
                self._links.append(mine)
                self._processes.append(process)
            for link in self._links:  # after every start: the children boot meanwhile
                link.send(shared)
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> SharedWorkers:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def map(self, jobs: Sequence[tuple]) -> list[Any]:
        """``function(shared, *job)`` for each job, in the jobs' order. A job's exception is
        raised here once the jobs in hand are answered (the workers stay usable); a worker
        that died raises RuntimeError."""
        answers: list[Any] = [None] * len(jobs)
        queue = iter(enumerate(jobs))
        busy: dict[Connection, int] = {}
        failure: BaseException | None = None
        for link in self._links:
            _hand_out(link, queue, busy)
        while busy:
            for link in wait(list(busy)):
                index = busy.pop(link)
                ok, value = _receive(link)
                if ok:
                    answers[index] = value
                elif failure is None:
                    failure = value
                if failure is None:
                    _hand_out(link, queue, busy)
        if failure is not None:
            raise failure
        return answers

    def close(self) -> None:
        """Ask every worker to stop, then stop those that do not within `JOIN_S`."""
        for link in self._links:
            with contextlib.suppress(OSError):  # that worker already ended
                link.send(None)
            link.close()
        deadline = time.monotonic() + JOIN_S
        for process in self._processes:
            process.join(max(0.0, deadline - time.monotonic()))
            if process.is_alive():
                process.terminate()
                process.join()
        self._links, self._processes = [], []


def _hand_out(
    link: Connection, queue: Iterator[tuple[int, tuple]], busy: dict[Connection, int]
) -> None:
    """Send the worker behind `link` the next job, if any is left."""
    item = next(queue, None)
    if item is not None:
        link.send(item[1])
        busy[link] = item[0]


def _receive(link: Connection) -> tuple[bool, Any]:
    """(True, answer) or (False, the job's exception) from the worker behind `link`."""
    try:
        return link.recv()
    except EOFError:
        raise RuntimeError("a worker process ended before it answered") from None


def _serve(link: Connection, function: Callable[..., Any], parent: int) -> None:
    """A worker's loop: `shared` once, then jobs until None (or the parent is gone)."""
    threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True).start()
    try:
        shared = link.recv()
        # The jobs' matrix products are small: BLAS threads would only fight each other.
        with threadpool_limits(limits=1, user_api="blas"):
            while (job := link.recv()) is not None:
                try:
                    answer = (True, function(shared, *job))
                except Exception as exc:  # the parent raises it
                    answer = (False, exc)
                link.send(answer)
    except EOFError:  # the parent closed its end
        return


def _exit_with_parent(parent: int) -> None:
    """A worker whose parent was killed (a stopped trainer) ends instead of lingering."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(0)
