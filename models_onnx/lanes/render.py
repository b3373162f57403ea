"""Procedural road renderer: a camera looking down a road, with an exact lane-marking mask.

    python -m models_onnx.lanes.render --out runs/lanes/examples -n 8

Geometry. A pinhole camera (focal length ``f`` px on a 1280×720 reference frame, principal
point at the centre, height ``H`` m above a flat ground plane, pitched so that the horizon
lies on a chosen row, small roll) looks along the road. The ego lane's centre line, in the
camera's ground coordinates (X right, Z forward, metres), is the clothoid-like cubic
``x_c(Z) = x0 + tan(ψ)·Z + κ·Z²/2 + κ'·Z³/6`` (lateral offset, heading, curvature and its
rate); lane boundaries, road edges and rails are parallel to it at fixed lateral offsets.

Every pixel below the horizon is cast onto the ground (inverse projection), giving its road
coordinates (lateral ``r`` from the centre line, along-road ``s``); a marking covers a pixel
when ``|r − r_m| < w_m/2`` and, for a dashed line, ``s`` falls in a dash. The mask comes from
the same test, so it is exact at the render resolution; images are rendered at
``supersample``× the output size and area-downsampled, and a mask pixel is a marking when at
least half of its sub-pixels are visible marking. Whatever is drawn over the ground (cars,
barriers, the bonnet) removes the marking from the mask where it occludes it; lighting,
shadows, glare, noise and blur change the image only.

The appearance is randomised per scene from one seed: asphalt or concrete colour and texture,
tyre-wear bands, tar seams, 2–4 lanes, solid/dashed/double/dotted markings in white or yellow
of varying width and wear, shoulders, barriers and guard rails, a tree line, other cars,
shadows, sun glare with washed-out contrast, night with a headlight cone, haze, sensor noise,
blur and JPEG artefacts.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

REFERENCE_WIDTH = 1280
REFERENCE_HEIGHT = 720
#: The farthest ground distance drawn (m); beyond it the ground is haze.
MAX_DISTANCE_M = 300.0
WHITE = (0.92, 0.92, 0.90)
YELLOW = (0.88, 0.70, 0.12)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera over a flat ground, on the 1280×720 reference frame.

    focal_px: focal length (px at 1280 wide). height_m: camera height above the ground.
    horizon_row: image row of the horizon at the image centre (px at 720 high; smaller = pitched down).
    roll_rad: rotation of the image about the principal point (positive = clockwise).
    """

    focal_px: float = 1150.0
    height_m: float = 1.5
    horizon_row: float = 400.0
    roll_rad: float = 0.0

    @property
    def pitch_rad(self) -> float:
        """Downward pitch of the optical axis (rad)."""
        return math.atan((REFERENCE_HEIGHT / 2 - self.horizon_row) / self.focal_px)

    def project(self, x: np.ndarray, y_down: np.ndarray, z: np.ndarray, scale: float) -> np.ndarray:
        """Camera-centred world points (X right, Y down, Z forward, m) → N×2 pixels at ``scale``× reference."""
        pitch = self.pitch_rad
        yc = y_down * math.cos(pitch) - z * math.sin(pitch)
        zc = np.maximum(y_down * math.sin(pitch) + z * math.cos(pitch), 1e-3)
        u = self.focal_px * x / zc
        v = self.focal_px * yc / zc
        c, s = math.cos(self.roll_rad), math.sin(self.roll_rad)
        cx, cy = REFERENCE_WIDTH / 2, REFERENCE_HEIGHT / 2
        return np.stack([(cx + c * u - s * v) * scale, (cy + s * u + c * v) * scale], axis=-1)

    def ground_rays(self, height: int, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per pixel of an H×W image: ground X, Z (m) where the ray meets the ground, and a hit mask."""
        scale = width / REFERENCE_WIDTH
        cols = (np.arange(width, dtype=np.float32) + 0.5) / scale - REFERENCE_WIDTH / 2
        rows = (np.arange(height, dtype=np.float32) + 0.5) / scale - REFERENCE_HEIGHT / 2
        u, v = np.meshgrid(cols, rows)
        c, s = math.cos(self.roll_rad), math.sin(self.roll_rad)
        u, v = c * u + s * v, -s * u + c * v  # undo the roll
        xn = u / self.focal_px
        yn = v / self.focal_px
        pitch = self.pitch_rad
        dir_y = yn * math.cos(pitch) + math.sin(pitch)
        dir_z = -yn * math.sin(pitch) + math.cos(pitch)
        hit = dir_y > 1e-6
        t = np.where(hit, self.height_m / np.maximum(dir_y, 1e-6), 0.0).astype(np.float32)
        z = t * dir_z
        hit &= (z > 0.1) & (z < MAX_DISTANCE_M)
        return (t * xn).astype(np.float32), z.astype(np.float32), hit


@dataclass(frozen=True)
class Marking:
    """One painted line, parallel to the road.

    offset_m: lateral position of its centre from the ego-lane centre line (m, right positive).
    width_m: painted width. colour: RGB 0..1. pattern: "solid", "dashed" or "dots"
    (raised pavement markers). dash_m, gap_m, phase_m: dash length, gap and phase along the road.
    """

    offset_m: float
    width_m: float = 0.15
    colour: tuple[float, float, float] = WHITE
    pattern: str = "solid"
    dash_m: float = 3.0
    gap_m: float = 9.0
    phase_m: float = 0.0


@dataclass(frozen=True)
class Car:
    """A box-shaped vehicle ahead: lateral offset of its centre from the centre line, distance, size (m)."""

    offset_m: float
    distance_m: float
    width_m: float
    height_m: float
    length_m: float
    colour: tuple[float, float, float]


@dataclass(frozen=True)
class RoadScene:
    """Everything one render needs; ``random_scene`` draws one from a seed."""

    camera: Camera = field(default_factory=Camera)
    lateral_m: float = 0.0
    heading_rad: float = 0.0
    curvature: float = 0.0
    curvature_rate: float = 0.0
    markings: tuple[Marking, ...] = ()
    road_left_m: float = -5.5
    road_right_m: float = 5.5
    lane_centres_m: tuple[float, ...] = (0.0,)
    surface: tuple[float, float, float] = (0.30, 0.30, 0.31)
    shoulder: tuple[float, float, float] = (0.45, 0.42, 0.30)
    sky_top: tuple[float, float, float] = (0.35, 0.55, 0.85)
    sky_bottom: tuple[float, float, float] = (0.70, 0.80, 0.92)
    barrier_left: str = "none"
    barrier_right: str = "none"
    cars: tuple[Car, ...] = ()
    lighting: str = "day"
    texture_seed: int = 0

    def centre_x(self, z: np.ndarray) -> np.ndarray:
        """The ego-lane centre line's X (m) at forward distance Z (m)."""
        return (self.lateral_m + math.tan(self.heading_rad) * z + self.curvature * z * z / 2
                + self.curvature_rate * z ** 3 / 6)


def _marking_paint(scene: RoadScene, r: np.ndarray, s: np.ndarray, on_road: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Boolean paint mask and per-pixel marking colour (H×W×3) on the road pixels."""
    painted = np.zeros(r.shape, dtype=bool)
    colour = np.zeros((*r.shape, 3), dtype=np.float32)
    index = np.flatnonzero(on_road)
    r_road, s_road = r.ravel()[index], s.ravel()[index]
    for marking in scene.markings:
        lateral = np.abs(r_road - marking.offset_m)
        near = np.flatnonzero(lateral < marking.width_m / 2)
        if not len(near):
            continue
        along = s_road[near]
        if marking.pattern == "dots":
            # Round markers of diameter width_m every dash_m + gap_m metres.
            centred = np.mod(along + marking.phase_m, marking.dash_m + marking.gap_m) - marking.width_m / 2
            near = near[lateral[near] ** 2 + centred ** 2 < (marking.width_m / 2) ** 2]
        elif marking.pattern == "dashed":
            near = near[np.mod(along + marking.phase_m, marking.dash_m + marking.gap_m) < marking.dash_m]
        flat = index[near]
        painted.ravel()[flat] = True
        colour.reshape(-1, 3)[flat] = marking.colour
    return painted, colour


def _noise_texture(rng: np.random.Generator, rows: int, cols: int, blur: float) -> np.ndarray:
    texture = rng.standard_normal((rows, cols)).astype(np.float32)
    if blur > 0:
        texture = cv2.GaussianBlur(texture, (0, 0), blur)
        texture /= max(float(texture.std()), 1e-6)
    return texture


def _ground_lookup(texture: np.ndarray, r: np.ndarray, s: np.ndarray, cell_m: float, r_min: float) -> np.ndarray:
    map_x = ((r - r_min) / cell_m).astype(np.float32)
    map_y = (s / cell_m).astype(np.float32)
    return cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)


def _draw_ground(scene: RoadScene, x: np.ndarray, z: np.ndarray, hit: np.ndarray,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ground image (float RGB), the visible paint mask and the lateral coordinate r."""
    r = x - scene.centre_x(z)
    s = z  # along-road distance; the small-angle approximation of the arc length
    on_road = hit & (r > scene.road_left_m) & (r < scene.road_right_m)
    coarse = _noise_texture(rng, 64, 256, 2.0)
    fine = _noise_texture(rng, 256, 256, 0.7)
    tex = (0.06 * _ground_lookup(coarse, r, s, 1.5, -60.0) + 0.035 * _ground_lookup(fine, r, s, 0.12, -60.0))
    surface = np.asarray(scene.surface, dtype=np.float32)
    shoulder = np.asarray(scene.shoulder, dtype=np.float32)
    # Tyre-wear bands (darker or lighter) across the road: a gain that depends on r alone.
    table_r = np.arange(-60.0, 60.0, 0.02, dtype=np.float32)
    table_gain = np.ones_like(table_r)
    wear = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.0, 0.12))
    for centre in scene.lane_centres_m:
        for side in (-0.85, 0.85):
            table_gain += wear * np.exp(-((table_r - centre - side) / 0.35) ** 2)
    gain = np.where(on_road, np.interp(r, table_r, table_gain).astype(np.float32) * (1.0 + tex),
                    1.0 + 2.5 * tex).astype(np.float32)
    image = np.where(on_road[..., None], surface, shoulder) * gain[..., None]
    for _ in range(int(rng.integers(0, 4))):
        seam_r = rng.uniform(scene.road_left_m, scene.road_right_m)
        seam_w = rng.uniform(0.03, 0.15)
        seam = on_road & (np.abs(r - seam_r - 0.3 * np.sin(s / rng.uniform(8, 40))) < seam_w)
        image[seam] *= rng.uniform(0.4, 0.8)
    painted, paint_colour = _marking_paint(scene, r, s, on_road)
    wear = np.clip(0.82 + 0.18 * _ground_lookup(coarse, r * 3.0, s * 2.0, 1.5, -180.0), 0.55, 1.0)
    alpha = np.where(painted, wear, 0.0)[..., None]
    image = image * (1 - alpha) + paint_colour * alpha
    return image.astype(np.float32), painted, r


