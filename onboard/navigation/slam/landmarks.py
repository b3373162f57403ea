"""Point landmarks from a planar scan: line segments by split-and-merge, then corners and free
segment end points.

1. The valid returns closer than ``max_range``, in beam order, are cut into clusters wherever two
   neighbouring points are more than ``jump`` + ``jump_rel``·r apart or a beam between them gave
   no return.
2. Split: a cluster's chord (first to last point) is split at the point farthest from it while
   that distance exceeds ``split_tol`` (iterative end-point fit); pieces with at least
   ``min_points`` points and ``min_length`` metres become segments, each refitted by total least
   squares. Merge: neighbouring segments of a cluster whose directions differ by less than
   ``merge_deg`` and whose joint fit stays within ``split_tol`` are joined.
3. Corners: two consecutive segments of a cluster meeting at an angle between ``corner_min_deg``
   and 180° − ``corner_min_deg``; the landmark is the intersection of their lines, kept when it lies
   within ``corner_gap`` of both segments' facing end points.
4. End points (when ``use_endpoints``): a segment end that is not a corner, is not at the edge of
   the field of view, is seen at an incidence of at least ``min_incidence_deg``, and beyond which
   the scan jumps farther away (the surface ends there; a nearer neighbour would mean occlusion).

Each landmark is returned as (range m, bearing rad) in the sensor frame and its (x, y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from onboard.runtime.config import bounded

__all__ = ["LandmarkConfig", "Landmarks", "extract_landmarks", "fit_line", "split_and_merge"]


@dataclass(frozen=True)
class LandmarkConfig:
    max_range: float = bounded(12.0, gt=0.0, doc="returns farther than this (m) are not used for landmarks")
    jump: float = bounded(0.15, gt=0.0, doc="a gap above jump + jump_rel·r between neighbours cuts a cluster (m)")
    jump_rel: float = bounded(0.03, ge=0.0, doc="range-proportional part of the cut (fraction of the range)")
    split_tol: float = bounded(0.04, gt=0.0, doc="largest point-to-line distance inside a segment (m)")
    min_points: int = bounded(6, ge=3, doc="fewest points of a segment")
    min_length: float = bounded(0.4, gt=0.0, doc="shortest segment (m)")
    merge_deg: float = bounded(5.0, ge=0.0, le=45.0, doc="neighbouring segments closer than this in direction merge")
    corner_min_deg: float = bounded(50.0, ge=10.0, le=89.0, doc="corners between this and 180° minus it")
    corner_gap: float = bounded(0.25, gt=0.0, doc="a corner lies within this of both segments' ends (m)")
    use_endpoints: bool = True
    min_incidence_deg: float = bounded(30.0, ge=0.0, le=90.0, doc="an end point's beam meets its line at least this")
    edge_beams: int = bounded(3, ge=0, doc="end points this close (in beams) to the field of view's edge are dropped")


@dataclass(frozen=True)
class Landmarks:
    """Point landmarks of one scan: ``xy`` (k, 2) sensor frame (m), ``rb`` (k, 2) range (m) and
    bearing (rad), ``kind`` (k,) 0 corner, 1 end point."""

    xy: np.ndarray
    rb: np.ndarray
    kind: np.ndarray

    def __len__(self) -> int:
        return len(self.xy)


def fit_line(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Total-least-squares line through ``pts``: (centroid, unit direction)."""
    c = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - c, full_matrices=False)
    return c, vt[0]


