"""Runtime every onboard daemon builds on: ``clock`` (WallClock/SimClock), ``loop``
(FixedRateLoop, LoopStats), ``config`` (TOML → frozen dataclasses), ``logging`` (JSON lines),
``telemetry`` (crash-safe MCAP log), ``health`` (atomic JSON health file).

Import the submodules directly; this package imports nothing, to keep start-up light.
"""
