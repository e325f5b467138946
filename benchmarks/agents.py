"""Which agents ``ncpa-bench`` runs: the default agent lists of ``compare`` / ``paper``
(:func:`default_agents`), the PO4NCPA checkpoints shipped in ``benchmarks/data`` (read from its
manifest, ``models.toml``: :func:`shipped_models`, :func:`shipped_checkpoint`), agent-spec
parsing and loading.

An agent spec is a reference name (``open-loop``) or ``algo:PATH`` (``po4ncpa:ckpt.pt``, ``ppo:model.zip``).
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path
from typing import Any, Optional, Sequence

from baselines.references import REFERENCES
from benchmarks.cli_common import CLIError, _display_path, _first_line, _log

__all__ = ["DATA_DIR", "REFERENCE_SPECS", "AGENT_SPECS_HELP", "shipped_models", "shipped_checkpoint",
           "shipped_r0_checkpoint", "r0_sweep_agents", "default_agents",
           "parse_agent_specs", "agent_labels", "build_agent"]

DATA_DIR = Path(__file__).resolve().parent / "data"
#: the references' specs, in the order of the tables (``baselines.references.REFERENCES``)
REFERENCE_SPECS = tuple(REFERENCES)
#: the agent specs listed in the ``--agents`` help of compare / paper
#: the classical (non-oracle) controller of each focal-plane type, in the default agent lists
CLASSICAL_BY_FOCAL = {"SI": "fast-and-furious", "PC": "efc", "VVC": "efc"}
AGENT_SPECS_HELP = ", ".join(REFERENCE_SPECS) + ", fast-and-furious, efc, optics-feedback, optics-feedback-refined, optics-feedback-acquired, po4ncpa:PATH, po4ncpa-tracked:PATH, ppo:PATH, sac:PATH, td3:PATH, a2c:PATH, ddpg:PATH"


def shipped_models(env_id: str) -> list:
    """The manifest's entries (``benchmarks/data/models.toml``, :mod:`benchmarks.manifest`) for
    ``env_id`` on its registered defaults (not the r0 sweep's), the paper's agent first."""
    from benchmarks.manifest import load_manifest

    found = load_manifest().find(env_id=env_id, env_kwargs={})
    return sorted(found, key=lambda m: "paper" not in m.roles)


def shipped_checkpoint(env_id: str) -> Optional[Path]:
    """The checkpoint of the paper's agent kind (``po4ncpa:``) shipped for ``env_id`` (the
    manifest's ``paper`` entry: ``benchmarks/data/po4ncpa_static_si.pt`` for NCPA-StaticSI-v0,
    ...), or None where there is none (static PC)."""
    paper = [m for m in shipped_models(env_id) if "paper" in m.roles]
    return paper[0].path if paper else None


#: the r0 at which the sweep's "transfer" policy was trained (paper Sect. 5.5: the 20 m policy
#: evaluated at 15 and 10 m)
R0_TRANSFER_FROM = 20.0


def shipped_r0_checkpoint(r0: float, kind: str = "po4ncpa") -> Optional[Path]:
    """The checkpoint of agent ``kind`` the manifest ships for the r0 sweep at ``r0`` m
    (``benchmarks/data/po4ncpa_r0_sweep_95m.pt``: dynamic SI, tip/tilt kept), or None."""
    from benchmarks.manifest import load_manifest

    found = load_manifest().find(experiment="r0-sweep", r0=r0, kind=kind)
    return found[0].path if found else None


def r0_sweep_agents(r0: float) -> dict[str, str]:
    """Label -> spec of the shipped r0-sweep policies to run at ``r0``, of each kind (the paper's
    agent, then the best): the one trained at this r0, and below ``R0_TRANSFER_FROM`` the one
    trained there (the paper's transfer run)."""
    from benchmarks.manifest import KINDS

    out = {}
    for kind in KINDS:
        own = shipped_r0_checkpoint(r0, kind)
        if own is not None:
            out[f"{kind} (trained at this r0)"] = f"{kind}:{_display_path(own)}"
        source = shipped_r0_checkpoint(R0_TRANSFER_FROM, kind)
        if source is not None and r0 < R0_TRANSFER_FROM:
            out[f"{kind} (r0 = {R0_TRANSFER_FROM:g} m policy)"] = f"{kind}:{_display_path(source)}"
    return out


def default_agents(env_id: str, po4ncpa: Optional[str] = None, shipped: bool = True) -> list[str]:
    """The references, the classical controller of the env's focal plane (``fast-and-furious`` on
    SI, ``efc`` on PC and VVC), then, with ``shipped``, the controllers the manifest ships for
    ``env_id`` (the paper's agent, ``po4ncpa:PATH``, the best PO4NCPA controller, beyond the
    paper where it is ``po4ncpa-tracked:PATH``, and where one is shipped the imitation-trained
    image policy). ``po4ncpa`` (a checkpoint) takes the place of the
    paper's agent, with or without ``shipped``; an experiment that changes the env's physics,
    such as the r0 sweep's kept tip/tilt, passes ``shipped=False``, as these were trained on
    the defaults."""
    specs = list(REFERENCE_SPECS)
    m = re.fullmatch(r"NCPA-(?:Static|Dynamic)(SI|PC|VVC)-v\d+", env_id)
    if m:
        specs.append(CLASSICAL_BY_FOCAL[m.group(1)])
    models = shipped_models(env_id) if shipped else []
    if po4ncpa:
        specs.append(f"po4ncpa:{_display_path(po4ncpa)}")
        models = [model for model in models if "paper" not in model.roles]
    specs.extend(model.spec for model in models)
    return specs

def parse_agent_specs(text: str | Sequence[str]) -> list[str]:
    """Split and check ``open-loop,fitting,po4ncpa:PATH,...`` without loading anything.

    Raises :class:`CLIError` for an empty list, an unknown agent name, a reference given a path,
    a learned agent given no path, or a checkpoint file that does not exist.
    """
    from benchmarks.registry import AGENT_LOADERS, CLASSICAL, REFERENCES, agent_names

    items = text.split(",") if isinstance(text, str) else list(text)
    specs = [s.strip() for s in items if s.strip()]
    if not specs:
        raise CLIError("--agents is empty; give a comma-separated list such as open-loop,fitting")
    out = []
    for spec in specs:
        name, sep, path = spec.partition(":")
        key = name.strip().lower().replace("_", "-")
        if key in REFERENCES or key in CLASSICAL:
            if sep:
                kind = "reference" if key in REFERENCES else "classical"
                raise CLIError(f"{kind} agent {key!r} takes no checkpoint (got {spec!r})")
            out.append(key)
            continue
        if key not in AGENT_LOADERS:
            raise CLIError(f"unknown agent {name!r} (in {spec!r}); known agents: {', '.join(agent_names())}")
        path = path.strip()
        if not sep or not path:
            raise CLIError(f"agent {key!r} needs a checkpoint: {key}:PATH (got {spec!r})")
        if not (os.path.isfile(path) or os.path.isfile(path + ".zip")):
            raise CLIError(f"checkpoint file not found: {path!r} (agent {spec!r})")
        out.append(f"{key}:{path}")
    return out


def agent_labels(specs: Sequence[str]) -> list[str]:
    """Short unique labels for tables and legends: references by name, learned agents as
    ``algo:file-stem`` (``po4ncpa:po4ncpa_static_si``)."""
    labels, seen = [], {}
    for spec in specs:
        name, sep, path = spec.partition(":")
        lab = name if not sep else f"{name}:{Path(path).stem}"
        seen[lab] = seen.get(lab, 0) + 1
        labels.append(lab if seen[lab] == 1 else f"{lab}#{seen[lab]}")
    return labels


def build_agent(spec: str, env: Any, env_id: str) -> Any:
    from benchmarks.registry import make_agent

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            agent = make_agent(spec, env)
    except FileNotFoundError as exc:
        raise CLIError(f"checkpoint file not found for agent {spec!r}: {_first_line(exc)}") from None
    except (ValueError, ImportError, RuntimeError, KeyError, OSError) as exc:
        raise CLIError(f"cannot load agent {spec!r}: {_first_line(exc)}") from None
    except Exception as exc:  # e.g. a corrupt file (pickle / zip errors)
        raise CLIError(f"cannot load agent {spec!r} (not a valid checkpoint?): "
                       f"{type(exc).__name__}: {_first_line(exc)}") from None
    _check_agent_fits(agent, spec, env, env_id)
    return agent


def _check_agent_fits(agent: Any, spec: str, env: Any, env_id: str) -> None:
    """Refuse a learned agent whose spaces do not match the env; warn when it was trained elsewhere."""
    n_act = int(env.action_space.shape[0])
    dim = getattr(agent, "action_dim", None)
    space = getattr(agent, "action_space", None)
    if dim is None and space is not None and getattr(space, "shape", None):
        dim = int(space.shape[0])
    if dim is not None and int(dim) != n_act:
        raise CLIError(f"agent {spec!r} acts on {dim} modes but {env_id} has {n_act}")
    img = getattr(agent, "image_shape", None)
    env_img = tuple(env.observation_space["images"].shape[1:])
    if img is not None and tuple(img) != env_img:
        raise CLIError(f"agent {spec!r} expects {tuple(img)} images but {env_id} gives {env_img}")
    trained_on = getattr(agent, "env_id", None)
    if trained_on and trained_on != env_id:
        _log(f"ncpa-bench: warning: {spec} was trained on {trained_on}, evaluated here on {env_id}")
