"""ScaraFault-v0 through gymnasium.make: API conformance, determinism, copies, errors."""

import copy
import functools
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from scara_fault import (
    PAPER_SCENARIOS,
    AnalyticFTC,
    NoFTC,
    RandomPolicy,
    ScaraFaultEnv,
    ScaraFaultVectorEnv,
    decode_faults,
)
from scara_fault._core import ROLES
from scara_fault.layout import obs_fields, obs_names

SUPERVISOR_OBS = ROLES["supervisor"]["obs_dim"]
ISOLATOR_OBS = ROLES["isolator"]["obs_dim"]
CONTROLLER_OBS = ROLES["controller"]["obs_dim"]

make = functools.partial(gym.make, "ScaraFault-v0")
full = functools.partial(gym.make, "ScaraFault-v0", ground_truth=True)  # info: every key


def rollout(env, policy, seed, steps=200, options=None):
    obs, info = env.reset(seed=seed, options=options)
    out = [obs.copy()]
    rewards = []
    for _ in range(steps):
        a, _ = policy.predict(obs)
        obs, r, term, trunc, info = env.step(a)
        out.append(obs.copy())
        rewards.append(r)
        if term or trunc:
            break
    return np.array(out), np.array(rewards), info


@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
def test_check_env_passes_without_warnings(role, render_mode):
    env = gym.make("ScaraFault-v0", role=role, render_mode=render_mode)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    env.close()
    env.close()


def test_spaces_and_step_types(role):
    env = full(role=role)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    dims = {"supervisor": SUPERVISOR_OBS, "isolator": ISOLATOR_OBS, "controller": CONTROLLER_OBS}
    assert obs.dtype == np.float64 and obs.shape == (dims[role],)
    names = obs_names(role)
    assert len(names) == dims[role] == len(set(names))
    for f in obs_fields(role):  # the layout's fields tile the observation
        assert obs[f.slice].shape == (f.stop - f.start,)
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert isinstance(r, float) and isinstance(term, bool) and isinstance(trunc, bool)
    terms = info["reward_tracking"] + info["reward_false_alarm"] + info["reward_delay"] + info["reward_control"]
    assert r == pytest.approx(terms)
    for key in ("true_fault_torque", "estimated_fault_torque", "fault_active", "alarm_time", "engage_time", "faults"):
        assert key in info


def test_truncation_at_max_episode_steps():
    env = make(max_episode_steps=30)
    env.reset(seed=0)
    flags = [env.step(0)[2:4] for _ in range(30)]
    assert flags[-1] == (False, True) and all(f == (False, False) for f in flags[:-1])


def test_same_seed_bit_identical_different_seed_different(role):
    pol_env = make(role=role)
    policy = RandomPolicy(pol_env, seed=1) if role == "controller" else AnalyticFTC(pol_env)
    a_obs, a_r, _ = rollout(make(role=role), policy, seed=42)
    policy = RandomPolicy(pol_env, seed=1) if role == "controller" else AnalyticFTC(pol_env)
    b_obs, b_r, _ = rollout(make(role=role), policy, seed=42)
    np.testing.assert_array_equal(a_obs, b_obs)
    np.testing.assert_array_equal(a_r, b_r)
    policy = RandomPolicy(pol_env, seed=1) if role == "controller" else AnalyticFTC(pol_env)
    c_obs, _, _ = rollout(make(role=role), policy, seed=43)
    assert not np.array_equal(a_obs[0], c_obs[0])


def test_unseeded_reset_continues_the_stream():
    env = make()
    first, _ = env.reset(seed=5)
    second, _ = env.reset()
    assert not np.array_equal(first, second)
    again = make()
    again.reset(seed=5)
    np.testing.assert_array_equal(again.reset()[0], second)


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_copy_mid_episode_continues_bit_identically(role, how):
    env = full(role=role, preset="randomized")
    obs, _ = env.reset(seed=7, options={"healthy": False})
    acts = {
        "supervisor": lambda i: int(i > 60),
        "isolator": lambda i: np.array([i > 60, 0, i > 90], dtype=np.int8),
        "controller": lambda i: np.full(3, 0.05 * np.sin(i), np.float32),
    }
    act = acts[role]
    for i in range(80):
        obs, *_ = env.step(act(i))
    twin = pickle.loads(pickle.dumps(env)) if how == "pickle" else copy.deepcopy(env)
    for i in range(80, 200):
        a = env.step(act(i))
        b = twin.step(act(i))
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1] == b[1] and a[2:4] == b[2:4]
        np.testing.assert_array_equal(a[4]["true_fault_torque"], b[4]["true_fault_torque"])


