"""po4ncpa_agent.feedback: state feedback on the optics model's tracked state, on the real env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import ncpa_gym  # noqa: F401
from benchmarks.registry import make_agent
from benchmarks.research import state_fit_quality as sfq
from benchmarks.agents import DATA_DIR, parse_agent_specs
from po4ncpa_agent.feedback import TrackedStateFeedback, forecast_from_calibration
from po4ncpa_agent.optics_model import OpticsDynamics

torch.set_num_threads(1)
CHECKPOINT = DATA_DIR / "po4ncpa_dynamic_si.pt"


def run(controller, steps, seed=0):
    env = gym.make("NCPA-DynamicSI-v0", max_episode_steps=steps)
    obs, info = env.reset(seed=seed)
    strehl, actions = [info["strehl"]], []
    for _ in range(steps):
        action, _ = controller.predict(obs)
        obs, _, _, _, info = env.step(action)
        strehl.append(info["strehl"])
        actions.append(action)
    return np.array(strehl), np.array(actions)


@pytest.fixture(scope="module")
def controller():
    return make_agent(f"po4ncpa-feedback:{CHECKPOINT}")


def test_the_spec_loads_the_checkpoints_model(controller):
    assert parse_agent_specs(f"po4ncpa-feedback:{CHECKPOINT}") == [f"po4ncpa-feedback:{CHECKPOINT}"]
    assert isinstance(controller, TrackedStateFeedback)
    assert isinstance(controller.model, OpticsDynamics) and controller.action_dim == 55
    assert controller.env_id == "NCPA-DynamicSI-v0"


@pytest.mark.slow
def test_closes_the_loop_on_the_moving_screen(controller):
    """After its 6 probes the loop converges well above open loop (96.9 %): at steps 10-60 of
    seed 0 a median and a mean of 99.4 %, none below 98.3 %."""
    strehl, actions = run(controller, 60)
    assert np.median(strehl[10:]) > 0.99 and strehl[10:].mean() > 0.985
    assert np.all(np.abs(actions) <= 1.0) and actions.dtype == np.float32


@pytest.mark.slow
def test_the_dither_alternates_on_the_even_modes(controller):
    """Fed the same frames, a controller without dither commands the same first fitted action
    less the dither: +-dither on exactly the modes of even radial order (Noll 4-6, 11-15, ...)."""
    env = gym.make("NCPA-DynamicSI-v0")
    obs, _ = env.reset(seed=2)
    plain = TrackedStateFeedback(controller.model, dither=0.0)
    dithered = TrackedStateFeedback(controller.model, dither=0.1)
    for step in range(8):
        a_plain, _ = plain.predict(obs)
        a_dither, _ = dithered.predict(obs)
        if step >= 6:
            break
        obs, _, _, _, _ = env.step(a_plain)
    even = sfq.even_radial_order(4, 55)
    diff = a_dither - a_plain  # step 6: the first fit, the same state in both
    free = np.abs(a_plain) < 0.85  # where the dither is not cut by the clip at +-1
    assert free[even].sum() >= 20
    np.testing.assert_allclose(np.abs(diff[even & free]), 0.1, atol=1e-4)
    assert np.all(np.sign(diff[even & free]) == np.sign(diff[even & free][0]))
    np.testing.assert_allclose(diff[~even], 0.0, atol=1e-4)


@pytest.mark.slow
def test_the_random_dither_pattern_turns_at_the_same_amplitude(controller):
    """``dither_pattern="random"``: the same +-dither on exactly the even modes as the alternating
    pattern, with signs that differ between modes and between frames, the same again after a
    reset (seeded)."""
    env = gym.make("NCPA-DynamicSI-v0")
    plain = TrackedStateFeedback(controller.model, dither=0.0)
    dithered = TrackedStateFeedback(controller.model, dither=0.1, dither_pattern="random")
    even = sfq.even_radial_order(4, 55)
    signs = []
    for _ in range(2):  # the second episode replays the first
        obs, _ = env.reset(seed=2)
        episode = []
        for step in range(9):
            a_plain, _ = plain.predict(obs)
            a_dither, _ = dithered.predict(obs)
            if step >= 6:  # tracking: the same fits, as both saw the same frames and commands
                diff = a_dither - a_plain
                free = even & (np.abs(a_plain) < 0.85)
                np.testing.assert_allclose(np.abs(diff[free]), 0.1, atol=1e-4)
                np.testing.assert_allclose(diff[~even], 0.0, atol=1e-4)
                episode.append(np.sign(diff[free][:20]))
                # keep the DM of both alike: the plain controller's command, dither added
                dithered._position, dithered._state = plain._position.clone(), plain._state.clone()
            obs, _, _, _, _ = env.step(a_plain)
        signs.append(np.array(episode))
    first = signs[0]
    assert first.shape == (3, 20)
    assert all(0 < (row > 0).sum() < 20 for row in first)  # mixed across modes
    assert not np.array_equal(first[0], first[1]) and not np.array_equal(first[1], first[2])
    np.testing.assert_array_equal(signs[0], signs[1])


@pytest.mark.slow
def test_the_high_even_gain_scales_the_command_of_the_high_even_modes_only():
    """``high_even_gain``: fed the same frames, the first fitted command (no dither) is scaled by
    the gain on the modes of even radial order >= 6 (hcipy's Noll-to-Zernike orders, tip/tilt kept
    and removed) and equal elsewhere. A model that does not know its Noll indices is refused."""
    import hcipy

    from po4ncpa_agent.feedback import HIGH_EVEN_ORDER, from_calibration

    for remove_tip_tilt in (True, False):
        env = gym.make("NCPA-DynamicSI-v0", remove_tip_tilt=remove_tip_tilt)
        plain = from_calibration(env, extra_modes=5, dither=0.0)
        damped = TrackedStateFeedback(plain.model, dither=0.0, high_even_gain=0.5)
        first = env.unwrapped.core.config.first_noll
        orders = np.array([hcipy.noll_to_zernike(j)[0] for j in range(first, first + 55)])
        high = (orders % 2 == 0) & (orders >= HIGH_EVEN_ORDER)
        assert high.sum() == (19 if remove_tip_tilt else 17)  # orders 6 and 8, and some of 10
        obs, _ = env.reset(seed=2)
        for step in range(7):
            a_plain, _ = plain.predict(obs)
            a_damped, _ = damped.predict(obs)
            if step == 6:
                break
            obs, _, _, _, _ = env.step(a_plain)
        free = np.abs(a_plain) < 0.99  # not cut by the clip at +-1
        assert free[high].sum() >= 10
        np.testing.assert_allclose(a_damped[high & free], 0.5 * a_plain[high & free], atol=1e-5)
        np.testing.assert_allclose(a_damped[~high], a_plain[~high], atol=1e-5)
    with pytest.raises(ValueError, match="high_even_gain must be in"):
        TrackedStateFeedback(plain.model, high_even_gain=1.5)
    unknown = OpticsDynamics.from_state_dict(plain.model.state_dict(), "none")
    assert unknown.first_noll is None
    TrackedStateFeedback(unknown)  # the first design needs no Noll index
    with pytest.raises(ValueError, match="Noll indices"):
        TrackedStateFeedback(unknown, high_even_gain=0.5)


@pytest.mark.slow
def test_a_new_episode_replays_the_same_probes(controller):
    _, first = run(controller, 8, seed=1)
    _, again = run(controller, 8, seed=1)
    np.testing.assert_array_equal(first[:6], again[:6])  # the probes, seeded per episode
    np.testing.assert_allclose(first, again, atol=1e-6)  # and the fitted commands after them


def test_bad_input_is_refused(controller):
    env = gym.make("NCPA-DynamicSI-v0")
    obs, _ = env.reset(seed=0)
    batched = {k: np.stack([v, v]) for k, v in obs.items()}
    with pytest.raises(ValueError, match="controls one env"):
        controller.predict(batched)
    with pytest.raises(ValueError, match="gain"):
        TrackedStateFeedback(controller.model, gain=1.5)
    with pytest.raises(ValueError, match="diversity"):
        TrackedStateFeedback(controller.model, probe_steps=0)
    with pytest.raises(ValueError, match="modal optics model"):
        TrackedStateFeedback(torch.nn.Linear(2, 2))


@pytest.mark.slow
def test_on_a_calibration_alone_behind_the_perfect_coronagraph():
    """``optics-feedback``: the model of the env's calibration, nothing learnt. Behind the perfect
    coronagraph it takes the negated fits as candidates and dithers every mode; after its probes
    the coronagraphic light falls below open loop's (2.8 % on this screen)."""
    env = gym.make("NCPA-DynamicPC-v0", max_episode_steps=40)
    controller = make_agent("optics-feedback", env)
    assert isinstance(controller, TrackedStateFeedback) and len(controller._starts) == 4
    assert controller._dithered.sum() == 55
    assert np.median(_closed_loop_light(controller, env, 40)[15:]) < 0.5 * 0.0276


