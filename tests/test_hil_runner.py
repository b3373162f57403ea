"""The HIL matrix runner against a fake robot registered for the test: parallel cells, timeouts,
crashes, resume, --only, reports, compare, SIGINT teardown and the Dask executor.

This module holds the fake robot's harness (``FakeHarness``, run by the one cell engine): the
runner's worker processes import it by name.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar
from xml.etree import ElementTree as ET

import psutil
import pytest

from faults.catalogue import CatalogueFault
from hil import executors
from hil.engine import CellRun, RobotHarness
from hil.matrix import Matrix, load_matrix, register_robot
from hil.process import ManagedProcess, stop_all
from hil.report import Figure
from hil.runner import run_matrix

# ------------------------------------------------------------------------------------------ the fake robot

SCENARIO_NAMES = ("ok", "fail", "hang", "stubborn", "crash", "raise", "children")


@dataclass(frozen=True)
class FakeParams:
    sleep_s: float = 0.0
    value: float = 1.0
    record: str = ""   # a file each run appends its cell folder's name to
    token: str = ""    # an argument of the child processes, to find them


def _png(width: int = 4, height: int = 3) -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    rows = b"".join(b"\x00" + b"\xff\x00\x00" * width for _ in range(height))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


_FAKE_SIM = ("import json, sys, time; json.dump({'fake': 'loopback'}, open(sys.argv[1], 'w')); "
             "time.sleep(600)")


class FakeHarness(RobotHarness):
    """A robot whose simulator writes its endpoints and sleeps, whose daemon is the idle control, and
    whose scenarios misbehave on purpose: fail, hang, ignore SIGTERM, crash, raise, start children."""

    robot = "fake"
    Params = FakeParams
    scenarios: ClassVar[dict[str, str]] = {name: f"the runner's {name} case" for name in SCENARIO_NAMES}

    def faults(self) -> dict[str, CatalogueFault]:
        return {"glitch": CatalogueFault("glitch", "fake", "bytes dropped", (("drop_bytes", {}),), 1.0, 1.5)}

    def simulator_argv(self, run: CellRun) -> list[str]:
        return [sys.executable, "-c", _FAKE_SIM, str(run.out_dir / "endpoints.json")]

    def daemon_config(self, run: CellRun, endpoints: dict[str, Any]) -> str:
        return ""

    def daemon_argv(self, run: CellRun, config_path: Path) -> list[str]:
        return self.control_argv(run, "idle", config_path)

    def run_scenario(self, run: CellRun) -> None:
        scenario, p, out_dir, progress = run.spec.scenario, run.params, run.out_dir, run.progress
        run.extra["started"] = time.time()
        if p.record:
            with open(p.record, "a") as f:
                f.write(out_dir.name + "\n")
        progress(f"fake {scenario} starting in {out_dir}")
        if scenario == "crash":
            os._exit(3)
        if scenario == "raise":
            raise RuntimeError("fake failure inside run_cell")
        if scenario == "stubborn":
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        children: list[ManagedProcess | None] = []
        if scenario in ("hang", "stubborn", "children"):
            for i in range(2):
                children.append(ManagedProcess(f"child{i}", [sys.executable, "-c", "import time; time.sleep(600)",
                                                             p.token or "fake-child"], out_dir / f"child{i}.log"))
            (out_dir / "children.pids").write_text(" ".join(str(c.pid) for c in children if c is not None))
        if scenario in ("hang", "stubborn"):
            progress(f"fake {scenario}: hanging")
            while True:
                time.sleep(0.2)
        time.sleep(p.sleep_s)
        stop_all(children, {})
        progress(f"fake {scenario} done")

    def judge(self, run: CellRun) -> list[Figure]:
        if run.spec.fault == "glitch":
            (run.out_dir / "faults.json").write_text(json.dumps([{"kind": "drop_bytes", "start_s": 1.0,
                                                                  "end_s": 2.5, "dropped": 7}]))
        limit = 0.0 if run.spec.scenario == "fail" else 10.0
        return [Figure("value", run.params.value + run.spec.seed, "m", limit,
                       description="the spec's value plus the seed"),
                Figure("started", run.extra["started"], "s"), Figure("ended", time.time(), "s")]

    def plot(self, run: CellRun) -> list[Path]:
        (run.out_dir / "plot.png").write_bytes(_png())
        return [run.out_dir / "plot.png"]


register_robot("fake", f"{__name__}:FakeHarness")

# ------------------------------------------------------------------------------------------ helpers


def _matrix(tmp_path: Path, body: str, name: str = "m.toml") -> Matrix:
    path = tmp_path / name
    path.write_text('name = "fake"\n' + textwrap.dedent(body))
    return load_matrix(path)


def _results(out: Path) -> dict[str, Any]:
    return json.loads((out / "results.json").read_text())


def _alive(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def _pids(folder: Path) -> list[int]:
    return [int(p) for p in (folder / "children.pids").read_text().split()]


# ------------------------------------------------------------------------------------------ tests


def test_parallel_cells_criteria_and_reports(tmp_path: Path) -> None:
    matrix = _matrix(tmp_path, """
        [defaults]
        robot = "fake"
        timeout_s = 60
        [[cell]]
        scenario = "ok"
        seeds = [0, 1, 2]
        params = { sleep_s = 1.5 }
        criteria = { value = { max = 2.5 } }
        [[cell]]
        scenario = "fail"
        [[cell]]
        name = "fake-glitch"
        scenario = "ok"
        fault = "glitch"
        criteria = { reaction_s = { max = 0.6 } }
    """)
    out = tmp_path / "run"
    run = run_matrix(matrix, out, jobs=2)
    names = [r.cell.name for r in run.records]
    assert names == ["fake-ok", "fake-ok-s1", "fake-ok-s2", "fake-fail", "fake-glitch"]  # matrix order
    verdicts = {r.cell.name: r.result.passed for r in run.records}
    assert verdicts == {"fake-ok": True, "fake-ok-s1": True, "fake-ok-s2": False, "fake-fail": False,
                        "fake-glitch": False}
    assert not run.passed and run.exit_code == 1

    # two at a time: intervals of the sleeping cells overlap, never more than two at once
    spans = [(r.result.figures[1].value, r.result.figures[2].value) for r in run.records]
    overlaps = [sum(1 for s, e in spans if s <= t < e) for t, _ in spans]
    assert max(overlaps) == 2

    # each cell's folder: its artefacts and cell.json
    for name in names:
        assert (out / name / "cell.json").exists() and (out / name / "worker.log").exists()
        assert (out / name / "plot.png").read_bytes().startswith(b"\x89PNG")
    cell_file = json.loads((out / "fake-ok-s2" / "cell.json").read_text())
    assert cell_file["passed"] is False and cell_file["raw"]["figures"][0]["limit"] == 10.0
    assert cell_file["result"]["figures"][0]["limit"] == 2.5

    doc = _results(out)
    assert doc["matrix"] == "fake" and doc["jobs"] == 2 and doc["wall_s"] > 0 and doc["start"] and doc["end"]
    assert doc["counts"] == {"cells": 5, "finished": 5, "passed": 2, "failed": 3}
    cells = {c["name"]: c for c in doc["cells"]}
    assert cells["fake-ok-s2"]["figures"]["value"] == {
        "name": "value", "value": 3.0, "unit": "m", "limit": 2.5, "op": "<=",
        "description": "the spec's value plus the seed", "source": "judge", "judged": True, "passed": False}
    assert cells["fake-glitch"]["fault_windows"] == [{"kind": "drop_bytes", "start_s": 1.0, "end_s": 2.5,
                                                      "dropped": 7}]
    assert "reaction_s" in cells["fake-glitch"]["error"] and "did not produce" in cells["fake-glitch"]["error"]
    assert cells["fake-ok"]["plots"] == ["fake-ok/plot.png"]

    suite = ET.parse(out / "junit.xml").getroot()
    assert (suite.get("tests"), suite.get("failures"), suite.get("errors")) == ("5", "2", "1")
    cases = {c.get("name"): c for c in suite.iter("testcase")}
    assert cases["fake-ok"].find("failure") is None and cases["fake-ok"].find("error") is None
    assert "value = 3 m, must be <= 2.5 m" in cases["fake-ok-s2"].find("failure").get("message")
    assert "reaction_s" in cases["fake-glitch"].find("error").get("message")
    assert cases["fake-fail"].get("classname") == "hil.fake.fail"

    page = (out / "report.html").read_text()
    assert page.count("<tr><td><a href='#cell-") == 5
    assert page.count("data:image/png;base64,") == 5
    assert "drop_bytes" in page and "Fault windows" in page
    assert "fake ok done" in page and "worker.log (tail)" in page
    assert "value = 3 m &lt;= 2.5 m <span class='fail'>FAIL" in page
    assert "| fake-ok-s2 |" not in page and "FAIL" in (out / "report.md").read_text()


def test_timeout_kills_the_cell_and_its_process_tree(tmp_path: Path) -> None:
    matrix = _matrix(tmp_path, """
        [[cell]]
        robot = "fake"
        scenario = "hang"
        timeout_s = 4
        [[cell]]
        robot = "fake"
        scenario = "ok"
        params = { sleep_s = 1.0 }
    """)
    run = run_matrix(matrix, tmp_path / "run", jobs=2)
    hung, fine = run.records
    assert fine.result.passed  # the cell beside the hung one is not disturbed
    assert hung.status == "timeout" and not hung.result.passed
    assert "timed out after 4 s" in hung.result.error and "process tree" in hung.result.error
    assert "fake hang: hanging" in hung.result.logs["worker.log (tail)"]
    for pid in _pids(hung.folder):
        assert not _alive(pid), f"child {pid} of the hung cell survived"
    assert json.loads((hung.folder / "cell.json").read_text())["status"] == "timeout"


def test_a_worker_ignoring_sigterm_is_killed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(executors, "STOP_GRACE_S", 1.0)
    matrix = _matrix(tmp_path, '[[cell]]\nrobot = "fake"\nscenario = "stubborn"\ntimeout_s = 3\n')
    started = time.monotonic()
    (record,) = run_matrix(matrix, tmp_path / "run", progress_bar=False).records
    assert record.status == "timeout" and time.monotonic() - started < 30
    for pid in _pids(record.folder):
        assert not _alive(pid)


def test_crashing_and_raising_cells_fail_with_a_reason(tmp_path: Path) -> None:
    matrix = _matrix(tmp_path, """
        [[cell]]
        robot = "fake"
        scenario = ["crash", "raise"]
    """)
    crash, raised = run_matrix(matrix, tmp_path / "run", jobs=2, progress_bar=False).records
    assert crash.status == "crashed" and "exited with 3 without a result" in crash.result.error
    assert "fake crash starting" in crash.result.logs["worker.log (tail)"]
    assert raised.result.error == "RuntimeError: fake failure inside run_cell"


def test_resume_reruns_only_unfinished_cells_and_reapplies_criteria(tmp_path: Path) -> None:
    record_file = tmp_path / "runs.txt"
    body = f"""
        [[cell]]
        robot = "fake"
        scenario = "ok"
        seeds = [0, 1, 2]
        params = {{ record = "{record_file}" }}
        criteria = {{ value = {{ max = LIMIT }} }}
    """
    out = tmp_path / "run"
    first = run_matrix(_matrix(tmp_path, body.replace("LIMIT", "5")), out, progress_bar=False)
    assert first.passed and sorted(record_file.read_text().split()) == ["fake-ok", "fake-ok-s1", "fake-ok-s2"]
    (out / "fake-ok-s1" / "cell.json").unlink()  # as if interrupted while it ran
    record_file.write_text("")
    again = run_matrix(_matrix(tmp_path, body.replace("LIMIT", "1.5")), out, resume_dir=out, progress_bar=False)
    assert record_file.read_text().split() == ["fake-ok-s1"]
    assert [r.status for r in again.records] == ["resumed", "done", "resumed"]
    # the new criteria (value <= 1.5; value = 1 + seed) apply to the reused cells too
    assert [r.result.passed for r in again.records] == [True, False, False]
    assert _results(out)["cells_resumed"] == 2

    # resuming into another folder copies the finished cells; a changed cell definition reruns
    record_file.write_text("")
    other = tmp_path / "other"
    changed = body.replace("LIMIT", "5").replace("seeds = [0, 1, 2]", "seeds = [0, 1, 2]\nparams.value = 2.0")
    changed = changed.replace(f'params = {{ record = "{record_file}" }}\n', "")
    changed = changed.replace("params.value = 2.0", f'params = {{ record = "{record_file}", value = 2.0 }}')
    third = run_matrix(_matrix(tmp_path, changed), other, resume_dir=out, progress_bar=False)
    assert sorted(record_file.read_text().split()) == ["fake-ok", "fake-ok-s1", "fake-ok-s2"]
    assert all(r.status == "done" for r in third.records)
    record_file.write_text("")
    fourth = run_matrix(_matrix(tmp_path, body.replace("LIMIT", "5")), tmp_path / "copy", resume_dir=out,
                        progress_bar=False)
    assert record_file.read_text() == "" and all(r.status == "resumed" for r in fourth.records)
    assert (tmp_path / "copy" / "fake-ok-s2" / "plot.png").exists()


def test_only_selects_cells_by_pattern(tmp_path: Path) -> None:
    matrix = _matrix(tmp_path, '[[cell]]\nrobot = "fake"\nscenario = "ok"\nseeds = [0, 1, 2]\n')
    run = run_matrix(matrix, tmp_path / "run", only=["*-s1", "fake-ok"], progress_bar=False)
    assert [r.cell.name for r in run.records] == ["fake-ok", "fake-ok-s1"]
    assert not (tmp_path / "run" / "fake-ok-s2").exists()
    with pytest.raises(ValueError, match=r"no cell of matrix 'fake' matches nothing-\*"):
        run_matrix(matrix, tmp_path / "run2", only=["nothing-*"])


def test_compare_reports_changes_and_fails_on_a_regression(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from hil.cli import main

    body = '[[cell]]\nrobot = "fake"\nscenario = "ok"\nseeds = [0, 1]\nparams = { value = VALUE }\n'
    run_matrix(_matrix(tmp_path, body.replace("VALUE", "1.0")), tmp_path / "a", progress_bar=False)
    run_matrix(_matrix(tmp_path, body.replace("VALUE", "9.5")), tmp_path / "b", progress_bar=False)
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b" / "results.json")]) == 1
    text = capsys.readouterr().out
    assert "fake-ok-s1" in text and "REGRESSED" in text
    assert "1 → 9.5" in text and "+8.5 m (+850.0 %)" in text  # fake-ok: value 1 → 9.5
    assert "1 cell(s) passed in A and fail in B: fake-ok-s1" in text  # 10.5 > 10; fake-ok (9.5) still passes
    assert main(["compare", str(tmp_path / "b"), str(tmp_path / "a")]) == 0
    assert "now passes" in capsys.readouterr().out
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "missing")]) == 2


def test_cli_usage_errors_exit_2_and_list(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from hil.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text('[[cell]]\nrobot = "fake"\nscenario = "nope"\n')
    assert main(["run", "--matrix", str(bad)]) == 2
    assert "cell #1: scenario: unknown fake scenario 'nope'" in capsys.readouterr().err
    good = tmp_path / "good.toml"
    good.write_text('[[cell]]\nrobot = "fake"\nscenario = "ok"\nseeds = [0, 3]\n')
    assert main(["run", "--matrix", str(good), "--list"]) == 0
    listed = capsys.readouterr().out
    assert "2 cells" in listed and "fake-ok-s3" in listed
    assert main(["run", "--matrix", str(good), "--only", "x*"]) == 2
    assert main(["run", "--matrix", str(good), "--resume", str(tmp_path / "nowhere")]) == 2
    assert main(["run", "--matrix", str(good), "--jobs", "0"]) == 2


_RUNNER_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
from hil.matrix import register_robot
register_robot("fake", "test_hil_runner:FakeHarness")
from hil.cli import main
sys.exit(main(["run", "--matrix", {matrix!r}, "--jobs", "2", "--out", {out!r}]))
"""


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_every_cell_and_leaves_no_process_behind(tmp_path: Path, signum: int) -> None:
    token = f"jetbridge-test-child-{os.getpid()}-{time.monotonic_ns()}"
    matrix = tmp_path / "m.toml"
    matrix.write_text(textwrap.dedent(f"""
        [[cell]]
        robot = "fake"
        scenario = "children"
        seeds = [0, 1, 2]
        params = {{ sleep_s = 120.0, token = "{token}" }}
    """))
    out = tmp_path / "run"
    script = _RUNNER_SCRIPT.format(tests=str(Path(__file__).parent), matrix=str(matrix), out=str(out))
    runner = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while not all((out / n / "children.pids").exists() for n in ("fake-children", "fake-children-s1")):
            assert runner.poll() is None, runner.communicate()
            assert time.monotonic() < deadline, "the cells never started their children"
            time.sleep(0.2)
        descendants = psutil.Process(runner.pid).children(recursive=True)
        children = _pids(out / "fake-children") + _pids(out / "fake-children-s1")
        assert {p.pid for p in descendants} >= set(children)
        runner.send_signal(signum)
        _stdout, stderr = runner.communicate(timeout=60)
    finally:
        if runner.poll() is None:
            runner.kill()
    assert runner.returncode == 128 + signum, stderr.decode()
    assert b"interrupted" in stderr and b"--resume" in stderr
    for proc in descendants:
        assert not _alive(proc.pid), f"{proc.pid} survived the runner"
    leftovers = [p.pid for p in psutil.process_iter(["cmdline"]) if token in (p.info["cmdline"] or [])]
    assert leftovers == []
    doc = _results(out)
    assert doc["interrupted"] is True and doc["counts"]["finished"] == 0
    assert not (out / "fake-children" / "cell.json").exists()  # left for --resume to run again


