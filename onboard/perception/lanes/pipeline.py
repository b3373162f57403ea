"""One frame through the lane pipeline: detect → smooth → departure warning.

``build_detector`` makes the configured method ("ransac" or "segnet") with its camera profile
(``topview.CAMERA_PROFILES``) and calibration; ``LanePipeline`` runs it frame by frame with the
temporal smoothing and the departure warning, timing every stage. The ``jetbridge lanes``
command and the ``lanes`` daemon share both, and ``frame_record`` (one JSON-able dict per frame).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from onboard.perception.lanes.departure import DepartureConfig, DepartureState, DepartureStatus, DepartureWarning
from onboard.perception.lanes.smoothing import LaneSmoother, SmoothedFrame, SmoothingConfig
from onboard.perception.lanes.topview import CAMERA_PROFILES
from onboard.perception.lanes.types import LaneBoundary, LaneDetector, LaneFrame
from onboard.runtime.config import bounded

METHODS = ("ransac", "segnet")
Method = Literal["ransac", "segnet"]
CalibrationChoice = Literal["auto", "none"] | Path


class LanesSetupError(Exception):
    """The pipeline cannot be built as configured (unknown method or camera, a missing calibration
    file or model); the message says which."""


@dataclass(frozen=True)
class LanesConfig:
    """The lane pipeline.

    method: "ransac" or "segnet". camera: a profile of ``topview.CAMERA_PROFILES`` (homography and
    metres per pixel). calibration: "auto" (the camera's shipped calibration where there is one,
    ``cameras/<camera>.json``), "none" (frames used as they are) or a calibration file.
    model: the manifest model of the segnet method (a precision variant, e.g. an int8 one, is its
    own name), run by ``engine`` ("onnxruntime" or "opencv") with ``threads`` threads on
    ``providers`` (best first; onnxruntime only). ``jetbridge bench --select`` writes the fastest
    of these that agrees with the fp32 model on this machine.
    """

    method: Method = "ransac"
    camera: str = "udacity"
    calibration: CalibrationChoice = "auto"
    model: str = "segnet_lanes"
    threads: int = bounded(2, ge=0, le=64, doc="inference threads inside one operator (0 = one per core)")
    providers: tuple[str, ...] = ("cpu",)
    engine: str = "onnxruntime"
    smoothing: SmoothingConfig = field(default_factory=SmoothingConfig)
    departure: DepartureConfig = field(default_factory=DepartureConfig)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r} (choose {' or '.join(METHODS)})")
        if self.camera not in CAMERA_PROFILES:
            raise ValueError(f"unknown camera {self.camera!r} (known: {', '.join(sorted(CAMERA_PROFILES))})")
        if not self.providers:
            raise ValueError("providers must name at least one execution provider")
        from onboard.runtime.models import ENGINES

        if self.engine not in ENGINES:
            raise ValueError(f"unknown engine {self.engine!r} (choose {' or '.join(ENGINES)})")


def resolve_calibration(config: LanesConfig) -> Any | None:
    """The CameraCalibration to undistort with, or None (LanesSetupError for a bad file)."""
    from onboard.perception.lanes import calibration as calib

    choice = config.calibration
    if choice == "none":
        return None
    if choice == "auto":
        path = calib.CAMERAS_DIR / f"{config.camera}.json"
        if not path.is_file():
            return None
    else:
        path = Path(choice)
        if not path.is_file():
            raise LanesSetupError(f"calibration file {path} not found")
    try:
        return calib.CameraCalibration.load(path)
    except (OSError, ValueError) as exc:
        raise LanesSetupError(f"cannot use calibration {path}: {exc}") from exc


def _build_ransac(config: LanesConfig, calibration: Any | None) -> LaneDetector:
    from onboard.perception.lanes import ransac_method

    return ransac_method.RansacLaneDetector(ransac_method.RansacLaneConfig(), CAMERA_PROFILES[config.camera],
                                            calibration)


def _build_segnet(config: LanesConfig, calibration: Any | None) -> LaneDetector:
    from onboard.perception.lanes import segnet_method
    from onboard.runtime.models import ModelError, SessionConfig, load_model

    try:
        model = load_model(config.model, SessionConfig(providers=config.providers, intra_op_threads=config.threads,
                                                       engine=config.engine))
        return segnet_method.SegnetLaneDetector(model, segnet_method.SegnetLaneConfig(),
                                                CAMERA_PROFILES[config.camera], calibration)
    except ModelError as exc:
        raise LanesSetupError(str(exc)) from exc


#: method name → factory(config, calibration). The one place a method name becomes a detector.
DETECTOR_FACTORIES: dict[str, Callable[[LanesConfig, Any | None], LaneDetector]] = {
    "ransac": _build_ransac,
    "segnet": _build_segnet,
}


def build_detector(config: LanesConfig) -> LaneDetector:
    """The configured method's detector; LanesSetupError when it cannot be made."""
    factory = DETECTOR_FACTORIES.get(config.method)
    if factory is None:
        raise LanesSetupError(f"unknown method {config.method!r} (choose {' or '.join(METHODS)})")
    calibration = resolve_calibration(config)
    try:
        return factory(config, calibration)
    except ImportError as exc:
        raise LanesSetupError(f"the {config.method} method is not available in this install: {exc}") from exc


