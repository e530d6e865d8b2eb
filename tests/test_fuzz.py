"""Property-based fuzzing of the native boundary (hypothesis, derandomised so that CI
runs the same >= 10,000 cases every time): configs, actions, reset options, vector
env arguments and damaged saved states. Every case must either raise ValueError or
TypeError (never a panic, an abort, OverflowError, a hang or any other exception) or
give finite observations inside the observation space."""

import faulthandler
import pickle
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from saved_state import payload, seal

from scara_fault import ScaraFaultEnv, ScaraFaultVectorEnv
from scara_fault._core import CONFIG_KEYS, FAULT_KINDS, FAULT_PROFILES, CoreEnv

# gymnasium's own contains() warns when it casts odd inputs; that is not under test.
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::RuntimeWarning")

ROLES = ("supervisor", "isolator", "controller")
CASES = {"configs": 3000, "actions": 2000, "options": 2000, "vector": 800, "configure": 800, "states": 2400}


def fuzz(n):
    return settings(
        max_examples=n,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
    )


@pytest.fixture(autouse=True, scope="module")
def no_hang():
    """A hang that holds the GIL cannot be interrupted from Python: dump every
    thread's stack and exit, which fails the run."""
    faulthandler.dump_traceback_later(900, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()


numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1e3, 1e3),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, -1.0, 0.5, 1.0, 2.0, 1e6, 5e-324]),
    # The edges of the accepted ranges and the values that once passed them and broke
    # the arithmetic (a kinematic gain of 1e-11, an offset of 9e307, squares of 1e155).
    st.sampled_from([1e-11, 1e-3, 0.01, 100.0, 1e3, 1e9, 1e154, 1e155, 9e307, 1.7e308]),
    st.integers(-(2**70), 2**70),
    st.integers(-3, 20),
)
values = st.one_of(
    numbers,
    st.booleans(),
    st.none(),
    st.text(max_size=8),
    st.sampled_from(ROLES + ("paper", "randomized", "adaptive", "fixed") + tuple(FAULT_KINDS)),
    st.lists(numbers, max_size=4),
    st.tuples(numbers, numbers),
    st.lists(st.sampled_from(list(FAULT_KINDS) + list(FAULT_PROFILES) + ["x"]), max_size=3),
)


def check_obs(env, obs):
    assert np.all(np.isfinite(obs)), obs
    assert env.observation_space.contains(obs.astype(env.observation_space.dtype)) or np.all(
        (obs >= env.observation_space.low) & (obs <= env.observation_space.high)
    )


def check_info(info):
    """No NaN anywhere in ``info`` (an event that has not happened is +inf)."""
    for key, v in info.items():
        if isinstance(v, dict):
            check_info(v)
        elif isinstance(v, (float, np.floating, np.ndarray)) and np.asarray(v).dtype.kind == "f":
            assert not np.any(np.isnan(v)), (key, v)


def run_a_little(env, data, steps=4):
    obs, info = env.reset(seed=data.draw(st.integers(0, 2**63 - 1), label="seed"))
    check_obs(env, obs)
    check_info(info)
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        check_obs(env, obs)
        check_info(info)
        assert np.isfinite(reward)
        if terminated or truncated:
            break


@fuzz(CASES["configs"])
@given(data=st.data())
def test_fuzz_configs(data):
    keys = data.draw(st.lists(st.sampled_from(list(CONFIG_KEYS)), max_size=4, unique=True), label="keys")
    kwargs = {k: data.draw(values, label=k) for k in keys}
    try:
        env = ScaraFaultEnv(**kwargs)
    except (ValueError, TypeError):
        return
    env.action_space.seed(0)
    run_a_little(env, data)


