import os

import pytest
import torch
from hypothesis import HealthCheck, settings

settings.register_profile(
    "default",
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile(
    "ci",
    max_examples=30,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    print_blob=True,
)
settings.register_profile(
    "thorough", max_examples=500, deadline=None, suppress_health_check=list(HealthCheck)
)
settings.load_profile(
    os.environ.get("HYPOTHESIS_PROFILE", "ci" if os.environ.get("CI") else "default")
)

torch.set_num_threads(min(2, torch.get_num_threads()))

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=DEVICES)
def device(request):
    return torch.device(request.param)


@pytest.fixture(scope="session")
def script():
    """``script("examples/fit_many_fields.py")``: the script as a module
    (:func:`scripts.load_script`)."""
    from scripts import load_script

    return load_script


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    """The built-in ``tiny`` synthetic scene (seed 0), generated once per test session; tests
    that change it copy it first."""
    pytest.importorskip("PIL")
    from vmap_slam.data import generate

    return generate("tiny", seed=0, out=tmp_path_factory.mktemp("tiny"))