def _closed_loop_light(controller, env, steps: int) -> np.ndarray:
    """The coronagraphic light of ``steps`` closed-loop frames from ``reset(seed=0)``."""
    obs, _ = env.reset(seed=0)
    light = []
    for _ in range(steps):
        action, _ = controller.predict(obs)
        obs, _, _, _, info = env.step(action)
        light.append(info["coronagraphic_light"])
    return np.array(light)


@pytest.mark.slow
def test_behind_the_vector_vortex_with_photon_noise_and_the_forecast():
    """``optics-feedback-forecast`` on the METIS case (ELT pupil, vector vortex, photon and
    background noise): the model of the env's calibration behind the vortex, the dither on every
    mode and the diversity fit; after its probes the coronagraphic light is below a fifth of open
    loop's (about 1 % on this screen)."""
    env = gym.make("NCPA-DynamicVVC-v0", max_episode_steps=30)
    controller = make_agent("optics-feedback-forecast", env)
    assert controller.model.coronagraph == "vortex" and controller.estimator == "diversity"
    assert controller._dithered.sum() == 55 and controller.iterations == 2
    assert np.median(_closed_loop_light(controller, env, 30)[15:]) < 0.2 * 0.01


@pytest.mark.slow
def test_the_forecast_defaults_behind_the_perfect_coronagraph():
    """``optics-feedback-forecast`` on dynamic PC takes ``FORECAST_DEFAULTS`` (100 extra modes,
    dither 0.05, the twin of the last state; given keywords win) and closes the loop: after its probes the light is below
    0.5 % (open loop about 2.7 %)."""
    env = gym.make("NCPA-DynamicPC-v0", max_episode_steps=30)
    controller = make_agent("optics-feedback-forecast", env)
    assert controller.model.n_modal == 55 + 100 and controller.dither == 0.05
    assert controller.twin_of == "state"
    assert forecast_from_calibration(env, dither=0.08, extra_modes=4).dither == 0.08
    assert np.median(_closed_loop_light(controller, env, 30)[15:]) < 0.005


