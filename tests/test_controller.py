"""po4ncpa_agent.controller: the tracked-state controller (estimator, control law, supervisor) on the real env."""

from __future__ import annotations

import re

import gymnasium as gym
import numpy as np
import pytest
import torch

import ncpa_gym  # noqa: F401
from benchmarks.registry import make_agent
from benchmarks.research import state_fit_quality as sfq
from benchmarks.agents import parse_agent_specs
from po4ncpa_agent.controller import TrackedController, optics_feedback, optics_feedback_acquired
from po4ncpa_agent.optics_model import OpticsDynamics
from po4ncpa_agent.tracked_config import TrackedConfig

torch.set_num_threads(1)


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
    """The integrator on dynamic SI's calibration, without the forecast (Gauss-Newton)."""
    return optics_feedback(gym.make("NCPA-DynamicSI-v0"), forecast=False)


def test_the_spec_builds_the_controller_of_the_envs_calibration(controller):
    assert parse_agent_specs("optics-feedback") == ["optics-feedback"]
    env = gym.make("NCPA-DynamicSI-v0")
    built = make_agent("optics-feedback", env, forecast=False)
    assert isinstance(built, TrackedController) and built.actor is None
    assert isinstance(built.model, OpticsDynamics) and built.action_dim == 55
    assert built.env_id == "NCPA-DynamicSI-v0" and built.config == controller.config
    assert built.config.estimator.fit == "gauss-newton" and not built.config.estimator.forecast


@pytest.mark.slow
def test_closes_the_loop_on_the_moving_screen(controller):
    """After its 6 probes the loop converges well above open loop (96.9 %) on steps 10-60 of seed 0."""
    strehl, actions = run(controller, 60)
    assert np.median(strehl[10:]) > 0.99 and strehl[10:].mean() > 0.985
    assert np.all(np.abs(actions) <= 1.0) and actions.dtype == np.float32


@pytest.mark.slow
def test_the_dither_alternates_on_the_even_modes(controller):
    """Fed the same frames, a controller without dither commands the same first fitted action
    less the dither: +-dither on exactly the modes of even radial order (Noll 4-6, 11-15, ...)."""
    env = gym.make("NCPA-DynamicSI-v0")
    obs, _ = env.reset(seed=2)
    plain = optics_feedback(env, forecast=False, dither=0.0)
    dithered = optics_feedback(env, forecast=False, dither=0.1)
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
    with pytest.raises(ValueError, match="needs an OpticsDynamics model"):
        TrackedController(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="config must be a TrackedConfig"):
        TrackedController(controller.model, {"gain": 0.5})
    bad = {k: v.copy() for k, v in obs.items()}
    bad["images"][0, 3, 4] = np.nan  # a bad frame: refused before anything of it is kept
    with pytest.raises(ValueError, match="holds NaN or inf"):
        controller.predict(bad)


def test_a_non_finite_fit_restarts_the_tracking_with_a_warning():
    """A fit that diverges to NaN (a bench's bad stretch) drops the state: the next
    ``probe_steps`` commands are probes again, then a first fit, and the loop goes on."""
    env = gym.make("NCPA-StaticSI-v0")
    agent = optics_feedback(env, fit="diversity", twin_frames=0, iterations=1)
    probes = agent.config.supervisor.probe_steps
    fit, calls = agent.estimator._fit.fit, []

    def diverging(*args):  # the real fit, whose third tracked result turns NaN
        calls.append(1)
        out = fit(*args)
        return out * np.nan if len(calls) == 3 else out

    agent.estimator._fit.fit = diverging
    obs, _ = env.reset(seed=0)
    states = []
    with pytest.warns(RuntimeWarning, match="non-finite state at step 8"):
        for _ in range(20):
            action, _ = agent.predict(obs)
            assert np.isfinite(action).all()
            obs, _, _, _, info = env.step(action)
            states.append(agent.state)
    assert agent.supervisor.restarts == 1
    # the first fit at step `probes`, the third at step 8 restarted: no state while probing
    # again, then tracked from step 8 + probes on
    assert [s is None for s in states[8:8 + probes]] == [True] * probes
    assert all(s is not None and torch.isfinite(s).all() for s in states[8 + probes:])
    assert info["strehl"] > 0.98


