"""``jetbridge deploy install|uninstall``: a daemon as a systemd service on the robot computer.

``jetbridge deploy install --robot mwor|quad|sphere|lanes|track [--root DIR] [--user NAME] [--dry-run]``
writes, under ``--root`` (default ``/``; a staging tree for an image or a test):

* ``etc/systemd/system/jetbridge-<robot>.service``: ``Type=notify`` with ``WatchdogSec=`` (the
  daemon's loop pings; :mod:`onboard.runtime.lifecycle`), ``Restart=on-failure`` within a start
  limit, SCHED_FIFO at the priority of the daemon's ``[realtime]`` table for the control daemons
  (``LimitRTPRIO``/``LimitMEMLOCK`` so the daemon's own ``apply_realtime`` succeeds too), normal
  priority with ``CPUWeight``/``Nice`` for perception, resource limits, and hardening: the file
  system read-only but for the unit's log folder (``/var/log/jetbridge/<robot>``) and health
  folder (``/run/jetbridge/<robot>``), a dedicated user in ``dialout``;
* ``etc/jetbridge/<robot>.toml``: the shipped example configuration with the robot's endpoints
  (the stable device names below) and its outputs in those two folders, validated by loading it
  with the daemon's configuration type;
* ``etc/udev/rules.d/70-jetbridge-<robot>.rules``: ``/dev/opencr`` (USB 0483:5740) and
  ``/dev/rplidar`` (CP2102, 10c4:ea60) for the Mecanum base, ``/dev/flightcontroller`` for the
  quadrotor;
* ``etc/systemd/network/80-jetbridge-can0.network``: SocketCAN ``can0`` at 1 Mbit/s (sphere);
* ``etc/sysusers.d/jetbridge-<user>.conf``: the user (``systemd-sysusers`` creates it);
* ``var/lib/jetbridge/runtime/<robot>.json`` (a daemon that runs a model: lanes): the runtime chosen
  on this machine by ``jetbridge bench --select --quick`` for the model its configuration names,
  which is written into that configuration (model, engine, threads, providers, and ``[metrics]
  runtime_choice``); ``--no-select`` keeps the example's settings;
* ``var/lib/jetbridge/deploy-manifest.json``: every file and folder it wrote, with its SHA-256.

``--dry-run`` prints every file and writes nothing (and says what selection it would run).
``jetbridge deploy uninstall [--robot R]`` removes what install wrote for R (every robot when none
is named), and the folders it made once they are empty; a file edited since install is kept and
named. Install refuses a file it did not write, and one edited since it wrote it (unless
``--force``). Exit status 0, or 2 with the reason.
docs/deploy.md describes each file and the steps on the robot.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib
import json
import math
import os
import re
import shutil
import sys
import time
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path, PurePosixPath
from typing import Any

from onboard.runtime.config import ConfigError, config_from_dict
from onboard.runtime.realtime import RealtimeConfig

EXIT_OK, EXIT_ERROR = 0, 2
MANIFEST = PurePosixPath("var/lib/jetbridge/deploy-manifest.json")
CONFIG_DIR = PurePosixPath("/etc/jetbridge")
LOG_DIR = PurePosixPath("/var/log/jetbridge")
RUN_DIR = PurePosixPath("/run/jetbridge")
DEFAULT_USER = "jetbridge"
#: The groups of the service user (every robot's: the file is shared): serial ports, cameras.
SERVICE_GROUPS = ("dialout", "video")
_USER_RE = re.compile(r"^[a-z_][a-z0-9_-]{0,30}$")


class DeployError(Exception):
    """A problem reported as one line and exit status 2."""


# ------------------------------------------------------------------------------------ the robots
@dataclass(frozen=True)
class UdevDevice:
    """A stable device name: ``/dev/<symlink>`` for the tty that ``match`` selects (udev keys)."""

    symlink: str
    match: str
    comment: str


@dataclass(frozen=True)
class Profile:
    """What differs between the robots' services.

    ``endpoints``: (table, key, value, always) set in the configuration (``always`` False: only
    when the example has that table); ``control``: SCHED_FIFO (the ``[realtime]`` priority) or
    perception at ``nice``/``cpu_weight``; ``watchdog_s``/``stop_timeout_s``: from the validated
    configuration (s); ``groups``: supplementary groups; ``address_families``: sockets it may open.
    """

    robot: str
    description: str
    control: bool
    watchdog_s: Callable[[Any], float]
    stop_timeout_s: Callable[[Any], float]
    endpoints: tuple[tuple[str, str, Any, bool], ...] = ()
    udev: tuple[UdevDevice, ...] = ()
    devices: tuple[str, ...] = ()  # systemd device units waited for (After=/Wants=)
    can_network: bool = False
    groups: tuple[str, ...] = ("dialout",)
    address_families: tuple[str, ...] = ("AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK")
    memory_max: str = "1G"
    tasks_max: int = 128
    nice: int = 0
    cpu_weight: int = 100


OPENCR = UdevDevice("opencr", 'SUBSYSTEM=="tty", ATTRS{idVendor}=="0483", ATTRS{idProduct}=="5740"',
                    "OpenCR 1.0 (STM32 virtual COM port, USB 0483:5740); ModemManager kept off it")
RPLIDAR = UdevDevice("rplidar", 'SUBSYSTEM=="tty", ATTRS{idVendor}=="10c4", ATTRS{idProduct}=="ea60"',
                     "RPLIDAR A1/A2 (its Silicon Labs CP2102 USB-UART, 10c4:ea60)")
FLIGHT_CONTROLLER = UdevDevice(
    "flightcontroller", 'SUBSYSTEM=="tty", KERNEL=="ttyTHS2"',
    "the flight controller's TELEM2 on the Jetson TX2's UART1 (J21 pins 8 TX, 10 RX: /dev/ttyTHS2, 921600 "
    "baud).\n# Over USB instead (PX4's FMU, 26ac:*), replace the match by: SUBSYSTEM==\"tty\", "
    "ATTRS{idVendor}==\"26ac\"")
_SLACK_S = 10.0


ROBOTS: dict[str, Profile] = {
    "mwor": Profile(
        "mwor", "Mecanum base: OpenCR link, odometry, PI trajectory tracking", control=True,
        watchdog_s=lambda cfg: 2.0, stop_timeout_s=lambda cfg: 15.0,
        endpoints=(("opencr", "port", "/dev/opencr", True), ("lidar", "port", "/dev/rplidar", False)),
        udev=(OPENCR, RPLIDAR), devices=("dev-opencr.device",), memory_max="2G"),
    "quad": Profile(
        "quad", "quadrotor: MAVLink link to the flight controller, the mission in offboard", control=True,
        watchdog_s=lambda cfg: 3.0,
        stop_timeout_s=lambda cfg: math.ceil(cfg.flight.land_timeout_s
                                             + cfg.link.command_timeout_s * cfg.link.command_retries + _SLACK_S),
        endpoints=(("link", "connection", "/dev/flightcontroller,921600", True),),
        udev=(FLIGHT_CONTROLLER,), devices=("dev-flightcontroller.device",)),
    "sphere": Profile(
        "sphere", "spherical robot: CAN motor controllers and IMU, fuzzy motion and balance control", control=True,
        watchdog_s=lambda cfg: 2.0, stop_timeout_s=lambda cfg: math.ceil(cfg.control.stop_s + _SLACK_S),
        endpoints=(("can", "interface", "socketcan", True), ("can", "channel", "can0", True)),
        devices=("sys-subsystem-net-devices-can0.device",), can_network=True,
        address_families=("AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK", "AF_CAN")),
    "lanes": Profile(
        "lanes", "lane detection: camera or video to lane geometry and departure warnings", control=False,
        watchdog_s=lambda cfg: math.ceil(max(5.0, cfg.source.frame_timeout_s + 2.0)),
        stop_timeout_s=lambda cfg: 15.0, groups=("video",), memory_max="2G", nice=10, cpu_weight=50),
    "track": Profile(
        "track", "object tracking: camera or video to the target's box per frame", control=False,
        watchdog_s=lambda cfg: math.ceil(max(5.0, cfg.source.frame_timeout_s + 2.0)),
        stop_timeout_s=lambda cfg: 15.0, groups=("video",), memory_max="2G", nice=10, cpu_weight=50),
}


# ------------------------------------------------------------------------------------ rendering
@dataclass(frozen=True)
class Plan:
    """What install writes for one robot: relative path (POSIX) → text, and the loaded config."""

    robot: str
    files: dict[str, str]
    config: Any


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return json.dumps(str(v), ensure_ascii=False)


_TABLE = re.compile(r"^\s*\[\s*([A-Za-z0-9_.-]+)\s*\]\s*(#.*)?$")


def set_toml_value(text: str, table: str, key: str, value: Any, note: str = "set by jetbridge deploy") -> str:
    """``text`` with ``key = value`` in top-level ``[table]`` (the line replaced, or added; the table
    appended when absent). Only single-line values are replaced."""
    lines = text.splitlines()
    line_out = f"{key} = {_toml_value(value)}  # {note}"
    start = next((i for i, ln in enumerate(lines) if (m := _TABLE.match(ln)) and m.group(1) == table), None)
    if start is None:
        return text.rstrip("\n") + f"\n\n[{table}]\n{line_out}\n"
    end = next((j for j in range(start + 1, len(lines)) if lines[j].lstrip().startswith("[")), len(lines))
    key_re = re.compile(rf"^\s*{re.escape(key)}\s*=")
    for j in range(start + 1, end):
        if key_re.match(lines[j]):
            lines[j] = line_out
            return "\n".join(lines) + "\n"
    at = end
    while at > start + 1 and not lines[at - 1].strip():
        at -= 1
    lines.insert(at, line_out)
    return "\n".join(lines) + "\n"


def example_text(robot: str) -> str:
    """The shipped example configuration of ``robot`` (package data, the same as docs/examples)."""
    return resources.files("onboard.deploy").joinpath("examples", f"{robot}.toml").read_text(encoding="utf-8")


def config_type(robot: str) -> type[Any]:
    """The configuration dataclass of ``robot``'s daemon."""
    from onboard.cli import DAEMONS
    from onboard.runtime.lifecycle import LifecycleDaemon

    module = importlib.import_module(DAEMONS[robot][0])
    for obj in vars(module).values():
        if isinstance(obj, type) and issubclass(obj, LifecycleDaemon) and obj.name == robot:
            return obj.config_type
    raise DeployError(f"{DAEMONS[robot][0]} has no daemon named {robot!r}")


