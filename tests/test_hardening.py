"""Regression tests for the adversarial review (issue 13): each reproduction gets a
clear, named error instead of an abort, a bare exception, a hang or quiet nonsense."""

import os
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
from test_study import spec_text

from scara_fault import ScaraFaultEnv, ScaraFaultVectorEnv
from scara_fault.benchmark import evaluate, load_policy, run_benchmark
from scara_fault.cli import main
from scara_fault.mlp import MLPPolicy


@pytest.mark.parametrize("n", [10**12, 2**63, 2**64, 2**20 + 1, 0, -1])
def test_huge_or_empty_vector_envs_are_refused_before_allocating(n):
    with pytest.raises(ValueError, match=r"num_envs = .* is out of range: must be an integer in \[1, 1048576\]"):
        ScaraFaultVectorEnv(num_envs=n)


@pytest.mark.parametrize("name", ["kp", "kd", "tau_max", "observer_gamma", "fixed_threshold", "action_scale"])
def test_a_non_finite_scalar_for_a_joint_vector_option_is_named_as_such(name):
    # A float or three floats: a NaN or inf scalar is a ValueError saying so (it was a
    # TypeError "must be a sequence of floats, got float"), a bool or str a TypeError
    # that names both accepted forms.
    for bad in (float("nan"), float("inf"), 10**400):
        pattern = rf"^{name} = .* (must be finite|is out of range: must be a finite float)$"
        with pytest.raises(ValueError, match=pattern):
            ScaraFaultEnv(**{name: bad})
    for bad in (True, "1.0"):
        with pytest.raises(TypeError, match=rf"^{name} must be a float or a sequence of 3 floats, got (bool|str)$"):
            ScaraFaultEnv(**{name: bad})


@pytest.mark.parametrize(
    ("kw", "name", "inside"),
    [
        ({"l2": 100.0}, "l2", {"l2": 90.0}),
        ({"m1": 1e6}, "m1", {"m1": 9e5}),
        # (g = 0: a payload this heavy sags q3 onto its stop under gravity, refused too)
        ({"mass_mismatch": 0.5, "payload": (0.0, 1e6)}, "m3", {"mass_mismatch": 0.5, "payload": (0.0, 9e5), "g": 0.0}),
    ],
)
def test_a_sampler_whose_true_plants_can_leave_the_range_is_refused_when_made(kw, name, inside):
    # Nominal values at the edge of the accepted range plus the randomised mismatch:
    # refused at construction, naming the parameter, the range and what to lower
    # (before, a reset failed at the seeds whose draw crossed the edge).
    pattern = rf"sampled true plant can leave the accepted range \({name} = .* must be in \[0\.001, .*lower the nominal"
    with pytest.raises(ValueError, match=pattern):
        gym.make("ScaraFault-v0", **kw)
    with pytest.raises(ValueError, match=pattern):
        ScaraFaultVectorEnv(num_envs=4, **kw)
    env = gym.make("ScaraFault-v0", **inside)
    for seed in range(20):
        env.reset(seed=seed)


@pytest.mark.parametrize(
    ("kw", "name"), [({"num_threads": 2**63}, "num_threads"), ({"max_episode_steps": 2**64}, "max_episode_steps")]
)
def test_huge_counts_are_value_errors_not_overflow_errors(kw, name):
    with pytest.raises(ValueError, match=name):
        ScaraFaultVectorEnv(num_envs=2, **kw)
    with pytest.raises(ValueError, match="frame_skip"):
        ScaraFaultEnv(frame_skip=2**70)
    with pytest.raises(ValueError, match="dt"):
        ScaraFaultEnv(dt=10**400)


@pytest.mark.parametrize("cls", [ScaraFaultEnv, ScaraFaultVectorEnv])
def test_role_none_is_a_type_error_naming_role(cls):
    with pytest.raises(TypeError, match="role must be a str"):
        cls(role=None)
    with pytest.raises(ValueError, match="role = 'pilot' is not one of"):
        cls(role="pilot")


