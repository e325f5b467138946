"""Env throughput: steps/s of each NCPA env, single and vectorised, and reset time, next to the
same loop written the straightforward way with HCIPy objects, all in one run; then the single env
against that HCIPy loop at larger pupil samplings (``--ratio-pixels``, 128 by default).

    python -m benchmarks.env_speed [--quick] [--ratio-pixels 128]
    python -m benchmarks.env_speed --baseline DIR [--ids NCPA-DynamicSI-v0 ...]   # before / after
    python -m benchmarks.env_speed --bench-errors [--baseline DIR]   # each bench error off and on

``--baseline DIR`` times another version of the package (``DIR/ncpa_gym``, e.g. from
``git archive REV ncpa_gym | tar -x -C DIR``) against this one, block by block in turn in one
process, and prints both and their ratio: on a shared machine, where the same code's figures move
by tens of per cent between runs, those ratios are what a before/after can rely on. Which version's
envs are built first moves a figure by a few per cent (memory layout; up to 5-7 % at 128 pupil
pixels): ``--after-first`` swaps the order, run both.

``--bench-errors`` times the single env's step with each bench error (``ncpa_gym.bench_errors``)
on, beside the same env with all of them off, in turn in one process; with ``--baseline DIR`` the
error-free version in ``DIR`` too (what "off" costs against it).

Figures are medians over repeated blocks, on one BLAS thread, as rates per CPU second of this
process (robust when the machine is shared) and per wall-clock second (what a user sees on an
idle machine); compare rows of one run, not runs. The HCIPy loop per step: evolve an ``InfiniteAtmosphericLayer`` (dynamic) or reuse
the screen (static), apply a Zernike ``DeformableMirror``, propagate through the coronagraph and
``FraunhoferPropagator``, read the image power.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from pathlib import Path

import gymnasium as gym
import hcipy
import numpy as np
from threadpoolctl import threadpool_limits

import ncpa_gym
from ncpa_gym.optics import TELESCOPE_DIAMETER, VORTEX_Q, make_lyot_stop


def median_rate(run_block, items_per_block: int, blocks: int) -> tuple[float, float]:
    """(items per CPU second, items per wall second), medians over ``blocks`` runs."""
    cpu, wall = [], []
    for _ in range(blocks):
        start, start_cpu = time.perf_counter(), time.process_time()
        run_block()
        cpu.append(items_per_block / max(time.process_time() - start_cpu, 1e-9))
        wall.append(items_per_block / (time.perf_counter() - start))
    return float(np.median(cpu)), float(np.median(wall))


def single_env_rate(env_id: str, steps: int, blocks: int, **env_kwargs) -> float:
    block = _single_block(env_id, steps, **env_kwargs)
    block()  # warm-up
    return median_rate(block, steps, blocks)


def vector_env_rate(env_id: str, num_envs: int, steps: int, blocks: int, threads: int = 1) -> float:
    """(env-steps per CPU second, per wall second) of the native vector env on ``threads`` BLAS threads."""
    with threadpool_limits(threads):
        return _vector_env_rate(env_id, num_envs, steps, blocks)


def _vector_env_rate(env_id: str, num_envs: int, steps: int, blocks: int) -> float:
    block = _vector_block(env_id, num_envs, steps)
    block()
    return median_rate(block, steps * num_envs, blocks)


def reset_ms(env_id: str, resets: int) -> tuple[float, float]:
    """Median (CPU ms, wall ms) of a plain reset (a fresh screen and a flat DM)."""
    env = gym.make(env_id)
    env.reset(seed=0)
    cpu, wall = [], []
    for _ in range(resets):
        start, start_cpu = time.perf_counter(), time.process_time()
        env.reset()
        cpu.append(time.process_time() - start_cpu)
        wall.append(time.perf_counter() - start)
    return 1e3 * float(np.median(cpu)), 1e3 * float(np.median(wall))


def hcipy_loop_rate(env_id: str, steps: int, blocks: int, **env_kwargs) -> float:
    """The same simulation written directly with HCIPy objects."""
    cfg = gym.make(env_id, **env_kwargs).unwrapped.config
    grid = hcipy.make_pupil_grid(cfg.pupil_pixels, TELESCOPE_DIAMETER)
    if cfg.focal_plane == "VVC":
        aperture = hcipy.Field(gym.make(env_id, **env_kwargs).unwrapped.core.optics.aperture, grid)
    else:
        aperture = hcipy.evaluate_supersampled(hcipy.make_circular_aperture(TELESCOPE_DIAMETER), grid, 8)
    focal = hcipy.make_focal_grid(3, 5.5, spatial_resolution=cfg.wavelength / TELESCOPE_DIAMETER)
    prop = hcipy.FraunhoferPropagator(grid, focal)
    cn2 = hcipy.Cn_squared_from_fried_parameter(cfg.r0, cfg.wavelength)
    layer = hcipy.InfiniteAtmosphericLayer(grid, cn2, cfg.outer_scale, velocity=cfg.wind_speed, seed=0)
    dm = hcipy.DeformableMirror(hcipy.make_zernike_basis(cfg.num_modes, TELESCOPE_DIAMETER, grid, cfg.first_noll))
    if cfg.focal_plane == "PC":
        coronagraph = hcipy.PerfectCoronagraph(aperture, order=2)
    elif cfg.focal_plane == "VVC":
        coronagraph = hcipy.VectorVortexCoronagraph(2, lyot_stop=hcipy.Apodizer(make_lyot_stop(grid)), q=VORTEX_Q)
    else:
        coronagraph = None
    stokes = [1, 0, 0, 0] if cfg.focal_plane == "VVC" else None
    t = [0.0]

    def block():
        for _ in range(steps):
            if cfg.dynamic:
                t[0] += cfg.dt
                layer.t = t[0]
            dm.actuators = np.zeros(cfg.num_modes)
            wf = hcipy.Wavefront(aperture, cfg.wavelength, input_stokes_vector=stokes)
            wf = dm(layer(wf))
            if coronagraph is not None:
                wf = coronagraph(wf)
            image = prop(wf).power
            if cfg.noise:
                hcipy.large_poisson(image + cfg.background)

    block()
    return median_rate(block, steps, blocks)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps per block (a smoke run)")
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--ratio-pixels", type=int, nargs="*", default=[128],
                        help="pupil samplings of the second table (single env vs HCIPy loop); none: skip it")
    parser.add_argument("--adapters", action="store_true",
                        help="also time the vector envs of SB3 / Tianshou / Gymnasium (batched adapters vs fallbacks)")
    parser.add_argument("--workers", type=int, nargs="*", default=[],
                        help="also time the vector env of dynamic SI over that many worker processes "
                             "(num_workers; per wall second), e.g. --workers 2")
    parser.add_argument("--baseline", metavar="DIR",
                        help="only compare: time DIR/ncpa_gym (another version) against this one, in turn")
    parser.add_argument("--ids", nargs="*", default=None, help="env ids of --baseline (default: all six)")
    parser.add_argument("--after-first", action="store_true", help="--baseline: build this tree's envs first")
    parser.add_argument("--bench-errors", action="store_true",
                        help="only time the single env with each bench error off and on (with --baseline DIR: "
                             "and the error-free version in DIR)")
    args = parser.parse_args(argv)
    scale = 0.1 if args.quick else 1.0
    blocks = 3 if args.quick else 5
    if args.bench_errors:
        for row in bench_errors_table(args.ids or BENCH_ERROR_IDS, rounds=15 if args.quick else 60,
                                      baseline=args.baseline):
            print(row, flush=True)
        return
    if args.baseline:
        for row in baseline_table(args.baseline, args.ids or ncpa_gym.ENV_IDS, args.num_envs, scale, blocks + 2,
                                  after_first=args.after_first):
            print(row, flush=True)
        return
    for row in speed_table(args.num_envs, scale, blocks):
        print(row, flush=True)
    if args.ratio_pixels:
        print(flush=True)
        for row in ratio_table(args.ratio_pixels, scale, blocks):
            print(row, flush=True)
    if args.workers:
        print(flush=True)
        for row in workers_table(args.workers, num_envs=args.num_envs, scale=scale, blocks=blocks):
            print(row, flush=True)
    if args.adapters:
        print(flush=True)
        for row in adapter_table(scale=scale, blocks=blocks):
            print(row, flush=True)


def adapter_table(env_id: str = "NCPA-DynamicSI-v0", num_envs: int = 16, scale: float = 1.0, blocks: int = 5):
    """Yields markdown rows: env-steps/s of the vector envs other libraries step, the batched adapters
    of :mod:`ncpa_gym.integrations` against each library's one-Python-env-per-worker fallback."""
    import importlib.util

    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env

    from ncpa_gym.integrations.sb3 import make_sb3_vec_env

    steps = int(60 * scale) + 5
    actions = np.zeros((num_envs, 55), np.float32)
    candidates = {
        "Gymnasium: native NCPAVectorEnv (SAME_STEP)":
            lambda: _stepper(gym.make_vec(env_id, num_envs=num_envs, autoreset_mode="SAME_STEP"), "gym"),
        "Gymnasium: SyncVectorEnv of single envs":
            lambda: _stepper(gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="sync",
                                          vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}), "gym"),
        "SB3: NCPASB3VecEnv (make_sb3_vec_env)": lambda: _stepper(make_sb3_vec_env(env_id, num_envs, seed=0), "sb3"),
        "SB3: DummyVecEnv of single envs (make_vec_env)": lambda: _stepper(sb3_make_vec_env(env_id, num_envs, seed=0), "sb3"),
    }
    if importlib.util.find_spec("tianshou") is not None:
        from tianshou.env import DummyVectorEnv

        from ncpa_gym.integrations.tianshou import NCPATianshouVectorEnv

        candidates["Tianshou: NCPATianshouVectorEnv"] = lambda: _stepper(NCPATianshouVectorEnv(env_id, num_envs), "ts")
        candidates["Tianshou: DummyVectorEnv of single envs"] = lambda: _stepper(
            DummyVectorEnv([lambda: gym.make(env_id) for _ in range(num_envs)]), "ts")
    yield (f"Vector envs of other libraries on {env_id}, {num_envs} sub-envs, one BLAS thread, zero actions, "
           f"medians of {blocks} blocks of {steps} steps (autoresets included); env-steps per CPU second / per wall second")
    yield ""
    yield "| vector env | env-steps/s |"
    yield "|---|---:|"
    with threadpool_limits(1):
        for label, build in candidates.items():
            step = build()

            def block():
                for _ in range(steps):
                    step(actions)

            block()
            rate = median_rate(block, steps * num_envs, blocks)
            yield f"| {label} | {rate[0]:,.0f} / {rate[1]:,.0f} |"


