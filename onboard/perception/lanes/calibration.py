"""Camera calibration from chessboard images (OpenCV) and undistortion of frames.

The calibration is the pinhole matrix and the radial/tangential distortion coefficients of
OpenCV's model (k1, k2, p1, p2, k3) for one image size. ``undistort`` remaps a frame with maps
precomputed once per calibration and size (initUndistortRectifyMap), which is several times
faster than ``cv2.undistort`` on every frame.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

CAMERAS_DIR = Path(__file__).with_name("cameras")


@dataclass(frozen=True)
class CameraCalibration:
    """Intrinsics of one camera.

    matrix: 3×3 camera matrix (px). distortion: OpenCV coefficients (k1, k2, p1, p2, k3).
    image_size: (width, height) px the calibration is valid for.
    rms_error_px: RMS reprojection error of the calibration (px).
    boards_used / boards_skipped: image names that did / did not give a chessboard, with the reason.
    """

    matrix: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
    distortion: tuple[float, ...]
    image_size: tuple[int, int]
    rms_error_px: float
    boards_used: tuple[str, ...] = ()
    boards_skipped: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        k = np.asarray(self.matrix, dtype=float)
        if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
            raise ValueError(f"CameraCalibration: invalid camera matrix {self.matrix}")
        if len(self.distortion) not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(self.distortion)):
            raise ValueError(f"CameraCalibration: invalid distortion coefficients {self.distortion}")
        if self.image_size[0] <= 0 or self.image_size[1] <= 0:
            raise ValueError(f"CameraCalibration: invalid image size {self.image_size}")

    @property
    def camera_matrix(self) -> np.ndarray:
        return np.asarray(self.matrix, dtype=np.float64)

    @property
    def distortion_coefficients(self) -> np.ndarray:
        return np.asarray(self.distortion, dtype=np.float64)

    def to_dict(self) -> dict:
        return {
            "matrix": [list(row) for row in self.matrix],
            "distortion": list(self.distortion),
            "image_size": list(self.image_size),
            "rms_error_px": self.rms_error_px,
            "boards_used": list(self.boards_used),
            "boards_skipped": list(self.boards_skipped),
        }

    @classmethod
    def from_dict(cls, data: dict) -> CameraCalibration:
        try:
            matrix = tuple(tuple(float(v) for v in row) for row in data["matrix"])
            return cls(
                matrix=matrix,  # type: ignore[arg-type]
                distortion=tuple(float(v) for v in data["distortion"]),
                image_size=(int(data["image_size"][0]), int(data["image_size"][1])),
                rms_error_px=float(data["rms_error_px"]),
                boards_used=tuple(str(v) for v in data.get("boards_used", ())),
                boards_skipped=tuple(str(v) for v in data.get("boards_skipped", ())),
            )
        except (KeyError, TypeError, IndexError, AttributeError, OverflowError) as exc:
            raise ValueError(f"camera calibration: missing or malformed field ({exc!r})") from exc

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> CameraCalibration:
        try:
            data = json.loads(Path(path).read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from exc
        try:
            return cls.from_dict(data)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from exc


def load_camera(name: str) -> CameraCalibration:
    """The shipped calibration ``cameras/<name>.json`` (e.g. "udacity")."""
    path = CAMERAS_DIR / f"{name}.json"
    if not path.is_file():
        known = sorted(p.stem for p in CAMERAS_DIR.glob("*.json"))
        raise ValueError(f"no shipped calibration for camera {name!r}; known: {known}")
    return CameraCalibration.load(path)


def calibrate_from_chessboards(
    paths: Iterable[str | Path],
    pattern: tuple[int, int] = (9, 6),
    image_size: tuple[int, int] | None = None,
) -> CameraCalibration:
    """Calibrate from chessboard photos with ``pattern`` inner corners (columns, rows).

    image_size: (width, height) to calibrate for; default the size most images have. An image of
    another size is resized to it when its aspect ratio matches within 1 % (the result says so in
    ``boards_used``), otherwise skipped. Images without a detectable board are skipped and
    listed in ``boards_skipped`` with the reason. Raises ValueError with fewer than 3 boards.
    """
    images: list[tuple[str, np.ndarray]] = []
    skipped: list[str] = []
    for p in paths:
        gray = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            skipped.append(f"{Path(p).name}: unreadable")
            continue
        images.append((Path(p).name, gray))
    if not images:
        raise ValueError("calibrate_from_chessboards: no readable images")
    if image_size is None:
        sizes = [(g.shape[1], g.shape[0]) for _, g in images]
        image_size = max(set(sizes), key=sizes.count)
    width, height = image_size

    board = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    board[:, :2] = np.mgrid[0 : pattern[0], 0 : pattern[1]].T.reshape(-1, 2)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
    object_points: list[np.ndarray] = []
    image_points: list[np.ndarray] = []
    used: list[str] = []
    for name, gray in images:
        note = ""
        if (gray.shape[1], gray.shape[0]) != (width, height):
            if abs(gray.shape[1] / gray.shape[0] - width / height) > 0.01 * width / height:
                skipped.append(f"{name}: size {gray.shape[1]}×{gray.shape[0]} differs in aspect ratio")
                continue
            note = f" (resized from {gray.shape[1]}×{gray.shape[0]})"
            gray = cv2.resize(gray, (width, height), interpolation=cv2.INTER_AREA)
        found, corners = cv2.findChessboardCorners(gray, pattern)
        if not found:
            skipped.append(f"{name}: no {pattern[0]}×{pattern[1]} chessboard found")
            continue
        corners = cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), criteria)
        object_points.append(board)
        image_points.append(corners)
        used.append(name + note)
    if len(used) < 3:
        raise ValueError(f"calibrate_from_chessboards: only {len(used)} boards found; skipped: {skipped}")
    rms, matrix, dist, _, _ = cv2.calibrateCamera(object_points, image_points, (width, height), None, None)
    return CameraCalibration(
        matrix=tuple(tuple(float(v) for v in row) for row in matrix),  # type: ignore[arg-type]
        distortion=tuple(float(v) for v in np.ravel(dist)),
        image_size=(int(width), int(height)),
        rms_error_px=float(rms),
        boards_used=tuple(used),
        boards_skipped=tuple(skipped),
    )


class Undistorter:
    """Undistorts frames of one size with maps computed once."""

    def __init__(self, calibration: CameraCalibration, image_size: tuple[int, int] | None = None) -> None:
        size = image_size or calibration.image_size
        matrix = calibration.camera_matrix.copy()
        if size != calibration.image_size:
            # intrinsics scale with the image
            sx, sy = size[0] / calibration.image_size[0], size[1] / calibration.image_size[1]
            matrix[0] *= sx
            matrix[1] *= sy
        self.image_size = size
        self.map_x, self.map_y = cv2.initUndistortRectifyMap(
            matrix, calibration.distortion_coefficients, None, matrix, size, cv2.CV_16SC2
        )

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if (image.shape[1], image.shape[0]) != self.image_size:
            raise ValueError(f"undistort: image is {image.shape[1]}×{image.shape[0]}, maps are for {self.image_size}")
        return cv2.remap(image, self.map_x, self.map_y, cv2.INTER_LINEAR)


_UNDISTORTERS: dict[tuple[int, tuple[int, int]], tuple[CameraCalibration, Undistorter]] = {}


def undistort(image: np.ndarray, calibration: CameraCalibration) -> np.ndarray:
    """Undistorted copy of ``image``; the remap tables are cached per calibration and image size."""
    if image.ndim not in (2, 3) or image.size == 0:
        raise ValueError(f"undistort: expected an H×W or H×W×C image, got shape {image.shape}")
    size = (image.shape[1], image.shape[0])
    key = (id(calibration), size)
    cached = _UNDISTORTERS.get(key)
    if cached is None or cached[0] is not calibration:
        if len(_UNDISTORTERS) > 16:
            _UNDISTORTERS.clear()
        cached = (calibration, Undistorter(calibration, size))
        _UNDISTORTERS[key] = cached
    return cached[1](image)


def main(argv: list[str] | None = None) -> int:
    """Calibrate from a folder of chessboards and write the JSON: ``python -m ...calibration DIR OUT``."""
    import argparse

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("folder", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--pattern", type=int, nargs=2, default=(9, 6))
    args = parser.parse_args(argv)
    paths = sorted(args.folder.glob("*.jpg")) + sorted(args.folder.glob("*.png"))
    cal = calibrate_from_chessboards(paths, tuple(args.pattern))
    cal.save(args.out)
    print(f"RMS reprojection error {cal.rms_error_px:.3f} px from {len(cal.boards_used)} boards")
    for line in cal.boards_skipped:
        print(f"skipped {line}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
