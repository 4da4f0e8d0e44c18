"""Run logs: write a small run, read both files back, recover the MCAP file of a killed writer."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from taskmp_drake.runlog import (
    RRD_ROWS_TOPIC,
    TRAJECTORY_GAP_NS,
    PALETTE,
    RunLog,
    infer_json_schema,
    labels_to_rgb,
    mcap_topic_counts,
    read_mcap_messages,
    rrd_entity_row_counts,
    to_jsonable,
    verify_rrd,
)


def _rrd_columns(path, entity, component):
    """All values of one component of one entity, in row order, read independently of runlog."""
    from rerun.chunk import RrdReader

    values = []
    for chunk in RrdReader(str(path)).stream():
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if component in names:
            values.extend(batch.column(names.index(component)).to_pylist())
    return values


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    rng = np.random.default_rng(0)
    d = tmp_path_factory.mktemp("run")
    T, n_links = 9, 7
    curves = rng.normal(size=(25, 2))
    desired = rng.normal(size=(T, n_links + 1, 2))
    achieved = desired + 0.01
    Xd, Xa = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    labels = rng.integers(0, 4, size=(12, 17))
    Q = rng.normal(size=(3, T, n_links))
    with RunLog(d, "test-run") as log:
        log.log_scalars("curves/loglik", np.arange(25), curves, names=["train", "test"])
        log.log_arm_motion("arm/test_0", np.linspace(0.0, 1.0, T), desired, achieved,
                           target=[0.3, 0.4])
        log.log_arm_motion("arm/test_1", np.linspace(0.0, 1.0, T), desired, achieved)
        err = log.log_task_errors("errors/task2", Xd, Xa)
        rgb = log.log_image("gates/surface", labels, class_names=["a", "b", "c", "d"])
        for i in range(4):
            log.log_json("/results", {"trial": i, "mse": float(i) / 7, "arr": np.arange(i)},
                         log_time_ns=1000 + i)
        log.log_joint_trajectories("/trajectories", np.linspace(0, 1, T), Q,
                                   extra=[{"x": [float(i), 2.0]} for i in range(3)])
    return dict(dir=d, T=T, curves=curves, desired=desired, achieved=achieved, Xd=Xd, Xa=Xa,
                err=err, labels=labels, rgb=rgb, Q=Q)


def test_rrd_entities_and_row_counts(small_run):
    path = small_run["dir"] / "run.rrd"
    T = small_run["T"]
    temporal = rrd_entity_row_counts(path, kind="temporal")
    expected = {"/curves/loglik": 25, "/errors/task2/squared_error": 6}
    for arm in ("/arm/test_0", "/arm/test_1"):
        for part in ("desired", "achieved", "desired/ee", "achieved/ee"):
            expected[f"{arm}/{part}"] = T
    assert temporal == expected
    static = rrd_entity_row_counts(path, kind="static")
    for entity in ("/gates/surface", "/gates/surface/rgb", "/gates/surface/labels",
                   "/arm/test_0/target", "/errors/task2/desired", "/errors/task2/achieved"):
        assert static[entity] == 1, entity
    assert "/arm/test_1/target" not in static
    total = rrd_entity_row_counts(path)
    assert all(total[e] == temporal.get(e, 0) + static.get(e, 0) for e in total)
    assert not any(e.startswith("/__") for e in total)
    assert "/__properties" in rrd_entity_row_counts(path, include_internal=True)


def test_rrd_values_round_trip(small_run):
    path = small_run["dir"] / "run.rrd"
    scalars = np.array(_rrd_columns(path, "/curves/loglik", "Scalars:scalars"))
    np.testing.assert_array_equal(scalars, small_run["curves"])
    strips = _rrd_columns(path, "/arm/test_0/achieved", "LineStrips2D:strips")
    np.testing.assert_allclose(np.array(strips)[:, 0], small_run["achieved"], rtol=0, atol=1e-6)
    ee = np.array(_rrd_columns(path, "/arm/test_0/desired/ee", "Points2D:positions"))
    np.testing.assert_allclose(ee[:, 0], small_run["desired"][:, -1], atol=1e-6)
    err = np.array(_rrd_columns(path, "/errors/task2/squared_error", "Scalars:scalars"))[:, 0]
    np.testing.assert_allclose(err, np.sum((small_run["Xa"] - small_run["Xd"]) ** 2, axis=1))
    np.testing.assert_allclose(small_run["err"], err)


def test_rrd_verifies_with_cli_without_analytics(small_run, tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.delenv("XDG_CONFIG_HOME", raising=False)
    monkeypatch.delenv("XDG_DATA_HOME", raising=False)
    monkeypatch.delenv("CI", raising=False)
    ok, text = verify_rrd(small_run["dir"] / "run.rrd")
    assert ok, text
    assert list(tmp_path.iterdir()) == []  # no analytics config or data written under HOME


def test_mcap_counts_and_content(small_run):
    path = small_run["dir"] / "run.mcap"
    T = small_run["T"]
    # curves and joint trajectories: one message per time step (plots over time in Foxglove)
    assert mcap_topic_counts(path) == {"/curves/loglik": 25, "/errors/task2": 1, "/results": 4,
                                       "/trajectories": 3 * T, RRD_ROWS_TOPIC: 1}
    results = read_mcap_messages(path, topics="/results")
    assert [m["data"]["trial"] for m in results] == [0, 1, 2, 3]
    assert [m["sequence"] for m in results] == [0, 1, 2, 3]
    assert [m["log_time"] for m in results] == [1000, 1001, 1002, 1003]
    assert [m["data"]["mse"] for m in results] == [i / 7 for i in range(4)]  # exact round trip
    assert results[3]["data"]["arr"] == [0, 1, 2]
    traj = read_mcap_messages(path, topics=["/trajectories"])
    Q = np.zeros_like(small_run["Q"])
    times = np.linspace(0.0, 1.0, T)
    for m in traj:
        d = m["data"]
        Q[d["trajectory"], d["step"]] = d["positions"]
        assert d["time"] == times[d["step"]] and d["n_joints"] == 7
        assert d["x"] == [float(d["trajectory"]), 2.0]
    np.testing.assert_array_equal(Q, small_run["Q"])
    # log times follow the motion: within one trajectory they grow by the sample spacing
    first = [m["log_time"] for m in traj if m["data"]["trajectory"] == 0]
    np.testing.assert_allclose(np.diff(first), np.diff(times) * 1e9, atol=1)
    curve = read_mcap_messages(path, topics="/curves/loglik")
    assert [m["data"]["step"] for m in curve] == list(range(25))
    values = np.array([[m["data"]["values"]["train"], m["data"]["values"]["test"]] for m in curve])
    np.testing.assert_array_equal(values, small_run["curves"])
    err = read_mcap_messages(path, topics="/errors/task2")[0]["data"]
    assert err["mse"] == pytest.approx(np.mean(small_run["err"]))


def test_mcap_file_is_complete_and_indexed(small_run):
    # A finished file also has its summary: the seeking reader sees the same messages.
    from mcap.reader import make_reader

    with open(small_run["dir"] / "run.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 25 + 1 + 4 + 3 * small_run["T"] + 1  # + rrd rows
        schemas = {s.name: json.loads(s.data) for s in summary.schemas.values()}
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    # explicit, typed schemas: integers, numbers, arrays with items, nested objects
    res = schemas["/results"]["properties"]
    assert res["trial"] == {"type": "integer"} and res["mse"]["type"] == ["number", "null"]
    assert res["arr"] == {"type": "array"}  # the first message had an empty array
    traj = schemas["/trajectories"]["properties"]
    assert traj["positions"] == {"type": "array", "items": {"type": ["number", "null"]},
                                 "description": traj["positions"]["description"]}
    assert traj["step"]["type"] == "integer" and traj["x"]["items"] == {"type": ["number", "null"]}
    curve = schemas["/curves/loglik"]["properties"]
    assert set(curve["values"]["properties"]) == {"train", "test"}
    err = schemas["/errors/task2"]["properties"]
    assert err["X_desired"]["items"]["items"] == {"type": ["number", "null"]}
    # every message validates against its channel's schema (independent validator if present)
    jsonschema = pytest.importorskip("jsonschema")
    for m in read_mcap_messages(small_run["dir"] / "run.mcap"):
        jsonschema.validate(m["data"], schemas[m["topic"]])


def test_truncated_mcap_yields_a_prefix(small_run):
    data = (small_run["dir"] / "run.mcap").read_bytes()
    full = [(m["topic"], m["data"]) for m in read_mcap_messages(small_run["dir"] / "run.mcap")]
    tmp = small_run["dir"] / "cut.mcap"
    previous = 0
    for cut in list(range(0, 200, 7)) + list(range(200, len(data), max(1, len(data) // 150))):
        tmp.write_bytes(data[:cut])
        got = [(m["topic"], m["data"]) for m in read_mcap_messages(tmp)]
        assert got == full[: len(got)]
        assert len(got) >= previous  # more bytes never lose messages
        previous = len(got)
    assert previous == len(full)


WRITER = textwrap.dedent(
    """
    import sys, time
    from taskmp_drake.runlog import RunLog
    log = RunLog(sys.argv[1], "killed", rerun=True, mcap=True)
    i = 0
    while True:
        log.log_json("/ticks", {"i": i, "payload": [i] * (i % 5)}, log_time_ns=i)
        log.log_scalars("curves/c", [i], [float(i)], mcap_topic=False)
        print(i, flush=True)
        i += 1
        time.sleep(0.002)
    """
)


def test_killed_writer_leaves_every_flushed_message(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)],
                            stdout=subprocess.PIPE, text=True, start_new_session=True)
    reported = -1
    try:
        deadline = time.time() + 60
        while reported < 60 and time.time() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            reported = int(line)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        rest = proc.stdout.read()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    for line in rest.split():
        reported = int(line)
    assert reported >= 60
    msgs = read_mcap_messages(tmp_path / "run.mcap")
    # Every message whose log_json returned (printed) is there, in order, intact; at most the
    # one being written when the kill arrived may also be there.
    assert reported + 1 <= len(msgs) <= reported + 2
    assert [m["data"]["i"] for m in msgs] == list(range(len(msgs)))
    assert all(m["data"]["payload"] == [m["data"]["i"]] * (m["data"]["i"] % 5) for m in msgs)


def test_labels_to_rgb_matches_lookup():
    labels = np.array([[0, 1, 12], [3, 9, 10]])
    rgb = labels_to_rgb(labels)
    assert rgb.shape == (2, 3, 3) and rgb.dtype == np.uint8
    for i in range(2):
        for j in range(3):
            np.testing.assert_array_equal(rgb[i, j], PALETTE[labels[i, j] % 10])
    assert len({tuple(c) for c in PALETTE}) == len(PALETTE)
    np.testing.assert_array_equal(labels_to_rgb(labels.astype(float)), rgb)
    with pytest.raises(ValueError, match="2-D"):
        labels_to_rgb(np.zeros(3, int))
    with pytest.raises(ValueError, match=">= 0"):
        labels_to_rgb(-np.ones((2, 2), int))
    with pytest.raises(TypeError, match="integers"):
        labels_to_rgb(np.full((2, 2), 0.5))


def test_to_jsonable_and_schema():
    value = {"a": np.float32(0.5), "b": np.arange(3), "c": (np.int64(2), np.nan), "d": None,
             "e": np.inf, "f": True}
    out = to_jsonable(value)
    assert out == {"a": 0.5, "b": [0, 1, 2], "c": [2, None], "d": None, "e": None, "f": True}
    json.dumps(out, allow_nan=False)
    with pytest.raises(TypeError, match="not JSON-serialisable"):
        to_jsonable({"x": object()})
    with pytest.raises(TypeError, match="keys must be str"):
        to_jsonable({1: 2})
    assert to_jsonable({1: {np.int64(2): np.arange(2)}}, stringify_keys=True) == {"1": {"2": [0, 1]}}
    with pytest.raises(TypeError, match="not JSON-serialisable"):
        to_jsonable({1: object()}, stringify_keys=True)
    schema = infer_json_schema(out, "t")
    props = schema["properties"]
    assert props["b"] == {"type": "array", "items": {"type": "integer"}}
    assert props["c"] == {"type": "array", "items": {"type": "integer"}} or \
        props["c"]["items"]["type"] in (["integer", "null"], ["number", "null"])
    assert props["a"]["type"] == ["number", "null"] and props["f"] == {"type": "boolean"}
    assert props["d"]["type"] == "null"
    nested = infer_json_schema({"m": [[1.0, 2.0]], "o": {"k": 3, "s": "x"}}, "n")["properties"]
    assert nested["m"]["items"]["items"] == {"type": ["number", "null"]}
    assert nested["o"]["properties"] == {"k": {"type": "integer"}, "s": {"type": "string"}}
    assert infer_json_schema({"mix": [1, 2.5]}, "m")["properties"]["mix"]["items"] == \
        {"type": ["number", "null"]}


def test_bad_inputs(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ValueError, match="cannot create run-log folder"):
        RunLog(blocker / "sub", "r")
    with pytest.raises(ValueError, match="run_name"):
        RunLog(tmp_path / "a", "")
    with pytest.raises(TypeError, match="directory"):
        RunLog(3, "r")
    log = RunLog(tmp_path / "b", "r", rerun=False)
    assert log.rrd_path is None and log.recording is None
    with pytest.raises(ValueError, match="one per time"):
        log.log_scalars("c", np.arange(3), np.zeros(4))
    with pytest.raises(ValueError, match="integers"):
        log.log_scalars("c", np.array([0.5, 1.0]), np.zeros(2))
    with pytest.raises(ValueError, match="names"):
        log.log_scalars("c", np.arange(3), np.zeros((3, 2)), names=["one"])
    with pytest.raises(ValueError, match="entity"):
        log.log_scalars("", np.arange(3), np.zeros(3))
    with pytest.raises(ValueError, match="shape"):
        log.log_arm_motion("arm", np.arange(3.0), np.zeros((3, 4, 2)), np.zeros((3, 5, 2)))
    with pytest.raises(ValueError, match="shape"):
        log.log_arm_motion("arm", np.arange(2.0), np.zeros((3, 4, 2)), np.zeros((3, 4, 2)))
    with pytest.raises(ValueError, match="shape of X_desired"):
        log.log_task_errors("e", np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="T = len"):
        log.log_joint_trajectories("/q", np.arange(4.0), np.zeros((2, 5, 3)))
    with pytest.raises(ValueError, match="extra"):
        log.log_joint_trajectories("/q", np.arange(4.0), np.zeros((2, 4, 3)), extra=[{}])
    with pytest.raises(TypeError, match="dict"):
        log.log_json("/t", [1, 2])
    with pytest.raises(ValueError, match="topic"):
        log.log_json("", {})
    with pytest.raises(ValueError, match="log_time_ns"):
        log.log_json("/t", {}, log_time_ns=-1)
    log.close()
    log.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        log.log_json("/t", {})
    with pytest.raises(ValueError, match="kind"):
        rrd_entity_row_counts(tmp_path / "b" / "run.rrd", kind="other")
    with pytest.raises(ValueError, match="no such"):
        rrd_entity_row_counts(tmp_path / "missing.rrd")


def test_sections_do_not_inherit_sticky_time(tmp_path):
    # log_arm_motion ends with reset_time: a later plain log() has no "time" index.
    import rerun as rr

    with RunLog(tmp_path, "r", mcap=False) as log:
        log.log_arm_motion("arm", np.arange(3.0), np.zeros((3, 3, 2)), np.zeros((3, 3, 2)))
        log.recording.log("later", rr.Points2D([[0.0, 0.0]]))
    from rerun.chunk import RrdReader

    later = [c for c in RrdReader(str(tmp_path / "run.rrd")).stream() if c.entity_path == "/later"]
    assert later and all("time" not in c.timeline_names for c in later)


def test_failing_mcap_finish_still_finishes_the_rrd(tmp_path):
    log = RunLog(tmp_path, "r")
    log.log_scalars("c", np.arange(3), np.zeros(3), mcap_topic=False)

    def broken_finish():
        raise OSError("disk full")

    log._mcap._writer.finish = broken_finish
    with pytest.raises(OSError, match="disk full"):
        log.close()
    assert log.closed and log._mcap._file.closed
    ok, text = verify_rrd(tmp_path / "run.rrd")  # the footer was written: disconnect ran
    assert ok, text


# ---------------------------------------------------------------------------- layout, cells, reruns
def test_rrd_carries_the_default_blueprint(small_run):
    from rerun.chunk import RrdReader

    reader = RrdReader(str(small_run["dir"] / "run.rrd"))
    assert len(reader.blueprints()) >= 1
    from taskmp_drake.runlog import default_blueprint

    bp = default_blueprint()  # the views are rooted at the trees the studies write
    import rerun.blueprint as rrb

    origins = set()

    def walk(part):
        if isinstance(part, rrb.View):
            origins.add(str(part.origin))
        for child in getattr(part, "contents", []) or []:
            walk(child)

    walk(bp.root_container)
    assert {"/arm", "/errors", "/curves", "/results"} <= origins


def test_cell_writes_rerun_points_and_mcap_rows_as_cells_finish(tmp_path):
    rows0 = [{"task": "task2", "method": "gating", "split": "test", "n_components": 5,
              "trial": 0, "mse": 0.25, "flag": True, "artefacts": {"loglik": [1.0, 2.0]}}]
    rows1 = [{"task": "task2", "method": "gating", "split": "test", "n_components": 5,
              "trial": 1, "mse": float("nan")},
             {"task": "task2", "method": "gating", "split": "train", "n_components": 5,
              "trial": 1, "mse": 0.125}]
    log = RunLog(tmp_path, "cells")
    assert log.cell(rows0) == 0
    # before close: the point is already on disk (flushed), the MCAP rows too
    counts = rrd_entity_row_counts(tmp_path / "run.rrd", kind="temporal")
    assert counts == {"/results/task2/gating/test/mse": 1}
    assert log.cell(rows1) == 1
    log.close()
    values = _rrd_columns(tmp_path / "run.rrd", "/results/task2/gating/test/mse", "Scalars:scalars")
    assert [v[0] for v in values] == [0.25]  # the NaN of cell 1 is skipped
    assert rrd_entity_row_counts(tmp_path / "run.rrd", kind="temporal")[
        "/results/task2/gating/train/mse"] == 1
    res = read_mcap_messages(tmp_path / "run.mcap", topics="/results")
    assert [m["data"]["trial"] for m in res] == [0, 1, 1]
    assert "artefacts" not in res[0]["data"] and res[1]["data"]["mse"] is None
    (curve,) = read_mcap_messages(tmp_path / "run.mcap", topics="/training/loglik")
    assert curve["data"] == {"task": "task2", "method": "gating", "split": "test",
                             "n_components": 5, "trial": 0, "loglik": [1.0, 2.0]}
    with pytest.raises(TypeError, match="list of dicts"):
        RunLog(tmp_path / "other", "x").cell({"mse": 1.0})


def test_rerun_writes_segments_and_promotes_them_only_on_a_clean_close(tmp_path):
    with RunLog(tmp_path, "r") as log:
        for i in range(3):
            log.log_json("/results", {"i": i})
    first_mcap = (tmp_path / "run.mcap").read_bytes()
    first_rrd = (tmp_path / "run.rrd").read_bytes()
    # a rerun that dies: the earlier files are untouched, its segment stays readable beside them
    with pytest.raises(KeyboardInterrupt):
        with RunLog(tmp_path, "r") as log:
            log.log_json("/results", {"i": 99})
            assert (tmp_path / "run.1.mcap").exists() and (tmp_path / "run.1.rrd").exists()
            raise KeyboardInterrupt
    assert (tmp_path / "run.mcap").read_bytes() == first_mcap
    assert (tmp_path / "run.rrd").read_bytes() == first_rrd
    assert mcap_topic_counts(tmp_path / "run.1.mcap") == {"/results": 1, RRD_ROWS_TOPIC: 1}
    # a rerun that finishes replaces the files with its own (a study re-logs earlier cells)
    with RunLog(tmp_path, "r") as log:
        assert log._mcap.path.name == "run.2.mcap"
        for i in range(4):
            log.log_json("/results", {"i": i})
    assert mcap_topic_counts(tmp_path / "run.mcap") == {"/results": 4, RRD_ROWS_TOPIC: 1}
    assert not (tmp_path / "run.2.mcap").exists() and not (tmp_path / "run.2.rrd").exists()
    # the killed rerun's segments are superseded and removed (issue 24, N5)
    assert not (tmp_path / "run.1.mcap").exists() and not (tmp_path / "run.1.rrd").exists()
    ok, text = verify_rrd(tmp_path / "run.rrd")
    assert ok, text


def test_mcap_is_never_written_through_a_planted_symlink(tmp_path):
    outside = tmp_path / "outside.txt"
    outside.write_text("keep")
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.mcap").symlink_to(outside)  # an existing name: the log takes a new segment
    with RunLog(run, "r", rerun=False) as log:
        log.log_json("/x", {"a": 1})
    assert outside.read_text() == "keep"
    assert not (run / "run.mcap").is_symlink()
    assert mcap_topic_counts(run / "run.mcap") == {"/x": 1}


def test_write_errors_raise_oserror_naming_the_file_and_never_hang(tmp_path, monkeypatch):
    import taskmp_drake.runlog.segments as segments

    # too little free space: refused before the Rerun sink (whose save would block) is opened
    monkeypatch.setattr(segments, "_free_bytes", lambda folder: 10_000)
    with pytest.raises(OSError, match="No space left on device") as info:
        RunLog(tmp_path / "a", "r")
    assert info.value.errno == 28 and "\n" not in str(info.value)
    monkeypatch.undo()
    # a Rerun flush that fails (the SDK's writer thread died) -> OSError naming run.rrd, once
    log = RunLog(tmp_path / "b", "r", mcap=False, flush_timeout=0.5)

    class Broken:
        def __getattr__(self, name):
            return getattr(real, name)

        def flush(self, timeout_sec):
            raise RuntimeError("File-writer thread shut down prematurely")

    real = log._rerun._rec
    parked = []
    monkeypatch.setattr(log._rerun, "_abandon", lambda: parked.append(True))
    log._rerun._rec = Broken()
    with pytest.raises(OSError, match="cannot write the Rerun recording") as info:
        log.cell([{"task": "t", "mse": 1.0}])
    assert str(tmp_path / "b" / "run.rrd") in str(info.value) and parked == [True]
    with pytest.raises(OSError):  # close reports it again instead of waiting on the stream
        log.close()
    log._rerun._rec = real
    real.disconnect()
    # an MCAP write error names the file
    log = RunLog(tmp_path / "c", "r", rerun=False)

    def full(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(log._mcap._writer, "add_message", full)
    with pytest.raises(OSError, match="cannot write the MCAP log") as info:
        log.log_json("/x", {"a": 1})
    assert info.value.filename == str(tmp_path / "c" / "run.mcap")
    with pytest.raises(ValueError, match="flush_timeout"):
        RunLog(tmp_path / "d", "r", flush_timeout=0)


def test_taskmp_logs_command(small_run, capsys, tmp_path):
    from taskmp_drake.cli import main

    assert main(["logs", str(small_run["dir"])]) == 0
    out = capsys.readouterr().out
    assert "/results" in out and "/curves/loglik" in out and "/arm/test_0/desired" in out
    assert main(["logs", str(small_run["dir"]), "--topic", "/results", "--limit", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and json.loads(lines[0])["data"]["trial"] == 0
    assert main(["logs", str(small_run["dir"] / "run.mcap")]) == 0
    capsys.readouterr()
    assert main(["logs", str(tmp_path)]) == 2  # neither file: one line, status 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds neither" in err
    assert main(["logs", str(small_run["dir"]), "--topic", "/nope"]) == 2
    assert "no messages" in capsys.readouterr().err


def test_joint_trajectories_occupy_consecutive_log_time_windows(tmp_path):
    """One log_time timeline per test point (issue 23): a plot of a topic over log time shows one
    trajectory after the other, whether they come in one call or one call per point."""
    times = np.linspace(0.0, 1.0, 11)
    with RunLog(tmp_path, "w", rerun=False) as log:
        log.log_joint_trajectories("/joints/one_call", times, np.zeros((3, 11, 2)))
        for i in range(3):
            log.log_joint_trajectories("/joints/per_point", times, np.zeros((11, 2)),
                                       extra=[{"test_index": i}])
    for topic, key in (("/joints/one_call", "trajectory"), ("/joints/per_point", "test_index")):
        msgs = read_mcap_messages(tmp_path / "run.mcap", topics=topic)
        t = np.array([m["log_time"] for m in msgs])
        assert np.all(np.diff(t) > 0)  # file order is log-time order: no interleaving
        ids = [m["data"][key] for m in msgs]
        assert ids == sorted(ids)
        windows = [(t[np.array(ids) == i].min(), t[np.array(ids) == i].max()) for i in range(3)]
        for (a0, a1), (b0, b1) in zip(windows, windows[1:]):
            assert a1 - a0 == 10**9 and b0 >= a1 + TRAJECTORY_GAP_NS