def _load(text: str, robot: str, source: str) -> Any:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DeployError(f"{source}: TOML syntax error: {exc}") from exc
    try:
        return config_from_dict(data, config_type(robot), source, base_dir=Path(str(CONFIG_DIR)))
    except ConfigError as exc:
        raise DeployError(f"the {robot} configuration does not validate:\n{exc}") from exc


def robot_config_text(robot: str) -> tuple[str, Any]:
    """The configuration installed for ``robot`` and the validated object it loads into."""
    profile = ROBOTS[robot]
    dest = f"{CONFIG_DIR}/{robot}.toml"
    text = example_text(robot)
    example = _load(text, robot, f"the shipped example {robot}.toml")
    present = tomllib.loads(text)
    wanted: list[tuple[str, str, Any]] = [(t, k, v) for t, k, v, always in profile.endpoints
                                          if always or t in present]
    out = getattr(example, "output", None)
    if out is not None:
        for f in dataclasses.fields(out):
            value = getattr(out, f.name)
            if f.name == "health":
                wanted.append(("output", "health", f"{RUN_DIR}/{robot}/health.json"))
            elif isinstance(value, Path):
                wanted.append(("output", f.name, f"{LOG_DIR}/{robot}/{value.name}"))
    rt = getattr(example, "realtime", None)
    if profile.control:
        if not isinstance(rt, RealtimeConfig):
            raise DeployError(f"the {robot} daemon has no [realtime] table; its unit cannot run it under SCHED_FIFO")
        wanted += [("realtime", "policy", "fifo"), ("realtime", "priority", rt.priority)]
    for table, key, value in wanted:
        text = set_toml_value(text, table, key, value)
    data = tomllib.loads(text)
    for table, key, value in wanted:  # the edit landed where it was meant to
        if data.get(table, {}).get(key) != value:
            raise DeployError(f"could not set {table}.{key} in the {robot} example")
    header = (f"# {dest}: the {robot} daemon's configuration, installed by `jetbridge deploy install` from the\n"
              "# shipped example. The endpoints (the udev rules' stable device names) and the outputs (the\n"
              "# only folders the service may write) are set for the robot"
              + (", and [realtime] matches the unit's\n# CPUSchedulingPolicy/Priority" if profile.control else "")
              + ". Edit the rest and restart the service (docs/deploy.md).\n\n")
    text = header + text
    return text, _load(text, robot, dest)


