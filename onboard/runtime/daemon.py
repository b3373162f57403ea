"""What every deployed daemon's entry point does before its own work."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

from core.logging import setup_logging
from onboard.runtime.config import ConfigError, bounded, load_config
from onboard.runtime.telemetry import RotationPolicy

ConfigT = TypeVar("ConfigT")


@dataclass(frozen=True)
class OutputConfig:
    """A daemon's outputs (TOML table ``[output]``): the telemetry log (MCAP) and the health file
    (JSON), unset = not written, and the period of the health file and of the health log line (s).
    The telemetry log's Foxglove topics (on by default; the pose and ``/tf`` at ``foxglove_pose_hz``)
    and its rotation: a new file every ``rotate_mb`` MB (10⁶ bytes) or ``rotate_s`` s, the run's
    files kept within ``budget_mb`` MB (needs ``rotate_mb``); unset = no rotation (docs/telemetry.md).
    ``live_port``: every telemetry message also served live to Foxglove over WebSocket on
    ``live_host:live_port`` (the ``live`` extra; unset = off).
    A daemon with more outputs extends it (a dataclass deriving from this one)."""

    telemetry: Path | None = None
    health: Path | None = None
    health_period_s: float = bounded(1.0, gt=0.0, doc="health file and health log line period (s)")
    foxglove_topics: bool = field(default=True, metadata={"doc": "write the Foxglove topics beside the JSON ones"})
    foxglove_pose_hz: float = bounded(20.0, gt=0.0, le=1000.0, doc="Foxglove pose and /tf rate (Hz)")
    rotate_mb: float | None = bounded(None, gt=0.0, doc="start a new telemetry file at this size (MB)")
    rotate_s: float | None = bounded(None, gt=0.0, doc="start a new telemetry file at this age (s)")
    budget_mb: float | None = bounded(None, gt=0.0, doc="disk budget of the telemetry files (MB; needs rotate_mb)")
    live_port: int | None = bounded(None, ge=0, le=65535,
                                    doc="serve the telemetry live to Foxglove on this TCP port (0: any free one)")
    live_host: str = field(default="127.0.0.1", metadata={"doc": "address the live view listens on"})

    def __post_init__(self) -> None:
        self.rotation  # noqa: B018 (an impossible rotation is a configuration error, found at load time)
        if self.live_port is not None and self.telemetry is None:
            raise ValueError("live_port serves the telemetry log's messages: set telemetry too")
        if not self.live_host.strip():
            raise ValueError("live_host must name an address (e.g. 127.0.0.1, or 0.0.0.0 for every interface)")

    @property
    def rotation(self) -> RotationPolicy | None:
        """The telemetry log's rotation (None: one file)."""
        return RotationPolicy.from_config(self.rotate_mb, self.rotate_s, self.budget_mb)


def daemon_main(config_path: str | Path, config_type: type[ConfigT], run: Callable[[ConfigT], int],
                logger_name: str, *, log_format: str = "json", log_level: str = "INFO") -> int:
    """Set up logging, load the TOML configuration into ``config_type`` and ``run`` it.

    A configuration error is logged (naming the file and the key) and gives exit code 2.
    """
    setup_logging(log_level, fmt=log_format)
    try:
        config = load_config(Path(config_path), config_type)
    except ConfigError as exc:
        logging.getLogger(logger_name).error(str(exc))
        return 2
    return run(config)


def module_cli(module: str, description: str, main: Callable[..., int], argv: list[str] | None = None) -> int:
    """``python -m MODULE --config FILE [--log-format] [--log-level]``: a daemon run as a module,
    the same as ``jetbridge daemon NAME``; returns main's exit code."""
    import argparse

    parser = argparse.ArgumentParser(prog=f"python -m {module}", description=description)
    parser.add_argument("--config", required=True, metavar="FILE", help="daemon configuration (TOML)")
    parser.add_argument("--log-format", choices=("json", "text"), default="json")
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    return int(main(args.config, log_format=args.log_format, log_level=args.log_level))
