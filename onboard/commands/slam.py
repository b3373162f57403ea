"""``jetbridge slam``: FastSLAM 2.0 on recorded CARMEN logs, and its evaluation on the Radish buildings.

``jetbridge slam replay LOG --out DIR`` writes into DIR:

* ``trajectory.tum`` — the best particle's path, one line per laser scan (TUM: ``timestamp x y z
  qx qy qz qw``; timestamp = the scan's ipc timestamp as the log gives it);
* ``odometry.tum`` — the odometry the filter was given;
* ``map.pgm`` + ``map.yaml`` — the occupancy grid along the best particle (ROS map_server format);
* ``map.png`` — the map with the SLAM path (red) and the odometry (blue) drawn;
* ``summary.json`` — scans, particles, time per update (p50/p99/max, ms), resamplings, matched
  scans, and, scored against the log's poses, ATE and relation errors of SLAM and of odometry.

The odometry is made from the log's (corrected) poses by the seeded noise model
(``onboard.navigation.slam.noise``; ``--noise`` sets it, ``--noise none`` uses the log's own
odometry fields instead). ``jetbridge slam eval`` replays every building of a data folder over
several seeds and writes ``eval.json``, ``eval.md`` and one map picture per building.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, TextIO

import cv2
import numpy as np

from core.jsonutil import to_jsonable
from onboard.navigation.carmen import CarmenFormatError, read_carmen
from onboard.navigation.slam.fastslam import FastSlamConfig
from onboard.navigation.slam.mapio import render_map, write_map, write_tum
from onboard.navigation.slam.noise import OdometryNoiseConfig
from onboard.navigation.slam.replay import ReplayResult, replay_log, score
from onboard.runtime.config import ConfigError, config_from_dict, load_config

EXIT_OK, EXIT_ERROR = 0, 2
PROJECT_ROOT = Path(__file__).resolve().parents[2]
#: The buildings tuned on (development split) and the ones reported untouched (report split).
DEV_SPLIT = ("seattle", "orebro")
REPORT_SPLIT = ("fhw", "edmonton", "belgioioso")
SLAM_COLOUR, ODOM_COLOUR = (0, 0, 220), (220, 120, 0)


class SlamCommandError(Exception):
    """A problem with the command's inputs or outputs: one line, exit status 2."""


def default_data_dir() -> Path:
    """``$JETBRIDGE_SLAM_DATA`` or ``<project>/../shared/data/slam/radish``."""
    env = os.environ.get("JETBRIDGE_SLAM_DATA")
    return Path(env) if env else PROJECT_ROOT.parent / "shared" / "data" / "slam" / "radish"


class Progress:
    """A progress bar on stderr, drawn only when stderr is a terminal."""

    def __init__(self, label: str, stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.label = label
        self.start = time.perf_counter()
        self.last = -math.inf

    def __call__(self, done: int, total: int) -> None:
        if not self.tty:
            return
        now = time.perf_counter()
        if now - self.last < 0.1 and done < total:
            return
        self.last = now
        width = 30
        fill = int(width * done / max(total, 1))
        rate = done / max(now - self.start, 1e-9)
        self.stream.write(f"\r{self.label} [{'#' * fill}{'.' * (width - fill)}] {done}/{total} scans {rate:.0f}/s")
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()


def parse_noise(spec: str, seed: int) -> OdometryNoiseConfig | None:
    """``none``, ``default``, or comma-separated ``key=value`` over trans, rot, rot_per_m, scale,
    drift (deg/m), seed; percentages are allowed for trans, rot and scale (``trans=5%``)."""
    if spec.strip().lower() == "none":
        return None
    names = {"trans": "trans_noise", "rot": "rot_noise", "rot_per_m": "rot_per_m_noise", "scale": "scale",
             "drift": "drift_deg_per_m", "seed": "seed"}
    values: dict[str, Any] = {"seed": seed}
    if spec.strip().lower() not in ("", "default"):
        for item in spec.split(","):
            key, sep, raw = item.partition("=")
            key, raw = key.strip(), raw.strip()
            if not sep or key not in names:
                raise SlamCommandError(f"--noise: {item!r} is not KEY=VALUE with KEY one of {', '.join(names)}")
            try:
                v: float | int = int(raw) if key == "seed" else (
                    float(raw[:-1]) / 100 if raw.endswith("%") else float(raw))
            except ValueError:
                raise SlamCommandError(f"--noise: {key}: {raw!r} is not a number") from None
            values[names[key]] = v
    try:
        return config_from_dict(values, OdometryNoiseConfig, "--noise")
    except ConfigError as exc:
        raise SlamCommandError(str(exc).replace("\n", "; ")) from None


def _filter_config(args: argparse.Namespace) -> FastSlamConfig:
    try:
        cfg = load_config(args.config, FastSlamConfig) if args.config else FastSlamConfig()
    except ConfigError as exc:
        raise SlamCommandError(str(exc).replace("\n", "; ")) from None
    changes: dict[str, Any] = {}
    if args.particles is not None:
        if args.particles < 1:
            raise SlamCommandError(f"--particles must be at least 1, got {args.particles}")
        changes["particles"] = args.particles
    if args.seed is not None:
        changes["seed"] = args.seed
    if getattr(args, "no_landmarks", False):
        changes["use_landmarks"] = False
    return replace(cfg, **changes) if changes else cfg


def _ms(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q) * 1e3) if len(values) else math.nan


