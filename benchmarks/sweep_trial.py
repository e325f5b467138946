"""One trial of a sweep, as it runs on a Ray worker (or anywhere): train, evaluate, write.

:func:`run_trial` is the whole job of one trial; its files are in ``OUT/trials/NAME/``:

- ``trial.json``: the trial (env, keywords, agent configuration, seed, budget, protocol);
- ``status.json``: ``state`` (running / finished / failed), ``attempts``, the last error,
  ``resumed_from_episode`` of every attempt;
- ``checkpoint.pt`` (PO4NCPA: the agent's exact-resume checkpoint, written every
  ``checkpoint_every`` episodes and at the end) or ``model.zip`` (SB3, with ``replay_buffer.pkl``
  for off-policy algorithms);
- ``results.json`` when it is finished: the trial, its training summary and the full
  :class:`ncpa_gym.evaluation.EvaluationResult`. A trial with a ``results.json`` is finished and
  is never run again.

The function runs in-process; Ray is only the caller (:mod:`benchmarks.sweep`), so a trial can be
run and tested without it.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import time
import traceback
import warnings
from pathlib import Path
from typing import Any, Callable, Mapping, Optional

from benchmarks.sweep_spec import Trial

__all__ = ["run_trial", "trial_dir", "read_status", "CHECKPOINT", "RESULTS", "STATUS"]

CHECKPOINT = "checkpoint.pt"
SB3_MODEL = "model.zip"
SB3_REPLAY = "replay_buffer.pkl"
RESULTS = "results.json"
STATUS = "status.json"
TRIAL = "trial.json"

#: ``report(metrics)``: progress of a running trial (Ray Tune's ``tune.report`` on a worker)
Reporter = Callable[[dict[str, Any]], None]


def trial_dir(out: str | Path, name: str) -> Path:
    return Path(out) / "trials" / name


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _write_json(path: Path, data: Mapping[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, allow_nan=False, default=str), encoding="utf-8")
    tmp.replace(path)


def read_status(directory: str | Path) -> dict[str, Any]:
    path = Path(directory) / STATUS
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def _threads(n: int) -> None:
    import torch

    torch.set_num_threads(max(int(n), 1))
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(max(int(n), 1))
    except Exception:  # pragma: no cover - optional
        pass


def run_trial(trial: Trial | Mapping[str, Any], out: str | Path, report: Optional[Reporter] = None) -> dict:
    """Run one trial to the end (or continue it from its checkpoint) and return its summary.

    Raises whatever the training or the evaluation raises, after writing it to ``status.json``
    (the caller decides about retries).
    """
    trial = trial if isinstance(trial, Trial) else Trial.from_dict(trial)
    d = trial_dir(out, trial.name)
    d.mkdir(parents=True, exist_ok=True)
    if (d / RESULTS).is_file():  # finished in an earlier run
        return json.loads((d / RESULTS).read_text(encoding="utf-8"))["summary"]
    _write_json(d / TRIAL, trial.to_dict())
    status = read_status(d)
    status.update(state="running", attempts=int(status.get("attempts", 0)) + 1, started_utc=_now(),
                  host=os.uname().nodename, pid=os.getpid())
    _write_json(d / STATUS, status)
    report = report or (lambda metrics: None)
    _threads(trial.resources.get("cpus", 1))
    t0 = time.perf_counter()
    try:
        training: dict[str, Any] = {}
        if trial.kind == "po4ncpa":
            agent, training = _train_po4ncpa(trial, d, report, status)
        elif trial.kind == "sb3":
            agent, training = _train_sb3(trial, d, report, status)
        elif trial.kind == "transfer":
            agent = _load_transfer(trial, Path(out))
            training = {"source": trial.source}
        elif trial.kind == "reference":
            agent = None
        else:
            raise ValueError(f"unknown trial kind {trial.kind!r}")
        result = _evaluate(trial, agent)
    except BaseException as exc:
        status.update(state="failed", error=f"{type(exc).__name__}: {exc}", failed_utc=_now(),
                      traceback=traceback.format_exc(limit=20))
        _write_json(d / STATUS, status)
        raise
    summary = {k: v for k, v in result.summary().items()}
    summary.update(trial=trial.name, agent=trial.agent, wall_time_s=time.perf_counter() - t0,
                   train_episodes=training.get("episodes"), train_timesteps=training.get("timesteps"),
                   train_wall_s=training.get("wall_s"))
    _write_json(d / RESULTS, {"trial": trial.to_dict(), "summary": summary, "training": training,
                              "evaluation": result.to_dict(), "finished_utc": _now()})
    status.update(state="finished", finished_utc=_now(), error=None)
    status.pop("traceback", None)
    _write_json(d / STATUS, status)
    return summary


# ---------------------------------------------------------------------------- agents
def _device(trial: Trial) -> str:
    return "cuda" if trial.resources.get("gpus", 0) else "cpu"


def _po4ncpa_config(trial: Trial):
    import dataclasses

    from po4ncpa_agent.config import PRESETS

    base = PRESETS[trial.agent_config["preset"]]
    defaults = dataclasses.asdict(base)
    overrides = {k: tuple(v) if isinstance(defaults.get(k), tuple) and isinstance(v, list) else v
                 for k, v in trial.agent_config["overrides"].items()}
    every = trial.train.get("checkpoint_every") or 0
    return base.replace(**overrides, seed=int(trial.seed or 0), device=_device(trial),
                        checkpoint_every=int(every), num_threads=int(trial.resources.get("cpus", 1)))


def _train_po4ncpa(trial: Trial, d: Path, report: Reporter, status: dict):
    import gymnasium as gym

    import ncpa_gym  # noqa: F401  (registers the envs)
    from po4ncpa_agent import PO4NCPA

    ckpt = d / CHECKPOINT
    env = gym.make(trial.env_id, **trial.env_kwargs)
    if ckpt.is_file():  # an interrupted or failed attempt: continue exactly where it stopped
        agent = PO4NCPA.load(ckpt, env=env, verbose=0)
        agent.env_id, agent.env_kwargs = trial.env_id, dict(trial.env_kwargs)
    else:
        agent = PO4NCPA(env, _po4ncpa_config(trial), verbose=0)
        agent.env_id, agent.env_kwargs = trial.env_id, dict(trial.env_kwargs)
    start = agent.num_episodes
    status.setdefault("resumed_from_episode", []).append(start)
    _write_json(d / STATUS, status)
    episodes, minutes = trial.train.get("episodes"), trial.train.get("minutes")
    target = int(episodes) if episodes else 10**9
    trained_s = sum(agent.timings.get(k, 0.0) for k in ("env", "dynamics", "policy", "pretrain"))
    deadline = (time.perf_counter() + 60.0 * minutes - trained_s) if minutes else float("inf")
    t0 = time.perf_counter()

    def callback(agent_, stats) -> bool:
        if agent_.num_episodes % max(int(trial.train.get("checkpoint_every") or 10), 1) == 0:
            report({"phase": "train", "episodes": agent_.num_episodes, "strehl_last": stats.get("strehl_last")})
        return time.perf_counter() < deadline

    if agent.num_episodes < target and time.perf_counter() < deadline:
        # A minutes budget is the agent's time limit too, so that its flatten-DM schedule (dynamic
        # envs) switches at the configured fraction of the budget.
        agent.learn(target - agent.num_episodes, callback=callback, checkpoint_path=ckpt, progress_bar=False,
                    schedule_episodes=target if episodes else None,
                    time_limit=max(60.0 * minutes - agent.train_seconds, 1e-3) if minutes else None)
    elif not ckpt.is_file():
        agent.save(ckpt)
    training = {"episodes": agent.num_episodes, "timesteps": agent.num_timesteps,
                "resumed_from_episode": start, "wall_s": trained_s + time.perf_counter() - t0,
                "timings": dict(agent.timings), "checkpoint": CHECKPOINT,
                "strehl_last_train": [row.get("strehl_last") for row in agent.history[-20:]]}
    env.close()
    agent.env = None
    return agent, training


def _train_sb3(trial: Trial, d: Path, report: Reporter, status: dict):
    import stable_baselines3 as sb3
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList

    from baselines.sb3 import HYPERPARAMS, OFF_POLICY, ON_POLICY, TimeBudgetCallback, make_model, make_vec_env

    cfg = trial.agent_config
    algo = cfg["algo"]
    n_envs = cfg.get("n_envs") or (4 if algo in ON_POLICY else 1)
    steps_per_episode = int(trial.env_kwargs.get("max_episode_steps", 20))
    episodes, minutes = trial.train.get("episodes"), trial.train.get("minutes")
    total = int(episodes) * steps_per_episode if episodes else 10**12
    every = max(int(trial.train.get("checkpoint_every") or 10) * steps_per_episode, n_envs)
    env = make_vec_env(trial.env_id, n_envs=n_envs, seed=trial.seed, env_kwargs=trial.env_kwargs)
    model_path = d / SB3_MODEL
    if model_path.is_file():  # continue from the last saved model (and replay buffer)
        model = getattr(sb3, algo.upper()).load(model_path, env=env, device=_device(trial))
        if algo in OFF_POLICY and (d / SB3_REPLAY).is_file():
            model.load_replay_buffer(d / SB3_REPLAY)
    else:
        hyper = dict(cfg["hyperparams"])
        if algo in OFF_POLICY:
            hyper.setdefault("learning_starts", min(HYPERPARAMS[algo]["learning_starts"], max(total // 10, 1)))
        model = make_model(algo, env, seed=trial.seed, device=_device(trial), **hyper)
    start = int(model.num_timesteps)
    status.setdefault("resumed_from_timestep", []).append(start)
    _write_json(d / STATUS, status)
    elapsed = float(status.get("train_wall_s", 0.0))

    def save() -> None:
        model.save(model_path)
        if algo in OFF_POLICY:
            model.save_replay_buffer(d / SB3_REPLAY)

    class Checkpoint(BaseCallback):
        def __init__(self):
            super().__init__()
            self.last = start

        def _on_step(self) -> bool:
            if self.num_timesteps - self.last >= every:
                self.last = self.num_timesteps
                save()
                status["train_wall_s"] = elapsed + time.perf_counter() - t0
                _write_json(d / STATUS, status)
                report({"phase": "train", "timesteps": int(self.num_timesteps)})
            return True

    callbacks: list = [Checkpoint()]
    if minutes:
        callbacks.append(TimeBudgetCallback(minutes=max(minutes - elapsed / 60.0, 1e-3)))
    t0 = time.perf_counter()
    if start < total and (not minutes or elapsed < 60.0 * minutes):
        model.learn(total_timesteps=total - start, callback=CallbackList(callbacks), reset_num_timesteps=False,
                    progress_bar=False)
    save()
    env.close()
    wall = elapsed + time.perf_counter() - t0
    status["train_wall_s"] = wall
    training = {"timesteps": int(model.num_timesteps), "episodes": int(model.num_timesteps) // steps_per_episode,
                "resumed_from_timestep": start, "wall_s": wall, "n_envs": n_envs, "checkpoint": SB3_MODEL}
    return model, training


def _load_transfer(trial: Trial, out: Path):
    from po4ncpa_agent import PO4NCPA

    src = trial_dir(out, trial.source) / CHECKPOINT
    if not (trial_dir(out, trial.source) / RESULTS).is_file() or not src.is_file():
        raise RuntimeError(f"transfer {trial.name}: its training trial {trial.source} has not finished")
    return PO4NCPA.load(src, device="cpu", verbose=0)


def _evaluate(trial: Trial, agent: Any):
    from ncpa_gym.evaluation import evaluate, make_eval_env
    from benchmarks.registry import make_agent

    ev = trial.evaluate
    dynamic = "Dynamic" in trial.env_id
    if dynamic:
        n_episodes, n_steps = None, int(ev.get("steps", 5000))
    else:
        n_episodes, n_steps = int(ev.get("episodes", 500)), ev.get("steps")
    kwargs = {k: v for k, v in trial.env_kwargs.items() if k != "max_episode_steps"}
    if n_steps is None and "max_episode_steps" in trial.env_kwargs:
        n_steps = int(trial.env_kwargs["max_episode_steps"])
    env = make_eval_env(trial.env_id, n_steps=n_steps, **kwargs)
    if agent is None:
        agent = make_agent(trial.agent_config["name"], env)
    discard = int(ev.get("discard", 20))
    if dynamic:
        discard = min(discard, max(n_steps - 1, 0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        result = evaluate(agent, env, n_episodes=n_episodes, n_steps=n_steps, seed=int(ev.get("seed", 1_000_000)),
                          discard=discard, progress=False, agent_name=trial.agent)
    env.close()
    result.metadata.update(trial=trial.name, point=dict(trial.point), seed=trial.seed)
    return result
