"""Sweep files (TOML): what ``ncpa-bench sweep`` runs, checked and expanded into trials.

A sweep file names the envs and their keyword grids, the agents and their configuration grids, the
seeds, a training budget and the evaluation protocol. Every (env point, agent variant, seed) is one
:class:`Trial`; a reference (no training, deterministic) is one trial per env point. ``[[transfers]]``
add evaluation-only trials: a policy trained at one env point evaluated at others.

::

    name = "r0-sweep"                  # default: the file's stem
    description = "..."
    seeds = [0, 1, 2]                  # training seeds of the learned agents (default [0])
    metric = "strehl_mean"             # the headline metric (progress "best so far", figures)
    retries = 1                        # a failing trial is run again this many times

    [resources]                        # per trial; an agent may override it with its own table
    cpus = 1
    gpus = 0

    [train]                            # per trial; an agent may override it with its own table
    episodes = 2000                    # PO4NCPA: total episodes; SB3: episodes x max_episode_steps steps
    minutes = 120                      # wall-clock budget of the training (either or both)
    checkpoint_every = 50              # episodes between exact-resume checkpoints

    [evaluate]                         # ncpa_gym.evaluation.evaluate
    episodes = 500                     # static protocol (default 500); dynamic: steps (default 5000)
    seed = 1000000                     # the same evaluation screens for every trial
    discard = 20

    [[envs]]
    id = "NCPA-StaticSI-v0"
    kwargs = { remove_tip_tilt = false }   # any env keyword, the bench errors included
    grid = { r0 = [95, 30, 20, 15, 10] }   # the cartesian product of all grids

    [[agents]]
    name = "po4ncpa"                   # the label in tables (default: the type, or the algo)
    type = "po4ncpa"                   # po4ncpa | sb3 | reference
    preset = "cpu-30min"               # po4ncpa_agent.PRESETS
    config = { ensemble_size = 3 }     # PO4NCPAConfig fields
    grid = { lr_policy = [3e-4, 1e-3] }

    [[agents]]
    type = "sb3"
    algo = "ppo"                       # ppo | sac | td3 | a2c | ddpg
    hyperparams = { learning_rate = 3e-4 }
    grid = { gamma = [0.9, 0.95] }

    [[agents]]
    type = "reference"
    name = "fitting"                   # open-loop | fitting | fitting-delay, or a classical controller:
                                       # fast-and-furious | efc | optics-feedback | ... (nothing trained)

    [[transfers]]                      # evaluate trained policies elsewhere
    agent = "po4ncpa"
    from = { r0 = 20 }                 # the training trials whose env keywords match
    to = { r0 = [15, 10] }             # evaluated here (a grid)

Nothing here imports Ray, torch or the envs' physics: a sweep file is checked in a fraction of a
second, and every mistake is a :class:`SweepError` with a one-line message naming the key.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

__all__ = ["SweepError", "Trial", "Sweep", "load_sweep", "parse_sweep", "HIGHER_IS_BETTER", "METRICS"]

#: summary metrics of :class:`ncpa_gym.evaluation.EvaluationResult` a sweep can rank by
METRICS = ("strehl_mean", "strehl_median", "strehl_long_exposure", "coronagraphic_light_mean",
           "coronagraphic_light_median", "residual_rms_nm_mean", "residual_rms_nm_median",
           "residual_rms_control_nm_mean", "residual_rms_control_nm_median", "reward_mean", "return_mean")
HIGHER_IS_BETTER = {"strehl_mean", "strehl_median", "strehl_long_exposure", "reward_mean", "return_mean"}

_TOP_KEYS = {"name", "description", "seeds", "metric", "retries", "resources", "train", "evaluate", "envs",
             "agents", "transfers"}
_RESOURCE_KEYS = {"cpus", "gpus"}
_TRAIN_KEYS = {"episodes", "minutes", "checkpoint_every"}
_EVAL_KEYS = {"episodes", "steps", "seed", "discard"}
_ENV_KEYS = {"id", "kwargs", "grid"}
_AGENT_KEYS = {"po4ncpa": {"name", "type", "preset", "config", "grid", "train", "resources"},
               "sb3": {"name", "type", "algo", "hyperparams", "grid", "n_envs", "train", "resources"},
               "reference": {"name", "type", "resources"}}
_TRANSFER_KEYS = {"agent", "env", "from", "to"}
_EXTRA_ENV_KWARGS = ("max_episode_steps",)


class SweepError(ValueError):
    """A bad sweep file; the message is one line and names the key."""


@dataclass(frozen=True)
class Trial:
    """One run of a sweep: train (where the agent trains), evaluate, write ``OUT/trials/NAME/``."""

    name: str
    kind: str  # "po4ncpa" | "sb3" | "reference" | "transfer"
    agent: str  # the agent's label in tables
    env_id: str
    env_kwargs: dict[str, Any]
    #: what identifies the trial in tables and figures beside agent and env: the swept env keywords
    #: and agent settings (for a transfer, the keywords it is evaluated at, plus ``trained_at``)
    point: dict[str, Any]
    seed: Optional[int]
    agent_config: dict[str, Any]
    train: dict[str, Any]
    evaluate: dict[str, Any]
    resources: dict[str, Any]
    phase: int = 0  # transfers run after the trainings they read (phase 1)
    source: Optional[str] = None  # transfer: the training trial whose checkpoint is evaluated

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Trial":
        return cls(**dict(data))

    @property
    def group(self) -> tuple:
        """What the seeds of one configuration share (the rows of the table)."""
        return (self.agent, self.env_id, tuple(sorted((k, _hashable(v)) for k, v in self.point.items())))


@dataclass
class Sweep:
    """A checked sweep file and its trials."""

    name: str
    description: str
    metric: str
    retries: int
    seeds: list[int]
    trials: list[Trial]
    env_keys: list[str] = field(default_factory=list)  # swept env keywords
    agent_keys: list[str] = field(default_factory=list)  # swept agent settings
    path: Optional[str] = None

    @property
    def higher_is_better(self) -> bool:
        return self.metric in HIGHER_IS_BETTER

    def trial(self, name: str) -> Trial:
        for t in self.trials:
            if t.name == name:
                return t
        raise KeyError(name)


# ---------------------------------------------------------------------------- loading
def load_sweep(path: str | Path) -> Sweep:
    """Read and check a sweep file (TOML)."""
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SweepError(f"cannot read sweep file {str(path)!r}: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{path.name}: not valid TOML: {exc}") from None
    data.setdefault("name", path.stem)
    sweep = parse_sweep(data, source=path.name)
    sweep.path = str(path)
    return sweep


def parse_sweep(data: Mapping[str, Any], source: str = "sweep") -> Sweep:
    """Check a sweep (the TOML as a dict) and expand it into trials."""
    p = _Parser(source)
    return p.parse(dict(data))


# ---------------------------------------------------------------------------- helpers
def _hashable(v: Any) -> Any:
    return tuple(_hashable(x) for x in v) if isinstance(v, (list, tuple)) else v


def format_value(v: Any) -> str:
    """Compact text of a keyword value for trial names and tables (``20``, ``0.001``, ``false``)."""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)):
        return "x".join(format_value(x) for x in v)
    return str(v)


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=+-]", "_", text)


def _point_text(point: Mapping[str, Any]) -> str:
    return "-".join(f"{k}={format_value(v)}" for k, v in point.items())


class _Parser:
    def __init__(self, source: str):
        self.source = source

    def fail(self, where: str, msg: str) -> None:
        raise SweepError(f"{self.source}: {where}: {msg}")

    # -- small checks
    def table(self, value: Any, where: str) -> dict:
        if not isinstance(value, Mapping):
            self.fail(where, f"expected a table, got {type(value).__name__}")
        return dict(value)

    def keys(self, table: Mapping, allowed: set, where: str) -> None:
        for key in table:
            if key not in allowed:
                self.fail(where, f"unknown key {key!r} (known: {', '.join(sorted(allowed))})")

    def number(self, table: Mapping, key: str, where: str, *, integer: bool = False, minimum: float = 0,
               strict: bool = False) -> Any:
        v = table[key]
        ok = isinstance(v, int) if integer else isinstance(v, (int, float))
        if isinstance(v, bool) or not ok or (isinstance(v, float) and not math.isfinite(v)):
            self.fail(f"{where}.{key}", f"expected {'an integer' if integer else 'a number'}, got {v!r}")
        if v < minimum or (strict and v == minimum):
            self.fail(f"{where}.{key}", f"must be {'>' if strict else '>='} {minimum:g}, got {v!r}")
        return v

    def grid(self, value: Any, where: str, valid: Sequence[str], what: str) -> dict[str, list]:
        grid = self.table(value, where)
        for key, values in grid.items():
            if key not in valid:
                self.fail(f"{where}.{key}", f"unknown {what} {key!r} (known: {', '.join(valid)})")
            if not isinstance(values, list):
                self.fail(f"{where}.{key}", f"a grid is a list of values, got {values!r}")
            if not values:
                self.fail(f"{where}.{key}", "empty grid (give at least one value)")
            if len({repr(_hashable(v)) for v in values}) != len(values):
                self.fail(f"{where}.{key}", f"repeated values in {values!r}")
        return grid

    # -- the file
    def parse(self, data: dict) -> Sweep:
        self.keys(data, _TOP_KEYS, "top level")
        name = data.get("name", "sweep")
        if not isinstance(name, str) or not name.strip():
            self.fail("name", f"expected a non-empty string, got {name!r}")
        description = data.get("description", "")
        if not isinstance(description, str):
            self.fail("description", "expected a string")
        seeds = data.get("seeds", [0])
        if not isinstance(seeds, list) or not seeds:
            self.fail("seeds", f"expected a non-empty list of integers, got {seeds!r}")
        if any(isinstance(s, bool) or not isinstance(s, int) for s in seeds) or len(set(seeds)) != len(seeds):
            self.fail("seeds", f"expected distinct integers, got {seeds!r}")
        metric = data.get("metric", "strehl_mean")
        if metric not in METRICS:
            self.fail("metric", f"unknown metric {metric!r} (known: {', '.join(METRICS)})")
        retries = self.number(data, "retries", "top level", integer=True) if "retries" in data else 1

        resources = self.resources(data.get("resources", {}), "[resources]")
        train = self.train(data.get("train", {}), "[train]")
        evaluate = self.table(data.get("evaluate", {}), "[evaluate]")
        self.keys(evaluate, _EVAL_KEYS, "[evaluate]")
        for key in ("episodes", "steps"):
            if key in evaluate:
                self.number(evaluate, key, "[evaluate]", integer=True, minimum=1)
        if "discard" in evaluate:
            self.number(evaluate, "discard", "[evaluate]", integer=True)
        if "seed" in evaluate:
            self.number(evaluate, "seed", "[evaluate]", integer=True)

        envs = data.get("envs")
        if not isinstance(envs, list) or not envs:
            self.fail("envs", "give at least one [[envs]] table with an id")
        env_points = []  # (env_id, kwargs, point)
        env_keys: list[str] = []
        for i, env in enumerate(envs):
            env_points += self.env(env, f"[[envs]] #{i + 1}", env_keys)

        agents = data.get("agents")
        if not isinstance(agents, list) or not agents:
            self.fail("agents", "give at least one [[agents]] table")
        trials: list[Trial] = []
        agent_keys: list[str] = []
        labels: dict[str, str] = {}
        for i, agent in enumerate(agents):
            where = f"[[agents]] #{i + 1}"
            trials += self.agent(agent, where, env_points, seeds, train, evaluate, resources, agent_keys,
                                 labels)
        for i, tr in enumerate(data.get("transfers", []) or []):
            trials += self.transfer(tr, f"[[transfers]] #{i + 1}", trials, labels)
        if not isinstance(data.get("transfers", []), list):
            self.fail("transfers", "expected a list of [[transfers]] tables")
        names = [t.name for t in trials]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            self.fail("agents", f"two trials would share the name {dup[0]!r}: give the agents distinct names")
        return Sweep(name=name, description=description, metric=metric, retries=int(retries),
                     seeds=list(seeds), trials=trials, env_keys=env_keys, agent_keys=agent_keys)

    def resources(self, value: Any, where: str, base: Optional[dict] = None) -> dict:
        table = self.table(value, where)
        self.keys(table, _RESOURCE_KEYS, where)
        out = dict(base or {"cpus": 1, "gpus": 0})
        for key in table:
            out[key] = self.number(table, key, where, strict=key == "cpus")
        return out

    def train(self, value: Any, where: str, base: Optional[dict] = None) -> dict:
        table = self.table(value, where)
        self.keys(table, _TRAIN_KEYS, where)
        out = dict(base or {"episodes": None, "minutes": None, "checkpoint_every": 10})
        if "episodes" in table:
            out["episodes"] = self.number(table, "episodes", where, integer=True, minimum=1)
        if "minutes" in table:
            out["minutes"] = float(self.number(table, "minutes", where, strict=True))
        if "checkpoint_every" in table:
            out["checkpoint_every"] = self.number(table, "checkpoint_every", where, integer=True, minimum=1)
        return out

    def env(self, env: Any, where: str, env_keys: list[str]) -> list[tuple[str, dict, dict]]:
        from benchmarks.cli_common import _env_ids
        from ncpa_gym.bench_errors import BenchErrors
        from ncpa_gym.config import NCPAConfig

        env = self.table(env, where)
        self.keys(env, _ENV_KEYS, where)
        env_id = env.get("id")
        ids = _env_ids()
        if env_id not in ids:
            self.fail(f"{where}.id", f"unknown env {env_id!r} (registered: {', '.join(ids)})")
        defaults = {f.name: f.default for cls in (NCPAConfig, BenchErrors) for f in dataclasses.fields(cls)}
        valid = list(defaults) + list(_EXTRA_ENV_KWARGS)
        kwargs = self.table(env.get("kwargs", {}), f"{where}.kwargs")
        for key in kwargs:
            if key not in valid:
                self.fail(f"{where}.kwargs.{key}", f"unknown env keyword {key!r} (known: {', '.join(valid)})")
        grid = self.grid(env.get("grid", {}), f"{where}.grid", valid, "env keyword")
        both = set(kwargs) & set(grid)
        if both:
            self.fail(f"{where}.grid.{sorted(both)[0]}", "given both in kwargs and in grid")

        def typed(key, v):  # TOML integers where the config holds floats
            d = defaults.get(key)
            return float(v) if isinstance(d, float) and isinstance(v, int) and not isinstance(v, bool) else v

        kwargs = {k: typed(k, v) for k, v in kwargs.items()}
        for key in grid:
            if key not in env_keys:
                env_keys.append(key)
        points = []
        for combo in itertools.product(*grid.values()):
            point = {k: typed(k, v) for k, v in zip(grid, combo)}
            points.append((env_id, {**kwargs, **point}, point))
        return points

    def agent(self, agent: Any, where: str, env_points, seeds, train, evaluate, resources, agent_keys,
              labels) -> list[Trial]:
        agent = self.table(agent, where)
        kind = agent.get("type")
        if kind not in _AGENT_KEYS:
            self.fail(f"{where}.type", f"unknown agent type {kind!r} (known: {', '.join(_AGENT_KEYS)})")
        self.keys(agent, _AGENT_KEYS[kind], where)
        res = self.resources(agent.get("resources", {}), f"{where}.resources", resources)
        if kind == "reference":
            from benchmarks.registry import CLASSICAL, REFERENCES

            name = agent.get("name")
            if name not in REFERENCES and name not in CLASSICAL:
                known = ", ".join([*REFERENCES, *CLASSICAL])
                self.fail(f"{where}.name", f"unknown reference {name!r} (known: {known})")
            self.label(name, where, labels, kind)
            return [Trial(name=_safe(f"{name}__{_env_name(env_id, point)}"), kind=kind, agent=name,
                          env_id=env_id, env_kwargs=kw, point=dict(point), seed=None,
                          agent_config={"name": name}, train={}, evaluate=dict(evaluate), resources=res)
                    for env_id, kw, point in env_points]

        tr = self.train(agent.get("train", {}), f"{where}.train", train)
        if tr["episodes"] is None and tr["minutes"] is None:
            self.fail("[train]", "give a training budget: episodes, minutes or both")
        if kind == "po4ncpa":
            base, valid, defaults = self.po4ncpa_base(agent, where)
            label = agent.get("name", "po4ncpa")
        else:
            base, valid, defaults = self.sb3_base(agent, where)
            label = agent.get("name", base["algo"])
        self.label(label, where, labels, kind)
        grid = self.grid(agent.get("grid", {}), f"{where}.grid", valid,
                         "PO4NCPAConfig field" if kind == "po4ncpa" else f"{base.get('algo')} hyper-parameter")
        fixed = base["overrides" if kind == "po4ncpa" else "hyperparams"]
        both = set(grid) & set(fixed)
        if both:
            self.fail(f"{where}.grid.{sorted(both)[0]}", "given both as a fixed setting and in grid")
        if kind == "po4ncpa" and "seed" in grid:
            self.fail(f"{where}.grid.seed", "seeds are the top-level `seeds` list")
        for key in grid:
            if key not in agent_keys:
                agent_keys.append(key)
        trials = []
        for combo in itertools.product(*grid.values()):
            variant = {k: _typed(defaults.get(k), v) for k, v in zip(grid, combo)}
            cfg = {**base, ("overrides" if kind == "po4ncpa" else "hyperparams"): {**fixed, **variant}}
            if kind == "po4ncpa":
                self.check_po4ncpa(cfg, f"{where}.grid" if variant else f"{where}.config")
            agent_name = label + (f"[{_point_text(variant)}]" if variant else "")
            for env_id, kw, point in env_points:
                for seed in seeds:
                    name = _safe(f"{label}{'-' + _point_text(variant) if variant else ''}__"
                                 f"{_env_name(env_id, point)}__s{seed}")
                    trials.append(Trial(name=name, kind=kind, agent=agent_name, env_id=env_id, env_kwargs=kw,
                                        point={**point, **variant}, seed=int(seed), agent_config=cfg,
                                        train=dict(tr), evaluate=dict(evaluate), resources=res))
        return trials

    def label(self, label: Any, where: str, labels: dict, kind: str) -> None:
        if not isinstance(label, str) or not label.strip() or not re.fullmatch(r"[A-Za-z0-9._+-]+", label):
            self.fail(f"{where}.name", f"expected a name of letters, digits and ._+- , got {label!r}")
        if label in labels:
            self.fail(f"{where}.name", f"agent name {label!r} is used twice: give each agent its own name")
        labels[label] = kind

    def po4ncpa_base(self, agent: dict, where: str):
        from po4ncpa_agent.config import PRESETS, PO4NCPAConfig

        preset = agent.get("preset", "paper")
        if preset not in PRESETS:
            self.fail(f"{where}.preset", f"unknown preset {preset!r} (known: {', '.join(sorted(PRESETS))})")
        names = [f.name for f in dataclasses.fields(PO4NCPAConfig) if f.name not in ("seed", "extra")]
        defaults = dataclasses.asdict(PRESETS[preset])
        config = self.table(agent.get("config", {}), f"{where}.config")
        for key in config:
            if key not in names:
                self.fail(f"{where}.config.{key}", f"unknown PO4NCPAConfig field {key!r}"
                          + (" (seeds are the top-level `seeds` list)" if key == "seed" else ""))
        base = {"preset": preset, "overrides": {k: _typed(defaults.get(k), v) for k, v in config.items()}}
        self.check_po4ncpa(base, f"{where}.config")
        return base, names, defaults

    def check_po4ncpa(self, cfg: dict, where: str) -> None:
        from po4ncpa_agent.config import PRESETS

        try:
            PRESETS[cfg["preset"]].replace(**cfg["overrides"])
        except (TypeError, ValueError) as exc:
            self.fail(where, str(exc).splitlines()[0] if str(exc) else type(exc).__name__)

    def sb3_base(self, agent: dict, where: str):
        import inspect

        from baselines.sb3 import ALGOS, HYPERPARAMS

        algo = str(agent.get("algo", "")).lower()
        if algo not in ALGOS:
            self.fail(f"{where}.algo", f"unknown SB3 algorithm {agent.get('algo')!r} (known: {', '.join(ALGOS)})")
        import stable_baselines3 as sb3

        params = inspect.signature(getattr(sb3, algo.upper()).__init__).parameters
        names = sorted(set(HYPERPARAMS[algo]) | {k for k in params if k not in
                                                 ("self", "policy", "env", "seed", "device", "verbose",
                                                  "tensorboard_log", "_init_setup_model")})
        hyper = self.table(agent.get("hyperparams", {}), f"{where}.hyperparams")
        for key in hyper:
            if key not in names:
                self.fail(f"{where}.hyperparams.{key}", f"unknown {algo} hyper-parameter {key!r}")
        n_envs = None
        if "n_envs" in agent:
            n_envs = self.number(agent, "n_envs", where, integer=True, minimum=1, strict=True)
        defaults = dict(HYPERPARAMS[algo])
        return {"algo": algo, "hyperparams": hyper, "n_envs": n_envs}, names, defaults

    def transfer(self, tr: Any, where: str, trials: list[Trial], labels: dict) -> list[Trial]:
        tr = self.table(tr, where)
        self.keys(tr, _TRANSFER_KEYS, where)
        agent = tr.get("agent")
        if agent not in labels or labels[agent] == "reference":
            learned = [k for k, v in labels.items() if v != "reference"]
            self.fail(f"{where}.agent", f"{agent!r} is not a learned agent of this sweep (agents: {', '.join(learned)})")
        if labels[agent] != "po4ncpa":
            self.fail(f"{where}.agent", f"transfers are for PO4NCPA agents; {agent!r} is {labels[agent]}")
        src = self.table(tr.get("from", {}), f"{where}.from")
        if not src:
            self.fail(f"{where}.from", "name the training point, e.g. from = { r0 = 20 }")
        to = self.grid(tr.get("to", {}), f"{where}.to", list(src), "keyword (the keys of `from`)")
        if not to:
            self.fail(f"{where}.to", "give the keywords to evaluate at, e.g. to = { r0 = [15, 10] }")
        env_id = tr.get("env")
        base = [t for t in trials if t.kind == "po4ncpa" and t.agent.split("[")[0] == agent
                and (env_id is None or t.env_id == env_id)]
        if env_id is not None and not base:
            self.fail(f"{where}.env", f"{agent!r} is not trained on {env_id!r} in this sweep")

        def matches(t: Trial) -> bool:
            return all(k in t.env_kwargs and _same(t.env_kwargs[k], v) for k, v in src.items())

        sources = [t for t in base if matches(t)]
        if not sources:
            self.fail(f"{where}.from", f"no {agent!r} training trial has {src}")
        out = []
        for s in sources:
            for combo in itertools.product(*to.values()):
                target = {k: _typed(s.env_kwargs.get(k), v) for k, v in zip(to, combo)}
                kw = {**s.env_kwargs, **target}
                point = {**{k: v for k, v in s.point.items() if k not in target}, **target,
                         "trained_at": _point_text({k: s.env_kwargs[k] for k in src})}
                name = _safe(f"{s.name}__to-{_point_text(target)}")
                out.append(Trial(name=name, kind="transfer", agent=s.agent, env_id=s.env_id, env_kwargs=kw,
                                 point=point, seed=s.seed, agent_config={"source": s.name}, train={},
                                 evaluate=dict(s.evaluate), resources=dict(s.resources), phase=1, source=s.name))
        return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return float(a) == float(b)
    return a == b


def _typed(default: Any, v: Any) -> Any:
    """TOML values in the type of the config's default (integers as floats, arrays as tuples)."""
    if isinstance(default, float) and isinstance(v, int) and not isinstance(v, bool):
        return float(v)
    if isinstance(default, tuple) and isinstance(v, list):
        return tuple(v)
    return v


def _env_name(env_id: str, point: Mapping[str, Any]) -> str:
    short = env_id[5:] if env_id.startswith("NCPA-") else env_id
    return short + (f"-{_point_text(point)}" if point else "")
