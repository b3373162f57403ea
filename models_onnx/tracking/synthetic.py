"""Synthetic tracking sequences for the head's meta-training (no OTB frame is ever used).

An object is cut from a CamVid frame along its label mask (cars, pedestrians, cyclists, signs:
real objects with real boxes) and moved over another frame (CamVid or an indoor floor photo) that
the camera pans and zooms across: the object drifts on a smooth random path, grows and shrinks,
may be crossed by an occluder (a patch of another image), blurred by motion, or joined by a
distractor of the same kind. The box is the pasted mask's tight box.

``python -m models_onnx.tracking.synthetic --out DIR --count N`` writes N sequences in the OTB
layout (``img/0001.jpg``…, ``groundtruth_rect.txt``), to look at or to evaluate on.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from models_onnx import camvid

__all__ = ["ObjectCut", "SyntheticConfig", "SyntheticSequence", "SyntheticSource", "make_sequence"]

#: CamVid classes whose connected regions are objects a tracker is given
OBJECT_CLASSES = {"Car": 8, "Pedestrian": 9, "Bicyclist": 10, "SignSymbol": 6}
INDOOR_IMAGES = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "indoor_floor" / "images"


@dataclass(frozen=True)
class SyntheticConfig:
    """One sequence: ``frames`` frames of ``width``×``height``; per-frame motion in object sizes."""

    frames: int = 8
    width: int = 480
    height: int = 360
    min_object_px: int = 14  # shorter side of a usable object cut
    min_object_area: int = 400
    speed: float = 0.12  # mean object displacement a frame, × its mean side
    scale_rate: float = 0.03  # log-scale change a frame (σ)
    camera_speed: float = 4.0  # background pan a frame (px, σ)
    occlusion_probability: float = 0.3
    blur_probability: float = 0.25
    distractor_probability: float = 0.7  # an object of the same kind near the target, moving too
    photometric: float = 0.15  # brightness/contrast jitter a sequence (±)


@dataclass(frozen=True)
class ObjectCut:
    """An object's RGB patch and its mask (H×W, bool), cut from a CamVid frame."""

    rgb: np.ndarray
    mask: np.ndarray
    kind: str


@dataclass(frozen=True)
class SyntheticSequence:
    frames: list[np.ndarray]  # H×W×3 uint8 RGB
    boxes: np.ndarray  # frames×4, x, y, w, h (0-based px)
    kind: str
    distractors: np.ndarray | None = None  # frames×4, the distractor's boxes (NaN where it is not in view)


def objects_in(image: np.ndarray, label: np.ndarray, config: SyntheticConfig) -> list[ObjectCut]:
    """Every connected object region of the object classes large enough to track."""
    cuts = []
    for kind, index in OBJECT_CLASSES.items():
        count, components, stats, _ = cv2.connectedComponentsWithStats((label == index).astype(np.uint8), 8)
        for c in range(1, count):
            x, y, w, h, area = stats[c]
            if area < config.min_object_area or min(w, h) < config.min_object_px:
                continue
            mask = components[y:y + h, x:x + w] == c
            cuts.append(ObjectCut(image[y:y + h, x:x + w].copy(), mask, kind))
    return cuts


class SyntheticSource:
    """The objects and backgrounds of one CamVid split (``train`` for training, ``val`` for the
    development tasks), plus the indoor photos as extra backgrounds (split by name parity)."""

    def __init__(self, split: str, config: SyntheticConfig = SyntheticConfig(), root: Path | None = None) -> None:
        self.config = config
        self.objects: list[ObjectCut] = []
        self.backgrounds: list[Path] = []
        for sample in camvid.list_split(split, root):
            image = camvid.read_image_rgb(sample.image)
            self.objects.extend(objects_in(image, camvid.read_label(sample.label), config))
            self.backgrounds.append(sample.image)
        if INDOOR_IMAGES.is_dir():
            indoor = sorted(p for p in INDOOR_IMAGES.glob("*.jpg") if not p.name.startswith("hs_"))
            self.backgrounds.extend(indoor[split == "val"::2])
        if not self.objects:
            raise ValueError(f"no objects found in CamVid {split}")
        self.by_kind: dict[str, list[ObjectCut]] = {}
        for cut in self.objects:
            self.by_kind.setdefault(cut.kind, []).append(cut)