def test_dask_local_cluster_gives_the_same_results_with_the_artefacts(tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    distributed = pytest.importorskip("distributed")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")]))
    matrix = _matrix(tmp_path, """
        [[cell]]
        robot = "fake"
        scenario = ["ok", "fail"]
        seeds = [0, 1]
        fault = "glitch"
        params = { sleep_s = 0.2 }
    """)
    local = run_matrix(matrix, tmp_path / "local", jobs=2, progress_bar=False)
    with distributed.LocalCluster(host="127.0.0.1", n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        executor = executors.DaskExecutor(client)
        assert executor.jobs == 2
        remote = run_matrix(matrix, tmp_path / "dask", executor=executor, progress_bar=False)
        executor.shutdown()
    assert [r.cell.name for r in remote.records] == [r.cell.name for r in local.records]
    assert [r.result.passed for r in remote.records] == [r.result.passed for r in local.records] \
        == [True, True, False, False]
    for a, b in zip(local.records, remote.records, strict=True):
        assert a.result.figures[0] == b.result.figures[0]
        folder = tmp_path / "dask" / b.cell.name
        assert b.folder == folder
        for name in ("plot.png", "worker.log", "cell.json", "faults.json", "cell-result.json"):
            assert (folder / name).exists(), name
    doc = _results(tmp_path / "dask")
    assert doc["executor"].startswith("Dask cluster tcp://127.0.0.1:")
    assert [c["plots"] for c in doc["cells"]] == [[f"{c['name']}/plot.png"] for c in doc["cells"]]
    assert "data:image/png;base64," in (tmp_path / "dask" / "report.html").read_text()


# ------------------------------------------------------------------------------------------ real robots

# A small matrix of real cells end to end through the runner (simulator and daemon processes as
# deployed): all three robots, a fault cell each (a link lost for a while: the device's failsafe
# acts within its bound and the daemon recovers or goes safe).
REAL_MATRIX = """
[defaults]
timeout_s = 180
[[cell]]
robot = "mwor"
scenario = "figure-eight"
fault = "serial-unplug"
params = { duration_s = 20.0 }
criteria = { max_position_error_before_fault = { max = 0.05 } }
[[cell]]
robot = "quad"
scenario = "square"
fault = "udp-partition"
params = { vehicle = "point-mass" }
[[cell]]
robot = "sphere"
scenario = "line-centre-motion"
fault = "can-bus-off"
params = { length_m = 3.0 }
criteria = { watchdog_disarm_node0 = { max = 0.55 } }
"""


@pytest.mark.hil
def test_real_matrix_end_to_end_all_three_robots(tmp_path: Path) -> None:
    """One fault cell per robot through the runner, as `jetbridge hil run` does (about 45 s);
    one job at a time so a 2-core CI machine does not deschedule the control loops."""
    matrix = _matrix(tmp_path, REAL_MATRIX)
    run = run_matrix(matrix, tmp_path / "run", jobs=1, progress_bar=False)
    failures = {r.cell.name: r.result.failures() for r in run.records if not r.result.passed}
    assert run.passed, failures
    assert {r.cell.robot for r in run.records} == {"mwor", "quad", "sphere"}
    for record in run.records:
        assert (record.folder / "sim.log").exists() and (record.folder / "daemon.log").exists()
        assert list(record.folder.glob("*.png")), record.cell.name
    page = (tmp_path / "run" / "report.html").read_text()
    assert page.count("data:image/png;base64,") >= 6


def test_daemons_run_from_the_named_jetbridge(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """``--daemon-command`` (its environment variable): the daemons come from another install, the
    simulators and the judges stay with this one; a path that is not an executable is refused."""
    from hil.cli import main as hil_main
    from hil.engine import DAEMON_COMMAND_ENV, daemon_command, jetbridge_command

    monkeypatch.delenv(DAEMON_COMMAND_ENV, raising=False)
    assert daemon_command() == jetbridge_command()
    monkeypatch.setenv(DAEMON_COMMAND_ENV, "/opt/robot/bin/jetbridge")

    class Harness(RobotHarness):
        robot = "mwor"

    argv = Harness.daemon_argv(Harness.__new__(Harness), None, tmp_path / "mwor.toml")  # type: ignore[arg-type]
    assert argv == ["/opt/robot/bin/jetbridge", "daemon", "mwor", "--config", str(tmp_path / "mwor.toml")]
    not_executable = tmp_path / "jetbridge"
    not_executable.write_text("#!/bin/sh\n")
    assert hil_main(["run", "--matrix", "full", "--only", "mwor-line", "--daemon-command", str(not_executable)]) == 2