def _unit(profile: Profile, cfg: Any, jetbridge: str, user: str) -> str:
    robot = profile.robot
    after = ["network.target", *profile.devices]
    if profile.can_network:
        after.append("systemd-networkd.service")
    service = [
        "Type=notify",
        "NotifyAccess=main",
        f"ExecStart={jetbridge} daemon {robot} --config {CONFIG_DIR}/{robot}.toml --log-format json",
        "# the loop pings after each step; a stalled step stops the pings (docs/deploy.md)",
        f"WatchdogSec={profile.watchdog_s(cfg):g}s",
        "TimeoutStartSec=60s",
        f"TimeoutStopSec={profile.stop_timeout_s(cfg):g}s",
        "Restart=on-failure",
        "RestartSec=2s",
        "",
        f"User={user}",
        f"Group={user}",
        f"SupplementaryGroups={' '.join(profile.groups)}",
        "Environment=PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1",
        "UMask=0022",
        "",
    ]
    if profile.control:
        rt: RealtimeConfig = cfg.realtime
        service += [
            f"# real time: SCHED_FIFO from the start, the same priority as [realtime] in {robot}.toml, whose",
            "# apply_realtime (every thread, mlockall) the limits allow without CAP_SYS_NICE",
            "CPUSchedulingPolicy=fifo",
            f"CPUSchedulingPriority={rt.priority}",
            "CPUSchedulingResetOnFork=yes",
            f"LimitRTPRIO={rt.priority}",
            "LimitMEMLOCK=infinity",
        ]
    else:
        service += [
            "# perception: normal priority, yielding to the control daemons and the system",
            f"Nice={profile.nice}",
            f"CPUWeight={profile.cpu_weight}",
            "RestrictRealtime=yes",
        ]
    service += [
        f"MemoryMax={profile.memory_max}",
        f"TasksMax={profile.tasks_max}",
        "LimitNOFILE=4096",
        "",
        "# outputs: telemetry and logs, the health file; the only folders it may write",
        f"LogsDirectory=jetbridge/{robot}",
        f"RuntimeDirectory=jetbridge/{robot}",
        "RuntimeDirectoryPreserve=yes",
        f"ReadWritePaths=-{LOG_DIR}/{robot} -{RUN_DIR}/{robot}",
        "",
        "ProtectSystem=strict",
        "ProtectHome=yes",
        "PrivateTmp=yes",
        "NoNewPrivileges=yes",
        "CapabilityBoundingSet=",
        "ProtectKernelTunables=yes",
        "ProtectKernelModules=yes",
        "ProtectKernelLogs=yes",
        "ProtectControlGroups=yes",
        "ProtectClock=yes",
        "ProtectHostname=yes",
        "RestrictSUIDSGID=yes",
        "RestrictNamespaces=yes",
        "LockPersonality=yes",
        f"RestrictAddressFamilies={' '.join(profile.address_families)}",
    ]
    return "\n".join([
        f"# jetbridge-{robot}.service: written by `jetbridge deploy install --robot {robot}` (docs/deploy.md)",
        "[Unit]",
        f"Description=jetbridge {robot} daemon ({profile.description})",
        f"After={' '.join(after)}",
        *([f"Wants={' '.join(profile.devices)}"] if profile.devices else []),
        "StartLimitIntervalSec=120s",
        "StartLimitBurst=5",
        "",
        "[Service]",
        *service,
        "",
        "[Install]",
        "WantedBy=multi-user.target",
        "",
    ])


