"""The native vector env: make_vec, equivalence with the single env, autoreset, errors."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from scara_fault import ScaraFaultEnv, ScaraFaultVectorEnv
from scara_fault._core import ROLES

SUPERVISOR_OBS = ROLES["supervisor"]["obs_dim"]


def actions_for(role, n, t):
    if role == "supervisor":
        return ((np.arange(n) + t) % 29 == 0).astype(np.int64) | (t > 30)
    return np.stack([0.2 * np.sin(np.arange(n) + t), np.full(n, -0.1), np.full(n, 0.05)], axis=1)


def single_trace(role, seed, i, steps, max_steps, mode, **kw):
    env = gym.make("ScaraFault-v0", role=role, max_episode_steps=max_steps, **kw)
    obs, _ = env.reset(seed=seed + i)
    out, pending = [], False
    for t in range(steps):
        if pending and mode == AutoresetMode.NEXT_STEP:
            obs, _ = env.reset()
            r, done, pending = 0.0, False, False
        else:
            a = actions_for(role, 1 if role == "controller" else 100, t)
            a = a[i] if role == "supervisor" else np.asarray([0.2 * np.sin(i + t), -0.1, 0.05], dtype=np.float64)
            obs, r, term, trunc, _ = env.step(a)
            done = term or trunc
            if done and mode == AutoresetMode.SAME_STEP:
                obs, _ = env.reset()
            elif done:
                pending = True
        out.append((obs.copy(), r, done))
    return out


@pytest.mark.parametrize("role", ["supervisor", "controller"])
@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_sub_env_i_equals_single_env_with_seed_plus_i(role, mode):
    n, steps, max_steps, seed = 6, 45, 20, 1234
    singles = [single_trace(role, seed, i, steps, max_steps, mode) for i in range(n)]
    for threads in (1, 2):
        venv = gym.make_vec(
            "ScaraFault-v0",
            num_envs=n,
            role=role,
            max_episode_steps=max_steps,
            vector_kwargs={},
            autoreset_mode=mode,
            num_threads=threads,
        )
        assert isinstance(venv, ScaraFaultVectorEnv) and venv.metadata["autoreset_mode"] == mode
        obs, _ = venv.reset(seed=seed)
        for t in range(steps):
            a = actions_for(role, n, t) if role == "controller" else actions_for(role, 100, t)[:n]
            obs, r, term, trunc, info = venv.step(a)
            for i in range(n):
                s_obs, s_r, s_done = singles[i][t]
                np.testing.assert_array_equal(obs[i], s_obs, err_msg=f"threads={threads} t={t} env {i}")
                assert r[i] == s_r and bool(term[i] or trunc[i]) == s_done
        venv.close()


def test_make_vec_spaces_info_masks_and_truncation():
    venv = gym.make_vec("ScaraFault-v0", num_envs=8, max_episode_steps=5)
    assert venv.num_envs == 8
    assert venv.single_observation_space.shape == (SUPERVISOR_OBS,) and venv.observation_space.shape == (
        8,
        SUPERVISOR_OBS,
    )
    assert venv.action_space.shape == (8,)
    obs, info = venv.reset(seed=0)
    assert venv.observation_space.contains(obs)
    for _ in range(5):
        obs, r, term, trunc, info = venv.step(np.zeros(8, dtype=np.int64))
    assert trunc.all() and not term.any()
    assert set(info) >= {"reward_tracking", "_reward_tracking", "reward_delay", "_reward_delay"}
    np.testing.assert_allclose(
        r, info["reward_tracking"] + info["reward_false_alarm"] + info["reward_delay"] + info["reward_control"]
    )
    obs, r, term, trunc, info = venv.step(np.zeros(8, dtype=np.int64))  # NEXT_STEP autoreset
    assert not info["_reward_tracking"].any() and (r == 0).all() and not (term | trunc).any()


def test_same_step_final_obs_and_disabled_reset_mask():
    venv = ScaraFaultVectorEnv(num_envs=3, max_episode_steps=4, autoreset_mode="same_step")
    venv.reset(seed=3)
    for _ in range(4):
        obs, r, term, trunc, info = venv.step(np.zeros(3, dtype=np.int64))
    assert trunc.all() and info["_final_obs"].all()
    assert info["final_obs"][0].shape == (SUPERVISOR_OBS,) and not np.array_equal(info["final_obs"][0], obs[0])
    venv = ScaraFaultVectorEnv(num_envs=3, max_episode_steps=4, autoreset_mode=AutoresetMode.DISABLED)
    venv.reset(seed=3)
    for _ in range(4):
        obs, *_ = venv.step(np.zeros(3, dtype=np.int64))
    before = obs.copy()
    obs, _ = venv.reset(seed=9, options={"reset_mask": np.array([False, True, False])})
    np.testing.assert_array_equal(obs[0], before[0])
    assert not np.array_equal(obs[1], before[1])


def test_ground_truth_in_info_and_on_demand():
    faults = [{"kind": "viscous", "joint": 0, "magnitude": 4.0, "onset": 0.05}]
    venv = ScaraFaultVectorEnv(num_envs=4, preset="paper", ground_truth=True)
    _, info = venv.reset(seed=0, options={"faults": faults})
    assert not info["fault_active"].any() and np.all(info["fault_onset"] == 0.05)
    for _ in range(10):
        _, _, _, _, info = venv.step(np.ones(4, dtype=np.int64))
    assert info["fault_active"].all() and info["engaged"].all() and info["_true_fault_torque"].all()
    assert info["true_fault_torque"].shape == (4, 3) and np.all(np.abs(info["true_fault_torque"][:, 0]) > 0)
    plain = ScaraFaultVectorEnv(num_envs=4, preset="paper")
    plain.reset(seed=0, options={"faults": faults})
    _, _, _, _, info = plain.step(np.zeros(4, dtype=np.int64))
    assert "fault_active" not in info
    gt = plain.ground_truth()
    assert np.all(np.isinf(gt["alarm_time"])) or np.all(gt["alarm_time"] >= 0.05)


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"num_envs": 0}, ValueError, "num_envs"),
        ({"num_envs": 2.5}, TypeError, "num_envs"),
        ({"num_envs": 2, "num_threads": 0}, ValueError, "num_threads"),
        ({"num_envs": 2, "max_episode_steps": 0}, ValueError, "max_episode_steps"),
        ({"num_envs": 2, "autoreset_mode": "sometimes"}, ValueError, "autoreset_mode"),
        ({"num_envs": 2, "m2": -1.0}, ValueError, "m2"),
        ({"num_envs": 2, "render_mode": "rgb_array"}, ValueError, "render"),
    ],
)
def test_bad_vector_constructor_arguments(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        ScaraFaultVectorEnv(**kwargs)


def test_bad_vector_actions_seeds_and_masks():
    venv = ScaraFaultVectorEnv(num_envs=3)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        venv.step(np.zeros(4, dtype=np.int64))
    with pytest.raises(TypeError, match="each an integer 0 or 1"):
        venv.step(np.zeros(3))
    with pytest.raises(ValueError, match=r"actions\[1\]"):
        venv.step(np.array([0, 5, 0]))
    with pytest.raises(ValueError, match="seed has 2 entries"):
        venv.reset(seed=[1, 2])
    with pytest.raises(ValueError, match="reset_mask"):
        venv.reset(options={"reset_mask": np.array([True, False])})
    with pytest.raises(ValueError, match="seed"):
        venv.reset(seed=-1)
    cont = ScaraFaultVectorEnv(num_envs=2, role="controller")
    cont.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions\[0, 2\]"):
        cont.step(np.array([[0.0, 0.0, np.nan], [0.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match=r"actions\[1, 0\]"):
        cont.step(np.array([[0.0, 0.0, 0.0], [-np.inf, 0.0, 0.0]]))
    with pytest.raises(ValueError, match=r"shape \(2, 3\)"):
        cont.step(np.zeros((2, 2)))
    iso = ScaraFaultVectorEnv(num_envs=2, role="isolator")
    iso.reset(seed=0)
    iso.step(np.float32([[1, 0, 0], [0, 0, 1]]))  # what MultiBinary(3) contains
    with pytest.raises(ValueError, match="0 or 1"):
        iso.step(np.float32([[0.5, 0, 0], [0, 0, 1]]))
    assert iso.autoreset_mode == iso.metadata["autoreset_mode"]
    # Still usable after every error.
    obs, *_ = cont.step(np.zeros((2, 3), dtype=np.float32))
    assert np.all(np.isfinite(obs))


@pytest.mark.parametrize("threads", [1, 2])
def test_worker_panic_becomes_an_exception_and_reset_recovers(threads):
    venv = ScaraFaultVectorEnv(num_envs=64, num_threads=threads)
    venv.reset(seed=0)
    venv._core._debug_panic_next_step(63)
    with pytest.raises(RuntimeError, match="internal error in the scara-fault kernel .* must be reset"):
        venv.step(np.zeros(64, dtype=np.int64))
    with pytest.raises(RuntimeError, match="must be reset"):
        venv.step(np.zeros(64, dtype=np.int64))
    venv.reset(seed=0)
    obs, *_ = venv.step(np.zeros(64, dtype=np.int64))
    assert np.all(np.isfinite(obs))


def test_info_vocabulary_is_the_single_envs():
    # Every ground-truth key of the vector env is a key of the single env's info with the
    # same meaning, dtype and value (same seed, same actions); "never" is +inf in both.
    faults = [{"kind": "viscous", "joint": 1, "magnitude": 3.0, "onset": 0.3}]
    venv = ScaraFaultVectorEnv(num_envs=2, role="isolator", preset="paper", ground_truth=True)
    _, vinfo = venv.reset(seed=[4, 4], options={"faults_per_env": [faults, []]})
    singles = [ScaraFaultEnv(ground_truth=True, role="isolator", preset="paper") for _ in range(2)]
    sinfos = [e.reset(seed=4, options={"faults": f})[1] for e, f in zip(singles, (faults, []), strict=True)]
    for _ in range(60):
        a = np.array([[0, 1, 0], [0, 0, 0]])
        _, _, _, _, vinfo = venv.step(a)
        sinfos = [e.step(a[i])[4] for i, e in enumerate(singles)]
    shared = [k for k in vinfo if not k.startswith("_")]
    assert len(shared) >= 20
    for k in shared:
        for i in range(2):
            s, v = sinfos[i][k], vinfo[k][i]
            assert np.asarray(s).dtype == np.asarray(v).dtype, k
            np.testing.assert_array_equal(np.asarray(s), np.asarray(v), err_msg=k)
    assert np.isinf(sinfos[1]["fault_onset"]) and np.isinf(vinfo["fault_onset"][1])
    venv.close()


def test_history_stacks_the_last_observations_like_the_single_env():
    """history=k: the newest observation first; a sub-env matches the single env with the
    same seed across an autoreset, and its history restarts with the new episode."""
    k, n, steps = 3, 2, 40
    venv = ScaraFaultVectorEnv(num_envs=n, history=k, max_episode_steps=15)
    envs = [gym.make("ScaraFault-v0", history=k, max_episode_steps=15) for _ in range(n)]
    vobs, _ = venv.reset(seed=7)
    d = vobs.shape[1] // k
    obs = [e.reset(seed=7 + i)[0] for i, e in enumerate(envs)]
    for i in range(n):
        np.testing.assert_array_equal(vobs[i], obs[i])
    pending = [False] * n
    for t in range(steps):
        a = int(t > 8)
        vobs, _, vterm, vtrunc, _ = venv.step(np.full(n, a))
        for i, e in enumerate(envs):
            if pending[i]:  # NEXT_STEP: the vector env resets now; the single env too, unseeded
                o, _ = e.reset()
                pending[i] = False
                np.testing.assert_array_equal(vobs[i, d:], np.tile(vobs[i, :d], k - 1))
            else:
                prev = obs[i]
                o, _, te, tr, _ = e.step(a)
                pending[i] = te or tr
                np.testing.assert_array_equal(o[d:], prev[: (k - 1) * d])
            obs[i] = o
            assert vobs[i, :d].tolist() == o[:d].tolist()


def test_gymnasiums_call_and_get_attr_read_what_the_sub_envs_share():
    venv = ScaraFaultVectorEnv(num_envs=3, role="isolator")
    venv.reset(seed=0)
    assert venv.call("render") == (None, None, None)  # skrl renders through call
    assert venv.get_attr("action_space") == (venv.single_action_space,) * 3
    assert venv.call("role") == ("isolator",) * 3
    with pytest.raises(AttributeError, match="sub-envs are native"):
        venv.get_attr("np_random")
    with pytest.raises(AttributeError, match="configure"):
        venv.set_attr("kp", [1.0, 2.0, 3.0])


@pytest.mark.parametrize("mode", ["next_step", "same_step", "disabled"])
@pytest.mark.parametrize("history", [1, 3])
@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_a_pickled_vector_env_continues_bit_for_bit(mode, history, how):
    """Pickle (and deepcopy) mid-run: the copy steps, resets and reports exactly as the
    original, across episode ends (pending autoresets), per-sub-env configurations, the
    observation history and unseeded resets (the seeding generator travels too)."""
    import copy
    import pickle

    env = ScaraFaultVectorEnv(
        num_envs=6, history=history, autoreset_mode=mode, ground_truth=True, max_episode_steps=40, num_threads=2
    )
    env.reset(seed=11)
    env.configure([{"noise_qd": 0.002 * (i + 1)} for i in range(6)])
    env.reset()  # unseeded: the env's own generator picks the seeds
    rng = np.random.default_rng(1)
    acts = (rng.random((200, 6)) < 0.02).astype(np.int64)
    for t in range(55):  # past the first episode end
        env.step(acts[t])
    twin = pickle.loads(pickle.dumps(env)) if how == "pickle" else copy.deepcopy(env)
    assert (
        twin.num_envs == 6
        and twin.history == history
        and twin.metadata["autoreset_mode"] == env.metadata["autoreset_mode"]
    )
    for t in range(55, 200):
        if mode == "disabled" and t % 40 == 0:
            for e in (env, twin):
                e.reset()
        a, b = env.step(acts[t]), twin.step(acts[t])
        for x, y in zip(a[:4], b[:4], strict=True):
            np.testing.assert_array_equal(x, y)
        assert set(a[4]) == set(b[4])
        for k in a[4]:
            if k not in ("final_obs", "final_info"):
                np.testing.assert_array_equal(np.asarray(a[4][k]), np.asarray(b[4][k]), err_msg=k)
    np.testing.assert_array_equal(env.reset()[0], twin.reset()[0])


def test_a_damaged_vector_env_pickle_is_refused():
    import pickle

    env = ScaraFaultVectorEnv(num_envs=2)
    env.reset(seed=0)
    state = env.__getstate__()
    blob = bytearray(state["_core_state"])
    blob[len(blob) // 2] ^= 0x04
    with pytest.raises(ValueError, match="checksum"):
        ScaraFaultVectorEnv.__new__(ScaraFaultVectorEnv).__setstate__({**state, "_core_state": bytes(blob)})
    pickle.loads(pickle.dumps(env)).step(np.zeros(2, dtype=np.int64))  # the undamaged one loads


@pytest.mark.parametrize("role", ["supervisor", "isolator", "controller"])
def test_ground_truth_all_gives_the_single_envs_info_key_for_key(role):
    """``ground_truth="all"``: every key of the single env's info, with its values,
    through resets, a false alarm (engaging before any fault) and a faulty episode."""
    single = ScaraFaultEnv(ground_truth=True, role=role)
    vec = ScaraFaultVectorEnv(num_envs=2, role=role, ground_truth="all", max_episode_steps=120)
    act = {"supervisor": lambda t: int(t >= 20), "isolator": lambda t: [int(t >= 20), 0, 0],
           "controller": lambda t: [0.1, -0.2, 0.0]}[role]  # fmt: skip
    for opts in ({"healthy": True}, {"faults": [{"kind": "viscous", "joint": 0, "magnitude": 4.0, "onset": 0.1}]}):
        _, info = single.reset(seed=9, options=opts)
        _, vinfo = vec.reset(seed=9, options=opts)
        seen_false_alarm = False
        for t in range(-1, 60):
            if t >= 0:
                a = act(t)
                *_, info = single.step(a)
                *_, vinfo = vec.step(np.array([a, a]))
            keys = {k for k in vinfo if not k.startswith("_")}
            assert keys == set(info), set(info) ^ keys
            for k, v in info.items():
                np.testing.assert_array_equal(np.asarray(vinfo[k][0]), np.asarray(v), err_msg=f"{k} at step {t}")
                assert vinfo["_" + k].all()
            seen_false_alarm |= bool(info["false_alarm"])
        assert seen_false_alarm == (role != "controller" and "healthy" in opts)
    with pytest.raises(ValueError, match="ground_truth"):
        ScaraFaultVectorEnv(num_envs=1, ground_truth="some")
