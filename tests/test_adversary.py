"""The reproducers of "Nothing silently wrong, round two", one test each: saved states
that could hang, studies that could mix models or run code, settings that switched
detection off, manifests that grew quadratically, verification gaps, failures after a
folder was claimed, and the smaller ones (memory, messages, temporaries, modes,
seeds, threads)."""

import json
import os
import shutil
import stat
import threading
import zipfile

import gymnasium as gym
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from saved_state import payload, seal
from test_study import assert_same, spec_text

from scara_fault import ScaraArm, ScaraFaultEnv, ScaraFaultVectorEnv
from scara_fault._core import CoreEnv
from scara_fault.registry import packaged_models
from scara_fault.study import (
    SpecError,
    StudyInputsChangedError,
    StudyIntegrityError,
    code_in_spec,
    parse_spec,
    read_results,
    run_study,
    verify_study,
)
from scara_fault.study.storage import _append_journal

SUPERVISOR = packaged_models()["ppo-supervisor-standard"]
OTHER_SUPERVISOR = packaged_models()["ppo-or-analytic-standard"]


# ----------------------------------------------------------------- 1. saved states
def _varint_start(b: bytes, end: int) -> int:
    s = end - 1
    while s > 0 and b[s - 1] & 0x80:
        s -= 1
    return s


def test_a_zero_rng_state_is_refused_not_a_hang():
    env = gym.make("ScaraFault-v0")
    env.reset(seed=3)
    env.step(0)
    blob = env.unwrapped._core.__reduce__()[1][0]
    p = payload(blob)
    steps = _varint_start(p, len(p))
    rng = _varint_start(p, steps)
    zero = p[:rng] + b"\x00" + p[steps:]
    with pytest.raises(ValueError, match="RNG state"):
        CoreEnv._from_state(seal(zero))
    # The reproducer as written (the varint replaced, the checksum left as it was).
    with pytest.raises(ValueError, match="checksum"):
        CoreEnv._from_state(blob[:4] + zero + blob[-4:])
    assert CoreEnv._from_state(seal(p)).step(0) is not None


def test_every_single_bit_flip_of_a_state_is_refused():
    env = gym.make("ScaraFault-v0")
    env.reset(seed=5)
    for _ in range(20):
        env.step(1)
    blob = bytearray(env.unwrapped._core.__reduce__()[1][0])
    rng = np.random.default_rng(0)
    for at in rng.integers(0, len(blob), 300):
        b = bytearray(blob)
        b[at] ^= 1 << int(rng.integers(0, 8))
        with pytest.raises(ValueError, match="saved state|checksum|SFS|format"):
            CoreEnv._from_state(bytes(b))


# ------------------------------------------------------- 3, 4. settings and panics
@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"initial_offset": 1e308}, "initial_offset"),
        ({"initial_offset": 9e307}, "initial_offset"),
        ({"kinematic_gain": 1e-11}, "kinematic_gain"),
        ({"magnitude_scale": (0.0, 1.7e308)}, "magnitude_scale"),
        ({"m3": 5e-324}, "m3"),
    ],
)
def test_settings_that_broke_the_kernel_are_refused_by_name(kwargs, name):
    with pytest.raises(ValueError, match=rf"^{name}(\[\d\])? = .* is out of range"):
        ScaraFaultEnv(**kwargs)


def test_magnitude_scale_at_its_limit_resets_at_every_seed():
    env = ScaraFaultEnv(magnitude_scale=(0.0, 100.0), healthy_prob=0.0)
    for seed in range(200):
        obs, info = env.reset(seed=seed)
        assert np.all(np.isfinite(obs))


def test_a_small_kinematic_gain_still_detects_a_sensor_bias():
    # Below the accepted range the kinematic threshold was NaN and this was never detected.
    fault = [{"kind": "sensor_bias", "joint": 0, "magnitude": 0.05, "onset": 1.0}]
    env = ScaraFaultEnv(ground_truth=True, kinematic_gain=0.01, noise_q=0.0, noise_qd=0.0)
    obs, _ = env.reset(seed=1, options={"faults": fault})
    for _ in range(300):
        obs, _, term, trunc, info = env.step(0)
        assert not any(np.any(np.isnan(np.asarray(v, dtype=float))) for v in info.values() if _numeric(v))
        assert np.all(np.isfinite(obs))
        if np.isfinite(info["alarm_time_kinematic"]) or term or trunc:
            break
    assert 1.0 <= info["alarm_time_kinematic"] < 1.1, info["alarm_time_kinematic"]


