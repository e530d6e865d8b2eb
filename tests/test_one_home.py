"""Each fact has one home, in the kernel; these tests fail when the Python side and the
kernel disagree about a role, an info key, a ground-truth column, a fault kind, an
output buffer or a config key."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import scara_fault
from scara_fault._core import (
    FAULT_KIND_TABLE,
    FAULT_KINDS,
    INFO_FIELDS,
    OUTPUTS,
    REWARD_TERMS,
    ROLES,
    TRUTH_FIELDS,
    CoreEnv,
    fault_magnitude,
)
from scara_fault.layout import obs_names

_STEP_KEYS = {*REWARD_TERMS, "false_alarm"}


def _actions(role: str, t: int) -> object:
    return {
        "supervisor": int(t > 60),
        "isolator": np.array([t > 60, 0, t > 120]),
        "controller": np.array([0.1, -0.2, 0.05], dtype=np.float32) * np.float32(np.sin(t / 9)),
    }[role]


@pytest.mark.parametrize("role", list(ROLES))
def test_spaces_come_from_the_role_table(role):
    spec = ROLES[role]
    env = gym.make("ScaraFault-v0", role=role)
    assert env.observation_space.shape == (spec["obs_dim"],) == (len(obs_names(role)),)
    a = spec["action_space"]
    space = env.action_space
    assert type(space).__name__ == a["kind"]
    if a["kind"] in ("Discrete", "MultiBinary"):
        assert space.n == a["n"]  # type: ignore[attr-defined]
    else:
        assert space.shape == tuple(a["shape"])
        assert np.all(space.low == a["low"]) and np.all(space.high == a["high"])  # type: ignore[attr-defined]
    # Every sample of the space is an action the kernel takes, in the single and the vector env.
    env.reset(seed=0)
    space.seed(0)
    for _ in range(20):
        env.step(space.sample())
    venv = gym.make_vec("ScaraFault-v0", num_envs=3, role=role)
    venv.reset(seed=0)
    venv.action_space.seed(0)
    for _ in range(5):
        venv.step(venv.action_space.sample())


@pytest.mark.parametrize("role", list(ROLES))
def test_info_is_the_kernel_table(role):
    env = gym.make("ScaraFault-v0", ground_truth=True, role=role)
    _, info = env.reset(seed=3)
    assert set(info) == {f[0] for f in INFO_FIELDS} | _STEP_KEYS
    for name, kind, shape, _batch, _doc in INFO_FIELDS:
        v = np.asarray(info[name])
        assert v.shape == tuple(shape), name
        assert v.dtype.kind == {"float": "f", "flag": "b", "int": "i"}[kind], name


@pytest.mark.parametrize("role", list(ROLES))
def test_vector_ground_truth_equals_the_single_env_info(role):
    """The vector env's ground truth is the table's batch rows, value for value."""
    n = 3
    venv = gym.make_vec("ScaraFault-v0", num_envs=n, role=role, ground_truth=True, max_episode_steps=1000)
    envs = [gym.make("ScaraFault-v0", ground_truth=True, role=role, max_episode_steps=1000) for _ in range(n)]
    _, vinfo = venv.reset(seed=40)
    infos = [e.reset(seed=40 + i)[1] for i, e in enumerate(envs)]
    names = [f[0] for f in TRUTH_FIELDS]
    assert names == [f[0] for f in INFO_FIELDS if f[3]]
    assert {k for k in vinfo if not k.startswith("_")} == set(names)
    for t in range(150):
        a = _actions(role, t)
        vinfo = venv.step(np.stack([np.asarray(a)] * n))[4]
        infos = [e.step(a)[4] for e in envs]
        if t % 30 == 29:
            for i in range(n):
                for k in names:
                    np.testing.assert_array_equal(vinfo[k][i], infos[i][k], err_msg=f"{role} {k} step {t}")


def test_fault_kinds_come_from_the_kernel_table():
    assert list(FAULT_KIND_TABLE) == list(FAULT_KINDS) == list(scara_fault.FAULT_KINDS)
    assert [FAULT_KIND_TABLE[k]["code"] for k in FAULT_KINDS] == list(range(len(FAULT_KINDS)))
    for kind, row in FAULT_KIND_TABLE.items():
        lo, hi = row["sample"]
        vmin, vmax = row["valid"]
        assert vmin <= lo <= hi <= vmax, kind
        m = fault_magnitude(kind, hi, 2.0, True)
        if not row["scaled"]:
            assert m == lo, kind  # fixed kinds ignore the scale
        elif row["signed"]:
            assert m == -2.0 * hi, kind
        else:
            assert m == min(2.0 * hi, vmax), kind
        # A magnitude outside the kind's valid range is refused by name.
        if np.isfinite(vmax):
            with pytest.raises(ValueError, match="magnitude"):
                CoreEnv().reset(faults=[{"kind": kind, "joint": 0, "magnitude": vmax + 1.0}])
    # Decoded faults carry the table's class.
    env = gym.make("ScaraFault-v0", ground_truth=True)
    _, info = env.reset(seed=0, options={"faults": [{"kind": "sensor_drift", "joint": 2, "magnitude": 0.05}]})
    (f,) = scara_fault.decode_faults(info["faults"])
    assert f["class"] == FAULT_KIND_TABLE["sensor_drift"]["class"] == "sensor"


def test_output_buffers_are_bound_once_and_read_only():
    venv = scara_fault.ScaraFaultVectorEnv(num_envs=4, copy=False)
    out = venv._core.outputs()
    assert list(out) == list(OUTPUTS)
    obs, _ = venv.reset(seed=0)
    obs2 = venv.step(np.zeros(4, dtype=np.int64))[0]
    assert obs is obs2 and np.shares_memory(obs, out["obs"])  # the same buffer, written in place
    with pytest.raises(ValueError, match="read-only"):
        obs[0, 0] = 1.0


def test_config_keys_defaults_and_docs_come_from_the_kernel_table():
    import inspect

    from scara_fault._core import CONFIG_KEYS, CONFIG_TABLE

    assert [row[0] for row in CONFIG_TABLE] == list(CONFIG_KEYS)
    defaults = {key: default for key, default, _, _ in CONFIG_TABLE}
    # The typed constructor arguments repeat a kernel default: they must agree with it.
    sig = inspect.signature(scara_fault.ScaraFaultEnv.__init__).parameters
    typed = [k for k in sig if k in defaults and sig[k].default is not None]
    assert {"frame_skip", "dt", "threshold", "fixed_threshold", "kp", "kd", "role", "preset"} <= set(typed)
    for key in typed:
        given = sig[key].default
        if isinstance(given, str):
            assert f'"{given}"' == defaults[key], key
        else:
            assert float(given) == float(defaults[key]), key
    # Every key is documented, with the kernel's default, in the env's docstring.
    doc = scara_fault.ScaraFaultEnv.__doc__ or ""
    for key, default, _, text in CONFIG_TABLE:
        assert f"| ``{key}`` | ``{default}``" in doc and text in doc, key
    # And the kernel accepts exactly these keys.
    with pytest.raises(TypeError, match="unexpected keyword argument 'gain_q'"):
        CoreEnv(gain_q=1.0)


def test_supervising_roles_come_from_the_role_table():
    """Which roles the benchmark scores, studies run and reward_mode="score" takes: the
    kernel's role table, read by every Python branch that needs it."""
    from scara_fault.layout import SUPERVISING_ROLES
    from scara_fault.study import SpecError, parse_spec

    assert SUPERVISING_ROLES == tuple(r for r in ROLES if ROLES[r]["supervising"]) == ("supervisor", "isolator")
    for role in ROLES:
        supervising = role in SUPERVISING_ROLES
        if supervising:
            gym.make("ScaraFault-v0", role=role, reward_mode="score").reset(seed=0)
            parse_spec(f'[study]\nepisodes = 1\nrole = "{role}"\n')
        else:
            with pytest.raises(ValueError, match="reward_mode"):
                gym.make("ScaraFault-v0", role=role, reward_mode="score")
            with pytest.raises(SpecError, match="study.role"):
                parse_spec(f'[study]\nepisodes = 1\nrole = "{role}"\n')
    # No Python module spells the supervising roles out instead of reading the table.
    import re
    from pathlib import Path

    import scara_fault

    pkg = Path(scara_fault.__file__).parent
    literal = re.compile(r"""\(\s*["']supervisor["'],\s*["']isolator["']\s*\)""")
    offenders = [p.name for p in pkg.glob("*.py") if literal.search(p.read_text())]
    assert not offenders, offenders
