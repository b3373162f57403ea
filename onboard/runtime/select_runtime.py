"""The fastest runtime that agrees: each model's candidates measured on the machine it runs on.

For each model of the manifest (a precision variant is measured with its ``variant_of`` base,
the *reference*), the candidates are:

* its precision variants: the base (fp32) and every manifest entry ``variant_of`` it (int8);
* engine "onnxruntime" on each execution provider present in this build: the CPU always, CUDA
  and TensorRT where onnxruntime has them (absent ones are listed as "unavailable", never an
  error); on the CPU at each intra-op thread count (1, 2 and the usable core count), on a GPU
  provider at the largest count only (its nodes run on the GPU; a TensorRT session builds its
  engine when created, which costs a minute on a Jetson);
* engine "opencv" (OpenCV's DNN module, ``cv2.dnn.readNetFromONNX``) on the CPU at each thread
  count, where it reads and runs the graph ("not supported: <OpenCV's reason>" where it does not).

Each candidate is judged on fixed inputs against the reference: the fp32 base in onnxruntime on
the CPU, one thread, graph optimisations off (the graph as written). Inputs: for a semantic
segmentation model ``agreement_frames`` synthetic road scenes (``scene_frame``: sky, buildings,
trees, road, lane markings, cars; seeded) through the model's own preprocessing; for any other
model seeded random inputs (``bench_models.synthetic_feeds``). Per output:

* class scores (a segmentation model's N×C×H×W output): **label agreement**, the share of pixels
  whose arg-max class equals the reference's, at least ``min_label_agreement`` (0.99);
* for an fp32 candidate also every output's **relative error**, max |Δ| over the reference's
  range (max − min), at most ``max_relative_error`` (1e-3);
* a reduced-precision (int8) candidate is judged by label agreement alone on class scores; its
  other outputs by relative error against ``reduced_max_relative_error`` (0.05).

Latency: ``bench_models.bench_model`` (per inference, after ``warmup`` untimed runs, p50/p95/p99
by numpy's linear percentile). The choice is the agreeing candidate of least p50 (the first listed
on a tie); ``choose`` raises ``SelectionError`` when none agrees.
"""

from __future__ import annotations

import gc
import math
import os
import shutil
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from onboard.runtime.bench_models import (
    PROVIDER_CHAINS,
    SEGMENTATION_TASK,
    BenchSettings,
    LatencyStats,
    bench_model,
    machine_info,
    provider_unavailable,
    synthetic_feeds,
)
from onboard.runtime.config import bounded
from onboard.runtime.models import (
    ENGINES,
    PROVIDER_ALIASES,
    LoadedModel,
    Manifest,
    ModelEntry,
    ModelError,
    SessionConfig,
    TensorSpec,
    load_model,
)

CHOICE_SCHEMA = 1
#: Candidate statuses: measured; the engine cannot read or run the graph; the provider is absent; it failed.
OK, NOT_SUPPORTED, UNAVAILABLE, ERROR = "ok", "not supported", "unavailable", "error"
#: Providers tried by default, in this order (absent ones are recorded as unavailable).
DEFAULT_PROVIDERS = ("cpu", "cuda", "tensorrt")
FP32 = "fp32"

Progress = Callable[[str], None]


class SelectionError(Exception):
    """No candidate of a model agrees with its reference (or the reference cannot be run)."""


