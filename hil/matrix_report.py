"""Reports of a matrix run, and the comparison of two runs.

- ``results.json``: run metadata (matrix, jobs, executor, machine, start/end, wall time) and every
  figure of every cell with its criterion and verdict, the cell's fault windows and plots.
- ``junit.xml``: one testcase per cell (failure = a criterion missed, error = the cell broke or
  timed out), for CI systems.
- ``report.html``: one self-contained page: the summary table (pass/fail per cell, the judged
  figures against their criteria), and per cell its figures, fault windows, plots (PNG, inlined)
  and log excerpts.
- ``report.md``: the summary table in Markdown.

``compare_runs(a, b)``: two runs (their results.json or folders) → per-cell pass/fail changes and
figure deltas; ``regressions`` are the cells that passed in A and fail in B.
"""

from __future__ import annotations

import base64
import html
import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any
from xml.etree import ElementTree as ET

from hil.report import CellResult, Figure

if TYPE_CHECKING:
    from hil.runner import CellRecord, MatrixRun

RESULTS_FORMAT = "jetbridge-hil-results/1"
FAULTS_FILE = "faults.json"


def _fmt(value: float | None) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return f"{value:.4g}"


def _figure_text(f: Figure) -> str:
    """``name = value unit criterion``, e.g. ``rms_position_error = 0.0058 m <= 0.02 m``."""
    return " ".join(p for p in (f.name, "=", _fmt(f.value), f.unit, f.criterion()) if p)


def fault_windows(folder: Path) -> list[dict[str, Any]]:
    """The fault windows a cell recorded (``faults.json``: [{kind, start_s, end_s, ...}]), or []."""
    try:
        data = json.loads((folder / FAULTS_FILE).read_text())
    except (OSError, json.JSONDecodeError):
        return []
    return [w for w in data if isinstance(w, dict)] if isinstance(data, list) else []


def _plots(result: CellResult, folder: Path) -> list[Path]:
    listed = [p for p in result.plots if p.suffix.lower() == ".png" and p.exists()]
    return listed or sorted(folder.glob("*.png"))


def _rel(path: Path, base: Path) -> str:
    return str(path.relative_to(base)) if path.is_relative_to(base) else str(path)


def _cell_json(record: CellRecord, out_dir: Path) -> dict[str, Any]:
    c, r = record.cell, record.result
    cell = c.to_dict()
    return {
        "name": c.name, "robot": c.robot, "scenario": c.scenario, "fault": c.fault, "seed": c.seed,
        "tags": cell["tags"], "params": cell["params"], "fault_params": cell["fault_params"],
        "criteria": cell["criteria"], "timeout_s": c.timeout_s,
        "status": record.status, "host": record.host, "passed": r.passed, "error": r.error,
        "failures": r.failures(), "duration_s": round(r.duration_s, 3), "folder": _rel(record.folder, out_dir),
        "figures": {f.name: {**asdict(f), "judged": f.judged, "passed": f.passed} for f in r.figures},
        "plots": [_rel(p, out_dir) for p in _plots(r, record.folder)],
        "fault_windows": fault_windows(record.folder),
    }


def results_document(run: MatrixRun) -> dict[str, Any]:
    """The content of results.json."""
    passed = sum(r.result.passed for r in run.records)
    return {"format": RESULTS_FORMAT, **run.meta, "passed": run.passed,
            "counts": {"cells": len(run.matrix.cells), "finished": len(run.records), "passed": passed,
                       "failed": len(run.records) - passed},
            "cells": [_cell_json(r, run.out_dir) for r in run.records]}


def write_matrix_reports(run: MatrixRun) -> dict[str, Path]:
    """Write results.json, junit.xml, report.html and report.md into the run's folder."""
    out = run.out_dir
    doc = results_document(run)
    paths = {"json": out / "results.json", "junit": out / "junit.xml", "html": out / "report.html",
             "markdown": out / "report.md"}
    paths["json"].write_text(json.dumps(doc, indent=1, default=str) + "\n")
    paths["junit"].write_text(junit_xml(run))
    paths["html"].write_text(html_report(run, doc))
    paths["markdown"].write_text(markdown_report(doc))
    return paths


