"""Fault injection: kills, write errors, planted symlinks, tampered files, bad arguments.

One test (or a few) per failure of the reliability review; each fails on the code before the
fixes. Tests of behaviour not yet delivered are marked ``xfail(strict=True)`` with the owner
named, so they turn into failures the moment the behaviour lands and must then be unmarked.
"""

import errno
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import taskmp_drake.demos as demos_mod
from taskmp_drake.demos import DemoSet, generate_demos
from taskmp_drake.fileio import FolderLock
from taskmp_drake.sweep import (
    SchedulerLostError,
    StoreWriteError,
    SweepError,
    demo_cell,
    grid,
    read_store,
    run_sweep,
    write_csv,
)

REPO = Path(__file__).resolve().parent.parent
PACKAGE = pytest.mark.xfail(reason="needs package (RunLog) / study (logs.cell): keep a finished "
                            "run's logs on rerun, write Rerun content as cells finish", strict=True)


def _small(cache_dir, **kw):
    kw.setdefault("progress", False)
    kw.setdefault("polish", "verify")
    return generate_demos("task2", 6, 4, n_basis=6, n_times=40, cache_dir=cache_dir, **kw)


def _npz_members(path):
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def _env():
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    return env


# ------------------------------------------------------------------ demo cache (item 1, 2)


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    cache = tmp_path_factory.mktemp("demo-cache")
    ds = _small(cache)
    (path,) = cache.glob("demos_task2_*.npz")
    return ds, path, path.read_bytes()


@pytest.mark.parametrize("edit", ["basis_width", "task_ranges", "arm", "timings_only"])
def test_edited_cache_metadata_is_rebuilt_never_used(tmp_path, demo_file, edit):
    """Row 'demo cache with edited metadata': arrays and config untouched, metadata edited."""
    ds, original, data = demo_file
    path = tmp_path / original.name
    path.write_bytes(data)
    content = _npz_members(path)
    meta = json.loads(str(content["metadata_json"]))
    if edit == "basis_width":
        meta["basis"]["width"] = 1.0
    elif edit == "task_ranges":
        meta["task"]["ranges"]["x"] = [2.0, 3.0]
        meta["ranges"]["x"] = [2.0, 3.0]
    elif edit == "arm":
        meta["arm"]["n_links"] = 3
    else:
        meta["timings"]["total"] = 123.0
    np.savez(path, **dict(content, metadata_json=np.array(json.dumps(meta))))
    with pytest.raises(ValueError, match=f"{path.name}.*metadata hash"):
        DemoSet.load(path)
    with pytest.warns(RuntimeWarning, match="rebuilding the demo cache"):
        again = _small(tmp_path)
    assert again.metadata == ds.metadata or again.metadata["config"] == ds.metadata["config"]
    assert again.basis.width == ds.basis.width == 0.5 / 5**2
    assert again.task.ranges == ds.task.ranges
    DemoSet.load(path)  # the rebuilt file is valid


def test_demo_set_task_and_basis_come_from_the_hashed_config(demo_file):
    ds = demo_file[0]
    meta = dict(ds.metadata, basis=dict(ds.metadata["basis"], width=9.0),
                task=dict(ds.metadata["task"], ranges={"x": [2, 3], "y": [0, 1], "phi": [0, 1]}))
    other = DemoSet(ds.X, ds.q_v, ds.times, ds.Q, ds.W, ds.costs, meta)
    assert other.basis.width == ds.basis.width and other.task.ranges == ds.task.ranges


@pytest.mark.parametrize("mutation", ["empty", "truncated", "bitflip", "foreign", "version",
                                      "nan", "shape"])