@dataclass(frozen=True)
class SelectSettings:
    """What the selection measures and how it judges.

    models: manifest names (a variant stands for its base; empty: every base model).
    engines: "onnxruntime" and/or "opencv". providers: short onnxruntime provider names.
    threads: intra-op thread counts (empty: 1, 2 and the usable core count).
    warmup / iterations: untimed and timed inferences per candidate (``seconds``: time at least
        this long instead, s).
    agreement_frames: fixed inputs each candidate is compared on. seed: of those inputs.
    min_label_agreement: share of pixels whose class must equal the reference's (0..1).
    max_relative_error: max |Δ| / reference range allowed of an fp32 candidate.
    reduced_max_relative_error: the same for a reduced-precision candidate's non-class outputs.
    graph_optimization: onnxruntime's level for the candidates.
    """

    models: tuple[str, ...] = ()
    engines: tuple[str, ...] = ENGINES
    providers: tuple[str, ...] = DEFAULT_PROVIDERS
    threads: tuple[int, ...] = ()
    warmup: int = bounded(10, ge=0, doc="untimed inferences per candidate")
    iterations: int = bounded(100, ge=1, doc="timed inferences per candidate")
    seconds: float | None = bounded(None, gt=0.0, doc="time each candidate at least this long instead (s)")
    agreement_frames: int = bounded(3, ge=1, le=100, doc="fixed inputs compared with the reference")
    seed: int = 0
    min_label_agreement: float = bounded(0.99, ge=0.0, le=1.0, doc="share of pixels of the reference's class")
    max_relative_error: float = bounded(1e-3, ge=0.0, doc="fp32: max |Δ| / reference range")
    reduced_max_relative_error: float = bounded(0.05, ge=0.0, doc="int8: max |Δ| / range of non-class outputs")
    graph_optimization: str = "all"

    def __post_init__(self) -> None:
        unknown = [e for e in self.engines if e not in ENGINES]
        if not self.engines or unknown:
            raise ValueError(f"engines must be among {', '.join(ENGINES)}, got {list(self.engines)}")
        bad = [p for p in self.providers if p.lower() not in PROVIDER_ALIASES]
        if not self.providers or bad:
            raise ValueError(f"providers must be among {', '.join(PROVIDER_ALIASES)}, got {list(self.providers)}")
        if any(int(t) < 1 for t in self.threads):
            raise ValueError(f"thread counts must be >= 1, got {list(self.threads)}")
        if self.warmup < 0 or self.iterations < 1:
            raise ValueError(f"need warm-up >= 0 and iterations >= 1, got {self.warmup} and {self.iterations}")
        if self.seconds is not None and not (math.isfinite(self.seconds) and self.seconds > 0):
            raise ValueError(f"seconds must be a positive number, got {self.seconds}")
        if self.agreement_frames < 1:
            raise ValueError(f"agreement frames must be >= 1, got {self.agreement_frames}")
        if not 0.0 <= self.min_label_agreement <= 1.0:
            raise ValueError(f"min_label_agreement must lie in 0..1, got {self.min_label_agreement}")
        if self.max_relative_error < 0 or self.reduced_max_relative_error < 0:
            raise ValueError("relative error thresholds must be >= 0")

    def thread_counts(self) -> tuple[int, ...]:
        """The thread counts measured: the given ones, else 1, 2 and the usable core count."""
        if self.threads:
            return tuple(dict.fromkeys(int(t) for t in self.threads))
        return tuple(dict.fromkeys((1, 2, usable_cores())))

    def as_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["thread_counts"] = list(self.thread_counts())
        return out


#: ``--quick``: what ``jetbridge deploy install`` runs; 2 + 10 inferences per candidate, 2 frames compared.
QUICK = {"warmup": 2, "iterations": 10, "agreement_frames": 2}


def quick(settings: SelectSettings = SelectSettings()) -> SelectSettings:
    """``settings`` with the quick amounts of ``QUICK``."""
    return replace(settings, **QUICK)


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


# ---------------------------------------------------------------------------------------- candidates

@dataclass(frozen=True)
class CandidateSpec:
    """One way to run a model: the manifest entry (precision variant), engine, provider, threads."""

    model: str
    base: str
    precision: str
    engine: str
    provider: str
    threads: int

    def session_config(self, graph_optimization: str = "all") -> SessionConfig:
        providers = PROVIDER_CHAINS[self.provider] if self.engine == "onnxruntime" else ("cpu",)
        return SessionConfig(providers=providers, intra_op_threads=self.threads, inter_op_threads=1,
                             graph_optimization=graph_optimization, engine=self.engine)

    @property
    def providers(self) -> tuple[str, ...]:
        """The ``providers`` a configuration names for this candidate (CPU last)."""
        chain = PROVIDER_CHAINS[self.provider] if self.engine == "onnxruntime" else ()
        return tuple(dict.fromkeys((*chain, "cpu")))

    def label(self) -> str:
        return f"{self.model} {self.engine} {self.precision} {self.provider} x{self.threads}"


