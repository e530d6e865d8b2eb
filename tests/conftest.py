import pytest

import scara_fault  # noqa: F401  (registers ScaraFault-v0)


@pytest.fixture(params=["supervisor", "isolator", "controller"])
def role(request):
    return request.param


@pytest.fixture(autouse=True, scope="session")
def _sb3_logs_in_a_test_folder(tmp_path_factory):
    # Stable-Baselines3 makes an (empty) SB3-<time> folder in the system's temp dir for
    # every `learn` without a logger; keep them in pytest's own temp folder (also for
    # the CLI subprocesses, which inherit the environment).
    import os

    old = os.environ.get("SB3_LOGDIR")
    os.environ["SB3_LOGDIR"] = str(tmp_path_factory.mktemp("sb3_logs"))
    yield
    if old is None:
        os.environ.pop("SB3_LOGDIR", None)
    else:
        os.environ["SB3_LOGDIR"] = old