def test_options_force_faults_and_healthy():
    env = full(preset="randomized")
    _, info = env.reset(seed=1, options={"faults": PAPER_SCENARIOS["combined"]})
    assert [f["kind"] for f in decode_faults(info["faults"])] == ["actuator_gain", "viscous", "coulomb"]
    assert info["fault_onset"] == 1.0
    _, info = env.reset(seed=1, options={"healthy": True})
    assert info["healthy"] and decode_faults(info["faults"]) == []
    _, info = env.reset(seed=1, options={"faults": []})
    assert info["healthy"]
    for seed in range(5):
        _, info = env.reset(seed=seed, options={"healthy": False})
        assert not info["healthy"]
    fault = {"kind": "sensor_drift", "joint": 2, "magnitude": 0.05, "onset": 0.2, "profile": "incipient", "kappa": 3}
    _, info = env.reset(seed=2, options={"faults": [fault]})
    assert decode_faults(info["faults"])[0]["profile"] == "incipient"


def test_false_alarm_is_charged_once_and_delay_accrues():
    env = full(preset="paper")
    env.reset(seed=0, options={"healthy": True})
    _, r, *_, info = env.step(1)
    assert info["false_alarm"] and info["reward_false_alarm"] == -100.0
    _, r, *_, info = env.step(1)
    assert info["reward_false_alarm"] == 0.0
    env.reset(seed=0, options={"faults": PAPER_SCENARIOS["viscous"]})
    delays = [env.step(0)[4]["reward_delay"] for _ in range(120)]
    assert delays[0] == 0.0 and delays[-1] == pytest.approx(-0.1)


def test_render_rgb_array_shows_fault_state():
    env = make(render_mode="rgb_array", preset="paper")
    env.reset(seed=0, options={"faults": PAPER_SCENARIOS["viscous"]})
    before = env.render()
    assert before.shape == (480, 640, 3) and before.dtype == np.uint8
    policy = NoFTC(env)
    obs = None
    for _ in range(110):
        obs, *_ = env.step(policy.predict(obs)[0] if obs is not None else 0)
    after = env.render()
    assert not np.array_equal(before, after)
    assert (after[:, :, 0] > 200).sum() > (before[:, :, 0] > 200).sum() * 0.5