def _udev(profile: Profile) -> str:
    lines = [f"# Stable device names for the {profile.robot} daemon, written by `jetbridge deploy install`.",
             "# Several devices of one kind: add ATTRS{serial}==\"...\" (udevadm info -a -n /dev/ttyACM0).", ""]
    for dev in profile.udev:
        extra = ', ENV{ID_MM_DEVICE_IGNORE}="1"' if dev.symlink == "opencr" else ""
        lines += [f"# {dev.comment}",
                  f'{dev.match}, SYMLINK+="{dev.symlink}", GROUP="dialout", MODE="0660", TAG+="systemd"{extra}', ""]
    return "\n".join(lines)


CAN_NETWORK = """\
# SocketCAN can0 at 1 Mbit/s for the sphere daemon (systemd-networkd), written by `jetbridge deploy install`.
# A Jetson's built-in controller (mttcan) needs its modules and pinmux first: docs/deploy.md.
[Match]
Name=can0

[Link]
RequiredForOnline=no

[CAN]
BitRate=1M
# leave bus-off by itself after 100 ms (the daemon sees the lost bus and exits; systemd restarts it)
RestartSec=100ms
"""


def _sysusers(user: str, groups: Sequence[str]) -> str:
    return "\n".join([
        "# The user of the jetbridge daemons, written by `jetbridge deploy install`; `systemd-sysusers` creates it.",
        f'u {user} - "jetbridge robot daemons" - -',
        *(f"m {user} {g}" for g in groups),
        "",
    ])


