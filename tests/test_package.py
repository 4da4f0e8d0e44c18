"""Packaging conventions: no import side effects, thread pinning on request, CLI behaviour."""

import json
from pathlib import Path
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
import taskmp_drake, taskmp_drake.promp, taskmp_drake.runlog, taskmp_drake.cli, taskmp_drake.plotting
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


# ---------------------------------------------------------------------------- command line
def _option_actions(parser):
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                for inner in _option_actions(sub):
                    yield (name,) + inner[1:]
        elif not isinstance(action, argparse._HelpAction):
            yield ("taskmp", action)


def test_every_option_of_every_command_has_help_and_no_rst():
    from taskmp_drake.cli import COMMANDS, build_parser

    parser = build_parser()
    missing = [(cmd, a.dest) for cmd, a in _option_actions(parser) if not a.help]
    assert not missing, f"options without help: {missing}"
    import argparse

    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) == set(COMMANDS)
    for name, p in sub.choices.items():
        text = p.format_help()
        assert "``" not in text and ":func:" not in text and ":class:" not in text, name
        assert len(p.description) < 1500, f"{name}: the description should be short"


def test_version_and_python_dash_m(capsys):
    from taskmp_drake.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"taskmp_drake {taskmp_drake.__version__}"
    import runpy

    monkey_argv = sys.argv
    sys.argv = ["taskmp_drake", "--help"]
    try:
        with pytest.raises(SystemExit) as exc:
            runpy.run_module("taskmp_drake", run_name="__main__", alter_sys=True)
    finally:
        sys.argv = monkey_argv
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "usage: taskmp" in out and "--debug" in out


@pytest.fixture
def fake_command(monkeypatch):
    """A sub-command ``boom`` whose run raises the exception given by ``--kind``."""
    import types

    from taskmp_drake import cli
    from taskmp_drake.fileio import LockedError

    errors = {"value": ValueError("--alpha must be > 0, got -1"),
              "type": TypeError("X must be a numeric array"),
              "os": OSError(28, "No space left on device", "/tmp/run/run.rrd"),
              "locked": LockedError("logs/x is in use by another run"),
              "bug": KeyError("internal"),
              "multi": ValueError("first line\nsecond line")}
    mod = types.ModuleType("taskmp_fake_boom")

    def add_arguments(p):
        p.add_argument("--kind", choices=sorted(errors), help="what to raise")

    def run(args):
        raise errors[args.kind]

    mod.add_arguments, mod.run = add_arguments, run
    monkeypatch.setitem(sys.modules, "taskmp_fake_boom", mod)
    monkeypatch.setattr(cli, "COMMANDS", {"boom": ("taskmp_fake_boom", "raise an error")})
    monkeypatch.setattr(cli, "configure_process", lambda: None)
    return cli.main


@pytest.mark.parametrize("kind,needle", [("value", "ValueError: --alpha must be > 0, got -1"),
                                         ("type", "TypeError: X must be a numeric array"),
                                         ("os", "No space left on device"),
                                         ("locked", "LockedError: logs/x is in use"),
                                         ("multi", "first line second line")])
