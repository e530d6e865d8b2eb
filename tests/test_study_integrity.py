"""A study folder verifies itself: every damaged, missing, copied or foreign chunk and
a lost or empty ``study.json`` is found, and either repaired by recomputation or
refused with a message; a second run on a folder in use touches nothing."""

import json
import shutil
import subprocess
import sys
import time

import pytest
from test_study import assert_same, spec_text

from scara_fault.study import (
    StudyIntegrityError,
    StudyLockedError,
    parse_spec,
    read_results,
    run_study,
    verify_study,
)

TEXT = spec_text(48, 12)  # 4 chunks of 12 episodes, 2 policies: 24 rows each


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    run_study(parse_spec(TEXT), out, progress=False)
    return out


@pytest.fixture
def study(reference, tmp_path):
    out = tmp_path / "study"
    shutil.copytree(reference, out)
    return out


def chunk(out, i):
    return out / "chunks" / f"chunk-{i:06d}.parquet"


def repaired_equals_reference(out, reference, computed):
    with pytest.raises(StudyIntegrityError):
        read_results(out)
    status = run_study(parse_spec(TEXT), out, progress=False)
    assert status["status"] == "complete" and status["computed"] == computed, status
    assert status["repaired"], "the repair must be reported"
    assert verify_study(out).complete
    assert_same(read_results(out), read_results(reference))
    return status


def test_a_complete_study_verifies_and_a_rerun_recomputes_nothing(study, reference):
    check = verify_study(study)
    assert check.complete and sorted(check.good) == [0, 1, 2, 3]
    manifest = json.loads((study / "manifest.json").read_text())
    assert sorted(manifest["chunks"]) == ["0", "1", "2", "3"]
    status = run_study(parse_spec(TEXT), study, progress=False)
    assert status == {**status, "status": "already complete", "computed": 0, "repaired": []}


def test_a_deleted_chunk_is_recomputed_even_with_done_present(study, reference):
    chunk(study, 2).unlink()
    assert (study / "DONE").exists()
    status = repaired_equals_reference(study, reference, computed=1)
    assert any("DONE" in n for n in status["repaired"])


@pytest.mark.parametrize("damage", ["truncate", "empty", "bitflip", "garbage"])
def test_a_damaged_chunk_is_set_aside_and_recomputed(study, reference, damage):
    path = chunk(study, 1)
    data = bytearray(path.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "empty":
        data = bytearray()
    elif damage == "bitflip":
        data[len(data) // 2] ^= 0x10
    else:
        data = bytearray(b"not parquet at all")
    path.write_bytes(bytes(data))
    check = verify_study(study)
    assert not check.complete and path in check.bad
    status = repaired_equals_reference(study, reference, computed=1)
    assert list((study / "quarantine").iterdir()), "the damaged file is kept, not deleted"
    assert any("chunk-000001" in n for n in status["repaired"])


@pytest.mark.parametrize("manifest", [True, False])
def test_copied_and_swapped_chunks_are_found_with_or_without_the_manifest(study, reference, manifest):
    if not manifest:
        (study / "manifest.json").unlink()
    a, b, c = (chunk(study, i).read_bytes() for i in (0, 1, 2))
    chunk(study, 1).write_bytes(a)  # chunk 0 copied over chunk 1: duplicated episodes
    chunk(study, 2).write_bytes(c)
    chunk(study, 3).write_bytes(b)  # chunk 1's content where chunk 3 belongs
    check = verify_study(study)
    wrong = {"chunk-000001.parquet", "chunk-000003.parquet"}
    if manifest:
        assert {p.name for p in check.bad} == wrong, check.problems
    else:
        # Without the manifest no chunk can be certified (an edited value passes every
        # content check): all are set aside, the copied ones for their content.
        assert {p.name for p in check.bad} == wrong | {"chunk-000000.parquet", "chunk-000002.parquet"}
        assert any("manifest.json is missing" in p for p in check.problems)
        assert sum("a copied or swapped chunk" in p or "once per policy" in p for p in check.problems) == 2
    repaired_equals_reference(study, reference, computed=2 if manifest else 4)


def test_an_extra_chunk_file_is_refused_by_read_results(study, reference):
    shutil.copy(chunk(study, 0), chunk(study, 7))
    with pytest.raises(StudyIntegrityError, match="not a chunk of this study"):
        read_results(study)
    run_study(parse_spec(TEXT), study, progress=False)
    assert not chunk(study, 7).exists()
    assert_same(read_results(study), read_results(reference))


@pytest.mark.parametrize("how", ["removed", "empty", "garbage"])
def test_a_lost_study_json_is_rebuilt_for_the_same_spec_only(study, reference, how):
    meta = study / "study.json"
    if how == "removed":
        meta.unlink()
    else:
        meta.write_text("" if how == "empty" else "{not json")
    other = parse_spec(TEXT.replace("seed = 3", "seed = 4"))
    with pytest.raises(ValueError, match="another study"):
        run_study(other, study, progress=False)
    status = run_study(parse_spec(TEXT), study, progress=False)
    assert status["computed"] == 0 and any("study.json" in n for n in status["repaired"])
    assert json.loads(meta.read_text())["digest"] == parse_spec(TEXT).digest
    assert_same(read_results(study), read_results(reference))


def test_report_refuses_an_incomplete_folder(study):
    from scara_fault.report import make_report

    chunk(study, 0).unlink()
    with pytest.raises(StudyIntegrityError, match="chunk-000000.parquet is missing"):
        make_report(study)
    with pytest.warns(UserWarning, match="verified chunk"):
        assert read_results(study, allow_incomplete=True).num_rows == 72


HOLD = """
import sys, time
from pathlib import Path
from scara_fault.study.storage import _Folder
f = _Folder(Path(sys.argv[1]))
print("held", flush=True)
time.sleep(60)
"""


def test_a_second_run_on_a_folder_in_use_refuses_and_touches_nothing(study):
    tmp = study / "chunks" / ".chunk-000002-inflight.tmp"  # the other run's chunk in flight
    tmp.write_bytes(b"partial")
    chunk(study, 2).unlink()
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(study)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(StudyLockedError, match=rf"in use by another scara-fault run \(pid {holder.pid}"):
            run_study(parse_spec(TEXT), study, progress=False)
        assert tmp.read_bytes() == b"partial" and not chunk(study, 2).exists()
    finally:
        holder.kill()
        holder.wait()
    time.sleep(0.05)
    status = run_study(parse_spec(TEXT), study, progress=False)  # the lock died with its holder
    assert status["computed"] == 1 and not tmp.exists()


@pytest.mark.parametrize(("out", "match"), [("", "not empty"), ("FILE", "is a file")])
def test_bad_output_folders_are_refused_by_name(tmp_path, out, match):
    if out == "FILE":
        out = tmp_path / "a-file"
        out.write_text("x")
    with pytest.raises(ValueError, match=match):
        run_study(parse_spec(TEXT), out, progress=False)