def resolve_jetbridge() -> str:
    """The absolute path of this install's ``jetbridge`` command (the units' ExecStart)."""
    found = shutil.which("jetbridge", path=str(Path(sys.executable).parent)) or shutil.which("jetbridge")
    if found is None:
        raise DeployError("cannot find the jetbridge command of this install; give it with --jetbridge PATH")
    return str(Path(found).absolute())


def plan(robot: str, *, user: str = DEFAULT_USER, jetbridge: str | None = None) -> Plan:
    """Every file install writes for ``robot``, rendered and validated."""
    if robot not in ROBOTS:
        raise DeployError(f"unknown robot {robot!r}; one of {', '.join(ROBOTS)}")
    if not _USER_RE.match(user):
        raise DeployError(f"{user!r} is not a valid user name (lower case, digits, _ and -, at most 31)")
    exe = jetbridge if jetbridge is not None else resolve_jetbridge()
    if not os.path.isabs(exe):
        raise DeployError(f"--jetbridge must be an absolute path, got {exe!r}")
    profile = ROBOTS[robot]
    text, cfg = robot_config_text(robot)
    files = {
        f"etc/systemd/system/jetbridge-{robot}.service": _unit(profile, cfg, exe, user),
        f"etc/jetbridge/{robot}.toml": text,
        f"etc/sysusers.d/jetbridge-{user}.conf": _sysusers(user, SERVICE_GROUPS),
    }
    if profile.udev:
        files[f"etc/udev/rules.d/70-jetbridge-{robot}.rules"] = _udev(profile)
    if profile.can_network:
        files["etc/systemd/network/80-jetbridge-can0.network"] = CAN_NETWORK
    return Plan(robot, files, cfg)