def test_divergence_terminates_with_reason_and_finite_obs():
    env = full(dt=0.01, kp=1e5, kd=1e4, tau_max=1e9, initial_offset=0.1, observer_gamma=20.0, preset="paper")
    env.reset(seed=0, options={"healthy": True})
    for _ in range(100):
        obs, r, term, trunc, info = env.step(0)
        assert np.all(np.isfinite(obs)) and np.isfinite(r)
        if term:
            break
    assert term and info["diverged"]


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"dt": 0.0}, ValueError, "dt"),
        ({"dt": 0.5}, ValueError, "dt"),
        ({"m1": -1.0}, ValueError, "m1"),
        ({"m3": 0.0}, ValueError, "m3"),
        ({"preset": "nope"}, ValueError, "preset"),
        ({"role": "pilot"}, ValueError, "role"),
        ({"kp": -1.0}, ValueError, r"kp\[0\]"),
        ({"kd": [20.0, -1.0, 20.0]}, ValueError, r"kd\[1\]"),
        ({"gain_l": -2.0}, ValueError, "gain_l"),
        ({"observer_gamma": 0.0}, ValueError, "observer_gamma"),
        ({"frame_skip": 0}, ValueError, "frame_skip"),
        ({"fault_kinds": ["gremlins"]}, ValueError, "fault kind"),
        ({"healthy_prob": 1.5}, ValueError, "healthy_prob"),
        ({"threshold": "magic"}, ValueError, "threshold"),
        ({"dt": "fast"}, TypeError, "dt"),
        ({"frame_skip": 2.5}, TypeError, "frame_skip"),
        ({"kp": [1.0, 2.0]}, ValueError, "kp"),
        ({"no_such_option": 1}, TypeError, "no_such_option"),
    ],
)
def test_bad_constructor_arguments(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        gym.make("ScaraFault-v0", **kwargs)


@pytest.mark.parametrize(
    ("action", "exc", "match"),
    [
        (2, ValueError, "0 or 1"),
        (-1, ValueError, "0 or 1"),
        ("go", TypeError, "int"),
        (np.zeros(2, dtype=np.int64), TypeError, "shape"),
        # As Discrete(2).contains: floats, NumPy bools and 1-element arrays are not in it.
        (np.float32(1.0), TypeError, "dtype float32"),
        (1.0, TypeError, "got float"),
        (np.bool_(True), TypeError, "dtype bool"),
        (np.array([1]), TypeError, "shape"),
    ],
)
def test_bad_supervisor_actions(action, exc, match):
    assert not gym.spaces.Discrete(2).contains(action)
    env = make().unwrapped
    env.reset(seed=0)
    with pytest.raises(exc, match=match):
        env.step(action)


@pytest.mark.parametrize("action", [0, 1, True, np.int64(1), np.uint8(0), np.array(1), np.int32(1)])
def test_every_action_discrete_contains_is_accepted(action):
    assert gym.spaces.Discrete(2).contains(action)
    env = make().unwrapped
    env.reset(seed=0)
    env.step(action)


@pytest.mark.parametrize(
    ("action", "exc", "match"),
    [
        (np.array([0, 2, 0]), ValueError, "0 or 1"),
        (np.array([1, 0]), ValueError, r"shape \(3,\)"),
        (np.array([0.5, 0.0, 0.0]), ValueError, "0 or 1"),
        (np.array(["a", "b", "c"]), TypeError, "0/1"),
        ("abc", TypeError, "0/1"),
    ],
)
def test_bad_isolator_actions(action, exc, match):
    env = make(role="isolator").unwrapped
    env.reset(seed=0)
    with pytest.raises(exc, match=match):
        env.step(action)


def test_isolator_accepts_what_its_space_contains():
    # SB3, RLlib and PufferLib hand MultiBinary spaces float arrays.
    env = make(role="isolator").unwrapped
    env.reset(seed=0)
    for action in (np.float32([1, 0, 1]), np.int8([0, 1, 0]), np.array([True, False, False]), [1, 0, 0]):
        assert env.action_space.contains(np.asarray(action).astype(env.action_space.dtype))
        env.step(action)


def test_unknown_keyword_reads_like_cpython():
    # TorchRL drops frameskip and retries only on CPython's own wording.
    with pytest.raises(TypeError, match="unexpected keyword argument 'frameskip'"):
        make(frameskip=1)


@pytest.mark.parametrize(
    ("action", "exc", "match"),
    [
        (np.array([np.nan, 0, 0]), ValueError, "finite"),
        (np.zeros(4), ValueError, r"shape \(3,\)"),
        (np.array([0.0, np.inf, 0.0]), ValueError, r"finite \(clipped to \[-1, 1\]\)"),
        ("abc", TypeError, "3 floats"),
        (None, TypeError, "3 floats"),
    ],
)
def test_bad_controller_actions(action, exc, match):
    env = make(role="controller").unwrapped
    env.reset(seed=0)
    with pytest.raises(exc, match=match):
        env.step(action)


def test_controller_actions_outside_the_box_are_clipped_like_mujoco_controls():
    # A Gaussian policy's unclipped sample acts as its clipped value, in both envs.
    a, b = make(role="controller"), make(role="controller")
    a.reset(seed=4)
    b.reset(seed=4)
    venv = ScaraFaultVectorEnv(num_envs=1, role="controller")
    venv.reset(seed=4)
    for raw in ([1.7, -3.0, 0.2], [-1.335, 0.4, 25.0]):
        oa = a.step(np.array(raw))[0]
        ob = b.step(np.clip(raw, -1, 1))[0]
        ov = venv.step(np.array([raw]))[0][0]
        assert np.array_equal(oa, ob) and np.array_equal(oa, ov)


@pytest.mark.parametrize(
    ("options", "exc", "match"),
    [
        ({"fautls": []}, ValueError, "fautls"),
        ({"faults": [{"kind": "gremlins", "joint": 0}]}, ValueError, "fault kind"),
        ({"faults": [{"kind": "viscous", "joint": 5}]}, ValueError, "joint"),
        ({"faults": [{"kind": "viscous", "joint": 0, "magnitude": float("nan")}]}, ValueError, "magnitude"),
        ({"faults": [{"kind": "actuator_gain", "joint": 0, "magnitude": 2.0}]}, ValueError, "magnitude"),
        ({"faults": [{"kind": "viscous", "joint": 0, "onset": -1.0}]}, ValueError, "onset"),
        ({"faults": [{"kind": "viscous", "joint": 0, "colour": "red"}]}, ValueError, "colour"),
        ({"faults": [{"kind": "viscous", "joint": 0, "profile": "sometimes"}]}, ValueError, "profile"),
        ({"faults": [{"kind": "viscous", "joint": 0}] * 5}, ValueError, "at most 4"),
        ({"faults": "viscous"}, TypeError, "list"),
        ({"healthy": "yes"}, TypeError, "healthy"),
        ({"healthy": True, "faults": [{"kind": "viscous", "joint": 0}]}, ValueError, "contradicts"),
    ],
)
def test_bad_reset_options(options, exc, match):
    env = make()
    with pytest.raises(exc, match=match):
        env.reset(seed=0, options=options)
    # The env stays usable.
    obs, _ = env.reset(seed=0)
    assert np.all(np.isfinite(obs))


def test_bad_seed_and_render_mode():
    env = make().unwrapped
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=-3)
    with pytest.raises(TypeError, match="seed"):
        env.reset(seed=1.5)
    with pytest.raises(ValueError, match="render_mode"):
        ScaraFaultEnv(render_mode="ansi")


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"role": "isolator", "m1": 1e307, "l1": 10.0}, "m1"),
        ({"l2": 1e3}, "l2"),
        ({"g": 1e300}, "g"),
        # Below the accepted range these gave inf or NaN in the kernel's arithmetic.
        ({"m3": 5e-324}, "m3"),
        ({"m3": 1e-300, "role": "controller"}, "m3"),
        ({"m1": 1e-300, "m2": 1e-300}, "m1"),
        ({"noise_q": 1e200}, "noise_q"),
        ({"friction_viscous": 1e308}, "friction_viscous"),
        ({"initial_offset": 1e308}, "initial_offset"),
        ({"kinematic_gain": 1e-11}, "kinematic_gain"),
        ({"torque_filter": 1e-11}, "torque_filter"),
        ({"magnitude_scale": (0.0, 1.7e308)}, r"magnitude_scale\[1\]"),
        ({"kp": 1e300}, r"kp\[0\]"),
    ],
)
def test_unphysical_plants_are_refused_by_name(kwargs, name):
    with pytest.raises(ValueError, match=rf"^{name} = .* is out of range"):
        make(**kwargs)