def _stepper(envs, kind: str):
    """A function stepping ``envs`` (reset once) with a batch of actions, whatever the API."""
    if kind == "sb3":
        envs.reset()
        return envs.step
    if kind == "ts":
        envs.reset(seed=0)
        ended = np.zeros(len(envs), dtype=bool)

        def step(actions):
            nonlocal ended
            if ended.any():  # Tianshou's collectors reset ended sub-envs themselves
                envs.reset(env_id=np.flatnonzero(ended))
            _, _, terminated, truncated, _ = envs.step(actions)
            ended = terminated | truncated

        return step
    envs.reset(seed=0)
    return envs.step


def load_baseline(directory: str):
    """Import ``directory/ncpa_gym`` as the package ``ncpa_gym_baseline`` and register its envs as
    ``Baseline-NCPA-*-v0`` (same presets, same wrappers as ``gymnasium.make`` gives ours)."""
    root = Path(directory) / "ncpa_gym"
    if not (root / "__init__.py").is_file():
        raise SystemExit(f"--baseline: no ncpa_gym package in {directory}")
    if "ncpa_gym_baseline" not in sys.modules:
        spec = importlib.util.spec_from_file_location("ncpa_gym_baseline", root / "__init__.py",
                                                      submodule_search_locations=[str(root)])
        module = importlib.util.module_from_spec(spec)
        sys.modules["ncpa_gym_baseline"] = module
        spec.loader.exec_module(module)
    baseline = sys.modules["ncpa_gym_baseline"]
    for name in baseline.config.PRESETS:
        env_id = f"Baseline-NCPA-{name}-v0"
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="ncpa_gym_baseline.env:NCPAEnv",
                         vector_entry_point="ncpa_gym_baseline.vector:NCPAVectorEnv", max_episode_steps=20,
                         kwargs={"preset": name})
    return baseline


