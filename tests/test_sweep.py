"""Sweeps: stable cell keys, equal results on every backend, resume after a kill, bad inputs."""

import csv
import hashlib
import json
import os
import pickle
import signal
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from taskmp_drake.sweep import (
    Cell,
    SchedulerUnreachableError,
    SweepError,
    _Store,
    demo_cell,
    grid,
    load_results,
    read_store,
    run_sweep,
    write_csv,
)


def expected_rows(cells):
    """The table of an uninterrupted sweep, computed directly (no store, no sweep code)."""
    out = []
    for c in cells:
        params = dict(c)
        for row in demo_cell({**params, "sleep": 0}):
            out.append({**params, **row})
    return out


def blas_threads_cell(params):
    """Module-level (importable by workers): report the BLAS thread counts a worker runs with."""
    import numpy  # noqa: F401  (make sure OpenBLAS is loaded)
    from threadpoolctl import threadpool_info

    return [{"pid": os.getpid(), "threads": [d["num_threads"] for d in threadpool_info()]}]


def failing_cell(params):
    if params["seed"] == 2:
        raise RuntimeError("boom")
    return demo_cell(params)


# -- cells -------------------------------------------------------------------------------------


def test_cell_key_is_sha256_of_canonical_json():
    c = Cell({"task": "task1", "n_components": 3, "trial": 0})
    text = '{"n_components":3,"task":"task1","trial":0}'
    assert c.to_json() == text
    assert c.key == hashlib.sha256(text.encode()).hexdigest()
    assert Cell(trial=0, task="task1", n_components=np.int64(3)) == c  # order, numpy scalars
    assert Cell({"x": (1, 2)}).key == Cell({"x": [1, 2]}).key
    assert Cell({"n": 3}).key != Cell({"n": 3.0}).key
    assert len({c, Cell(dict(c)), Cell({"task": "task2"})}) == 2
    assert pickle.loads(pickle.dumps(c)) == c and pickle.loads(pickle.dumps(c)).key == c.key
    assert c == {"task": "task1", "n_components": 3, "trial": 0}
    p = c.params
    p["trial"] = 99
    assert c["trial"] == 0  # immutable
    for bad, exc in [({"x": object()}, TypeError), ({"x": float("nan")}, ValueError),
                     ({1: 2}, TypeError), ({}, ValueError), ("task", TypeError)]:
        with pytest.raises(exc):
            Cell(bad)


def test_grid_order_and_axes():
    cells = grid(task="task1", n=[2, 10], trial=range(3))
    assert len(cells) == 6
    assert [(c["n"], c["trial"]) for c in cells] == [(2, 0), (2, 1), (2, 2), (10, 0), (10, 1),
                                                     (10, 2)]
    assert all(c["task"] == "task1" for c in cells)
    assert len(grid(x=np.arange(4))) == 4
    with pytest.raises(ValueError, match="empty"):
        grid(task=["a"], trial=[])
    with pytest.raises(ValueError, match="at least one axis"):
        grid()


# -- backends ----------------------------------------------------------------------------------


CELLS = grid(loc=[0.0, 1.5], n=[40, 9], seed=range(3))


def test_in_process_matches_direct_computation(tmp_path):
    rows = run_sweep(demo_cell, CELLS, tmp_path / "s.jsonl", n_jobs=1, progress=False)
    assert rows == expected_rows(CELLS)
    assert len(rows) == 2 * len(CELLS)
    assert rows[0]["split"] == "train" and rows[0]["n"] == 40 and rows[0]["loc"] == 0.0
    # rerun: everything finished, nothing recomputed, same table
    calls = []
    again = run_sweep(lambda p: calls.append(p) or demo_cell(p), CELLS, tmp_path / "s.jsonl",
                      n_jobs=1, progress=False)
    assert again == rows and calls == []


def test_local_processes_equal_in_process(tmp_path):
    ref = run_sweep(demo_cell, CELLS, tmp_path / "a.jsonl", n_jobs=1, progress=False)
    rows = run_sweep(demo_cell, CELLS, tmp_path / "b.jsonl", n_jobs=2, progress=False)
    assert rows == ref
    # completion order may differ from cell order, the table does not
    assert len(read_store(tmp_path / "b.jsonl")) == len(CELLS)