# The edges of the accepted ranges.
ABSURD_PLANTS = [
    {"role": "isolator", "m1": 9e5, "l1": 95.0, "l2": 95.0},
    # A light or heavily loaded third link, or strong gravity, needs a stiff q3 (the
    # env refuses gains whose gravity sag reaches the end stops).
    {"m3": 2e-3, "kp": (100.0, 100.0, 1e4)},
    {"m3": 2e-3, "role": "controller", "kp": (100.0, 100.0, 1e4)},
    {"m1": 2e-3, "m2": 2e-3},
    {"mass_mismatch": 0.5, "length_mismatch": 0.5, "payload": (0.0, 9.9e5), "g": 0.0},
    {"noise_q": 1.0},
    {"g": 100.0, "kp": (100.0, 100.0, 600.0)},
    {"friction_viscous": 1e3},
    {"initial_offset": 1.0, "kinematic_gain": 0.01, "torque_filter": 0.01},
    {"kp": 1e6, "kd": 1e6, "tau_max": 1e9},
]


@pytest.mark.parametrize("kwargs", ABSURD_PLANTS)
def test_absurd_plants_never_give_a_nan_observation(kwargs):
    # The uncertainty bounds overflow for such plants; they are capped, never NaN.
    env = make(**kwargs)
    obs, _ = env.reset(seed=0)
    assert np.all(np.isfinite(obs))
    for _ in range(60):
        obs, reward, terminated, _, _ = env.step(env.action_space.sample())
        assert np.all(np.isfinite(obs)) and np.isfinite(reward)
        if terminated:
            break