@pytest.mark.parametrize("options, message", [
    ({"gain": 1.5}, "gain must be in (0, 1], got 1.5"),
    ({"probe_steps": 0}, "probe_steps must be >= 1 (the first fit needs diversity), got 0"),
    ({"fit": "newton"}, "fit must be None or one of ('gauss-newton', 'linearised', 'diversity'), got 'newton'"),
    ({"twin_of": "twin"}, "twin_of must be None or one of ('prior', 'state'), got 'twin'"),
    ({"dither": 1.0}, "dither must be in [0, 1), got 1.0"),
    ({"fit": "diversity", "frames_per_fit": 1}, "the diversity fit fits frame differences: frames_per_fit >= 2"),
    ({"wind": (1.0,)}, "wind must be None or (x, y) pupil pixels per frame, got (1.0,)"),
    ({"forecast": False, "wind": (1.0, 0.0)}, "a wind is given with forecast=False"),
    ({"acquisition": "efc"}, "acquisition must be None or one of ('fast-and-furious',), got 'efc'"),
    ({"acquisition": "fast-and-furious", "relock": 1.0}, "relock must be > 1, got 1.0"),
    ({"relock_from": "open-loop"}, "relock_from must be one of ('dm', 'flat'), got 'open-loop'"),
    ({"relock_twin": True}, "relock_twin needs an acquisition (its relock test is the one it answers)"),
    ({"gains": 1.0}, "unknown tracked-controller option 'gains'; known: "),
    ({"high_even_gain": 0.5}, "unknown tracked-controller option 'high_even_gain'; known: "),
])
def test_a_bad_config_is_refused_with_one_line(options, message):
    """Every config error is a ValueError of one line that names the field and the value (the
    options measured no better, such as ``high_even_gain``, are gone)."""
    with pytest.raises(ValueError, match=re.escape(message)) as refused:
        TrackedConfig.from_options(**options)
    assert "\n" not in str(refused.value)


def test_the_config_resolves_per_focal_plane_and_round_trips():
    """``resolve`` fills every None (a resolved config resolves to itself); ``to_dict`` /
    ``from_dict`` round-trip it; the forecast without a wind and a dict with a missing part are
    refused."""
    config = TrackedConfig.from_options(wind=(1.0, 0.0))
    for plane in ("none", "perfect", "vortex"):
        done = config.resolve(plane, dynamic=True)
        assert None not in (done.estimator.fit, done.estimator.dither, done.estimator.iterations,
                            done.estimator.twin_of, done.estimator.prior_weight, done.estimator.twin_frames,
                            done.control.gain,
                            done.supervisor.probe_steps)
        assert done.estimator.forecast and done.resolve(plane, dynamic=True) == done
        assert TrackedConfig.from_dict(done.to_dict()) == done
    with pytest.raises(ValueError, match="the forecast needs its wind"):
        TrackedConfig().resolve("none", dynamic=True)
    with pytest.raises(ValueError, match="a tracked config has the parts estimator, control and supervisor"):
        TrackedConfig.from_dict({"estimator": {}, "control": {}})


