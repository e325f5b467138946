"""Statistics of the moving (frozen-flow) NCPA screens next to the static screens, as the envs see them.

    python -m benchmarks.research.screen_statistics [--static-screens 500] [--frames 5000] [--seeds 0]

Static: the screens of ``NCPA-StaticPC-v0`` after ``reset(seed=k)``, k < ``--static-screens``.
Moving: the screens of one ``NCPA-DynamicPC-v0`` episode per seed (frames 20 .. ``--frames``), the
dynamic protocol of ``docs/results_references.md``. For each screen (piston[/tip/tilt] removed by
the env), computed here from the pupil phase with a weighted least-squares fit of its own:

- residual RMS (nm) over the aperture;
- fitting error (nm): RMS of what is left after the best fit of piston and the DM modes, unclipped;
- fitting-error coronagraphic light: in-field light of that remainder behind the perfect
  coronagraph (the field minus its projection on the aperture) / in-field light of the ideal PSF.

The table gives medians of the RMS figures and the mean light, then the moving / static ratios
(the contract asks for 1 within 5 %). Below it, the frozen flow: the displacement of the screen seen
``k`` frames later, found by cross-correlating the raw screens' small scales (second differences along y) over
x and y shifts with a parabolic peak, against ``k * wind_speed / frame_rate`` (Taylor); the
correlation of frame t + k with frame t moved by that shift (cubic spline; 1 for a screen that
only moves, less the interpolation's smoothing); the largest correlation of the small scales between
frames at least ``--far`` frames apart (a repeating screen shows 1); and the drift: the figures in
blocks of ``--block`` frames.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from scipy import ndimage
from threadpoolctl import threadpool_limits

import ncpa_gym  # noqa: F401  (registers the envs)
from ncpa_gym.optics import TELESCOPE_DIAMETER

START = 20  # the dynamic protocol's first frame


class ScreenMetrics:
    """RMS, fitting error and fitting-error coronagraphic light of pupil phases (rad), per screen."""

    def __init__(self, core):
        optics = core.optics
        self.n = optics.pupil_pixels
        self.aperture = optics.aperture
        self.w = optics.aperture / optics.aperture.sum()
        self.nm_per_rad = 1.0 / core.rad_per_nm
        self.m1, self.m2 = optics.m1.astype(np.complex128), optics.m2.astype(np.complex128)
        self.ideal = optics.ideal_field.astype(np.complex128)
        self.ideal_sum = float(np.sum(np.abs(self.ideal) ** 2))
        # Weighted least squares on [piston, DM modes]: remainder = (I - basis^T P) phase.
        basis = np.vstack([np.ones(self.n * self.n), np.asarray(core.dm_modes_rad, dtype=np.float64)])
        sw = np.sqrt(self.w)
        self.basis = basis
        self.pinv = np.linalg.pinv((basis * sw).T) * sw  # (K + 1, N*N)

    def rms_nm(self, phase: np.ndarray) -> np.ndarray:
        mean = phase @ self.w
        return np.sqrt(np.maximum((phase**2) @ self.w - mean**2, 0.0)) * self.nm_per_rad

    def fitting_remainder(self, phase: np.ndarray) -> np.ndarray:
        return phase - (phase @ self.pinv.T) @ self.basis

    def coronagraphic_light(self, phase: np.ndarray) -> np.ndarray:
        field = self.aperture * np.exp(1j * phase)
        b, n = field.shape[0], self.n
        focal = self.m1 @ field.reshape(b, n, n) @ self.m2
        alpha = (field @ self.aperture) / (self.aperture @ self.aperture)
        coro = focal - alpha[:, None, None] * self.ideal
        return np.sum(np.abs(coro) ** 2, axis=(1, 2)) / self.ideal_sum

    def __call__(self, phase: np.ndarray, chunk: int = 500) -> dict[str, np.ndarray]:
        out = {"rms": [], "fitting": [], "light": []}
        for i in range(0, len(phase), chunk):
            p = np.asarray(phase[i : i + chunk], dtype=np.float64)
            remainder = self.fitting_remainder(p)
            out["rms"].append(self.rms_nm(p))
            out["fitting"].append(self.rms_nm(remainder))
            out["light"].append(self.coronagraphic_light(remainder))
        return {k: np.concatenate(v) for k, v in out.items()}


def static_screens(count: int, **kwargs):
    env = gym.make("NCPA-StaticPC-v0", **kwargs)
    core = env.unwrapped.core
    screens = np.empty((count, core.config.pupil_pixels**2), dtype=np.float32)
    for k in range(count):
        env.reset(seed=k)
        screens[k] = core.screen_rad[0]
    return core, screens


def moving_episode(frames: int, seed: int, **kwargs):
    """(env screens (frames, N*N), raw flow screens (frames, N, N)) of frames 1..frames of one episode."""
    env = gym.make("NCPA-DynamicPC-v0", max_episode_steps=frames + 1, **kwargs)
    core = env.unwrapped.core
    n = core.config.pupil_pixels
    screens = np.empty((frames, n * n), dtype=np.float32)
    raw = np.empty((frames, n, n), dtype=np.float32)
    action = np.zeros(env.action_space.shape, np.float32)
    env.reset(seed=seed)
    for t in range(frames):  # after reset the core holds frame 1, after step t frame t + 2
        screens[t] = core.screen_rad[0]
        raw[t] = core.flow.pupil_view(np.array([0]))[0]
        if t + 1 < frames:
            env.step(action)
    return core, screens, raw


def _small_scales(raw: np.ndarray) -> np.ndarray:
    # Second differences along y: the pixel scales, untouched by the interpolation along x.
    return raw[..., 2:, :] - 2 * raw[..., 1:-1, :] + raw[..., :-2, :]


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean(axis=(-2, -1), keepdims=True)
    b = b - b.mean(axis=(-2, -1), keepdims=True)
    return float(np.mean(np.sum(a * b, axis=(-2, -1))
                         / np.sqrt(np.sum(a * a, axis=(-2, -1)) * np.sum(b * b, axis=(-2, -1)))))


def flow_displacement(raw: np.ndarray, lag: int, max_shift: int, samples: int = 200):
    """(x shift, y shift, peak correlation at integer shifts): where the small scales of frame
    t + lag match frame t, from their correlation at integer shifts and a parabolic peak."""
    hp = _small_scales(raw)
    t = np.linspace(0, len(hp) - lag - 1, min(samples, len(hp) - lag)).astype(int)
    later, earlier = hp[t + lag], hp[t]

    def peak(values):
        values = np.asarray(values)
        j = int(np.argmax(values))
        if 0 < j < len(values) - 1:  # parabola through the peak and its neighbours
            den = values[j - 1] - 2 * values[j] + values[j + 1]
            return j + 0.5 * (values[j - 1] - values[j + 1]) / den, values[j]
        return float(j), values[j]

    cx = [_corr(later[:, :, s:], earlier[:, :, : hp.shape[2] - s]) for s in range(max_shift + 1)]
    x, c = peak(cx)
    sx = int(round(x))
    cy = []  # y: shifts of -1, 0, +1 rows at the x peak
    for dy in (-1, 0, 1):
        a = later[:, max(dy, 0) : hp.shape[1] + min(dy, 0), sx:]
        b = earlier[:, max(-dy, 0) : hp.shape[1] + min(-dy, 0), : hp.shape[2] - sx]
        cy.append(_corr(a, b))
    y, _ = peak(cy)
    return x, y - 1.0, c


def shifted_correlation(raw: np.ndarray, lag: int, shift: float, samples: int = 200) -> float:
    """Correlation of the small scales of frame t + lag with frame t moved by ``shift`` px along +x
    (cubic-spline interpolation of scipy, on the columns both frames see)."""
    t = np.linspace(0, len(raw) - lag - 1, min(samples, len(raw) - lag)).astype(int)
    moved = ndimage.shift(raw[t].astype(np.float64), (0, 0, shift), order=3, mode="nearest")
    lo, hi = int(np.ceil(shift)) + 2, raw.shape[2] - 2  # away from the edges of the interpolation
    return _corr(_small_scales(raw[t + lag][:, :, lo:hi]), _small_scales(moved[:, :, lo:hi]))


def far_correlation(raw: np.ndarray, far: int, stride: int = 10) -> float:
    """Largest ``|correlation|`` of the small scales between frames at least ``far`` frames apart."""
    hp = _small_scales(raw[::stride]).reshape(-(-len(raw) // stride), -1).astype(np.float64)
    hp -= hp.mean(axis=1, keepdims=True)
    hp /= np.linalg.norm(hp, axis=1, keepdims=True)
    c = np.abs(hp @ hp.T)
    t = np.arange(len(hp)) * stride
    return float(c[np.abs(t[:, None] - t[None, :]) >= far].max())


def summary(m: dict[str, np.ndarray]) -> tuple[float, float, float]:
    return float(np.median(m["rms"])), float(np.median(m["fitting"])), float(np.mean(m["light"]))


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--static-screens", type=int, default=500)
    parser.add_argument("--frames", type=int, default=5000, help="frames of each moving episode")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="one moving episode per seed")
    parser.add_argument("--lags", type=int, nargs="+", default=[1, 4, 16, 32], help="frames, for the flow check")
    parser.add_argument("--far", type=int, default=100, help="frames apart for the no-repeat check")
    parser.add_argument("--block", type=int, default=500, help="frames per block of the drift check")
    parser.add_argument("--pupil-pixels", type=int, default=None)
    parser.add_argument("--wind-speed", type=float, default=None)
    args = parser.parse_args(argv)
    kwargs = {} if args.pupil_pixels is None else {"pupil_pixels": args.pupil_pixels}
    dyn_kwargs = dict(kwargs) if args.wind_speed is None else {**kwargs, "wind_speed": args.wind_speed}

    with threadpool_limits(1):
        t0 = time.perf_counter()
        core, screens = static_screens(args.static_screens, **kwargs)
        metrics = ScreenMetrics(core)
        static = summary(metrics(screens))
        rows = [("static", f"{args.static_screens} screens", *static)]
        moving_all, flows = [], []
        for seed in args.seeds:
            dcore, screens, raw = moving_episode(args.frames, seed, **dyn_kwargs)
            m = metrics(screens[START - 1 :])  # frames START .. frames
            moving_all.append(m)
            rows.append(("moving", f"seed {seed}, frames {START}..{args.frames}", *summary(m)))
            flows.append((seed, dcore, raw, m))
        if len(args.seeds) > 1:
            pooled = {k: np.concatenate([m[k] for m in moving_all]) for k in moving_all[0]}
            rows.append(("moving", f"{len(args.seeds)} seeds pooled", *summary(pooled)))
        elapsed = time.perf_counter() - t0

    print("| screens | set | RMS median (nm) | fitting error median (nm) | fitting-error coro. light (mean) "
          "| moving / static: RMS, fitting, light |")
    print("|---|---|---|---|---|---|")
    for kind, label, rms, fit, light in rows:
        ratio = "-" if kind == "static" else f"{rms / static[0]:.3f}, {fit / static[1]:.3f}, {light / static[2]:.3f}"
        print(f"| {kind} | {label} | {rms:.1f} | {fit:.1f} | {light * 100:.4f} % | {ratio} |")

    report = {"static": static, "moving": [r[2:] for r in rows[1:]], "flow": []}
    for seed, dcore, raw, m in flows:
        cfg = dcore.config
        px_per_frame = cfg.wind_speed / cfg.frame_rate / (TELESCOPE_DIAMETER / cfg.pupil_pixels)
        print(f"\nFrozen flow, seed {seed}: wind {cfg.wind_speed:g} m/s along +x = {px_per_frame:.4f} px per frame")
        print("| lag (frames) | expected x shift (px) | measured x shift (px) | measured y shift (px) "
              "| correlation with frame t moved by the expected shift |")
        print("|---|---|---|---|---|")
        for lag in args.lags:
            expected = lag * px_per_frame
            if expected > cfg.pupil_pixels - 8:
                continue
            x, y, _ = flow_displacement(raw, lag, int(np.ceil(expected)) + 3)
            c = shifted_correlation(raw, lag, expected)
            report["flow"].append((seed, lag, expected, x, y, c))
            print(f"| {lag} | {expected:.3f} | {x:.3f} | {y:+.3f} | {c:.4f} |")
        far = far_correlation(raw[START - 1 :], args.far)
        print(f"\nLargest |correlation| of the small scales between frames >= {args.far} frames apart: {far:.3f}")
        print(f"\nDrift, seed {seed}: blocks of {args.block} frames (from frame {START})")
        print("| frames | RMS median (nm) | fitting error median (nm) | fitting-error coro. light (mean) |")
        print("|---|---|---|---|")
        blocks = []
        for i in range(0, len(m["rms"]), args.block):
            part = {k: v[i : i + args.block] for k, v in m.items()}
            blocks.append(summary(part))
            lo = START + i
            print(f"| {lo}..{lo + len(part['rms']) - 1} | {blocks[-1][0]:.1f} | {blocks[-1][1]:.1f} "
                  f"| {blocks[-1][2] * 100:.4f} % |")
        half = len(m["rms"]) // 2
        first = summary({k: v[:half] for k, v in m.items()})
        last = summary({k: v[half:] for k, v in m.items()})
        print(f"second half / first half: RMS {last[0] / first[0]:.3f}, fitting {last[1] / first[1]:.3f}, "
              f"light {last[2] / first[2]:.3f}")
        report.setdefault("drift", []).append((seed, first, last))
    print(f"\n({elapsed:.0f} s on one thread)")
    return report


if __name__ == "__main__":
    main()