@dataclass
class CandidateResult:
    """A candidate's figures: status (``OK``, ``NOT_SUPPORTED``, ``UNAVAILABLE``, ``ERROR``) and
    reason; latency per inference (ms); label agreement (share of pixels, None without class
    outputs); relative error (max |Δ| / reference range over every output); whether it agrees."""

    spec: CandidateSpec
    status: str
    reason: str = ""
    latency: LatencyStats | None = None
    label_agreement: float | None = None
    relative_error: float | None = None
    agrees: bool = False
    session_providers: tuple[str, ...] = ()
    load_ms: float | None = None

    @property
    def p50_ms(self) -> float:
        return self.latency.p50_ms if self.latency is not None else math.inf

    def as_dict(self) -> dict[str, Any]:
        out = {**asdict(self.spec), "status": self.status, "reason": self.reason,
               "latency": asdict(self.latency) if self.latency is not None else None,
               "label_agreement": self.label_agreement, "relative_error": self.relative_error,
               "agrees": self.agrees, "session_providers": list(self.session_providers), "load_ms": self.load_ms}
        return out


def model_groups(manifest: Manifest, names: Sequence[str] = ()) -> list[tuple[ModelEntry, list[ModelEntry]]]:
    """(reference, [reference, its variants]) per base model of ``names`` (every base when empty).

    A named variant stands for its base. Raises ``ModelError`` for an unknown name.
    """
    wanted = list(dict.fromkeys(names)) if names else manifest.names()
    bases: list[str] = []
    for name in wanted:
        entry = manifest.entry(name)  # raises for an unknown name
        base = entry.variant_of if entry.variant_of in manifest.entries else entry.name
        if base not in bases:
            bases.append(base)
    groups = []
    for base in bases:
        variants = [e for e in manifest.entries.values() if e.variant_of == base and e.name != base]
        groups.append((manifest.entries[base], [manifest.entries[base], *variants]))
    return groups


def candidate_specs(members: Sequence[ModelEntry], settings: SelectSettings,
                    available: Sequence[str]) -> list[tuple[CandidateSpec, str | None]]:
    """Every candidate of one model group, with why it cannot be measured here (None: it can)."""
    threads = settings.thread_counts()
    base = members[0].name
    out: list[tuple[CandidateSpec, str | None]] = []
    for entry in members:
        def spec(engine: str, provider: str, n: int, entry: ModelEntry = entry) -> CandidateSpec:
            return CandidateSpec(entry.name, base, entry.precision, engine, provider, n)

        if "onnxruntime" in settings.engines:
            for provider in dict.fromkeys(p.lower() for p in settings.providers):
                reason = provider_unavailable(provider, available)
                counts = threads if provider == "cpu" else (max(threads),)
                if reason is not None:
                    out.append((spec("onnxruntime", provider, counts[0]), reason))
                    continue
                out += [(spec("onnxruntime", provider, n), None) for n in counts]
        if "opencv" in settings.engines:
            out += [(spec("opencv", "cpu", n), None) for n in threads]
    return out


# ---------------------------------------------------------------------------------------- agreement

def label_agreement(candidate: np.ndarray, reference: np.ndarray, class_axis: int = 1) -> float:
    """Share (0..1) of positions whose arg-max over ``class_axis`` equals the reference's."""
    candidate, reference = np.asarray(candidate), np.asarray(reference)
    if candidate.shape != reference.shape:
        raise ValueError(f"shapes differ: {candidate.shape} vs reference {reference.shape}")
    same = np.argmax(candidate, axis=class_axis) == np.argmax(reference, axis=class_axis)
    return float(same.mean()) if same.size else 1.0