@pytest.mark.slow
def test_on_a_calibration_alone_behind_the_perfect_coronagraph():
    """``optics-feedback``: the model of the env's calibration, nothing learnt. Behind the perfect
    coronagraph it takes the negated fits as candidates and dithers every mode; after its probes
    the coronagraphic light falls below open loop's (2.8 % on this screen)."""
    env = gym.make("NCPA-DynamicPC-v0", max_episode_steps=40)
    controller = make_agent("optics-feedback", env, forecast=False)
    assert isinstance(controller, TrackedController) and len(controller.estimator._starts) == 4
    assert controller.estimator.dithered.sum() == 55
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
    """``optics-feedback`` on the METIS case (ELT pupil, vector vortex, photon and
    background noise): the model of the env's calibration behind the vortex, the dither on every
    mode and the diversity fit; after its probes the coronagraphic light is below a fifth of open
    loop's (about 1 % on this screen)."""
    env = gym.make("NCPA-DynamicVVC-v0", max_episode_steps=30)
    controller = make_agent("optics-feedback", env)
    est = controller.config.estimator
    assert controller.model.coronagraph == "vortex" and est.fit == "diversity" and est.forecast
    assert controller.estimator.dithered.sum() == 55 and est.iterations == 2
    assert np.median(_closed_loop_light(controller, env, 30)[15:]) < 0.2 * 0.01


@pytest.mark.slow
def test_the_forecast_defaults_behind_the_perfect_coronagraph():
    """``optics-feedback`` on dynamic PC (the forecast on) takes ``FORECAST_DEFAULTS`` (100 extra modes,
    dither 0.05, the twin of the last state; given keywords win) and closes the loop: after its probes the light is below
    0.5 % (open loop about 2.7 %)."""
    env = gym.make("NCPA-DynamicPC-v0", max_episode_steps=30)
    controller = make_agent("optics-feedback", env)
    est = controller.config.estimator
    assert controller.model.n_modal == 55 + 100 and est.dither == 0.05 and est.twin_of == "state"
    assert optics_feedback(env, dither=0.08, extra_modes=4).config.estimator.dither == 0.08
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
        "--grid", "relock_from=flat", "--grid", "twin_of=prior,state"]) == 0
    out = capsys.readouterr().out
    assert "'remove_tip_tilt': False, 'r0': 20" in out and "fast-and-furious" in out
    assert "| relock_from | twin_of | strehl mean (%) |" in out and "lost locks" in out
    rows = [line.split("|")[1:-1] for line in out.splitlines() if line.startswith("| flat |")]
    assert [r[1].strip() for r in rows] == ["prior", "state"]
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
        assert feedback_tuning.main(["--calibration", "--no-forecast", "--steps", "20", "--discard", "8", "--grid",
                                     "gain=1", "--grid", "dither=0", *extra]) == 0
        row = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| 1 ")][0]
        cells = row.split("|")[1:-1]
        means.append(float(cells[2]))
    assert float(cells[4]) < 1e-9 and float(cells[5]) < 1e-9
    assert means[1] > means[0]


@pytest.mark.slow
def test_defaults_follow_the_focal_plane():
    """``DEFAULTS``: SI gain 1.0, dither 0.06, 100 extra calibration modes, 6 full Gauss-Newton
    iterations without the forecast, the linearised fit's 3 with it (the default on a dynamic
    env); the perfect coronagraph gain 1.0, dither 0.08, 50, the diversity fit's one pass; the
    vortex 50 extra modes, dither 0.05 and the diversity fit's two passes; a static env under
    the diversity fit no dither unless given; a non-NCPA env is refused by name."""
    from po4ncpa_agent.tracked_config import DEFAULTS

    def est(env_id, **options):
        controller = optics_feedback(gym.make(env_id), **options)
        return controller, controller.config.estimator

    si, e_si = est("NCPA-DynamicSI-v0", forecast=False)
    pc, e_pc = est("NCPA-DynamicPC-v0", forecast=False)
    assert (si.config.control.gain, e_si.dither, si.model.n_extra) == (1.0, 0.06, 100) and si.state is None
    assert (pc.config.control.gain, e_pc.dither, pc.model.n_extra) == (1.0, 0.08, 50)
    assert DEFAULTS["none"]["gain"] == si.config.control.gain and DEFAULTS["perfect"]["dither"] == e_pc.dither
    assert (e_si.fit, e_si.iterations, e_pc.fit, e_pc.iterations) == ("gauss-newton", 6, "diversity", 1)
    _, forecast = est("NCPA-DynamicSI-v0")
    assert (forecast.forecast, forecast.fit, forecast.iterations) == (True, "linearised", 3)
    vvc, e_vvc = est("NCPA-DynamicVVC-v0")
    assert (vvc.config.control.gain, e_vvc.dither, vvc.model.n_extra) == (1.0, 0.05, 50)
    assert (e_vvc.fit, e_vvc.iterations) == ("diversity", 2)
    assert est("NCPA-StaticPC-v0", extra_modes=0)[1].dither == 0.0
    assert not est("NCPA-StaticPC-v0", extra_modes=0)[1].forecast
    assert est("NCPA-StaticPC-v0", extra_modes=0, dither=0.05)[1].dither == 0.05
    assert est("NCPA-StaticSI-v0", extra_modes=0)[1].dither == e_si.dither
    chosen, e_chosen = est("NCPA-DynamicSI-v0", extra_modes=7, gain=0.5)
    assert (chosen.config.control.gain, chosen.model.n_extra) == (0.5, 7)
    with pytest.raises(ValueError, match="ncpa_gym env"):
        optics_feedback(gym.make("CartPole-v1"))


