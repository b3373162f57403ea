"""Drawing a lane result on the working frame (both methods draw the same way)."""

from __future__ import annotations

import math

import cv2
import numpy as np

from onboard.perception.lanes.topview import TopView
from onboard.perception.lanes.types import LaneFrame

LANE_AREA_RGB = (0, 200, 0)
LEFT_RGB, RIGHT_RGB, NEIGHBOUR_RGB = (255, 40, 40), (40, 120, 255), (255, 220, 0)


def draw_lane_frame(work_rgb: np.ndarray, frame: LaneFrame, topview: TopView, bottom_y: float) -> np.ndarray:
    """A copy of the 1280×720 working frame with the lane area (green, semi-transparent) between
    top-view y = 0 and ``bottom_y`` (px), the ego boundaries, the neighbours and the figures."""
    work = work_rgb.copy()
    if frame.left is not None and frame.right is not None:
        overlay = work.copy()
        left = topview.boundary_image_points(frame.left.coefficients, (0.0, bottom_y))
        right = topview.boundary_image_points(frame.right.coefficients, (0.0, bottom_y))
        polygon = np.vstack([left, right[::-1]])
        cv2.fillPoly(overlay, [np.round(polygon).astype(np.int32)], LANE_AREA_RGB)
        work = cv2.addWeighted(overlay, 0.35, work, 0.65, 0.0)
    for boundary, colour in ((frame.left, LEFT_RGB), (frame.right, RIGHT_RGB)):
        if boundary is not None and len(boundary.image_points) >= 2:
            cv2.polylines(work, [np.round(boundary.image_points).astype(np.int32)], False, colour, 6)
    for boundary in frame.neighbours:
        cv2.polylines(work, [np.round(boundary.image_points).astype(np.int32)], False, NEIGHBOUR_RGB, 3)
    lines = []
    if frame.radius_m is not None:
        lines.append("radius: straight" if math.isinf(frame.radius_m) else f"radius {frame.radius_m:,.0f} m")
    if frame.offset_m is not None:
        side = "right" if frame.offset_m > 0 else "left"
        lines.append(f"offset {abs(frame.offset_m):.2f} m {side} of centre")
    lines.append(f"confidence {frame.confidence:.2f}")
    for i, text in enumerate(lines):
        cv2.putText(work, text, (30, 50 + 45 * i), cv2.FONT_HERSHEY_SIMPLEX, 1.2, (255, 255, 255), 3, cv2.LINE_AA)
    return work