@pytest.mark.slow
def test_the_tuning_benchmark_prints_a_row_per_setting(capsys):
    from benchmarks.research import feedback_tuning

    assert feedback_tuning.main(["--steps", "9", "--discard", "7", "--grid", "gain=0.5,0.7",
                                 "--grid", "dither=0"]) == 0
    out = capsys.readouterr().out
    assert "| gain | dither | strehl mean (%) | median (%) | error even (rad^2) |" in out
    rows = [line for line in out.splitlines() if line.startswith("| 0.")]
    assert len(rows) == 2 and rows[0].startswith("| 0.5 | 0 |")
    cells = [row.split("|")[1:-1] for row in rows]
    assert all(0 < float(c[4]) < 0.1 and 0 < float(c[5]) < 0.1 for c in cells)  # error variances
    with pytest.raises(SystemExit):
        feedback_tuning.main(["--grid", "gains=0.5"])
    with pytest.raises(SystemExit):  # a checkpoint's model keeps its modes
        feedback_tuning.main(["--grid", "extra_modes=100"])


@pytest.mark.slow
def test_the_tuning_benchmark_takes_env_keywords_and_the_acquisition(capsys):
    """``--env-kwargs`` reach the env (the r0 sweep's 20 m case) and ``--acquisition`` hands the
    start to F&F: a row per relock rule and modal gain, its lost locks counted; bad input is
    refused before any run."""
    from benchmarks.research import feedback_tuning

    assert feedback_tuning.main([
        "--calibration", "--forecast", "--acquisition", "fast-and-furious", "--steps", "24",
        "--discard", "21", "--env-kwargs", '{"remove_tip_tilt": false, "r0": 20}',
        "--grid", "relock_from=flat", "--grid", "high_even_gain=0.5,1"]) == 0
    out = capsys.readouterr().out
    assert "'remove_tip_tilt': False, 'r0': 20" in out and "fast-and-furious" in out
    assert "| relock_from | high_even_gain | strehl mean (%) |" in out and "lost locks" in out
    rows = [line.split("|")[1:-1] for line in out.splitlines() if line.startswith("| flat |")]
    assert [float(r[1]) for r in rows] == [0.5, 1.0]
    assert all(float(r[2]) > 80 and int(r[6]) == 0 for r in rows)  # tracked after 20 F&F steps
    for bad in (["--grid", "relock=1.4"], ["--env-kwargs", "[1]"], ["--env-kwargs", "{"],
                ["--calibration", "--env-kwargs", '{"r0": -1}']):
        with pytest.raises(SystemExit):
            feedback_tuning.main(bad)


