"""The paper's CNN ensemble pre-trained at (towards) the paper's number of Adam updates.

    python -m benchmarks.research.ensemble_scale --env NCPA-StaticSI-v0 --minutes 60 \\
        --json runs/scale_si.json --figure runs/scale_si.png --checkpoint runs/scale_si.pt

The paper's dynamics model had ~400k Adam steps (50k episodes, 8 steps after each). This module
trains the agent's own ``EnsembleDynamics`` (built by ``PO4NCPA`` from a preset, so the layout,
the optimiser and the relative loss of eq. 11 are the agent's) on a recording of the native
vector env (``model_quality.record``: random commands of several amplitudes and closed-loop-like
episodes), for as many Adam steps as ``--steps`` or ``--minutes`` allow, and scores it with
``model_quality.score`` on held-out episodes at every mark of ``--marks``: a learning curve of
the explained fraction at steps >= 1, the even modes' right sign and predicted gain (against the
true gain of the env's exact optics), against Adam updates and training wall time. It also scores
the explained fraction on training episodes, to show over-fitting of the recording.

Differences from the agent's own loop (``PO4NCPA.train_dynamics``), none of them in the maths:
the recording is held as torch tensors and sampled directly (uniform with replacement, the
Poisson(1) bootstrap weights per transition and member drawn once, as ``ReplayBuffer`` does), and
the JSON, the figure and a checkpoint (``{"config", "env", "steps", "dynamics", "optimizer"}``)
are rewritten at every mark so that a partial curve survives an interrupted run, and
``--resume CHECKPOINT`` continues one: the weights, the Adam state, the step count, the training
time and (from ``--json``) the curve so far, with the same bootstrap weights and fresh minibatch
draws.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from benchmarks.research import model_quality as mq
from po4ncpa_agent.models import relative_loss

DEFAULT_CONFIG = "cpu-30min:ensemble_size=1,lr_dynamics=0.001"
"""One member of the cpu-30min layout (the measured best sizes: channels (8, 16), hidden 128,
two joint layers) at the paper's Adam learning rate: members are trained independently (each on
its own bootstrap weights), so one member's curve is every member's, at a fifth of the cost."""


def default_marks(steps: int, every: int = 20_000) -> list[int]:
    """0 (no pre-training), a geometric start, then every ``every`` steps up to ``steps``."""
    marks = [0, 250, 500, 1000, 2000, 5000, 10_000]
    marks += list(range(every, steps + 1, every))
    return sorted({m for m in marks if m <= steps} | {steps})


class Sampler:
    """Uniform minibatches of the transitions of a recorded ``model_quality.Dataset``: frames are
    kept once per episode, (o_t, o_{t-1}, a_{t-1}, a_t, o_{t+1}) gathered on demand (o_{-1} = o_0
    and a_{-1} = 0 at step 0, as in the agent's buffer and ``Dataset.transitions``)."""

    def __init__(self, data: mq.Dataset, n_members: int, bootstrap: bool, seed: int = 0,
                 start: int = 0):
        self.frames = torch.as_tensor(data.frames)  # (E, T + 1, m, m)
        self.actions = torch.as_tensor(data.actions)  # (E, T, K)
        self.n_episodes, self.steps = data.actions.shape[:2]
        # minibatch draws: a stream of their own for a run resumed after ``start`` steps
        self.rng = torch.Generator().manual_seed(seed + start)
        n = self.n_episodes * self.steps
        if bootstrap:
            w = np.random.default_rng(seed).poisson(1.0, size=(n, n_members))
            self.weights = torch.as_tensor(np.minimum(w, 255).astype(np.float32))
        else:
            self.weights = None

    def __len__(self) -> int:
        return self.n_episodes * self.steps

    def batch(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        e, t = idx // self.steps, idx % self.steps
        prev_t = (t - 1).clamp_min(0)
        prev_action = self.actions[e, prev_t] * (t > 0).unsqueeze(-1).to(self.actions.dtype)
        out = {"images": torch.stack([self.frames[e, t], self.frames[e, prev_t]], dim=1),
               "prev_action": prev_action, "action": self.actions[e, t],
               "next_image": self.frames[e, t + 1]}
        if self.weights is not None:
            out["weights"] = self.weights[idx]
        return out

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        return self.batch(torch.randint(0, len(self), (batch_size,), generator=self.rng))


def pretrain(agent, data: mq.Dataset, steps: int, minutes: float | None = None,
             batch_size: int | None = None, marks: Sequence[int] = (),
             on_mark: Callable[[Any, dict[str, float]], None] | None = None,
             seed: int = 0, start_steps: int = 0,
             start_seconds: float = 0.0) -> dict[str, float]:
    """Adam steps of ``agent.dynamics`` (a ``PO4NCPA`` with the CNN ensemble) on ``data``, with
    the agent's optimiser and the bootstrap-weighted relative loss (eq. 11), until ``steps`` or
    ``minutes`` of training (scoring excluded), both counted from 0 including a resumed run's
    ``start_steps`` and ``start_seconds``. ``on_mark(model, info)`` runs (model in eval mode)
    at each of ``marks`` after the start (0: before any step). Returns {steps, train_seconds,
    wall_seconds, cpu_seconds, loss}."""
    if agent.optics or agent.dynamics is None:
        raise ValueError("pretrain trains the CNN ensemble (dynamics_model='ensemble')")
    cfg = agent.config
    batch_size = batch_size or cfg.batch_size
    model, opt = agent.dynamics, agent.dynamics_optimizer
    sampler = Sampler(data, model.n_members, cfg.bootstrap, seed, start_steps)
    first = 0 if start_steps == 0 else start_steps + 1
    pending = sorted(set(int(m) for m in marks if first <= m <= steps))
    start, cpu_start = time.perf_counter(), time.process_time()
    train_s, done, losses = start_seconds, start_steps, []
    limit = float("inf") if minutes is None else 60.0 * minutes

    def info() -> dict[str, float]:
        return {"steps": done, "train_seconds": train_s,
                "wall_seconds": time.perf_counter() - start,
                "cpu_seconds": time.process_time() - cpu_start,
                "loss": float(np.mean(losses)) if losses else float("nan")}

    def mark() -> None:
        nonlocal losses
        if on_mark is not None:
            model.eval()
            on_mark(model, info())
        losses = []

    while True:
        while pending and pending[0] <= done:
            pending.pop(0)
            mark()
        if done >= steps or train_s >= limit:
            break
        n = min(100, (pending[0] if pending else steps) - done)
        model.train()
        t0 = time.perf_counter()
        for _ in range(n):
            b = sampler.sample(batch_size)
            pred = model(b["images"], b["prev_action"], b["action"])
            per_member = relative_loss(pred, b["next_image"], cfg.relative_loss_eps,
                                       b.get("weights"))
            opt.zero_grad(set_to_none=True)
            per_member.sum().backward()
            if cfg.grad_clip_dynamics is not None:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip_dynamics)
            opt.step()
            losses.append(float(per_member.detach().mean()))
        done += n
        train_s += time.perf_counter() - t0
    if done not in marks and done > start_steps and on_mark is not None:
        mark()  # the last point of a run cut by ``minutes``
    model.eval()
    return info()


def save_checkpoint(path: str | Path, agent, env_id: str, steps: int) -> None:
    path = Path(path)
    tmp = path.with_suffix(".tmp")
    torch.save({"config": dataclasses.asdict(agent.config), "env": env_id, "steps": steps,
                "dynamics": agent.dynamics.state_dict(),
                "optimizer": agent.dynamics_optimizer.state_dict()}, tmp)
    tmp.replace(path)


PANELS = (("explained_step1+", "explained at steps >= 1 (%)"),
          ("right_sign_n<=2", "right even sign, n <= 2 (%)"),
          ("right_sign_n<=4", "right even sign, n <= 4 (%)"),
          ("model_gain_n<=2", "gain of +e over 0, n <= 2"))


def plot(results: dict[str, Any], path: str | Path) -> None:
    """Two rows (against Adam updates, log axis; against training minutes), one panel per
    figure; every run in ``results['runs']`` its own line and marker (the untrained model, step
    0, is in the tables only: its explained fraction is far below zero)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(PANELS), figsize=(4.2 * len(PANELS), 7.6),
                             layout="constrained")
    styles = [("-", "o", "C0"), ("--", "s", "C1"), (":", "^", "C2"), ("-.", "D", "C3")]
    for i, (label, run) in enumerate(results["runs"].items()):
        ls, mk, col = styles[i % len(styles)]
        curve = run["curve"]
        for row, xkey in enumerate(("steps", "train_seconds")):
            for ax, (key, title) in zip(axes[row], PANELS):
                pts = [(c[xkey] if row == 0 else c[xkey] / 60, c[key]) for c in curve
                       if key in c and c["steps"] > 0]
                if not pts:
                    continue
                x, y = map(np.asarray, zip(*pts))
                scale = 1.0 if key.startswith("model_gain") else 100.0
                ax.plot(x, scale * y, ls=ls, marker=mk, ms=4, color=col, label=f"{label} (test)")
                if key == "explained_step1+":
                    tr = [(c[xkey] if row == 0 else c[xkey] / 60, c["train_explained_step1+"])
                          for c in curve if "train_explained_step1+" in c and c["steps"] > 0]
                    if tr:
                        tx, ty = map(np.asarray, zip(*tr))
                        ax.plot(tx, 100 * ty, ls=ls, marker=mk, ms=3, color=col, alpha=0.4,
                                mfc="none", label=f"{label} (training episodes)")
                if key.startswith("model_gain"):
                    ax.axhline(run["true_gain"]["n<=2"], color=col, lw=0.8, ls=":",
                               label=f"{label} true gain")
                if key.startswith("right_sign") and i == 0:  # chance +- 2 sigma of the states
                    half = 100 / np.sqrt(run.get("sign_states", 200))  # 2 sqrt(p q / n), p = 1 / 2
                    ax.axhspan(50 - half, 50 + half, color="grey", alpha=0.12, lw=0,
                               label="chance +- 2 sigma")
    for row in range(2):
        for ax, (key, title) in zip(axes[row], PANELS):
            if key.startswith("right_sign"):
                ax.axhline(50, color="grey", lw=0.8, ls=":", label="chance")
            if key.startswith("model_gain"):
                ax.axhline(0, color="grey", lw=0.6)
            if row == 0:
                ax.set_xscale("log")
            ax.set_xlabel("Adam updates" if row == 0 else "training minutes (one thread)")
            ax.set_title(title, fontsize=10)
            ax.grid(alpha=0.3)
    legend: dict[str, Any] = {}  # one legend under the panels, where it hides no curve
    for ax in axes[0]:
        for handle, text in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(text, handle)
    if legend:
        fig.legend(legend.values(), legend.keys(), loc="outside lower center", fontsize=8,
                   ncol=min(4, len(legend)))
    fig.suptitle("The paper's CNN ensemble pre-trained on a recording: held-out model quality")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def table(run: dict[str, Any]) -> str:
    """The learning curve of one run as a Markdown table."""
    g = run["true_gain"]
    head = ["Adam updates", "training min", "loss", "explained >= 1, held out",
            "same, training episodes"]
    if g:  # a static, noiseless env's run has the sign test
        head += ["right sign n <= 2", "right sign n <= 4",
                 f"predicted gain n <= 2 (true {g['n<=2']:+.2f})",
                 f"predicted gain n <= 4 (true {g['n<=4']:+.2f})"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in run["curve"]:
        loss = "-" if c["loss"] != c["loss"] else f"{c['loss']:.4f}"
        cells = [str(c["steps"]), f"{c['train_seconds'] / 60:.1f}", loss,
                 f"{100 * c['explained_step1+']:.1f} %",
                 f"{100 * c['train_explained_step1+']:.1f} %"]
        if g:
            cells += [f"{100 * c['right_sign_n<=2']:.1f} %", f"{100 * c['right_sign_n<=4']:.1f} %",
                      f"{c['model_gain_n<=2']:+.3f}", f"{c['model_gain_n<=4']:+.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def report(paths: Sequence[str], figure: str | None) -> int:
    """``--report A.json B.json``: the tables of finished (or partial) runs, and one figure with
    all their curves."""
    merged: dict[str, Any] = {"runs": {}}
    for path in paths:
        merged["runs"].update(json.loads(Path(path).read_text())["runs"])
    for label, run in merged["runs"].items():
        print(f"{label} ({run['config']}, batch {run['batch']}, {run['train_episodes']} recorded "
              f"episodes)\n\n{table(run)}\n")
    if figure:
        plot(merged, figure)
    return 0


def resume(parser: argparse.ArgumentParser, args: argparse.Namespace, agent,
           run: dict[str, Any]) -> tuple[list[dict[str, Any]], int, float]:
    """The checkpoint ``args.resume`` loaded into ``agent`` (weights and Adam state), after
    checking that it and the run's ``--json`` are this run's: (the curve so far, its steps, its
    training seconds). Any mismatch is a ``parser.error`` that names it."""
    path = Path(args.resume)
    if not path.is_file():
        parser.error(f"--resume: no checkpoint at {path}")
    if not args.json or not Path(args.json).is_file():
        parser.error("--resume needs --json, the run's JSON file with its curve so far")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ckpt, dict) or not {"config", "env", "steps", "dynamics",
                                          "optimizer"} <= set(ckpt):
        parser.error(f"--resume: {path} is not an ensemble_scale checkpoint")
    if ckpt["env"] != args.env:
        parser.error(f"--resume: {path} was trained on {ckpt['env']}, not {args.env}")
    mine = dataclasses.asdict(agent.config)
    differ = sorted(k for k in set(mine) | set(ckpt["config"])
                    if mine.get(k) != ckpt["config"].get(k))
    if differ:
        parser.error(f"--resume: {path} has another config (fields {', '.join(differ)})")
    steps = int(ckpt["steps"])
    if steps >= args.steps:
        parser.error(f"--resume: the checkpoint has {steps} steps already (--steps {args.steps})")
    prev = json.loads(Path(args.json).read_text()).get("runs", {}).get(args.env)
    if prev is None:
        parser.error(f"--resume: {args.json} has no run on {args.env}")
    prev.setdefault("record_seed", 0)  # the runs from before --record-seed recorded from 0
    for key in ("config", "batch", "parameters", "train_episodes", "sign_states", "record_seed"):
        if prev.get(key) != run[key]:
            parser.error(f"--resume: {args.json} has {key} = {prev.get(key)!r}, "
                         f"this run {run[key]!r}")
    curve = [c for c in prev["curve"] if c["steps"] <= steps]
    if not curve or curve[-1]["steps"] != steps:
        parser.error(f"--resume: {args.json} has no mark at the checkpoint's {steps} steps")
    agent.dynamics.load_state_dict(ckpt["dynamics"])
    agent.dynamics_optimizer.load_state_dict(ckpt["optimizer"])
    return curve, steps, float(curve[-1]["train_seconds"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--report", nargs="+", default=None, metavar="JSON",
                        help="only print the tables of these runs' JSON files (and --figure)")
    parser.add_argument("--env", default="NCPA-StaticSI-v0")
    parser.add_argument("--config", default=DEFAULT_CONFIG, metavar="PRESET[:FIELD=JSON,...]")
    parser.add_argument("--train-episodes", type=int, default=16_000,
                        help="recorded training episodes of 20 steps")
    parser.add_argument("--record-seed", type=int, default=0,
                        help="reset seed of the first recorded training episode (a dynamic env's "
                             "must keep the held-out seeds 100 / 101 out of the recording)")
    parser.add_argument("--eval-episodes", type=int, default=96)
    parser.add_argument("--closed-fraction", type=float, default=0.25)
    parser.add_argument("--sign-states", type=int, default=200)
    parser.add_argument("--train-score-episodes", type=int, default=96,
                        help="training episodes scored for the over-fitting check")
    parser.add_argument("--steps", type=int, default=400_000, help="Adam updates (paper ~400k)")
    parser.add_argument("--minutes", type=float, default=None,
                        help="training wall-time budget (scoring excluded)")
    parser.add_argument("--batch", type=int, default=None, help="default: the config's (64)")
    parser.add_argument("--marks", nargs="+", type=int, default=None,
                        help="step counts to score at (default: 0, a geometric start, every 20k)")
    parser.add_argument("--every", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--cache", default=None, help="dataset cache folder ('none': no cache)")
    parser.add_argument("--json", default=None)
    parser.add_argument("--figure", default=None)
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--resume", default=None, metavar="CHECKPOINT",
                        help="continue the run that wrote this checkpoint (and --json)")
    args = parser.parse_args(argv)
    if args.report:
        return report(args.report, args.figure)

    import gymnasium as gym

    import ncpa_gym  # noqa: F401
    from ncpa_gym.optics import cache_dir
    from po4ncpa_agent import PO4NCPA

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    label, cfg = mq.parse_config(args.config)
    cfg = cfg.replace(seed=args.seed) if hasattr(cfg, "seed") else cfg
    env = gym.make(args.env)
    u = env.unwrapped
    # the sign test renders a state's counterfactual commands with the exact optics: a static,
    # noiseless env's (a moving or noisy one's states have no fixed truth to render)
    sign_test = not (u.core.config.dynamic or u.core.config.noise)
    first_seed, end_seed = args.record_seed, args.record_seed + args.train_episodes
    if u.core.config.dynamic and first_seed <= 101 and end_seed > 100:
        parser.error("the recording's reset seeds would include the held-out 100 / 101 of the "
                     "dynamic evaluation: give --record-seed (e.g. 10000000)")
    cache = None if args.cache == "none" else Path(args.cache or cache_dir())
    t0 = time.perf_counter()
    train_set = mq.cached_dataset(args.env, args.train_episodes, args.closed_fraction,
                                  args.record_seed, cache)
    record_s = time.perf_counter() - t0
    test_set = mq.cached_dataset(args.env, args.eval_episodes, args.closed_fraction,
                                 mq.EVAL_SEED, cache)
    n_fit = min(args.train_score_episodes, len(train_set))
    fit_set = mq.Dataset(**{k: v[:n_fit] for k, v in train_set.__dict__.items()
                            if k != "z_max"}, z_max=train_set.z_max)
    coords = u.core.optics.focal_coords
    core_mask = np.hypot(*np.meshgrid(coords, coords)) < 2.0
    order = mq.radial_orders(u.mode_indices)
    z_max = np.asarray(u.core.z_max)
    states = mq.sign_states(test_set, args.sign_states, 1) if sign_test else np.zeros((0, 2))
    sign = {}
    for nmax in (2, 4) if sign_test else ():
        cand = mq.sign_candidates(test_set, states, z_max, (order % 2 == 0) & (order <= nmax))
        sign[f"n<={nmax}"] = {"states": states, "candidates": cand,
                              "true": mq.true_rewards(env, test_set, states, cand)}
    true_gain = {k: float((v["true"][:, 0] - v["true"][:, 2]).mean()) for k, v in sign.items()}
    ftr = fit_set.transitions()
    fit_sel = ftr["step"] >= 1

    agent = PO4NCPA(env, cfg, verbose=0)
    batch = args.batch or cfg.batch_size
    n_params = sum(p.numel() for p in agent.dynamics.parameters())
    marks = args.marks if args.marks is not None else default_marks(args.steps, args.every)
    print(f"{args.env}: {len(train_set)} training episodes ({len(train_set) * 20} transitions, "
          f"ready in {record_s:.0f} s), {len(test_set)} held-out; {label}, {n_params} parameters, "
          f"batch {batch}; " + (f"true gains {true_gain}" if sign_test else
                                "no sign test (a dynamic or noisy env)"), flush=True)
    run = {"config": label, "batch": batch, "parameters": n_params, "sign_states": len(states),
           "record_seed": args.record_seed,
           "train_episodes": len(train_set), "record_seconds": record_s,
           "true_gain": true_gain, "curve": []}
    results = {"env": args.env, "runs": {args.env: run}}
    start_steps, start_seconds = 0, 0.0
    if args.resume:
        run["curve"], start_steps, start_seconds = resume(parser, args, agent, run)
        print(f"resumed from {args.resume} at {start_steps} steps, "
              f"{start_seconds / 60:.1f} training minutes", flush=True)

    def on_mark(model, info):
        res = mq.score(model, u.reward_fn, test_set, core_mask, sign)
        pred = mq.predict_batched(model, ftr["images"][fit_sel], ftr["prev_action"][fit_sel],
                                  ftr["action"][fit_sel])
        res["train_explained_step1+"] = mq.explained(pred, ftr["images"][fit_sel, 0],
                                                     ftr["next_image"][fit_sel])
        run["curve"].append({**info, **res})
        line = (f"  {info['steps']:>7} steps, {info['train_seconds'] / 60:6.1f} min "
                f"(loss {info['loss']:.4f}): explained >= 1 {100 * res['explained_step1+']:.1f} % "
                f"(train {100 * res['train_explained_step1+']:.1f} %)")
        if sign:
            line += (f", right sign {100 * res['right_sign_n<=2']:.1f} / "
                     f"{100 * res['right_sign_n<=4']:.1f} %, gain {res['model_gain_n<=2']:+.3f} / "
                     f"{res['model_gain_n<=4']:+.3f} (true {true_gain['n<=2']:+.3f} / "
                     f"{true_gain['n<=4']:+.3f})")
        print(line, flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=1))
        if args.figure:
            plot(results, args.figure)
        if args.checkpoint:
            save_checkpoint(args.checkpoint, agent, args.env, info["steps"])

    out = pretrain(agent, train_set, args.steps, args.minutes, batch, marks, on_mark, args.seed,
                   start_steps, start_seconds)
    print(f"done: {out['steps']} steps in {out['train_seconds'] / 60:.1f} training minutes "
          f"({out['wall_seconds'] / 60:.1f} wall)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
