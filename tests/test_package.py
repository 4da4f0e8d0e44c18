"""Packaging conventions: no import side effects, thread pinning on request, CLI behaviour."""

import json
import os
import subprocess
import sys

import numpy  # noqa: F401  (loads the BLAS pools the pinning test inspects)
import pytest

import taskmp_drake
from taskmp_drake._threads import pin_blas_threads

_PROBE = r"""
import json, os, sys
import numpy, scipy.linalg  # load BLAS first, as a host program would
from threadpoolctl import threadpool_info
keys = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "MPLBACKEND")
before = ([(d["internal_api"], d["num_threads"]) for d in threadpool_info()],
          {k: os.environ.get(k) for k in keys})
import taskmp_drake, taskmp_drake.promp, taskmp_drake.runlog, taskmp_drake.cli
after = ([(d["internal_api"], d["num_threads"]) for d in threadpool_info()],
         {k: os.environ.get(k) for k in keys})
print(json.dumps({"before": before, "after": after,
                  "matplotlib": "matplotlib.pyplot" in sys.modules}))
"""


def _clean_env(**extra):
    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "MPLBACKEND")}
    env.update(extra)
    return env


def test_import_changes_no_thread_pool_env_or_backend():
    """In a fresh process with 2-thread pools: importing the package leaves them at 2."""
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, check=True,
                         env=_clean_env(OPENBLAS_NUM_THREADS="2", OMP_NUM_THREADS="2"))
    res = json.loads(out.stdout)
    before, after = res["before"][0], res["after"][0]
    assert before and all(n == 2 for _, n in before)  # the probe would see a pin to 1
    assert all(pool in after for pool in before)
    assert all(n == 2 for _, n in after)  # pools loaded by the import keep their own default too
    assert res["before"][1] == res["after"][1]
    assert res["after"][1]["MPLBACKEND"] is None
    assert not res["matplotlib"]


def test_pin_blas_threads_call_and_context_restore():
    from threadpoolctl import threadpool_info

    def counts():
        return [d["num_threads"] for d in threadpool_info()]

    saved_env = {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    original = counts()
    with pin_blas_threads(2) as pin:
        assert pin.count == 2 and int(pin) == 2
        assert os.environ["OPENBLAS_NUM_THREADS"] == "2"
        with pin_blas_threads(1):
            assert set(counts()) == {1}
        assert os.environ["OPENBLAS_NUM_THREADS"] == "2"
    assert counts() == original
    assert {k: os.environ.get(k) for k in saved_env} == saved_env
    assert taskmp_drake.pin_blas_threads is pin_blas_threads
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="count"):
            pin_blas_threads(bad)


def test_blas_thread_count_from_env(monkeypatch):
    from taskmp_drake._threads import blas_thread_count

    monkeypatch.setenv("TASKMP_BLAS_THREADS", "3")
    assert blas_thread_count() == 3
    monkeypatch.setenv("TASKMP_BLAS_THREADS", "zero")
    with pytest.raises(ValueError, match="TASKMP_BLAS_THREADS"):
        blas_thread_count()
