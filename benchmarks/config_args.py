"""``--preset NAME`` and ``--set FIELD=JSON`` for benchmark scripts that build a PO4NCPA config."""

from __future__ import annotations

import argparse
import json
from typing import Any


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="paper", help="PO4NCPA configuration preset")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="config override, VALUE in JSON (repeatable), e.g. dyn_hidden=256")


def config_changes(parser: argparse.ArgumentParser, args: argparse.Namespace) -> dict[str, Any]:
    """The ``--set`` overrides as a dict (exits with a usage error on a malformed item)."""
    changes = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--set expects FIELD=VALUE, got {item!r}")
        try:
            changes[key] = json.loads(value)
        except json.JSONDecodeError:
            parser.error(f"--set {key}: {value!r} is not a JSON value")
    return changes


def config_from_args(parser: argparse.ArgumentParser, args: argparse.Namespace, **fixed: Any):
    """``PRESETS[--preset]`` with the ``--set`` overrides and ``fixed`` applied."""
    from po4ncpa_agent import PRESETS

    if args.preset not in PRESETS:
        parser.error(f"--preset must be one of {sorted(PRESETS)}")
    try:
        return PRESETS[args.preset].replace(**fixed, **config_changes(parser, args))
    except (TypeError, ValueError) as exc:
        parser.error(str(exc))
