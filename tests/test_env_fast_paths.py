"""The whole-batch fast paths of the moving screen and the core agree exactly with the per-index paths."""

import numpy as np
import pytest

from ncpa_gym.config import PRESETS
from ncpa_gym.core import PhysicsCore
from ncpa_gym.screens import FrozenFlowBatch, _keys_weights32, keys_weights


def test_keys_weights_of_one_fraction_match_the_array_form():
    for t in np.linspace(0.0, 1.0, 101):
        np.testing.assert_allclose(_keys_weights32(t), keys_weights(t).astype(np.float32), rtol=0, atol=1e-7)


def _flows(pixels_per_step=1.7):  # one or two new columns per frame
    return [FrozenFlowBatch(24, 39.3 / 24, 95.0, 500.0, pixels_per_step) for _ in range(2)]


def test_whole_batch_advance_and_view_equal_the_per_index_ones():
    fast, slow = _flows()
    seeds = [[np.random.default_rng(s) for s in range(3)] for _ in range(2)]
    everyone = np.arange(3)
    for flow, rngs in zip((fast, slow), seeds):
        flow.reset(everyone, rngs)
    for step in range(40):
        if step == 13:  # desynchronise one layer: its shift then differs from the others'
            for flow, rngs in zip((fast, slow), seeds):
                flow.reset(np.array([1]), rngs)
        fast.advance(None, seeds[0])
        slow.advance(everyone, seeds[1])
        np.testing.assert_array_equal(fast.buffer, slow.buffer)
        np.testing.assert_array_equal(fast.shift, slow.shift)
        out = np.empty((3, 24, 24), dtype=np.float32)
        view = fast.pupil_view(None, out=out)
        assert view is out
        np.testing.assert_array_equal(view, slow.pupil_view(everyone))
        np.testing.assert_array_equal(fast.pupil_view(np.array([2, 0]))[1], view[0])


def test_core_step_on_all_envs_equals_stepping_them_by_index():
    """Slices (the whole batch) against index arrays (a permutation of it); equal to rounding (the
    same products on permuted rows, bit-identical with OpenBLAS)."""
    config = PRESETS["DynamicPC"].replace(pupil_pixels=24)
    cores = [PhysicsCore(config, 4) for _ in range(2)]
    seeds = [[np.random.default_rng(s) for s in range(4)] for _ in range(2)]
    for core, rngs in zip(cores, seeds):
        core.reset(None, rngs)
    actions = np.random.default_rng(9).uniform(-0.5, 0.5, (25, 4, config.num_modes)).astype(np.float32)
    for a in actions:
        whole = cores[0].step(a, seeds[0])
        by_index = cores[1].step(a[[3, 0, 1, 2]], seeds[1], index=[3, 0, 1, 2])[[1, 2, 3, 0]]
        np.testing.assert_allclose(whole, by_index, rtol=1e-5)
        np.testing.assert_allclose(cores[0].images, cores[1].images, rtol=1e-5, atol=1e-6)
        for key, value in cores[0].metrics.items():
            np.testing.assert_allclose(value, cores[1].metrics[key], rtol=1e-5, atol=1e-6, err_msg=key)


@pytest.mark.slow
def test_cbrt32_is_within_one_ulp_of_the_exact_cube_root_and_keeps_special_values():
    from ncpa_gym.fastmath import NEWTON_MIN_SIZE, cbrt32

    # every 7th mantissa of exponents that cover the first guess's three residues (mod 3) at
    # both ends of the range and around 1 (the error pattern repeats every 3 exponents)
    mantissas = np.arange(0, 2**23, 7, dtype=np.uint32)
    exponents = np.array([1, 2, 3, 100, 101, 102, 126, 127, 128, 252, 253, 254], dtype=np.uint32)
    bits = ((exponents[:, None] << np.uint32(23)) | mantissas).ravel()
    x = bits.view(np.float32)
    x = np.concatenate([x, -x])
    exact = np.cbrt(x.astype(np.float64))
    ulp = np.spacing(np.abs(exact).astype(np.float32)).astype(np.float64)
    assert np.max(np.abs(cbrt32(x) - exact) / ulp) < 0.75  # np.cbrt's own: 0.92
    special = np.array([0.0, -0.0, 1e-45, -3e-39, np.inf, -np.inf, np.nan], dtype=np.float32)
    special = np.concatenate([special, np.ones(NEWTON_MIN_SIZE, np.float32)])  # the iteration's size
    with np.errstate(all="raise"):  # and no floating-point warning from them
        out = cbrt32(special)
    np.testing.assert_array_equal(out, np.cbrt(special))
    assert np.signbit(out[1]) and out.shape == special.shape
    small = x[: NEWTON_MIN_SIZE - 1]  # a single env's image: np.cbrt's, bit for bit
    np.testing.assert_array_equal(cbrt32(small), np.cbrt(small))
    assert cbrt32(x.reshape(2, -1)[:, ::-1]).shape == (2, x.size // 2)  # any layout, a new array


def test_cbrt32_refuses_other_dtypes():
    from ncpa_gym.fastmath import cbrt32

    with pytest.raises(TypeError, match="float32"):
        cbrt32(np.ones(3))