@pytest.mark.slow
def test_the_true_state_leaves_no_estimate_error_and_does_better(capsys):
    """``--true-state``: the control law on the true residual (gain 1, no dither: fitting + delay),
    the error columns zero; over steps 8-20 it is above the estimate-driven loop."""
    from benchmarks.research import feedback_tuning

    means = []
    for extra in ([], ["--true-state"]):
        assert feedback_tuning.main(["--calibration", "--steps", "20", "--discard", "8", "--grid",
                                     "gain=1", "--grid", "dither=0", *extra]) == 0
        row = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| 1 ")][0]
        cells = row.split("|")[1:-1]
        means.append(float(cells[2]))
    assert float(cells[4]) < 1e-9 and float(cells[5]) < 1e-9
    assert means[1] > means[0]


@pytest.mark.slow
def test_defaults_follow_the_focal_plane():
    """``DEFAULTS``: SI gain 1.0, dither 0.06, 100 extra calibration modes, 6 full Gauss-Newton
    iterations (the linearised fit's 3 with the forecast); the perfect coronagraph gain 1.0,
    dither 0.08, 50, the diversity fit's one pass; the vortex 50 extra modes, dither 0.05 and
    the diversity fit's two passes; a non-NCPA env is refused by name."""
    from po4ncpa_agent.feedback import DEFAULTS, from_calibration

    si = from_calibration(gym.make("NCPA-DynamicSI-v0"))
    pc = from_calibration(gym.make("NCPA-DynamicPC-v0"))
    assert (si.gain, si.dither, si.model.n_extra) == (1.0, 0.06, 100) and si.state is None
    assert (pc.gain, pc.dither, pc.model.n_extra) == (1.0, 0.08, 50)
    assert DEFAULTS["none"]["gain"] == si.gain and DEFAULTS["perfect"]["dither"] == pc.dither
    assert (si.estimator, si.iterations, pc.estimator, pc.iterations) == (
        "gauss-newton", 6, "diversity", 1)
    forecast = forecast_from_calibration(gym.make("NCPA-DynamicSI-v0"))
    assert (forecast.estimator, forecast.iterations) == ("linearised", 3)
    vvc = from_calibration(gym.make("NCPA-DynamicVVC-v0"))
    assert (vvc.gain, vvc.dither, vvc.model.n_extra) == (1.0, 0.05, 50)
    assert (vvc.estimator, vvc.iterations) == ("diversity", 2)
    # a static env under the diversity fit: no dither (STATIC_DIVERSITY_DITHER) unless given
    assert from_calibration(gym.make("NCPA-StaticPC-v0"), extra_modes=0).dither == 0.0
    assert from_calibration(gym.make("NCPA-StaticPC-v0"), extra_modes=0, dither=0.05).dither == 0.05
    assert from_calibration(gym.make("NCPA-StaticSI-v0"), extra_modes=0).dither == si.dither
    chosen = from_calibration(gym.make("NCPA-DynamicSI-v0"), extra_modes=7, gain=0.5)
    assert (chosen.gain, chosen.model.n_extra) == (0.5, 7)
    with pytest.raises(ValueError, match="ncpa_gym env"):
        from_calibration(gym.make("CartPole-v1"))


def large_aberration_env(steps):
    """The r0 sweep's 20 m case: dynamic SI with tip/tilt kept, 1777 nm open-loop median RMS."""
    return gym.make("NCPA-DynamicSI-v0", remove_tip_tilt=False, r0=20.0, max_episode_steps=steps)