@pytest.mark.parametrize("kwargs", ABSURD_PLANTS)
def test_absurd_plants_never_give_a_nan_observation_in_the_vector_env(kwargs):
    # The vector env steps groups of four sub-envs in SIMD lanes, their capped bounds
    # included: finite observations there too, and sub-env 5 is the single env with
    # seed 5 bit for bit until its episode ends.
    n, seed = 8, 0
    venv = gym.make_vec("ScaraFault-v0", num_envs=n, vector_kwargs={}, **kwargs)
    single = make(**kwargs)
    obs, _ = venv.reset(seed=seed)
    one, _ = single.reset(seed=seed + 5)
    venv.action_space.seed(1)
    same = True
    for _ in range(60):
        a = venv.action_space.sample()
        obs, reward, terminated, truncated, _ = venv.step(a)
        assert np.all(np.isfinite(obs)) and np.all(np.isfinite(reward))
        if same:
            one, r1, t1, tr1, _ = single.step(a[5])
            assert np.array_equal(obs[5], one) and reward[5] == r1
            same = not (t1 or tr1)
    venv.close()


def test_the_default_info_is_the_reward_terms_and_ground_truth_gives_every_key(role):
    """The default info holds the five reward terms (a cheap step, as the vector env's
    default); ``ground_truth=True`` every key, and ``ground_truth()`` the same on demand.
    Observations, rewards and the reward terms do not depend on it."""
    slim, rich = make(role=role), full(role=role)
    (o1, i1), (o2, i2) = slim.reset(seed=4), rich.reset(seed=4)
    terms = {"reward_tracking", "reward_false_alarm", "reward_delay", "reward_control", "reward_score"}
    assert set(i1) == terms and terms < set(i2) and np.array_equal(o1, o2)
    slim.action_space.seed(0)
    for _ in range(60):
        a = slim.action_space.sample()
        s1, s2 = slim.step(a), rich.step(a)
        assert np.array_equal(s1[0], s2[0]) and s1[1:4] == s2[1:4] and set(s1[4]) == terms
        assert all(s1[4][k] == s2[4][k] for k in terms)
        truth = slim.unwrapped.ground_truth()
        assert set(truth) == set(s2[4]) and all(np.array_equal(truth[k], s2[4][k]) for k in truth)
    with pytest.raises(TypeError, match="ground_truth must be a bool"):
        make(ground_truth="yes")


def test_info_holds_numpy_values_that_stack(role):
    # NumPy scalars and fixed-shape arrays only (TorchRL, tree utilities and vector
    # wrappers stack them), the fault list included (decode_faults reads it).
    env = full(role=role)
    _, first = env.reset(seed=2)
    infos = [first] + [env.step(env.action_space.sample())[4] for _ in range(3)]
    for k, v in first.items():
        assert isinstance(v, (np.generic, np.ndarray)), (k, type(v))
        stacked = np.stack([np.asarray(i[k]) for i in infos])
        assert stacked.shape == (4, *np.shape(v)) and stacked.dtype != object, k
    assert np.isinf(first["engage_time"]) and np.isinf(first["alarm_time"]) and first["isolated_joint"] == -1