def large_aberration_env(steps):
    """The r0 sweep's 20 m case: dynamic SI with tip/tilt kept, 1777 nm open-loop median RMS."""
    return gym.make("NCPA-DynamicSI-v0", remove_tip_tilt=False, r0=20.0, max_episode_steps=steps)


@pytest.mark.slow
def test_the_acquisition_commands_fast_and_furious_then_tracks():
    """``optics-feedback-acquired`` at r0 = 20 m: its first ``ACQUIRE_STEPS`` commands are those of
    a Fast & Furious fed the same frames, then it tracks from a zero state; over steps 25-45 of
    seed 0 its Strehl is far above open loop's (about 65 %) and above F&F alone's."""
    from baselines.fast_and_furious import FastAndFurious
    from po4ncpa_agent.tracked_config import ACQUIRE_STEPS

    env = large_aberration_env(45)
    hybrid = make_agent("optics-feedback-acquired", env)
    alone = FastAndFurious(env)
    sup = hybrid.config.supervisor
    assert sup.acquisition == "fast-and-furious" and sup.probe_steps == ACQUIRE_STEPS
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
    env = large_aberration_env(80)
    hybrid = optics_feedback_acquired(env, fit="gauss-newton", relock_from=relock_from)
    supervisor, estimator, probes = hybrid.supervisor, hybrid.estimator, hybrid.config.supervisor.probe_steps
    obs, _ = env.reset(seed=0)
    for _ in range(30):
        obs, _, _, _, _ = env.step(hybrid.predict(obs)[0])
    assert hybrid.state is not None and supervisor.track_from == probes
    estimator.state = estimator.state + 0.3 * torch.randn(hybrid.model.n_modal, generator=torch.Generator().manual_seed(0))
    dropped = None
    for step in range(30, 80):
        obs, _, _, _, info = env.step(hybrid.predict(obs)[0])
        if hybrid.state is None and dropped is None:
            dropped = step  # the DM after this step's command: flat, or as the tracker left it
            assert np.allclose(info["dm_coeffs"], 0.0, atol=1e-3) == (relock_from == "flat")
    assert dropped is not None
    assert supervisor.track_from == dropped + probes + (relock_from == "flat")
    assert hybrid.state is not None and info["strehl"] > 0.9
    if relock_from == "flat":  # an acquisition's reference is at most relock x the best so far
        assert supervisor._best_reference < np.inf
        estimator.state, supervisor._best_reference = None, 1e-6
        supervisor.check_lock(obs["images"][0], obs["prev_action"], estimator, hybrid._position)
        assert supervisor._reference == pytest.approx(hybrid.config.supervisor.relock * 1e-6)