@pytest.mark.slow
def test_the_acquisition_commands_fast_and_furious_then_tracks():
    """``optics-feedback-acquired`` at r0 = 20 m: its first ``ACQUIRE_STEPS`` commands are those of
    a Fast & Furious fed the same frames, then it tracks from a zero state; over steps 25-45 of
    seed 0 its Strehl is far above open loop's (about 65 %) and above F&F alone's."""
    from baselines.fast_and_furious import FastAndFurious
    from po4ncpa_agent.feedback import ACQUIRE_STEPS

    env = large_aberration_env(45)
    hybrid = make_agent("optics-feedback-acquired", env)
    alone = FastAndFurious(env)
    assert hybrid.acquisition == "fast-and-furious" and hybrid.probe_steps == ACQUIRE_STEPS
    obs, _ = env.reset(seed=0)
    strehl = []
    for step in range(45):
        action, _ = hybrid.predict(obs)
        reference, _ = alone.predict(obs)
        if step < ACQUIRE_STEPS:
            np.testing.assert_array_equal(action, reference)
            assert hybrid.state is None
        else:
            assert hybrid.state is not None
        obs, _, _, _, info = env.step(action)
        strehl.append(info["strehl"])
    assert np.mean(strehl[25:]) > 0.92

    ff_env = large_aberration_env(45)
    obs, _ = ff_env.reset(seed=0)
    ff = FastAndFurious(ff_env)
    ff_strehl = []
    for _ in range(45):
        obs, _, _, _, info = ff_env.step(ff.predict(obs)[0])
        ff_strehl.append(info["strehl"])
    assert np.mean(strehl[25:]) > np.mean(ff_strehl[25:])


@pytest.mark.slow
@pytest.mark.parametrize("relock_from", ["dm", "flat"])
def test_a_lost_lock_hands_the_loop_back_to_the_acquisition(relock_from):
    """A tracked state made wrong on purpose spoils the next frames; once their sum(o^2) exceeds
    ``relock`` times the acquisition's, F&F commands again for ``probe_steps`` steps (taking over
    from the DM as it is, or after one step that flattens it) and the tracking restarts. Under the
    Gauss-Newton fit: the diversity fit recovers from this error by itself."""
    from po4ncpa_agent.feedback import acquired_from_calibration

    env = large_aberration_env(80)
    hybrid = acquired_from_calibration(env, estimator="gauss-newton")
    hybrid.relock_from = relock_from
    obs, _ = env.reset(seed=0)
    for _ in range(30):
        obs, _, _, _, _ = env.step(hybrid.predict(obs)[0])
    assert hybrid.state is not None and hybrid._acquire_until == hybrid.probe_steps
    hybrid._state = hybrid._state + 0.3 * torch.randn(hybrid.model.n_modal, generator=torch.Generator().manual_seed(0))
    dropped = None
    for step in range(30, 80):
        obs, _, _, _, info = env.step(hybrid.predict(obs)[0])
        if hybrid.state is None and dropped is None:
            dropped = step  # the DM after this step's command: flat, or as the tracker left it
            assert np.allclose(info["dm_coeffs"], 0.0, atol=1e-3) == (relock_from == "flat")
    assert dropped is not None
    assert hybrid._acquire_until == dropped + hybrid.probe_steps + (relock_from == "flat")
    assert hybrid.state is not None and info["strehl"] > 0.9
    if relock_from == "flat":  # an acquisition's reference is at most relock x the best so far
        assert hybrid._best_reference < np.inf
        hybrid._state, hybrid._best_reference = None, 1e-6
        hybrid._check_lock(obs["images"][0], obs["prev_action"])
        assert hybrid._reference == pytest.approx(hybrid.relock * 1e-6)


@pytest.mark.slow
def test_the_twin_check_of_the_last_state_undoes_a_flipped_sign_at_once():
    """A tracked state flipped to its twin on purpose (even modes negated) at r0 = 20 m: the next
    frame's estimate has the even modes' sign back with ``twin_of="state"`` (cosine with the true
    residual's even modes > 0.5), not with the first design, whose twin candidate negates the
    prior: at gain 1 the prior's DM modes are about zero, and so is their twin. Both under the
    Gauss-Newton fit; the diversity fit's solve of the frames' difference undoes the flip under
    either check."""
    from benchmarks.research.feedback_tuning import StateTruth
    from po4ncpa_agent.feedback import acquired_from_calibration

    after = {}
    for estimator, twin_of in (("gauss-newton", "prior"), ("gauss-newton", "state"),
                               ("diversity", "prior"), ("diversity", "state")):
        env = large_aberration_env(40)
        ctl = acquired_from_calibration(env, extra_modes=20, twin_of=twin_of, relock_from="flat",
                                        relock=1.4, estimator=estimator)
        truth = StateTruth(ctl.model, env)
        even = torch.diagonal(ctl._twin)[:55] < 0
        obs, _ = env.reset(seed=0)
        for step in range(35):
            action, _ = ctl.predict(obs)
            if step == 34:
                assert ctl.state is not None
                ctl._state = ctl._state @ ctl._twin.T
            obs, _, _, _, _ = env.step(action)
        ctl.predict(obs)  # the state of the frame in obs, the one truth() reads
        estimate, true = ctl.state[:55][even].double(), truth()[:55][even]
        after[estimator, twin_of] = float(estimate @ true / (estimate.norm() * true.norm()))
    assert after["gauss-newton", "state"] > 0.5 and after["gauss-newton", "prior"] < 0.0, after
    assert after["diversity", "state"] > 0.5 and after["diversity", "prior"] > 0.5, after