def test_human_rendering_and_frame_size(monkeypatch):
    pytest.importorskip("matplotlib")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    env = gym.make("ScaraFault-v0", render_mode="human", width=320, height=240)
    env.reset(seed=0)
    for _ in range(3):
        env.step(0)
    assert env.render() is None and env.unwrapped._viewer is not None
    env.close()
    frame = ScaraFaultEnv(render_mode="rgb_array", width=200, height=100)
    frame.reset(seed=0)
    assert frame.render().shape == (100, 200, 3)
    with pytest.raises(ValueError, match=r"width = 8 is out of range: must be an integer in \[16, 4096\]"):
        ScaraFaultEnv(width=8)


def test_the_multidiscrete_isolator_is_the_isolator_bit_for_bit():
    # RLlib, skrl and Tianshou refuse MultiBinary: the MD id acts in MultiDiscrete([2, 2, 2]).
    md, mb = gym.make("ScaraFaultIsolatorMD-v0"), gym.make("ScaraFaultIsolator-v0")
    assert md.action_space == gym.spaces.MultiDiscrete([2, 2, 2])
    check_env(md.unwrapped)
    md.action_space.seed(3)
    a, b = md.reset(seed=9)[0], mb.reset(seed=9)[0]
    for _ in range(80):
        act = md.action_space.sample()
        assert md.action_space.contains(act) and mb.action_space.contains(act.astype(np.int8))
        (a, ra, *_), (b, rb, *_) = md.step(act), mb.step(act.astype(np.int8))
        assert np.array_equal(a, b) and ra == rb
    venv = gym.make_vec("ScaraFaultIsolatorMD-v0", num_envs=4)
    venv.reset(seed=0)
    venv.action_space.seed(0)
    for _ in range(5):
        venv.step(venv.action_space.sample())
    with pytest.raises(ValueError, match="isolator_action = 'multi_discrete' applies to role='isolator' only"):
        make(isolator_action="multi_discrete")
    with pytest.raises(ValueError, match="isolator_action = 'bits'"):
        make(role="isolator", isolator_action="bits")


def test_the_joint_set_isolator_is_the_isolator_on_its_mask():
    """isolator_action="joint_set": Discrete(8), action k acting as JOINT_SETS[k] does on
    the MultiBinary isolator (observations, rewards, infos bit for bit), single and
    vector env; a bad action names itself and the range."""
    from scara_fault import ScaraFaultVectorEnv
    from scara_fault.env import JOINT_SETS

    assert JOINT_SETS.tolist()[:4] == [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]] and JOINT_SETS[7].all()
    js = gym.make("ScaraFault-v0", role="isolator", isolator_action="joint_set")
    mb = gym.make("ScaraFaultIsolator-v0")
    assert js.action_space == gym.spaces.Discrete(8)
    check_env(js.unwrapped)
    js.action_space.seed(4)
    js.reset(seed=12, options={"healthy": False})
    mb.reset(seed=12, options={"healthy": False})
    for t in range(120):
        k = 0 if t < 60 else int(js.action_space.sample())
        (a, ra, ta, _, ia), (b, rb, tb, _, ib) = js.step(k), mb.step(JOINT_SETS[k])
        assert np.array_equal(a, b) and ra == rb and ta == tb
        assert all(np.array_equal(ia[key], ib[key]) for key in ia)
    for bad, err in ((8, ValueError), (-1, ValueError), (1.0, TypeError), (np.array([[1]]), TypeError)):
        with pytest.raises(err, match="action"):
            js.step(bad)
    v = ScaraFaultVectorEnv(3, role="isolator", isolator_action="joint_set")
    w = ScaraFaultVectorEnv(3, role="isolator")
    v.reset(seed=5)
    w.reset(seed=5)
    for t in range(40):
        ks = np.array([t % 8, 0, 7])
        (a, ra, *_), (b, rb, *_) = v.step(ks), w.step(JOINT_SETS[ks])
        assert np.array_equal(a, b) and np.array_equal(ra, rb)
    with pytest.raises(ValueError, match=r"actions = 9 is out of range"):
        v.step(np.array([0, 9, 0]))
    with pytest.raises(ValueError, match="isolator_action = 'joint_set' applies to role='isolator' only"):
        make(isolator_action="joint_set")