@pytest.mark.slow
def test_the_twin_check_of_the_last_state_undoes_a_flipped_sign_at_once():
    """A tracked state flipped to its twin on purpose (even modes negated) at r0 = 20 m: the next
    frame's estimate has the even modes' sign back with ``twin_of="state"`` (cosine with the true
    residual's even modes > 0.5), not with the first design, whose twin candidate negates the
    prior: at gain 1 the prior's DM modes are about zero, and so is their twin. Both under the
    Gauss-Newton fit; the diversity fit's solve of the frames' difference undoes the flip under
    either check, within two frames (its later pass on the first one's curvature: from the twin
    prior the first frame's estimate is still about orthogonal, -0.05 on this seed)."""
    from benchmarks.research.feedback_tuning import StateTruth

    after = {}
    for estimator, twin_of in (("gauss-newton", "prior"), ("gauss-newton", "state"),
                               ("diversity", "prior"), ("diversity", "state")):
        env = large_aberration_env(40)
        ctl = optics_feedback_acquired(env, extra_modes=20, twin_of=twin_of, relock_from="flat",
                                       relock=1.4, fit=estimator)
        truth = StateTruth(ctl.model, env)
        twin = ctl.estimator.twin
        even = torch.diagonal(twin)[:55] < 0
        obs, _ = env.reset(seed=0)
        for step in range(35):
            action, _ = ctl.predict(obs)
            if step == 34:
                assert ctl.state is not None
                ctl.estimator.state = ctl.state @ twin.T
            obs, _, _, _, _ = env.step(action)
        cosines = []
        for _ in range(2):  # the states of the two frames after the flip
            action, _ = ctl.predict(obs)  # the state of the frame in obs, the one truth() reads
            estimate, true = ctl.state[:55][even].double(), truth()[:55][even]
            cosines.append(float(estimate @ true / (estimate.norm() * true.norm())))
            obs, _, _, _, _ = env.step(action)
        after[estimator, twin_of] = cosines
    assert after["gauss-newton", "state"][0] > 0.5 and after["gauss-newton", "prior"][0] < 0.0, after
    assert max(after["diversity", "state"]) > 0.5 and max(after["diversity", "prior"]) > 0.5, after


@pytest.mark.slow
def test_a_twin_relock_flips_the_state_first_then_hands_over():
    """``relock_twin`` at r0 = 20 m, a tracked state flipped to its twin on purpose under the
    first design's check (which cannot undo it, see above), so that the lock is lost ~35 frames
    later: that first loss flips the state back and keeps the DM and the tracking; as the drift
    has gone beyond a flip, the loss persists and, past the grace frames and within the window,
    F&F takes the loop from a flattened DM. Under the Gauss-Newton fit: the diversity fit undoes
    the flip at the next frame (above), so no lock is lost."""
    from po4ncpa_agent.supervisor import TWIN_RELOCK_GRACE, TWIN_RELOCK_WINDOW

    env = large_aberration_env(80)
    ctl = optics_feedback_acquired(env, extra_modes=20, relock_from="flat", relock=1.4,
                                   relock_twin=True, fit="gauss-newton")
    twin_matrix = ctl.estimator.twin
    obs, _ = env.reset(seed=0)
    flipped = handed_over = None
    for step in range(80):
        before = None if ctl.state is None else ctl.state.clone()
        action, _ = ctl.predict(obs)
        if step == 34:
            ctl.estimator.state = ctl.state @ twin_matrix.T
        if ctl.supervisor.twin_relocks and flipped is None:
            flipped = step
            assert ctl.state is not None and not ctl.supervisor.flatten
            # the twin of the last state was the one prior, no twin candidate: close to it
            twin = before @ twin_matrix.T
            assert (ctl.state - twin).norm() < 0.5 * (ctl.state - before).norm()
        if step > 34 and ctl.state is None and handed_over is None:
            handed_over = step
        obs, _, _, _, info = env.step(action)
    assert flipped is not None and handed_over is not None, (flipped, handed_over)
    assert flipped + TWIN_RELOCK_GRACE <= handed_over <= flipped + TWIN_RELOCK_WINDOW
    assert ctl.supervisor.twin_relocks == 1