@pytest.mark.slow
def test_a_twin_relock_flips_the_state_first_then_hands_over():
    """``relock_twin`` at r0 = 20 m, a tracked state flipped to its twin on purpose under the
    first design's check (which cannot undo it, see above), so that the lock is lost ~35 frames
    later: that first loss flips the state back and keeps the DM and the tracking; as the drift
    has gone beyond a flip, the loss persists and, past the grace frames and within the window,
    F&F takes the loop from a flattened DM. Under the Gauss-Newton fit: the diversity fit undoes
    the flip at the next frame (above), so no lock is lost."""
    from po4ncpa_agent.feedback import (TWIN_RELOCK_GRACE, TWIN_RELOCK_WINDOW,
                                        acquired_from_calibration)

    env = large_aberration_env(80)
    ctl = acquired_from_calibration(env, extra_modes=20, relock_from="flat", relock=1.4,
                                    relock_twin=True, estimator="gauss-newton")
    obs, _ = env.reset(seed=0)
    flipped = handed_over = None
    for step in range(80):
        before = None if ctl.state is None else ctl.state.clone()
        action, _ = ctl.predict(obs)
        if step == 34:
            ctl._state = ctl._state @ ctl._twin.T
        if ctl.twin_relocks and flipped is None:
            flipped = step
            assert ctl.state is not None and not ctl._flatten
            # the twin of the last state was the one prior, no twin candidate: close to it
            twin = before @ ctl._twin.T
            assert (ctl.state - twin).norm() < 0.5 * (ctl.state - before).norm()
        if step > 34 and ctl.state is None and handed_over is None:
            handed_over = step
        obs, _, _, _, info = env.step(action)
    assert flipped is not None and handed_over is not None, (flipped, handed_over)
    assert flipped + TWIN_RELOCK_GRACE <= handed_over <= flipped + TWIN_RELOCK_WINDOW
    assert ctl.twin_relocks == 1


@pytest.mark.slow
def test_the_acquisitions_bad_input_is_refused():
    from ncpa_gym.calibration import BenchCalibration
    from baselines.fast_and_furious import FastAndFurious
    from po4ncpa_agent.feedback import from_calibration

    env = large_aberration_env(20)
    with pytest.raises(ValueError, match="acquisition must be None or one of"):
        from_calibration(env, acquisition="efc")
    with pytest.raises(ValueError, match="relock must be > 1"):
        from_calibration(env, acquisition="fast-and-furious", relock=1.0)
    with pytest.raises(ValueError, match="relock_from must be one of"):
        from_calibration(env, acquisition="fast-and-furious", relock_from="open-loop")
    with pytest.raises(ValueError, match="twin_of must be one of"):
        from_calibration(env, twin_of="twin")
    with pytest.raises(ValueError, match="dither_pattern must be one of"):
        from_calibration(env, dither_pattern="sine")
    with pytest.raises(ValueError, match="relock_twin needs an acquisition"):
        from_calibration(env, relock_twin=True)
    with pytest.raises(ValueError, match="needs the env's calibration"):
        TrackedStateFeedback(from_calibration(env).model, acquisition="fast-and-furious")
    with pytest.raises(ValueError, match="fast-and-furious works on standard imaging"):
        from_calibration(gym.make("NCPA-DynamicPC-v0"), acquisition="fast-and-furious")
    with pytest.raises(ValueError, match="take_over needs dm and last_change of shape"):
        FastAndFurious(BenchCalibration.from_env(env)).take_over(np.zeros(3), np.zeros(3))
