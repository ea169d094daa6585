import os

import numpy as np
import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(autouse=True, scope="session")
def _sb3_logs_in_pytests_temp_dir(tmp_path_factory):
    """SB3's ``learn()`` makes a log folder in the system temp dir unless ``SB3_LOGDIR`` names
    one (the subprocesses of the tests inherit it): keep it under pytest's."""
    os.environ.setdefault("SB3_LOGDIR", str(tmp_path_factory.mktemp("sb3")))