@pytest.mark.slow
def test_the_acquisitions_bad_input_is_refused():
    from ncpa_gym.calibration import BenchCalibration
    from baselines.fast_and_furious import FastAndFurious

    env = large_aberration_env(20)
    model = optics_feedback(env, extra_modes=0).model
    with pytest.raises(ValueError, match="needs the env's calibration"):
        TrackedController(model, TrackedConfig.from_options(acquisition="fast-and-furious", forecast=False))
    with pytest.raises(ValueError, match="fast-and-furious works on standard imaging"):
        optics_feedback_acquired(gym.make("NCPA-DynamicPC-v0"))
    with pytest.raises(ValueError, match="take_over needs dm and last_change of shape"):
        FastAndFurious(BenchCalibration.from_env(env)).take_over(np.zeros(3), np.zeros(3))


def test_fewer_extra_modes_keep_the_policy_on_the_modes_kept(tmp_path):
    """``with_extra_modes``: the model renders a state of the kept modes as before, the policy
    commands as before for a state whose dropped modes are zero, the truncated controller acts
    in closed loop, and ``po4ncpa truncate`` writes it; a count beyond the model's is refused."""
    from po4ncpa_agent.cli import main as po4ncpa_main
    from po4ncpa_agent.control_law import LatentActor

    env = gym.make("NCPA-DynamicSI-v0", max_episode_steps=30)
    model = OpticsDynamics.from_env(env, extra_modes=20)
    actor = LatentActor(model.n_modal, model.n_commands, hidden=8)
    with torch.no_grad():
        for p in actor.parameters():
            p.normal_(0, 0.1, generator=torch.Generator().manual_seed(p.numel()))
    full = TrackedController.from_env(env, TrackedConfig.from_options(extra_modes=20), model=model, actor=actor)
    small = full.with_extra_modes(8)
    assert (small.model.n_modal, small.config.estimator.extra_modes) == (model.n_commands + 8, 8)
    g = torch.Generator().manual_seed(3)
    z = 0.05 * torch.randn(small.model.n_modal, generator=g)
    padded = torch.cat([z, torch.zeros(12)])
    position = 0.1 * torch.randn(model.n_commands, generator=g)
    with torch.no_grad():
        torch.testing.assert_close(small.model.render(z[None]), full.model.render(padded[None]))
        torch.testing.assert_close(small.actor(z, position), full.actor(padded, position))
    obs, _ = env.reset(seed=0)
    for _ in range(12):
        action, _ = small.predict(obs)
        obs, *_ = env.step(action)
    assert small.estimator.state is not None and small.estimator.state.shape == (model.n_commands + 8,)
    with pytest.raises(ValueError, match=r"extra_modes must be in \[0, 20\]"):
        full.with_extra_modes(21)
    full.save(tmp_path / "full.pt")
    assert po4ncpa_main(["truncate", str(tmp_path / "full.pt"), str(tmp_path / "small.pt"), "--extra-modes", "8"]) == 0
    loaded = TrackedController.load(tmp_path / "small.pt")
    assert loaded.config == small.config
    with pytest.raises(SystemExit, match="extra_modes must be in"):
        po4ncpa_main(["truncate", str(tmp_path / "full.pt"), str(tmp_path / "bad.pt"), "--extra-modes", "30"])
    with pytest.raises(SystemExit, match="NEW must differ from CHECKPOINT"):
        po4ncpa_main(["truncate", str(tmp_path / "full.pt"), str(tmp_path / "full.pt"), "--extra-modes", "8"])
    with pytest.raises(SystemExit, match="no such file"):
        po4ncpa_main(["truncate", str(tmp_path / "none.pt"), str(tmp_path / "x.pt"), "--extra-modes", "8"])