def _array(xs, dt):
    """``xs`` as an array of ``dt`` (values that do not fit are wrapped or saturated)."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return np.array(xs, dtype=dt)
        except (OverflowError, ValueError):
            return np.array(xs, dtype=np.float64).astype(dt)


actions = st.one_of(
    values,
    st.integers(-2, 3).map(np.int64),
    st.sampled_from([np.float32(1.0), np.float64(0.0), np.bool_(True), np.uint8(1)]),
    st.lists(st.one_of(st.integers(-1, 2), st.floats(allow_nan=True)), min_size=0, max_size=5).flatmap(
        lambda xs: st.sampled_from([np.float32, np.float64, np.int8, np.int64, np.bool_, object]).map(
            lambda dt: _array(xs, dt)
        )
    ),
)


@fuzz(CASES["actions"])
@given(role=st.sampled_from(ROLES), action=actions, seed=st.integers(0, 5))
def test_fuzz_actions(role, action, seed):
    env = ScaraFaultEnv(role=role)
    env.reset(seed=seed)
    try:
        contained = env.action_space.contains(action)
    except Exception:  # noqa: BLE001 - gymnasium's own checks may fail on odd objects
        contained = False
    try:
        obs, reward, *_ = env.step(action)
    except (ValueError, TypeError):
        assert not contained, f"{action!r} is in {env.action_space} but was refused"
        return
    check_obs(env, obs)
    assert np.isfinite(reward)


fault = st.dictionaries(
    st.sampled_from(["kind", "joint", "magnitude", "onset", "profile", "kappa", "extra"]),
    st.one_of(values, st.sampled_from(list(FAULT_KINDS)), st.sampled_from(list(FAULT_PROFILES))),
    max_size=6,
)
options = st.one_of(
    st.none(),
    st.fixed_dictionaries({"faults": st.lists(fault, max_size=4)}),
    st.fixed_dictionaries({"healthy": st.one_of(st.booleans(), values)}),
    st.dictionaries(st.sampled_from(["faults", "healthy", "other"]), values, max_size=2),
    values,
)


@fuzz(CASES["options"])
@given(role=st.sampled_from(ROLES), opts=options, data=st.data())
def test_fuzz_reset_options(role, opts, data):
    env = ScaraFaultEnv(role=role)
    env.action_space.seed(0)
    try:
        obs, _ = env.reset(seed=1, options=opts)
    except (ValueError, TypeError):
        return
    check_obs(env, obs)
    for _ in range(4):
        obs, reward, terminated, *_ = env.step(env.action_space.sample())
        check_obs(env, obs)
        if terminated:
            break


@fuzz(CASES["vector"])
@given(
    role=st.sampled_from(ROLES),
    n=st.one_of(st.integers(-2, 40), st.sampled_from([10**12, 2**63, 2**64 + 1, 2**20 + 1]), values),
    threads=st.one_of(st.none(), st.integers(-1, 4), st.sampled_from([2**63, 10**4])),
    steps=st.one_of(st.none(), st.integers(-1, 5), st.sampled_from([2**63, 2**64])),
    mode=st.sampled_from(["next_step", "same_step", "disabled", "bogus", 3]),
)
def test_fuzz_vector_env_arguments(role, n, threads, steps, mode):
    try:
        env = ScaraFaultVectorEnv(
            num_envs=n, role=role, num_threads=threads, max_episode_steps=steps, autoreset_mode=mode
        )
    except (ValueError, TypeError):
        return
    try:
        env.action_space.seed(0)
        obs, _ = env.reset(seed=0)
        assert np.all(np.isfinite(obs))
        for _ in range(3):
            obs, rew, term, trunc, _ = env.step(env.action_space.sample())
            assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rew))
    finally:
        env.close()


@fuzz(CASES["configure"])
@given(data=st.data())
def test_fuzz_vector_configure(data):
    """configure() with random per-sub-env configs: refused as a whole with
    ValueError/TypeError, or every sub-env resets and steps with finite observations
    and no NaN in the ground truth."""
    n = 4
    env = ScaraFaultVectorEnv(num_envs=n, ground_truth=True, max_episode_steps=50)
    keys = st.lists(st.sampled_from(list(CONFIG_KEYS)), max_size=3, unique=True)
    entry = st.one_of(st.none(), keys.flatmap(lambda ks: st.fixed_dictionaries({k: values for k in ks})))
    configs = data.draw(st.lists(entry, min_size=n, max_size=n), label="configs")
    try:
        env.configure(configs)
    except (ValueError, TypeError):
        pass
    try:
        env.action_space.seed(0)
        obs, info = env.reset(seed=data.draw(st.integers(0, 2**40), label="seed"))
        assert np.all(np.isfinite(obs))
        check_info(info)
        for _ in range(3):
            obs, rew, term, trunc, info = env.step(env.action_space.sample())
            assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rew))
            check_info(info)
    finally:
        env.close()


def _blobs():
    out = []
    for role in ROLES:
        env = ScaraFaultEnv(role=role)
        env.reset(seed=3)
        env.action_space.seed(3)
        for k in range(120):
            env.step(env.action_space.sample())
            if k in (0, 119):
                out.append((role, env._core.__reduce__()[1][0]))
    return out


BLOBS = _blobs()


@fuzz(CASES["states"])
@given(
    which=st.integers(0, len(BLOBS) - 1),
    donor=st.integers(0, len(BLOBS) - 1),
    edits=st.lists(st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(0, 255)), min_size=1, max_size=4),
    splice=st.one_of(st.none(), st.tuples(st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.integers(1, 24))),
    cut=st.one_of(st.none(), st.floats(0.0, 1.0)),
    reseal=st.booleans(),
)
def test_fuzz_saved_states(which, donor, edits, splice, cut, reseal):
    """Damaged states: as stored (every change is caught by the checksum) or damaged
    under a valid checksum (byte edits, a splice of another state's bytes, a cut), which
    the decoding and restore checks must refuse or restore to an env that steps
    finitely; a zero RNG state among them must not hang."""
    _, blob = BLOBS[which]
    b = bytearray(payload(blob) if reseal else blob)
    for pos, byte in edits:
        b[int(pos * len(b))] = byte
    if splice is not None:
        src = payload(BLOBS[donor][1])
        at, frm, length = int(splice[0] * len(b)), int(splice[1] * len(src)), splice[2]
        b[at : at + length] = src[frm : frm + length]
    if cut is not None:
        b = b[: int(cut * len(b))]
    data = seal(bytes(b)) if reseal else bytes(b)
    try:
        core = CoreEnv._from_state(data)
    except ValueError:
        return
    assert reseal or data == blob, "a damaged sealed state was accepted"
    step = {
        "supervisor": lambda: core.step(1),
        "isolator": lambda: core.step([True, False, False]),
        "controller": lambda: core.step(np.array([0.2, -0.1, 0.0])),
    }[core.role]  # an edit may have changed the role: step as the state says
    for _ in range(30):
        obs, reward, terminated = step()
        assert np.all(np.isfinite(obs)) and np.isfinite(reward)
        if terminated:
            core.reset(seed=0)
    core.reset()  # unseeded: draws from the restored RNG


def test_the_fuzz_suite_runs_at_least_ten_thousand_cases():
    assert sum(CASES.values()) >= 10_000


def test_a_pickled_env_round_trips_and_a_damaged_pickle_is_refused():
    env = ScaraFaultEnv(role="isolator")
    env.reset(seed=5)
    for _ in range(50):
        env.step([1, 0, 0])
    twin = pickle.loads(pickle.dumps(env))
    a = env.step([1, 0, 0])[0]
    b = twin.step([1, 0, 0])[0]
    np.testing.assert_array_equal(a, b)
    blob = env._core.__reduce__()[1][0]
    with pytest.raises(ValueError, match="cannot restore state"):
        CoreEnv._from_state(blob[: len(blob) // 2])