# ------------------------------------------------------------------------------------ the manifest
def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _read_manifest(root: Path) -> dict[str, Any]:
    path = root / MANIFEST
    if not path.exists():
        return {"version": 1, "files": {}, "dirs": {}}
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DeployError(f"cannot read the manifest {path}: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("version") != 1:
        raise DeployError(f"{path} is not a jetbridge deploy manifest (version 1)")
    doc.setdefault("files", {})
    doc.setdefault("dirs", {})
    return doc


def _write_atomic(path: Path, data: bytes, mode: int = 0o644) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
    os.chmod(tmp, mode)
    os.replace(tmp, path)


def _write_manifest(root: Path, doc: Mapping[str, Any]) -> None:
    _write_atomic(root / MANIFEST, (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode())


def _check_root(root: Path) -> None:
    if not root.is_dir():
        raise DeployError(f"cannot install under {root}: " + ("not a folder" if root.exists() else "no such folder"))
    if not os.access(root, os.W_OK | os.X_OK):
        raise DeployError(f"cannot install under {root}: not writable (run as root, or give another --root)")


RUNTIME_DIR = PurePosixPath("var/lib/jetbridge/runtime")


def runtime_choice_file(robot: str) -> PurePosixPath | None:
    """Where install writes the runtime choice of ``robot`` (relative to the root); None when its
    daemon runs no model."""
    from onboard.commands.bench import MODEL_TABLES

    return RUNTIME_DIR / f"{robot}.json" if robot in MODEL_TABLES else None


def _selection_plan(p: Plan) -> tuple[str, Any]:
    """The ``jetbridge bench --select`` command install runs for ``p`` and its quick settings."""
    from onboard.commands.bench import SelectCommandError, configured_model
    from onboard.runtime import select_runtime as sr

    try:
        model = configured_model(p.files[f"etc/jetbridge/{p.robot}.toml"], p.robot,
                                 f"{CONFIG_DIR}/{p.robot}.toml", Path(str(CONFIG_DIR)))
    except SelectCommandError as exc:
        raise DeployError(str(exc)) from exc
    return f"jetbridge bench --select --quick --models {model}", sr.quick(sr.SelectSettings(models=(model,)))


def _describe_selection(p: Plan, choice: PurePosixPath) -> str:
    """What install would measure for ``p`` (a dry run's account; nothing is run)."""
    import onnxruntime as ort

    from onboard.runtime import select_runtime as sr
    from onboard.runtime.models import Manifest, ModelError

    command, settings = _selection_plan(p)
    try:
        groups = sr.model_groups(Manifest.load(), settings.models)
    except ModelError as exc:
        raise DeployError(str(exc)) from exc
    available = ort.get_available_providers()
    specs = [s for _, members in groups for s, why in sr.candidate_specs(members, settings, available) if why is None]
    per = settings.warmup + settings.iterations + settings.agreement_frames
    return (f"# would run `{command}`: {len(specs)} candidates here ({', '.join(s.label() for s in specs)}), "
            f"{per} inferences each; then write the fastest that agrees into etc/jetbridge/{p.robot}.toml "
            f"([{p.robot}] model, engine, threads, providers; [metrics] runtime_choice) and its figures into "
            f"{choice}. Not run in a dry run; --no-select skips it.")


def _with_runtime_choice(p: Plan, choice: PurePosixPath, stream: Any) -> Plan:
    """``p`` with the runtime chosen on this machine written into its configuration, and the choice
    file added; ``p`` itself (and a warning) when the selection fails."""
    from onboard.commands import bench
    from onboard.runtime import select_runtime as sr
    from onboard.runtime.models import Manifest, ModelError

    rel = f"etc/jetbridge/{p.robot}.toml"
    dest = f"{CONFIG_DIR}/{p.robot}.toml"
    command, settings = _selection_plan(p)
    started = time.monotonic()
    try:
        manifest = Manifest.load()
        selections = sr.run_selection(settings, manifest,
                                      progress=lambda msg: print(msg, file=sys.stderr, flush=True))
        document = sr.choice_document(selections, settings, command)
        text, cfg = bench.apply_choice(p.files[rel], p.robot, selections, manifest, f"/{choice}", dest,
                                       Path(str(CONFIG_DIR)))
    except (sr.SelectionError, ModelError, bench.SelectCommandError) as exc:
        print(f"jetbridge deploy: warning: the runtime selection failed, {dest} keeps the example's model "
              f"settings: {exc}", file=sys.stderr)
        return p
    print(sr.format_table(selections), file=stream)
    print(f"runtime: {document['summary']} (`{command}`, {time.monotonic() - started:.1f} s)", file=stream)
    return Plan(p.robot, {**p.files, rel: text, str(choice): bench.choice_json(document)}, cfg)


def install(robot: str, root: Path, *, user: str = DEFAULT_USER, jetbridge: str | None = None,
            dry_run: bool = False, force: bool = False, out: Any = None, select_runtime: bool = False) -> list[str]:
    """Write ``robot``'s files under ``root`` (or print them with ``dry_run``); the paths written.

    ``select_runtime``: for a daemon that runs a model, first measure its runtimes here and write
    the fastest that agrees into its configuration, with the choice file (a dry run only says so).
    """
    stream = out if out is not None else sys.stdout
    p = plan(robot, user=user, jetbridge=jetbridge)
    choice = runtime_choice_file(robot) if select_runtime else None
    if dry_run:
        for rel, text in p.files.items():
            print(f"# ===== {root / rel}", file=stream)
            print(text, file=stream)
        if choice is not None:
            print(f"# ===== {root / choice} (the runtime choice)", file=stream)
            print(_describe_selection(p, choice), file=stream)
        print(f"# ===== {root / MANIFEST} (the list of these files, for uninstall)", file=stream)
        return []
    _check_root(root)
    manifest = _read_manifest(root)
    targets = {**p.files, **({str(choice): ""} if choice is not None else {})}
    for rel, text in targets.items():
        target = root / rel
        entry = manifest["files"].get(rel)
        if target.is_symlink() or (target.exists() and not target.is_file()):
            raise DeployError(f"{target} exists and is not a plain file")
        if not target.exists():
            continue
        current = _sha(target.read_bytes())
        if entry is None:
            raise DeployError(f"{target} exists and was not written by jetbridge deploy; move it away first")
        if current != entry["sha256"] and current != _sha(text.encode()) and not force:
            raise DeployError(f"{target} was edited since jetbridge deploy wrote it; keep a copy and use --force")
    if choice is not None:
        p = _with_runtime_choice(p, choice, stream)
    written: list[str] = []
    made_dirs: list[str] = []
    try:
        for rel in [*p.files, str(MANIFEST)]:
            for parent in reversed(PurePosixPath(rel).parents[:-1]):
                d = root / parent
                if not d.exists():
                    d.mkdir()
                    made_dirs.append(str(parent))
        for rel, text in p.files.items():
            _write_atomic(root / rel, text.encode())
            written.append(rel)
    except OSError as exc:
        raise DeployError(f"cannot write under {root}: {exc}") from exc
    for rel, text in p.files.items():
        entry = manifest["files"].setdefault(rel, {"robots": []})
        entry["sha256"] = _sha(text.encode())
        entry["robots"] = sorted({*entry["robots"], robot})
    # the folders it made (never one that was there) belong to every robot with a file below them
    ancestors = {str(parent) for rel in [*p.files, str(MANIFEST)] for parent in PurePosixPath(rel).parents[:-1]}
    for d in sorted(ancestors):
        if d in made_dirs or d in manifest["dirs"]:
            manifest["dirs"][d] = sorted({*manifest["dirs"].get(d, []), robot})
    try:
        _write_manifest(root, manifest)
    except OSError as exc:
        raise DeployError(f"cannot write the manifest under {root}: {exc}") from exc
    return written


def uninstall(root: Path, robots: Sequence[str] | None = None, *, dry_run: bool = False,
              out: Any = None) -> tuple[list[str], list[str]]:
    """Remove what install wrote for ``robots`` (None: every robot); (removed, kept because edited)."""
    stream = out if out is not None else sys.stdout
    manifest = _read_manifest(root)
    installed = sorted({r for e in manifest["files"].values() for r in e["robots"]})
    chosen = installed if robots is None else list(robots)
    for r in chosen:
        if r not in ROBOTS:
            raise DeployError(f"unknown robot {r!r}; one of {', '.join(ROBOTS)}")
        if r not in installed:
            raise DeployError(f"{r} is not installed under {root}")
    removed: list[str] = []
    kept: list[str] = []
    for rel, entry in sorted(manifest["files"].items()):
        owners = [r for r in entry["robots"] if r not in chosen]
        if owners:
            entry["robots"] = owners
            continue
        target = root / rel
        if target.is_file():
            if _sha(target.read_bytes()) != entry["sha256"]:
                kept.append(rel)
            elif dry_run:
                removed.append(rel)
            else:
                try:
                    target.unlink()
                except OSError as exc:
                    raise DeployError(f"cannot remove {target}: {exc}") from exc
                removed.append(rel)
        entry["robots"] = []
    # an edited file stays listed (no robot): install then asks for --force rather than calling it foreign
    manifest["files"] = {k: v for k, v in manifest["files"].items() if v["robots"] or k in kept}
    for d in list(manifest["dirs"]):
        manifest["dirs"][d] = [r for r in manifest["dirs"][d] if r not in chosen]
    if dry_run:
        for rel in removed:
            print(f"would remove {root / rel}", file=stream)
        for rel in kept:
            print(f"would keep {root / rel} (edited since install)", file=stream)
        return removed, kept
    if manifest["files"] or kept:
        _write_manifest(root, manifest)
    else:
        (root / MANIFEST).unlink(missing_ok=True)
        removed.append(str(MANIFEST))
    for d in sorted((d for d, owners in manifest["dirs"].items() if not owners), key=lambda s: -s.count("/")):
        path = root / d
        try:
            path.rmdir()
        except OSError:  # not empty: something else lives there now
            continue
        del manifest["dirs"][d]
    if manifest["files"] or kept:
        _write_manifest(root, manifest)
    return removed, kept


# ------------------------------------------------------------------------------------ the command
def _next_steps(robot: str, root: Path) -> str:
    p = ROBOTS[robot]
    steps = ["systemd-sysusers"]
    if p.udev:
        steps.append("udevadm control --reload && udevadm trigger")
    if p.can_network:
        steps.append("systemctl enable --now systemd-networkd && networkctl reload")
    steps += ["systemctl daemon-reload", f"systemctl enable --now jetbridge-{robot}.service"]
    where = "" if str(root) == "/" else f" (on the robot, once {root} is its root)"
    return f"next{where}: " + "; ".join(steps)


def _run(args: argparse.Namespace) -> int:
    root = Path(args.root)
    try:
        if args.deploy_action == "install":
            if args.jetbridge is None:
                exe = resolve_jetbridge()
                if exe.startswith(("/home/", "/root/")):
                    print(f"jetbridge deploy: warning: {exe} is under a home folder, which ProtectHome=yes hides "
                          "from the service; install jetbridge elsewhere (e.g. /opt/jetbridge)", file=sys.stderr)
            written = install(args.robot, root, user=args.user, jetbridge=args.jetbridge, dry_run=args.dry_run,
                              force=args.force, select_runtime=not args.no_select)
            if not args.dry_run:
                for rel in written:
                    print(f"wrote {root / rel}")
                print(_next_steps(args.robot, root))
        else:
            removed, kept = uninstall(root, [args.robot] if args.robot else None, dry_run=args.dry_run)
            if not args.dry_run:
                for rel in removed:
                    print(f"removed {root / rel}")
                for rel in kept:
                    print(f"kept {root / rel} (edited since install)")
    except DeployError as exc:
        print(f"jetbridge deploy: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    return EXIT_OK


def register(subparsers: argparse._SubParsersAction) -> None:
    """``jetbridge deploy install|uninstall``."""
    parser = subparsers.add_parser(
        "deploy", help="install a daemon as a systemd service (unit, config, udev rules, CAN), or remove it",
        description="Write a daemon's systemd unit (Type=notify with a watchdog, real-time scheduling, "
        "hardening), its configuration, the udev rules and the CAN network file under --root, and "
        "a manifest so that uninstall removes exactly those. Details: docs/deploy.md.")
    actions = parser.add_subparsers(dest="deploy_action", metavar="ACTION", required=True)
    inst = actions.add_parser("install", help="write the files of one robot's daemon",
                              description="Write the unit, configuration, udev rules and network file of one "
                              "robot's daemon under --root, and record them in its manifest.")
    inst.add_argument("--robot", required=True, choices=sorted(ROBOTS), help="which daemon")
    inst.add_argument("--user", default=DEFAULT_USER, help=f"the service's user (default: {DEFAULT_USER})")
    inst.add_argument("--jetbridge", metavar="PATH",
                      help="the jetbridge command the unit runs (default: the one of this install)")
    inst.add_argument("--force", action="store_true", help="overwrite files it wrote even when edited since")
    inst.add_argument("--no-select", action="store_true",
                      help="lanes: do not measure the model's runtimes here (`jetbridge bench --select --quick`, "
                      "a few seconds to a minute); keep the example's engine, threads and providers")
    un = actions.add_parser("uninstall", help="remove what install wrote",
                            description="Remove the files install wrote (for one robot, or all) and the folders "
                            "it made once empty; files edited since install are kept and named.")
    un.add_argument("--robot", choices=sorted(ROBOTS), help="which daemon (default: every installed one)")
    for sub in (inst, un):
        sub.add_argument("--root", default="/", metavar="DIR", help="the file system root (default: /)")
        sub.add_argument("--dry-run", action="store_true", help="print what it would write or remove; change nothing")
        sub.set_defaults(func=_run)
