"""Tracker names → factories: ``make_tracker("opencv-nano", TrackerOptions(threads=2))``."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from onboard.perception.tracking import opencv_trackers
from onboard.perception.tracking.types import Tracker, TrackerError

__all__ = ["DEFAULT_EVAL_TRACKERS", "TRACKERS", "TrackerOptions", "make_tracker"]

REPTILE_MODULE = "onboard.perception.tracking.reptile"


@dataclass(frozen=True)
class TrackerOptions:
    """What a factory may use: CPU threads of OpenCV / the inference engine (0 = one per core), the
    folder of the NanoTrack files (None: ``$JETBRIDGE_NANOTRACK_DIR`` or the shared models folder)
    and a seed for trackers with randomness."""

    threads: int = 2
    nanotrack_dir: Path | None = None
    seed: int = 0
    model: str = "tracker_features_v2"  # the reptile trackers' feature model, engine and providers
    engine: str = "onnxruntime"
    providers: tuple[str, ...] = ("cpu",)


Factory = Callable[[TrackerOptions], Tracker]


def _reptile(variant: str) -> Factory:
    """The Reptile tracker, or one of its ablations: ``random-init`` (no meta-learning: a He-initialised
    head), ``no-long-term`` (no long-term updates), ``no-bbox-regression``."""

    def factory(options: TrackerOptions) -> Tracker:
        try:
            module = importlib.import_module(REPTILE_MODULE)
        except ModuleNotFoundError as exc:
            if exc.name != REPTILE_MODULE:  # the module is there but one of its imports is not: a real error
                raise
            raise TrackerError(f"the reptile tracker is not available: no module {REPTILE_MODULE} in this "
                               "install") from exc
        config = module.ReptileTrackerConfig(seed=options.seed, long_term_updates=variant != "no-long-term",
                                             bbox_regression=variant != "no-bbox-regression")
        tracker = module.ReptileTracker.from_options(options, config,
                                                     head_init="random" if variant == "random-init" else None)
        if variant:
            tracker.name = f"reptile-{variant}"
        return tracker

    return factory


TRACKERS: dict[str, Factory] = {
    "reptile": _reptile(""),
    "reptile-random-init": _reptile("random-init"),
    "reptile-no-long-term": _reptile("no-long-term"),
    "reptile-no-bbox-regression": _reptile("no-bbox-regression"),
    "opencv-nano": lambda o: opencv_trackers.make_nano(o.threads, o.nanotrack_dir),
    "opencv-mil": lambda o: opencv_trackers.make_mil(o.threads),
    "opencv-csrt": lambda o: opencv_trackers.make_csrt(o.threads),
}
#: What ``jetbridge track eval`` runs when no ``--tracker`` is given (those available here).
DEFAULT_EVAL_TRACKERS = ("reptile", "opencv-nano", "opencv-mil")


def make_tracker(name: str, options: TrackerOptions | None = None) -> Tracker:
    """A new tracker by name; TrackerError for an unknown name (listing the known) or one that
    cannot start here (a missing model, an OpenCV without it)."""
    factory = TRACKERS.get(name)
    if factory is None:
        raise TrackerError(f"unknown tracker {name!r}; known: {', '.join(TRACKERS)}")
    return factory(options if options is not None else TrackerOptions())
