"""A batch of NCPA envs split over worker processes, which step their shares at once.

The batch's state arrays (:class:`~ncpa_gym.core.BatchState`: DM commands, last actions,
observations, metrics) and each step's actions and rewards lie in one block of shared memory (a
file in ``/dev/shm`` mapped by every process, unlinked once they all have it: nothing is left
behind, and the arrays live as long as anything views them).
Each worker keeps a :class:`~ncpa_gym.core.PhysicsCore` on its contiguous rows of that block,
and it keeps the random generators of its envs. A step therefore costs one short pipe message
to each worker and one back, and nothing is copied. Threads in one process would share the GIL
between NumPy's many short calls: two of them stepped 64 envs at 1.16x the rate of one, two
worker processes at 1.25x, on a 2-core machine whose cores share its memory bandwidth
(``python -m benchmarks.env_speed --workers 2``).
"""

from __future__ import annotations

import mmap
import multiprocessing
import os
import tempfile
import traceback
import weakref
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from .bench_errors import BenchErrors
from .config import NCPAConfig
from .core import BatchState, PhysicsCore

_STATE_KEYS = ("dm", "prev_action", "images")


def _layout(arrays: dict[str, np.ndarray]) -> tuple[list, int]:
    """(key, dtype, shape, byte offset) of each array in one block, and the block's size; an
    array that appears under two keys (the SI image is the PSF) gets one place."""
    layout, places, offset = [], {}, 0
    for key, array in arrays.items():
        if id(array) not in places:
            offset = -(-offset // 64) * 64  # cache-line aligned
            places[id(array)] = offset
            offset += array.nbytes
        layout.append((key, array.dtype.str, array.shape, places[id(array)]))
    return layout, max(offset, 1)


def _map(path: str, size: int | None = None) -> mmap.mmap:
    """Map the file ``path`` shared (sized to ``size`` first, when given)."""
    fd = os.open(path, os.O_RDWR)
    try:
        if size is not None:
            os.ftruncate(fd, size)
        return mmap.mmap(fd, os.fstat(fd).st_size)
    finally:
        os.close(fd)


def _new_block(size: int) -> tuple[str, mmap.mmap]:
    folder = "/dev/shm" if os.path.isdir("/dev/shm") else None  # memory, not disk, where there is one
    fd, path = tempfile.mkstemp(prefix="ncpa_gym-", dir=folder)
    os.close(fd)
    try:
        return path, _map(path, size)
    except BaseException:
        os.unlink(path)
        raise


def _views(buffer, layout) -> dict[str, np.ndarray]:
    """The arrays of ``layout`` on ``buffer``: one array per place (the SI image is the PSF)."""
    places: dict[int, np.ndarray] = {}
    for _, dtype, shape, offset in layout:
        if offset not in places:
            places[offset] = np.ndarray(shape, dtype=np.dtype(dtype), buffer=buffer, offset=offset)
    return {key: places[offset] for key, _, _, offset in layout}


def _state(views: dict[str, np.ndarray]) -> BatchState:
    metrics = {key[len("metrics/"):]: v for key, v in views.items() if key.startswith("metrics/")}
    return BatchState(*(views[key] for key in _STATE_KEYS), metrics)


def _worker(conn, config: NCPAConfig, lo: int, hi: int, path: str, layout, bench_errors: BenchErrors) -> None:
    """A worker's loop: a PhysicsCore on rows lo:hi of the shared block, driven by ``conn``."""
    try:
        threadpool_limits(1)  # one BLAS thread: the cores are the workers'
        views = _views(_map(path), layout)
        core = PhysicsCore(config, hi - lo, _state(views).rows(lo, hi), bench_errors)
        actions, rewards = views["actions"][lo:hi], views["rewards"][lo:hi]
        rngs: list[Any] = [None] * (hi - lo)
        conn.send(("ok", None))
    except BaseException:
        conn.send(("error", traceback.format_exc()))
        return
    while True:
        try:
            command, *args = conn.recv()
        except EOFError:  # the env's process is gone
            break
        if command == "close":
            break
        try:
            if command == "reset":
                local, flatten_dm, new_rngs = args
                for i, rng in new_rngs.items():
                    rngs[i] = rng
                core.reset(local, rngs, flatten_dm=flatten_dm)
                out = None
            elif command == "step":
                (local,) = args
                sel = slice(None) if local is None else local
                rewards[sel] = core.step(actions[sel], rngs, local)
                out = None
            else:  # a read-only query of the core: a method's result or a property
                name, call_args = args
                out = getattr(core, name)
                out = out(*call_args) if callable(out) else np.array(out)
            conn.send(("ok", out))
        except Exception:
            conn.send(("error", traceback.format_exc()))


def _shutdown(conns, processes, path: str) -> None:
    for conn in conns:
        try:
            conn.send(("close",))
        except (BrokenPipeError, OSError):
            pass
    for process in processes:
        process.join(timeout=5)
        if process.is_alive():
            process.terminate()
    for conn in conns:
        conn.close()
    if os.path.exists(path):  # a worker failed to start before the block was unlinked
        os.unlink(path)


class ShardedCore:
    """``batch_size`` envs as ``workers`` processes, each with a :class:`PhysicsCore` on
    contiguous rows. It has the same methods and state arrays (``dm``, ``prev_action``,
    ``images``, ``metrics``, in shared memory) as one core. The results are those of one core on
    the whole batch, up to the rounding of BLAS products over fewer rows and threads (not
    bit-identical: the tests compare as between the single and the vector env). The random generators passed to :meth:`reset` are sent to the workers
    when they are new objects (a re-seeded env) and advance there. The workers start with
    ``forkserver`` where there is one, else ``spawn`` (a fork of a process with threads running
    is unsafe).
    """

    def __init__(self, config: NCPAConfig, batch_size: int, workers: int, bench_errors: BenchErrors | None = None):
        if not 1 <= workers <= batch_size:
            raise ValueError(f"workers must be in [1, batch_size={batch_size}], got {workers}")
        self.config, self.batch_size = config, batch_size
        self.bench_errors = BenchErrors() if bench_errors is None else bench_errors
        facts = PhysicsCore(config, 1, bench_errors=self.bench_errors)  # the constants every worker has
        self.optics, self.z_max, self.mode_indices = facts.optics, facts.z_max, facts.mode_indices
        self.ideal_image, self.focal_shape = facts.ideal_image, facts.focal_shape
        self.peak_photons, self.rad_per_nm = facts.peak_photons, facts.rad_per_nm
        self.dm_modes_rad = facts.dm_modes_rad

        template = BatchState.allocate(config, self.focal_shape, batch_size)
        arrays = {"dm": template.dm, "prev_action": template.prev_action, "images": template.images,
                  **{f"metrics/{key}": v for key, v in template.metrics.items()},
                  "actions": np.zeros((batch_size, config.num_modes), dtype=np.float32),
                  "rewards": np.zeros(batch_size)}
        layout, size = _layout(arrays)
        path, block = _new_block(size)
        views = _views(block, layout)
        self.state = _state(views)
        self.dm, self.prev_action, self.images = self.state.dm, self.state.prev_action, self.state.images
        self.metrics = self.state.metrics
        self._actions, self._rewards = views["actions"], views["rewards"]

        methods = multiprocessing.get_all_start_methods()
        ctx = multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")
        self.bounds = np.linspace(0, batch_size, workers + 1).astype(int)
        self._conns, self._processes = [], []
        for lo, hi in zip(self.bounds[:-1], self.bounds[1:]):
            parent, child = ctx.Pipe()
            process = ctx.Process(target=_worker,
                                  args=(child, config, int(lo), int(hi), path, layout, self.bench_errors),
                                  daemon=True, name=f"ncpa-worker-{lo}-{hi}")
            process.start()
            child.close()
            self._conns.append(parent)
            self._processes.append(process)
        self._close = weakref.finalize(self, _shutdown, self._conns, self._processes, path)
        self._sent: list[Any] = [None] * batch_size  # the generator each env's worker holds
        try:
            self._wait(range(workers))
        finally:
            os.unlink(path)  # every worker has mapped it (or failed)

    # ----------------------------------------------------------------------------------------
    def _wait(self, workers) -> list:
        """Each worker's answer; a worker's exception is raised here with its traceback."""
        answers, failures = [], []
        for j in workers:
            try:
                status, out = self._conns[j].recv()
            except EOFError:
                status, out = "error", f"worker {j} exited (code {self._processes[j].exitcode})"
            answers.append(out)
            if status != "ok":
                failures.append(out)
        if failures:
            raise RuntimeError("an ncpa_gym worker process failed:\n" + failures[0])
        return answers

    def _jobs(self, index) -> list[tuple[int, np.ndarray | None]]:
        """(worker, its local index, None for all its envs) for each worker with envs in ``index``
        (all when None)."""
        bounds = self.bounds
        if index is None:
            return [(j, None) for j in range(len(self._conns))]
        index = np.asarray(index, dtype=np.intp)
        owner = np.searchsorted(bounds, index, side="right") - 1
        jobs = []
        for j in range(len(self._conns)):
            local = index[owner == j] - bounds[j]
            if local.size:
                jobs.append((j, None if local.size == bounds[j + 1] - bounds[j] and
                             np.array_equal(local, np.arange(local.size)) else local))
        return jobs

    def _check_open(self) -> None:
        if not self._close.alive:
            raise RuntimeError("the vector env's worker processes are closed")

    def _ask(self, jobs, message) -> list:
        self._check_open()
        for j, local in jobs:
            self._conns[j].send(message(j, local))
        return self._wait([j for j, _ in jobs])

    def reset(self, index=None, rngs=None, flatten_dm: bool = True) -> None:
        """:meth:`PhysicsCore.reset` of the envs in ``index`` (all when None)."""
        envs = range(self.batch_size) if index is None else np.asarray(index, dtype=np.intp)

        def message(j, local):
            lo, hi = self.bounds[j], self.bounds[j + 1]
            new = {int(i - lo): rngs[i] for i in envs if lo <= i < hi and rngs[i] is not self._sent[i]}
            return ("reset", local, flatten_dm, new)
        self._ask(self._jobs(index), message)
        for i in envs:
            self._sent[i] = rngs[i]

    def step(self, actions: np.ndarray, rngs, index=None) -> np.ndarray:
        """:meth:`PhysicsCore.step` of the envs in ``index`` (all when None); the workers step
        with the generators of the last :meth:`reset`."""
        self._check_open()
        rows = slice(None) if index is None else np.asarray(index, dtype=np.intp)
        self._actions[rows] = actions
        self._ask(self._jobs(index), lambda j, local: ("step", local))
        return self._rewards[rows].copy()

    def _query(self, j: int, name: str, *args) -> Any:
        return self._ask([(j, None)], lambda *_: ("query", name, args))[0]

    def peek_next_ncpa_coeffs(self) -> np.ndarray:
        """NCPA DM-mode coefficients (nm) of the frames the next step observes, (B, K)."""
        return np.concatenate([self._query(j, "peek_next_ncpa_coeffs") for j in range(len(self._conns))])

    @property
    def screen_rad(self) -> np.ndarray:
        """(B, N*N) NCPA phase in rad that the next observation sees (a read-only copy)."""
        screens = np.concatenate([self._query(j, "screen_rad") for j in range(len(self._conns))])
        screens.flags.writeable = False
        return screens

    def residual_phase_nm(self, i: int) -> np.ndarray:
        j = int(np.searchsorted(self.bounds, i, side="right")) - 1
        return self._query(j, "residual_phase_nm", i - int(self.bounds[j]))

    def close(self) -> None:
        """Stop the workers (the state arrays stay readable)."""
        self._close()

    def __getstate__(self):
        raise TypeError("a vector env with worker processes (num_workers > 0) cannot be pickled; "
                        "make one with num_workers=0")