def summary_of(result: ReplayResult, cfg: FastSlamConfig, noise: OdometryNoiseConfig | None,
               log_path: str) -> dict[str, Any]:
    """The summary.json content of one replay."""
    return {
        "log": log_path,
        "scans": len(result.slam),
        "particles": cfg.particles,
        "update_ms": {"p50": _ms(result.update_s, 50), "p99": _ms(result.update_s, 99),
                      "max": _ms(result.update_s, 100), "mean": float(np.mean(result.update_s) * 1e3)},
        "resamplings": result.resamplings,
        "matched_scans": int(sum(i.matched for i in result.infos)),
        "landmarks_per_scan": float(np.mean([i.observed for i in result.infos])),
        "noise": None if noise is None else asdict(noise),
        "ground_truth": "the log's poses",
        "slam": score(result.slam, result.truth),
        "odometry": score(result.odometry, result.truth),
        "config": asdict(cfg),
    }


def _prepare_out(path: Path) -> Path:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SlamCommandError(f"cannot create {path}: {exc.strerror or exc}") from exc
    if not os.access(path, os.W_OK):
        raise SlamCommandError(f"{path} is not writable")
    return path


def _write_picture(path: Path, result: ReplayResult, max_size: int = 1200) -> None:
    img = render_map(result.grid, [(result.odometry, ODOM_COLOUR), (result.slam, SLAM_COLOUR)], max_size)
    if not cv2.imwrite(str(path), img):
        raise SlamCommandError(f"cannot write {path}")


def run_replay(args: argparse.Namespace) -> int:
    log_path = Path(args.log)
    out = _prepare_out(Path(args.out))
    cfg = _filter_config(args)
    noise = parse_noise(args.noise, cfg.seed if args.seed is None else args.seed)
    log = read_carmen(log_path)
    if len(log.scans) < 2:
        raise SlamCommandError(f"{log_path}: {len(log.scans)} laser scans (FLASER/ROBOTLASER1); need at least 2")
    result = replay_log(log, cfg, noise, limit=args.limit, progress=Progress(f"slam {log_path.name}"))
    write_tum(out / "trajectory.tum", result.timestamps, result.slam)
    write_tum(out / "odometry.tum", result.timestamps, result.odometry)
    write_map(result.grid, out)
    _write_picture(out / "map.png", result)
    summary = summary_of(result, cfg, noise, str(log_path))
    (out / "summary.json").write_text(json.dumps(to_jsonable(summary), indent=2) + "\n")
    s, o = summary["slam"], summary["odometry"]
    print(f"{log_path.name}: {summary['scans']} scans, {cfg.particles} particles, update p50 "
          f"{summary['update_ms']['p50']:.1f} ms p99 {summary['update_ms']['p99']:.1f} ms; ATE SLAM "
          f"{s['ate_rms_m']:.3f} m vs odometry {o['ate_rms_m']:.3f} m; relation (10 apart) "
          f"{s['rel10_trans_mean_m']:.3f} m vs {o['rel10_trans_mean_m']:.3f} m → {out}")
    return EXIT_OK


def _find_log(data: Path, name: str) -> Path:
    for cand in (data / f"{name}-corrected.log.gz", data / f"{name}.log.gz", data / f"{name}-corrected.log",
                 data / f"{name}.log"):
        if cand.is_file():
            return cand
    raise SlamCommandError(f"no log for building {name!r} in {data}")