def _point_line_dist(pts: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    n = math.hypot(d[0], d[1])
    if n < 1e-12:
        return np.hypot(pts[:, 0] - a[0], pts[:, 1] - a[1])
    return np.abs(d[0] * (pts[:, 1] - a[1]) - d[1] * (pts[:, 0] - a[0])) / n


def split_and_merge(pts: np.ndarray, cfg: LandmarkConfig) -> list[tuple[int, int]]:
    """Segments of one ordered cluster as (first, last) point indices, inclusive."""
    out: list[tuple[int, int]] = []
    stack = [(0, len(pts) - 1)]
    while stack:
        i, j = stack.pop()
        if j - i + 1 < cfg.min_points:
            continue
        d = _point_line_dist(pts[i:j + 1], pts[i], pts[j])
        k = int(np.argmax(d))
        if d[k] > cfg.split_tol and 0 < k < j - i:
            stack.append((i + k, j))
            stack.append((i, i + k))
            continue
        if math.hypot(*(pts[j] - pts[i])) >= cfg.min_length:
            out.append((i, j))
    out.sort()
    merged: list[tuple[int, int]] = []
    for seg in out:
        if merged and seg[0] - merged[-1][1] <= 1:
            a, b = merged[-1]
            _, da = fit_line(pts[a:b + 1])
            _, db = fit_line(pts[seg[0]:seg[1] + 1])
            ang = math.degrees(math.acos(min(1.0, abs(float(da @ db)))))
            if ang < cfg.merge_deg:
                c, dj = fit_line(pts[a:seg[1] + 1])
                resid = np.abs((pts[a:seg[1] + 1] - c) @ np.array([-dj[1], dj[0]]))
                if resid.max() <= cfg.split_tol:
                    merged[-1] = (a, seg[1])
                    continue
        merged.append(seg)
    return merged


def extract_landmarks(ranges: np.ndarray, angles: np.ndarray, valid: np.ndarray, cfg: LandmarkConfig) -> Landmarks:
    """Corner and end-point landmarks of one scan (see the module's description)."""
    use = valid & (ranges < cfg.max_range)
    idx = np.flatnonzero(use)
    empty = Landmarks(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=np.int64))
    if len(idx) < cfg.min_points:
        return empty
    r, a = ranges[idx], angles[idx]
    pts = np.column_stack((r * np.cos(a), r * np.sin(a)))
    gap = np.hypot(*np.diff(pts, axis=0).T)
    cut = (gap > cfg.jump + cfg.jump_rel * np.minimum(r[:-1], r[1:])) | (np.diff(idx) > 1)
    starts = np.concatenate(([0], np.flatnonzero(cut) + 1))
    ends = np.concatenate((starts[1:], [len(pts)]))
    n_beams = len(ranges)
    found: list[tuple[float, float, int]] = []
    cos_min = math.cos(math.radians(cfg.corner_min_deg))
    sin_inc = math.sin(math.radians(cfg.min_incidence_deg))
    for s, e in zip(starts, ends, strict=True):
        if e - s < cfg.min_points:
            continue
        cl = pts[s:e]
        segs = split_and_merge(cl, cfg)
        lines = [fit_line(cl[i:j + 1]) for i, j in segs]
        corner_end = [[False, False] for _ in segs]
        for q in range(len(segs) - 1):
            (c1, d1), (c2, d2) = lines[q], lines[q + 1]
            cross = d1[0] * d2[1] - d1[1] * d2[0]
            if abs(float(d1 @ d2)) > cos_min or abs(cross) < 1e-9:
                continue
            t = ((c2[0] - c1[0]) * d2[1] - (c2[1] - c1[1]) * d2[0]) / cross
            p = c1 + t * d1
            e1, e2 = cl[segs[q][1]], cl[segs[q + 1][0]]
            if math.hypot(*(p - e1)) <= cfg.corner_gap and math.hypot(*(p - e2)) <= cfg.corner_gap:
                found.append((float(p[0]), float(p[1]), 0))
                corner_end[q][1] = corner_end[q + 1][0] = True
        if not cfg.use_endpoints:
            continue
        for q, (i, j) in enumerate(segs):
            c, d = lines[q]
            for side, k in ((0, i), (1, j)):
                if corner_end[q][side]:
                    continue
                # only the cluster's own ends can be free ends (an inner split point is a bend)
                if (side == 0 and k != 0) or (side == 1 and k != len(cl) - 1):
                    continue
                beam = int(idx[s + k])
                if beam < cfg.edge_beams or beam >= n_beams - cfg.edge_beams:
                    continue
                nb = beam - 1 if side == 0 else beam + 1
                if valid[nb] and ranges[nb] < ranges[beam] + cfg.jump:
                    continue  # the neighbour is nearer (occluder) or on the same surface
                p = cl[k]
                rp = math.hypot(p[0], p[1])
                if abs(p[0] * d[1] - p[1] * d[0]) / max(rp, 1e-9) < sin_inc:
                    continue  # grazing incidence: the end point slides along the wall
                # project the end point onto the fitted line
                p = c + float((p - c) @ d) * d
                found.append((float(p[0]), float(p[1]), 1))
    if not found:
        return empty
    f = np.array(found)
    xy = f[:, :2]
    rb = np.column_stack((np.hypot(xy[:, 0], xy[:, 1]), np.arctan2(xy[:, 1], xy[:, 0])))
    return Landmarks(xy, rb, f[:, 2].astype(np.int64))
