"""``po4ncpa``: train and evaluate the PO4NCPA agent from the command line (``evaluate`` runs
``ncpa-bench compare`` on the checkpoint).

Examples::

    po4ncpa train --env NCPA-StaticSI-v0 --episodes 2000 --logdir runs/si --checkpoint runs/si.pt
    po4ncpa train --resume runs/si.pt --episodes 4000 --checkpoint runs/si.pt   # continue to 4000
    po4ncpa evaluate --checkpoint runs/si.pt --episodes 100
    po4ncpa info --checkpoint runs/si.pt
    po4ncpa train-latent --env NCPA-DynamicSI-v0 --time-limit 60 --checkpoint runs/latent.pt
    po4ncpa imitate --env NCPA-StaticSI-v0 --time-limit 60 --checkpoint runs/si_dagger.pt
    po4ncpa convert old_latent.pt latent.pt --env-kwargs '{}'   # a latent-policy checkpoint of the old format
    po4ncpa truncate latent.pt latent_50.pt --extra-modes 50     # the same controller on 50 extra modes

``--episodes`` is the TOTAL number of training episodes (warm-up included); with ``--resume`` the
run continues from the checkpoint's episode count up to it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from .config import (IMITATION_FIELD_DOCS, LATENT_FIELD_DOCS, PRESETS, ImitationConfig, LatentPolicyConfig,
                     PO4NCPAConfig, _parse_field_docs)
from .tracked_config import (ACQUISITIONS, ESTIMATORS, RELOCK_FROM, TWIN_OF, ControlConfig, EstimatorConfig,
                             SupervisorConfig, TrackedConfig)

#: the TrackedConfig fields the CLI sets (``--NAME``), with their choices; the others (the wind,
#: the refinement) are not CLI options
_TRACKED_CHOICES = {"fit": ESTIMATORS, "twin_of": TWIN_OF, "acquisition": ACQUISITIONS,
                    "relock_from": RELOCK_FROM}
_TRACKED_SKIPPED = ("wind", "refinement")


def _bool(text: str) -> bool:
    value = text.strip().lower()
    if value in ("1", "true", "yes", "on"):
        return True
    if value in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


# CLI flag -> config field, for the hyper-parameters one commonly overrides
_OVERRIDES: dict[str, tuple[str, Any]] = {
    "--ensemble-size": ("ensemble_size", int),
    "--dynamics-iterations": ("dynamics_iterations", int),
    "--policy-iterations": ("policy_iterations", int),
    "--batch-size": ("batch_size", int),
    "--horizon-min": ("horizon_min", int),
    "--horizon-max": ("horizon_max", int),
    "--warmup-episodes": ("warmup_episodes", int),
    "--warmup-action-std": ("warmup_action_std", float),
    "--dynamics-pretrain-iterations": ("dynamics_pretrain_iterations", int),
    "--pretrain-episodes": ("pretrain_episodes", int),
    "--dynamics-model": ("dynamics_model", str),
    "--optics-zonal-iterations": ("optics_zonal_iterations", int),
    "--optics-clip-leak": ("optics_clip_leak", float),
    "--flatten-dm-fraction": ("flatten_dm_fraction", float),
    "--exploration-std": ("exploration_std", float),
    "--disagreement-penalty": ("disagreement_penalty", float),
    "--policy-start-recent": ("policy_start_recent", int),
    "--action-penalty": ("action_penalty", float),
    "--lr-dynamics": ("lr_dynamics", float),
    "--lr-policy": ("lr_policy", float),
    "--grad-clip-policy": ("grad_clip_policy", float),
    "--dyn-hidden": ("dyn_hidden", int),
    "--dyn-joint-layers": ("dyn_joint_layers", int),
    "--dyn-multiplicative": ("dyn_multiplicative", _bool),
    "--dyn-gate-channels": ("dyn_gate_channels", int),
    "--dyn-gate-hidden": ("dyn_gate_hidden", int),
    "--action-scale": ("action_scale", float),
    "--policy-twin-odd": ("policy_twin_odd", _bool),
    "--rollout": ("rollout", str),
    "--threads": ("num_threads", int),
    "--eval-every": ("eval_every", int),
    "--eval-episodes": ("eval_episodes", int),
    "--checkpoint-every": ("checkpoint_every", int),
}


def _int_tuple(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from exc


def _env_kwargs(text: str) -> dict[str, Any]:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"--env-kwargs must be a JSON object: {exc}") from exc
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError("--env-kwargs must be a JSON object")
    return value


def build_parser() -> argparse.ArgumentParser:
    docs = PO4NCPAConfig.field_docs()
    parser = argparse.ArgumentParser(prog="po4ncpa", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n\n", 1)[1])
    sub = parser.add_subparsers(dest="command", required=True)

    tr = sub.add_parser("train", help="train an agent (Algorithm 1)",
                        description="Train PO4NCPA on an env; defaults are the paper's values.")
    tr.add_argument("--env", help="env id, e.g. NCPA-StaticSI-v0 (default with --resume: the "
                                  "checkpoint's env)")
    tr.add_argument("--env-kwargs", type=_env_kwargs, default=None,
                    help='JSON keywords for gymnasium.make, e.g. \'{"noise": true}\'')
    tr.add_argument("--episodes", type=int, required=True,
                    help="total training episodes (warm-up included)")
    tr.add_argument("--logdir", help="TensorBoard log directory")
    tr.add_argument("--checkpoint", help="checkpoint written at the end (and every "
                                         "--checkpoint-every episodes)")
    tr.add_argument("--fine-tune", metavar="CHECKPOINT", default=None,
                    help="continue a trained agent's Algorithm 1 on another bench (--env, "
                         "--env-kwargs, e.g. a bench error) with fresh replay data and "
                         "optimisers: a small checkpoint will do; --episodes counts the new "
                         "episodes")
    tr.add_argument("--resume", help="checkpoint to resume from (config taken from it; the "
                                     "overrides below still apply)")
    tr.add_argument("--pretrained-dynamics", metavar="PATH", default=None,
                    help="beyond the paper ('pre-trained in simulation'): start Algorithm 1 from "
                         "the CNN ensemble that `python -m benchmarks.research.ensemble_scale "
                         "--checkpoint PATH` pre-trained on recorded transitions of the same env "
                         "(its layout must be the agent's: e.g. --preset cpu-30min "
                         "--ensemble-size 1 for that module's default)")
    tr.add_argument("--device", choices=["cpu", "cuda", "auto"], default=None,
                    help="torch device (default: auto = CUDA when available)")
    tr.add_argument("--seed", type=int, default=None, help=docs.get("seed"))
    tr.add_argument("--small-checkpoint", metavar="PATH",
                    help="also write a small inference checkpoint (no replay data, no optimiser "
                         "state, float16 weights)")
    tr.add_argument("--preset", choices=sorted(PRESETS), default=None,
                    help="base configuration that the other options override: 'paper' (the "
                         "default, Table 1), 'cpu-30min' (measured for a 30-minute CPU budget) "
                         "or 'optics' (the optics-structured model, beyond the paper)")
    tr.add_argument("--time-limit", type=float, default=None, metavar="MINUTES",
                    help="stop after this much training wall time (the checkpoint is written); on "
                         "dynamic envs the flat-DM resets also end at --flatten-dm-fraction "
                         "(0.8) of it, if before that fraction of --episodes")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    tr.add_argument("--dyn-channels", type=_int_tuple, default=None, help=docs.get("dyn_channels"))
    tr.add_argument("--policy-hidden", type=_int_tuple, default=None, help=docs.get("policy_hidden"))
    tr.add_argument("--train-during-warmup", action="store_true", default=None,
                    help=docs.get("train_during_warmup"))
    for flag, (name, typ) in _OVERRIDES.items():
        tr.add_argument(flag, type=typ, default=None, dest=name, help=docs.get(name))

    ev = sub.add_parser("evaluate", help="ncpa-bench compare on a checkpoint's policy",
                        description="Runs ncpa-bench compare (the project's one evaluation: the "
                                    "env's protocol, its table, OUT/results.json and the figures) "
                                    "on the checkpoint's policy, on the checkpoint's env unless "
                                    "--env is given.")
    ev.add_argument("--checkpoint", required=True)
    ev.add_argument("--env", help="env id (default: the checkpoint's env)")
    ev.add_argument("--env-kwargs", type=_env_kwargs, default=None,
                    help="JSON env keywords (default: the checkpoint's, on its env)")
    ev.add_argument("--episodes", type=int, default=None,
                    help="static protocol: episodes (default 100); the dynamic protocol runs one")
    ev.add_argument("--steps", type=int, default=None,
                    help="steps per episode (default: the static env's limit; dynamic 5000)")
    ev.add_argument("--seed", type=int, default=1_000_000, help="reset seed of the first episode")
    ev.add_argument("--references", action="store_true",
                    help="also evaluate open loop (zero command) and fitting (oracle DM)")
    ev.add_argument("--out", default=None, help="ncpa-bench compare's --out (default: its own)")
    ev.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    ev.add_argument("--no-progress", action="store_true", help="no progress bars")
    ev.add_argument("--device", choices=["cpu"], default="cpu",
                    help="kept for old command lines: ncpa-bench compare evaluates on the CPU")
    ev.add_argument("--json", action="store_true", help=argparse.SUPPRESS)

    lt = sub.add_parser("train-latent", help="train the latent-state policy of a tracked controller, "
                                             "or save its integrator (beyond the paper)",
                        description="Train a PO4NCPA policy on the optics model's tracked state "
                                    "(po4ncpa_agent.latent_policy, beyond the paper), or with --law "
                                    "integrator save the integrator's controller untrained. The "
                                    "controller's options (estimator, control law, supervisor) are "
                                    "po4ncpa_agent.tracked_config's fields; unset, they take the "
                                    "defaults of the env's focal plane.")
    lt.add_argument("--env", required=True, help="env id: an SI, PC or VVC env")
    lt.add_argument("--env-kwargs", type=_env_kwargs, default=None,
                    help='JSON keywords for gymnasium.make')
    lt.add_argument("--model", default="calibration", metavar="calibration|PATH",
                    help="the optics model: the env's calibration (default) or a PO4NCPA "
                         "checkpoint's")
    lt.add_argument("--law", choices=("policy", "integrator"), default="policy",
                    help="the control law: the latent-state policy, trained (default), or the "
                         "integrator (saved at once, nothing trained)")
    for part, cls in (("estimator", EstimatorConfig), ("control", ControlConfig),
                      ("supervisor", SupervisorConfig)):
        docs = _parse_field_docs(cls)
        group = lt.add_argument_group(f"{part} (TrackedConfig.{part}, {cls.__name__})")
        for f in dataclasses.fields(cls):
            if f.name in _TRACKED_SKIPPED:
                continue
            flag, kind = "--" + f.name.replace("_", "-"), f.type.split(" |")[0]
            if kind == "bool":
                group.add_argument(flag, action=argparse.BooleanOptionalAction, default=None,
                                   dest=f"tracked_{f.name}", help=docs.get(f.name))
            else:
                group.add_argument(flag, type={"int": int, "float": float, "str": str}[kind], default=None,
                                   choices=_TRACKED_CHOICES.get(f.name), dest=f"tracked_{f.name}",
                                   metavar=None if f.name in _TRACKED_CHOICES else f.name.upper(),
                                   help=docs.get(f.name))
    lt.add_argument("--episodes", type=int, default=1_000_000, help="training episodes")
    lt.add_argument("--time-limit", type=float, default=None, metavar="MINUTES",
                    help="stop after this much training time (schedule and lr decay follow it)")
    lt.add_argument("--checkpoint", required=True, help="output file (also written every "
                                                         "--checkpoint-every episodes)")
    lt.add_argument("--checkpoint-every", type=int, default=100)
    lt.add_argument("--logdir", help="TensorBoard log directory")
    lt.add_argument("--threads", type=int, default=None, help="torch threads")
    lt.add_argument("--no-progress", action="store_true", help="no progress bar")
    training = lt.add_argument_group("training (LatentPolicyConfig)")
    for f in dataclasses.fields(LatentPolicyConfig):  # its scalar options, annotations as text
        typ = {"int": int, "float": float, "str": str}.get(f.type)
        if typ is not None:
            training.add_argument("--" + f.name.replace("_", "-"), type=typ, default=None,
                                  dest=f"latent_{f.name}", help=LATENT_FIELD_DOCS.get(f.name))

    im = sub.add_parser("imitate", help="train the paper's image policy by imitation (DAgger) of "
                                        "a simulation teacher (beyond the paper)",
                        description="Train the paper's image policy (its inputs, network and "
                                    "inference cost) by DAgger on a teacher that reads the "
                                    "simulation's truth, with a known alternating probe "
                                    "(po4ncpa_agent.imitation, beyond the paper). The checkpoint "
                                    "is a PO4NCPA one: po4ncpa evaluate, ncpa-bench compare "
                                    "(po4ncpa:PATH) and po4ncpa train --resume take it.")
    im.add_argument("--env", required=True, help="env id, e.g. NCPA-StaticSI-v0")
    im.add_argument("--env-kwargs", type=_env_kwargs, default=None,
                    help="JSON keywords for gymnasium.make")
    im.add_argument("--preset", choices=sorted(PRESETS), default="paper",
                    help="the PO4NCPA configuration whose policy network is trained (its "
                         "policy_* fields; default: the paper's)")
    im.add_argument("--checkpoint", required=True, help="output file (written after every round)")
    im.add_argument("--time-limit", type=float, default=None, metavar="MINUTES",
                    help="stop after the first round that ends past this much training time")
    im.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    im.add_argument("--intensity-head", action="store_true",
                    help=PO4NCPAConfig.field_docs().get("policy_intensity_head"))
    im.add_argument("--demodulated-head", action="store_true",
                    help=PO4NCPAConfig.field_docs().get("policy_demodulated_head"))
    im.add_argument("--no-progress", action="store_true", help="no progress bar")
    for f in dataclasses.fields(ImitationConfig):
        typ = {"int": int, "float": float, "str": str}.get(f.type)
        im.add_argument("--" + f.name.replace("_", "-"), type=typ, default=None,
                        dest=f"imitation_{f.name}", help=IMITATION_FIELD_DOCS.get(f.name))

    info = sub.add_parser("info", help="print a checkpoint's config and counters")
    info.add_argument("--checkpoint", required=True)

    cv = sub.add_parser("convert", help="rewrite a latent-policy checkpoint of an earlier format "
                                        "(po4ncpa-latent-1, po4ncpa-latent 2) as a tracked-controller one")
    cv.add_argument("old", help="the old checkpoint (the first format is read with full unpickling: "
                                "only files you trust)")
    cv.add_argument("new", help="where to write the converted checkpoint")
    cv.add_argument("--env-kwargs", type=_env_kwargs, default=None,
                    help="first format only: JSON object, the kwargs of the env it was trained on, "
                         "which that format did not record ('{}' for the registered defaults)")

    tr = sub.add_parser("truncate", help="a tracked-controller checkpoint on fewer of its model's extra "
                                         "modes (a faster fit; the policy reads the dropped modes as zero)")
    tr.add_argument("checkpoint", help="the tracked-controller checkpoint (po4ncpa-tracked)")
    tr.add_argument("new", help="where to write the truncated checkpoint")
    tr.add_argument("--extra-modes", type=int, required=True,
                    help="the extra modes to keep: the first N of the model's")

    pl = sub.add_parser("plot", help="learning curve (PNG) from a checkpoint's training history")
    pl.add_argument("--checkpoint", required=True)
    pl.add_argument("--out", required=True, help="output image path, e.g. curve.png")
    pl.add_argument("--smooth", type=int, default=50, help="moving-average width (episodes)")
    pl.add_argument("--reference", action="append", default=[], metavar="NAME=STREHL",
                    help="horizontal reference line, e.g. 'open loop=0.9677' (repeatable)")
    pl.add_argument("--light-reference", action="append", default=[], metavar="NAME=LIGHT",
                    help="reference line on the coronagraphic-light panel (coronagraphic envs), "
                         "e.g. 'fitting-delay=0.00217' (repeatable)")
    pl.add_argument("--title", default="")
    return parser


def _config_changes(args: argparse.Namespace) -> dict[str, Any]:
    changes: dict[str, Any] = {}
    for _, (name, _) in _OVERRIDES.items():
        value = getattr(args, name, None)
        if value is not None:
            changes[name] = value
    for name in ("dyn_channels", "policy_hidden", "train_during_warmup", "seed", "device"):
        value = getattr(args, name, None)
        if value is not None:
            changes[name] = value
    return changes


def cmd_train(args: argparse.Namespace) -> int:
    changes = _config_changes(args)
    if args.episodes < 1:
        raise SystemExit("po4ncpa train: --episodes must be >= 1")
    if args.fine_tune:
        return _fine_tune(args, changes)
    if not args.resume:
        if not args.env:
            raise SystemExit("po4ncpa train: --env is required (or --resume a checkpoint)")
        try:  # validate before the (slow) imports of torch and the envs
            cfg = PRESETS[args.preset or "paper"].replace(**changes)
        except (TypeError, ValueError) as exc:
            raise SystemExit(f"po4ncpa train: {exc}")
    elif args.pretrained_dynamics:
        raise SystemExit("po4ncpa train: --pretrained-dynamics starts a new agent; a resumed "
                         "checkpoint has its own dynamics")
    elif args.preset is not None:
        raise SystemExit("po4ncpa train: --preset does not apply to --resume (the configuration "
                         "comes from the checkpoint; options still override it)")
    elif not Path(args.resume).is_file():
        raise SystemExit(f"po4ncpa train: --resume {args.resume}: no such file")

    import gymnasium as gym

    try:
        import ncpa_gym  # noqa: F401  (registers the NCPA envs)
    except ImportError:
        pass
    from .agent import PO4NCPA

    if args.resume:
        agent = PO4NCPA.load(args.resume, env=None, config_overrides=changes,
                             tensorboard_log=args.logdir, verbose=0 if args.no_progress else 1)
        if agent.buffer.num_episodes == 0 and agent.num_episodes > 0:
            raise SystemExit(f"po4ncpa train: {args.resume} holds no replay data "
                             "(a small checkpoint); it cannot be resumed")
        env_id = args.env or agent.env_id
        if env_id is None:
            raise SystemExit("po4ncpa train: the checkpoint names no env; pass --env")
        kwargs = args.env_kwargs if args.env_kwargs is not None else (
            agent.env_kwargs if env_id == agent.env_id else {})
        agent.set_env(gym.make(env_id, **kwargs))
        agent.env_id, agent.env_kwargs = env_id, dict(kwargs)
    else:
        try:
            agent = PO4NCPA(args.env, cfg, tensorboard_log=args.logdir,
                            env_kwargs=args.env_kwargs, verbose=0 if args.no_progress else 1)
        except gym.error.Error as exc:
            raise SystemExit(f"po4ncpa train: cannot make env {args.env!r}: {exc}")
        if args.pretrained_dynamics:
            try:
                steps = agent.load_pretrained_dynamics(args.pretrained_dynamics)
            except (OSError, ValueError) as exc:
                raise SystemExit(f"po4ncpa train: --pretrained-dynamics: {exc}")
            print(f"pre-trained in simulation: the CNN ensemble of {args.pretrained_dynamics} "
                  f"({steps} Adam steps)")
    remaining = args.episodes - agent.num_episodes
    if remaining <= 0:
        print(f"checkpoint already at {agent.num_episodes} >= --episodes {args.episodes}; nothing to do")
        return 0
    if args.time_limit is not None and not args.time_limit > 0:
        raise SystemExit("po4ncpa train: --time-limit must be > 0 minutes")
    t0 = time.perf_counter()
    eval_env = None
    if agent.config.eval_every:
        eval_env = gym.make(agent.env_id, **agent.env_kwargs) if agent.env_id else None
    # with --time-limit the flatten-DM schedule of the dynamic envs also switches at
    # flatten_dm_fraction of the time budget (the time already trained plus this limit)
    agent.learn(remaining, checkpoint_path=args.checkpoint,
                progress_bar=not args.no_progress, schedule_episodes=args.episodes,
                eval_env=eval_env,
                time_limit=None if args.time_limit is None else 60.0 * args.time_limit)
    dt = time.perf_counter() - t0
    remaining = agent.num_episodes - (args.episodes - remaining)
    last = agent.history[-min(len(agent.history), 50):]
    sr = sum(r["strehl_last"] for r in last) / max(len(last), 1)
    print(f"trained {remaining} episodes in {dt:.0f} s (total {agent.num_episodes}); "
          f"mean last-step Strehl of the last {len(last)} training episodes: {sr:.4f}")
    t = agent.timings
    print(f"time: env {t['env']:.0f} s, dynamics {t['dynamics']:.0f} s, policy {t['policy']:.0f} s"
          + (f", pre-training {t['pretrain']:.0f} s" if t.get("pretrain") else ""))
    if args.checkpoint:
        print(f"checkpoint: {args.checkpoint}")
    if args.small_checkpoint:
        agent.save(args.small_checkpoint, include_replay=False, include_optimizers=False,
                   half_precision=True)
        print(f"small checkpoint: {args.small_checkpoint}")
    agent.close()
    return 0


def _fine_tune(args: argparse.Namespace, changes: dict[str, Any]) -> int:
    """``po4ncpa train --fine-tune CHECKPOINT``: the agent's networks (policy and dynamics) go on
    learning with Algorithm 1 on ``--env`` / ``--env-kwargs``, from an empty replay buffer and
    new optimisers (a bench is new data); ``--episodes`` more episodes, no warm-up."""
    if args.resume or args.preset is not None or args.pretrained_dynamics:
        raise SystemExit("po4ncpa train: --fine-tune takes its configuration and networks from "
                         "the checkpoint; --resume, --preset and --pretrained-dynamics do not "
                         "apply")
    if not Path(args.fine_tune).is_file():
        raise SystemExit(f"po4ncpa train: --fine-tune {args.fine_tune}: no such file")
    if not args.checkpoint:
        raise SystemExit("po4ncpa train: --fine-tune needs --checkpoint (where the fine-tuned "
                         "agent goes)")
    if args.time_limit is not None and not args.time_limit > 0:
        raise SystemExit("po4ncpa train: --time-limit must be > 0 minutes")

    import gymnasium as gym

    import ncpa_gym  # noqa: F401  (registers the NCPA envs)

    from .agent import PO4NCPA

    trained = PO4NCPA.load(args.fine_tune, env=None, verbose=0)
    env_id = args.env or trained.env_id
    if env_id is None:
        raise SystemExit("po4ncpa train: the checkpoint names no env; pass --env")
    kwargs = args.env_kwargs if args.env_kwargs is not None else (
        trained.env_kwargs if env_id == trained.env_id else {})
    try:
        agent = PO4NCPA(env_id, trained.config.replace(**changes), env_kwargs=kwargs,
                        tensorboard_log=args.logdir, verbose=0 if args.no_progress else 1)
    except gym.error.Error as exc:
        raise SystemExit(f"po4ncpa train: cannot make env {env_id!r}: {exc}")
    agent.policy.load_state_dict(trained.policy.state_dict())
    if trained.dynamics is not None:
        agent.dynamics.load_state_dict(trained.dynamics.state_dict())
    # past the warm-up: the policy acts and both networks train from the first episode
    agent.num_episodes = agent.schedule_total = max(agent.config.warmup_episodes,
                                                    trained.num_episodes)
    agent.num_timesteps = trained.num_timesteps
    start = agent.num_episodes
    t0 = time.perf_counter()
    agent.learn(args.episodes, checkpoint_path=args.checkpoint,
                progress_bar=not args.no_progress, schedule_episodes=start + args.episodes,
                time_limit=None if args.time_limit is None else 60.0 * args.time_limit)
    agent.save(args.checkpoint, include_replay=False, include_optimizers=False)
    last = agent.history[-min(len(agent.history), 50):]
    sr = sum(r["strehl_last"] for r in last) / max(len(last), 1)
    print(f"fine-tuned {agent.num_episodes - start} episodes on {env_id} {json.dumps(kwargs)} in "
          f"{time.perf_counter() - t0:.0f} s; mean last-step Strehl of the last {len(last)}: "
          f"{sr:.4f}; checkpoint: {args.checkpoint}")
    agent.close()
    return 0


def cmd_train_latent(args: argparse.Namespace) -> int:
    import gymnasium as gym
    import ncpa_gym  # noqa: F401  (registers the NCPA envs)
    import torch

    from .controller import TrackedController
    from .latent_policy import LatentPolicyAgent

    changes = {k[len("latent_"):]: v for k, v in vars(args).items()
               if k.startswith("latent_") and v is not None}
    options = {k[len("tracked_"):]: v for k, v in vars(args).items()
               if k.startswith("tracked_") and v is not None}
    if args.time_limit is not None and not args.time_limit > 0:
        raise SystemExit("po4ncpa train-latent: --time-limit must be > 0 minutes")
    if args.episodes < 1 or args.checkpoint_every < 1:
        raise SystemExit("po4ncpa train-latent: --episodes and --checkpoint-every must be >= 1")
    if args.law == "integrator" and changes:
        raise SystemExit(f"po4ncpa train-latent: --law integrator trains nothing: "
                         f"{', '.join('--' + k.replace('_', '-') for k in changes)} do not apply")
    try:
        cfg = LatentPolicyConfig(**changes)
        tracked = TrackedConfig.from_options(**options)
        env = gym.make(args.env, **(args.env_kwargs or {}))
    except (TypeError, ValueError, gym.error.Error) as exc:
        raise SystemExit(f"po4ncpa train-latent: {exc}")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    model = None
    if args.model != "calibration":
        if not Path(args.model).is_file():
            raise SystemExit(f"po4ncpa train-latent: --model {args.model}: no such file")
        from .agent import PO4NCPA
        model = PO4NCPA.load(args.model, verbose=0).dynamics
    try:
        if args.law == "integrator":
            TrackedController.from_env(env, tracked, model=model).save(args.checkpoint)
            print(f"saved the integrator's controller: {args.checkpoint}")
            return 0
        agent = LatentPolicyAgent(env, cfg, model=model, tracked=tracked, tensorboard_log=args.logdir)
    except ValueError as exc:
        raise SystemExit(f"po4ncpa train-latent: {exc}")
    t0 = time.perf_counter()
    agent.learn(args.episodes, progress_bar=not args.no_progress,
                time_limit=None if args.time_limit is None else 60.0 * args.time_limit,
                checkpoint_path=args.checkpoint, checkpoint_every=args.checkpoint_every)
    last = agent.history[-min(len(agent.history), 50):]
    key = agent.figure_key
    mean = sum(r[key] for r in last) / max(len(last), 1)
    print(f"trained {agent.num_episodes} episodes in {time.perf_counter() - t0:.0f} s; mean "
          f"{key} of the last {len(last)}: {mean:.5f}; checkpoint: {args.checkpoint}")
    return 0


def cmd_imitate(args: argparse.Namespace) -> int:
    changes = {f.name: getattr(args, f"imitation_{f.name}")
               for f in dataclasses.fields(ImitationConfig)
               if getattr(args, f"imitation_{f.name}") is not None}
    try:  # validate before the (slow) imports of torch and the envs
        config = ImitationConfig(**changes)
    except (TypeError, ValueError) as exc:
        raise SystemExit(f"po4ncpa imitate: {exc}")
    if args.time_limit is not None and not args.time_limit > 0:
        raise SystemExit("po4ncpa imitate: --time-limit must be > 0 minutes")
    if args.threads < 1:
        raise SystemExit("po4ncpa imitate: --threads must be >= 1")

    import gymnasium as gym
    import torch

    import ncpa_gym  # noqa: F401  (registers the NCPA envs)

    from .agent import PO4NCPA
    from .imitation import train_imitation

    torch.set_num_threads(args.threads)
    try:
        preset = PRESETS[args.preset]
        agent = PO4NCPA(args.env, preset.replace(
            policy_intensity_head=args.intensity_head or preset.policy_intensity_head,
            policy_demodulated_head=args.demodulated_head or preset.policy_demodulated_head),
            env_kwargs=args.env_kwargs, verbose=0)
    except gym.error.Error as exc:
        raise SystemExit(f"po4ncpa imitate: cannot make env {args.env!r}: {exc}")

    def log(row: dict[str, float]) -> None:
        agent.save(args.checkpoint, include_replay=False, include_optimizers=False)
        if args.no_progress:
            print(", ".join(f"{k} {v:.4g}" for k, v in row.items()), flush=True)

    rows = train_imitation(agent, config,
                           time_limit=None if args.time_limit is None else 60.0 * args.time_limit,
                           progress=not args.no_progress, log=log)
    last = rows[-1]
    print(f"DAgger: {len(rows)} rounds in {last['seconds']:.0f} s, {last['labelled']} labelled "
          f"states, final loss {last['loss']:.3g}; checkpoint: {args.checkpoint}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    """``ncpa-bench compare`` on the checkpoint's policy, run as a command (so that this package
    does not import ``benchmarks``, which imports it): the same protocol, table and files."""
    if args.json:
        raise SystemExit("po4ncpa evaluate: --json is gone; the results are in OUT/results.json "
                         "(ncpa-bench compare's file, --out)")
    if not Path(args.checkpoint).is_file():
        raise SystemExit(f"po4ncpa evaluate: --checkpoint {args.checkpoint}: no such file")
    import subprocess

    import torch

    try:
        data = torch.load(args.checkpoint, map_location="cpu", weights_only=True)
    except Exception as exc:  # not a torch file, or not one of ours
        raise SystemExit(f"po4ncpa evaluate: {args.checkpoint} is not a PO4NCPA checkpoint "
                         f"({type(exc).__name__})") from None
    if not isinstance(data, dict):
        raise SystemExit(f"po4ncpa evaluate: {args.checkpoint} is not a PO4NCPA checkpoint")
    env_id = args.env or data.get("env_id")
    if env_id is None:
        raise SystemExit("po4ncpa evaluate: the checkpoint names no env; pass --env")
    if args.env_kwargs is not None:
        kwargs = args.env_kwargs
    else:  # the checkpoint's keywords belong to its own env
        kwargs = (data.get("env_kwargs") or {}) if env_id == data.get("env_id") else {}
    agents = [f"po4ncpa:{args.checkpoint}"] + (["open-loop", "fitting"] if args.references else [])
    command = ["compare", "--env", env_id, "--agents", ",".join(agents), "--seed", str(args.seed)]
    for key, value in kwargs.items():
        command += ["--set", f"{key}={str(value).lower() if isinstance(value, bool) else repr(value)}"]
    if args.episodes is not None or "Dynamic" not in env_id:
        command += ["--episodes", str(100 if args.episodes is None else args.episodes)]
    if args.steps is not None:
        command += ["--steps", str(args.steps)]
    if args.out is not None:
        command += ["--out", args.out]
    command += [flag for flag, on in (("--no-figures", args.no_figures), ("--no-progress", args.no_progress))
                if on]
    print(f"po4ncpa evaluate: ncpa-bench {' '.join(command)}", file=sys.stderr, flush=True)
    return subprocess.run([sys.executable, "-m", "benchmarks.cli", *command]).returncode


def _check_rewrite(command: str, source: str, new: str, source_name: str) -> None:
    """Refuse a rewrite of a checkpoint whose input is missing or whose output is the input."""
    if not Path(source).is_file():
        raise SystemExit(f"po4ncpa {command}: {source}: no such file")
    if Path(new).resolve() == Path(source).resolve():
        raise SystemExit(f"po4ncpa {command}: NEW must differ from {source_name} (the old file is kept)")


def cmd_convert(args: argparse.Namespace) -> int:
    from .checkpoint_conversion import convert_checkpoint

    _check_rewrite("convert", args.old, args.new, "OLD")
    try:
        out = convert_checkpoint(args.old, args.new, args.env_kwargs)
    except ValueError as exc:
        raise SystemExit(f"po4ncpa convert: {exc}")
    print(f"wrote {out}")
    return 0


def cmd_truncate(args: argparse.Namespace) -> int:
    from .controller import TrackedController, read_checkpoint

    _check_rewrite("truncate", args.checkpoint, args.new, "CHECKPOINT")
    try:
        data = read_checkpoint(args.checkpoint)
        controller = TrackedController.from_checkpoint(data).with_extra_modes(args.extra_modes)
    except ValueError as exc:
        raise SystemExit(f"po4ncpa truncate: {exc}")
    controller.save(args.new, training=data["training"])
    print(f"wrote {args.new} ({args.extra_modes} extra modes)")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from .controller import LEGACY_FORMATS, LegacyCheckpointError, load_plain

    if not Path(args.checkpoint).is_file():
        raise SystemExit(f"po4ncpa info: --checkpoint {args.checkpoint}: no such file")
    try:
        data = load_plain(Path(args.checkpoint))
    except ValueError as exc:
        raise SystemExit(f"po4ncpa info: {exc}")
    if not isinstance(data, dict):
        raise SystemExit(f"po4ncpa info: {args.checkpoint} is not a PO4NCPA checkpoint")
    if data.get("format") in LEGACY_FORMATS:
        raise SystemExit(f"po4ncpa info: {LegacyCheckpointError(args.checkpoint, 'a latent-policy checkpoint of an earlier format')}")
    if data.get("training"):  # a tracked controller's trained policy: its counters
        data = {**data, "counters": {k: data["training"][k] for k in ("num_episodes", "num_timesteps",
                                                                     "train_seconds")}}
    out = {"format": data.get("format"), "version": data.get("version"),
           "env_id": data.get("env_id"), "env_kwargs": data.get("env_kwargs"),
           "counters": data.get("counters"), "timings": data.get("timings"),
           "has_replay": data.get("buffer") is not None,
           "has_optimizers": data.get("optimizers") is not None, "config": data.get("config")}
    if data.get("imitation"):  # po4ncpa imitate: its config and last round
        rounds = data["imitation"].get("rounds") or [{}]
        out["imitation"] = {"config": data["imitation"].get("config"), "rounds": len(rounds),
                            "last_round": rounds[-1]}
    print(json.dumps(out, indent=2, default=str))
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from .agent import PO4NCPA
    from .plots import plot_learning_curve

    if not Path(args.checkpoint).is_file():
        raise SystemExit(f"po4ncpa plot: --checkpoint {args.checkpoint}: no such file")
    refs: dict[str, float] = {}
    light_refs: dict[str, float] = {}
    for items, out, flag in ((args.reference, refs, "--reference NAME=STREHL"),
                             (args.light_reference, light_refs, "--light-reference NAME=LIGHT")):
        for item in items:
            name, sep, value = item.rpartition("=")
            try:
                out[name] = float(value)
            except ValueError:
                raise SystemExit(f"po4ncpa plot: expected {flag}, got {item!r}")
    from .controller import LegacyCheckpointError
    from .latent_policy import LatentPolicyAgent

    try:  # either kind of checkpoint: the two histories share their keys
        agent = LatentPolicyAgent.load(args.checkpoint)
    except LegacyCheckpointError as exc:
        raise SystemExit(f"po4ncpa plot: {exc}")
    except ValueError:
        agent = PO4NCPA.load(args.checkpoint, verbose=0)
    if not agent.history:
        raise SystemExit(f"po4ncpa plot: {args.checkpoint} holds no training history")
    out = plot_learning_curve(agent.history, args.out, references=refs, title=args.title,
                              smooth=args.smooth, light_references=light_refs)
    print(f"wrote {out}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    # The envs do many small numpy BLAS calls: a multi-threaded OpenBLAS makes them several times
    # slower on a small, shared CPU (measured: ~1 ms instead of 5-40 ms per step on 2 cores).
    # Only a default: an explicit OPENBLAS_NUM_THREADS wins; it has no effect if numpy was
    # already imported (the console script imports it after this line).
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "train":
            return cmd_train(args)
        if args.command == "train-latent":
            return cmd_train_latent(args)
        if args.command == "evaluate":
            return cmd_evaluate(args)
        if args.command == "imitate":
            return cmd_imitate(args)
        if args.command == "plot":
            return cmd_plot(args)
        if args.command == "convert":
            return cmd_convert(args)
        if args.command == "truncate":
            return cmd_truncate(args)
        return cmd_info(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