def _md_table(rows: list[dict[str, Any]]) -> str:
    head = ("| building | split | seeds | ATE odometry (m) | ATE SLAM (m) | ratio | rel. 1 apart SLAM (m) | "
            "rel. 10 apart odometry (m) | rel. 10 apart SLAM (m) | rot. 10 apart SLAM (°) | "
            "update p50 / p99 (ms) | bar |")
    lines = [head, "|" + "---|" * 12]
    for r in rows:
        cells = [r["building"], r["split"], str(r["seeds"]), f"{r['odometry_ate_m']:.2f}",
                 f"{r['slam_ate_m']:.3f} (max {r['slam_ate_max_m']:.3f})", f"{r['ratio']:.3f}",
                 f"{r['slam_rel1_m']:.3f}", f"{r['odometry_rel10_m']:.3f}",
                 f"{r['slam_rel10_m']:.3f} (max {r['slam_rel10_max_m']:.3f})", f"{r['slam_rel10_rot_deg']:.2f}",
                 f"{r['update_p50_ms']:.1f} / {r['update_p99_ms']:.1f}", "pass" if r["bar"] else "FAIL"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def meets_bar(slam_ate: float, odo_ate: float, rel10: float) -> bool:
    """The issue's bar: ATE < 0.5 m and ≤ odometry's / 5, relation error 10 apart ≤ 0.10 m."""
    return slam_ate < 0.5 and slam_ate <= odo_ate / 5 and rel10 <= 0.10


def run_eval(args: argparse.Namespace) -> int:
    data = Path(args.data) if args.data else default_data_dir()
    if not data.is_dir():
        raise SlamCommandError(f"no data folder {data} (set --data or JETBRIDGE_SLAM_DATA)")
    out = _prepare_out(Path(args.out))
    cfg = _filter_config(args)
    buildings = args.buildings or [*DEV_SPLIT, *REPORT_SPLIT]
    rows, runs = [], []
    for name in buildings:
        log = read_carmen(_find_log(data, name))
        per_seed = []
        for seed in args.seeds:
            noise = parse_noise(args.noise, seed)
            result = replay_log(log, replace(cfg, seed=seed), noise, limit=args.limit,
                                progress=Progress(f"slam eval {name} seed {seed}"),
                                final_map=seed == args.seeds[0])
            summ = summary_of(result, replace(cfg, seed=seed), noise, str(log.source))
            summ.pop("config")
            summ["building"], summ["seed"] = name, seed
            per_seed.append(summ)
            runs.append(summ)
            if seed == args.seeds[0]:
                _write_picture(out / f"{name}.png", result, max_size=args.picture_size)
            print(f"{name} seed {seed}: ATE SLAM {summ['slam']['ate_rms_m']:.3f} m (odometry "
                  f"{summ['odometry']['ate_rms_m']:.2f} m), rel10 {summ['slam']['rel10_trans_mean_m']:.3f} m, "
                  f"update p50 {summ['update_ms']['p50']:.1f} ms", flush=True)
        ate = [r["slam"]["ate_rms_m"] for r in per_seed]
        odo = [r["odometry"]["ate_rms_m"] for r in per_seed]
        rel10 = [r["slam"]["rel10_trans_mean_m"] for r in per_seed]
        bar = all(meets_bar(a, o, r) for a, o, r in zip(ate, odo, rel10, strict=True))
        rows.append({
            "building": name, "split": "development" if name in DEV_SPLIT else "report", "seeds": len(per_seed),
            "odometry_ate_m": float(np.mean(odo)), "slam_ate_m": float(np.mean(ate)), "slam_ate_max_m": max(ate),
            "ratio": float(np.mean(ate) / np.mean(odo)),
            "slam_rel1_m": float(np.mean([r["slam"]["rel1_trans_mean_m"] for r in per_seed])),
            "odometry_rel10_m": float(np.mean([r["odometry"]["rel10_trans_mean_m"] for r in per_seed])),
            "slam_rel10_m": float(np.mean(rel10)), "slam_rel10_max_m": max(rel10),
            "slam_rel10_rot_deg": float(np.mean([r["slam"]["rel10_rot_mean_deg"] for r in per_seed])),
            "update_p50_ms": float(np.median([r["update_ms"]["p50"] for r in per_seed])),
            "update_p99_ms": float(np.max([r["update_ms"]["p99"] for r in per_seed])),
            "bar": bar,
        })
    report = {"data": str(data), "particles": cfg.particles, "seeds": list(args.seeds), "noise": args.noise,
              "buildings": rows, "runs": runs}
    (out / "eval.json").write_text(json.dumps(to_jsonable(report), indent=2) + "\n")
    (out / "eval.md").write_text(f"FastSLAM 2.0, {cfg.particles} particles, noise {args.noise!r}, seeds "
                                 f"{list(args.seeds)}: mean over seeds (max where shown).\n\n" + _md_table(rows))
    print(_md_table(rows), end="")
    return EXIT_OK if all(r["bar"] for r in rows) else 1


def _guard(func):
    def run(args: argparse.Namespace) -> int:
        try:
            return func(args)
        except (SlamCommandError, CarmenFormatError) as exc:
            print(f"jetbridge slam: {exc}", file=sys.stderr)
            return EXIT_ERROR
    return run


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--particles", type=int, metavar="N", help="number of particles (default: 30)")
    p.add_argument("--seed", type=int, metavar="S", help="seed of the filter and of the odometry noise (default 0)")
    p.add_argument("--noise", default="default", metavar="SPEC",
                   help="odometry noise: 'default' (trans=5%%,rot=5%%,scale=1%%,drift=0.5), 'none' (the log's own "
                   "odometry), or KEY=VALUE,... over trans, rot, rot_per_m (rad/m), scale, drift (deg/m), seed")
    p.add_argument("--config", metavar="TOML", help="filter configuration (FastSlamConfig fields; tables motion, "
                   "matcher, landmarks, grid)")
    p.add_argument("--limit", type=int, metavar="N", help="only the first N scans")
    p.add_argument("--no-landmarks", action="store_true", help="scan-matched proposal only (no landmark EKFs)")


def register(subparsers: argparse._SubParsersAction) -> None:
    """``jetbridge slam replay LOG --out DIR`` and ``jetbridge slam eval``."""
    parser = subparsers.add_parser(
        "slam", help="FastSLAM 2.0 on recorded CARMEN logs; `slam eval` scores it on the Radish buildings",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "jetbridge slam replay LOG --out DIR [--particles N] [--seed S] [--noise SPEC]\n"
            "  Run FastSLAM 2.0 over a CARMEN log (FLASER/ROBOTLASER1 + ODOM lines, .gz accepted), with odometry\n"
            "  made from the log's poses by the seeded noise model. Writes trajectory.tum, odometry.tum, map.pgm +\n"
            "  map.yaml (ROS map_server), map.png and summary.json (time per update, resamplings, ATE and relation\n"
            "  errors against the log's poses, SLAM and odometry).\n\n"
            "jetbridge slam eval [--data DIR] [--buildings B ...] [--seeds S ...] --out DIR\n"
            "  Every building over several seeds: eval.json, eval.md (odometry vs SLAM per building) and one map\n"
            "  picture per building. Exit status 1 when a building misses the bar (ATE < 0.5 m and <= 1/5 of the\n"
            "  odometry's, relation error 10 apart <= 0.10 m).\n\n"
            "Exit status 2 with a one-line reason on a bad input (unreadable or malformed log, bad option)."))
    sub = parser.add_subparsers(dest="slam_command", metavar="COMMAND", required=True)
    rp = sub.add_parser("replay", help="run the SLAM on one log", description="Run FastSLAM 2.0 on one CARMEN log.")
    rp.add_argument("log", metavar="LOG", help="CARMEN log (.log or .log.gz)")
    rp.add_argument("--out", required=True, metavar="DIR", help="output folder, created if absent")
    _common(rp)
    rp.set_defaults(func=_guard(run_replay))
    ev = sub.add_parser("eval", help="score the SLAM on every building (odometry vs SLAM)",
                        description="Replay every building of the data folder over several seeds and score it.")
    ev.add_argument("--data", metavar="DIR", help="folder of CARMEN logs (default: $JETBRIDGE_SLAM_DATA or "
                    "../shared/data/slam/radish from the project)")
    ev.add_argument("--buildings", nargs="+", metavar="NAME",
                    help=f"buildings (default: {' '.join(DEV_SPLIT + REPORT_SPLIT)})")
    ev.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], metavar="S", help="seeds (default: 0 1 2)")
    ev.add_argument("--out", default="slam-eval", metavar="DIR", help="output folder (default: slam-eval)")
    ev.add_argument("--picture-size", type=int, default=800, metavar="PX", help="longer side of the map pictures")
    _common(ev)
    ev.set_defaults(func=_guard(run_eval))