def test_demo_cache_loader_refuses_bad_files_with_value_error(tmp_path, demo_file, mutation):
    ds, original, data = demo_file
    path = tmp_path / "d.npz"
    if mutation == "empty":
        path.write_bytes(b"")
    elif mutation == "truncated":
        path.write_bytes(data[: len(data) * 2 // 3])
    elif mutation == "bitflip":
        b = bytearray(data)
        b[len(b) // 2] ^= 0x10
        path.write_bytes(bytes(b))
    elif mutation == "foreign":
        np.save(path, np.arange(3))
    else:
        content = _npz_members(original)
        meta = json.loads(str(content["metadata_json"]))
        if mutation == "version":
            meta["config"]["format_version"] = 99
        elif mutation == "nan":
            content["W"] = content["W"].copy()
            content["W"][0, 0] = np.nan
        else:
            content["W"] = content["W"][:, :-1]
        ds2 = DemoSet(metadata={k: v for k, v in meta.items() if "sha256" not in k},
                      **{k: content[k] for k in DemoSet.ARRAYS})
        if mutation == "version":
            ds2.save(path)
        else:  # consistent hashes, so only the content checks can catch it
            ds2.save(path)
    with pytest.raises(ValueError, match="d.npz"):
        DemoSet.load(path)


def test_demo_cache_loader_fuzz_only_value_errors_or_the_original(tmp_path, demo_file):
    """90 random truncations, bit flips and byte overwrites: ValueError, or the same data."""
    ds, original, data = demo_file
    rng = np.random.default_rng(13)
    path = tmp_path / "fuzz.npz"
    outcomes = {"refused": 0, "same": 0}
    for i in range(90):
        b = bytearray(data)
        kind = i % 3
        if kind == 0:
            b = b[: int(rng.integers(0, len(b)))]
        elif kind == 1:
            pos = int(rng.integers(0, len(b)))
            b[pos] ^= 1 << int(rng.integers(0, 8))
        else:
            pos = int(rng.integers(0, len(b) - 8))
            b[pos:pos + 8] = rng.bytes(8)
        path.write_bytes(bytes(b))
        try:
            got = DemoSet.load(path, expected_config=ds.metadata["config"])
        except ValueError:
            outcomes["refused"] += 1
            continue
        assert got.metadata == ds.metadata  # a mutation in bytes nothing reads
        assert all(np.array_equal(getattr(got, k), getattr(ds, k)) for k in DemoSet.ARRAYS)
        outcomes["same"] += 1
    assert outcomes["refused"] > 60


def test_kill_during_cache_save_keeps_the_old_file(tmp_path, demo_file, monkeypatch):
    """Item 1: an exception (or kill) in the middle of the write leaves the old file."""
    ds, original, data = demo_file
    path = tmp_path / "d.npz"
    path.write_bytes(data)
    real = np.savez

    def dying_savez(fh, **arrays):
        fh.write(b"PK\x03\x04 half a file")
        raise KeyboardInterrupt  # stands in for a kill mid-write

    monkeypatch.setattr(demos_mod.np, "savez", dying_savez)
    with pytest.raises(KeyboardInterrupt):
        ds.save(path)
    monkeypatch.setattr(demos_mod.np, "savez", real)
    assert path.read_bytes() == data
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.npz"]  # no temporary left behind


SAVE_LOOP = """
import sys
from taskmp_drake.demos import DemoSet
ds = DemoSet.load(sys.argv[1])
print("ready", flush=True)
i = 0
while True:
    ds.metadata["timings"]["total"] = float(i)  # every save writes different bytes
    ds.save(sys.argv[2])
    i += 1
"""


@pytest.mark.slow
def test_sigkill_during_repeated_cache_saves_always_leaves_a_valid_file(tmp_path, demo_file):
    """Item 7 'kill during save', with real SIGKILLs at random moments of a save loop."""
    ds, original, data = demo_file
    source = tmp_path / "source.npz"
    source.write_bytes(data)
    target = tmp_path / "target.npz"
    target.write_bytes(data)
    script = tmp_path / "save_loop.py"
    script.write_text(SAVE_LOOP)
    rng = np.random.default_rng(0)
    for _ in range(6):
        proc = subprocess.Popen([sys.executable, str(script), str(source), str(target)],
                                env=_env(), stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(rng.uniform(0.01, 0.2))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
        DemoSet.load(target, expected_config=ds.metadata["config"])  # old or new, never torn
    leftovers = [p.name for p in tmp_path.iterdir() if p.name.startswith(".target.npz.")]
    assert len(leftovers) <= 6  # a killed write may leave its own temporary, never the target


def test_stale_temporaries_of_killed_cache_writes_are_removed(tmp_path, demo_file):
    ds, original, data = demo_file
    target = tmp_path / original.name
    old, young = tmp_path / f".{target.name}.abc123.tmp", tmp_path / f".{target.name}.def456.tmp"
    for p in (old, young):
        p.write_bytes(b"half a file")
    os.utime(old, (time.time() - 2 * 3600,) * 2)
    assert ds.save_to_cache(target)
    assert not old.exists() and young.exists()  # a young one may be another process's write
    DemoSet.load(target)


def test_symlink_planted_at_the_old_temp_name_is_not_followed(tmp_path, demo_file):
    """Row 'writes at predictable temp names': <cache>.npz.tmp<PID> used to be followed."""
    ds, original, data = demo_file
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    cache = tmp_path / "cache"
    cache.mkdir()
    target = cache / original.name
    os.symlink(victim, target.with_name(target.name + f".tmp{os.getpid()}"))
    ds.save(target)
    assert victim.read_text() == "precious"
    DemoSet.load(target)
    # a symlink at the target itself is replaced, its destination untouched
    link = cache / "link.npz"
    os.symlink(victim, link)
    ds.save(link)
    assert victim.read_text() == "precious" and not link.is_symlink()


def test_read_only_cache_returns_the_demonstrations_with_a_warning(tmp_path, monkeypatch):
    """Row 'CLI bad arguments': a read-only cache discarded the demonstrations just computed."""
    def refuse(*a, **k):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(demos_mod.dataset, "atomic_open", refuse)  # root ignores chmod, so inject
    with pytest.warns(RuntimeWarning, match="demo cache not written.*Permission denied"):
        ds = _small(tmp_path)
    assert len(ds) == 6 and np.all(np.isfinite(ds.W))
    assert list(tmp_path.iterdir()) == []


def test_read_only_cache_keeps_nominal_posture_subtask_demos(tmp_path, monkeypatch):
    from taskmp_drake import subtask_demos as sd

    monkeypatch.setattr(demos_mod.dataset, "atomic_open", lambda *a, **k: (_ for _ in ()).throw(
        PermissionError(errno.EROFS, "Read-only file system")))
    with pytest.warns(RuntimeWarning, match="demo cache not written.*Read-only"):
        ds = sd.subtask_demos("task1", 0, "nominal-posture", 6, 1, cache_dir=tmp_path)
    assert len(ds) == 6 and list(tmp_path.iterdir()) == []


def test_full_disk_cache_returns_the_demonstrations_with_a_warning(tmp_path, monkeypatch):
    real_fsync = os.fsync

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.warns(RuntimeWarning, match="No space left"):
        ds = _small(tmp_path)
    monkeypatch.setattr(os, "fsync", real_fsync)
    assert len(ds) == 6 and list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ taskmp demos CLI (item 4)


DEMOS_BAD = [
    (["--n", "0"], "--n"), (["--n", "-3"], "--n"), (["--n", "x"], "--n"), (["--n", "2.5"], "--n"),
    (["--n", "3", "--seed", "-1"], "--seed"), (["--n", "3", "--n-starts", "0"], "--n-starts"),
    (["--n", "3", "--n-basis", "0"], "--n-basis"), (["--n", "3", "--n-jobs", "0"], "--n-jobs"),
    (["--n", "3", "--polish", "ipopt"], "--polish"), (["--n", "3", "--task", "task9"], "--task"),
    (["--n", "3", "--cache-dir", "{file}"], "--cache-dir"),
    (["--n", "3", "--cache-dir", "{file}/sub"], "--cache-dir"),
    (["--n", "3", "--out", "{file}"], "--out"), (["--n", "3", "--cache-dir", ""], "--cache-dir"),
]


@pytest.mark.parametrize("argv,option", DEMOS_BAD, ids=[" ".join(a) for a, _ in DEMOS_BAD])
def test_demos_cli_bad_argument_exit_2_one_line_before_any_work(tmp_path, monkeypatch, capsys,
                                                                 argv, option):
    from taskmp_drake.cli import main

    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    argv = [a.replace("{file}", str(blocker)) for a in argv]
    if "--task" not in argv:
        argv = ["--task", "task2"] + argv

    def no_work(*a, **k):
        raise AssertionError("heavy work started before the arguments were checked")

    monkeypatch.setattr(demos_mod, "generate_demos", no_work)
    with pytest.raises(SystemExit) as info:
        main(["demos", *argv])
    assert info.value.code == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1 and option in errors[0] and "Traceback" not in err


def test_demos_cli_unwritable_out_is_one_line(tmp_path, monkeypatch, capsys):
    from taskmp_drake.cli import main

    monkeypatch.setattr(demos_mod.DemoSet, "save", lambda self, p: (_ for _ in ()).throw(
        OSError(errno.ENOSPC, "No space left on device")))
    with pytest.raises(SystemExit) as info:
        main(["demos", "--task", "task2", "--n", "3", "--quiet", "--n-jobs", "1", "--polish",
              "verify", "--no-cache", "--out", str(tmp_path / "o")])
    assert "No space left" in str(info.value.code) and "\n" not in str(info.value.code)


# ------------------------------------------------------------------ sweep store (items 1, 3)


def test_sweep_full_disk_stops_with_one_clear_error_and_keeps_finished_cells(tmp_path,
                                                                             monkeypatch):
    store = tmp_path / "cells.jsonl"
    cells = grid(seed=range(4))
    real_write = os.write
    calls = {"n": 0}

    def filling_write(fd, data):
        if os.path.realpath(f"/proc/self/fd/{fd}") == str(store.resolve()):
            calls["n"] += 1
            if calls["n"] == 3:  # the third cell's line hits a full disk after a partial write
                real_write(fd, bytes(data)[:10])
                raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", filling_write)
    with pytest.raises(StoreWriteError) as info:
        run_sweep(demo_cell, cells, store, n_jobs=1, progress=False)
    msg = str(info.value)
    assert "\n" not in msg and "No space left on device" in msg and "cells.jsonl" in msg
    assert isinstance(info.value, OSError)  # the CLI reports OSError in one line
    assert "2 cells stored before are kept" in msg
    monkeypatch.setattr(os, "write", real_write)
    assert store.read_bytes().endswith(b"\n")  # the partial line was cut off
    assert len(read_store(store)) == 2
    rows = run_sweep(demo_cell, cells, store, n_jobs=1, progress=False)  # resumes cleanly
    assert rows == run_sweep(demo_cell, cells, tmp_path / "fresh.jsonl", n_jobs=1, progress=False)


@pytest.mark.parametrize("tamper", ["garbage", "list", "params", "key", "version", "rows",
                                    "binary"])
def test_tampered_sweep_store_is_refused_naming_the_file(tmp_path, tamper):
    store = tmp_path / "cells.jsonl"
    run_sweep(demo_cell, grid(seed=range(3)), store, n_jobs=1, progress=False)
    lines = store.read_bytes().split(b"\n")
    rec = json.loads(lines[1])
    if tamper == "garbage":
        lines[1] = b"{not json"
    elif tamper == "list":
        lines[1] = b"[1, 2]"
    elif tamper == "params":
        lines[1] = json.dumps(dict(rec, params=5)).encode()
    elif tamper == "key":
        lines[1] = json.dumps(dict(rec, params={"seed": 7})).encode()
    elif tamper == "version":
        lines[1] = json.dumps(dict(rec, v=2)).encode()
    elif tamper == "rows":
        lines[1] = json.dumps(dict(rec, rows="x")).encode()
    else:
        lines[1] = b"\xff\xfe\x00"
    store.write_bytes(b"\n".join(lines))
    with pytest.raises(ValueError, match="cells.jsonl.*line 2"):
        read_store(store)
    with pytest.raises(ValueError, match="cells.jsonl.*line 2"):
        run_sweep(demo_cell, grid(seed=range(3)), store, n_jobs=1, progress=False)


@pytest.mark.slow
def test_write_error_with_workers_stops_at_once_not_after_the_running_cells(tmp_path,
                                                                           monkeypatch):
    """With local workers a full disk ends the run at once; cells still running are dropped."""
    store = tmp_path / "cells.jsonl"
    cells = [{"seed": 0}] + [{"seed": s, "sleep": 20.0} for s in range(1, 3)]
    real_fsync = os.fsync

    def full(fd):
        if os.path.realpath(f"/proc/self/fd/{fd}") == str(store.resolve()):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", full)
    t0 = time.monotonic()
    with pytest.raises(StoreWriteError, match="No space left"):
        run_sweep(demo_cell, cells, store, n_jobs=2, progress=False)
    assert time.monotonic() - t0 < 15  # did not wait for the 20 s cells
    monkeypatch.undo()
    assert read_store(store) == {}


def test_sweep_store_fuzz_refused_or_a_prefix_never_edited_rows(tmp_path):
    """Random byte edits of a finished store: ValueError, or only cells cut off at the end."""
    store = tmp_path / "cells.jsonl"
    run_sweep(demo_cell, grid(seed=range(4)), store, n_jobs=1, progress=False)
    data = store.read_bytes()
    good = read_store(store)
    rng = np.random.default_rng(5)
    refused = 0
    for i in range(120):
        b = bytearray(data)
        if i % 2:
            b = b[: int(rng.integers(0, len(b)))]
        else:
            pos = int(rng.integers(0, len(b)))
            b[pos] = int(rng.integers(0, 256))
        store.write_bytes(bytes(b))
        try:
            got = read_store(store)
        except ValueError:
            refused += 1
            continue
        assert all(got[k] == good[k] for k in got)  # whatever is read is exactly what was stored
    assert refused > 30


def test_sweep_store_symlink_is_refused_and_csv_replaces_a_symlink(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    store = tmp_path / "cells.jsonl"
    os.symlink(victim, store)
    with pytest.raises(ValueError, match="cannot write the sweep store"):
        run_sweep(demo_cell, grid(seed=[0]), store, n_jobs=1, progress=False)
    csv_link = tmp_path / "results.csv"
    os.symlink(victim, csv_link)
    write_csv([{"a": 1}], csv_link)
    assert victim.read_text() == "precious" and csv_link.read_text().splitlines() == ["a", "1"]


def test_csv_write_killed_midway_keeps_the_old_table(tmp_path):
    path = tmp_path / "results.csv"
    write_csv([{"a": 1}], path)

    class Boom(dict):
        def get(self, key, default=None):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_csv([{"a": 2}] * 1000 + [Boom(a=3)], path)
    assert path.read_text().splitlines() == ["a", "1"]
    assert [p.name for p in tmp_path.iterdir()] == ["results.csv"]


def test_store_lock_does_not_conflict_with_a_folder_lock(tmp_path):
    """The study holds FolderLock(run_dir) for the run's life; the store must still open."""
    with FolderLock(tmp_path):
        rows = run_sweep(demo_cell, grid(seed=[0]), tmp_path / "cells.jsonl", n_jobs=1,
                         progress=False)
        assert len(rows) == 2
        rows = run_sweep(demo_cell, grid(seed=[0, 1]), tmp_path / "cells.jsonl", n_jobs=1,
                         progress=False, lock=False)
        assert len(rows) == 4


KILL_SCRIPT = """
import sys
from taskmp_drake.sweep import demo_cell, grid, run_sweep
if __name__ == "__main__":
    run_sweep(demo_cell, grid(seed=range(40), sleep=0.3), sys.argv[1], n_jobs=2, progress=False)
"""


@pytest.mark.slow
def test_workers_die_with_a_killed_parent(tmp_path):
    """Row 'parent killed': fork server, resource tracker and workers outlived a SIGKILL."""
    psutil = pytest.importorskip("psutil")
    script = tmp_path / "sweep_script.py"
    script.write_text(KILL_SCRIPT)
    store = tmp_path / "cells.jsonl"
    proc = subprocess.Popen([sys.executable, str(script), str(store)], env=_env(), cwd=tmp_path)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(read_store(store)) < 2:
            time.sleep(0.05)
        assert len(read_store(store)) >= 2, "the sweep did not start"
        kids = psutil.Process(proc.pid).children(recursive=True)
        assert len(kids) >= 3  # fork server, resource tracker, workers
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    _gone, alive = psutil.wait_procs(kids, timeout=10)
    for p in alive:  # clean up before failing
        p.kill()
    assert alive == [], f"{len(alive)} processes outlived their killed parent"
    assert 2 <= len(read_store(store)) < 40  # finished cells kept (a rerun resumes them)


DEMOS_KILL_SCRIPT = """
from taskmp_drake.demos import generate_demos
if __name__ == "__main__":
    generate_demos("task1", 3000, 5, n_jobs=2, use_cache=False, progress=False)
"""


@pytest.mark.slow
def test_posture_solver_workers_die_with_a_killed_parent(tmp_path):
    """Same row for the demo generator's spawn pool: busy workers outlived a SIGKILL."""
    psutil = pytest.importorskip("psutil")
    script = tmp_path / "demos_script.py"
    script.write_text(DEMOS_KILL_SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script)], env=_env(), cwd=tmp_path)
    try:
        deadline = time.monotonic() + 60
        kids = []
        while time.monotonic() < deadline and len(kids) < 3:
            time.sleep(0.2)
            kids = psutil.Process(proc.pid).children(recursive=True)
        assert len(kids) >= 3, "the pool did not start"  # resource tracker + 2 workers
        time.sleep(1.0)  # workers busy with a chunk
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    _gone, alive = psutil.wait_procs(kids, timeout=15)
    for p in alive:
        p.kill()
    assert alive == [], f"{len(alive)} processes outlived their killed parent"


# ------------------------------------------------------------------ Dask (item 6)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_local_cluster_listens_on_localhost_without_dashboard(tmp_path):
    psutil = pytest.importorskip("psutil")
    pytest.importorskip("distributed")
    from taskmp_drake.sweep import connect

    client, cleanup = connect("local", 1, 10.0)
    try:
        import urllib.request
        conns = [c for c in psutil.Process().net_connections(kind="tcp") if c.status == "LISTEN"]
        assert conns and all(c.laddr.ip == "127.0.0.1" for c in conns)
        assert 8787 not in {c.laddr.port for c in conns}
        for c in conns:
            for route in ("/status", "/info/main/workers.html", "/json/counts.json", "/health"):
                try:
                    urllib.request.urlopen(f"http://127.0.0.1:{c.laddr.port}{route}", timeout=2)
                except Exception:
                    continue
                raise AssertionError(f"port {c.laddr.port} serves {route}")
    finally:
        for close in cleanup:
            close()


@pytest.mark.slow
def test_lost_scheduler_is_a_clear_error_that_blames_no_cell(tmp_path):
    pytest.importorskip("distributed")
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    bindir = Path(sys.executable).parent
    sched = subprocess.Popen([str(bindir / "dask"), "scheduler", "--host", "127.0.0.1", "--port",
                              str(port), "--dashboard-address", "127.0.0.1:0"], env=_env(),
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = subprocess.Popen([str(bindir / "dask"), "worker", address, "--nthreads", "1",
                               "--nworkers", "1", "--no-dashboard"], env=_env(),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    store = tmp_path / "cells.jsonl"
    try:
        def kill_scheduler(cell, rows):
            if sched.poll() is None:
                sched.kill()

        with pytest.raises(SchedulerLostError, match="lost the Dask scheduler") as info:
            run_sweep(demo_cell, grid(seed=range(8), sleep=0.5), store, scheduler=address,
                      progress=False, connect_timeout=30, on_result=kill_scheduler)
        assert not isinstance(info.value, SweepError) and "cell {" not in str(info.value)
        assert len(read_store(store)) >= 1
    finally:
        for p in (sched, worker):
            p.kill()
            p.wait()


# ------------------------------------------------------------------ TaskMP files (models)


def _tiny_taskmp():
    from taskmp_drake.taskmp import TaskMP

    rng = np.random.default_rng(0)
    X = rng.normal(size=(60, 2))
    W = np.c_[X @ rng.normal(size=(2, 3)), rng.normal(size=(60, 1))] + 0.01 * rng.normal(size=(60, 4))
    return TaskMP(n_components=2, random_state=0, max_iter=20).fit(X, W), X


def test_taskmp_save_killed_midway_keeps_the_previous_model(tmp_path, monkeypatch):
    import taskmp_drake.taskmp as tm

    model, X = _tiny_taskmp()
    path = tmp_path / "m.npz"
    model.save(path)
    before = path.read_bytes()

    def dying_savez(fh, *a, **k):
        fh.write(b"PK\x03\x04 half a model")
        raise KeyboardInterrupt

    monkeypatch.setattr(tm.np, "savez", dying_savez)
    with pytest.raises(KeyboardInterrupt):
        model.save(path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    np.testing.assert_array_equal(type(model).load(path).predict(X), model.predict(X))


@pytest.mark.parametrize("mutation", ["empty", "truncated", "bitflip", "nan", "n_components"])
def test_taskmp_load_refuses_bad_files_with_value_error(tmp_path, mutation):
    model, _ = _tiny_taskmp()
    path = tmp_path / "m.npz"
    model.save(path)
    data = path.read_bytes()
    if mutation == "empty":
        path.write_bytes(b"")
    elif mutation == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif mutation == "bitflip":  # the last byte of an array's data (a byte that is read)
        import zipfile
        with zipfile.ZipFile(path) as z:
            info = z.getinfo("betas_.npy")
        b = bytearray(data)
        b[data.index(b"betas_.npy", info.header_offset) + len("betas_.npy") + 20 + info.file_size - 1] ^= 0x01
        path.write_bytes(bytes(b))
    else:
        content = _npz_members(path)
        if mutation == "nan":
            name = next(k for k in content if k != "header" and content[k].dtype.kind == "f")
            content[name] = np.full_like(content[name], np.nan)
        else:
            header = json.loads(str(content["header"]))
            header["params"]["n_components"] = -5
            content["header"] = np.array(json.dumps(header))
        np.savez(path, **content)
    with pytest.raises(ValueError, match="m.npz"):
        type(model).load(path)


def test_complex_input_is_a_type_error():
    from taskmp_drake.taskmp import TaskMP

    X = np.ones((20, 2)) + 1j
    with pytest.raises(TypeError, match="complex"):
        TaskMP(n_components=1).fit(X, np.ones((20, 3)))
    with pytest.raises(TypeError, match="complex"):
        TaskMP(n_components=1).fit(np.ones((20, 2)), np.ones((20, 3)) * 1j)


def test_huge_inputs_with_standardisation_never_give_nan_parameters():
    from taskmp_drake.taskmp import TaskMP

    rng = np.random.default_rng(1)
    X = rng.normal(size=(40, 2)) * 1e155
    W = rng.normal(size=(40, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            model = TaskMP(n_components=2, standardize=True, random_state=0).fit(X, W)
        except ValueError as exc:
            assert "X" in str(exc)
            return
    assert np.isfinite(model.lower_bound_)
    assert np.all(np.isfinite(model.predict(X)))


def test_em_objective_never_decreases_within_the_stated_condition():
    """Row 'EM without standardisation, x ~ 1e5, duplicated rows' (seed 46 decreased by 6e-5).

    The guarantee is stated with its exact condition (``TaskMP`` docstring: reg_covar >= 1e-10
    times the largest variance EM sees); inside it, the fuzzed case is monotone.
    """
    from taskmp_drake.taskmp import TaskMP

    for seed in (44, 45, 46, 47):
        rng = np.random.default_rng(seed)
        X = rng.normal(size=(20, 2)) * 1e5
        X = np.r_[X, X, X[:5]]  # duplicated rows
        W = rng.normal(size=(len(X), 3))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = TaskMP(n_components=3, standardize=False, random_state=seed, max_iter=50,
                           tol=0, reg_covar=1e-10 * X.var(axis=0).max()).fit(X, W)
        hist = np.asarray(model.log_likelihood_history_)
        assert np.all(np.diff(hist) >= -1e-9 * np.abs(hist[1:])), (seed, np.diff(hist).min())
    assert "1e-10" in TaskMP.__doc__ or "1e-10" in (TaskMP.fit.__doc__ or "")


# ------------------------------------------------------------------ expert learning (mstep)


OOM_SCRIPT = """
import resource, sys, warnings
import numpy as np
warnings.filterwarnings("error", message=".*bad_alloc")  # a swallowed allocation failure fails
resource.setrlimit(resource.RLIMIT_AS, (6 << 30, 6 << 30))
from taskmp_drake.expert_learning import ProductOfMixtures
rng = np.random.default_rng(0)
X = rng.normal(size=(80, 2)); W = rng.normal(size=(80, 200))
try:
    ProductOfMixtures(n_components=(2, 2), solver="cholesky", pca=None, max_iter=1).fit(X, W)
except ValueError as exc:
    print("REFUSED", exc); sys.exit(3)
print("OK")
"""


@pytest.mark.slow
def test_full_dimension_expert_learning_runs_in_bounded_memory_or_refuses_up_front(tmp_path):
    script = tmp_path / "oom.py"
    script.write_text(OOM_SCRIPT)
    out = subprocess.run([sys.executable, str(script)], env=_env(), capture_output=True,
                         text=True, timeout=600)
    if out.returncode == 3:
        assert "memory" in out.stdout.lower() and "Unable to allocate" not in out.stdout
    else:
        assert out.returncode == 0 and "OK" in out.stdout, out.stderr[-2000:]


# ------------------------------------------------------------------ run folders (study, package)


def _tiny_cfg():
    import taskmp_drake.study as S

    return S.make_config("single", trials=1, n_train=20, n_test=10, components=[1],
                         tasks=["task2"])


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    import taskmp_drake.study as S

    base = tmp_path_factory.mktemp("runs")
    cfg = _tiny_cfg()
    res = S.run_study(cfg, out=base / "out", n_jobs=1, progress=False, cache_dir=base / "cache")
    return base, cfg, res["run_dir"]


def _log_state(run_dir):
    from taskmp_drake.runlog import mcap_topic_counts, rrd_entity_row_counts

    return (sum(mcap_topic_counts(run_dir / "run.mcap").values()),
            sum(rrd_entity_row_counts(run_dir / "run.rrd").values()))


@pytest.mark.slow
def test_second_run_on_a_busy_folder_refuses_before_touching_anything(finished_run):
    import taskmp_drake.study as S

    base, cfg, run_dir = finished_run
    before = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file() and p.name != ".lock"}
    with FolderLock(run_dir):  # what a running study holds for its whole life
        with pytest.raises(Exception, match="in use") as info:
            S.run_study(cfg, out=base / "out", n_jobs=1, progress=False,
                        cache_dir=base / "cache")
        assert "\n" not in str(info.value)
    after = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file() and p.name != ".lock"}
    assert after == before


@pytest.mark.slow
def test_rerun_killed_early_does_not_truncate_the_logs(finished_run, monkeypatch):
    import taskmp_drake.study as S
    import taskmp_drake.study.runner as runner_mod

    base, cfg, run_dir = finished_run
    before = _log_state(run_dir)

    real = runner_mod.run_sweep

    def killed(fn, cells, store, *a, **k):
        if Path(store).name == "cells.jsonl":  # the sweep that runs with the logs open
            raise KeyboardInterrupt  # stands in for a SIGKILL right after the logs were opened
        return real(fn, cells, store, *a, **k)

    monkeypatch.setattr(runner_mod, "run_sweep", killed)  # the name the runner calls
    with pytest.raises(KeyboardInterrupt):
        S.run_study(cfg, out=base / "out", n_jobs=1, progress=False, cache_dir=base / "cache")
    monkeypatch.undo()
    assert _log_state(run_dir) >= before


@pytest.mark.slow
def test_rrd_holds_the_finished_cells_of_an_interrupted_sweep(tmp_path, monkeypatch):
    import taskmp_drake.study as S

    cfg = S.make_config("single", trials=2, n_train=20, n_test=10, components=[1],
                        tasks=["task2"])
    real = S.CELL_FUNCTIONS["single"]
    calls = {"n": 0}

    def second_fails(p, run):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("injected")
        return real(p, run=run)

    monkeypatch.setitem(S.CELL_FUNCTIONS, "single", second_fails)
    with pytest.raises(Exception, match="injected"):
        S.run_study(cfg, out=tmp_path / "out", n_jobs=1, progress=False,
                    cache_dir=tmp_path / "cache")
    (run_dir,) = (tmp_path / "out" / "single").iterdir()
    from taskmp_drake.runlog import rrd_entity_row_counts

    rows = rrd_entity_row_counts(run_dir / "run.rrd")
    assert any("results" in k and v > 0 for k, v in rows.items()), rows


@pytest.mark.slow
def test_cache_dir_on_resume_does_not_recompute(finished_run):
    import taskmp_drake.study as S

    base, cfg, run_dir = finished_run
    lines = (run_dir / "cells.jsonl").read_bytes().count(b"\n")
    res = S.run_study(_tiny_cfg(), out=base / "out", n_jobs=1, progress=False,
                      cache_dir=base / "another-cache")
    assert res["run_dir"] == run_dir
    assert (run_dir / "cells.jsonl").read_bytes().count(b"\n") == lines


def test_empty_config_json_gives_no_advice_to_delete_the_folder(tmp_path):
    import taskmp_drake.study as S

    cfg = _tiny_cfg()
    run_dir = S.prepare_run_dir(cfg, out=tmp_path / "out")
    (run_dir / "cells.jsonl").write_text("")
    (run_dir / "config.json").write_text("")
    try:  # either a clear refusal that names the file, or a repaired config.json
        again = S.prepare_run_dir(cfg, out=tmp_path / "out")
    except ValueError as exc:
        msg = str(exc).lower()
        assert "config.json" in msg and "remove" not in msg and "delete" not in msg
    else:
        assert again == run_dir and json.loads((run_dir / "config.json").read_text())


def test_symlink_at_the_write_probe_name_is_not_followed(tmp_path):
    import taskmp_drake.study as S

    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    out = tmp_path / "out"
    out.mkdir()
    os.symlink(victim, out / f".write-test-{os.getpid()}")
    S.check_output_dir(out)
    assert victim.read_text() == "precious"
    assert os.path.islink(out / f".write-test-{os.getpid()}")  # not replaced or removed


STUDY_BAD = [(["--reg-covar", "-1"], "--reg-covar"), (["--reg-covar", "0"], "--reg-covar"),
             (["--trials", "0"], "--trials"), (["--n-train", "-2"], "--n-train"),
             (["--components", "0"], "--components"), (["--out", "{file}"], "--out"),
             (["--cache-dir", "{file}"], "--cache-dir")]


@pytest.mark.parametrize("argv,option", STUDY_BAD, ids=[" ".join(a) for a, _ in STUDY_BAD])
def test_study_cli_bad_argument_exit_2_one_line(tmp_path, monkeypatch, capsys, argv, option):
    import taskmp_drake.study as S
    from taskmp_drake.cli import main

    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    argv = [a.replace("{file}", str(blocker)) for a in argv]
    monkeypatch.setattr(S, "prepare_datasets", lambda *a, **k: (_ for _ in ()).throw(
        AssertionError("work started before the arguments were checked")))
    with pytest.raises(SystemExit) as info:
        main(["study", "single", "--out", str(tmp_path / "o"), *argv])
    assert info.value.code == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if "error" in line.lower()]
    assert errors and option in errors[-1] and "Traceback" not in err


def test_study_scheduler_without_distributed_is_exit_2(tmp_path, monkeypatch, capsys):
    from taskmp_drake.cli import main

    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(SystemExit) as info:
        main(["study", "single", "--out", str(tmp_path / "o"), "--scheduler",
              "tcp://127.0.0.1:1"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--scheduler" in err and "distributed" in err and "Traceback" not in err


def test_atomic_writes_get_the_usual_permissions(tmp_path):
    """mkstemp creates 0600 files; a written table or cache must be as readable as open() makes it."""
    mask = os.umask(0o022)
    os.umask(mask)
    path = write_csv([{"a": 1}], tmp_path / "results.csv")
    assert (path.stat().st_mode & 0o777) == 0o666 & ~mask


# ------------------------------------------------------------------ full disk (package, study)


def _can_mount_tmpfs():
    if sys.platform != "linux" or not shutil.which("unshare") or os.geteuid() != 0:
        return False
    probe = subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c",
                            "mount -t tmpfs -o size=64k tmpfs /mnt"], capture_output=True)
    return probe.returncode == 0


@pytest.mark.slow
@pytest.mark.parametrize("size_kib", [24, 64, 160, 320])
def test_full_disk_ends_the_study_with_one_line_no_hang_cells_kept(tmp_path, size_kib,
                                                                   finished_run):
    """Row 'full disk (small tmpfs)': a private tmpfs (own mount namespace) too small for a run."""
    if not _can_mount_tmpfs():
        pytest.skip("needs root and unshare to mount a private tmpfs")
    base, cfg, _ = finished_run  # its demo cache is reused, so only the run's files hit the disk
    disk = tmp_path / "disk"
    disk.mkdir()
    study = (f"{sys.executable} -m taskmp_drake.cli study single --trials 2 --n-train 20 "
             f"--n-test 10 --components 1 --tasks task2 --jobs 1 --no-progress "
             f"--cache-dir {base / 'cache'} --out {disk}")
    script = (f"mount -t tmpfs -o size={size_kib}k tmpfs {disk} && {study}; rc=$?; "
              f"cat {disk}/single/*/cells.jsonl > {tmp_path}/cells.jsonl 2>/dev/null; exit $rc")
    proc = subprocess.Popen(["unshare", "-m", "--propagation", "private", "sh", "-c", script],
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        _, err = proc.communicate(timeout=180)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # the whole session started here, hung study included
        proc.communicate()
        pytest.fail(f"the study hung on a full disk ({size_kib} KiB)")
    assert proc.returncode != 0
    lines = [line for line in err.splitlines() if line.strip() and "%" not in line]
    assert "Traceback" not in err and lines, err[-3000:]
    assert "No space left on device" in lines[-1]
    if (tmp_path / "cells.jsonl").exists():
        read_store(tmp_path / "cells.jsonl")  # a clean prefix: finished cells kept


# ------------------------------------------------------------------ third pass (issue 24)
# One test per row of the table; each fails on cdad555.


def _far_setup():
    from taskmp_drake.taskmp import TaskMP

    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, size=(200, 2))
    W = np.c_[np.sin(3 * X[:, 0]), X[:, 1] ** 2, X[:, 0] * X[:, 1]] + 0.01 * rng.normal(size=(200, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return TaskMP(3, random_state=0).fit(X, W), X, W


def test_N1_far_inputs_give_the_limit_posterior_or_a_clear_error():
    """At 1e154 x the densities underflow; the posterior is the limit one (brute force: the
    component with the smallest |L_k^-1 x|, i.e. the widest in x's direction), never NaN."""
    m, X, _ = _far_setup()
    far = X[:60] * 1e154
    proba = m.predict_proba(far)
    assert np.all(np.isfinite(proba)) and np.allclose(proba.sum(axis=1), 1)
    prec = np.linalg.inv(np.linalg.cholesky(m.gate_covariances_))  # independent: plain inverse
    u = X[:60] / np.abs(X[:60]).max(axis=1, keepdims=True)  # the direction (means negligible)
    dist = np.einsum("kij,nj->nki", prec, u)
    np.testing.assert_array_equal(proba.argmax(axis=1), np.argmin((dist**2).sum(axis=2), axis=1))
    assert np.all(np.isfinite(m.predict(far)))
    with pytest.raises(ValueError, match="too far"):
        m.predict_proba(np.full((1, 2), 1.7e308))  # x - mu scaled by the precision overflows


def test_N1_gates_never_choose_pair_zero_for_nan():
    from taskmp_drake.gates import DiscriminativeGate, GaussianGate, KNNGate
    from taskmp_drake.product import ProductTaskMP
    from taskmp_drake.taskmp import TaskMP

    f1, X, W = _far_setup()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        f2 = TaskMP(3, random_state=1).fit(X, W + 0.1)
    prod = ProductTaskMP([f1, f2]).fit()
    X2 = np.c_[X, X]
    errors = np.abs(np.random.default_rng(1).normal(size=(len(X2), 9))) + (X2[:, :1] > 0) * np.arange(9)
    gate = GaussianGate(random_state=0).fit(prod, X2, W)
    p = gate.pair_proba(X2[:20] * 1e154)
    assert np.all(np.isfinite(p)) and np.allclose(p.sum(axis=1), 1)
    assert np.all(np.isfinite(prod.predict(X2[:20] * 1e154, gate)))
    for g in (DiscriminativeGate(), KNNGate()):
        g.fit(prod, X2, W, errors=errors)
        with pytest.raises(ValueError, match="too far"):
            g.choose(X2[:20] * 1e154)
        with pytest.raises(ValueError, match="too far"):
            prod.predict(X2[:20] * 1e154, g)


def _finished_log(folder):
    from taskmp_drake.runlog import RunLog

    with RunLog(folder, "r24") as log:
        for i in range(30):
            log.log_json("/results", {"i": i, "mse": 0.1 * i})
        log.log_scalars("curves/loglik", np.arange(100), np.linspace(0, 1, 100))
    return folder


def _logs_cli(capsys, *argv):
    from taskmp_drake.cli import main

    rc = main(["logs", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize("damage", ["cut", "empty", "random", "rrd_flip12"])
def test_N2_damaged_logs_one_line_and_exit_2(tmp_path, capsys, damage):
    run = _finished_log(tmp_path / "run")
    mcap, rrd = run / "run.mcap", run / "run.rrd"
    data = mcap.read_bytes()
    if damage == "cut":  # what a killed writer leaves: the tail of a record missing
        mcap.write_bytes(data[: len(data) * 2 // 3])
    elif damage == "empty":
        mcap.write_bytes(b"")
    elif damage == "random":
        mcap.write_bytes(np.random.default_rng(0).bytes(4000))
        rrd.write_bytes(np.random.default_rng(1).bytes(4000))
    else:
        b = bytearray(rrd.read_bytes())
        b[12] ^= 0xFF
        rrd.write_bytes(bytes(b))
    rc, out, err = _logs_cli(capsys, run, "--verify")
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    if damage == "rrd_flip12":  # Rerun's reader reads 0 rows of it and its verify is content
        assert "the run wrote" in err, err
    if damage == "cut":  # what is readable of a killed run's MCAP is read
        assert "/results" in out
        rc, out, err = _logs_cli(capsys, run, "--topic", "/results")
        assert rc == 2 and len(out.splitlines()) == 30 and len(err.strip().splitlines()) == 1


def test_N2_verify_compares_the_rows_the_run_wrote(tmp_path, capsys):
    run = _finished_log(tmp_path / "run")
    rc, out, err = _logs_cli(capsys, run, "--verify")
    assert rc == 0, err
    assert "rows the run wrote are there" in out and len(out.splitlines()) <= 20


def test_N3_cli_numbers_refused_before_any_work(tmp_path, monkeypatch, capsys):
    import taskmp_drake.demos as demos
    from taskmp_drake.cli import main

    out = tmp_path / "logs"
    for bad in (["--reg-covar", "inf"], ["--tol", "nan"], ["--seed", "1180591620717411303424"]):
        with pytest.raises(SystemExit) as exc:
            main(["study", "single", "--quick", "--out", str(out), *bad])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and f"argument {bad[0]}" in err
    assert not (out / "single").exists()  # nothing started

    def no_work(*a, **k):
        raise AssertionError("work started")

    monkeypatch.setattr(demos, "generate_demos", no_work)
    assert main(["demos", "--task", "spatial-pose", "--n", "1000000000000"]) == 2
    assert "GiB" in capsys.readouterr().err
    assert main(["demos", "--task", "task1", "--n", "5", "--out", "/proc/nope"]) == 2
    assert "/proc/nope" in capsys.readouterr().err


def test_N8_rerun_never_writes_through_a_planted_symlink(tmp_path):
    from taskmp_drake.runlog import RunLog

    run = tmp_path / "run"
    run.mkdir()
    target = tmp_path / "victim.rrd"
    (run / "run.rrd").symlink_to(target)  # dangling: a fresh run
    with RunLog(run, "r", mcap=False) as log:
        log.log_scalars("c", np.arange(5), np.arange(5.0))
    assert not target.exists() and not (run / "run.rrd").is_symlink()
    target2 = tmp_path / "victim2.rrd"
    (run / "run.1.rrd").symlink_to(target2)  # dangling at the rerun's segment name
    with RunLog(run, "r", mcap=False) as log:
        log.log_scalars("c", np.arange(5), np.arange(5.0))
    assert not target2.exists() and not (run / "run.rrd").is_symlink()


def test_N9_ridge_system_of_a_collinear_far_component_is_solved_exactly():
    """The row's failure on cdad555 (a component on two distinct points at |x| ~ 1e5: the ridge
    below the round-off of S_x made Eq. 28 singular). The M-step's slopes along the points' line
    are the weighted least-squares ones (brute force: lstsq on the centred data)."""
    from taskmp_drake.taskmp import _m_step_arrays

    rng = np.random.default_rng(3)
    a, b = rng.normal(size=2) * 1e5, rng.normal(size=2) * 1e5
    X = np.r_[np.tile(a, (3, 1)), np.tile(b, (2, 1)), rng.normal(size=(10, 2)) * 1e5]
    W = rng.normal(size=(len(X), 3))
    resp = np.zeros((len(X), 2))
    resp[:5, 0] = 1.0
    resp[5:, 1] = 1.0
    params = _m_step_arrays(np.c_[X, np.ones(len(X))], W, resp, 1e-10 * X.var(axis=0).max(), 1e-6)
    Xc = X[:5] - X[:5].mean(axis=0)
    slopes = np.linalg.lstsq(Xc, W[:5] - W[:5].mean(axis=0), rcond=None)[0]  # min-norm
    pred = params["betas"][0] @ np.c_[X[:5], np.ones(5)].T
    np.testing.assert_allclose(pred.T, W[:5].mean(axis=0) + Xc @ slopes, rtol=1e-6, atol=1e-9)


def test_N4_killed_saves_leave_no_temporaries(tmp_path):
    """A temporary of a dead writer (no flock held) is removed by the next save; a live one stays."""
    import fcntl

    model, _ = _tiny_taskmp()
    path = tmp_path / "m.npz"
    dead = tmp_path / ".m.npz.killed1.tmp"
    dead.write_bytes(b"x" * 1000)
    live = tmp_path / ".m.npz.live.tmp"
    live.write_bytes(b"y")
    old = time.time() - 3600
    for p in (dead, live):
        os.utime(p, (old, old))
    with open(live, "rb") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)  # its writer is alive
        model.save(path)
        assert not dead.exists() and live.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".m.npz.live.tmp", "m.npz"]


KILLED_SAVES = """
import sys, numpy as np
from taskmp_drake.taskmp import TaskMP
rng = np.random.default_rng(0)
X = rng.normal(size=(400, 2)); W = rng.normal(size=(400, 1200))  # ~23 MB files
m = TaskMP(2, random_state=0, max_iter=2, low_rank=False).fit(X, W)
print("ready", flush=True)
while True:
    m.save(sys.argv[1])
"""


@pytest.mark.slow
def test_N4_real_kills_during_saves_lose_nothing_and_leave_nothing(tmp_path):
    from taskmp_drake.taskmp import TaskMP

    script = tmp_path / "saves.py"
    script.write_text(KILLED_SAVES)
    path = tmp_path / "m.npz"
    for i in range(3):
        proc = subprocess.Popen([sys.executable, str(script), str(path)], env=_env(),
                                stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.3 + 0.2 * i)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
        TaskMP.load(path)  # the last complete model
    old = time.time() - 3600  # older than any writer's window between creating and locking
    for p in tmp_path.glob(".m.npz.*.tmp"):
        os.utime(p, (old, old))
    left = len(list(tmp_path.glob(".m.npz.*.tmp")))
    TaskMP.load(path).save(path)
    assert left >= 1  # a kill landed inside a save (the row's case)
    assert list(tmp_path.glob(".m.npz.*")) == []


def test_N5_killed_reruns_segments_removed_by_a_finished_resume(tmp_path):
    from taskmp_drake.runlog import RunLog

    _finished_log(tmp_path)
    with pytest.raises(KeyboardInterrupt):  # a rerun killed midway
        with RunLog(tmp_path, "r24") as log:
            log.log_json("/results", {"i": 0})
            raise KeyboardInterrupt
    assert (tmp_path / "run.1.mcap").exists() and (tmp_path / "run.1.rrd").exists()
    _finished_log(tmp_path)  # the resume finishes
    names = sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("."))
    assert names == ["run.mcap", "run.rrd"]


SLEEP_COMMAND = """
import sys, time
def add_arguments(parser):
    pass
def run(args):
    print("ready", flush=True)
    time.sleep(60)
    return 0
"""


def test_N6_sigterm_is_handled_like_sigint(tmp_path):
    (tmp_path / "sleepcmd.py").write_text(SLEEP_COMMAND)
    code = ("import sys; from taskmp_drake import cli; "
            "cli.COMMANDS['sleep'] = ('sleepcmd', 'sleeps'); sys.exit(cli.main(['sleep']))")
    env = _env()
    env["PYTHONPATH"] = os.pathsep.join([str(tmp_path), env["PYTHONPATH"]])
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143
    assert len(err.strip().splitlines()) == 1 and "terminated" in err and "Traceback" not in err


def test_N7_save_to_a_folder_is_a_clear_error(tmp_path):
    model, _ = _tiny_taskmp()
    folder = tmp_path / "models"
    folder.mkdir()
    with pytest.raises(IsADirectoryError, match="models is a folder"):
        model.save(folder)
    assert list(tmp_path.iterdir()) == [folder] and list(folder.iterdir()) == []


def test_model_files_carry_a_content_hash(tmp_path):
    """A finite, valid edit (a gate mean x 2) is refused, naming the file."""
    from taskmp_drake.taskmp import TaskMP

    model, _ = _tiny_taskmp()
    path = tmp_path / "m.npz"
    model.save(path)
    content = _npz_members(path)
    content["gate_means_"] = content["gate_means_"] * 2
    np.savez(path, **content)
    with pytest.raises(ValueError, match=r"m\.npz.*content hash"):
        TaskMP.load(path)
