import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def composition_cache(tmp_path_factory):
    """One demonstration cache for the composition tests of every module: the same (task, n,
    seed) sets are generated once per session (their demonstrations dominate those tests)."""
    return tmp_path_factory.mktemp("composition-cache")