def _single_block(env_id: str, steps: int, **env_kwargs):
    """``steps`` steps of one env of ``env_id`` with zero actions (reset once, here)."""
    env = gym.make(env_id, max_episode_steps=10**9, **env_kwargs)
    env.reset(seed=0)
    action = np.zeros(env.action_space.shape, np.float32)

    def block():
        for _ in range(steps):
            env.step(action)

    return block


def _vector_block(env_id: str, num_envs: int, steps: int, **vector_kwargs):
    envs = gym.make_vec(env_id, num_envs=num_envs, **vector_kwargs)
    envs.reset(seed=0)
    actions = np.zeros(envs.action_space.shape, np.float32)

    def block():
        for _ in range(steps):
            envs.step(actions)  # includes the autoresets every 20 steps

    return block


def _in_turn(blocks_by_version: dict, items: int, blocks: int, clock=time.process_time) -> dict:
    """Rates of each version's block per second of ``clock`` (default: this process's CPU time),
    run in turn ``blocks`` times after a warm-up."""
    for block in blocks_by_version.values():
        block()
    rates = {version: [] for version in blocks_by_version}
    for _ in range(blocks):
        for version, block in blocks_by_version.items():
            start = clock()
            block()
            rates[version].append(items / max(clock() - start, 1e-9))
    return {version: np.array(r) for version, r in rates.items()}


