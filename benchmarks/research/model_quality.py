"""How well a PO4NCPA dynamics model predicts the optics, apart from the agent.

    python -m benchmarks.research.model_quality --env NCPA-StaticSI-v0 --configs paper cpu-30min optics
    python -m benchmarks.research.model_quality --configs "paper:dyn_hidden=256" --train-minutes 10

A recorded, seeded dataset (made with the vector env in seconds, cached on disk): episodes from a
flat DM with Gaussian random commands of several amplitudes, and closed-loop-like episodes near a
corrected DM (command ``g (ncpa - dm) / z_max`` plus noise, where an agent spends its time); the
held-out episodes have their own seeds. Every config (a preset, optionally with overrides) has
its dynamics model trained on the training episodes with the agent's own code for
``--train-minutes``, then scored on the held-out ones:

- **explained**: ``1 - MSE(pred, o_{t+1}) / MSE(o_t, o_{t+1})`` (0: predicting no change; 1:
  exact), from the model's inputs ``(o_t, o_{t-1}, a_{t-1}, a_t)``: over all transitions, at step
  0 (no diversity yet: the even modes' sign is unknowable), at steps >= 1, at steps >= 1 where
  the DM stroke limit cut no command (the inputs do not hold the DM position), on the
  closed-loop episodes, and in the PSF core (< 2 lambda/D). For the optics model also from the
  state the agent stores for its roll-outs ("episode state": one fit to the episode's first
  ``optics_fit_frames`` frames at their known DM positions);
- **sign test**: held-out states after >= 1 random command; ``e`` is the residual of the even
  modes of radial order <= 2 (or <= 4) in action units, ``+e`` corrects them, ``-e`` doubles them
  (a twin for a sign-blind model). "Right sign" is the fraction of states where the model's
  reward for ``+e`` beats its reward for ``-e``; the gains are the rewards of ``+e`` minus those of
  no command, predicted and true (the env's exact optics);
- **cost**: one imagined step of the policy's roll-out, forward + backward at batch 64
  (milliseconds, median of 5; the optics model renders a known state), the optics model's
  two-frame state fit per sample, and the training wall time (the optics model's is its state
  fits of the training episodes, then the refinement steps).

The ensemble's prediction is the mean over its members (what the imagined roll-outs use).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from po4ncpa_agent.optics_model import OpticsDynamics, fit_episode

EVAL_SEED = 2_000_000  # held-out episodes; the training episodes use seeds below it
KINDS = ("random", "closed")


# ============================================================================ the dataset
@dataclass
class Dataset:
    """Recorded episodes: frames o_0..o_T, commands, the truth needed by the sign test."""

    frames: np.ndarray  # (E, T + 1, m, m) float32
    actions: np.ndarray  # (E, T, K) float32, as applied
    dm: np.ndarray  # (E, T + 1, K) DM coefficients (nm) of each frame
    ncpa: np.ndarray  # (E, K) NCPA coefficients (nm) at reset (a static env's throughout)
    seeds: np.ndarray  # (E,) the env seed of each episode
    closed: np.ndarray  # (E,) bool, closed-loop-like episode
    z_max: np.ndarray  # (K,) the DM stroke (nm) per mode

    def __len__(self) -> int:
        return len(self.seeds)

    def transitions(self) -> dict[str, np.ndarray]:
        """Every transition as arrays: images (N, 2, m, m) = (o_t, o_{t-1}), prev_action,
        action, next_image, step, closed."""
        e, t = self.actions.shape[:2]
        steps = np.arange(t)
        prev = np.maximum(steps - 1, 0)
        images = np.stack([self.frames[:, :t], self.frames[:, prev]], axis=2)
        prev_action = np.concatenate([np.zeros_like(self.actions[:, :1]), self.actions[:, :-1]], 1)
        return {"images": images.reshape(e * t, 2, *self.frames.shape[2:]),
                "prev_action": prev_action.reshape(e * t, -1),
                "action": self.actions.reshape(e * t, -1),
                "next_image": self.frames[:, 1:].reshape(e * t, *self.frames.shape[2:]),
                "step": np.tile(steps, e), "closed": np.repeat(self.closed, t),
                "episode": np.repeat(np.arange(e), t), "clipped": self.clipped().reshape(-1)}

    def clipped(self) -> np.ndarray:
        """(E, T) True where the DM stroke limit cut the command a_t or a_{t-1} on some mode:
        what a model that sees only the commands, not the DM position, cannot predict."""
        step = self.dm[:, 1:] - self.dm[:, :-1]
        cut = (np.abs(step - self.actions * self.z_max) > 1e-4 * self.z_max).any(axis=-1)
        return cut | np.concatenate([np.zeros_like(cut[:, :1]), cut[:, :-1]], axis=1)


def record(env_id: str, episodes: int, closed_fraction: float, seed: int, steps: int = 20,
           stds: tuple[float, ...] = (0.05, 0.1, 0.2), batch: int = 64) -> Dataset:
    """Record ``episodes`` episodes with the native vector env (sub-env seeds ``seed + i``)."""
    import gymnasium as gym

    import ncpa_gym  # noqa: F401

    envs = gym.make_vec(env_id, num_envs=batch, max_episode_steps=steps)
    u = envs.unwrapped
    z_max = np.asarray(u.core.z_max)
    rng = np.random.default_rng(seed)
    n_closed = int(round(closed_fraction * episodes))
    closed = np.zeros(episodes, bool)
    closed[rng.permutation(episodes)[:n_closed]] = True
    # every episode draws from its own generator: the data do not depend on ``batch``
    std = rng.choice(stds, size=episodes)[:, None]
    gain = rng.uniform(0.3, 1.0, size=(episodes, 1))
    noise = rng.normal(size=(episodes, steps, z_max.size))
    out: dict[str, list] = {"frames": [], "actions": [], "dm": [], "ncpa": []}
    for start in range(0, episodes, batch):
        sel = np.arange(start, min(start + batch, episodes))
        pad = np.arange(start, start + batch) % episodes  # a last partial batch repeats episodes
        obs, info = envs.reset(seed=[int(seed + i) for i in pad])
        frames, actions, dms = [obs["images"][:, 0]], [], [info["dm_coeffs"]]
        ncpa = info["ncpa_coeffs"]
        for t in range(steps):  # the closed-loop command follows a dynamic env's NCPA
            residual = (info["ncpa_coeffs"] - info["dm_coeffs"]) / z_max
            a = np.where(closed[pad, None], gain[pad] * residual + 0.05 * noise[pad, t],
                         std[pad] * noise[pad, t])
            a = np.clip(a, -1, 1).astype(np.float32)
            obs, _, _, _, info = envs.step(a)
            frames.append(obs["images"][:, 0])
            actions.append(a)
            dms.append(info["dm_coeffs"])
        k = len(sel)
        out["frames"].append(np.stack(frames, 1)[:k])
        out["actions"].append(np.stack(actions, 1)[:k])
        out["dm"].append(np.stack(dms, 1)[:k])
        out["ncpa"].append(ncpa[:k])
    envs.close()
    return Dataset(**{k: np.concatenate(v) for k, v in out.items()},
                   seeds=seed + np.arange(episodes), closed=closed, z_max=z_max)


def cached_dataset(env_id: str, episodes: int, closed_fraction: float, seed: int,
                   cache: Path | None) -> Dataset:
    """:func:`record`, memoised in ``cache`` (None: no cache) under a key of its arguments."""
    if cache is None:
        return record(env_id, episodes, closed_fraction, seed)
    # the last item is the recording's version: 3 since the closed-loop episodes follow a dynamic
    # env's NCPA (a static env's recording is the same, only re-made once)
    key = hashlib.sha1(json.dumps([env_id, episodes, closed_fraction, seed, 3]).encode()).hexdigest()
    path = Path(cache) / f"model_quality-{env_id}-{key[:12]}.npz"
    if path.exists():
        with np.load(path) as f:
            return Dataset(**{k: f[k] for k in f.files})
    data = record(env_id, episodes, closed_fraction, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **data.__dict__)
    tmp.replace(path)
    return data


# ============================================================================ the metrics
def explained(pred: np.ndarray, current: np.ndarray, target: np.ndarray,
              mask: np.ndarray | None = None) -> float:
    """``1 - sum (pred - target)^2 / sum (current - target)^2`` over the selected pixels:
    0 for a model that predicts no change (``pred = current``), 1 for the exact next frame."""
    err, base = (pred - target) ** 2, (current - target) ** 2
    if mask is not None:
        err, base = err[..., mask], base[..., mask]
    denom = float(base.sum())
    if denom == 0.0:
        raise ValueError("the frames do not change: the explained fraction is undefined")
    return 1.0 - float(err.sum()) / denom


def radial_orders(noll: np.ndarray) -> np.ndarray:
    import hcipy

    return np.array([hcipy.noll_to_zernike(int(j))[0] for j in noll])


def sign_states(data: Dataset, count: int, seed: int) -> np.ndarray:
    """(episode, step) pairs of random-command held-out states at steps >= 1."""
    rng = np.random.default_rng(seed)
    episodes = np.flatnonzero(~data.closed)
    if episodes.size == 0:
        raise ValueError("the sign test needs random-command episodes")
    t = data.actions.shape[1]
    return np.stack([rng.choice(episodes, count), rng.integers(1, t, count)], axis=1)


def sign_candidates(data: Dataset, states: np.ndarray, z_max: np.ndarray, even: np.ndarray
                    ) -> np.ndarray:
    """(S, 3, K) commands +e, -e, 0 with e the even-mode residual (action units) of each state."""
    e = np.where(even, (data.ncpa[states[:, 0]] - data.dm[states[:, 0], states[:, 1]]) / z_max, 0)
    return np.stack([e, -e, np.zeros_like(e)], axis=1).astype(np.float32)


def true_rewards(env, data: Dataset, states: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """(S, 3) env rewards of each candidate command from each state (the exact optics)."""
    from benchmarks.research.exact_model_policy import ExactOptics

    optics = ExactOptics(env)
    screens = optics.screens(data.seeds[states[:, 0]])
    dm = torch.as_tensor(data.dm[states[:, 0], states[:, 1]], dtype=torch.float32)
    out = []
    with torch.no_grad():
        for j in range(candidates.shape[1]):
            new = optics.step_dm(dm, torch.as_tensor(candidates[:, j]))
            out.append(env.unwrapped.reward_fn(optics.observe(screens, new)[0]).numpy())
    return np.stack(out, axis=1)


Predictor = Callable[[Any, Any, Any], Any]  # (images, prev_action, action) -> (B, E, m, m)


def predict_batched(model: Predictor, images, prev, action, batch: int = 256) -> np.ndarray:
    """Member-mean predictions (N, m, m) in batches, without gradients."""
    out = []
    with torch.no_grad():
        for s in range(0, len(images), batch):
            sl = slice(s, s + batch)
            pred = model(torch.as_tensor(images[sl]), torch.as_tensor(prev[sl]),
                         torch.as_tensor(action[sl]))
            out.append(pred.mean(dim=1).numpy())
    return np.concatenate(out)


def episode_state_predictions(model: OpticsDynamics, data: Dataset, fit_frames: int
                              ) -> np.ndarray:
    """(E * T, m, m) predictions of the optics model from the states the agent stores: one fit
    per episode to its first ``fit_frames`` frames (hindsight within the episode, not causal)."""
    out = []
    for e in range(len(data)):
        actions = torch.as_tensor(data.actions[e])
        latent, position = fit_episode(model, torch.as_tensor(data.frames[e]), actions, fit_frames)
        step = torch.clamp(position + actions, -1.0, 1.0) - position
        with torch.no_grad():
            out.append(model.render(latent + model.pad(step)).numpy())
    return np.concatenate(out)


def score(model: Predictor, reward_fn, data: Dataset, core_mask: np.ndarray,
          sign: dict[str, dict[str, np.ndarray]], fit_frames: int = 12) -> dict[str, float]:
    """Every quality figure of one model on held-out data (see the module doc)."""
    tr = data.transitions()
    pred = predict_batched(model, tr["images"], tr["prev_action"], tr["action"])
    cur, nxt = tr["images"][:, 0], tr["next_image"]
    res: dict[str, float] = {}
    for name, sel in (("all", np.ones(len(cur), bool)), ("step0", tr["step"] == 0),
                      ("step1+", tr["step"] >= 1), ("closed", tr["closed"]),
                      ("unclipped", (tr["step"] >= 1) & ~tr["clipped"])):
        if sel.any():
            res[f"explained_{name}"] = explained(pred[sel], cur[sel], nxt[sel])
    res["explained_core"] = explained(pred, cur, nxt, core_mask)
    if isinstance(model, OpticsDynamics):  # the states the agent's roll-outs start from
        pred = episode_state_predictions(model, data, fit_frames)
        step1 = tr["step"] >= 1
        res["explained_episode"] = explained(pred[step1], cur[step1], nxt[step1])
    for label, test in sign.items():
        s, cand = test["states"], test["candidates"]
        images = tr["images"].reshape(len(data), -1, *tr["images"].shape[1:])[s[:, 0], s[:, 1]]
        prev = data.actions[s[:, 0], s[:, 1] - 1]
        model_r = candidate_rewards(model, reward_fn, images, prev, cand)
        true_gain, model_gain = test["true"][:, 0] - test["true"][:, 2], model_r[:, 0] - model_r[:, 2]
        res[f"right_sign_{label}"] = float(np.mean(model_r[:, 0] > model_r[:, 1]))
        res[f"true_gain_{label}"] = float(true_gain.mean())
        res[f"model_gain_{label}"] = float(model_gain.mean())
    return res


def candidate_rewards(model, reward_fn, images, prev, candidates) -> np.ndarray:
    """(S, C) model rewards of C candidate commands (S, C, K) from each state. The optics model
    takes them in one call (one state fit); the ensemble one candidate at a time."""
    if isinstance(model, OpticsDynamics):
        out = []
        with torch.no_grad():
            for s in range(0, len(images), 64):
                pred = model(torch.as_tensor(images[s:s + 64]), torch.as_tensor(prev[s:s + 64]),
                             torch.as_tensor(candidates[s:s + 64]))
                out.append(reward_fn(pred).numpy())
        return np.concatenate(out)
    rewards = []
    for j in range(candidates.shape[1]):
        p = predict_batched(model, images, prev, candidates[:, j])
        rewards.append(reward_fn(torch.as_tensor(p)).numpy())
    return np.stack(rewards, axis=1)


def imagined_step_ms(model, batch: dict[str, Any], repeats: int = 5) -> float:
    """Median milliseconds of one imagined step of the policy's roll-out (forward + backward,
    batch 64): the ensemble on the state images, the optics model rendering a known state."""
    if isinstance(model, OpticsDynamics):
        z = torch.zeros(len(batch["action"]), model.n_latent)

        def step(action):
            return model.render(z + model.pad(action))
    else:
        def step(action):
            return model(batch["images"], batch["prev_action"], action)
    times = []
    for _ in range(repeats + 1):
        action = batch["action"].clone().requires_grad_(True)
        t0 = time.perf_counter()
        step(action).square().sum().backward()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times[1:]))


def state_fit_ms(model, batch: dict[str, Any]) -> float:
    """Milliseconds per sample of the optics model's two-frame state fit (0 for a network)."""
    if not isinstance(model, OpticsDynamics):
        return 0.0
    t0 = time.perf_counter()
    offsets = torch.stack([torch.zeros_like(batch["prev_action"]), -batch["prev_action"]], dim=1)
    model.infer(batch["images"][:16], offsets[:16])
    return 1e3 * (time.perf_counter() - t0) / 16