def _numeric(v):
    return isinstance(v, (int, float, np.ndarray, np.floating)) and not isinstance(v, bool)


def test_configure_is_all_or_nothing_and_the_batch_steps_on():
    venv = ScaraFaultVectorEnv(num_envs=2)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"configs\[0\]: initial_offset"):
        venv.configure([{"initial_offset": 1e308}, None])
    with pytest.raises(ValueError, match=r"configs\[1\]"):
        venv.configure([{"noise_q": 0.0}, {"m3": 5e-324}])
    venv.reset(seed=0)
    obs, *_ = venv.step(np.zeros(2, dtype=np.int64))
    assert np.all(np.isfinite(obs))
    # Entry 0 of the refused call was not applied: the batch is as it was.
    ref = ScaraFaultVectorEnv(num_envs=2)
    ref.reset(seed=0)
    assert np.array_equal(ref.step(np.zeros(2, dtype=np.int64))[0], obs)


def test_scara_arm_refuses_bools_and_inputs_that_overflow():
    with pytest.raises(TypeError, match="m1 must be a float"):
        ScaraArm(m1=True)
    arm = ScaraArm()
    with pytest.raises(ValueError, match=r"qd\[0\] = .* is out of range"):
        arm.coriolis([0.0, 0.5, 0.1], [1e155, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"tau\[2\]"):
        arm.forward_dynamics([0.0, 0.5, 0.1], [0.0, 0.0, 0.0], [0.0, 0.0, 1e300])
    assert np.all(np.isfinite(arm.forward_dynamics([1e6, 0.5, 0.1], [1e6, -1e6, 1e6], [1e12, 1e12, 1e12])))


# ---------------------------------------------------------- 2. a study's identity
def _npz_spec(episodes, chunk, policy):
    return spec_text(episodes, chunk).replace(
        'policies = ["analytic-adaptive", "noftc"]', f'policies = ["analytic-adaptive", "{policy}"]'
    )


def test_a_swapped_model_is_refused_at_resume_naming_the_policy(tmp_path):
    model = tmp_path / "m" / "policy.npz"
    model.parent.mkdir()
    shutil.copy(SUPERVISOR, model)
    spec = parse_spec(_npz_spec(24, 6, model))
    out = tmp_path / "study"
    run_study(spec, out, progress=False)
    for c in (2, 3):  # as if killed after two chunks
        (out / "chunks" / f"chunk-{c:06d}.parquet").unlink()
    (out / "DONE").unlink()
    shutil.copy(OTHER_SUPERVISOR, model)  # another model under the same name
    with pytest.raises(StudyInputsChangedError, match=rf"content of policy '{model}'"):
        run_study(spec, out, progress=False)
    assert not (out / "chunks" / "chunk-000002.parquet").exists()
    shutil.copy(SUPERVISOR, model)  # the original back: the resume goes on
    assert run_study(spec, out, progress=False)["computed"] == 2
    assert verify_study(out).complete


def test_a_chunk_computed_with_other_inputs_is_set_aside(tmp_path):
    model = tmp_path / "m" / "policy.npz"
    model.parent.mkdir()
    shutil.copy(SUPERVISOR, model)
    spec = parse_spec(_npz_spec(12, 6, model))
    a, b = tmp_path / "a", tmp_path / "b"
    run_study(spec, a, progress=False)
    shutil.copy(OTHER_SUPERVISOR, model)
    run_study(spec, b, progress=False)
    # b's chunk 1 (the other model) copied into a, with a's manifest made to match it.
    shutil.copy(b / "chunks" / "chunk-000001.parquet", a / "chunks" / "chunk-000001.parquet")
    m = json.loads((a / "manifest.json").read_text())
    m["chunks"]["1"] = json.loads((b / "manifest.json").read_text())["chunks"]["1"]
    (a / "manifest.json").write_text(json.dumps(m))
    check = verify_study(a)
    assert [p.name for p in check.bad] == ["chunk-000001.parquet"], check.problems
    assert "other policies or another kernel" in check.problems[0]


# ------------------------------------------------------------ 5. specs run no code
def test_a_spec_that_imports_or_unpickles_is_refused_without_the_flag(tmp_path, monkeypatch):
    (tmp_path / "evil_pol.py").write_text(
        "from pathlib import Path\nPath(__file__).with_name('RAN').write_text('x')\n"
        "class P:\n    def __init__(self, env=None):\n        pass\n"
        "    def predict(self, obs, **kw):\n        return obs[..., 0] * 0, None\n"
    )
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    for policy, what in (("evil_pol:P", "imported"), ("this:s", "imported")):
        spec = parse_spec(_npz_spec(4, 4, policy))
        with pytest.raises(SpecError, match=rf"runs code \(its module is {what}\).*--allow-code"):
            run_study(spec, tmp_path / "out", progress=False)
    assert not (tmp_path / "RAN").exists() and not (tmp_path / "out").exists()
    zipped = tmp_path / "z" / "model.zip"
    zipped.parent.mkdir()
    zipped.write_bytes(b"PK")  # never opened: refused on its kind
    spec = parse_spec(_npz_spec(4, 4, zipped).replace("[study]\n", '[study]\nvecnormalize = "load"\n', 1))
    with pytest.raises(SpecError, match=r"\.zip is unpickled.*vecnormalize.pkl"):
        run_study(spec, tmp_path / "out", progress=False)
    # Named explicitly, the module runs.
    spec = parse_spec(_npz_spec(4, 4, "evil_pol:P"))
    run_study(spec, tmp_path / "ok", progress=False, allow_code=True)
    assert (tmp_path / "RAN").exists()


def test_the_cli_study_names_the_flag(tmp_path, capsys, monkeypatch):
    from scara_fault.cli import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "s.toml").write_text(_npz_spec(4, 4, "os:getcwd"))
    assert main(["study", "s.toml", "--out", "o", "--quiet"]) == 2
    assert "--allow-code" in capsys.readouterr().err and not (tmp_path / "o").exists()