def junit_xml(run: MatrixRun) -> str:
    records = run.records
    errors = [r for r in records if r.result.error is not None]
    failures = [r for r in records if r.result.error is None and not r.result.passed]
    suite = ET.Element("testsuite", name=f"hil.{run.matrix.name}", tests=str(len(records)),
                       failures=str(len(failures)), errors=str(len(errors)),
                       time=f"{float(run.meta.get('wall_s', 0.0)):.3f}", timestamp=str(run.meta.get("start", "")),
                       hostname=str(run.meta.get("host", "")))
    for record in records:
        r = record.result
        case = ET.SubElement(suite, "testcase", classname=f"hil.{record.cell.robot}.{record.cell.scenario}",
                             name=record.cell.name, time=f"{r.duration_s:.3f}")
        if r.error is not None:
            text = "\n".join([*r.failures(), *(f"--- {k}\n{v}" for k, v in r.logs.items())])
            ET.SubElement(case, "error", message=r.error[:300], type=record.status).text = text
        elif not r.passed:
            message = "; ".join(r.failures())
            ET.SubElement(case, "failure", message=message[:300], type="criteria").text = message
        ET.SubElement(case, "system-out").text = "\n".join(_figure_text(f) for f in r.figures)
    ET.indent(suite)
    return ET.tostring(suite, encoding="unicode", xml_declaration=True) + "\n"


