"""The manifest of the shipped PO4NCPA controllers, ``benchmarks/data/models.toml``.

One :class:`ShippedModel` per checkpoint: its kind (the agent-spec prefix), roles (``paper``: the
paper's agent kind, the PO4NCPA image policy; ``best``: the best PO4NCPA controller;
``imitation``, where one is shipped: the paper's image-policy network trained by imitation of a
teacher, beyond the paper), experiment
(and r0 for the r0 sweep), file and sha256, env id and kwargs, how it was trained (command,
budget, commit) and the held-out evaluations it got. ``ncpa-bench compare`` / ``paper`` take
their default PO4NCPA agents from it, ``ncpa-bench models`` lists it.

    from benchmarks.manifest import load_manifest
    manifest = load_manifest()
    best = manifest.find(experiment="dynamic-si", role="best")[0]
    best.verify()                                   # sha256 of the file
    best.spec                                       # 'po4ncpa-tracked:benchmarks/data/....pt'

A malformed manifest (a missing or unknown key, an unknown kind / role / experiment, a file that
is not there, an experiment without its two roles, a role twice) raises :class:`ManifestError` with one line.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import sys
from pathlib import Path
from typing import Any, Optional

from benchmarks.experiments import EXPERIMENTS as PAPER_EXPERIMENTS

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = ["MANIFEST_PATH", "KINDS", "ROLES", "EXPERIMENTS", "ManifestError", "Evaluation",
           "ShippedModel", "Manifest", "load_manifest"]

DATA_DIR = Path(__file__).resolve().parent / "data"
MANIFEST_PATH = DATA_DIR / "models.toml"
SCHEMA = 1
#: agent-spec prefixes of the shipped checkpoints
KINDS = ("po4ncpa", "po4ncpa-tracked")
ROLES = ("paper", "best", "imitation")
#: roles an experiment may go without
OPTIONAL_ROLES = ("imitation",)
#: the experiments of ``ncpa-bench paper``
EXPERIMENTS = tuple(PAPER_EXPERIMENTS)

_MODEL_KEYS = {"name": str, "kind": str, "roles": list, "experiment": str, "file": str, "sha256": str,
               "env_id": str, "env_kwargs": dict, "description": str, "train_command": str,
               "budget": str, "budget_minutes": (int, float), "train_episodes": int, "commit": str,
               "evaluation": list}
_OPTIONAL_MODEL_KEYS = {"r0": (int, float)}
_EVAL_KEYS = {"protocol": str, "seeds": list, "values": dict, "result": str, "source": str}
_OPTIONAL_EVAL_KEYS = {"episodes": int, "steps": int}
_EXPERIMENT_KEYS = {"description": str}
_OPTIONAL_EXPERIMENT_KEYS = {"note": str, "no_paper_agent": str}


class ManifestError(ValueError):
    """A malformed manifest entry or a checkpoint that does not match it (one line)."""


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """One held-out evaluation: ``values[metric][i]`` is the figure on ``seeds[i]``."""

    protocol: str
    seeds: tuple[int, ...]
    values: dict[str, tuple[float, ...]]
    result: str
    source: str
    episodes: Optional[int] = None
    steps: Optional[int] = None

    @property
    def run(self) -> str:
        """``500 episodes, seed 0`` / ``5000 steps, seeds 0, 1``."""
        size = f"{self.episodes} episodes" if self.protocol == "static" else f"{self.steps} steps"
        seeds = ", ".join(str(s) for s in self.seeds)
        return f"{size}, seed{'s' if len(self.seeds) > 1 else ''} {seeds}"


@dataclasses.dataclass(frozen=True)
class ShippedModel:
    """One shipped checkpoint of the manifest (``path`` is absolute)."""

    name: str
    kind: str
    roles: tuple[str, ...]
    experiment: str
    file: str
    sha256: str
    env_id: str
    env_kwargs: dict[str, Any]
    description: str
    train_command: str
    budget: str
    budget_minutes: float
    train_episodes: int
    commit: str
    evaluations: tuple[Evaluation, ...]
    r0: Optional[float] = None
    path: Path = Path()

    @property
    def spec(self) -> str:
        """The agent spec (``po4ncpa:benchmarks/data/FILE``; the path relative to the working
        directory where it is below it)."""
        from benchmarks.cli_common import _display_path

        return f"{self.kind}:{_display_path(self.path)}"

    def verify(self) -> None:
        """Raise :class:`ManifestError` when the file's sha256 is not the manifest's."""
        digest = hashlib.sha256(self.path.read_bytes()).hexdigest()
        if digest != self.sha256:
            raise ManifestError(f"{self.path}: sha256 {digest} does not match the manifest's {self.sha256} "
                                f"(entry {self.name!r})")

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["path"] = str(self.path)
        return out


@dataclasses.dataclass(frozen=True)
class Manifest:
    models: tuple[ShippedModel, ...]
    experiments: dict[str, dict[str, str]]
    path: Path

    def find(self, *, experiment: Optional[str] = None, env_id: Optional[str] = None,
             role: Optional[str] = None, kind: Optional[str] = None, r0: Optional[float] = None,
             env_kwargs: Optional[dict] = None) -> list[ShippedModel]:
        """The entries that match every given field, in manifest order (``role``: among the
        entry's roles; ``env_kwargs``: equal to the entry's)."""
        for value, allowed, what in ((experiment, EXPERIMENTS, "experiment"), (role, ROLES, "role"),
                                     (kind, KINDS, "kind")):
            if value is not None and value not in allowed:
                raise ManifestError(f"unknown {what} {value!r}; known: {', '.join(allowed)}")
        return [m for m in self.models
                if (experiment is None or m.experiment == experiment)
                and (env_id is None or m.env_id == env_id)
                and (role is None or role in m.roles)
                and (kind is None or m.kind == kind)
                and (r0 is None or (m.r0 is not None and math.isclose(m.r0, float(r0))))
                and (env_kwargs is None or m.env_kwargs == env_kwargs)]

    def get(self, name: str) -> ShippedModel:
        for m in self.models:
            if m.name == name:
                return m
        raise ManifestError(f"no entry {name!r} in {self.path}; entries: {', '.join(m.name for m in self.models)}")

    def verify(self) -> None:
        """:meth:`ShippedModel.verify` of every entry."""
        for m in self.models:
            m.verify()


def load_manifest(path: Optional[str | Path] = None) -> Manifest:
    """Read and check the manifest (default ``benchmarks/data/models.toml``); the checkpoint
    files are resolved relative to its folder. Raises :class:`ManifestError` (one line)."""
    path = Path(path) if path is not None else MANIFEST_PATH
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ManifestError(f"cannot read the manifest {path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ManifestError(f"{path}: not valid TOML: {exc}") from None
    unknown = sorted(set(data) - {"schema", "experiments", "model"})
    if unknown:
        raise ManifestError(f"{path}: unknown top-level key(s) {', '.join(unknown)}")
    if data.get("schema") != SCHEMA:
        raise ManifestError(f"{path}: schema {data.get('schema')!r}, this code reads schema {SCHEMA}")
    experiments = data.get("experiments")
    if not isinstance(experiments, dict) or set(experiments) != set(EXPERIMENTS):
        raise ManifestError(f"{path}: [experiments] must have one table for each of {', '.join(EXPERIMENTS)}")
    for name, table in experiments.items():
        _check_keys(table, _EXPERIMENT_KEYS, _OPTIONAL_EXPERIMENT_KEYS, f"{path}: [experiments.{name}]")
    rows = data.get("model")
    if not isinstance(rows, list) or not rows:
        raise ManifestError(f"{path}: no [[model]] entries")
    models = tuple(_model(row, k, path) for k, row in enumerate(rows))
    names = [m.name for m in models]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ManifestError(f"{path}: duplicate entry name(s) {', '.join(dup)}")
    files = [m.file for m in models]
    dup = sorted({f for f in files if files.count(f) > 1})
    if dup:
        raise ManifestError(f"{path}: file(s) {', '.join(dup)} listed twice")
    manifest = Manifest(models, experiments, path)
    _check_roles(manifest)
    return manifest


def _check_keys(table: Any, required: dict, optional: dict, where: str) -> None:
    if not isinstance(table, dict):
        raise ManifestError(f"{where}: expected a table, got {type(table).__name__}")
    missing = [k for k in required if k not in table]
    if missing:
        raise ManifestError(f"{where}: missing key(s) {', '.join(missing)}")
    unknown = sorted(set(table) - set(required) - set(optional))
    if unknown:
        raise ManifestError(f"{where}: unknown key(s) {', '.join(unknown)}")
    for key, typ in {**required, **optional}.items():
        if key in table and (not isinstance(table[key], typ) or isinstance(table[key], bool)
                             and typ is not bool):
            want = typ.__name__ if isinstance(typ, type) else " or ".join(t.__name__ for t in typ)
            raise ManifestError(f"{where}: {key} must be {want}, got {table[key]!r}")


def _model(row: Any, k: int, path: Path) -> ShippedModel:
    name = row.get("name") if isinstance(row, dict) else None
    where = f"{path}: [[model]] {name!r}" if isinstance(name, str) else f"{path}: [[model]] #{k + 1}"
    _check_keys(row, _MODEL_KEYS, _OPTIONAL_MODEL_KEYS, where)
    for value, allowed, what in ((row["kind"], KINDS, "kind"), (row["experiment"], EXPERIMENTS, "experiment")):
        if value not in allowed:
            raise ManifestError(f"{where}: unknown {what} {value!r}; known: {', '.join(allowed)}")
    roles = row["roles"]
    if not roles or any(r not in ROLES for r in roles) or len(set(roles)) != len(roles):
        raise ManifestError(f"{where}: roles must be distinct values of {', '.join(ROLES)}, got {roles!r}")
    if ("r0" in row) != (row["experiment"] == "r0-sweep"):
        raise ManifestError(f"{where}: r0 is given for the r0-sweep entries, and only for them")
    if len(row["sha256"]) != 64 or any(c not in "0123456789abcdef" for c in row["sha256"]):
        raise ManifestError(f"{where}: sha256 must be 64 lower-case hex digits")
    file_path = path.parent / row["file"]
    if Path(row["file"]).name != row["file"] or not file_path.is_file():
        raise ManifestError(f"{where}: file {row['file']!r} is not in {path.parent}")
    if not row["evaluation"]:
        raise ManifestError(f"{where}: no [[model.evaluation]]")
    evaluations = tuple(_evaluation(e, f"{where} evaluation #{i + 1}") for i, e in enumerate(row["evaluation"]))
    fields = {key: row[key] for key in _MODEL_KEYS if key not in ("evaluation", "roles")}
    return ShippedModel(**fields, roles=tuple(roles), evaluations=evaluations,
                        r0=float(row["r0"]) if "r0" in row else None, path=file_path)


def _evaluation(table: Any, where: str) -> Evaluation:
    _check_keys(table, _EVAL_KEYS, _OPTIONAL_EVAL_KEYS, where)
    protocol = table["protocol"]
    size = {"static": "episodes", "dynamic": "steps"}.get(protocol)
    if size is None:
        raise ManifestError(f"{where}: protocol must be static or dynamic, got {protocol!r}")
    if size not in table or table[size] < 1:
        raise ManifestError(f"{where}: the {protocol} protocol needs {size} >= 1")
    seeds = table["seeds"]
    if not seeds or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise ManifestError(f"{where}: seeds must be a non-empty list of integers")
    values = {}
    for metric, vals in table["values"].items():
        if (not isinstance(vals, list) or len(vals) != len(seeds)
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals)):
            raise ManifestError(f"{where}: values.{metric} must be {len(seeds)} number(s), one per seed")
        values[metric] = tuple(float(v) for v in vals)
    if not values:
        raise ManifestError(f"{where}: values is empty")
    return Evaluation(protocol=protocol, seeds=tuple(seeds), values=values, result=table["result"],
                      source=table["source"], episodes=table.get("episodes"), steps=table.get("steps"))


def _check_roles(manifest: Manifest) -> None:
    """Each experiment (each r0 of the sweep) has one ``paper`` and one ``best`` entry, and at
    most one ``imitation`` entry; an experiment without the paper's agent says why
    (``no_paper_agent``)."""
    groups: dict[tuple[str, Optional[float]], list[ShippedModel]] = {}
    for m in manifest.models:
        groups.setdefault((m.experiment, m.r0), []).append(m)
    for name in EXPERIMENTS:
        if not any(key[0] == name for key in groups):
            raise ManifestError(f"{manifest.path}: no entry for experiment {name}")
    for (experiment, r0), models in groups.items():
        what = experiment + (f" at r0 = {r0:g} m" if r0 is not None else "")
        for role in ROLES:
            count = sum(role in m.roles for m in models)
            excused = role == "paper" and "no_paper_agent" in manifest.experiments[experiment]
            if role in OPTIONAL_ROLES and count <= 1:
                continue
            if count != (0 if excused else 1):
                raise ManifestError(f"{manifest.path}: {what} has {count} {role!r} entr"
                                    f"{'y' if count == 1 else 'ies'}"
                                    + (" but [experiments] says it has no paper's agent" if excused else
                                       ", expected at most one" if role in OPTIONAL_ROLES else
                                       ", expected one"))
