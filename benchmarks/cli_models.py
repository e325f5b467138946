"""``ncpa-bench models``: the shipped PO4NCPA controllers (``benchmarks/data/models.toml``)."""

from __future__ import annotations

import json

from benchmarks.cli_common import CLIError, _Formatter, _wrap

__all__ = ["cmd_models", "add_parser"]


def _env(model) -> str:
    kw = ", ".join(f"{k}={v}" for k, v in model.env_kwargs.items())
    return f"{model.env_id}" + (f" ({kw})" if kw else "")


def cmd_models(args) -> int:
    from benchmarks.manifest import ManifestError, load_manifest

    try:
        manifest = load_manifest(args.manifest)
        if args.verify:
            manifest.verify()
    except ManifestError as exc:
        raise CLIError(str(exc)) from None
    if args.json:
        print(json.dumps({"manifest": str(manifest.path), "experiments": manifest.experiments,
                          "models": [m.to_dict() for m in manifest.models]}, indent=1))
        return 0
    print(f"Shipped PO4NCPA controllers ({manifest.path}): role paper = the paper's agent kind (the "
          "PO4NCPA image policy), best = the best PO4NCPA controller, imitation = the paper's image-policy "
          "network trained by imitation of a teacher (beyond the paper); the agent spec is kind:file.\n")
    print("| name | kind | role | experiment | env | held-out result | budget | file |")
    print("|---|---|---|---|---|---|---|---|")
    for m in manifest.models:
        first = m.evaluations[0]
        experiment = m.experiment + (f" (r0 = {m.r0:g} m)" if m.r0 is not None else "")
        print(f"| {m.name} | {m.kind} | {'+'.join(m.roles)} | {experiment} | {_env(m)} | "
              f"{first.result}; {first.run} | {m.budget_minutes:g} min, {m.train_episodes} episodes | "
              f"{m.file} |")
    notes = [(name, table.get("no_paper_agent") or table.get("note"))
             for name, table in manifest.experiments.items()]
    for name, note in notes:
        if note:
            print(f"\n{name}: {note}")
    if args.verify:
        print(f"\nsha256: all {len(manifest.models)} files match the manifest")
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("models", formatter_class=_Formatter, help="the shipped PO4NCPA controllers (the manifest)",
                       description=_wrap("List the manifest of the shipped PO4NCPA controllers "
                                         "(benchmarks/data/models.toml): per experiment (and r0) the "
                                         "paper's agent and the best PO4NCPA controller, their env, "
                                         "held-out result and training budget. `ncpa-bench compare` and "
                                         "`paper` run them by default.",
                                         "  ncpa-bench models\n  ncpa-bench models --json\n"
                                         "  ncpa-bench models --verify"))
    p.add_argument("--json", action="store_true", help="print the whole manifest as JSON")
    p.add_argument("--verify", action="store_true", help="also check every file's sha256")
    p.add_argument("--manifest", default=None, metavar="PATH",
                   help="another manifest file (default benchmarks/data/models.toml)")
    p.set_defaults(func=cmd_models)
