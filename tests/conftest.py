import pytest

import scara_fault  # noqa: F401  (registers ScaraFault-v0)


@pytest.fixture(params=["supervisor", "isolator", "controller"])
def role(request):
    return request.param
