"""``jetbridge bench``: per-frame latency and memory of the manifest's models and pipelines."""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
from collections.abc import Callable
from pathlib import Path

from core.jsonutil import to_jsonable
from onboard.runtime.models import PROVIDER_ALIASES, Manifest, ModelError, default_models_dir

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
  error     the model could not be loaded or run (the reason is in the note); exit status 1."""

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

Exit status: 0; 1 if any row failed; 2 for bad options, an unknown model, or an unreadable
manifest or image."""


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


def _run(args: argparse.Namespace) -> int:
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
    parser.add_argument("--providers", nargs="+", choices=tuple(PROVIDER_ALIASES), default=["cpu"],
                        metavar="PROVIDER", help="execution providers: cpu, cuda, tensorrt (default: cpu)")
    parser.add_argument("--threads", nargs="+", type=_positive_int, default=[1, 2], metavar="N",
                        help="onnxruntime intra-op thread counts, each >= 1 (default: 1 2)")
    parser.add_argument("--warmup", type=_non_negative_int, default=10, metavar="N",
                        help="untimed frames before each measurement (default: 10)")
    amount = parser.add_mutually_exclusive_group()
    amount.add_argument("--iterations", type=_positive_int, default=100, metavar="N",
                        help="timed frames per row, >= 1 (default: 100)")
    amount.add_argument("--seconds", type=_positive_float, metavar="S",
                        help="time frames for at least S seconds per row instead of a fixed count")
    parser.add_argument("--image", type=Path, metavar="PATH",
                        help="image for the pipelines, used at its own size (default: a synthetic 360×480 frame)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic inputs and frame (default: 0)")
    parser.add_argument("--graph-optimization", choices=("disable", "basic", "extended", "all"), default="all",
                        help="onnxruntime graph optimisation level (default: all)")
    parser.add_argument("--no-pipelines", action="store_true", help="time the models alone only")
    parser.add_argument("--out", type=Path, metavar="DIR", help="write DIR/bench.json and DIR/bench.md")
    parser.set_defaults(func=_run)