def test_workers_pin_blas_to_one_thread(tmp_path):
    rows = run_sweep(blas_threads_cell, grid(i=range(4)), tmp_path / "t.jsonl", n_jobs=2,
                     progress=False)
    assert os.getpid() not in {r["pid"] for r in rows}  # every cell ran in a worker
    assert all(r["threads"] and set(r["threads"]) == {1} for r in rows), rows


def test_dask_local_cluster_equals_local(tmp_path):
    from distributed import Client, LocalCluster

    ref = run_sweep(demo_cell, CELLS, tmp_path / "a.jsonl", n_jobs=1, progress=False)
    with LocalCluster(processes=False, n_workers=1, threads_per_worker=1,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        rows = run_sweep(demo_cell, CELLS, tmp_path / "d.jsonl", scheduler=client,
                         progress=False)
        assert client.status == "running"  # a caller's client is left open
    assert rows == ref


def test_dask_sweep_with_no_worker_left_ends_instead_of_hanging(tmp_path, monkeypatch):
    """A cluster whose workers are all gone must not leave the sweep waiting for ever."""
    import threading

    from distributed import Client, LocalCluster

    from taskmp_drake.sweep import on_dask as SW

    monkeypatch.setattr(SW, "NO_WORKER_SECONDS", 1.0)
    monkeypatch.setattr(SW, "WORKER_CHECK_SECONDS", 0.1)
    cells = [dict(c, sleep=0.5) for c in CELLS]
    with LocalCluster(processes=False, n_workers=1, threads_per_worker=1,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        threading.Timer(0.3, lambda: cluster.scale(0)).start()
        t0 = time.monotonic()
        with pytest.raises(SW.SchedulerLostError, match="no worker"):
            run_sweep(demo_cell, cells, tmp_path / "d.jsonl", scheduler=client, progress=False)
        assert time.monotonic() - t0 < 20


@pytest.mark.slow
def test_dask_scheduler_local_processes(tmp_path):
    ref = run_sweep(demo_cell, CELLS, tmp_path / "a.jsonl", n_jobs=1, progress=False)
    rows = run_sweep(demo_cell, CELLS, tmp_path / "d.jsonl", scheduler="local", n_jobs=2,
                     progress=False)
    assert rows == ref


# -- resume ------------------------------------------------------------------------------------


KILLED_SWEEP = textwrap.dedent(
    """
    import sys
    from taskmp_drake.sweep import demo_cell, grid, run_sweep
    if __name__ == "__main__":
        cells = grid(loc=[0.5], n=[30], seed=range(12), sleep=[0.25])
        run_sweep(demo_cell, cells, sys.argv[1], n_jobs=2, progress=False)
    """
)


def _complete_lines(path):
    return path.read_bytes().count(b"\n") if path.exists() else 0


def test_killed_sweep_resumes_without_loss_or_repeat(tmp_path):
    store = tmp_path / "cells.jsonl"
    cells = grid(loc=[0.5], n=[30], seed=range(12), sleep=[0.25])
    proc = subprocess.Popen([sys.executable, "-c", KILLED_SWEEP, str(store)],
                            start_new_session=True)
    try:
        deadline = time.time() + 90
        while _complete_lines(store) < 3 and time.time() < deadline and proc.poll() is None:
            time.sleep(0.01)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its worker processes
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    before = read_store(store)
    assert 3 <= len(before) < len(cells), "the kill must land mid-run"
    assert _complete_lines(store) == len(before)  # no finished cell stored twice
    for rec in before.values():  # every stored cell is complete and correct
        params = rec["params"]
        assert rec["rows"] == demo_cell({**params, "sleep": 0})

    calls = []

    def tracking(params):
        calls.append(Cell(params).key)
        return demo_cell({**params, "sleep": 0})

    rows = run_sweep(tracking, cells, store, n_jobs=1, progress=False)
    assert sorted(calls) == sorted(c.key for c in cells if c.key not in before)
    assert len(calls) == len(set(calls))
    assert rows == expected_rows(cells)
    after = read_store(store)
    assert len(after) == len(cells) and _complete_lines(store) == len(cells)


def test_torn_last_line_is_ignored_and_repaired(tmp_path):
    store = tmp_path / "s.jsonl"
    cells = grid(seed=range(5))
    run_sweep(demo_cell, cells[:4], store, n_jobs=1, progress=False)
    good = store.read_bytes()
    # a line for cell 4, torn half-way, as a kill during the write would leave it
    line = json.dumps({"v": 1, "key": cells[4].key, "params": cells[4].params,
                       "rows": demo_cell(cells[4].params)})
    for torn in (line[: len(line) // 2], line):  # half a line; a whole line without newline
        store.write_bytes(good + torn.encode())
        assert set(read_store(store)) == {c.key for c in cells[:4]}
        assert load_results(store) == expected_rows(cells[:4])
        with pytest.raises(ValueError, match="1 of 5 cells are not finished"):
            load_results(store, cells)
        assert load_results(store, cells, missing="skip") == expected_rows(cells[:4])
        calls = []
        rows = run_sweep(lambda p: calls.append(p) or demo_cell(p), cells, store, n_jobs=1,
                         progress=False)
        assert calls == [cells[4].params]
        assert rows == expected_rows(cells)
        lines = store.read_bytes().split(b"\n")
        assert lines[-1] == b"" and len(lines) == 6
        assert all(json.loads(x)["key"] for x in lines[:-1])  # the torn bytes are gone


def test_corrupt_middle_line_is_an_error(tmp_path):
    store = tmp_path / "s.jsonl"
    run_sweep(demo_cell, grid(seed=range(3)), store, n_jobs=1, progress=False)
    lines = store.read_bytes().split(b"\n")
    lines[1] = lines[1][:10]
    store.write_bytes(b"\n".join(lines))
    with pytest.raises(ValueError, match="line 2 is corrupt"):
        read_store(store)
    with pytest.raises(ValueError, match="line 2 is corrupt"):
        run_sweep(demo_cell, grid(seed=range(3)), store, n_jobs=1, progress=False)


def test_load_results_orders_cells_numerically(tmp_path):
    store = tmp_path / "s.jsonl"
    cells = grid(n=[10, 2, 33], seed=[1, 0])
    run_sweep(demo_cell, cells, store, n_jobs=1, progress=False)
    got = [(r["n"], r["seed"]) for r in load_results(store)][::2]
    assert got == [(2, 0), (2, 1), (10, 0), (10, 1), (33, 0), (33, 1)]
    assert load_results(store, cells[::-1]) == expected_rows(cells[::-1])


def test_write_csv_round_trip(tmp_path):
    rows = [{"a": 1, "b": [1, 2], "c": None}, {"a": 2.5, "d": "x"}]
    path = write_csv(rows, tmp_path / "r.csv")
    with open(path, newline="") as f:
        back = list(csv.DictReader(f))
    assert back == [{"a": "1", "b": "[1, 2]", "c": "", "d": ""},
                    {"a": "2.5", "b": "", "c": "", "d": "x"}]
    with pytest.raises(TypeError):
        write_csv([1, 2], tmp_path / "x.csv")


# -- failures and bad input --------------------------------------------------------------------


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_scheduler_fails_fast(tmp_path):
    store = tmp_path / "s.jsonl"
    address = f"tcp://127.0.0.1:{_free_port()}"
    t0 = time.perf_counter()
    with pytest.raises(SchedulerUnreachableError, match="cannot reach the Dask scheduler"):
        run_sweep(demo_cell, grid(seed=range(3)), store, scheduler=address,
                  connect_timeout=1.0, progress=False)
    assert time.perf_counter() - t0 < 8.0
    assert read_store(store) == {}  # nothing ran
    with pytest.raises(ValueError, match="tcp://host:8786"):
        run_sweep(demo_cell, grid(seed=range(3)), store, scheduler="localhost:8786")
    with pytest.raises(TypeError, match="scheduler"):
        run_sweep(demo_cell, grid(seed=range(3)), store, scheduler=42)


def test_failing_cell_names_the_cell_and_keeps_finished_ones(tmp_path):
    cells = grid(seed=range(4))
    with pytest.raises(SweepError, match=r'"seed":2.*RuntimeError: boom'):
        run_sweep(failing_cell, cells, tmp_path / "a.jsonl", n_jobs=1, progress=False)
    assert set(read_store(tmp_path / "a.jsonl")) == {cells[0].key, cells[1].key}
    with pytest.raises(SweepError, match=r'"seed":2'):
        run_sweep(failing_cell, cells, tmp_path / "b.jsonl", n_jobs=2, progress=False)
    assert cells[2].key not in read_store(tmp_path / "b.jsonl")


def test_bad_inputs(tmp_path):
    store = tmp_path / "s.jsonl"
    cells = grid(seed=range(2))
    with pytest.raises(ValueError, match="empty"):
        run_sweep(demo_cell, [], store)
    with pytest.raises(ValueError, match="duplicate cells: #0 and #2"):
        run_sweep(demo_cell, [{"seed": 1}, {"seed": 2}, {"seed": 1}], store)
    with pytest.raises(TypeError, match="callable"):
        run_sweep("demo_cell", cells, store)
    with pytest.raises(TypeError, match="module-level"):
        run_sweep(lambda p: [], cells, store, n_jobs=2)
    with pytest.raises(ValueError, match="n_jobs"):
        run_sweep(demo_cell, cells, store, n_jobs=0)
    with pytest.raises(TypeError, match="n_jobs"):
        run_sweep(demo_cell, cells, store, n_jobs=1.5)
    with pytest.raises(TypeError, match="cells"):
        run_sweep(demo_cell, {"seed": 1}, store)
    with pytest.raises(ValueError, match="directory"):
        run_sweep(demo_cell, cells, tmp_path)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ValueError, match="cannot write the sweep store"):
        run_sweep(demo_cell, cells, blocker / "s.jsonl", n_jobs=1)
    with pytest.raises(TypeError, match="list of dicts"):
        run_sweep(lambda p: {"a": 1}, cells, store, n_jobs=1, progress=False)
    with pytest.raises(TypeError, match="JSON values"):
        run_sweep(lambda p: [{"a": object()}], cells, store, n_jobs=1, progress=False)
    assert read_store(store) == {}  # failed cells are never stored
    with pytest.raises(ValueError, match="missing"):
        load_results(store, missing="ignore")


def test_store_lock_blocks_a_second_writer(tmp_path):
    store = tmp_path / "s.jsonl"
    holder = _Store(store)
    try:
        with pytest.raises(ValueError, match="another sweep"):
            run_sweep(demo_cell, grid(seed=range(2)), store, n_jobs=1, progress=False)
    finally:
        holder.close()
    assert len(run_sweep(demo_cell, grid(seed=range(2)), store, n_jobs=1, progress=False)) == 4


def test_nan_results_are_stored_as_null(tmp_path):
    rows = run_sweep(lambda p: [{"mse": np.float64("nan"), "w": np.arange(2)}], grid(seed=[0]),
                     tmp_path / "s.jsonl", n_jobs=1, progress=False)
    assert rows == [{"seed": 0, "mse": None, "w": [0, 1]}]
    # nested numpy values, non-str keys and infinities, through the one JSON converter
    rows = run_sweep(lambda p: [{"counts": {np.int64(3): np.float32(0.5), 7: -np.inf},
                                 "pair": (np.int32(1), np.array([[1.5]]))}],
                     grid(seed=[0]), tmp_path / "t.jsonl", n_jobs=1, progress=False)
    assert rows == [{"seed": 0, "counts": {"3": 0.5, "7": None}, "pair": [1, [[1.5]]]}]
    assert type(rows[0]["pair"][0]) is int


def test_on_result_streams_new_cells_to_a_run_log(tmp_path):
    from taskmp_drake.runlog import RunLog, read_mcap_messages

    store = tmp_path / "s.jsonl"
    cells = grid(seed=range(5))

    def sweep(part, run):
        seen = []
        with RunLog(tmp_path / run, run, rerun=False) as log:
            def on_result(cell, rows):
                seen.append(cell.key)
                for row in rows:
                    log.log_json("/results", row)
            rows = run_sweep(demo_cell, part, store, n_jobs=2, progress=False,
                             on_result=on_result)
        return rows, seen, read_mcap_messages(tmp_path / run / "run.mcap")

    rows, seen, msgs = sweep(cells[:3], "first")
    assert sorted(seen) == sorted(c.key for c in cells[:3])
    assert sorted(map(json.dumps, (m["data"] for m in msgs))) == sorted(map(json.dumps, rows))
    rows, seen, msgs = sweep(cells, "second")  # resume: only the two new cells are reported
    assert sorted(seen) == sorted(c.key for c in cells[3:])
    assert [m["data"] for m in msgs] and all(m["data"]["seed"] in (3, 4) for m in msgs)
    assert len(msgs) == 4 and rows == expected_rows(cells)
    with pytest.raises(TypeError, match="on_result"):
        run_sweep(demo_cell, cells, store, on_result=3)
