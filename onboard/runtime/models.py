"""Models through their manifest: verified loading and ONNX Runtime sessions.

Every model is an ONNX file beside ``manifest.json`` (by default the ``models_onnx``
folder of this install; ``$JETBRIDGE_MODELS`` or an explicit path names another). The
manifest records, for each model, the file, its SHA-256, the opset, and the name, shape and
dtype of every graph input and output, with its preprocessing, class names and measured
metrics. ``load_model`` refuses a file whose hash or graph signature does not match.

Execution providers are chosen by configuration (``SessionConfig.providers``, in order of
preference). A provider this onnxruntime build lacks (CUDA or TensorRT off a Jetson) is
skipped with a logged warning; the CPU provider is always last.

Two inference engines run a model (``SessionConfig.engine``): "onnxruntime" (the default) and
"opencv", OpenCV's DNN module on the CPU (``OpenCVSession``, the same calls as an onnxruntime
session). ``jetbridge bench --select`` measures which is faster on a machine
(``onboard.runtime.select_runtime``).
"""

from __future__ import annotations

import difflib
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.logging import get_logger

log = get_logger(__name__)

MANIFEST_SCHEMA = 1
CPU_PROVIDER = "CPUExecutionProvider"
#: Short names accepted in configuration, mapped to onnxruntime provider names.
PROVIDER_ALIASES = {
    "cpu": CPU_PROVIDER,
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
}
_GRAPH_OPTIMISATION = ("disable", "basic", "extended", "all")
#: Inference engines of ``SessionConfig.engine``.
ENGINES = ("onnxruntime", "opencv")
#: What ``OpenCVSession.get_providers`` names: OpenCV's own CPU backend.
OPENCV_PROVIDER = "OpenCVDNN-CPU"
#: onnxruntime's type strings → numpy dtype names used in the manifest.
_ORT_TYPES = {
    "tensor(float)": "float32", "tensor(float16)": "float16", "tensor(double)": "float64",
    "tensor(uint8)": "uint8", "tensor(int8)": "int8", "tensor(int32)": "int32", "tensor(int64)": "int64",
    "tensor(bool)": "bool",
}


class ModelError(Exception):
    """A model that cannot be used: unknown, missing, tampered with, or not what the manifest says."""


def default_models_dir() -> Path:
    """``$JETBRIDGE_MODELS`` or the ``models_onnx`` folder of this install."""
    env = os.environ.get("JETBRIDGE_MODELS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "models_onnx"


@dataclass(frozen=True)
class TensorSpec:
    """One graph input or output: name, shape (ints; a name for a symbolic axis, "?" unnamed) and dtype."""

    name: str
    shape: tuple[int | str, ...]
    dtype: str

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TensorSpec:
        return cls(str(data["name"]), tuple(data["shape"]), str(data["dtype"]))

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype}

    def describe(self) -> str:
        return f"{self.name} {'×'.join(str(d) for d in self.shape)} {self.dtype}"


@dataclass(frozen=True)
class ModelEntry:
    """A manifest entry; ``info`` holds every field (preprocessing, classes, metrics, training)."""

    name: str
    path: Path
    sha256: str
    opset: int
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]
    info: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def precision(self) -> str:
        return str(self.info.get("precision", "fp32"))

    @property
    def class_names(self) -> tuple[str, ...]:
        return tuple(self.info.get("class_names", ()))

    @property
    def variant_of(self) -> str | None:
        return self.info.get("variant_of")