@dataclass(frozen=True)
class LaneResult:
    """One frame: the detector's own frame (``raw``), the smoothed one (``frame``), the smoothing's
    verdict, the departure warning, and the stages' times (ms: the detector's own stages, then
    ``detect`` (the whole detector), ``smooth``, ``departure`` and ``total``)."""

    frame: LaneFrame
    raw: LaneFrame
    smoothing: SmoothedFrame
    departure: DepartureStatus
    timings_ms: dict[str, float]
    t_s: float


class LanePipeline:
    """detect → smooth → departure for successive frames of one source (``reset`` between sources)."""

    def __init__(self, detector: LaneDetector, smoothing: SmoothingConfig | None = None,
                 departure: DepartureConfig | None = None) -> None:
        self.detector = detector
        self.smoother = LaneSmoother(smoothing)
        self.warning = DepartureWarning(departure)

    @classmethod
    def from_config(cls, config: LanesConfig) -> LanePipeline:
        return cls(build_detector(config), config.smoothing, config.departure)

    @property
    def method(self) -> str:
        return str(getattr(self.detector, "name", type(self.detector).__name__))

    def reset(self) -> None:
        self.smoother.reset()
        self.warning.reset()

    def process(self, image_rgb: np.ndarray, t_s: float) -> LaneResult:
        """Run one RGB uint8 frame taken at ``t_s`` (s, monotonic: it drives the offset rate)."""
        if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
            raise ValueError(f"expected an H×W×3 uint8 RGB frame, got {image_rgb.dtype} {image_rgb.shape}")
        t0 = time.perf_counter()
        raw = self.detector.detect(image_rgb)
        t1 = time.perf_counter()
        smoothed = self.smoother.update(raw)
        t2 = time.perf_counter()
        status = self.warning.update(smoothed.frame.offset_m, t_s)
        t3 = time.perf_counter()
        timings = {stage: ms for stage, ms in raw.timings_ms.items() if stage != "total"}
        timings["detect"] = 1e3 * (t1 - t0)
        timings["smooth"] = 1e3 * (t2 - t1)
        timings["departure"] = 1e3 * (t3 - t2)
        timings["total"] = 1e3 * (t3 - t0)
        return LaneResult(smoothed.frame, raw, smoothed, status, timings, t_s)

    def draw(self, image_rgb: np.ndarray, result: LaneResult) -> np.ndarray:
        """The detector's overlay of the smoothed frame, with the departure warning."""
        return draw_departure(self.detector.draw(image_rgb, result.frame), result.departure)


_WARNING_COLOUR = (255, 40, 40)


def draw_departure(overlay_rgb: np.ndarray, status: DepartureStatus) -> np.ndarray:
    """Write the departure warning (if any) on an overlay, below the detector's own text (RGB, in
    place; returned)."""
    if status.state is not DepartureState.NONE:
        text = f"LANE DEPARTURE {status.state.value.upper()}"
        if status.ttlc_s is not None:
            text += f"  TTLC {status.ttlc_s:.1f} s"
        cv2.putText(overlay_rgb, text, (20, 200), cv2.FONT_HERSHEY_SIMPLEX, 1.3, _WARNING_COLOUR, 3, cv2.LINE_AA)
    return overlay_rgb


def _finite(x: float | None) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def boundary_record(boundary: LaneBoundary | None) -> dict[str, Any] | None:
    """A boundary as JSON: top-view polynomial (A, B, C of x = A·y² + B·y + C, top-view px), the
    image polynomial (a, b, c of x = a·y² + b·y + c fitted to its image points, working-frame px)
    over the image rows ``image_y_range`` (px), inliers and support."""
    if boundary is None:
        return None
    points = np.asarray(boundary.image_points, dtype=float)
    image_poly: list[float] | None = None
    y_range: list[float] | None = None
    if len(points) >= 3 and np.ptp(points[:, 1]) > 0:
        image_poly = [float(v) for v in np.polyfit(points[:, 1], points[:, 0], 2)]
        y_range = [float(points[:, 1].min()), float(points[:, 1].max())]
    return {"top_view": [float(v) for v in boundary.coefficients], "image": image_poly, "image_y_range": y_range,
            "inliers": int(boundary.inliers), "support": float(boundary.support)}


def frame_record(result: LaneResult) -> dict[str, Any]:
    """One frame's lane geometry, warning and timings as a JSON-able dict (non-finite → None;
    ``radius_m`` None for a straight lane)."""
    frame = result.frame
    return {
        "found": frame.found,
        "left": boundary_record(frame.left),
        "right": boundary_record(frame.right),
        "neighbours": [boundary_record(b) for b in frame.neighbours],
        "radius_m": _finite(frame.radius_m),
        "offset_m": _finite(frame.offset_m),
        "confidence": float(frame.confidence),
        "smoothing": result.smoothing.state,
        "departure": result.departure.state.value,
        "offset_rate_mps": _finite(result.departure.rate_mps),
        "ttlc_s": _finite(result.departure.ttlc_s),
        "timings_ms": {k: round(float(v), 3) for k, v in result.timings_ms.items()},
    }