def baseline_table(directory: str, env_ids, num_envs: int = 64, scale: float = 1.0, blocks: int = 7,
                   after_first: bool = False):
    """Yields markdown rows: each env single and as the ``num_envs`` vector env, the baseline package
    in ``directory`` and this one timed in turn (one BLAS thread, per CPU second), and the ratio."""
    load_baseline(directory)
    order = (("after", ""), ("before", "Baseline-")) if after_first else (("before", "Baseline-"), ("after", ""))
    yield (f"Before (``{directory}``) / after (this tree), in turn in one process ({order[0][0]} built first): "
           f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}, one BLAS thread, medians of {blocks} "
           "blocks per CPU second; ratio: median of the blockwise after/before (range)")
    yield ""
    yield (f"| env | single before | single after | ratio | vector x{num_envs} before | vector x{num_envs} after "
           "| ratio |")
    yield "|---|---:|---:|---:|---:|---:|---:|"
    with threadpool_limits(1):
        for env_id in env_ids:
            vvc = "VVC" in env_id
            cells = []
            for kind in ("single", "vector"):
                if kind == "single":
                    steps = int((300 if vvc else 1500) * scale) + 10
                    versions = {v: _single_block(prefix + env_id, steps) for v, prefix in order}
                    items = steps
                else:
                    steps = int((10 if vvc else 60) * scale) + 5
                    versions = {v: _vector_block(prefix + env_id, num_envs, steps) for v, prefix in order}
                    items = steps * num_envs
                rates = _in_turn(versions, items, blocks)
                ratio = rates["after"] / rates["before"]
                cells += [f"{np.median(rates['before']):,.0f}", f"{np.median(rates['after']):,.0f}",
                          f"x{np.median(ratio):.2f} ({ratio.min():.2f}-{ratio.max():.2f})"]
            yield f"| {env_id} | " + " | ".join(cells) + " |"


