"""What every deployed daemon's entry point does before its own work."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

from core.logging import setup_logging
from onboard.runtime.config import ConfigError, bounded, load_config

ConfigT = TypeVar("ConfigT")


@dataclass(frozen=True)
class OutputConfig:
    """A daemon's outputs (TOML table ``[output]``): the telemetry log (MCAP) and the health file
    (JSON), unset = not written, and the period of the health file and of the health log line (s).
    A daemon with more outputs extends it (a dataclass deriving from this one)."""

    telemetry: Path | None = None
    health: Path | None = None
    health_period_s: float = bounded(1.0, gt=0.0, doc="health file and health log line period (s)")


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
