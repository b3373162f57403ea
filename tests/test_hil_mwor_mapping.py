"""Mapping under HIL: the room's route with the LiDAR and SLAM, the simulator and the daemon as two
processes; the map file judged against the world's ground truth. Slow (about a minute a cell)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from hil.engine import jetbridge_command

pytestmark = [pytest.mark.hil, pytest.mark.slow]


def _run(out: Path, *only: str) -> dict:
    argv = [*jetbridge_command(), "hil", "run", "--matrix", "full", "--out", str(out)]
    for name in only:
        argv += ["--only", name]
    subprocess.run(argv, capture_output=True, text=True, timeout=900)
    return json.loads((out / "results.json").read_text())


def test_room_mapping_meets_the_bar_and_the_controls_fail(tmp_path: Path) -> None:
    results = _run(tmp_path, "mwor-mapping-room", "mwor-mapping-room-control-*")
    cells = {c["name"]: c for c in results["cells"]}
    room = cells["mwor-mapping-room"]
    assert room["passed"], room
    figures = room["figures"]
    assert figures["map_iou"]["value"] >= 0.8
    assert figures["slam_pose_rms_error"]["value"] <= 0.10
    assert (tmp_path / "mwor-mapping-room" / "map" / "map.pgm").exists()
    assert (tmp_path / "mwor-mapping-room" / "map.png").stat().st_size > 10_000
    expected = {"zero-commands": {"map_iou", "slam_pose_rms_error", "path_progress"},
                "wrong-path": {"rms_position_error", "path_progress"}}
    for control, must_fail in expected.items():
        cell = cells[f"mwor-mapping-room-control-{control}"]
        failed = {name for name, f in cell["figures"].items() if f.get("judged") and not f.get("passed")}
        assert must_fail <= failed, (control, failed)


def test_lidar_unplug_and_garbage_cells_pass(tmp_path: Path) -> None:
    results = _run(tmp_path, "mwor-mapping-room-lidar-*")
    assert len(results["cells"]) == 2
    for cell in results["cells"]:
        assert cell["passed"], cell
        assert cell["figures"]["lidar_revolutions_after_fault"]["value"] >= 10
