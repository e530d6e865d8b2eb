"""Domain-randomised fault studies: a TOML spec, chunked Parquet results, resume.

A study samples, per episode, the modelling uncertainty and the faults from the
distributions of its spec (seeded by the master seed and the episode index only),
runs every listed policy on the same episodes through the batched kernel, and writes
one row per (episode, policy) with every sampled parameter, the fault ground truth and
the benchmark metrics (``scara_fault.benchmark``).

Results go to ``OUT/chunks/chunk-NNNNNN.parquet``, each written to a temporary file
and renamed into place when complete, so a study killed at any point loses at most the
chunks in flight; running the same command again resumes, and a finished study
(``OUT/DONE``) recomputes nothing. ``backend="ray"`` runs chunks as Ray tasks (on a
local instance or, with ``address``, an existing cluster) and produces the same bytes.

The folder knows what it ran: ``study.json`` records the spec and every other input
that decides the rows (:func:`study_inputs`: each policy's content, the package version,
the kernel build), and a resume with any of them changed raises
:class:`StudyInputsChangedError` naming it. The folder verifies itself: each chunk
carries its identity (spec and inputs digests, index, episode range, rows) in its
Parquet metadata and page checksums, and its sha256 in the manifest
(``OUT/manifest.json``, written in full at a run's start and end, plus
``OUT/manifest.journal``, one line appended per committed chunk); ``study.json``,
``manifest.json`` and ``DONE`` are written atomically. :func:`verify_study` checks all
of it; :func:`run_study` moves whatever is wrong to ``OUT/quarantine/`` and recomputes
it, :func:`read_results` refuses an incomplete folder (:class:`StudyIntegrityError`).
A run holds an exclusive lock on the folder (:class:`StudyLockedError` for a second
one). A spec runs no code (:func:`code_in_spec`) unless ``run_study(...,
allow_code=True)`` (``--allow-code``) says so.

Spec (all sections optional except ``[study]``; a value is a constant or one of
``{uniform = [lo, hi]}``, ``{loguniform = [lo, hi]}``, ``{choice = [a, b, ...]}``)::

    [study]
    episodes = 100000        # > 0
    seed = 1                 # master seed, >= 0
    chunk_size = 2000        # episodes per committed chunk
    policies = ["analytic-adaptive", "noftc"]
    role = "supervisor"      # or "isolator"
    max_episode_steps = 500
    preset = "randomized"    # the base of every episode's env
    vecnormalize = "load"    # or "ignore": a .zip policy's vecnormalize.pkl (a pickle; needs --allow-code)

    [plant]                  # the true plant is drawn around the nominal
    mass_mismatch = {uniform = [0.0, 0.1]}
    length_mismatch = 0.02
    payload_max = {uniform = [0.0, 0.1]}

    [uncertainty]
    friction_viscous = 0.1
    friction_coulomb = 0.1
    disturbance = {loguniform = [0.01, 1.0]}
    noise_q = 1e-4
    noise_qd = {choice = [1e-3, 3e-3]}

    [faults]
    healthy_prob = 0.2
    kind = {choice = ["viscous", "coulomb", "actuator_gain"]}
    joint = {choice = [0, 1, 2]}                # an integer: uniform = [0, 2] includes both ends
    magnitude_scale = {uniform = [0.1, 2.0]}   # times the kind's mid-range magnitude
    onset = {uniform = [1.0, 3.0]}
    profile = "abrupt"

    [reference]
    random = true

    [env]                    # any other kernel option (scara_fault.CONFIG_TABLE), its range the kernel's
    threshold_safety = {uniform = [0.8, 1.2]}
    kp = [100.0, 100.0, 150.0]

The ``[env]`` section is generated from the kernel's config table: every option not
set by another section (``[study]`` holds ``role`` and ``preset``, ``[plant]`` and
``[uncertainty]`` the scenario box, ``[faults]`` the sampler's fault keys,
``[reference]`` the reference) is a key, typed by the table (a scalar option takes a
constant or a distribution, a list-valued one a constant) and range-checked by the
kernel itself when the spec is read, so an option added to the kernel is a study key
with no edit here. Drawn ``[env]`` values are columns of the results.
"""

from __future__ import annotations

from scara_fault.study.runner import run_chunk as run_chunk
from scara_fault.study.runner import run_study
from scara_fault.study.spec import ENV_OWNED as ENV_OWNED
from scara_fault.study.spec import (
    SpecError,
    StudySpec,
    code_in_spec,
    kernel_build,
    load_spec,
    packaged_specs,
    parse_spec,
    policy_digest,
    study_inputs,
)
from scara_fault.study.spec import sample_episode as sample_episode
from scara_fault.study.storage import (
    StudyCheck,
    StudyInputsChangedError,
    StudyIntegrityError,
    StudyLockedError,
    read_results,
    verify_study,
)

__all__ = [
    "SpecError",
    "StudyCheck",
    "StudyInputsChangedError",
    "StudyIntegrityError",
    "StudyLockedError",
    "StudySpec",
    "code_in_spec",
    "kernel_build",
    "load_spec",
    "packaged_specs",
    "parse_spec",
    "policy_digest",
    "read_results",
    "run_study",
    "study_inputs",
    "verify_study",
]
