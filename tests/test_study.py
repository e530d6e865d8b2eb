"""Fault studies: spec validation with key paths, resume after SIGKILL, Ray = local."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from scara_fault.study import SpecError, parse_spec, read_results, run_study

SMALL = """
[study]
name = "t"
episodes = {episodes}
seed = 3
chunk_size = {chunk}
policies = ["analytic-adaptive", "noftc"]
num_envs = 32
max_episode_steps = 150

[plant]
mass_mismatch = {{uniform = [0.0, 0.1]}}

[uncertainty]
noise_qd = {{choice = [1e-3, 3e-3]}}

[faults]
healthy_prob = 0.3
kind = {{choice = ["viscous", "coulomb", "actuator_gain", "sensor_noise"]}}
magnitude_scale = {{loguniform = [0.1, 2.0]}}
onset = {{uniform = [0.3, 1.0]}}
profile = {{choice = ["abrupt", "incipient"]}}
"""


def assert_same(a, b):
    """Tables equal column by column, NaN equal to NaN (bit-identical floats)."""
    assert a.schema == b.schema and a.num_rows == b.num_rows
    for name in a.column_names:
        x, y = a.column(name).to_numpy(zero_copy_only=False), b.column(name).to_numpy(zero_copy_only=False)
        if x.dtype.kind == "f":
            np.testing.assert_array_equal(x.view(np.int64), y.view(np.int64), err_msg=name)
        else:
            assert x.tolist() == y.tolist(), name


def spec_text(episodes=96, chunk=24):
    return SMALL.format(episodes=episodes, chunk=chunk)


@pytest.mark.parametrize(
    ("patch", "path"),
    [
        (("[faults]", "[faults]\ncolour = 1"), "faults.colour"),
        (("[plant]", "[planet]"), "planet"),
        (("episodes = 96", "episodes = -5"), "study.episodes"),
        (("episodes = 96", 'episodes = "many"'), "study.episodes"),
        (("{uniform = [0.0, 0.1]}", "{uniform = [0.2, 0.1]}"), "plant.mass_mismatch.uniform"),
        (("{uniform = [0.0, 0.1]}", "{uniform = [0.0, 0.1, 0.3]}"), "plant.mass_mismatch.uniform"),
        (("{uniform = [0.0, 0.1]}", "{gaussian = [0.0, 0.1]}"), "plant.mass_mismatch"),
        (("{loguniform = [0.1, 2.0]}", "{loguniform = [0.0, 2.0]}"), "faults.magnitude_scale.loguniform"),
        (('"sensor_noise"]', '"gremlins"]'), "faults.kind.choice[3]"),
        (("healthy_prob = 0.3", "healthy_prob = 1.5"), "faults.healthy_prob"),
        (('"noftc"]', '"telepathy"]'), "study.policies[1]"),
        (("chunk_size = 24", "chunk_size = 0"), "study.chunk_size"),
        (("episodes = 96", "episodes = 4611686018427387904"), "study.episodes"),
        (("episodes = 96", "episodes = 900000000"), "study.chunk_size"),
        (("onset = {uniform = [0.3, 1.0]}", "onset = {uniform = [0.3, 1.5]}"), "faults.onset"),
        (("onset = {uniform = [0.3, 1.0]}", "onset = 9.0"), "faults.onset"),
        (("kind = {choice", "joint = {loguniform = [1, 2]}\nkind = {choice"), "faults.joint.loguniform"),
        (("kind = {choice", "joint = {uniform = [0.0, 2.0]}\nkind = {choice"), "faults.joint.uniform[0]"),
        (('"noftc"]', '"a/model.zip"]'), "study.policies[1]"),
        (('"noftc"]', '"not a module:x y"]'), "study.policies[1]"),
        (('"noftc"]', '"noftc", "noftc"]'), "study.policies"),
    ],
)
def test_malformed_specs_are_rejected_with_the_key_path(patch, path):
    text = spec_text().replace(*patch)
    with pytest.raises(SpecError) as err:
        parse_spec(text)
    assert str(err.value).startswith(path), str(err.value)


def test_missing_episodes_and_bad_toml():
    with pytest.raises(SpecError, match="study.episodes"):
        parse_spec("[study]\nseed = 1\n")
    with pytest.raises(SpecError, match="TOML"):
        parse_spec("[study\n")


def test_finished_study_recomputes_nothing_and_refuses_another_spec(tmp_path):
    spec = parse_spec(spec_text(48, 24))
    first = run_study(spec, tmp_path, progress=False)
    assert first["status"] == "complete" and first["computed"] == 2
    mtimes = {p: p.stat().st_mtime_ns for p in (tmp_path / "chunks").iterdir()}
    again = run_study(spec, tmp_path, progress=False)
    assert again["status"] == "already complete" and again["computed"] == 0
    assert mtimes == {p: p.stat().st_mtime_ns for p in (tmp_path / "chunks").iterdir()}
    rows = read_results(tmp_path)
    assert rows.num_rows == 96 and {"mass_mismatch", "noise_qd", "fault_kind", "outcome", "delay"} <= set(
        rows.column_names
    )
    # Each row records the plant the kernel simulated, not the sampler's half-width: the
    # true masses lie within mass_mismatch of the nominal (m3 plus the payload).
    cols = rows.to_pydict()
    mm, pay = np.array(cols["mass_mismatch"]), np.array(cols["payload_max"])
    for j, nominal in enumerate((1.0, 0.8, 0.5)):
        m = np.array(cols[f"plant_m{j + 1}"])
        extra = pay if j == 2 else 0.0
        assert np.all(m >= nominal * (1 - mm) - 1e-12) and np.all(m <= nominal * (1 + mm) + extra + 1e-12)
        assert len(np.unique(m)) > 40  # drawn per episode
    assert np.all(np.array(cols["plant_l1"]) > 0) and "plant_disturbance3" in cols
    with pytest.raises(ValueError, match="different study"):
        run_study(parse_spec(spec_text(48, 24).replace("seed = 3", "seed = 4")), tmp_path, progress=False)


def test_sigkill_then_restart_equals_an_uninterrupted_run(tmp_path):
    text = spec_text(160, 20)
    spec_file = tmp_path / "spec.toml"
    spec_file.write_text(text)
    ref = tmp_path / "ref"
    run_study(parse_spec(text), ref, progress=False)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "scara_fault.cli", "study", str(spec_file), "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd)
    deadline = time.time() + 60
    while time.time() < deadline:
        done = list((out / "chunks").glob("chunk-*.parquet")) if (out / "chunks").exists() else []
        if len(done) >= 2:
            break
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = len(list((out / "chunks").glob("chunk-*.parquet")))
    assert 2 <= partial < 8 and not (out / "DONE").exists(), partial
    status = run_study(parse_spec(text), out, progress=False)
    assert status["computed"] == 8 - partial
    assert_same(read_results(out), read_results(ref))


def test_ray_backend_gives_the_same_results_as_local(tmp_path):
    if os.environ.get("SCARA_FAULT_REQUIRE_RAY") != "1":
        pytest.importorskip("ray")
    text = spec_text(48, 12)
    run_study(parse_spec(text), tmp_path / "local", progress=False)
    run_study(parse_spec(text), tmp_path / "ray", backend="ray", progress=False)
    assert_same(read_results(tmp_path / "ray"), read_results(tmp_path / "local"))


def test_report_writes_markdown_and_plots(tmp_path, monkeypatch):
    from scara_fault.report import make_report

    run_study(parse_spec(spec_text(96, 48)), tmp_path, progress=False)
    path = make_report(tmp_path)
    text = path.read_text()
    assert "Detection vs fault magnitude" in text and "RMSE improvement" in text
    assert "False-alarm rate (over healthy episodes) vs" in text
    # One section (and panel) per uncertainty parameter the study varies, with its unit;
    # a policy that never engages is named once instead of drawn at 0.
    from scara_fault.report import _UNITS

    res = read_results(tmp_path).to_pydict()
    varied = [k for k in _UNITS if k in res and len(set(res[k])) > 1]
    assert varied and all(f"vs {k} ({_UNITS[k]})" in text for k in varied)
    assert "Never engaged in any episode (false-alarm rate 0 throughout): noftc." in text
    for png in ("detection_vs_magnitude.png", "false_alarms_vs_uncertainty.png", "rmse_improvement.png"):
        assert (tmp_path / png).stat().st_size > 1000
    # Without matplotlib: the same tables, no plots, a warning that says why.
    for png in tmp_path.glob("*.png"):
        png.unlink()
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "matplotlib", None)  # import matplotlib raises ImportError
        with pytest.warns(UserWarning, match="matplotlib is not installed"):
            bare = make_report(tmp_path).read_text()
    assert not list(tmp_path.glob("*.png"))
    tables = [line for line in text.splitlines() if line.startswith("|")]
    assert tables == [line for line in bare.splitlines() if line.startswith("|")]
    assert "plots not drawn" in bare and "![](" not in bare


def test_spec_validation_imports_no_policy_module(tmp_path, monkeypatch):
    (tmp_path / "booby_trap.py").write_text("raise SystemExit('imported while validating')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    spec = parse_spec(spec_text().replace('"noftc"]', '"booby_trap:Policy"]'))
    assert spec.study["policies"][1] == "booby_trap:Policy"
    assert "booby_trap" not in sys.modules


def test_a_model_recording_an_unknown_observation_is_a_spec_error_naming_it(tmp_path):
    """A model file whose record cannot be read (here an observation the kernel does not
    have) stops the study before its folder is claimed, naming the policy's index."""
    from pathlib import Path

    import scara_fault

    src = Path(scara_fault.__file__).parent / "models" / "ppo-isolator-v3" / "policy.npz"
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    bad = tmp_path / "bad.npz"
    np.savez(bad, **{**arrays, "observation": np.array("raw")})
    text = spec_text().replace('policies = ["analytic-adaptive", "noftc"]', f'policies = ["noftc", "{bad}"]')
    text = text.replace('name = "t"', 'name = "t"\nrole = "isolator"')
    with pytest.raises(SpecError, match=r"^study.policies\[1\] = .*bad.npz.* records observation = 'raw'"):
        run_study(parse_spec(text), tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_an_integer_uniform_includes_both_ends():
    from scara_fault.study import sample_episode

    spec = parse_spec(
        spec_text(400, 100).replace("healthy_prob = 0.3", "healthy_prob = 0.0\njoint = {uniform = [0, 2]}")
    )
    joints = {sample_episode(spec, i)["row"]["fault_joint"] for i in range(400)}
    assert joints == {0, 1, 2}


@pytest.mark.parametrize("policies", ['["random"]', '["analytic-adaptive", "noftc"]'])
def test_results_do_not_depend_on_batching(tmp_path, policies):
    # The baselines run in the kernel (whole episodes per call), the random policy in
    # the Python step loop: either way an episode's row is the same in any batch.
    base = spec_text(40, 20).replace('policies = ["analytic-adaptive", "noftc"]', f"policies = {policies}")
    a = run_study(parse_spec(base), tmp_path / "a", progress=False)
    other = base.replace("chunk_size = 20", "chunk_size = 8").replace("num_envs = 32", "num_envs = 3")
    b = run_study(parse_spec(other), tmp_path / "b", progress=False)
    assert a["status"] == b["status"] == "complete"
    ta, tb = read_results(tmp_path / "a"), read_results(tmp_path / "b")
    assert ta.column_names == tb.column_names
    for col in ("engage_time", "outcome", "episode_return", "rmse_q1", "delay", "bank_joint"):
        x, y = ta.column(col).to_pylist(), tb.column(col).to_pylist()
        assert [repr(v) for v in x] == [repr(v) for v in y], col


# --- [env]: every kernel option is a study key, typed and range-checked by the kernel ---

ENV_SPEC = "[study]\nepisodes = 4\nchunk_size = 4\nnum_envs = 4\nmax_episode_steps = 400\n[env]\n"


def _toml(default: str) -> str:
    """The kernel table's displayed default as a TOML value."""
    return default.replace("(", "[").replace(")", "]").replace("True", "true").replace("False", "false")


def test_every_kernel_option_is_a_study_key_or_set_elsewhere():
    """The [env] schema is generated from the kernel's table: a key added there is a
    study key with no edit to the study package (each non-owned key, at its default, is
    accepted; each owned one is refused with the section that sets it)."""
    from scara_fault._core import CONFIG_KINDS, CONFIG_TABLE
    from scara_fault.study import ENV_OWNED

    assert set(ENV_OWNED) <= set(CONFIG_KINDS), set(ENV_OWNED) - set(CONFIG_KINDS)  # no stale entry
    accepted = 0
    for key, default, _, _ in CONFIG_TABLE:
        if key in ENV_OWNED:
            with pytest.raises(SpecError, match=f"^env.{key}: set by {ENV_OWNED[key].split(' ')[0]}"):
                parse_spec(f"{ENV_SPEC}{key} = 1\n")
            continue
        text = f"{ENV_SPEC}{key} = {_toml(default)}\n"
        spec = parse_spec(text)
        assert key in spec.params["env"], key
        accepted += 1
    assert accepted >= 40, accepted


@pytest.mark.parametrize(
    "line, kernel_kwargs",
    [
        ("threshold_safety = 1e9", {"threshold_safety": 1e9}),
        ("dt = {uniform = [0.001, 0.5]}", {"dt": 0.5}),
        ("kp = [1.0, 2.0]", {"kp": [1.0, 2.0]}),
        ('threshold = {choice = ["adaptive", "nope"]}', {"threshold": "nope"}),
        ("observer_gamma = [20.0, 30.0, 20.0]", {"observer_gamma": [20.0, 30.0, 20.0]}),
    ],
)
def test_env_options_are_refused_with_the_kernels_own_message(line, kernel_kwargs):
    from scara_fault._core import CoreEnv

    with pytest.raises((ValueError, TypeError)) as kernel:
        CoreEnv(role="supervisor", preset="randomized", **kernel_kwargs)
    key = line.split(" ")[0]
    with pytest.raises(SpecError) as spec:
        parse_spec(ENV_SPEC + line + "\n")
    assert str(spec.value) == f"env.{key}: {kernel.value}"


def test_the_study_sections_are_range_checked_by_the_kernel_too():
    """plant/uncertainty/faults keys with a kernel option take the kernel's range (one
    home), and the plant box is checked at its upper corner together."""
    with pytest.raises(SpecError, match=r"^uncertainty.noise_qd: noise_qd = 200 is out of range: must be in"):
        parse_spec("[study]\nepisodes = 4\n[uncertainty]\nnoise_qd = 200.0\n")
    # A payload the default gains cannot hold clear of the end stops (a study used to
    # accept up to 10 kg and fail when it ran); stiffer gains in [env] make it valid.
    with pytest.raises(SpecError, match=r"^plant.payload_max: kp\[2\] = 100: .* use kp\[2\] >= "):
        parse_spec("[study]\nepisodes = 4\n[plant]\npayload_max = 0.3\n")
    parse_spec("[study]\nepisodes = 4\n[plant]\npayload_max = 0.3\n[env]\nkp = [100.0, 100.0, 1000.0]\n")
    with pytest.raises(SpecError, match=r"^plant/uncertainty \(every range at its upper end\): kp\[2\]"):
        parse_spec(
            "[study]\nepisodes = 4\n[plant]\nmass_mismatch = {uniform = [0.0, 0.15]}\n"
            "payload_max = {uniform = [0.0, 0.1]}\n"
        )


def test_env_option_types_and_distributions():
    with pytest.raises(SpecError, match="^env.kp: a vec3 option takes a constant, not a distribution"):
        parse_spec(ENV_SPEC + "kp = {uniform = [1.0, 2.0]}\n")
    with pytest.raises(SpecError, match="^env.threshold_safety: expected a float"):
        parse_spec(ENV_SPEC + 'threshold_safety = "high"\n')
    with pytest.raises(SpecError, match="^env.nope: unknown key"):
        parse_spec(ENV_SPEC + "nope = 1\n")
    # The horizon check sees the shortest step the options allow.
    with pytest.raises(SpecError, match="episodes end at 2 s"):
        parse_spec(ENV_SPEC + "dt = {choice = [0.001, 0.0005]}\n")


def test_env_options_are_drawn_per_episode_and_reach_the_kernel():
    from scara_fault.study import run_chunk, sample_episode

    base = parse_spec(ENV_SPEC)
    varied = parse_spec(ENV_SPEC + "threshold_safety = {uniform = [0.8, 1.2]}\n")
    deaf = parse_spec(
        ENV_SPEC + "threshold_safety = 1e5\nthreshold_floor = 1e3\nkinematic_floor = 1e3\ntorque_floor = 1e5\n"
    )
    # A spec without [env] draws exactly what it did (its episodes and digest are pinned
    # by tests/fingerprints.json); the [env] draws come after every other draw.
    assert "env" not in base.params
    for i in range(4):
        a, b = sample_episode(base, i), sample_episode(varied, i)
        assert {k: v for k, v in b["row"].items() if k != "threshold_safety"} == a["row"]
        assert 0.8 <= b["env"]["threshold_safety"] == b["row"]["threshold_safety"] <= 1.2
    rows = run_chunk(deaf, 0)
    assert {r["outcome"] for r in rows} <= {"correct", "missed"}, "thresholds raised by [env] never alarm"
    assert any(r["outcome"] == "detected" for r in run_chunk(base, 0) if r["policy"] == "analytic-adaptive")


def test_report_draws_the_env_options_a_study_varies(tmp_path):
    from scara_fault.report import make_report

    env = "\n[env]\nthreshold_safety = {uniform = [0.8, 1.2]}\ntorque_floor = {choice = [0.05, 0.1]}\n"
    text = spec_text(48, 48) + env
    run_study(parse_spec(text), tmp_path, progress=False)
    report = make_report(tmp_path, plots=False).read_text()
    assert "vs threshold_safety (-)" in report and "vs torque_floor (N m)" in report


def test_the_kernel_build_is_read_once_per_process(tmp_path, monkeypatch):
    """kernel_build() hashes the native module's file on its first call only: a rebuild
    that replaces the file later (the .so of an editable install) does not change what
    a running process records."""
    import scara_fault.study.spec as spec_mod

    first = spec_mod.kernel_build()
    assert len(first) == 64 or first == "unknown"
    monkeypatch.setattr(spec_mod, "_file_sha256", lambda path: "changed")
    assert spec_mod.kernel_build() == first
