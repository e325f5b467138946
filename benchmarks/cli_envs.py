"""``ncpa-bench envs``: the registered envs and their parameters."""

from __future__ import annotations

import json
from typing import Any

from benchmarks.cli_common import CLIError, _env_ids, _Formatter, _wrap

__all__ = ["cmd_envs", "add_parser"]


def cmd_envs(args) -> int:
    import gymnasium as gym

    ids = list(args.ids) if args.ids else list(_env_ids())
    for env_id in ids:
        if env_id not in _env_ids():
            raise CLIError(f"unknown env {env_id!r}; registered NCPA envs: {', '.join(_env_ids())}")
    from tqdm.auto import tqdm

    info: dict[str, dict[str, Any]] = {}
    for env_id in tqdm(ids, desc="making envs", unit="env", leave=False, disable=True if args.no_progress else None):
        env = gym.make(env_id)
        u = env.unwrapped
        cfg = u.config.to_dict()
        noll = [int(i) for i in u.mode_indices]
        extra = {
            "protocol": "dynamic" if getattr(u, "dynamic", "Dynamic" in env_id) else "static",
            "max_episode_steps": env.spec.max_episode_steps if env.spec else None,
            "observation images": "x".join(str(s) for s in env.observation_space["images"].shape),
            "action (modes)": int(env.action_space.shape[0]),
            "DM modes (Noll)": f"{noll[0]}..{noll[-1]}",
            "z_max (nm)": f"{float(min(u.z_max)):.0f}..{float(max(u.z_max)):.0f}",
            "focal grid (lambda/D)": f"{float(u.focal_grid_lambda_d[0]):.2f}..{float(u.focal_grid_lambda_d[-1]):.2f}",
        }
        info[env_id] = {**cfg, **extra}
        env.close()
    if args.json:
        print(json.dumps(info, indent=1))
        return 0
    keys: list[str] = []
    for d in info.values():
        keys += [k for k in d if k not in keys]

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    units = {"r0": "r0 (m)", "outer_scale": "outer_scale (m)", "wind_speed": "wind_speed (m/s)",
             "wavelength": "wavelength (m)", "frame_rate": "frame_rate (Hz)",
             "star_flux": "star_flux (photons/frame)", "background": "background (photons/pixel/frame)",
             "field_of_view": "field_of_view (lambda/D, half width)", "pupil_pixels": "pupil_pixels (across)"}
    print(f"{len(ids)} of the {len(_env_ids())} registered NCPA envs (gymnasium.make(id, **keywords); keywords: r0, outer_scale, "
          "wind_speed, num_modes, noise, remove_tip_tilt, pupil_pixels, ...)\n")
    print("| parameter | " + " | ".join(ids) + " |")
    print("|---|" + "---:|" * len(ids))
    for k in keys:
        print(f"| {units.get(k, k)} | " + " | ".join(fmt(info[i].get(k, "-")) for i in ids) + " |")
    from ncpa_gym import BenchErrors

    print(f"\nBench errors (keywords too, all off by default; docs/bench_errors.md): "
          f"{', '.join(BenchErrors.field_names())}")
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("envs", formatter_class=_Formatter, help="the registered envs and their parameters",
                       description=_wrap("Make every registered NCPA env (ncpa_gym.ENV_IDS) and tabulate its "
                                         "config (env.unwrapped.config), spaces and DM modes. The vortex envs "
                                         "take a while the first time (their coronagraph operator is built and "
                                         "cached)."))
    p.add_argument("ids", nargs="*", metavar="ID", help="only these env ids")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_envs)
