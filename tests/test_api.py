"""The low-level dynamics API and the package surface."""

import subprocess
import sys

import numpy as np
import pytest

import scara_fault
from scara_fault import ScaraArm
from scara_fault._core import ROLES

SUPERVISOR_OBS = ROLES["supervisor"]["obs_dim"]


def test_public_surface():
    for name in scara_fault.__all__:
        assert hasattr(scara_fault, name)
    assert "viscous" in scara_fault.FAULT_KINDS and "sensor_stuck" in scara_fault.FAULT_KINDS
    assert set(scara_fault.PRESETS) == {"paper", "randomized"}


def test_make_without_import_in_a_fresh_interpreter():
    code = "import gymnasium as gym; e = gym.make('scara_fault:ScaraFault-v0'); print(e.reset(seed=0)[0].shape)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == f"({SUPERVISOR_OBS},)"


def test_mass_matrix_matches_design_and_is_spd():
    arm = ScaraArm()
    rng = np.random.default_rng(0)
    l1, l2, m1, m2, m3 = 1.0, 0.8, 1.0, 0.8, 0.5
    for _ in range(200):
        q = rng.uniform([-np.pi, -np.pi, 0], [np.pi, np.pi, 0.6])
        m = arm.mass_matrix(q)
        assert m.shape == (3, 3) and m.dtype == np.float64
        c2 = np.cos(q[1])
        m22 = l2**2 * (m2 / 3 + m3)
        assert m[0, 0] == pytest.approx(l1**2 * (m1 / 3 + m2 + m3) + l1 * l2 * (m2 + 2 * m3) * c2 + m22)
        assert m[0, 1] == pytest.approx(m22 + l1 * l2 * (m2 / 2 + m3) * c2)
        assert m[1, 1] == pytest.approx(m22) and m[2, 2] == pytest.approx(m3)
        np.testing.assert_array_equal(m, m.T)
        assert np.all(np.linalg.eigvalsh(m) > 0)


def test_dynamics_are_consistent():
    arm = ScaraArm(m3=0.7, g=9.81)
    q, qd, tau = np.array([0.2, 0.9, 0.3]), np.array([0.5, -1.0, 0.2]), np.array([1.0, -2.0, -3.0])
    assert arm.gravity(q).tolist() == pytest.approx([0.0, 0.0, -0.7 * 9.81])
    v = arm.coriolis(q, qd)
    assert v.shape == (3,) and v[2] == 0.0
    qdd = arm.forward_dynamics(q, qd, tau)
    np.testing.assert_allclose(arm.mass_matrix(q) @ qdd + v + arm.gravity(q), tau, atol=1e-12)
    # Lists work as well as arrays.
    np.testing.assert_allclose(arm.forward_dynamics(list(q), list(qd), list(tau)), qdd)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"m1": 0.0}, "m1"), ({"l2": -1.0}, "l2"), ({"g": -9.8}, "g"), ({"m3": float("nan")}, "m3")],
)
def test_arm_rejects_bad_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ScaraArm(**kwargs)