def test_expected_errors_are_one_line_and_status_2(fake_command, capsys, kind, needle):
    assert fake_command(["boom", "--kind", kind]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err and "Traceback" not in err
    assert err.startswith("taskmp: error: ")


def test_debug_shows_the_traceback_and_bugs_are_not_hidden(fake_command, capsys):
    with pytest.raises(ValueError, match="alpha"):
        fake_command(["--debug", "boom", "--kind", "value"])
    with pytest.raises(KeyError):  # an unexpected exception is a bug: never swallowed
        fake_command(["boom", "--kind", "bug"])
    with pytest.raises(SystemExit) as exc:  # argparse's own errors keep their status 2
        fake_command(["boom", "--kind", "nope"])
    assert exc.value.code == 2


def test_cli_configures_its_own_process_only(monkeypatch):
    """The CLI pins BLAS and selects Agg; done in the CLI process, not on import."""
    code = ("import os, sys\n"
            "from taskmp_drake import cli\n"
            "assert 'MPLBACKEND' not in os.environ\n"
            "cli.configure_process()\n"
            "from threadpoolctl import threadpool_info\n"
            "import numpy, matplotlib\n"
            "print(os.environ['MPLBACKEND'], os.environ['OPENBLAS_NUM_THREADS'], matplotlib.get_backend(),"
            " sorted({d['num_threads'] for d in threadpool_info()}))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env=_clean_env(OPENBLAS_NUM_THREADS="2"))
    assert [w.lower() for w in out.stdout.split()[:3]] == ["agg", "1", "agg"]
    assert out.stdout.strip().endswith("[1]")


# ---------------------------------------------------------------------------- installs anywhere
def test_cache_dir_env_then_user_cache(monkeypatch, tmp_path):
    from taskmp_drake import _paths
    from taskmp_drake.demos import default_cache_dir

    monkeypatch.setenv("TASKMP_CACHE_DIR", str(tmp_path / "c"))
    assert default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("TASKMP_CACHE_DIR")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    path = _paths.cache_dir()
    assert path.name == "taskmp_drake" and tmp_path in path.parents
    import taskmp_drake

    package_dir = Path(taskmp_drake.__file__).resolve().parent
    assert package_dir not in path.parents and package_dir.parent not in path.parents


def test_model_files_are_package_data(monkeypatch):
    from importlib.resources import files

    from taskmp_drake import _paths
    from taskmp_drake.arms import model_file

    shipped = Path(str(files("taskmp_drake.models")))
    for name in ("planar_arm_7", "planar_arm_20", "iiwa14"):
        assert model_file(name) == shipped / f"{name}.sdf" and model_file(name).is_file()
    assert _paths.models_dir() == shipped


def test_git_is_asked_only_inside_a_checkout(monkeypatch):
    import subprocess as sp

    from taskmp_drake import _paths

    calls = []
    monkeypatch.setattr(sp, "run", lambda *a, **k: calls.append(a) or sp.CompletedProcess(a, 0, "", ""))
    monkeypatch.setattr(_paths, "source_checkout", lambda: None)  # as in site-packages
    assert _paths.git_commit() is None and calls == []


_HELP_PROBE = r"""
import contextlib, io, json, sys
from taskmp_drake.cli import build_parser
argv = sys.argv[1:]
with contextlib.redirect_stdout(io.StringIO()) as out:
    try:
        build_parser(argv[0] if argv[0] != "--help" else None).parse_args(argv)
    except SystemExit:
        pass
heavy = ("sklearn", "pydrake", "rerun", "matplotlib", "scipy.optimize", "taskmp_drake.gates",
         "taskmp_drake.taskmp")
print(json.dumps({"loaded": sorted(m for m in heavy if m in sys.modules),
                  "help": out.getvalue()}))
"""


@pytest.mark.parametrize("argv", [["study", "--help"], ["study", "combination", "--help"],
                                  ["study", "all", "--help"], ["--help"]])
def test_help_pages_import_no_estimator_drake_rerun_or_matplotlib(argv):
    """``taskmp [study [NAME]] --help`` builds every study's typed Config (gate, task and
    demonstrator choices included) without loading scikit-learn, Drake, Rerun or matplotlib."""
    out = subprocess.run([sys.executable, "-c", _HELP_PROBE, *argv], capture_output=True,
                         text=True, check=True)
    res = json.loads(out.stdout)
    assert res["loaded"] == []
    assert "usage: taskmp" in res["help"]
    if argv[0] == "study":
        # the choices read from the registries still reach the help text
        assert "best-pair" in res["help"] and "--tasks" in res["help"]


def test_the_cli_package_runs_as_a_module():
    """``python -m taskmp_drake.cli`` (used by scripts and the reliability probes) still works now
    that ``cli`` is a package."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "taskmp_drake.cli", "--version"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.startswith("taskmp_drake "), out.stderr