def _background(path: Path, config: SyntheticConfig) -> np.ndarray:
    image = camvid.read_image_rgb(path)
    scale = 1.3 * max(config.width / image.shape[1], config.height / image.shape[0])
    return cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)


def _paste(frame: np.ndarray, cut: ObjectCut, cx: float, cy: float,
           scale: float) -> tuple[np.ndarray, float] | None:
    """Paste ``cut`` scaled by ``scale`` centred at (cx, cy): its tight box in the frame and the
    fraction of it inside the frame (None if none is)."""
    h0, w0 = cut.mask.shape
    w, h = max(2, round(w0 * scale)), max(2, round(h0 * scale))
    rgb = cv2.resize(cut.rgb, (w, h), interpolation=cv2.INTER_LINEAR)
    alpha = cv2.resize(cut.mask.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    x0, y0 = round(cx - w / 2), round(cy - h / 2)
    fx0, fy0 = max(0, x0), max(0, y0)
    fx1, fy1 = min(frame.shape[1], x0 + w), min(frame.shape[0], y0 + h)
    if fx1 - fx0 < 2 or fy1 - fy0 < 2:
        return None
    a = alpha[fy0 - y0:fy1 - y0, fx0 - x0:fx1 - x0, None]
    region = frame[fy0:fy1, fx0:fx1].astype(np.float32)
    frame[fy0:fy1, fx0:fx1] = (a * rgb[fy0 - y0:fy1 - y0, fx0 - x0:fx1 - x0] + (1 - a) * region).astype(np.uint8)
    ys, xs = np.nonzero(a[:, :, 0] > 0.5)
    if len(xs) == 0:
        return None
    visible = len(xs) / max(1, int((alpha > 0.5).sum()))
    return np.array([fx0 + xs.min(), fy0 + ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1], float), visible


def _motion_blur(frame: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    length = int(rng.integers(5, 13))
    kernel = np.zeros((length, length), np.float32)
    kernel[length // 2, :] = 1.0 / length
    angle = float(rng.uniform(0, 180))
    rotation = cv2.getRotationMatrix2D((length / 2 - 0.5, length / 2 - 0.5), angle, 1.0)
    kernel = cv2.warpAffine(kernel, rotation, (length, length))
    return cv2.filter2D(frame, -1, kernel / max(kernel.sum(), 1e-6))


def make_sequence(source: SyntheticSource, rng: np.random.Generator) -> SyntheticSequence:
    """One sequence (see the module's text); the target stays at least half inside every frame."""
    cfg = source.config
    for _ in range(50):
        cut = source.objects[int(rng.integers(len(source.objects)))]
        background = _background(source.backgrounds[int(rng.integers(len(source.backgrounds)))], cfg)
        h0, w0 = cut.mask.shape
        # a target between 24 and 140 px on its longer side
        scale = float(rng.uniform(24, 140)) / max(h0, w0)
        size = 0.5 * (w0 + h0) * scale
        cx, cy = rng.uniform(0.25, 0.75) * cfg.width, rng.uniform(0.25, 0.75) * cfg.height
        vx, vy = rng.normal(0, cfg.speed * size, 2)
        cam_x = rng.uniform(0, background.shape[1] - cfg.width)
        cam_y = rng.uniform(0, background.shape[0] - cfg.height)
        cam_vx, cam_vy = rng.normal(0, cfg.camera_speed, 2)
        gain = 1.0 + rng.uniform(-cfg.photometric, cfg.photometric)
        bias = rng.uniform(-cfg.photometric, cfg.photometric) * 255
        distractor = None
        if rng.random() < cfg.distractor_probability:  # the same kind, 1.2–2.2 sizes from the target
            same = source.by_kind[cut.kind]
            distractor = same[int(rng.integers(len(same)))]
            angle = rng.uniform(0, 2 * np.pi)
            d_pos = np.array([cx, cy]) + rng.uniform(1.2, 2.2) * size * np.array([np.cos(angle), np.sin(angle)])
            d_vel = rng.normal(0, cfg.speed * size, 2)
        occlude_at = int(rng.integers(1, cfg.frames)) if rng.random() < cfg.occlusion_probability else -1
        blur = rng.random() < cfg.blur_probability
        frames, boxes, others = [], [], []
        for t in range(cfg.frames):
            cam_x = float(np.clip(cam_x + cam_vx, 0, background.shape[1] - cfg.width))
            cam_y = float(np.clip(cam_y + cam_vy, 0, background.shape[0] - cfg.height))
            frame = background[int(cam_y):int(cam_y) + cfg.height, int(cam_x):int(cam_x) + cfg.width].copy()
            other = None
            if distractor is not None:
                other = _paste(frame, distractor, d_pos[0], d_pos[1], scale * float(rng.uniform(0.98, 1.02)))
                d_vel = 0.8 * d_vel + 0.2 * rng.normal(0, cfg.speed * size, 2)
                d_pos = np.clip(d_pos + d_vel, [0, 0], [cfg.width, cfg.height])
            pasted = _paste(frame, cut, cx, cy, scale)
            if pasted is None or pasted[1] < 0.6 or min(pasted[0][2:]) < 8:
                break
            box = pasted[0]
            if t == occlude_at or t == occlude_at + 1:
                occ = background[: int(box[3] * 0.6) + 2, -(int(box[2] * 0.5) + 2):]
                ox = int(np.clip(box[0] + rng.uniform(-0.2, 0.6) * box[2], 0, cfg.width - occ.shape[1]))
                oy = int(np.clip(box[1] + rng.uniform(-0.2, 0.6) * box[3], 0, cfg.height - occ.shape[0]))
                frame[oy:oy + occ.shape[0], ox:ox + occ.shape[1]] = occ
            if blur and t % 2 == 1:
                frame = _motion_blur(frame, rng)
            frames.append(np.clip(frame.astype(np.float32) * gain + bias, 0, 255).astype(np.uint8))
            boxes.append(box)
            others.append(other[0] if other is not None else np.full(4, np.nan))
            vx, vy = 0.8 * vx + 0.2 * rng.normal(0, cfg.speed * size), 0.8 * vy + 0.2 * rng.normal(0, cfg.speed * size)
            cx, cy = cx + vx, cy + vy
            if not 0.1 * cfg.width < cx < 0.9 * cfg.width:  # turned back at the frame's edge
                vx = -vx
            if not 0.1 * cfg.height < cy < 0.9 * cfg.height:
                vy = -vy
            scale *= float(np.exp(rng.normal(0, cfg.scale_rate)))
        if len(boxes) == cfg.frames:
            return SyntheticSequence(frames, np.array(boxes), cut.kind,
                                     np.array(others) if distractor is not None else None)
    raise RuntimeError("could not place an object in 50 tries (are the CamVid objects tiny?)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m models_onnx.tracking.synthetic", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, metavar="DIR")
    parser.add_argument("--count", type=int, default=5)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--split", choices=("train", "val"), default="val")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    source = SyntheticSource(args.split, SyntheticConfig(frames=args.frames))
    rng = np.random.default_rng(args.seed)
    for i in range(args.count):
        sequence = make_sequence(source, rng)
        folder = args.out / f"synthetic_{args.split}_{i:03d}_{sequence.kind.lower()}"
        (folder / "img").mkdir(parents=True, exist_ok=True)
        for t, frame in enumerate(sequence.frames, 1):
            cv2.imwrite(str(folder / "img" / f"{t:04d}.jpg"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        np.savetxt(folder / "groundtruth_rect.txt", sequence.boxes + np.array([1, 1, 0, 0]), fmt="%.0f",
                   delimiter=",")
        print(folder)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