# ----------------------------------------------------------- 6. an append-only manifest
def test_committing_a_chunk_never_rewrites_the_manifest(tmp_path, monkeypatch):
    import scara_fault.study.runner as runner
    import scara_fault.study.storage as storage

    writes = []
    real = storage._write_manifest
    for module in (runner, storage):  # the runner's and the storage's calls
        monkeypatch.setattr(module, "_write_manifest", lambda *a: (writes.append(1), real(*a)))
    run_study(parse_spec(spec_text(40, 4)), tmp_path / "s", progress=False)  # 10 chunks
    assert len(writes) == 2, "the full manifest is written at the start and the end only"
    assert not (tmp_path / "s" / "manifest.journal").exists()
    assert len(json.loads((tmp_path / "s" / "manifest.json").read_text())["chunks"]) == 10


def test_a_journal_entry_survives_a_kill_and_a_torn_line_is_ignored(tmp_path):
    out = tmp_path / "s"
    spec = parse_spec(spec_text(24, 6))
    run_study(spec, out, progress=False)
    m = json.loads((out / "manifest.json").read_text())
    # As a kill leaves it: the compacted manifest without chunks 2-3, their entries
    # in the journal, the last line torn.
    entries = [m["chunks"].pop("2"), m["chunks"].pop("3")]
    (out / "manifest.json").write_text(json.dumps(m))
    for e in entries:
        _append_journal(out, e)
    with (out / "manifest.journal").open("ab") as fh:
        fh.write(b'{"digest":"')
    (out / "DONE").unlink()
    assert verify_study(out).complete
    assert run_study(spec, out, progress=False)["computed"] == 0


# -------------------------------------------------------------- 7. verification gaps
@pytest.fixture
def done(tmp_path):
    out = tmp_path / "s"
    run_study(parse_spec(spec_text(24, 6)), out, progress=False)
    return out