def test_arm_rejects_bad_arrays():
    arm = ScaraArm()
    with pytest.raises(ValueError, match=r"q must have"):
        arm.mass_matrix([1.0, 2.0])
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        arm.mass_matrix(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="finite"):
        arm.coriolis([0.0, np.nan, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(TypeError, match="qd"):
        arm.coriolis([0.0, 0.0, 0.0], "abc")
    with pytest.raises(TypeError, match="bytes"):  # not read as q = [97, 98, 99]
        arm.mass_matrix(b"abc")
    with pytest.raises(TypeError):
        ScaraArm(1.0)  # keywords only


def test_every_registered_id_bakes_in_its_kwargs():
    import gymnasium as gym

    from scara_fault import ENV_IDS
    from scara_fault.suites import get_suite

    assert set(ENV_IDS) == {k for k in gym.registry if k.startswith("ScaraFault")}
    for env_id, kwargs in ENV_IDS.items():
        env = gym.make(env_id).unwrapped
        assert env.role == kwargs.get("role", "supervisor") and env.preset == kwargs.get("preset", "randomized")
        vec = gym.make_vec(env_id, num_envs=2)
        assert vec.single_observation_space == env.observation_space, env_id
        vec.close()
    assert ENV_IDS["ScaraFaultHard-v0"] == get_suite("hard").env_kwargs  # one home: the suite's env
    assert gym.make("ScaraFaultIsolator-v0", role="supervisor").unwrapped.role == "supervisor"  # kwargs override


def test_cli_version_and_packaged_examples(tmp_path, capsys):
    import scara_fault
    from scara_fault.cli import main
    from scara_fault.study import load_spec, packaged_specs

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    out = capsys.readouterr().out
    assert exc.value.code == 0 and scara_fault.__version__ in out
    # The commit the kernel was built from (a checkout here) and the module's sha256.
    from scara_fault import _core
    from scara_fault.study import study_inputs

    assert _core.BUILD != "unknown" and f"commit {_core.BUILD}" in out
    assert study_inputs(load_spec("small"))["kernel"][:12] in out
    assert {"small", "mass_mismatch"} <= set(packaged_specs())
    assert main(["examples", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "studies" / "small.toml").read_text() == packaged_specs()["small"].read_text()
    assert load_spec("small").study["episodes"] == 400  # a packaged spec by name
    with pytest.raises(FileNotFoundError, match="nor is it a packaged example"):
        load_spec("no-such-spec")


def test_the_stage_profile_covers_the_step_and_refuses_kinds_without_stages():
    from scara_fault import _core

    def measured(lanes: bool) -> tuple[list, float]:
        """The stages and their sum over the unprofiled step: the best of three tries
        (a competing process can preempt either timing)."""
        tries = []
        for _ in range(3):
            stages, unprofiled, profiled = _core.bench_stages("detecting", 20_000, lanes=lanes)
            assert all(ns >= 0.0 and np.isfinite(ns) for _, _, ns in stages)
            assert unprofiled > 0 and profiled > 0
            tries.append((stages, sum(ns for _, _, ns in stages) / unprofiled))
            if 0.5 < tries[-1][1] < 1.5:
                break
        return min(tries, key=lambda t: abs(np.log(t[1])))

    stages, ratio = measured(lanes=False)
    names = [name for name, _, _ in stages]
    assert names == ["control", "start bounds", "plant", "sensors", "model side", "detection", "isolation", "report"]
    # The stages add up to about the unprofiled step (the counter's cost taken off;
    # what runs between periods is in neither): generous bounds for a busy machine.
    assert 0.5 < ratio < 1.5, ratio
    # Four sims in lanes (the vector env's stepping): the same stages, per sub-env step.
    lane_stages, lane_ratio = measured(lanes=True)
    assert [name for name, _, _ in lane_stages] == names
    assert 0.5 < lane_ratio < 1.5, lane_ratio
    for kind, match in (("plant", "kind = Plant has no stages"), ("nope", "unknown bench kind")):
        with pytest.raises(ValueError, match=match):
            _core.bench_stages(kind, 10)


def test_every_packaged_model_loads_by_name_and_acts(capsys):
    import numpy as np

    from scara_fault.cli import main
    from scara_fault.registry import check_policy_spec, policy_history, policy_role

    models = scara_fault.packaged_models()
    assert len(models) == 8 and all(p.is_file() for p in models.values())
    for name, path in models.items():
        with np.load(path, allow_pickle=False) as z:
            role = str(z["role"])
        assert policy_role(name) == role
        check_policy_spec(name, role)
        env = scara_fault.ScaraFaultVectorEnv(num_envs=2, role=role, history=policy_history(name))
        label, pol = scara_fault.load_policy(name, role, env)
        assert label == f"{name} (npz)"
        obs, _ = env.reset(seed=0)
        action, _ = pol.predict(obs, deterministic=True)
        env.step(action)
    assert main(["models"]) == 0
    listed = capsys.readouterr().out
    assert all(name in listed for name in models)
    # Provenance: the recorded seed is the selected run's, and the file names its role.
    import json

    for name, path in models.items():
        meta = json.loads(path.with_name("train.json").read_text())
        assert meta["seed"] == int(meta["selected"]["run"].rsplit("-s", 1)[1]), name
        assert meta["role"] == policy_role(name), name
    # Every role has a model of the frozen protocol (5 seeds, v3 suites) whose record is
    # whole: the selected seed's own training time, the package and kernel that trained it.
    whole = {}
    for name, path in models.items():
        meta = json.loads(path.with_name("train.json").read_text())
        if len(meta["selected"].get("seeds", [])) >= 5 and meta.get("train_seconds") and meta.get("kernel_build"):
            whole.setdefault(meta["role"], []).append(name)
    assert sorted(whole) == ["controller", "isolator", "supervisor"], whole