def relative_error(candidate: np.ndarray, reference: np.ndarray) -> float:
    """max |candidate − reference| over the reference's range (max − min; its largest magnitude
    when constant, absolute when that is 0)."""
    candidate = np.asarray(candidate, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    if candidate.shape != reference.shape:
        raise ValueError(f"shapes differ: {candidate.shape} vs reference {reference.shape}")
    if reference.size == 0:
        return 0.0
    if not np.all(np.isfinite(candidate)):
        return math.inf
    scale = float(reference.max() - reference.min()) or float(np.abs(reference).max()) or 1.0
    return float(np.abs(candidate - reference).max()) / scale


def is_class_scores(entry: ModelEntry, spec: TensorSpec) -> bool:
    """A segmentation model's N×C×H×W class scores (C its classes where the manifest names them)."""
    if entry.info.get("task") != SEGMENTATION_TASK or len(spec.shape) != 4:
        return False
    classes = len(entry.class_names)
    return spec.shape[1] == classes if classes else True


@dataclass(frozen=True)
class Agreement:
    """How a candidate's outputs compare with the reference's over the fixed inputs."""

    label_agreement: float | None
    relative_error: float
    agrees: bool
    reason: str


def judge(entry: ModelEntry, precision: str, outputs: Sequence[dict[str, np.ndarray]],
          reference: Sequence[dict[str, np.ndarray]], settings: SelectSettings) -> Agreement:
    """Label agreement (the worst class-score output), relative error (the worst output) and the
    verdict by the thresholds of ``settings`` (see the module docstring)."""
    labels: list[float] = []
    class_errors: list[float] = []
    value_errors: list[float] = []
    for spec in entry.outputs:
        got = np.stack([o[spec.name] for o in outputs])
        want = np.stack([r[spec.name] for r in reference])
        err = relative_error(got, want)
        if is_class_scores(entry, spec):
            labels.append(label_agreement(got, want, class_axis=2))  # stacked: frames × N × C × H × W
            class_errors.append(err)
        else:
            value_errors.append(err)
    label = min(labels) if labels else None
    worst = max([*class_errors, *value_errors], default=0.0)
    reduced = precision != FP32
    problems = []
    if label is not None and label < settings.min_label_agreement:
        problems.append(f"label agreement {label:.4f} < {settings.min_label_agreement:g}")
    if not reduced and worst > settings.max_relative_error:
        problems.append(f"relative error {worst:.2e} > {settings.max_relative_error:g}")
    value_worst = max(value_errors, default=0.0)
    if reduced and value_worst > settings.reduced_max_relative_error:
        problems.append(f"relative error {value_worst:.2e} > {settings.reduced_max_relative_error:g} ({precision})")
    return Agreement(label, worst, not problems, "; ".join(problems))


# ---------------------------------------------------------------------------------------- inputs

def scene_frame(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A fixed, road-like H×W×3 uint8 RGB frame: sky, buildings and trees along a horizon, a road
    to a vanishing point with dashed lane markings, pavements, a car or two, and sensor noise."""
    import cv2

    rng = np.random.default_rng(seed)
    h, w = height, width
    horizon = int(h * rng.uniform(0.38, 0.5))
    img = np.zeros((h, w, 3), np.float32)
    sky_top, sky_bottom = np.array([175, 195, 220]), np.array([228, 230, 234])  # overcast
    ramp = np.linspace(0.0, 1.0, max(horizon, 1))[:, None, None]
    img[:horizon] = sky_top + ramp * (sky_bottom - sky_top)
    img[horizon:] = (95, 100, 90)  # verge
    x = 0
    while x < w:  # buildings and trees along the horizon
        bw = int(rng.uniform(0.06, 0.16) * w)
        top = int(horizon - rng.uniform(0.1, 0.35) * h)
        if rng.random() < 0.3:
            cv2.circle(img, (x + bw // 2, top + bw // 2), bw // 2 + 2, tuple(float(c) for c in rng.uniform(
                [30, 80, 20], [70, 130, 50])), -1)
            cv2.rectangle(img, (x + bw // 2 - 2, top + bw // 2), (x + bw // 2 + 2, horizon), (70, 50, 30), -1)
        else:
            colour = tuple(float(c) for c in rng.uniform([110, 90, 80], [190, 170, 150]))
            cv2.rectangle(img, (x, top), (x + bw, horizon), colour, -1)
            for wy in range(top + 6, horizon - 6, 12):  # windows
                cv2.line(img, (x + 3, wy), (x + bw - 3, wy), (60, 60, 70), 2)
        x += bw + int(rng.uniform(0, 0.03) * w)
    vanish = (int(w * rng.uniform(0.4, 0.6)), horizon)
    left, right = int(-0.1 * w), int(1.1 * w)
    cv2.fillPoly(img, [np.array([vanish, (left - w // 5, h), (right + w // 5, h)], np.int32)], (150, 150, 145))
    cv2.fillPoly(img, [np.array([vanish, (left, h), (right, h)], np.int32)], (80, 80, 85))  # road
    for frac, colour in ((0.18, (230, 230, 230)), (0.5, (225, 200, 60)), (0.82, (230, 230, 230))):
        bottom = (int(left + frac * (right - left)), h)
        steps = 12
        for i in range(steps):
            if i % 2 and frac == 0.5:
                continue  # the centre line is dashed
            t0, t1 = i / steps, (i + 0.8) / steps
            p0 = (int(vanish[0] + t0 ** 2 * (bottom[0] - vanish[0])), int(horizon + t0 ** 2 * (h - horizon)))
            p1 = (int(vanish[0] + t1 ** 2 * (bottom[0] - vanish[0])), int(horizon + t1 ** 2 * (h - horizon)))
            cv2.line(img, p0, p1, colour, max(1, int(1 + 6 * t1 * w / 480)))
    for _ in range(int(rng.integers(1, 3))):  # cars
        t = rng.uniform(0.25, 0.7)
        cy = int(horizon + t * (h - horizon))
        cw = int(0.35 * t * w)
        cx = int(vanish[0] + rng.uniform(-0.6, 0.6) * t * w / 2)
        colour = tuple(float(c) for c in rng.uniform([20, 20, 20], [200, 60, 60]))
        cv2.rectangle(img, (cx - cw // 2, cy - cw // 2), (cx + cw // 2, cy), colour, -1)
        cv2.rectangle(img, (cx - cw // 3, cy - cw // 2 + 2), (cx + cw // 3, cy - cw // 4), (40, 50, 60), -1)
    img = cv2.GaussianBlur(img, (3, 3), 0) + rng.normal(0.0, 6.0, size=img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def fixed_inputs(entry: ModelEntry, count: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """The inputs every candidate of ``entry`` is compared on: road scenes (at twice the model's
    input size) through its preprocessing for a segmentation model, seeded random inputs otherwise."""
    if entry.info.get("task") == SEGMENTATION_TASK and len(entry.inputs) == 1 and "preprocessing" in entry.info:
        from onboard.perception.segmentation import Preprocessing, preprocess

        spec = Preprocessing.from_dict(entry.info["preprocessing"])
        return [{entry.inputs[0].name: preprocess(scene_frame(2 * spec.input_height, 2 * spec.input_width,
                                                              seed + i), spec)} for i in range(count)]
    return [synthetic_feeds(entry, seed + i) for i in range(count)]


def reference_outputs(reference: ModelEntry, inputs: Sequence[dict[str, np.ndarray]]) -> list[dict[str, np.ndarray]]:
    """The reference's outputs: onnxruntime, CPU, one thread, graph optimisations off."""
    model = load_model(reference, SessionConfig(providers=("cpu",), intra_op_threads=1,
                                                graph_optimization="disable"))
    return [model.run(feeds) for feeds in inputs]


# ---------------------------------------------------------------------------------------- measuring

def measure(spec: CandidateSpec, entry: ModelEntry, inputs: Sequence[dict[str, np.ndarray]],
            reference: Sequence[dict[str, np.ndarray]], settings: SelectSettings) -> CandidateResult:
    """Load, compare and time one candidate; every failure becomes its status and reason."""
    gc.collect()
    t0 = time.perf_counter_ns()
    failed = NOT_SUPPORTED if spec.engine == "opencv" else ERROR
    try:
        model = load_model(entry, spec.session_config(settings.graph_optimization))
    except ModelError as exc:
        return CandidateResult(spec, failed, str(exc))
    load_ms = (time.perf_counter_ns() - t0) / 1e6
    if spec.engine == "onnxruntime":
        wanted = PROVIDER_ALIASES[spec.provider]
        if model.providers[0] != wanted:
            return CandidateResult(spec, UNAVAILABLE, f"session fell back to {', '.join(model.providers)}",
                                   session_providers=model.providers)
    result = CandidateResult(spec, OK, session_providers=model.providers, load_ms=load_ms)
    try:
        outputs = [model.run(feeds) for feeds in inputs]
        verdict = judge(entry, spec.precision, outputs, reference, settings)
        result.label_agreement, result.relative_error = verdict.label_agreement, verdict.relative_error
        result.agrees, result.reason = verdict.agrees, verdict.reason
        result.latency, _ = bench_model(model, _timing(settings))
    except Exception as exc:  # onnxruntime and OpenCV raise their own types
        result.status, result.reason, result.agrees = failed, f"{type(exc).__name__}: {exc}", False
    finally:
        _release(model)
    return result


def _timing(settings: SelectSettings) -> BenchSettings:
    return BenchSettings(warmup=settings.warmup, iterations=settings.iterations, seconds=settings.seconds,
                         seed=settings.seed, pipelines=False)


def _release(model: LoadedModel) -> None:
    model.session = None
    gc.collect()


@dataclass
class ModelSelection:
    """One model group: its reference, every candidate's result, and the choice (None: none agrees)."""

    reference: str
    candidates: list[CandidateResult] = field(default_factory=list)
    choice: CandidateResult | None = None
    error: str = ""


def choose(candidates: Sequence[CandidateResult]) -> CandidateResult:
    """The measured, agreeing candidate of least p50 (the first on a tie); ``SelectionError`` when none."""
    agreeing = [c for c in candidates if c.status == OK and c.agrees and c.latency is not None]
    if not agreeing:
        measured = [c for c in candidates if c.status == OK]
        why = "; ".join(f"{c.spec.label()}: {c.reason}" for c in measured[:4]) or "no candidate could be measured"
        base = candidates[0].spec.base if candidates else "the model"
        raise SelectionError(f"no candidate of {base} agrees with its fp32 reference ({why})")
    return min(agreeing, key=lambda c: c.p50_ms)


def run_selection(settings: SelectSettings, manifest: Manifest, progress: Progress | None = None,
                  available: Sequence[str] | None = None) -> list[ModelSelection]:
    """Measure every candidate of every selected model and choose per model.

    ``progress`` receives "select: k/n <candidate>" as each candidate finishes. OpenCV's thread
    count, which a candidate sets for the process, is put back at the end. Raises ``ModelError``
    for an unknown model name.
    """
    import cv2
    import onnxruntime as ort

    say = progress or (lambda _msg: None)
    available = list(available if available is not None else ort.get_available_providers())
    groups = model_groups(manifest, settings.models)
    plans = [(ref, members, candidate_specs(members, settings, available)) for ref, members in groups]
    total = sum(len(specs) for _, _, specs in plans)
    done = 0
    cv_threads = cv2.getNumThreads()
    selections: list[ModelSelection] = []
    try:
        for ref, members, specs in plans:
            selection = ModelSelection(ref.name)
            selections.append(selection)
            entries = {e.name: e for e in members}
            try:
                inputs = fixed_inputs(ref, settings.agreement_frames, settings.seed)
                reference = reference_outputs(ref, inputs)
            except (ModelError, ValueError) as exc:
                selection.error = f"the reference {ref.name} cannot be run: {exc}"
                done += len(specs)
                say(f"select: {done}/{total} {ref.name}: {selection.error}")
                continue
            for spec, reason in specs:
                if reason is not None:
                    result = CandidateResult(spec, UNAVAILABLE, reason)
                else:
                    result = measure(spec, entries[spec.model], inputs, reference, settings)
                selection.candidates.append(result)
                done += 1
                say(f"select: {done}/{total} {spec.label()}: {describe(result)}")
            try:
                selection.choice = choose(selection.candidates)
            except SelectionError as exc:
                selection.error = str(exc)
    finally:
        cv2.setNumThreads(cv_threads)
    return selections


def describe(result: CandidateResult) -> str:
    if result.status != OK:
        return f"{result.status}: {result.reason}"
    p50 = f"p50 {result.p50_ms:.2f} ms" if result.latency is not None else "not timed"
    return f"{p50}, {'agrees' if result.agrees else 'disagrees: ' + result.reason}"


# ---------------------------------------------------------------------------------------- machine, output

def cpu_summary() -> dict[str, Any]:
    """The CPU's model name (lscpu's "Model name", else /proc/cpuinfo) and its SIMD flags summary."""
    from onboard.runtime.bench_models import cpu_model

    name, flags = None, set()
    if shutil.which("lscpu"):
        try:
            text = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=5,
                                  env={**os.environ, "LC_ALL": "C"}).stdout
        except (OSError, subprocess.SubprocessError):
            text = ""
        for line in text.splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "Model name" and name is None:
                name = value.strip()
            elif key.strip() == "Flags":
                flags.update(value.split())
    if not flags:
        try:
            for line in Path("/proc/cpuinfo").read_text(errors="replace").splitlines():
                key, _, value = line.partition(":")
                if key.strip() in ("flags", "Features"):
                    flags.update(value.split())
        except OSError:
            pass
    avx512 = sorted(f for f in flags if f.startswith("avx512"))
    return {"model_name": name or cpu_model(), "avx": "avx" in flags, "avx2": "avx2" in flags,
            "fma": "fma" in flags, "avx512": bool(avx512), "avx512_flags": avx512,
            "vnni": "avx_vnni" in flags or "avx512_vnni" in flags, "neon": "asimd" in flags or "neon" in flags}


def describe_cpu(cpu: dict[str, Any]) -> str:
    simd = [k for k in ("avx2", "avx512", "vnni", "neon") if cpu.get(k)]
    return f"{cpu['model_name']} ({', '.join(simd) or 'no AVX2/AVX-512/NEON'})"


def summary(selections: Sequence[ModelSelection]) -> str:
    """One line for ``jetbridge status``: each choice as engine, precision, provider × threads, p50."""
    parts = []
    for s in selections:
        c = s.choice
        if c is None:
            parts.append(f"{s.reference}: none agrees")
            continue
        text = f"{c.spec.engine} {c.spec.precision} {c.spec.provider} x{c.spec.threads} {c.p50_ms:.1f} ms"
        parts.append(text if len(selections) == 1 else f"{c.spec.model}: {text}")
    return "; ".join(parts)


def choice_document(selections: Sequence[ModelSelection], settings: SelectSettings, command: str,
                    machine: dict[str, Any] | None = None) -> dict[str, Any]:
    """The choice file: summary, machine (CPU model and flags, library versions), date, settings,
    thresholds, and per model its reference, every candidate's figures and the choice."""
    info = dict(machine if machine is not None else machine_info())
    info["cpu"] = cpu_summary()
    return {
        "schema": CHOICE_SCHEMA,
        "summary": summary(selections),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": command,
        "machine": info,
        "settings": settings.as_dict(),
        "agreement": {
            "reference": "the fp32 base model in onnxruntime on the CPU, 1 thread, graph optimisations off",
            "label_agreement": "share of pixels whose arg-max class equals the reference's (class-score outputs)",
            "relative_error": "max |candidate - reference| / (reference max - min), worst output",
            "thresholds": {"min_label_agreement": settings.min_label_agreement,
                           "max_relative_error_fp32": settings.max_relative_error,
                           "max_relative_error_reduced_precision": settings.reduced_max_relative_error},
        },
        "percentiles": "numpy linear: x[(n-1)·q/100], interpolated between neighbours",
        "models": {s.reference: {"reference": s.reference,
                                 "choice": None if s.choice is None else s.choice.as_dict(),
                                 "error": s.error or None,
                                 "candidates": [c.as_dict() for c in s.candidates]} for s in selections},
    }


COLUMNS = ("model", "engine", "prec", "provider", "thr", "p50 ms", "p95 ms", "p99 ms", "labels", "rel err",
           "agrees", "note")
_NUMERIC = frozenset({4, 5, 6, 7, 8, 9})


def _cells(c: CandidateResult, chosen: bool) -> list[str]:
    s, lat = c.spec, c.latency
    nums = ["-"] * 3 if lat is None else [f"{lat.p50_ms:.2f}", f"{lat.p95_ms:.2f}", f"{lat.p99_ms:.2f}"]
    labels = "-" if c.label_agreement is None else f"{c.label_agreement:.4f}"
    rel = "-" if c.relative_error is None else f"{c.relative_error:.1e}"
    agrees = ("yes" if c.agrees else "no") if c.status == OK else "-"
    note = "chosen" if chosen else (c.reason if c.status == OK else f"{c.status}: {c.reason}")
    return [s.model, s.engine, s.precision, s.provider, str(s.threads), *nums, labels, rel, agrees, note]


def format_table(selections: Sequence[ModelSelection]) -> str:
    """Every candidate's row, then the choice per model."""
    rows = [list(COLUMNS)]
    for s in selections:
        rows += [_cells(c, c is s.choice) for c in s.candidates]
    widths = [max(len(r[i]) for r in rows) for i in range(len(COLUMNS))]

    def fmt(r: list[str]) -> str:
        return "  ".join(c.rjust(w) if i in _NUMERIC else c.ljust(w)
                         for i, (c, w) in enumerate(zip(r, widths, strict=True))).rstrip()

    lines = [fmt(rows[0]), "  ".join("-" * w for w in widths), *(fmt(r) for r in rows[1:]), ""]
    for s in selections:
        if s.choice is None:
            lines.append(f"choice {s.reference}: none ({s.error})")
        else:
            c = s.choice
            lines.append(f"choice {s.reference}: {c.spec.label()}, p50 {c.p50_ms:.2f} ms"
                         + ("" if c.label_agreement is None else f", label agreement {c.label_agreement:.4f}"))
    return "\n".join(lines)