def test_a_fault_after_the_episode_end_is_refused_where_the_end_is_known():
    # The vector env knows its horizon (the single env's TimeLimit wrapper is outside it).
    venv = ScaraFaultVectorEnv(num_envs=2, max_episode_steps=100)  # 1 s
    late = [{"kind": "viscous", "joint": 0, "magnitude": 1.0, "onset": 1.5}]
    with pytest.raises(ValueError, match=r"\['onset'\] = 1.5 s is out of range: the episode ends at 1 s"):
        venv.reset(seed=0, options={"faults": late})
    with pytest.raises(ValueError, match=r"faults_per_env'\]\[1\]\[0\]\['onset'\]"):
        venv.reset(seed=0, options={"faults_per_env": [[], late]})
    venv.reset(seed=0, options={"faults": [{**late[0], "onset": 0.5}]})
    venv.close()
    env = gym.make("ScaraFault-v0")
    env.reset(seed=0, options={"faults": late})  # accepted: the env alone has no end


def test_damaged_or_nan_npz_policies_are_refused(tmp_path):
    bad = tmp_path / "broken.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match="not a readable scara-fault policy"):
        MLPPolicy.load(bad)
    w = {
        "layers": np.array(1),
        "w0": np.full((1, 46), np.nan),
        "b0": np.zeros(1),
        "activation": np.array("tanh"),
        "role": np.array("supervisor"),
    }
    nan = tmp_path / "nan.npz"
    np.savez(nan, **w)
    with pytest.raises(ValueError, match=r"weights are not finite \(w0\)"):
        MLPPolicy.load(nan)


def test_two_policies_with_one_label_are_refused_before_running(tmp_path):
    for d in ("a", "b"):
        (tmp_path / d / "run").mkdir(parents=True)
    one, two = (str(tmp_path / d / "run" / "policy.npz") for d in ("a", "b"))
    with pytest.raises(ValueError, match="would both be reported as 'run \\(npz\\)'"):
        run_benchmark([one, two], ["paper"])


def test_num_envs_zero_is_refused_not_clamped():
    with pytest.raises(ValueError, match=r"num_envs = 0 is out of range"):
        evaluate("noftc", "paper", num_envs=0)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["benchmark", "--num-envs", "0"], "must be >= 1"),
        (["benchmark", "--out", ""], "an empty path"),
        (["study", "SPEC", "--out", ""], "an empty path"),
        (["train", "--timesteps", "-5"], "must be >= 1"),
    ],
)
def test_cli_argument_errors_name_the_option(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_cli_os_errors_are_messages_not_tracebacks(tmp_path, capsys):
    spec = tmp_path / "s.toml"
    spec.write_text(spec_text(24, 12))
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    assert main(["study", str(spec), "--out", str(blocker / "sub"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "scara-fault study: error:" in err and "Traceback" not in err
    if os.geteuid() != 0:  # root ignores permissions
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        assert main(["study", str(spec), "--out", str(ro / "out"), "--quiet"]) == 2
        assert "Permission denied" in capsys.readouterr().err


def test_an_unreachable_ray_cluster_fails_fast_with_the_address(tmp_path):
    if os.environ.get("SCARA_FAULT_REQUIRE_RAY") != "1":
        pytest.importorskip("ray")
    from scara_fault.study import parse_spec, run_study

    t0 = time.perf_counter()
    with pytest.raises(ConnectionError, match="cannot reach a Ray cluster at 127.0.0.1:1"):
        run_study(parse_spec(spec_text(24, 12)), tmp_path / "r", backend="ray", address="127.0.0.1:1", progress=False)
    assert time.perf_counter() - t0 < 30


def test_a_module_policy_is_imported_only_when_run(tmp_path, monkeypatch):
    (tmp_path / "noisy_policy.py").write_text(
        "IMPORTED = True\nclass P:\n    def predict(self, obs, **kw):\n        return obs[..., 0] * 0, None\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    name, pol = load_policy("noisy_policy:P")
    assert name == "P" and sys.modules["noisy_policy"].IMPORTED
