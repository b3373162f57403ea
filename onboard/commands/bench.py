"""``jetbridge bench``: per-frame latency and memory of the manifest's models and pipelines; with
``--select``, the fastest runtime that agrees with each model's fp32 reference on this machine
(``onboard.runtime.select_runtime``), written into daemon configurations with ``--write-config``."""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import sys
import time
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from core.jsonutil import to_jsonable
from onboard.runtime.config import ConfigError, config_from_dict
from onboard.runtime.models import ENGINES, PROVIDER_ALIASES, Manifest, ModelError, default_models_dir

DESCRIPTION = """\
Time every model of the manifest (or those named with --models) per frame, alone and as a
whole pipeline, for each execution provider and intra-op thread count; print a table and,
with --out DIR, write DIR/bench.json (machine, settings, every figure) and DIR/bench.md
(a markdown table for docs/benchmarks.md). Progress goes to stderr.

Rows:
  model     LoadedModel.run on random inputs of the manifest's input shapes and dtypes
            (fixed seed; a symbolic axis is taken as 1). Every model has one.
  pipeline  semantic segmentation models only: a 360×480 RGB frame (synthetic, or --image)
            → Segmenter.preprocess → infer → postprocess to a class map at the frame's size.
  skipped   the provider is not in this onnxruntime build (or the session fell back to another).
  error     the model could not be loaded or run (the reason is in the note); exit status 1.

--select: each model's candidates (precision variants of the manifest, onnxruntime on every
execution provider present, and OpenCV's DNN engine, at 1, 2 and all cores' threads) are
compared with the fp32 model in onnxruntime on fixed inputs and timed; the fastest p50 that
agrees is chosen. One row per candidate, then the choice per model; the choice file (JSON:
machine, versions, date, every candidate's figures) goes to --choice-out; --write-config writes
the chosen model, engine, threads and providers into daemon configurations (docs/models.md,
"Choosing the runtime")."""

EPILOG = """\
Figures (after --warmup untimed frames; each frame timed with time.perf_counter_ns):
  p50/p95/p99 ms  latency percentiles of one frame, numpy's linear definition (the value at the
                  fractional index (n-1)·q/100 of the sorted samples, interpolated)
  mean ms, fps    mean latency; frames/s = 1000 / mean ms, the rate of a loop doing nothing else
  pre/infer/post  pipeline stages, p50 ms each (pre: resize + normalise; post: resize the
                  probabilities to the frame + arg-max); OpenCV keeps its own thread setting
  vs base         speed ratio of a variant (e.g. int8) to its manifest "variant_of" base at the
                  same provider, threads and row kind: base p50 / variant p50 (> 1: faster); a
                  named variant brings its base into the run
  load ms         load_model: SHA-256 check, session creation and graph signature check
  RSS +load/+run  resident memory added by creating the session, and since then by the runs, MiB
                  (psutil when installed, else /proc/self/statm); memory freed by an earlier
                  session may be reused, so a later row's +load can understate its session
  peak RSS MiB    the process's peak resident memory (getrusage ru_maxrss) at the end of the row;
                  it never decreases, so it covers every row measured before it

Threads are onnxruntime intra-op threads (inter-op: 1). GPU providers time host arrays in and
out, as the onboard code uses them; "tensorrt" sessions hand unsupported nodes to CUDA and
build their engine during the warm-up, so give them --warmup of at least 1.

Agreement (--select): class scores (segmentation) by label agreement, the share of pixels whose
arg-max class is the reference's (>= --min-label-agreement, 0.99); every output of an fp32
candidate also by max |delta| / the reference's range (<= --max-relative-error, 1e-3); an int8
candidate by label agreement alone (its other outputs within 0.05). --quick: 2 warm-up and 10
timed inferences per candidate, 2 inputs compared (what `jetbridge deploy install` runs).

Exit status: 0; 1 if any row failed (--select: a model none of whose candidates agrees); 2 for
bad options, an unknown model, or an unreadable manifest, image or configuration."""


def _number(cast: type, minimum: float, strict: bool, what: str) -> Callable[[str], float]:
    """An argparse type: ``cast(text)``, finite, and above (``strict``) or at least ``minimum``."""

    def parse(text: str) -> float:
        try:
            value = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if not math.isfinite(value) or value < minimum or (strict and value == minimum):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {minimum:g}, got {text}")
        return value

    return parse