def _draw_background(scene: RoadScene, image: np.ndarray, hit: np.ndarray, rng: np.random.Generator,
                     scale: float) -> None:
    """Sky gradient and a tree line / hills above the horizon, in place."""
    h, w = hit.shape
    rows = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None, None]
    top, bottom = np.asarray(scene.sky_top, np.float32), np.asarray(scene.sky_bottom, np.float32)
    horizon = scene.camera.horizon_row * scale
    t = np.clip(rows * h / max(horizon, 1.0), 0, 1)
    sky = top * (1 - t) + bottom * t
    image[~hit] = np.broadcast_to(sky, image.shape)[~hit]
    # Tree line: a random profile above the horizon, filled with foliage/hill colours.
    profile_points = int(rng.integers(6, 30))
    heights = np.abs(np.cumsum(rng.normal(0, 1, profile_points)))
    heights = heights / max(heights.max(), 1e-6) * rng.uniform(10, 110) * scale
    xs = np.linspace(0, w, profile_points)
    heights = np.interp(np.arange(w), xs, heights)
    heights += np.abs(rng.normal(0, 1, w)).cumsum() % (rng.uniform(2, 12) * scale) * rng.integers(0, 2)
    cols = np.arange(w)
    roll_shift = (cols - w / 2) * math.tan(scene.camera.roll_rad)
    line_top = horizon + roll_shift - heights
    yy = np.arange(h)[:, None]
    foliage = (yy > line_top[None, :]) & ~hit
    tone = np.asarray(rng.choice([(0.18, 0.25, 0.12), (0.45, 0.40, 0.28), (0.30, 0.33, 0.30), (0.55, 0.50, 0.35)]),
                      np.float32) * rng.uniform(0.6, 1.2)
    mottle = cv2.resize(rng.uniform(0.7, 1.3, (max(2, h // 8), max(2, w // 8))).astype(np.float32), (w, h))
    image[foliage] = (tone[None, :] * mottle[foliage][:, None])


def _quad_strip(camera: Camera, scene: RoadScene, offset_m: float, bottom_m: float, top_m: float,
                z_values: np.ndarray, scale: float) -> list[np.ndarray]:
    """Image quads of a vertical strip parallel to the road (lateral offset, heights above ground)."""
    x = scene.centre_x(z_values) + offset_m
    low = camera.project(x, np.full_like(z_values, camera.height_m - bottom_m), z_values, scale)
    high = camera.project(x, np.full_like(z_values, camera.height_m - top_m), z_values, scale)
    return [np.array([low[i], low[i + 1], high[i + 1], high[i]]) for i in range(len(z_values) - 1)]


def _draw_barriers(scene: RoadScene, image: np.ndarray, occluded: np.ndarray, rng: np.random.Generator,
                   scale: float) -> None:
    z_values = np.geomspace(1.0, 250.0, 90)
    for kind, offset in ((scene.barrier_left, scene.road_left_m - 0.6), (scene.barrier_right, scene.road_right_m
                                                                           + 0.6)):
        if kind == "none":
            continue
        if kind == "concrete":
            parts = [(0.0, 0.85, np.asarray((0.62, 0.62, 0.60)) * rng.uniform(0.6, 1.2))]
        else:
            parts = [(0.45, 0.75, np.asarray((0.70, 0.72, 0.74)) * rng.uniform(0.6, 1.1))]
        for bottom, top, colour in parts:
            canvas = np.zeros(occluded.shape, np.uint8)
            quads = _quad_strip(scene.camera, scene, offset, bottom, top, z_values, scale)
            cv2.fillPoly(canvas, [np.round(q).astype(np.int32) for q in reversed(quads)], 1)
            region = canvas.astype(bool)
            shade = np.linspace(0.8, 1.1, image.shape[0], dtype=np.float32)[:, None].repeat(image.shape[1], 1)
            image[region] = np.clip(colour[None, :] * shade[region][:, None], 0, 1)
            occluded |= region
        if kind == "rail":
            posts = np.zeros(occluded.shape, np.uint8)
            for z in np.arange(2.0, 120.0, 4.0):
                x = float(scene.centre_x(np.array(z)) + offset)
                p = scene.camera.project(np.array([x, x]), np.array([scene.camera.height_m, scene.camera.height_m
                                                                     - 0.75]), np.array([z, z]), scale)
                thickness = max(1, round(0.12 * scene.camera.focal_px * scale / z))
                ends = [tuple(int(v) for v in np.clip(np.round(q), -10000, 10000)) for q in p]
                cv2.line(image, ends[0], ends[1], (0.35, 0.35, 0.36), thickness)
                cv2.line(posts, ends[0], ends[1], 1, thickness)
            occluded |= posts.astype(bool)


def _fill(image: np.ndarray, occluded_u8: np.ndarray | None, polygon: np.ndarray, colour: object) -> None:
    points = [np.round(polygon).astype(np.int32)]
    cv2.fillPoly(image, points, colour)
    if occluded_u8 is not None:
        cv2.fillPoly(occluded_u8, points, 1)


def _draw_cars(scene: RoadScene, image: np.ndarray, occluded: np.ndarray, rng: np.random.Generator,
               scale: float, night: bool) -> None:
    camera = scene.camera
    covered = np.zeros(occluded.shape, np.uint8)
    for car in sorted(scene.cars, key=lambda c: -c.distance_m):
        z0, z1 = car.distance_m, car.distance_m + car.length_m
        xc = float(scene.centre_x(np.array(z0))) + car.offset_m
        half = car.width_m / 2
        ground = camera.height_m
        roof = camera.height_m - car.height_m
        # Shadow on the ground under the car.
        footprint = camera.project(np.array([xc - half - 0.2, xc + half + 0.2, xc + half + 0.2, xc - half - 0.2]),
                                   np.full(4, ground), np.array([z0 - 0.3, z0 - 0.3, z1, z1]), scale)
        box = cv2.boundingRect(np.round(footprint).astype(np.int32))
        x0, y0 = max(box[0], 0), max(box[1], 0)
        x1, y1 = min(box[0] + box[2], image.shape[1]), min(box[1] + box[3], image.shape[0])
        if x1 > x0 and y1 > y0:
            shadow = np.zeros((y1 - y0, x1 - x0), np.uint8)
            cv2.fillPoly(shadow, [np.round(footprint - (x0, y0)).astype(np.int32)], 1)
            image[y0:y1, x0:x1][shadow.astype(bool)] *= 0.35
        # Side face visible from the camera (the side nearer the camera's axis), rear face, wheels.
        side_x = xc - half if xc > 0 else xc + half
        body = np.asarray(car.colour, np.float64)
        _fill(image, covered, camera.project(np.array([side_x] * 4), np.array([ground - 0.25, ground - 0.25, roof,
                                                                              roof]), np.array([z0, z1, z1, z0]),
                                             scale), tuple(body * 0.75))
        _fill(image, covered, camera.project(np.array([xc - half, xc + half, xc + half, xc - half]),
                                             np.array([ground - 0.25, ground - 0.25, roof, roof]), np.full(4, z0),
                                             scale), tuple(body))
        _fill(image, covered, camera.project(np.array([xc - half, xc + half, xc + half, xc - half]),
                                             np.array([ground, ground, ground - 0.3, ground - 0.3]),
                                             np.full(4, z0 + 0.05), scale), (0.05, 0.05, 0.05))
        window = camera.project(np.array([xc - half * 0.8, xc + half * 0.8, xc + half * 0.7, xc - half * 0.7]),
                                np.array([roof + 0.55, roof + 0.55, roof + 0.1, roof + 0.1]), np.full(4, z0), scale)
        _fill(image, None, window, tuple(np.asarray((0.08, 0.09, 0.11)) * rng.uniform(0.7, 2.0)))
        for lx in (xc - half * 0.8, xc + half * 0.8):
            p = camera.project(np.array([lx]), np.array([roof + 0.75]), np.array([z0]), scale)[0]
            radius = max(1, round(0.12 * camera.focal_px * scale / z0))
            colour = (1.0, 0.25, 0.2) if night else (0.7, 0.1, 0.08)
            cv2.circle(image, tuple(np.round(p).astype(int)), radius * (3 if night else 1), colour, -1)
    occluded |= covered.astype(bool)


def _apply_lighting(scene: RoadScene, image: np.ndarray, x: np.ndarray, z: np.ndarray, hit: np.ndarray,
                    painted: np.ndarray, rng: np.random.Generator, scale: float) -> np.ndarray:
    h, w = hit.shape
    # Shadows: soft dark polygons over the ground (trees, bridges, poles).
    for _ in range(int(rng.integers(0, 5)) if rng.random() < 0.6 else 0):
        canvas = np.zeros((h, w), np.float32)
        if rng.random() < 0.3:  # a band across the road (bridge, building)
            y0 = rng.uniform(scene.camera.horizon_row * scale, h)
            thickness = rng.uniform(0.03, 0.3) * h
            pts = np.array([[0, y0], [w, y0 + rng.normal(0, 0.05) * h], [w, y0 + thickness], [0, y0 + thickness]])
        else:
            centre = np.array([rng.uniform(0, w), rng.uniform(scene.camera.horizon_row * scale, h)])
            pts = centre + rng.normal(0, rng.uniform(0.03, 0.25), (int(rng.integers(5, 12)), 2)) * [w, h]
            pts = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2)
        cv2.fillPoly(canvas, [np.round(pts).astype(np.int32)], 1.0)
        canvas = cv2.GaussianBlur(canvas, (0, 0), rng.uniform(0.5, 6.0) * scale * 2)
        image *= (1.0 - rng.uniform(0.3, 0.7) * canvas * hit)[..., None]
    haze_distance = rng.uniform(150.0, 700.0)
    haze = np.where(hit, 1.0 - np.exp(-z / haze_distance), 0.0)[..., None]
    haze_colour = np.asarray(scene.sky_bottom, np.float32)
    if scene.lighting == "night":
        gain = rng.uniform(0.06, 0.2)
        cone = np.exp(-(x / (0.45 * np.maximum(z, 0.5) + 1.0)) ** 2) * np.exp(-z / rng.uniform(20, 45))
        cone = np.where(hit, cone, 0.0)
        light = gain + rng.uniform(0.6, 1.2) * cone * (1.0 + 0.8 * painted)
        image = image * light[..., None]
        haze_colour = haze_colour * 0.1
        # Street or oncoming lights: a few bright blobs.
        for _ in range(int(rng.integers(0, 5))):
            centre = (int(rng.uniform(0, w)), int(rng.uniform(0, scene.camera.horizon_row * scale + 20 * scale)))
            blob = np.zeros((h, w), np.float32)
            cv2.circle(blob, centre, max(1, int(rng.uniform(1, 6) * scale * 2)), 1.0, -1)
            blob = cv2.GaussianBlur(blob, (0, 0), rng.uniform(2, 10) * scale * 2)
            image += blob[..., None] * np.asarray((1.0, 0.9, 0.7), np.float32) * rng.uniform(0.5, 2.0)
    image = image * (1 - haze * 0.8) + haze_colour * haze * 0.8
    if scene.lighting == "glare":
        sun = (rng.uniform(0.1, 0.9) * w, rng.uniform(-0.1, 0.6) * scene.camera.horizon_row * scale)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        radius = rng.uniform(0.15, 0.6) * w
        blob = np.exp(-((xx - sun[0]) ** 2 + (yy - sun[1]) ** 2) / (2 * radius ** 2))
        wash = rng.uniform(0.15, 0.6)
        image = image * (1 - wash * blob[..., None]) + wash * blob[..., None]
        contrast = rng.uniform(0.5, 0.85)
        image = (image - image.mean()) * contrast + image.mean() + rng.uniform(0.0, 0.15)
        for k in range(int(rng.integers(0, 4))):  # lens flare disks along the line through the centre
            t = rng.uniform(0.3, 1.6)
            centre = (int(sun[0] + t * (w / 2 - sun[0])), int(sun[1] + t * (h / 2 - sun[1])))
            disk = np.zeros((h, w), np.float32)
            cv2.circle(disk, centre, int(rng.uniform(0.02, 0.08) * w), 1.0, -1)
            image += cv2.GaussianBlur(disk, (0, 0), 2 + k)[..., None] * rng.uniform(0.05, 0.2)
    else:
        image = image * rng.uniform(0.75, 1.25) + rng.uniform(-0.05, 0.05)
    return image


def _draw_bonnet(image: np.ndarray, occluded: np.ndarray, rng: np.random.Generator, scale: float) -> None:
    """The car's own bonnet: a dark curved band at the bottom."""
    h, w = occluded.shape
    depth = rng.uniform(15, 60) * scale
    bulge = rng.uniform(5, 30) * scale
    cols = np.arange(w)
    top = h - depth + bulge * ((cols - w / 2) / (w / 2)) ** 2
    region = np.arange(h)[:, None] >= top[None, :]
    colour = np.asarray(rng.uniform(0.05, 0.5, 3), np.float32)
    image[region] = colour * np.linspace(0.7, 1.0, h, dtype=np.float32)[:, None].repeat(w, 1)[region][:, None]
    occluded |= region


def random_scene(rng: np.random.Generator) -> RoadScene:
    """A random road, camera and conditions spanning highway dash-cam views (both common horizons)."""
    camera = Camera(focal_px=rng.uniform(900.0, 1500.0), height_m=rng.uniform(1.1, 1.9),
                    horizon_row=rng.uniform(230.0, 450.0), roll_rad=math.radians(rng.normal(0.0, 1.0)))
    lane_width = rng.uniform(3.0, 3.9)
    lanes = int(rng.integers(2, 5))
    ego = int(rng.integers(0, lanes))
    # Boundary k (0..lanes) at lateral offset (k - ego - 0.5) * lane_width from the ego centre.
    offsets = [(k - ego - 0.5) * lane_width for k in range(lanes + 1)]
    markings: list[Marking] = []
    width = rng.uniform(0.10, 0.25)
    dash, gap = (3.0, 9.0) if rng.random() < 0.6 else (rng.uniform(1.5, 6.0), rng.uniform(3.0, 12.0))
    interior_dots = rng.random() < 0.15
    left_yellow = rng.random() < 0.45
    for k, offset in enumerate(offsets):
        edge = k in (0, lanes)
        w_here = width * rng.uniform(0.85, 1.2)
        if edge and rng.random() < 0.1:
            continue  # an unmarked edge
        if edge:
            colour = YELLOW if (k == 0 and left_yellow) else WHITE
            if k == 0 and left_yellow and rng.random() < 0.25:  # double yellow
                markings.append(Marking(offset - w_here * 1.2, w_here, colour, "solid"))
                markings.append(Marking(offset + w_here * 1.2, w_here, colour, "solid"))
                continue
            markings.append(Marking(offset, w_here, colour, "solid"))
        elif interior_dots:
            markings.append(Marking(offset, rng.uniform(0.10, 0.15), WHITE, "dots", 0.0, rng.uniform(1.0, 2.5),
                                    rng.uniform(0, 3)))
        else:
            pattern = "dashed" if rng.random() < 0.85 else "solid"
            markings.append(Marking(offset, w_here, WHITE, pattern, dash, gap, rng.uniform(0, dash + gap)))
    curvature = 0.0 if rng.random() < 0.35 else rng.normal(0.0, 1 / 600) if rng.random() < 0.8 else rng.uniform(
        -1 / 120, 1 / 120)
    curvature_rate = 0.0 if rng.random() < 0.5 else rng.normal(0.0, 1e-5)
    shoulder_left = offsets[0] - rng.uniform(0.2, 3.0)
    shoulder_right = offsets[-1] + rng.uniform(0.2, 3.0)
    concrete = rng.random() < 0.4
    grey = rng.uniform(0.45, 0.72) if concrete else rng.uniform(0.12, 0.38)
    tint = rng.normal(0, 0.015, 3)
    surface = tuple(float(np.clip(grey + t, 0, 1)) for t in tint)
    shoulder = tuple(float(c) for c in rng.choice(
        [(0.45, 0.42, 0.30), (0.25, 0.35, 0.18), (0.55, 0.52, 0.48), (0.35, 0.30, 0.25)]) * rng.uniform(0.7, 1.2))
    lighting = str(rng.choice(["day", "glare", "night"], p=[0.6, 0.22, 0.18]))
    if lighting == "night":
        sky_top, sky_bottom = (0.01, 0.01, 0.03), (0.05, 0.05, 0.08)
    elif rng.random() < 0.4:  # overcast
        g = rng.uniform(0.35, 0.8)
        sky_top, sky_bottom = (g * 0.9, g * 0.92, g), (g + 0.1, g + 0.1, g + 0.12)
    else:
        sky_top, sky_bottom = (0.25, 0.45, 0.85), (0.65, 0.78, 0.95)
    lane_centres = tuple(offsets[k] + lane_width / 2 for k in range(lanes))
    cars = []
    for _ in range(int(rng.integers(0, 6))):
        lane = int(rng.integers(0, lanes))
        cars.append(Car(offset_m=lane_centres[lane] + rng.normal(0, 0.3), distance_m=rng.uniform(7.0, 90.0),
                        width_m=rng.uniform(1.6, 2.3), height_m=rng.uniform(1.2, 2.8), length_m=rng.uniform(4, 10),
                        colour=tuple(float(c) for c in rng.uniform(0.05, 0.95, 3) * (
                            1.0 if rng.random() < 0.5 else 0.3))))
    # Keep cars apart from each other along the same lane.
    cars.sort(key=lambda c: c.distance_m)
    kept: list[Car] = []
    for car in cars:
        if all(abs(car.distance_m - k.distance_m) > k.length_m + 2 or abs(car.offset_m - k.offset_m) > 2 for k in kept):
            kept.append(car)
    return RoadScene(
        camera=camera, lateral_m=float(rng.normal(0.0, 0.35)), heading_rad=float(rng.normal(0.0, 0.02)),
        curvature=float(curvature), curvature_rate=float(curvature_rate), markings=tuple(markings),
        road_left_m=float(shoulder_left), road_right_m=float(shoulder_right), lane_centres_m=lane_centres,
        surface=surface, shoulder=shoulder, sky_top=sky_top, sky_bottom=sky_bottom,
        barrier_left=str(rng.choice(["none", "concrete", "rail"], p=[0.4, 0.35, 0.25])),
        barrier_right=str(rng.choice(["none", "concrete", "rail"], p=[0.5, 0.2, 0.3])),
        cars=tuple(kept), lighting=lighting, texture_seed=int(rng.integers(0, 2**31)))


@dataclass(frozen=True)
class RenderSettings:
    """Output size (px), supersampling factor, and whether photometric effects are applied.

    ``effects=False`` renders the clean geometry (no shadows, glare, night, noise, blur, JPEG,
    bonnet, cars), which the tests use to check that the mask lies on the painted colours.
    """

    height: int = 176
    width: int = 320
    supersample: int = 2
    effects: bool = True

    def __post_init__(self) -> None:
        if self.height <= 0 or self.width <= 0 or self.supersample < 1:
            raise ValueError("height, width and supersample must be positive")


def render_scene(scene: RoadScene, settings: RenderSettings = RenderSettings()) -> tuple[np.ndarray, np.ndarray]:
    """(H×W×3 uint8 RGB image, H×W uint8 mask: 1 = visible lane marking) for one scene."""
    rng = np.random.default_rng(scene.texture_seed)
    factor = settings.supersample
    # The render keeps the reference frame's aspect ratio, so that resizing it to the output size
    # is what the network's preprocessing does to a 1280×720 camera frame.
    w = settings.width * factor
    h = round(w * REFERENCE_HEIGHT / REFERENCE_WIDTH)
    scale = w / REFERENCE_WIDTH
    x, z, hit = scene.camera.ground_rays(h, w)
    image, painted, _ = _draw_ground(scene, x, z, hit, rng)
    _draw_background(scene, image, hit, rng, scale)
    occluded = np.zeros((h, w), dtype=bool)
    _draw_barriers(scene, image, occluded, rng, scale)
    if settings.effects:
        _draw_cars(scene, image, occluded, rng, scale, scene.lighting == "night")
        if rng.random() < 0.35:
            _draw_bonnet(image, occluded, rng, scale)
        image = _apply_lighting(scene, image, x, z, hit & ~occluded, painted & ~occluded, rng, scale)
    visible = painted & ~occluded
    size = (settings.width, settings.height)
    if (h, w) != (settings.height, settings.width):
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        coverage = cv2.resize(visible.astype(np.float32), size, interpolation=cv2.INTER_AREA)
    else:
        coverage = visible.astype(np.float32)
    mask = (coverage >= 0.5).astype(np.uint8)
    if settings.effects:
        if rng.random() < 0.7:
            image = cv2.GaussianBlur(image, (0, 0), rng.uniform(0.3, 1.2))
        if rng.random() < 0.2:
            length = int(rng.integers(2, 6))
            kernel = np.zeros((length, length), np.float32)
            kernel[length // 2, :] = 1.0 / length
            image = cv2.filter2D(image, -1, kernel)
        image = image + rng.normal(0.0, rng.uniform(0.003, 0.03), image.shape).astype(np.float32)
    out = np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if settings.effects and rng.random() < 0.5:
        ok, encoded = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(35, 95))])
        if ok:
            out = cv2.imdecode(encoded, cv2.IMREAD_UNCHANGED)
    return out, mask


def render_sample(seed: int, settings: RenderSettings = RenderSettings()) -> tuple[np.ndarray, np.ndarray]:
    """The seeded sample: (H×W×3 uint8 RGB, H×W uint8 lane-marking mask). Same seed, same arrays."""
    rng = np.random.default_rng(seed)
    scene = random_scene(rng)
    if rng.random() < 0.5:  # mirror the world: left-hand layouts and right curves
        scene = _mirrored(scene)
    return render_scene(scene, settings)


def _mirrored(scene: RoadScene) -> RoadScene:
    from dataclasses import replace

    return replace(scene, lateral_m=-scene.lateral_m, heading_rad=-scene.heading_rad, curvature=-scene.curvature,
                   curvature_rate=-scene.curvature_rate,
                   markings=tuple(replace(m, offset_m=-m.offset_m) for m in scene.markings),
                   road_left_m=-scene.road_right_m, road_right_m=-scene.road_left_m,
                   lane_centres_m=tuple(-c for c in scene.lane_centres_m),
                   barrier_left=scene.barrier_right, barrier_right=scene.barrier_left,
                   cars=tuple(replace(c, offset_m=-c.offset_m) for c in scene.cars),
                   camera=replace(scene.camera, roll_rad=-scene.camera.roll_rad))


class RenderedRoads:
    """An indexable set of rendered samples: item i is ``render_sample(base_seed + i)``.

    Generated on the fly (no files); ``len`` is the nominal size of the set.
    """

    def __init__(self, size: int, base_seed: int, settings: RenderSettings = RenderSettings()) -> None:
        if size <= 0:
            raise ValueError("size must be positive")
        self.size = size
        self.base_seed = base_seed
        self.settings = settings

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        if not 0 <= index < self.size:
            raise IndexError(index)
        return render_sample(self.base_seed + index, self.settings)

    def batch(self, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """N×H×W×3 uint8 images and N×H×W uint8 masks for the given indices."""
        samples = [self[int(i)] for i in indices]
        return np.stack([s[0] for s in samples]), np.stack([s[1] for s in samples])


def mask_overlay(image_rgb: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int] = (255, 0, 255),
                 alpha: float = 0.6) -> np.ndarray:
    """The image with mask pixels blended towards ``colour`` (for looking at renders and predictions)."""
    out = image_rgb.copy()
    selected = mask.astype(bool)
    out[selected] = (out[selected] * (1 - alpha) + np.asarray(colour) * alpha).astype(np.uint8)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="folder for the example PNGs")
    parser.add_argument("-n", type=int, default=8, help="number of samples (default 8)")
    parser.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--size", default="720x1280", help="output HEIGHTxWIDTH (default 720x1280)")
    parser.add_argument("--supersample", type=int, default=1, help="render factor before area downsampling")
    args = parser.parse_args(argv)
    height, width = (int(v) for v in args.size.lower().split("x"))
    settings = RenderSettings(height, width, args.supersample)
    args.out.mkdir(parents=True, exist_ok=True)
    for k in range(args.n):
        image, mask = render_sample(args.seed + k, settings)
        both = np.hstack([image, mask_overlay(image, mask)])
        cv2.imwrite(str(args.out / f"road_{args.seed + k:06d}.png"), cv2.cvtColor(both, cv2.COLOR_RGB2BGR))
    print(f"wrote {args.n} renders (image | mask overlay) to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