# ============================================================================ training
def parse_config(spec: str):
    """``PRESET[:FIELD=JSON,FIELD=JSON...]`` -> (label, PO4NCPAConfig)."""
    from po4ncpa_agent import PRESETS

    name, _, rest = spec.partition(":")
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r} in {spec!r}; known: {sorted(PRESETS)}")
    changes = {}
    for item in filter(None, rest.split(",")):
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"override {item!r} in {spec!r} is not FIELD=VALUE")
        changes[key] = json.loads(value)
    return spec, PRESETS[name].replace(**changes, device="cpu")


def train(env, config, data: Dataset, minutes: float, max_steps: int | None = None,
          progress: bool = True, dm_gain_error: float = 0.0, marks: Sequence[int] = (),
          on_mark: Callable[[Any, dict[str, float]], None] | None = None
          ) -> tuple[Any, dict[str, float]]:
    """A dynamics model of ``config`` trained on ``data`` with the agent's own code: the
    ensemble's Adam steps on the relative loss (eq. 11), or the optics model's state fits of
    every episode and its calibration refinement. ``dm_gain_error`` (optics model): start from a
    wrong calibration, each DM mode map scaled by ``1 + dm_gain_error * N(0, 1)`` (seeded), to
    measure what the refinement learns. ``on_mark(model, info)`` is called (the model in eval
    mode, then back to training) when the step count reaches each of ``marks``: a learning
    curve. Returns (model, {steps, episodes, seconds, cpu_seconds})."""
    from tqdm.auto import tqdm

    from po4ncpa_agent import PO4NCPA

    agent = PO4NCPA(env, config, verbose=0)
    if dm_gain_error and agent.optics:
        gain = 1 + dm_gain_error * torch.randn(agent.action_dim,
                                               generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            agent.dynamics.command_maps.mul_(gain[:, None, None])
    start, cpu_start = time.perf_counter(), time.process_time()
    empty = np.zeros_like(data.actions[0, :1])
    bar = tqdm(total=len(data), desc="store", unit="ep", disable=None if progress else True, leave=False)
    limit, stored = 60.0 * minutes, 0
    for e in range(len(data)):
        if time.perf_counter() - start > limit / 2:  # the optics model's state fits take time:
            break  # half of the budget, the other half refines
        first = np.stack([data.frames[e, 0], data.frames[e, 0]])
        prev = np.concatenate([empty, data.actions[e, :-1]])
        agent.buffer.add_episode(first, data.frames[e, 1:], prev, data.actions[e], agent.rng)
        if agent.optics:  # the model's state of each episode, as the agent fits it
            agent.fit_episode_states(data.actions.shape[1])
        stored += 1
        bar.update(1)
    bar.close()
    steps, chunk = 0, 25
    pending = sorted(m for m in marks if m > 0)

    def progress_info() -> dict[str, float]:
        return {"steps": steps, "episodes": stored, "seconds": time.perf_counter() - start,
                "cpu_seconds": time.process_time() - cpu_start}

    bar = tqdm(desc="train", unit="step", disable=None if progress else True, leave=False)
    while time.perf_counter() - start < limit and (max_steps is None or steps < max_steps):
        n = chunk if max_steps is None else min(chunk, max_steps - steps)
        if pending:
            n = min(n, pending[0] - steps)
        agent.train_dynamics(n)
        steps += n
        bar.update(n)
        if pending and steps >= pending[0] and on_mark is not None:
            pending.pop(0)
            agent.dynamics.eval()
            on_mark(agent.dynamics, progress_info())
    bar.close()
    agent.dynamics.eval()
    info = progress_info()
    if agent.optics:  # how far the refined DM gains are from the env's calibration
        true = OpticsDynamics.from_env(env, 0).command_maps.detach()
        gain = (agent.dynamics.command_maps.detach() * true).sum((1, 2)) / (true ** 2).sum((1, 2))
        info["gain_error"] = float((gain - 1).abs().mean())
    return agent.dynamics, info


CURVE_PANELS = (("explained_step1+", "explained at steps >= 1"),
                ("right_sign_n<=2", "right even sign, n <= 2"),
                ("right_sign_n<=4", "right even sign, n <= 4"))


def plot_curves(env_id: str, results: dict[str, dict[str, Any]], path: str) -> None:
    """Learning curves: each panel a quality figure (%) against Adam steps (log axis), one
    line and marker per config; the legend gives each config's CPU hours at its last mark."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(CURVE_PANELS), figsize=(4.2 * len(CURVE_PANELS), 3.6),
                             constrained_layout=True)
    styles = [("-", "o"), ("--", "s"), (":", "^"), ("-.", "D")]
    for ax, (key, title) in zip(axes, CURVE_PANELS):
        for i, (label, res) in enumerate(results.items()):
            pts = [(c["steps"], 100 * c[key], c["cpu_seconds"]) for c in res.get("curve", [])
                   if key in c]
            if not pts:
                continue
            ls, mk = styles[i % len(styles)]
            steps, vals, cpu = zip(*pts)
            ax.plot(steps, vals, ls=ls, marker=mk, label=f"{label} ({cpu[-1] / 3600:.2f} CPU h)")
        if key.startswith("right_sign"):
            ax.axhline(50, color="grey", lw=0.8, ls=":", label="chance")
        ax.set_xscale("log")
        ax.set_xlabel("dynamics Adam steps")
        ax.set_ylabel("%")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{env_id}: dynamics-model quality on held-out episodes")
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ============================================================================ the command
COLUMNS = [("explained_all", "expl. all", "%"), ("explained_step0", "step 0", "%"),
           ("explained_step1+", "step >= 1", "%"), ("explained_unclipped", "unclipped", "%"),
           ("explained_closed", "closed-loop", "%"),
           ("explained_core", "core", "%"), ("explained_episode", "episode state, step >= 1", "%"),
           ("right_sign_n<=2", "right sign n<=2", "%"), ("model_gain_n<=2", "gain n<=2", "g"),
           ("right_sign_n<=4", "right sign n<=4", "%"), ("model_gain_n<=4", "gain n<=4", "g"),
           ("step_ms", "imagined step ms", "f"), ("fit_ms", "state fit ms", "f"),
           ("episodes", "train episodes", "d"), ("steps", "train steps", "d"),
           ("seconds", "train s", "d"), ("gain_error", "DM gain error", "%")]


def table(rows: list[tuple[str, dict[str, float]]], true_gain: dict[str, float]) -> str:
    head = "| model | " + " | ".join(c[1] for c in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 1)]
    for label, res in rows:
        cells = []
        for key, _, fmt in COLUMNS:
            v = res.get(key, float("nan"))
            if v != v:  # does not apply to this model
                cells.append("-")
                continue
            cells.append({"%": f"{100 * v:.1f} %", "g": f"{v:+.2f}", "f": f"{v:.1f}",
                          "d": f"{v:.0f}"}[fmt])
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("True gain of correcting the even modes: " + ", ".join(
        f"{k} {v:+.2f}" for k, v in true_gain.items()))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="NCPA-StaticSI-v0")
    parser.add_argument("--configs", nargs="+", default=["cpu-30min", "optics"],
                        metavar="PRESET[:FIELD=JSON,...]", help="dynamics configs to compare")
    parser.add_argument("--train-episodes", type=int, default=400)
    parser.add_argument("--eval-episodes", type=int, default=48)
    parser.add_argument("--closed-fraction", type=float, default=0.25,
                        help="share of closed-loop-like episodes in both sets")
    parser.add_argument("--sign-states", type=int, default=100)
    parser.add_argument("--train-minutes", type=float, default=5.0,
                        help="training wall time per config")
    parser.add_argument("--max-steps", type=int, default=None, help="cap on training steps")
    parser.add_argument("--dm-gain-error", type=float, default=0.0,
                        help="optics model: start from DM mode maps with this relative gain "
                             "error (std per mode), to measure what the refinement learns")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--cache", default=None,
                        help="dataset cache folder (default: ncpa_gym's cache; 'none' to disable)")
    parser.add_argument("--curve", nargs="+", type=int, default=(), metavar="STEPS",
                        help="also score each model when its training reaches these step "
                             "counts (a learning curve, in the JSON file and --figure)")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file "
                        "(rewritten at every --curve mark)")
    parser.add_argument("--figure", default=None,
                        help="with --curve: a PNG of the curves against steps and CPU time")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if min(args.train_episodes, args.eval_episodes, args.sign_states) < 1:
        parser.error("--train-episodes, --eval-episodes and --sign-states must be >= 1")
    if not 0.0 <= args.closed_fraction < 1.0:
        parser.error("--closed-fraction must be in [0, 1)")
    if args.dm_gain_error < 0:
        parser.error("--dm-gain-error must be >= 0")
    try:
        configs = [parse_config(c) for c in args.configs]
    except (ValueError, TypeError, json.JSONDecodeError) as exc:
        parser.error(str(exc))

    import gymnasium as gym
    import ncpa_gym
    from ncpa_gym.optics import cache_dir

    torch.set_num_threads(args.threads)
    env = gym.make(args.env)
    u = env.unwrapped
    if u.core.config.dynamic or u.core.config.noise:
        parser.error("model_quality needs a static, noiseless env (the sign test replays the "
                     "exact optics)")
    cache = None if args.cache == "none" else Path(args.cache or cache_dir())
    t0 = time.perf_counter()
    train_set = cached_dataset(args.env, args.train_episodes, args.closed_fraction, 0, cache)
    test_set = cached_dataset(args.env, args.eval_episodes, args.closed_fraction, EVAL_SEED, cache)
    coords = u.core.optics.focal_coords
    core_mask = np.hypot(*np.meshgrid(coords, coords)) < 2.0
    order = radial_orders(u.mode_indices)
    z_max = np.asarray(u.core.z_max)
    states = sign_states(test_set, args.sign_states, 1)
    sign = {}
    for nmax in (2, 4):
        cand = sign_candidates(test_set, states, z_max, (order % 2 == 0) & (order <= nmax))
        sign[f"n<={nmax}"] = {"states": states, "candidates": cand,
                              "true": true_rewards(env, test_set, states, cand)}
    print(f"{args.env} ({ncpa_gym.__name__}), dataset {args.train_episodes} training + "
          f"{args.eval_episodes} held-out episodes of 20 steps ({100 * args.closed_fraction:.0f} % "
          f"closed-loop), ready in {time.perf_counter() - t0:.1f} s; {args.sign_states} sign-test "
          f"states; training {args.train_minutes:g} min per config, {args.threads} thread(s)\n")

    tr = test_set.transitions()
    cost_batch = {k: torch.as_tensor(tr[k][:64]) for k in ("images", "prev_action", "action")}
    rows, results = [], {}
    true_gain = {k: float((v["true"][:, 0] - v["true"][:, 2]).mean()) for k, v in sign.items()}

    def write_json() -> None:
        if args.json:
            Path(args.json).write_text(json.dumps({"env": args.env, "true_gain": true_gain,
                                                   "results": results}, indent=2))
        if args.figure and args.curve:
            plot_curves(args.env, results, args.figure)

    for label, cfg in configs:
        curve: list[dict[str, float]] = []
        results[label] = {"curve": curve}

        def on_mark(model, info, cfg=cfg, curve=curve):
            res = score(model, u.reward_fn, test_set, core_mask, sign, cfg.optics_fit_frames)
            curve.append({**info, **res})
            print(f"  {label} at {info['steps']} steps ({info['cpu_seconds']:.0f} CPU s): "
                  f"explained {100 * res['explained_step1+']:.1f} % at steps >= 1, right sign "
                  f"{100 * res['right_sign_n<=2']:.0f} / {100 * res['right_sign_n<=4']:.0f} %",
                  flush=True)
            write_json()

        model, info = train(env, cfg, train_set, args.train_minutes, args.max_steps,
                            progress=not args.no_progress, dm_gain_error=args.dm_gain_error,
                            marks=args.curve, on_mark=on_mark)
        res = score(model, u.reward_fn, test_set, core_mask, sign, cfg.optics_fit_frames)
        res.update(info, step_ms=imagined_step_ms(model, cost_batch),
                   fit_ms=state_fit_ms(model, cost_batch))
        rows.append((label, res))
        results[label].update(res)
        write_json()
        print(f"  {label}: explained {100 * res['explained_step1+']:.1f} % at steps >= 1, right "
              f"sign {100 * res['right_sign_n<=2']:.0f} %", flush=True)
    print()
    print(table(rows, true_gain))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
