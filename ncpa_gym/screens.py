"""Von Karman NCPA phase screens: fresh static draws and a frozen-flow layer that never repeats.

Static screens are FFT screens on a grid twice the pupil with three levels of subharmonics (Lane et
al. 1992; Johansson & Gavel 1994), so the large scales of L0 = 500 m are present without a huge
grid. The frozen-flow layer moves along +x; every time it has moved by one pixel, a new column is
extruded on the upwind side with the autoregressive scheme of Assemat et al. (2006): the
conditional Gaussian of the new column given a stencil of existing columns, built from the exact
pixel covariance of the static generator (so no HCIPy layer has to be built). Sub-pixel positions
use the Keys cubic kernel along x. All screens are phase in radians at the science wavelength.

Piston convention: a static draw has zero mean over its whole window (N rows x N + 3 columns), and
a moving screen is seen with the mean of its current buffer (the same window) removed, so both
carry the same piston. The piston matters although every screen has it removed: the env removes
piston, tip and tilt with Zernike modes, which vanish on the grey edge pixels of the aperture (80
of the 1884 lit pixels at 48 px, 1.1 % of its weight), so a screen's absolute piston stays there
as a step at the pupil edge (183 nm of residual RMS per radian of piston). The buffer itself keeps
the extruded process exact; seen without this convention, its piston (about 1 rad RMS at L0 = 500
m, wandering over hundreds of frames) raised the moving screens' median fitting error beyond the
DM modes from 100 nm to 136-156 nm; ``benchmarks/research/screen_statistics.py`` measures both kinds.
"""

from __future__ import annotations

import numpy as np
from scipy import linalg
from scipy.fft import next_fast_len

# Columns of the frozen-flow buffer beyond the pupil: 2 upwind, 1 downwind (cubic taps).
BUFFER_MARGIN = 3


def von_karman_psd(f: np.ndarray, r0: float, outer_scale: float) -> np.ndarray:
    """Phase power spectral density (rad^2 m^2) at spatial frequency f (cycles/m)."""
    return 0.023 * r0 ** (-5.0 / 3.0) * (f**2 + 1.0 / outer_scale**2) ** (-11.0 / 6.0)