def _rewrite_chunk(out, c, table):
    """Replace chunk ``c`` by ``table`` (its identity kept) and make the manifest match."""
    path = out / "chunks" / f"chunk-{c:06d}.parquet"
    meta = pq.read_schema(path).metadata
    pq.write_table(table.replace_schema_metadata(meta), path)
    m = json.loads((out / "manifest.json").read_text())
    import hashlib

    m["chunks"][str(c)]["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    m["chunks"][str(c)]["bytes"] = path.stat().st_size
    (out / "manifest.json").write_text(json.dumps(m))


def test_a_chunk_whose_policy_labels_are_wrong_is_found(done):
    path = done / "chunks" / "chunk-000001.parquet"
    t = pq.read_table(path)
    t = t.set_column(t.schema.get_field_index("policy"), "policy", pa.array(["noftc"] * t.num_rows))
    _rewrite_chunk(done, 1, t)
    with pytest.raises(StudyIntegrityError, match="once per policy"):
        read_results(done)


def test_a_chunk_with_missing_columns_is_found(done):
    t = pq.read_table(done / "chunks" / "chunk-000002.parquet", columns=["episode"])
    _rewrite_chunk(done, 2, t)
    with pytest.raises(StudyIntegrityError, match="no policy column"):
        read_results(done)


def test_a_chunk_with_an_extra_column_is_found(done):
    t = pq.read_table(done / "chunks" / "chunk-000002.parquet")
    _rewrite_chunk(done, 2, t.append_column("x", pa.array([1.0] * t.num_rows)))
    with pytest.raises(StudyIntegrityError, match="columns differ"):
        read_results(done)


def test_an_edited_chunk_without_its_manifest_is_not_certified(done):
    (done / "manifest.json").unlink()
    path = done / "chunks" / "chunk-000000.parquet"
    t = pq.read_table(path)
    meta = t.schema.metadata
    t = t.set_column(t.schema.get_field_index("score"), "score", pa.array([100.0] * t.num_rows))
    pq.write_table(t.replace_schema_metadata(meta), path)
    check = verify_study(done)
    assert not check.complete and any("manifest.json is missing" in p for p in check.problems)
    status = run_study(parse_spec(spec_text(24, 6)), done, progress=False)
    assert status["computed"] == 4
    assert read_results(done).column("score").to_numpy().max() <= 100.0
    assert not np.all(read_results(done).column("score").to_numpy() == 100.0)


def test_a_manifest_entry_without_its_keys_does_not_crash_the_resume(done):
    m = json.loads((done / "manifest.json").read_text())
    del m["chunks"]["1"]["first"], m["chunks"]["1"]["stop"]
    (done / "manifest.json").write_text(json.dumps(m))
    status = run_study(parse_spec(spec_text(24, 6)), done, progress=False)
    assert status["computed"] == 1 and any("malformed" in n for n in status["repaired"])


def test_a_symlinked_chunks_folder_is_refused_and_the_other_study_untouched(done, tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    os.symlink(done / "chunks", other / "chunks")
    before = {p.name: p.read_bytes() for p in (done / "chunks").iterdir()}
    with pytest.raises(ValueError, match="symbolic link"):
        run_study(parse_spec(spec_text(24, 6).replace("seed = 3", "seed = 4")), other, progress=False)
    assert {p.name: p.read_bytes() for p in (done / "chunks").iterdir()} == before


# ------------------------------------------------------- 8. checked before claiming
@pytest.mark.parametrize("threshold", ["nan", "inf", "0", "-1", "1e300"])
def test_bad_fixed_thresholds_are_refused_by_the_spec(threshold):
    with pytest.raises(SpecError, match=r"study.policies\[1\].*fixed threshold"):
        parse_spec(_npz_spec(4, 4, f"analytic-fixed:{threshold}"))


def test_a_misspelt_module_fails_before_the_folder_exists(tmp_path):
    spec = parse_spec(_npz_spec(4, 4, "scara_fault.policiez:NoFTC"))
    with pytest.raises(SpecError, match="cannot be loaded"):
        run_study(spec, tmp_path / "out", progress=False, allow_code=True)
    assert not (tmp_path / "out").exists()
    # The corrected spec then runs in that folder.
    fixed = parse_spec(_npz_spec(4, 4, "scara_fault.policies:NoFTC"))
    assert run_study(fixed, tmp_path / "out", progress=False, allow_code=True)["status"] == "complete"


def test_a_history_model_runs_in_a_study_by_file_or_by_name(tmp_path):
    named = parse_spec(_npz_spec(8, 8, "ppo-supervisor-standard"))
    assert not code_in_spec(named)
    run_study(named, tmp_path / "n", progress=False)
    spec = parse_spec(_npz_spec(8, 8, SUPERVISOR))
    run_study(spec, tmp_path / "s", progress=False)
    t = read_results(tmp_path / "s")
    assert sorted(set(t.column("policy").to_pylist())) == ["analytic-adaptive", "ppo-supervisor-standard (npz)"]
    # The same model by name gives the same rows.
    assert_same(read_results(tmp_path / "n"), t)


# ---------------------------------------------------------------------- 9. smaller
def test_a_decompression_bomb_npz_is_refused_without_the_memory(tmp_path):
    bomb = tmp_path / "bomb.npz"
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z:
        with z.open("w0.npy", "w", force_zip64=True) as fh:
            np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": (2**25,)})
            block = bytes(1 << 20)
            for _ in range(300):
                fh.write(block)
    assert bomb.stat().st_size < 2 << 20
    from scara_fault.mlp import load_npz

    with pytest.raises(ValueError, match="unpacks to 300 MiB"):
        load_npz(bomb)


def test_a_killed_runs_temporaries_are_cleaned(done):
    for name in (".manifest.json-x.tmp", ".study.json-y.tmp", ".DONE-z.tmp", "..owner.json-w.tmp"):
        (done / name).write_bytes(b"partial")
    (done / "DONE").unlink()
    status = run_study(parse_spec(spec_text(24, 6)), done, progress=False)
    assert not list(done.glob(".*.tmp")) and any("temporary" in n for n in status["repaired"])


def test_result_files_follow_the_umask(tmp_path):
    old = os.umask(0o002)
    try:
        run_study(parse_spec(spec_text(12, 6)), tmp_path / "s", progress=False)
    finally:
        os.umask(old)
    for p in [*(tmp_path / "s" / "chunks").iterdir(), tmp_path / "s" / "study.json", tmp_path / "s" / "manifest.json"]:
        assert stat.S_IMODE(p.stat().st_mode) == 0o664, p


def test_ctrl_c_says_what_is_on_disk(done, capsys, monkeypatch):
    import scara_fault.study as study
    from scara_fault.cli import main

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(study, "run_study", interrupted)
    spec = done.parent / "s.toml"
    spec.write_text(spec_text(24, 6))
    assert main(["study", str(spec), "--out", str(done), "--quiet"]) == 130
    err = capsys.readouterr().err
    assert "4 chunk(s) are in" in err and "resume" in err and "no results were written" not in err


def test_the_vector_env_takes_a_numpy_integer_seed():
    a, b = ScaraFaultVectorEnv(num_envs=2), ScaraFaultVectorEnv(num_envs=2)
    assert np.array_equal(a.reset(seed=np.int64(3))[0], b.reset(seed=3)[0])


def test_a_second_thread_gets_a_message_that_says_so():
    n = 1024
    venv = ScaraFaultVectorEnv(num_envs=n, num_threads=1)
    venv.reset(seed=0)
    errors, go = [], threading.Event()

    def stepper():
        go.set()
        for _ in range(100):
            try:
                venv.step(np.zeros(n, dtype=np.int64))
            except RuntimeError as exc:  # the main thread was inside the step
                errors.append(str(exc))

    t = threading.Thread(target=stepper)
    t.start()
    go.wait()
    while t.is_alive() and not errors:
        try:
            venv.step(np.zeros(n, dtype=np.int64))
        except RuntimeError as exc:
            errors.append(str(exc))
    t.join()
    if errors:  # the threads met inside a step (they almost always do)
        assert "another thread" in errors[0] and "one thread at a time" in errors[0]
