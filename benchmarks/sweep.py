"""Sweeps on Ray: every trial of a sweep file as a Ray Tune trial, on this machine or a cluster.

    from benchmarks.sweep import run_sweep
    report = run_sweep("benchmarks/sweeps/smoke.toml", "results/sweeps/smoke")              # local Ray
    report = run_sweep("benchmarks/sweeps/r0-sweep.toml", "/shared/r0", address="auto")     # a cluster

:func:`run_sweep` checks the file (:mod:`benchmarks.sweep_spec`), skips the trials that have a
``results.json`` already, runs the others with Ray Tune (one Tune trial per sweep trial, the
resources of the file, ``retries`` restarts of a failing trial; each restart continues from the
trial's last checkpoint, :mod:`benchmarks.sweep_trial`), then the transfers that read their
checkpoints, and finally writes the table and the figures (:mod:`benchmarks.sweep_report`).
Rerunning it after an interruption completes the grid: finished trials are skipped, unfinished
ones continue from their checkpoints, failed ones are tried again.

Without an address, ``ray.init()`` starts a local Ray with this machine's cores (``num_cpus`` to
use fewer; no dashboard, a small object store) unless this process is connected already; with
``address="auto"`` (a cluster started by ``ray start --head`` on this machine's network) or
``"ray://HOST:10001"`` (Ray Client) it runs on that cluster. On a cluster, ``out`` must be a
directory every node sees (shared storage), as for any Ray Tune run, and every node needs this
project installed (``pip install -e '.[sweep]'``).
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional

from benchmarks.sweep_spec import Sweep, SweepError, Trial, load_sweep
from benchmarks.sweep_trial import RESULTS, read_status, run_trial, trial_dir

__all__ = ["run_sweep", "RayMissing", "require_ray", "SweepRun", "INSTALL_HINT"]

INSTALL_HINT = ("ncpa-bench sweep needs Ray Tune: pip install -e '.[sweep]' (or pip install 'ray[tune]'); "
                "bash scripts/setup.sh installs it")
#: object store of a local Ray: the trials pass nothing big through it
LOCAL_OBJECT_STORE_BYTES = 150 * 1024**2


class RayMissing(ImportError):
    """Ray (with its Tune extra) is not installed."""


def require_ray():
    try:
        import ray
        from ray import tune  # noqa: F401  (the Tune extra)
    except ImportError as exc:
        raise RayMissing(f"{INSTALL_HINT} ({exc})") from None
    return ray


def _log_stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass
class SweepRun:
    """What :func:`run_sweep` returns."""

    sweep: Sweep
    out: Path
    report: dict  # the content of OUT/summary.json
    skipped: list[str]  # trials finished before this run
    ran: list[str]  # trials run (to the end or to failure) in this run
    failed: list[str]  # trials that failed after all their attempts (this run)
    wall_s: float


# ---------------------------------------------------------------------------- the Tune trainable
def _tune_trial(config: dict) -> None:
    """Ray Tune function trainable: one sweep trial on a worker."""
    from ray import tune

    def report(metrics: dict) -> None:
        tune.report({**_scalars(metrics), "finished": 0})

    summary = run_trial(config["trial"], config["out"], report)
    tune.report({**_scalars(summary), "finished": 1})


def _scalars(d: dict) -> dict:
    return {k: v for k, v in d.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}


def _resources(config: dict) -> dict:
    res = config["trial"]["resources"]
    return {"cpu": float(res.get("cpus", 1)), "gpu": float(res.get("gpus", 0))}


# ---------------------------------------------------------------------------- progress
class _Progress:
    """Counts trials and prints one line per event (and every ``every_s`` while they run)."""

    def __init__(self, sweep: Sweep, out: Path, skipped: int, log: Callable[[str], None], every_s: float = 30.0):
        self.sweep, self.out, self.log, self.every_s = sweep, out, log, every_s
        self.total = len(sweep.trials)
        self.done, self.failed, self.running = skipped, set(), set()
        self.best: Optional[tuple[float, str]] = None
        self.last_print = time.monotonic()
        self.learned = any(t.kind != "reference" for t in sweep.trials)
        for t in sweep.trials:  # the best of the trials finished earlier
            self._consider(t.name)

    def _consider(self, name: str) -> None:
        path = trial_dir(self.out, name) / RESULTS
        if not path.is_file() or (self.learned and self.sweep.trial(name).kind == "reference"):
            return  # "best so far" is the best trained agent (fitting, an oracle, would always win)
        try:
            value = json.loads(path.read_text(encoding="utf-8"))["summary"].get(self.sweep.metric)
        except (OSError, ValueError, KeyError):
            return
        if value is None:
            return
        better = self.best is None or (value > self.best[0] if self.sweep.higher_is_better else value < self.best[0])
        if better:
            self.best = (float(value), name)

    def line(self, event: str = "") -> str:
        pending = self.total - self.done - len(self.failed) - len(self.running)
        best = (f"; best {self.sweep.metric} {self.best[0]:.4g} ({self.best[1]})" if self.best else "")
        return (f"sweep {self.sweep.name}: {self.done}/{self.total} done, {len(self.running)} running, "
                f"{len(self.failed)} failed, {pending} pending{best}" + (f"  [{event}]" if event else ""))

    def emit(self, event: str = "") -> None:
        self.last_print = time.monotonic()
        self.log(self.line(event))
        data = {"updated_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                "total": self.total, "done": self.done, "running": sorted(self.running),
                "failed": sorted(self.failed),
                "best": None if self.best is None else {"trial": self.best[1], self.sweep.metric: self.best[0]}}
        tmp = self.out / "progress.json.tmp"
        tmp.write_text(json.dumps(data, indent=1), encoding="utf-8")
        tmp.replace(self.out / "progress.json")

    def started(self, name: str) -> None:
        self.running.add(name)
        self.failed.discard(name)
        self.emit(f"started {name}")

    def finished(self, name: str) -> None:
        self.running.discard(name)
        self.done += 1
        self._consider(name)
        self.emit(f"finished {name}")

    def retrying(self, name: str) -> None:
        self.running.discard(name)
        err = read_status(trial_dir(self.out, name)).get("error") or "?"
        self.emit(f"retrying {name}: {err}")

    def errored(self, name: str) -> None:
        self.running.discard(name)
        self.failed.add(name)
        err = read_status(trial_dir(self.out, name)).get("error") or "?"
        self.emit(f"FAILED {name}: {err}")

    def tick(self) -> None:
        if self.running and time.monotonic() - self.last_print > self.every_s:
            self.emit()


def _tune_callback(progress: _Progress):
    from ray import tune

    class ProgressCallback(tune.Callback):
        def on_trial_start(self, iteration, trials, trial, **info):
            progress.started(trial.config["trial"]["name"])

        def on_trial_restore(self, iteration, trials, trial, **info):
            progress.started(trial.config["trial"]["name"])

        def on_trial_complete(self, iteration, trials, trial, **info):
            progress.finished(trial.config["trial"]["name"])

        def on_trial_recover(self, iteration, trials, trial, **info):
            progress.retrying(trial.config["trial"]["name"])

        def on_trial_error(self, iteration, trials, trial, **info):
            progress.errored(trial.config["trial"]["name"])

        def on_step_end(self, iteration, trials, **info):
            progress.tick()

    return ProgressCallback()


# ---------------------------------------------------------------------------- running
def _init_ray(ray, address: Optional[str], num_cpus: Optional[int], log) -> bool:
    """Connect to (or start) Ray; True when this call started it (so it shuts it down)."""
    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
    if address:
        if num_cpus:
            raise SweepError("--num-cpus is for a local Ray; a cluster has the CPUs its nodes were started with")
        kwargs.pop("include_dashboard")
        ray.init(address=address, **kwargs)
    else:
        ray.init(num_cpus=num_cpus, object_store_memory=LOCAL_OBJECT_STORE_BYTES, **kwargs)
    res = ray.cluster_resources()
    log(f"ray: {'cluster ' + address if address else 'local'}, {res.get('CPU', 0):g} CPUs, "
        f"{res.get('GPU', 0):g} GPUs")
    return True


def _check_resources(ray, trials: list[Trial]) -> None:
    res = ray.cluster_resources()
    for t in trials:
        if t.resources.get("gpus", 0) > res.get("GPU", 0):
            raise SweepError(f"trial {t.name} asks for {t.resources['gpus']:g} GPU(s) "
                             f"(resources.gpus) but the Ray cluster has {res.get('GPU', 0):g}")
        if t.resources.get("cpus", 1) > res.get("CPU", 0):
            raise SweepError(f"trial {t.name} asks for {t.resources['cpus']:g} CPUs "
                             f"(resources.cpus) but the Ray cluster has {res.get('CPU', 0):g}")


def _fit(ray, sweep: Sweep, trials: list[Trial], out: Path, label: str, progress: _Progress,
         max_concurrent: Optional[int]) -> list[str]:
    """One Tune run over ``trials``; returns the names of the trials that ended in error."""
    from ray import tune

    param_space = {"trial": tune.grid_search([t.to_dict() for t in trials]), "out": str(out)}
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    tuner = tune.Tuner(
        tune.with_resources(_tune_trial, _resources),
        param_space=param_space,
        tune_config=tune.TuneConfig(
            max_concurrent_trials=max_concurrent, reuse_actors=True,  # no new worker process per trial
            trial_name_creator=lambda tr: tr.config["trial"]["name"],
            trial_dirname_creator=lambda tr: tr.config["trial"]["name"][:120]),
        run_config=tune.RunConfig(
            name=f"{label}-{stamp}", storage_path=str(out / "ray"), verbose=0,
            failure_config=tune.FailureConfig(max_failures=sweep.retries),
            callbacks=[_tune_callback(progress)]))
    tune_logger = logging.getLogger("ray.tune")
    level = tune_logger.level
    tune_logger.setLevel(logging.CRITICAL)  # failures are reported by the progress lines and status.json
    try:
        grid = tuner.fit()
    finally:
        tune_logger.setLevel(level)
    return [r.config["trial"]["name"] for r in grid if r.error is not None]


def run_sweep(sweep: Sweep | str | Path, out: str | Path, *, address: Optional[str] = None,
              num_cpus: Optional[int] = None, max_concurrent: Optional[int] = None, figures: bool = True,
              log: Optional[Callable[[str], None]] = _log_stderr, progress_every_s: float = 30.0) -> SweepRun:
    """Run (or complete) a sweep into ``out``; returns the run and its report.

    ``address``: None (local Ray: this machine; or the Ray this process is connected to already),
    ``"auto"`` or ``"ray://HOST:PORT"``. ``num_cpus``: CPUs of a local Ray (default: all).
    ``max_concurrent``: at most this many trials at once. Trials that still fail after the
    file's ``retries`` are in ``SweepRun.failed`` and in the report; the others are not affected.
    """
    from benchmarks.sweep_report import write_report

    t0 = time.perf_counter()
    log = log or (lambda msg: None)
    sweep = sweep if isinstance(sweep, Sweep) else load_sweep(sweep)
    out = Path(out).resolve()
    (out / "trials").mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(json.dumps(
        {"name": sweep.name, "description": sweep.description, "source": sweep.path, "metric": sweep.metric,
         "retries": sweep.retries, "seeds": sweep.seeds, "env_keys": sweep.env_keys,
         "agent_keys": sweep.agent_keys, "trials": [t.to_dict() for t in sweep.trials]}, indent=1), encoding="utf-8")
    skipped = [t.name for t in sweep.trials if (trial_dir(out, t.name) / RESULTS).is_file()]
    todo = [t for t in sweep.trials if t.name not in set(skipped)]
    log(f"sweep {sweep.name}: {len(sweep.trials)} trials, {len(skipped)} finished earlier (skipped), "
        f"{len(todo)} to run; output {out}")
    failed: list[str] = []
    if todo:
        ray = require_ray()
        started = _init_ray(ray, address, num_cpus, log)
        try:
            _check_resources(ray, todo)
            progress = _Progress(sweep, out, len(skipped), log, progress_every_s)
            for phase, label in ((0, "train"), (1, "transfer")):
                batch = [t for t in todo if t.phase == phase]
                if phase == 1:  # a transfer whose training failed cannot run: reported as failed
                    blocked = [t for t in batch if t.source in failed]
                    for t in blocked:
                        d = trial_dir(out, t.name)
                        d.mkdir(parents=True, exist_ok=True)
                        st = read_status(d)
                        st.update(state="failed", error=f"its training trial {t.source} failed")
                        (d / "status.json").write_text(json.dumps(st, indent=1), encoding="utf-8")
                        progress.errored(t.name)
                    failed += [t.name for t in blocked]
                    batch = [t for t in batch if t not in blocked]
                if batch:
                    failed += _fit(ray, sweep, batch, out, f"{sweep.name}-{label}", progress, max_concurrent)
        finally:
            if started:
                ray.shutdown()
    wall = time.perf_counter() - t0
    report = write_report(sweep, out, figures=figures, wall=wall)
    log(f"sweep {sweep.name}: {report['counts']['finished']}/{len(sweep.trials)} trials finished, "
        f"{report['counts']['failed']} failed, in {wall:.0f} s; table {out / 'summary.md'}")
    return SweepRun(sweep=sweep, out=out, report=report, skipped=skipped,
                    ran=[t.name for t in todo], failed=failed, wall_s=wall)