_CSS = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1200px;color:#222}
table{border-collapse:collapse;margin:0.8em 0}td,th{border:1px solid #ccc;padding:3px 7px;text-align:left;
vertical-align:top;font-size:14px}.pass{color:#17702b;font-weight:bold}.fail{color:#b00020;font-weight:bold}
.fig{white-space:nowrap;display:inline-block;margin-right:0.8em}img{max-width:100%;border:1px solid #eee;
margin:0.4em 0}pre{background:#f6f6f6;padding:8px;overflow-x:auto;font-size:12px;max-height:24em}
h2{border-top:1px solid #ddd;padding-top:0.6em}"""


def _verdict(ok: bool) -> str:
    return f"<span class='{'pass' if ok else 'fail'}'>{'pass' if ok else 'FAIL'}</span>"


def key_figures_of(record: CellRecord, most: int = 4) -> list[Figure]:
    """The figures of a cell to show in a summary: those the matrix puts criteria on and those that
    fail, or (none of either) its first ``most`` judged figures."""
    named = {c.figure for c in record.cell.criteria}
    judged = [f for f in record.result.figures if f.judged]
    key = [f for f in judged if f.name in named or not f.passed]
    return key or judged[:most]


def html_report(run: MatrixRun, doc: Mapping[str, Any]) -> str:
    """The self-contained HTML report (plots inlined as data URIs)."""
    esc = html.escape
    meta = run.meta
    counts = doc["counts"]
    title = f"jetbridge HIL matrix {run.matrix.name}"
    state = "INTERRUPTED" if run.interrupted else ("PASSED" if run.passed else "FAILED")
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{esc(title)}</title>"
             f"<style>{_CSS}</style></head><body><h1>{esc(title)}</h1>",
             f"<p>{esc(run.matrix.description)}</p>",
             f"<p><span class='{'pass' if run.passed else 'fail'}'>{state}</span>: {counts['passed']} of "
             f"{counts['cells']} cells passed, {counts['failed']} failed"
             + (f", {counts['cells'] - counts['finished']} not run" if counts['finished'] < counts['cells'] else "")
             + f" · {esc(str(meta.get('start', '')))} → {esc(str(meta.get('end', '')))} "
             f"({float(meta.get('wall_s', 0.0)):.0f} s) · {esc(str(meta.get('executor', '')))} · "
             f"{esc(str(meta.get('host', '')))} ({esc(str(meta.get('machine', '')))}, {meta.get('cpus')} CPUs) · "
             f"matrix file {esc(str(meta.get('matrix_file', '')))}</p>",
             "<h2>Summary</h2><table><tr><th>cell</th><th>robot</th><th>scenario</th><th>fault</th><th>seed</th>"
             "<th>result</th><th>time (s)</th><th>key figures against their criteria</th></tr>"]
    for record in run.records:
        c, r = record.cell, record.result
        judged = [f for f in r.figures if f.judged]
        key_figures = key_figures_of(record)
        key = " ".join(f"<span class='fig'>{esc(_figure_text(f))} {_verdict(f.passed)}</span>" for f in key_figures)
        if len(judged) > len(key_figures):
            key += f" <span class='fig'>(+{len(judged) - len(key_figures)} more judged figures, all pass)</span>"
        if r.error:
            key = f"<span class='fail'>{esc(r.error[:160])}</span> " + key
        parts.append(f"<tr><td><a href='#cell-{esc(c.name)}'>{esc(c.name)}</a></td><td>{esc(c.robot)}</td>"
                     f"<td>{esc(c.scenario)}</td><td>{esc(c.fault)}</td><td>{c.seed}</td><td>{_verdict(r.passed)}</td>"
                     f"<td>{r.duration_s:.1f}</td><td>{key}</td></tr>")
    parts.append("</table>")
    for record, cell_doc in zip(run.records, doc["cells"], strict=True):
        parts += _html_cell(record, cell_doc)
    parts.append("</body></html>")
    return "\n".join(parts)


def _html_cell(record: CellRecord, cell_doc: Mapping[str, Any]) -> list[str]:
    esc = html.escape
    c, r = record.cell, record.result
    parts = [f"<h2 id='cell-{esc(c.name)}'>{esc(c.name)} {_verdict(r.passed)}</h2>",
             f"<p>robot {esc(c.robot)} · scenario {esc(c.scenario)} · fault {esc(c.fault)} · seed {c.seed} · "
             f"{r.duration_s:.1f} s · {esc(record.status)} on {esc(record.host)} · folder "
             f"<code>{esc(cell_doc['folder'])}</code></p>"]
    if c.params or c.fault_params:
        parts.append(f"<p>params <code>{esc(json.dumps(dict(c.params)))}</code> fault_params "
                     f"<code>{esc(json.dumps(dict(c.fault_params)))}</code></p>")
    if r.error:
        parts.append(f"<p class='fail'>{esc(r.error)}</p>")
    parts.append("<table><tr><th>figure</th><th>value</th><th>criterion</th><th>result</th><th>meaning</th></tr>")
    for f in r.figures:
        result = _verdict(f.passed) if f.judged else ""
        parts.append(f"<tr><td>{esc(f.name)}</td><td>{_fmt(f.value)} {esc(f.unit)}</td><td>{esc(f.criterion())}</td>"
                     f"<td>{result}</td><td>{esc(f.description)}</td></tr>")
    parts.append("</table>")
    windows = cell_doc["fault_windows"]
    if windows:
        keys = sorted({k for w in windows for k in w} - {"kind", "start_s", "end_s"})
        parts.append("<h3>Fault windows</h3><table><tr><th>kind</th><th>start (s)</th><th>end (s)</th>"
                     + "".join(f"<th>{esc(k)}</th>" for k in keys) + "</tr>")
        for w in windows:
            parts.append(f"<tr><td>{esc(str(w.get('kind')))}</td><td>{_fmt(w.get('start_s'))}</td>"
                         f"<td>{_fmt(w.get('end_s'))}</td>"
                         + "".join(f"<td>{esc(str(w.get(k, '')))}</td>" for k in keys) + "</tr>")
        parts.append("</table>")
    elif c.fault != "none":
        parts.append("<p>No fault windows recorded (faults.json absent).</p>")
    for plot in _plots(r, record.folder):
        data = base64.b64encode(plot.read_bytes()).decode("ascii")
        parts.append(f"<img alt='{esc(plot.name)}' title='{esc(plot.name)}' src='data:image/png;base64,{data}'>")
    logs = dict(r.logs)
    worker_log = record.folder / "worker.log"
    if worker_log.exists() and not any(k.startswith("worker.log") for k in logs):
        logs["worker.log (tail)"] = "\n".join(worker_log.read_text(errors="replace").splitlines()[-15:])
    for name, text in logs.items():
        parts.append(f"<h3>{esc(name)}</h3><pre>{esc(text)}</pre>")
    return parts


def markdown_report(doc: Mapping[str, Any]) -> str:
    counts = doc["counts"]
    lines = [f"# jetbridge HIL matrix {doc.get('matrix')}", "",
             f"{'PASSED' if doc['passed'] else 'FAILED'}: {counts['passed']} of {counts['cells']} cells passed · "
             f"{doc.get('start')} · {float(doc.get('wall_s', 0.0)):.0f} s · {doc.get('executor')}", "",
             "| cell | fault | seed | result | time (s) | judged figures |", "|---|---|---|---|---|---|"]
    for cell in doc["cells"]:
        judged = ", ".join(f"{n} {_fmt(f['value'])} {f['unit']} {f['op']} {f['limit']:g}".replace("  ", " ")
                           for n, f in cell["figures"].items() if f["judged"])
        if cell["error"]:
            judged = f"**{cell['error'][:120]}** " + judged
        lines.append(f"| [{cell['name']}]({cell['folder']}/) | {cell['fault']} | {cell['seed']} | "
                     f"{'pass' if cell['passed'] else '**FAIL**'} | {cell['duration_s']:.1f} | {judged} |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------- compare


def load_results(path: Path) -> dict[str, Any]:
    """A run's results.json (``path`` is the file or the run's folder); ValueError if unreadable."""
    file = path / "results.json" if path.is_dir() else path
    try:
        doc = json.loads(file.read_text())
    except OSError as exc:
        raise ValueError(f"{file}: cannot read ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{file}: not JSON ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("cells"), list):
        raise ValueError(f"{file}: not a HIL results file (no 'cells' list)")
    return doc


@dataclass(frozen=True)
class FigureDelta:
    name: str
    a: float | None
    b: float | None
    unit: str
    passed_a: bool | None
    passed_b: bool | None

    @property
    def delta(self) -> float | None:
        return None if self.a is None or self.b is None else self.b - self.a


@dataclass(frozen=True)
class CellChange:
    name: str
    passed_a: bool | None   # None: the cell is not in that run
    passed_b: bool | None
    figures: tuple[FigureDelta, ...]

    @property
    def change(self) -> str:
        if self.passed_a is None:
            return "new in B"
        if self.passed_b is None:
            return "absent in B"
        if self.passed_a == self.passed_b:
            return "unchanged"
        return "now passes" if self.passed_b else "REGRESSED"


@dataclass(frozen=True)
class Comparison:
    cells: tuple[CellChange, ...]

    @property
    def regressions(self) -> list[str]:
        return [c.name for c in self.cells if c.passed_a and c.passed_b is False]


def compare_runs(a: Mapping[str, Any], b: Mapping[str, Any]) -> Comparison:
    """Per cell (by name, A's order then B's new ones): pass/fail in each run and the figure deltas."""
    cells_a = {c["name"]: c for c in a["cells"]}
    cells_b = {c["name"]: c for c in b["cells"]}
    names = [*cells_a, *(n for n in cells_b if n not in cells_a)]
    changes = []
    for name in names:
        ca, cb = cells_a.get(name), cells_b.get(name)
        figs_a, figs_b = (ca or {}).get("figures", {}), (cb or {}).get("figures", {})
        deltas = []
        for fig in [*figs_a, *(f for f in figs_b if f not in figs_a)]:
            fa, fb = figs_a.get(fig, {}), figs_b.get(fig, {})
            deltas.append(FigureDelta(fig, _number(fa.get("value")), _number(fb.get("value")),
                                      str(fa.get("unit") or fb.get("unit") or ""),
                                      fa.get("passed") if fa.get("judged") else None,
                                      fb.get("passed") if fb.get("judged") else None))
        changes.append(CellChange(name, None if ca is None else bool(ca["passed"]),
                                  None if cb is None else bool(cb["passed"]), tuple(deltas)))
    return Comparison(tuple(changes))


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def format_comparison(comparison: Comparison, label_a: str = "A", label_b: str = "B",
                      all_figures: bool = False) -> str:
    """A plain-text table: one line per cell, then its figures (judged ones, or all) with their deltas."""
    def verdict(p: bool | None) -> str:
        return "-" if p is None else ("pass" if p else "FAIL")

    lines = [f"A = {label_a}", f"B = {label_b}", "",
             f"{'cell':44s} {'A':>5s} {'B':>5s}  change"]
    for cell in comparison.cells:
        lines.append(f"{cell.name:44s} {verdict(cell.passed_a):>5s} {verdict(cell.passed_b):>5s}  {cell.change}")
        for f in cell.figures:
            if not (all_figures or f.passed_a is not None or f.passed_b is not None):
                continue
            if f.a is None and f.b is None:
                continue
            delta = f.delta
            change = ""
            if delta is not None and delta != 0:
                change = f"{delta:+.4g}" + (f" {f.unit}" if f.unit else "")
                change += f" ({100.0 * delta / abs(f.a):+.1f} %)" if f.a else ""
            flag = "  REGRESSED" if f.passed_a and f.passed_b is False else ""
            lines.append(f"    {f.name:40s} {_fmt(f.a):>10s} → {_fmt(f.b):<10s} {change}{flag}".rstrip())
    regressions = comparison.regressions
    lines += ["", f"{len(regressions)} cell(s) passed in A and fail in B" + (": " + ", ".join(regressions)
                                                                          if regressions else "")]
    return "\n".join(lines)