def _entry_from_dict(name: str, data: dict[str, Any], folder: Path, source: Path) -> ModelEntry:
    try:
        return ModelEntry(
            name=name,
            path=folder / str(data["file"]),
            sha256=str(data["sha256"]).lower(),
            opset=int(data["opset"]),
            inputs=tuple(TensorSpec.from_dict(t) for t in data["inputs"]),
            outputs=tuple(TensorSpec.from_dict(t) for t in data["outputs"]),
            info=dict(data),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelError(f"{source}: model '{name}' has a malformed entry ({type(exc).__name__}: {exc})") from exc


class Manifest:
    """The models of one folder, as its ``manifest.json`` lists them."""

    def __init__(self, path: Path, entries: dict[str, ModelEntry], raw: dict[str, Any]) -> None:
        self.path = path
        self.entries = entries
        self.raw = raw

    @classmethod
    def load(cls, path: Path | str | None = None) -> Manifest:
        """Read a manifest (a file, or a folder holding ``manifest.json``)."""
        path = Path(path) if path is not None else default_models_dir()
        if path.is_dir():
            path = path / "manifest.json"
        try:
            raw = json.loads(path.read_text())
        except FileNotFoundError as exc:
            raise ModelError(f"model manifest {path} not found (set JETBRIDGE_MODELS to the models folder)") from exc
        except json.JSONDecodeError as exc:
            raise ModelError(f"model manifest {path} is not valid JSON: {exc}") from exc
        if not isinstance(raw, dict):
            raise ModelError(f"{path}: a manifest is a JSON object with 'schema' and 'models'")
        if raw.get("schema") != MANIFEST_SCHEMA:
            raise ModelError(f"{path}: schema {raw.get('schema')!r} is not {MANIFEST_SCHEMA}")
        models = raw.get("models")
        if not isinstance(models, dict):
            raise ModelError(f"{path}: 'models' must be an object of name → entry")
        entries = {name: _entry_from_dict(name, data, path.parent, path) for name, data in models.items()}
        return cls(path, entries, raw)

    def names(self) -> list[str]:
        return list(self.entries)

    def entry(self, name: str) -> ModelEntry:
        try:
            return self.entries[name]
        except KeyError:
            near = difflib.get_close_matches(name, self.names(), n=1)
            hint = f" (did you mean '{near[0]}'?)" if near else ""
            raise ModelError(f"no model '{name}' in {self.path}{hint}; known: {', '.join(self.names()) or 'none'}") \
                from None


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _graph_signature(session: Any) -> tuple[tuple[TensorSpec, ...], tuple[TensorSpec, ...]]:
    def spec(node: Any) -> TensorSpec:
        # A named dynamic axis is its name; an unnamed one (None from onnxruntime) is written "?".
        shape = tuple(d if isinstance(d, int) else ("?" if d is None else str(d)) for d in node.shape)
        return TensorSpec(node.name, shape, _ORT_TYPES.get(node.type, node.type))

    return tuple(spec(n) for n in session.get_inputs()), tuple(spec(n) for n in session.get_outputs())


def signature_problems(entry: ModelEntry, session: Any) -> list[str]:
    """How the session's graph inputs/outputs differ from the manifest (empty when they agree)."""
    inputs, outputs = _graph_signature(session)
    problems = []
    for kind, expected, actual in (("inputs", entry.inputs, inputs), ("outputs", entry.outputs, outputs)):
        if expected != actual:
            problems.append(f"graph {kind} are [{'; '.join(t.describe() for t in actual)}], manifest says "
                            f"[{'; '.join(t.describe() for t in expected)}]")
    return problems


@dataclass(frozen=True)
class SessionConfig:
    """Inference session settings.

    providers: preferred execution providers, best first ("tensorrt", "cuda", "cpu" or full
        onnxruntime names); unavailable ones are skipped with a warning, CPU is always added last.
        The "opencv" engine runs on the CPU whatever they say.
    intra_op_threads: threads inside one operator (0 = the engine's default: one per core).
        For "opencv" this is OpenCV's thread count, one setting for the whole process.
    graph_optimization: "disable", "basic", "extended" or "all" (onnxruntime only).
    engine: "onnxruntime" or "opencv" (OpenCV's DNN module).
    """

    providers: tuple[str, ...] = ("cpu",)
    intra_op_threads: int = 2
    inter_op_threads: int = 1
    graph_optimization: str = "all"
    engine: str = "onnxruntime"

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {self.engine!r}")
        if self.intra_op_threads < 0 or self.inter_op_threads < 0:
            raise ValueError("thread counts must be >= 0")
        if self.graph_optimization not in _GRAPH_OPTIMISATION:
            raise ValueError(f"graph_optimization must be one of {_GRAPH_OPTIMISATION}, "
                             f"got {self.graph_optimization!r}")
        if not self.providers:
            raise ValueError("providers must name at least one execution provider")

    def resolved_providers(self, available: list[str] | None = None) -> list[str]:
        """The providers to ask onnxruntime for, in order, keeping only those it has."""
        import onnxruntime as ort

        available = list(available if available is not None else ort.get_available_providers())
        chosen: list[str] = []
        for name in self.providers:
            full = PROVIDER_ALIASES.get(name.lower(), name)
            if full in available:
                if full not in chosen:
                    chosen.append(full)
            else:
                log.warning("execution provider %s is not available in this onnxruntime (has %s); skipping it",
                            full, ", ".join(available), extra={"provider": full})
        if CPU_PROVIDER not in chosen:
            chosen.append(CPU_PROVIDER)
        return chosen


class OpenCVSession:
    """OpenCV's DNN engine (``cv2.dnn.readNetFromONNX``) behind the calls onboard code makes of an
    onnxruntime session: ``run(output_names, feeds)`` → list of arrays, and ``get_providers()``.

    It runs on OpenCV's own CPU backend. ``threads`` > 0 sets OpenCV's thread count
    (``cv2.setNumThreads``), which is one setting for the whole process (resizes included);
    0 leaves it as it is. Raises ``ModelError`` when OpenCV cannot parse the graph.
    """

    def __init__(self, path: Path, threads: int = 0) -> None:
        import cv2

        try:
            self.net = cv2.dnn.readNetFromONNX(str(path))
        except cv2.error as exc:
            raise ModelError(f"OpenCV DNN cannot read {Path(path).name}: {_cv_message(exc)}") from exc
        if threads > 0:
            cv2.setNumThreads(threads)
        self.threads = threads
        self.output_names = tuple(self.net.getUnconnectedOutLayersNames())

    def get_providers(self) -> list[str]:
        return [OPENCV_PROVIDER]

    def run(self, output_names: list[str] | None, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        """The named outputs (all, in the graph's order, when None) for ``feeds`` (name → array)."""
        for name, array in feeds.items():
            self.net.setInput(array, name)
        names = list(output_names) if output_names else list(self.output_names)
        return list(self.net.forward(names))


def _cv_message(exc: Exception) -> str:
    """The meaningful line of an OpenCV error (its text ends with the failed check)."""
    lines = [ln.strip() for ln in str(exc).strip().splitlines() if ln.strip()]
    return lines[-1] if lines else type(exc).__name__


def make_session(path: Path, config: SessionConfig = SessionConfig()) -> Any:
    """A session for ``path`` under ``config`` (no manifest checks): an ``onnxruntime.InferenceSession``,
    or an ``OpenCVSession`` for the "opencv" engine."""
    if config.engine == "opencv":
        return OpenCVSession(path, config.intra_op_threads)
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = config.intra_op_threads
    options.inter_op_num_threads = config.inter_op_threads
    options.graph_optimization_level = {
        "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
        "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
        "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    }[config.graph_optimization]
    options.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=options, providers=config.resolved_providers())


@dataclass
class LoadedModel:
    """A verified model and its session; ``run`` takes and returns numpy arrays by name."""

    entry: ModelEntry
    session: Any
    providers: tuple[str, ...]

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        expected = {t.name: t for t in self.entry.inputs}
        if set(feeds) != set(expected):
            raise ModelError(f"{self.entry.name}: inputs are {sorted(expected)}, got {sorted(feeds)}")
        for name, array in feeds.items():
            spec = expected[name]
            if array.dtype != np.dtype(spec.dtype):
                raise ModelError(f"{self.entry.name}: input '{name}' must be {spec.dtype}, got {array.dtype}")
            if len(array.shape) != len(spec.shape) or any(
                    isinstance(d, int) and d != a for d, a in zip(spec.shape, array.shape, strict=True)):
                raise ModelError(f"{self.entry.name}: input '{name}' must be {spec.describe()}, got shape "
                                 f"{array.shape}")
        values = self.session.run([t.name for t in self.entry.outputs], feeds)
        return {t.name: v for t, v in zip(self.entry.outputs, values, strict=True)}


def verify_file(entry: ModelEntry) -> None:
    """Raise ``ModelError`` unless the file exists and its SHA-256 is the manifest's."""
    if not entry.path.is_file():
        raise ModelError(f"model '{entry.name}': file {entry.path} not found")
    actual = file_sha256(entry.path)
    if actual != entry.sha256:
        raise ModelError(f"model '{entry.name}': {entry.path.name} has SHA-256 {actual}, manifest says "
                         f"{entry.sha256}; refusing a file that is not the one recorded")


def load_model(name_or_entry: str | ModelEntry, config: SessionConfig = SessionConfig(),
               manifest: Manifest | None = None) -> LoadedModel:
    """Verify hash and graph signature against the manifest, then return the model and its session."""
    if isinstance(name_or_entry, ModelEntry):
        entry = name_or_entry
    else:
        entry = (manifest or Manifest.load()).entry(name_or_entry)
    verify_file(entry)
    if config.engine == "opencv":
        session: Any = _opencv_session(entry, config)
    else:
        try:
            session = make_session(entry.path, config)
        except Exception as exc:  # onnxruntime raises its own exception types for unreadable graphs
            raise ModelError(f"model '{entry.name}': onnxruntime cannot load {entry.path.name}: {exc}") from exc
        problems = signature_problems(entry, session)
        if problems:
            raise ModelError(f"model '{entry.name}': " + "; ".join(problems))
    providers = tuple(session.get_providers())
    log.info("loaded model %s", entry.name, extra={"model": entry.name, "engine": config.engine,
                                                     "providers": list(providers),
                                                     "intra_op_threads": config.intra_op_threads})
    return LoadedModel(entry, session, providers)


def _opencv_session(entry: ModelEntry, config: SessionConfig) -> OpenCVSession:
    """An OpenCV DNN session of ``entry``, checked by one run on zeros of the manifest's input shapes:
    OpenCV cannot list a graph's tensors, so the outputs' shapes and dtypes are compared instead
    (ModelError when OpenCV cannot read or run the graph, or its outputs differ)."""
    try:
        session = OpenCVSession(entry.path, config.intra_op_threads)
    except ModelError as exc:
        raise ModelError(f"model '{entry.name}': {exc}") from exc
    feeds = {t.name: np.zeros(tuple(d if isinstance(d, int) and d >= 0 else 1 for d in t.shape), np.dtype(t.dtype))
             for t in entry.inputs}
    import cv2

    try:
        values = session.run([t.name for t in entry.outputs], feeds)
    except cv2.error as exc:
        raise ModelError(f"model '{entry.name}': OpenCV DNN cannot run {entry.path.name}: {_cv_message(exc)}") \
            from exc
    for spec, value in zip(entry.outputs, values, strict=True):
        shape_ok = len(spec.shape) == value.ndim and all(
            not isinstance(d, int) or d == a for d, a in zip(spec.shape, value.shape, strict=True))
        if not shape_ok or value.dtype != np.dtype(spec.dtype):
            raise ModelError(f"model '{entry.name}': OpenCV DNN gives output '{spec.name}' "
                             f"{'×'.join(map(str, value.shape))} {value.dtype}, manifest says {spec.describe()}")
    return session


def verify_all(manifest: Manifest) -> dict[str, str | None]:
    """name → None when the model verifies, else the reason it does not."""
    results: dict[str, str | None] = {}
    for name, entry in manifest.entries.items():
        try:
            load_model(entry, SessionConfig(intra_op_threads=1, graph_optimization="disable"))
            results[name] = None
        except ModelError as exc:
            results[name] = str(exc)
    return results
