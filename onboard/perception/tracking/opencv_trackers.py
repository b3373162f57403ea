"""OpenCV's single-object trackers behind the project's Tracker interface.

* ``opencv-nano``: ``cv2.TrackerNano``, NanoTrack (a light Siamese tracker) on the v2 pair of
  ONNX files (backbone + neck/head), each checked against its SHA-256 before use;
* ``opencv-mil``: ``cv2.TrackerMIL`` (multiple-instance learning, no model file);
* ``opencv-csrt``: ``cv2.TrackerCSRT``, only in OpenCV builds with the contrib modules.

OpenCV works on BGR frames and integer rectangles: the adapters convert the RGB frames of the
Tracker interface and round the boxes. When OpenCV reports the target lost, the last box stands.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from onboard.perception.tracking.types import Box, TrackerError

__all__ = [
    "NANOTRACK_FILES",
    "OpenCvTracker",
    "default_nanotrack_dir",
    "make_csrt",
    "make_mil",
    "make_nano",
    "nanotrack_files",
]

PROJECT_ROOT = Path(__file__).resolve().parents[3]
#: NanoTrack v2 files OpenCV's TrackerNano takes: role → (file name, first 16 hex digits of SHA-256).
NANOTRACK_FILES: dict[str, tuple[str, str]] = {
    "backbone": ("nanotrack_backbone_sim_v2.onnx", "530bdd0cd00f19af"),
    "neckhead": ("nanotrack_head_sim_v2.onnx", "0d8c0637be849f09"),
}


def default_nanotrack_dir() -> Path:
    """``$JETBRIDGE_NANOTRACK_DIR`` or ``<project>/../shared/models/nanotrack``."""
    env = os.environ.get("JETBRIDGE_NANOTRACK_DIR")
    return Path(env) if env else PROJECT_ROOT.parent / "shared" / "models" / "nanotrack"


def nanotrack_files(directory: Path | None = None) -> dict[str, Path]:
    """The NanoTrack v2 files in ``directory`` (default: ``default_nanotrack_dir()``), role → path,
    after checking each file's SHA-256 prefix; TrackerError when one is absent or differs."""
    directory = Path(directory) if directory is not None else default_nanotrack_dir()
    found: dict[str, Path] = {}
    for role, (name, prefix) in NANOTRACK_FILES.items():
        path = directory / name
        if not path.is_file():
            raise TrackerError(f"NanoTrack file {name} not found in {directory} (set --nanotrack-dir or "
                               "JETBRIDGE_NANOTRACK_DIR)")
        digest = hashlib.sha256()
        try:
            with path.open("rb") as stream:
                for chunk in iter(lambda: stream.read(1 << 20), b""):
                    digest.update(chunk)
        except OSError as exc:
            raise TrackerError(f"cannot read NanoTrack file {path}: {exc.strerror or exc}") from exc
        if not digest.hexdigest().startswith(prefix):
            raise TrackerError(f"NanoTrack file {path} has SHA-256 {digest.hexdigest()[:16]}…, expected {prefix}…: "
                               "not the published file")
        found[role] = path
    return found


def _rect(box: Box, width: int, height: int) -> tuple[int, int, int, int]:
    """``box`` as OpenCV's integer rectangle, at least 1 px a side; TrackerError when it is empty or
    outside the frame."""
    values = np.asarray(box.as_tuple(), np.float64)
    if not np.all(np.isfinite(values)) or box.w <= 0 or box.h <= 0:
        raise TrackerError(f"initial box {box.as_tuple()} is not a box (w and h must be > 0)")
    x, y = round(box.x), round(box.y)
    w, h = max(round(box.w), 1), max(round(box.h), 1)
    if x >= width or y >= height or x + w <= 0 or y + h <= 0:
        raise TrackerError(f"initial box {box.as_tuple()} lies outside the {width}×{height} frame")
    return x, y, w, h


class OpenCvTracker:
    """One of OpenCV's trackers: ``create()`` gives a fresh ``cv2.Tracker`` at every ``init``.

    ``lost`` counts the frames since ``init`` on which OpenCV reported the target lost (the last
    box stood for them).
    """

    def __init__(self, name: str, create: Callable[[], Any]) -> None:
        self.name = name
        self._create = create
        self._tracker: Any = None
        self._last: Box | None = None
        self.lost = 0

    def init(self, frame: np.ndarray, box: Box) -> None:
        """Start on the RGB ``frame`` (H×W×3 uint8) at ``box`` (0-based px)."""
        height, width = frame.shape[:2]
        rect = _rect(box, width, height)
        try:
            tracker = self._create()
            tracker.init(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), rect)
        except cv2.error as exc:
            raise TrackerError(f"{self.name}: OpenCV refused to start: {str(exc).strip()}") from exc
        self._tracker, self._last, self.lost = tracker, box, 0

    def update(self, frame: np.ndarray) -> Box:
        """The box (0-based px) in the next RGB ``frame``; the last one when OpenCV lost the target."""
        if self._tracker is None or self._last is None:
            raise TrackerError(f"{self.name}: update() before init()")
        ok, rect = self._tracker.update(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        if ok:
            self._last = Box(*(float(v) for v in rect))
        else:
            self.lost += 1
        return self._last


def _set_threads(threads: int) -> None:
    if threads < 0:
        raise TrackerError(f"threads must be >= 0, got {threads}")
    cv2.setNumThreads(int(threads))


def make_mil(threads: int = 2) -> OpenCvTracker:
    """``opencv-mil``: cv2.TrackerMIL with its default parameters."""
    _set_threads(threads)
    if not hasattr(cv2, "TrackerMIL_create"):
        raise TrackerError(f"cv2.TrackerMIL is not in this OpenCV build ({cv2.__version__})")
    return OpenCvTracker("opencv-mil", cv2.TrackerMIL_create)


def make_nano(threads: int = 2, nanotrack_dir: Path | None = None) -> OpenCvTracker:
    """``opencv-nano``: cv2.TrackerNano on the NanoTrack v2 backbone and neck/head (checked files)."""
    _set_threads(threads)
    if not hasattr(cv2, "TrackerNano_create"):
        raise TrackerError(f"cv2.TrackerNano is not in this OpenCV build ({cv2.__version__})")
    files = nanotrack_files(nanotrack_dir)

    def create() -> Any:
        params = cv2.TrackerNano_Params()
        params.backbone = str(files["backbone"])
        params.neckhead = str(files["neckhead"])
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)  # OpenCV 5 warns about DNN targets
        try:
            return cv2.TrackerNano_create(params)
        finally:
            cv2.utils.logging.setLogLevel(level)

    try:
        create()  # load the networks once here, so a broken file is reported before any frame
    except cv2.error as exc:
        raise TrackerError(f"opencv-nano: OpenCV cannot load the NanoTrack networks: {str(exc).strip()}") from exc
    return OpenCvTracker("opencv-nano", create)


def make_csrt(threads: int = 2) -> OpenCvTracker:
    """``opencv-csrt``: cv2.TrackerCSRT, present only in OpenCV builds with the contrib modules."""
    _set_threads(threads)
    create = getattr(cv2, "TrackerCSRT_create", None) or getattr(getattr(cv2, "TrackerCSRT", None), "create", None)
    if create is None:
        raise TrackerError(f"cv2.TrackerCSRT is not in this OpenCV build ({cv2.__version__}, without the contrib "
                           "modules); it needs opencv-contrib-python(-headless)")
    return OpenCvTracker("opencv-csrt", create)