class StaticScreenGenerator:
    """Draws independent screens of shape (rows, cols) with pixel ``dx`` metres."""

    def __init__(self, rows: int, cols: int, dx: float, r0: float, outer_scale: float):
        self.rows, self.cols, self.dx = rows, cols, dx
        m = next_fast_len(2 * max(rows, cols))
        self.size = m
        fx = np.fft.fftfreq(m, dx)
        f = np.hypot(*np.meshgrid(fx, fx, indexing="ij"))
        amp = np.sqrt(von_karman_psd(f, r0, outer_scale)) / (m * dx)
        amp[0, 0] = 0.0
        self.amplitude = amp * m * m  # ifft2 divides by m^2
        # Subharmonics: 3 levels x 8 frequencies around zero, as separable outer products.
        x = np.arange(cols) * dx
        y = np.arange(rows) * dx
        df = 1.0 / (m * dx)
        ex, ey, amps, freqs = [], [], [], []
        for level in range(1, 4):
            dfp = df / 3**level
            for i in (-1, 0, 1):
                for j in (-1, 0, 1):
                    if i == 0 and j == 0:
                        continue
                    ex.append(np.exp(2j * np.pi * i * dfp * x))
                    ey.append(np.exp(2j * np.pi * j * dfp * y))
                    amps.append(np.sqrt(von_karman_psd(np.hypot(i, j) * dfp, r0, outer_scale)) * dfp)
                    freqs.append((i * dfp * dx, j * dfp * dx))
        self.sub_ex = np.array(ex)  # (24, cols)
        self.sub_ey = np.array(ey)  # (24, rows)
        self.sub_amp = np.array(amps)
        self.sub_freq = np.array(freqs)  # (24, 2): (fx, fy) in cycles per pixel
        self._fft_covariance = np.fft.ifft2(self.amplitude**2).real / (m * m)

    def covariance(self, dy: np.ndarray, dx: np.ndarray) -> np.ndarray:
        """Exact covariance (rad^2) of the screens' pixels at integer lags (dy, dx)."""
        m = self.size
        phase = 2 * np.pi * (np.multiply.outer(dx, self.sub_freq[:, 0]) + np.multiply.outer(dy, self.sub_freq[:, 1]))
        return self._fft_covariance[dy % m, dx % m] + (np.cos(phase) * self.sub_amp**2).sum(axis=-1)

    def draw_pair(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Two independent screens (rows, cols), float64 radians: the real and imaginary parts of
        one complex Gaussian field (each has the full von Karman covariance)."""
        m = self.size
        noise = rng.standard_normal((2, m, m))
        spectrum = (noise[0] + 1j * noise[1]) * self.amplitude
        # ifft2 cropped to rows x cols: its row transforms (ifft2 does the last axis first), then the
        # column transforms of the kept columns only; the same 1-D transforms, so the same values.
        screens = np.fft.ifft(np.fft.ifft(spectrum, axis=1)[:, : self.cols], axis=0)[: self.rows]
        c = rng.standard_normal(self.sub_amp.size) + 1j * rng.standard_normal(self.sub_amp.size)
        screens = screens + (self.sub_ey.T * (c * self.sub_amp)) @ self.sub_ex
        return screens.real - screens.real.mean(), screens.imag - screens.imag.mean()


def extrusion_stencil(pupil_pixels: int):
    """(rows, cols) of the stencil: every row of the nearest upwind columns and of columns spaced
    roughly geometrically across the screen, so that the conditional Gaussian keeps both the
    pixel-scale and the largest scales of the screen (a two-column stencil lets them decay)."""
    n = pupil_pixels
    cols = np.unique(np.concatenate([np.arange(4), np.geomspace(4, n - 1, 8).round().astype(int)]))
    rows, cols = np.meshgrid(np.arange(n), cols, indexing="ij")
    return rows.ravel(), cols.ravel()


def extrusion_matrices(generator: StaticScreenGenerator, pupil_pixels: int):
    """Autoregressive extrusion of a new column left of an N x N screen (Assemat et al. 2006).

    Returns ``(rows, cols, A, B)``: ``new_column = A @ screen[rows, cols] + B @ normal(N)``, the
    conditional Gaussian of the new column given the stencil under ``generator.covariance``.
    """
    n = pupil_pixels
    rows, cols = extrusion_stencil(n)
    new_rows, new_cols = np.arange(n), np.full(n, -1)
    cov_zz = generator.covariance(rows[:, None] - rows[None, :], cols[:, None] - cols[None, :])
    cov_xz = generator.covariance(new_rows[:, None] - rows[None, :], new_cols[:, None] - cols[None, :])
    cov_xx = generator.covariance(new_rows[:, None] - new_rows[None, :], np.zeros((n, n), dtype=int))
    a = linalg.cho_solve(linalg.cho_factor(cov_zz), cov_xz.T).T
    innovation = cov_xx - a @ cov_xz.T
    eigval, eigvec = np.linalg.eigh(0.5 * (innovation + innovation.T))
    b = eigvec * np.sqrt(np.clip(eigval, 0.0, None))
    return rows, cols, a, b


# Keys (a = -0.5) cubic weights of the taps at offsets (-1, 0, 1, 2), as polynomials in the
# fraction t: weights = [t^3, t^2, t, 1] @ _KEYS.
_KEYS = np.array([[-0.5, 1.5, -1.5, 0.5],
                  [1.0, -2.5, 2.0, -0.5],
                  [-0.5, 0.0, 0.5, 0.0],
                  [0.0, 1.0, 0.0, 0.0]])


_POWERS = np.arange(3, -1, -1)


def keys_weights(t: np.ndarray) -> np.ndarray:
    """Keys cubic weights (..., 4) of the taps at offsets (-1, 0, 1, 2) for fractions t in [0, 1]."""
    return (np.asarray(t)[..., None] ** _POWERS) @ _KEYS


class FrozenFlowBatch:
    """A batch of frozen-flow layers sharing geometry and wind, each with its own screen.

    ``buffer`` holds N rows x (N + 3) columns; pupil column i sits at buffer column i + 2 - shift.
    """

    def __init__(self, pupil_pixels: int, dx: float, r0: float, outer_scale: float, pixels_per_step: float):
        n = pupil_pixels
        self.n = n
        self.pixels_per_step = pixels_per_step
        self.generator = StaticScreenGenerator(n, n + BUFFER_MARGIN, dx, r0, outer_scale)
        if pixels_per_step > 0:
            rows, cols, self.a, self.b = extrusion_matrices(self.generator, n)
            self._stencil_flat = rows * (n + BUFFER_MARGIN) + cols
            self._ab_t = np.vstack([self.a.T, self.b.T])  # [stencil, noise] @ _ab_t: one product
        self.buffer = np.zeros((0, n, n + BUFFER_MARGIN), dtype=np.float32)
        self._back = self.buffer  # the buffer a whole-batch extrusion writes into (then swapped)
        self._inv_size = np.float32(1.0 / (n * (n + BUFFER_MARGIN)))
        # Keys interpolation along x as one product, screen rows @ kernel, kernel = w @ basis:
        # basis[k, i + k, i] = 1 for the taps k = 0..3 at offsets -1..2 of pupil column i.
        taps = np.arange(n)
        basis = np.zeros((4, n + BUFFER_MARGIN, n), dtype=np.float32)
        for k in range(4):
            basis[k, taps + k, taps] = 1.0
        self._kernel_basis = basis.reshape(4, -1)
        self.shift = np.zeros(0)
        self._spares: list = []  # per layer: (rng, screen), the second screen of the last pair
        self._z = None  # work array of whole-batch extrusions

    def reset(self, index: np.ndarray, rngs) -> None:
        """Fresh, independent screens for the envs in ``index`` (drawn from their own rngs)."""
        if self.buffer.shape[0] != len(rngs):
            self.buffer = np.zeros((len(rngs), self.n, self.n + BUFFER_MARGIN), dtype=np.float32)
            self._back = np.zeros_like(self.buffer)
            self.shift = np.zeros(len(rngs))
            self._spares = [None] * len(rngs)
        for i in index:
            spare = self._spares[i]
            if spare is not None and spare[0] is rngs[i]:  # only from the same (not re-seeded) rng
                self.buffer[i] = spare[1]
                self._spares[i] = None
            else:
                first, second = self.generator.draw_pair(rngs[i])
                self.buffer[i] = first
                self._spares[i] = (rngs[i], second)
        self.shift[index] = 0.0

    def advance(self, index: np.ndarray | None, rngs) -> None:
        """Move the layers in ``index`` (all when None) by one frame, extruding new upwind columns
        where needed."""
        if index is None:  # the whole batch (the usual case): slices, no index arrays
            shift = self.shift
            shift += self.pixels_per_step
            while True:
                if shift.size == 1:
                    low = high = shift[0]
                else:
                    low, high = np.minimum.reduce(shift), np.maximum.reduce(shift)
                if low >= 1.0:
                    self._extrude_all(rngs)
                    shift -= 1.0
                elif high < 1.0:
                    return
                else:
                    self._extrude(np.flatnonzero(shift >= 1.0), rngs)
        self.shift[index] += self.pixels_per_step
        due = index[self.shift[index] >= 1.0]
        while due.size:
            if due.size == len(self.shift):  # every layer (due holds distinct indices)
                self._extrude_all(rngs)
                self.shift -= 1.0
                due = np.arange(due.size)
            else:
                self._extrude(due, rngs)
            due = due[self.shift[due] >= 1.0]

    def _extrude_all(self, rngs) -> None:
        """One new upwind column for every layer: one product, one pass into the back buffer
        instead of an overlapping move."""
        size = len(self.shift)
        k = self._stencil_flat.size
        z = self._z  # the (size, stencil + N) float64 work array, kept between calls
        if z is None or z.shape[0] != size:
            z = self._z = np.empty((size, self._ab_t.shape[0]))
        # The stencil lies in the N leftmost (upwind) columns of the buffer.
        z[:, :k] = self.buffer.reshape(size, -1).take(self._stencil_flat, axis=1)
        for j in range(size):
            rngs[j].standard_normal(out=z[j, k:])
        new_cols = z @ self._ab_t
        back = self._back
        back[:, :, 1:] = self.buffer[:, :, :-1]
        back[:, :, 0] = new_cols
        self.buffer, self._back = back, self.buffer

    def _extrude(self, due: np.ndarray, rngs) -> None:
        """One new upwind column for the layers ``due`` (indices), and their shift minus one."""
        k = self._stencil_flat.size
        z = np.empty((due.size, self._ab_t.shape[0]))
        flat = self.buffer.reshape(len(self.shift), -1)
        z[:, :k] = np.take(flat[due], self._stencil_flat, axis=1)
        for j, i in enumerate(due):
            rngs[i].standard_normal(out=z[j, k:])
        new_cols = z @ self._ab_t
        self.buffer[due, :, 1:] = self.buffer[due, :, :-1]
        self.buffer[due, :, 0] = new_cols
        self.shift[due] -= 1.0

    def pupil_view(self, index: np.ndarray | None, out: np.ndarray | None = None) -> np.ndarray:
        """Screens seen by the pupil now for the layers in ``index`` (all when None),
        (len(index), N, N) float32; written into ``out`` (C-contiguous, that shape) when given."""
        n = self.n
        buffer = self.buffer if index is None else self.buffer[index]
        shift = self.shift if index is None else self.shift[index]
        size = len(buffer)
        if out is None:
            out = np.empty((size, n, n), dtype=np.float32)
        one = shift.size == 1
        if (shift[0] == 0.0) if one else not shift.any():
            out[...] = buffer[:, :, 2 : n + 2]
        elif one or shift.min() == shift.max():
            # Keys cubic taps along x as one product with a banded kernel (a batch moves in step).
            kernel = (_keys_weights32(1.0 - float(shift[0])) @ self._kernel_basis).reshape(n + BUFFER_MARGIN, n)
            np.matmul(buffer.reshape(-1, n + BUFFER_MARGIN), kernel, out=out.reshape(-1, n))
        else:  # one kernel per distinct shift
            values, group = np.unique(shift, return_inverse=True)
            kernels = (keys_weights(1.0 - values).astype(np.float32) @ self._kernel_basis).reshape(
                values.size, n + BUFFER_MARGIN, n)
            for j, kernel in enumerate(kernels):
                members = np.flatnonzero(group == j)
                out[members] = buffer[members] @ kernel
        if self.pixels_per_step > 0:
            # The piston of a static draw: the mean of the whole buffer window removed (see the
            # module docstring); the buffer keeps the exact process.
            total = np.add.reduce(buffer.reshape(size, -1), axis=1)
            total *= self._inv_size
            np.subtract(out, total[:, None, None], out=out)
        return out


def _keys_weights32(t: float) -> np.ndarray:
    """:func:`keys_weights` of one fraction ``t`` as float32 (Horner in Python floats)."""
    return np.array([((-0.5 * t + 1.0) * t - 0.5) * t,
                     (1.5 * t - 2.5) * t * t + 1.0,
                     ((-1.5 * t + 2.0) * t + 0.5) * t,
                     (0.5 * t - 0.5) * t * t], dtype=np.float32)