_positive_int = _number(int, 0, True, "an integer")
_non_negative_int = _number(int, 0, False, "an integer")
_positive_float = _number(float, 0.0, True, "a number")


def command_line(args: argparse.Namespace) -> str:
    """The ``jetbridge bench`` command that repeats this run, every setting spelled out."""
    if args.select:
        return select_command_line(args)
    parts = ["jetbridge", "bench"]
    if args.models:
        parts += ["--models", *args.models]
    if args.manifest is not None:
        parts += ["--manifest", str(args.manifest)]
    parts += ["--providers", *args.providers, "--threads", *map(str, args.threads), "--warmup", str(args.warmup)]
    parts += ["--seconds", f"{args.seconds:g}"] if args.seconds is not None else ["--iterations", str(args.iterations)]
    if args.image is not None:
        parts += ["--image", str(args.image)]
    if args.seed != 0:
        parts += ["--seed", str(args.seed)]
    if args.graph_optimization != "all":
        parts += ["--graph-optimization", args.graph_optimization]
    if args.no_pipelines:
        parts.append("--no-pipelines")
    if args.out is not None:
        parts += ["--out", str(args.out)]
    return shlex.join(parts)


def _progress(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


#: Defaults of the plain bench for the options --select gives its own defaults.
_PLAIN_DEFAULTS = {"providers": ["cpu"], "threads": [1, 2], "warmup": 10, "iterations": 100}
_SELECT_ONLY = ("quick", "write_config", "choice_out", "engines", "min_label_agreement", "max_relative_error",
                "agreement_frames")
_BENCH_ONLY = {"image": "--image", "out": "--out", "no_pipelines": "--no-pipelines"}


def _run(args: argparse.Namespace) -> int:
    if args.select:
        return _run_select(args)
    given = [f"--{name.replace('_', '-')}" for name in _SELECT_ONLY if getattr(args, name) not in (None, False)]
    if given:
        print(f"jetbridge bench: error: {', '.join(given)} only go with --select", file=sys.stderr)
        return 2
    for name, value in _PLAIN_DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    return _run_bench(args)


def _run_bench(args: argparse.Namespace) -> int:
    from onboard.runtime import bench_models as bm

    try:
        settings = bm.BenchSettings(
            models=tuple(args.models or ()), providers=tuple(args.providers), threads=tuple(args.threads),
            warmup=args.warmup, iterations=args.iterations, seconds=args.seconds, image=args.image,
            seed=args.seed, graph_optimization=args.graph_optimization, pipelines=not args.no_pipelines)
    except ValueError as exc:
        print(f"jetbridge bench: error: {exc}", file=sys.stderr)
        return 2
    try:
        manifest = Manifest.load(args.manifest)
        bm.select_models(manifest, settings.models)  # unknown names fail before anything is timed
        if settings.image is not None:
            bm.load_image(settings.image)
    except (ModelError, ValueError) as exc:
        print(f"jetbridge bench: error: {exc}", file=sys.stderr)
        return 2

    command = command_line(args)
    machine = bm.machine_info()
    _progress(f"bench: {bm.describe_machine(machine)}")
    try:
        rows = bm.run_bench(settings, manifest, progress=_progress)
    except (ModelError, ValueError) as exc:
        print(f"jetbridge bench: error: {exc}", file=sys.stderr)
        return 2

    print(bm.format_table(rows))
    if args.out is not None:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        report = bm.bench_report(settings, rows, machine, command, manifest.path)
        (out / "bench.json").write_text(json.dumps(to_jsonable(report), indent=2, ensure_ascii=False) + "\n")
        header = (f"Command: `{command}`\n\n"
                  f"Machine: {bm.describe_machine(machine)}; {report['created_utc']}. "
                  f"Latency per frame in ms after {settings.warmup} warm-up frames; "
                  f"percentiles by numpy's linear definition; fps = 1000 / mean.")
        (out / "bench.md").write_text(bm.to_markdown(rows, header))
        _progress(f"bench: wrote {out / 'bench.json'} and {out / 'bench.md'}")
    return 1 if any(r.status == "error" for r in rows) else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """``jetbridge bench [--models A B] [--providers cpu cuda tensorrt] [--threads 1 2] [--out DIR]``."""
    parser = subparsers.add_parser(
        "bench", help="per-frame latency and memory of the models and pipelines",
        description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", nargs="+", metavar="NAME", help="manifest model names (default: every model)")
    parser.add_argument("--manifest", type=Path, metavar="PATH",
                        help=f"manifest file or its folder (default: $JETBRIDGE_MODELS or {default_models_dir()})")
    parser.add_argument("--providers", nargs="+", choices=tuple(PROVIDER_ALIASES), metavar="PROVIDER",
                        help="execution providers: cpu, cuda, tensorrt (default: cpu; --select: every one "
                        "present)")
    parser.add_argument("--threads", nargs="+", type=_positive_int, metavar="N",
                        help="intra-op thread counts, each >= 1 (default: 1 2; --select: 1, 2 and the cores)")
    parser.add_argument("--warmup", type=_non_negative_int, metavar="N",
                        help="untimed frames before each measurement (default: 10; --quick: 2)")
    amount = parser.add_mutually_exclusive_group()
    amount.add_argument("--iterations", type=_positive_int, metavar="N",
                        help="timed frames per row, >= 1 (default: 100; --quick: 10)")
    amount.add_argument("--seconds", type=_positive_float, metavar="S",
                        help="time frames for at least S seconds per row instead of a fixed count")
    parser.add_argument("--image", type=Path, metavar="PATH",
                        help="image for the pipelines, used at its own size (default: a synthetic 360×480 frame)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic inputs and frame (default: 0)")
    parser.add_argument("--graph-optimization", choices=("disable", "basic", "extended", "all"), default="all",
                        help="onnxruntime graph optimisation level (default: all)")
    parser.add_argument("--no-pipelines", action="store_true", help="time the models alone only")
    parser.add_argument("--out", type=Path, metavar="DIR", help="write DIR/bench.json and DIR/bench.md")
    select = parser.add_argument_group("runtime selection (--select)")
    select.add_argument("--select", action="store_true",
                        help="choose each model's fastest runtime that agrees with its fp32 reference")
    select.add_argument("--quick", action="store_true",
                        help="2 warm-up and 10 timed inferences per candidate, 2 inputs compared")
    select.add_argument("--engines", nargs="+", choices=ENGINES, metavar="ENGINE",
                        help=f"inference engines to try: {', '.join(ENGINES)} (default: both)")
    select.add_argument("--agreement-frames", type=_positive_int, metavar="N",
                        help="fixed inputs each candidate is compared on (default: 3; --quick: 2)")
    select.add_argument("--min-label-agreement", type=_fraction, metavar="X",
                        help="share of pixels whose class must be the reference's (default: 0.99)")
    select.add_argument("--max-relative-error", type=_non_negative_float, metavar="X",
                        help="fp32 candidates: max |delta| / reference range (default: 0.001)")
    select.add_argument("--write-config", nargs="+", type=Path, metavar="FILE",
                        help="daemon configurations (TOML) to write the choice into (their model table and "
                        "[metrics] runtime_choice); without --models, their models are the ones selected")
    select.add_argument("--choice-out", type=Path, metavar="FILE",
                        help="the choice file, JSON (default: next to the first --write-config, "
                        f"<name>{CHOICE_SUFFIX}; else {DEFAULT_CHOICE_FILE} here)")
    parser.set_defaults(func=_run)


# ---------------------------------------------------------------------------------------- --select

#: daemon → the table of its configuration that names its model (keys model, engine, threads, providers).
MODEL_TABLES: dict[str, str] = {"lanes": "lanes", "track": "target"}
CHOICE_NOTE = "chosen by jetbridge bench --select"
CHOICE_SUFFIX = ".runtime.json"
DEFAULT_CHOICE_FILE = "runtime_choice.json"


class SelectCommandError(Exception):
    """A problem with the options or a configuration: one line, exit status 2."""


def _fraction(text: str) -> float:
    value = _number(float, 0.0, False, "a number")(text)
    if value > 1.0:
        raise argparse.ArgumentTypeError(f"must lie in 0..1, got {text}")
    return value


_non_negative_float = _number(float, 0.0, False, "a number")


def select_command_line(args: argparse.Namespace) -> str:
    """The ``jetbridge bench --select`` command that repeats this run."""
    parts = ["jetbridge", "bench", "--select"]
    if args.quick:
        parts.append("--quick")
    for flag, value in (("--models", args.models), ("--engines", args.engines), ("--providers", args.providers),
                        ("--threads", args.threads), ("--write-config", args.write_config)):
        if value:
            parts += [flag, *map(str, value)]
    for flag, value in (("--manifest", args.manifest), ("--warmup", args.warmup), ("--iterations", args.iterations),
                        ("--seconds", args.seconds), ("--agreement-frames", args.agreement_frames),
                        ("--min-label-agreement", args.min_label_agreement),
                        ("--max-relative-error", args.max_relative_error), ("--choice-out", args.choice_out)):
        if value is not None:
            parts += [flag, f"{value:g}" if isinstance(value, float) else str(value)]
    if args.seed != 0:
        parts += ["--seed", str(args.seed)]
    if args.graph_optimization != "all":
        parts += ["--graph-optimization", args.graph_optimization]
    return shlex.join(parts)


def select_settings(args: argparse.Namespace, models: Sequence[str]) -> Any:
    """The ``SelectSettings`` of the command's options (``--quick`` amounts where not given)."""
    from onboard.runtime import select_runtime as sr

    base = sr.quick() if args.quick else sr.SelectSettings()
    given: dict[str, Any] = {"models": tuple(models), "seed": args.seed, "graph_optimization": args.graph_optimization}
    for name in ("engines", "providers", "threads"):
        if getattr(args, name):
            given[name] = tuple(getattr(args, name))
    for name in ("warmup", "iterations", "seconds", "agreement_frames", "min_label_agreement"):
        if getattr(args, name) is not None:
            given[name] = getattr(args, name)
    if args.max_relative_error is not None:
        given["max_relative_error"] = args.max_relative_error
    try:
        return sr.SelectSettings(**{**{f: getattr(base, f) for f in ("warmup", "iterations", "agreement_frames")},
                                    **given})
    except ValueError as exc:
        raise SelectCommandError(str(exc)) from exc


def config_daemon(doc: dict[str, Any], source: str) -> str:
    """The daemon whose configuration ``doc`` is: the one whose model table it has."""
    for daemon, table in MODEL_TABLES.items():
        if isinstance(doc.get(table), dict):
            return daemon
    tables = ", ".join(f"[{t}] ({d} daemon)" for d, t in MODEL_TABLES.items())
    raise SelectCommandError(f"{source} has no model table; a configuration with a model has {tables}")


def _validated(text: str, daemon: str, source: str, base_dir: Path | None) -> Any:
    from onboard.commands.deploy import config_type

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SelectCommandError(f"{source}: TOML syntax error: {exc}") from exc
    try:
        return config_from_dict(data, config_type(daemon), source, base_dir=base_dir)
    except ConfigError as exc:
        raise SelectCommandError(f"{source} does not validate:\n{exc}") from exc


def configured_model(text: str, daemon: str, source: str, base_dir: Path | None = None) -> str:
    """The manifest model a daemon configuration names (its model table's ``model``, or the default)."""
    cfg = _validated(text, daemon, source, base_dir)
    return str(getattr(cfg, MODEL_TABLES[daemon]).model)


def apply_choice(text: str, daemon: str, selections: Sequence[Any], manifest: Manifest, choice_path: str,
                 source: str, base_dir: Path | None = None) -> tuple[str, Any]:
    """``text`` (a ``daemon`` configuration) with the choice for its model written in place into its
    model table (``model``, ``engine``, ``threads``, ``providers``) and ``[metrics] runtime_choice`` set
    to ``choice_path``; the rest of the file and its comments kept. Validated by loading it with the
    daemon's configuration type; returns the text and the loaded configuration.

    Raises ``SelectionError`` when the model was not selected or none of its candidates agrees.
    """
    from onboard.commands.deploy import set_toml_value
    from onboard.runtime.select_runtime import SelectionError

    table = MODEL_TABLES[daemon]
    entry = manifest.entry(configured_model(text, daemon, source, base_dir))
    base = entry.variant_of if entry.variant_of in manifest.entries else entry.name
    selection = next((s for s in selections if s.reference == base), None)
    if selection is None:
        raise SelectionError(f"{source} names {entry.name}, whose model {base} was not selected")
    choice = selection.choice
    if choice is None:
        raise SelectionError(f"{source}: {selection.error}")
    wanted = {"model": choice.spec.model, "engine": choice.spec.engine, "threads": choice.spec.threads,
              "providers": list(choice.spec.providers)}
    for key, value in wanted.items():
        text = set_toml_value(text, table, key, value, _note(text, table, key))
    text = set_toml_value(text, "metrics", "runtime_choice", choice_path, _note(text, "metrics", "runtime_choice"))
    cfg = _validated(text, daemon, source, base_dir)
    got = getattr(cfg, table)
    landed = {"model": got.model, "engine": got.engine, "threads": got.threads, "providers": list(got.providers)}
    if landed != wanted or cfg.metrics.runtime_choice is None:
        raise SelectCommandError(f"{source}: the choice did not land in [{table}] ({landed} instead of {wanted})")
    return text, cfg


def _trailing_comment(line: str) -> str | None:
    """The comment of one TOML line (text after a ``#`` outside strings), without the ``#``."""
    quote: str | None = None
    escaped = False
    for i, ch in enumerate(line):
        if quote is not None:
            if escaped:
                escaped = False
            elif ch == "\\" and quote == '"':
                escaped = True
            elif ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            return line[i + 1:].strip()
    return None


def _note(text: str, table: str, key: str) -> str:
    """The comment for ``key`` of ``[table]`` once the choice is written: its own comment with
    the choice's mark appended (once), or the mark alone."""
    from onboard.commands.deploy import _TABLE

    mark = f"({CHOICE_NOTE})"
    inside = False
    for line in text.splitlines():
        if line.lstrip().startswith("["):
            m = _TABLE.match(line)
            inside = bool(m) and m.group(1) == table
        elif inside and line.split("=", 1)[0].strip() == key and "=" in line:
            comment = _trailing_comment(line.split("=", 1)[1])
            if not comment:
                return CHOICE_NOTE
            return comment if comment == CHOICE_NOTE or comment.endswith(mark) else f"{comment} {mark}"
    return CHOICE_NOTE


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def choice_json(document: dict[str, Any]) -> str:
    return json.dumps(to_jsonable(document), indent=2, ensure_ascii=False, allow_nan=False) + "\n"


def _run_select(args: argparse.Namespace) -> int:
    from onboard.runtime import select_runtime as sr

    given = [flag for name, flag in _BENCH_ONLY.items() if getattr(args, name) not in (None, False)]
    try:
        if given:
            raise SelectCommandError(f"{', '.join(given)} do not go with --select")
        manifest = Manifest.load(args.manifest)
        configs: list[tuple[Path, str, str]] = []  # path, daemon, text
        for path in args.write_config or ():
            try:
                text = path.read_text(encoding="utf-8")
                doc = tomllib.loads(text)
            except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
                raise SelectCommandError(f"cannot read the configuration {path}: {exc}") from exc
            configs.append((path, config_daemon(doc, str(path)), text))
        models = list(args.models or ())
        if not models:
            models = [configured_model(t, d, str(p), p.absolute().parent) for p, d, t in configs]
        settings = select_settings(args, models)
        sr.model_groups(manifest, settings.models)  # unknown names fail before anything is timed
    except (SelectCommandError, ModelError) as exc:
        print(f"jetbridge bench: error: {exc}", file=sys.stderr)
        return 2
    if args.choice_out is not None:
        choice_path = args.choice_out
    elif configs:
        choice_path = configs[0][0].with_name(configs[0][0].stem + CHOICE_SUFFIX)
    else:
        choice_path = Path(DEFAULT_CHOICE_FILE)
    choice_path = choice_path.absolute()

    command = command_line(args)
    started = time.monotonic()
    _progress(f"select: {sr.describe_cpu(sr.cpu_summary())}; thread counts {list(settings.thread_counts())}")
    selections = sr.run_selection(settings, manifest, progress=_progress)
    print(sr.format_table(selections))
    document = sr.choice_document(selections, settings, command)
    try:
        choice_path.parent.mkdir(parents=True, exist_ok=True)
        _write_atomic(choice_path, choice_json(document))
    except OSError as exc:
        print(f"jetbridge bench: error: cannot write the choice file {choice_path}: {exc}", file=sys.stderr)
        return 2
    _progress(f"select: wrote {choice_path} ({time.monotonic() - started:.1f} s)")
    code = 0 if all(s.choice is not None for s in selections) else 1
    for path, daemon, text in configs:
        try:
            new_text, _ = apply_choice(text, daemon, selections, manifest, str(choice_path), str(path),
                                       path.absolute().parent)
            _write_atomic(path, new_text)
        except sr.SelectionError as exc:
            print(f"jetbridge bench: {path} left as it was: {exc}", file=sys.stderr)
            code = 1
        except (SelectCommandError, ModelError, OSError) as exc:
            print(f"jetbridge bench: error: {exc}", file=sys.stderr)
            return 2
        else:
            _progress(f"select: wrote the choice into {path} ([{MODEL_TABLES[daemon]}], [metrics] runtime_choice)")
    return code