def workers_table(workers=(2,), env_ids=("NCPA-DynamicSI-v0",), num_envs: int = 64, scale: float = 1.0,
                  blocks: int = 5):
    """Yields markdown rows: the ``num_envs`` vector env in this process and over worker processes
    (``num_workers``), timed in turn, per wall second (the workers' CPU time is not this
    process's), and the blockwise ratio."""
    yield (f"The vector env over worker processes (``num_workers``): {os.cpu_count()} CPUs, load average "
           f"{os.getloadavg()[0]:.1f}, one BLAS thread per process, medians of {blocks} blocks per wall second; "
           "ratio: median of the blockwise workers / one process (range)")
    yield ""
    yield f"| env | vector x{num_envs}, one process | " + " | ".join(
        f"{w} workers | ratio" for w in workers) + " |"
    yield "|---|---:|" + "---:|---:|" * len(workers)
    with threadpool_limits(1):
        for env_id in env_ids:
            steps = int((10 if "VVC" in env_id else 60) * scale) + 5
            versions = {0: _vector_block(env_id, num_envs, steps)}
            versions.update({w: _vector_block(env_id, num_envs, steps, num_workers=w) for w in workers})
            rates = _in_turn(versions, steps * num_envs, blocks, clock=time.perf_counter)
            one = rates[0]
            cells = [f"{np.median(one):,.0f}"]
            for w in workers:
                ratio = rates[w] / one
                cells += [f"{np.median(rates[w]):,.0f}", f"x{np.median(ratio):.2f} ({ratio.min():.2f}-{ratio.max():.2f})"]
            yield f"| {env_id} | " + " | ".join(cells) + " |"


BENCH_ERROR_IDS = ("NCPA-StaticSI-v0", "NCPA-DynamicPC-v0", "NCPA-StaticVVC-v0")
BENCH_ERRORS = {  # a typical magnitude of each error, as timed
    "dm_gain_error": 0.05, "dm_mode_gain_rms": 0.05, "dm_shift": (0.02, 0.0), "dm_rotation": 1.0,
    "dm_magnification": 0.02, "plate_scale_error": 0.02, "read_noise": 10.0, "flat_field_rms": 0.01,
    "vortex_offset": (0.1, 0.0), "lyot_offset": (0.01, 0.0), "bandwidth": 0.1, "extra_delay": 1,
}
"""(``bandwidth``: ``bandwidth_samples`` at its default, 5 wavelengths; the offsets on the VVC only.)"""


def bench_errors_table(env_ids=BENCH_ERROR_IDS, scale: float = 1.0, rounds: int = 60, baseline: str | None = None):
    """Yields markdown rows: the single env's step time (ms per CPU second of this process, one BLAS
    thread) with all bench errors off, then each on alone. Every variant of an env runs a short
    block in each of ``rounds`` rounds, in turn (the order reversed every other round), so that
    a shared machine's load falls on all alike; ratios are medians over rounds of on / off (and
    off / the error-free version), with their interquartile range."""
    if baseline:
        load_baseline(baseline)
    yield (f"Single env step with each bench error off and on: {os.cpu_count()} CPUs, load average "
           f"{os.getloadavg()[0]:.1f}, one BLAS thread, zero actions, {rounds} rounds of short blocks in turn, "
           "median ms per step (CPU); ratio: median of the roundwise ratios (interquartile range)")
    yield ""
    yield "| env | error | value | step (ms) | ratio to off |"
    yield "|---|---|---|---:|---:|"
    with threadpool_limits(1):
        for env_id in env_ids:
            vvc = "VVC" in env_id
            variants = {"all off (default)": {}}
            variants.update({name: {name: value} for name, value in BENCH_ERRORS.items()
                             if vvc or name not in ("vortex_offset", "lyot_offset")})
            steps = {name: int((10 if vvc else 40) * scale) + 2 for name in variants}
            if vvc:  # the VVC's moved focal path runs HCIPy's vortex every step: fewer steps
                for name in ("plate_scale_error", "vortex_offset", "lyot_offset", "bandwidth"):
                    steps[name] = 2
            blocks_of = {name: _single_block(env_id, steps[name], **kw) for name, kw in variants.items()}
            if baseline:
                steps["error-free version"] = steps["all off (default)"]
                blocks_of["error-free version"] = _single_block("Baseline-" + env_id, steps["error-free version"])
            times = {name: [] for name in blocks_of}
            for block in blocks_of.values():
                block()  # warm-up
            for k in range(rounds):
                for name, block in (list(blocks_of.items())[::-1] if k % 2 else blocks_of.items()):
                    start = time.process_time()
                    block()
                    times[name].append(1e3 * (time.process_time() - start) / steps[name])
            off = np.array(times["all off (default)"])

            def ratio_cell(ratio, prefix=""):
                low, high = np.percentile(ratio, [25, 75])
                return f"{prefix}x{np.median(ratio):.3f} ({low:.2f}-{high:.2f})"

            for name, kw in variants.items():
                t = np.array(times[name])
                value = "-" if not kw else kw[name]
                yield f"| {env_id} | {name} | {value} | {np.median(t):.3f} | {ratio_cell(t / off) if kw else '1'} |"
            if baseline:
                free = np.array(times["error-free version"])
                yield (f"| {env_id} | error-free version ({baseline}) | - | {np.median(free):.3f} "
                       f"| {ratio_cell(off / free, 'off / it: ')} |")


RATIO_IDS = ("NCPA-StaticSI-v0", "NCPA-DynamicSI-v0", "NCPA-StaticPC-v0", "NCPA-DynamicPC-v0")
"""Ids of the sampling table: the VVC's dense operator at 128 pixels (12,000 pupil pixels x 2 x 1089,
200 MB, an hour of HCIPy to build) is out of this benchmark's scope."""


def ratio_table(pupil_pixels=(128,), scale: float = 1.0, blocks: int = 5):
    """Yields the markdown rows of single env vs HCIPy loop at other pupil samplings (header first)."""
    yield (f"Single env vs the HCIPy loop at other pupil samplings: one BLAS thread, medians of {blocks} "
           "blocks; per CPU second / per wall second")
    yield ""
    yield "| env | pupil pixels | single env (steps/s) | HCIPy loop (steps/s) | single vs HCIPy (CPU) |"
    yield "|---|---:|---:|---:|---:|"
    with threadpool_limits(1):
        for n in pupil_pixels:
            for env_id in RATIO_IDS:
                grow = (48 / n) ** 2
                single = single_env_rate(env_id, int(2000 * grow * scale) + 10, blocks, pupil_pixels=n)
                reference = hcipy_loop_rate(env_id, int(100 * grow * scale) + 3, blocks, pupil_pixels=n)
                yield (f"| {env_id} | {n} | {single[0]:,.0f} / {single[1]:,.0f} | "
                       f"{reference[0]:,.1f} / {reference[1]:,.1f} | x{single[0] / reference[0]:,.0f} |")


def speed_table(num_envs: int = 64, scale: float = 1.0, blocks: int = 5):
    """Yields the markdown rows of the env speed table (header first)."""
    yield (f"NCPA env speed: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}, one BLAS thread, "
           f"medians of {blocks} blocks; each cell is per CPU second / per wall second")
    yield ""
    threads = os.cpu_count() or 1
    yield (f"| env | single env (steps/s) | vector x{num_envs} (env-steps/s) | vector x{num_envs}, {threads} BLAS "
           "threads (wall) | reset (ms) | HCIPy loop (steps/s) | single vs HCIPy (CPU) |")
    yield "|---|---:|---:|---:|---:|---:|---:|"
    with threadpool_limits(1):
        for env_id in ncpa_gym.ENV_IDS:
            vvc = "VVC" in env_id
            single = single_env_rate(env_id, int((500 if vvc else 2000) * scale) + 10, blocks)
            vector = vector_env_rate(env_id, num_envs, int((20 if vvc else 100) * scale) + 5, blocks)
            threaded = vector_env_rate(env_id, num_envs, int((20 if vvc else 100) * scale) + 5, blocks, threads)
            reset = reset_ms(env_id, int(100 * scale) + 10)
            reference = hcipy_loop_rate(env_id, int((10 if vvc else 100) * scale) + 3, blocks)

            def cell(pair, fmt="{:,.0f}"):
                return f"{fmt.format(pair[0])} / {fmt.format(pair[1])}"

            yield (f"| {env_id} | {cell(single)} | {cell(vector)} | {threaded[1]:,.0f} | {cell(reset, '{:.2f}')} | "
                   f"{cell(reference, '{:,.1f}')} | x{single[0] / reference[0]:,.0f} |")


if __name__ == "__main__":
    main()
