"""HIL reports: results.json (every figure, machine-readable), junit.xml (for CI systems),
report.html (self-contained: plots inlined) and report.md."""

from __future__ import annotations

import base64
import html
import json
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from xml.etree import ElementTree as ET

#: Where a figure comes from: the judge (the simulator's record and the scenario's definition) or
#: the daemon's own report (its logs, health, loop statistics), which is information only.
FIGURE_SOURCES = ("judge", "daemon")
_OPS = {"<=": lambda v, lim: v <= lim, ">=": lambda v, lim: v >= lim, "<": lambda v, lim: v < lim,
        ">": lambda v, lim: v > lim, "==": lambda v, lim: v == lim}


@dataclass(frozen=True)
class Figure:
    """One measured figure and, when it is judged, its criterion (value <op> limit).

    ``source = "daemon"`` marks what the daemon says about itself: such a figure is shown in the
    report and can never carry a limit (ValueError), so it never decides a verdict."""

    name: str
    value: float | None
    unit: str = ""
    limit: float | None = None
    op: str = "<="
    description: str = ""
    source: str = "judge"

    def __post_init__(self) -> None:
        if self.op not in _OPS:
            raise ValueError(f"figure {self.name}: unknown op {self.op!r}; one of {', '.join(_OPS)}")
        if self.source not in FIGURE_SOURCES:
            raise ValueError(f"figure {self.name}: unknown source {self.source!r}; one of {FIGURE_SOURCES}")
        if self.source == "daemon" and self.limit is not None:
            raise ValueError(f"figure {self.name} is the daemon's own report and cannot carry a pass criterion")

    @property
    def judged(self) -> bool:
        return self.limit is not None

    @property
    def passed(self) -> bool:
        if self.limit is None:
            return True
        if self.value is None:
            return False
        return bool(_OPS[self.op](self.value, self.limit))

    def criterion(self) -> str:
        return "" if self.limit is None else f"{self.op} {self.limit:g} {self.unit}".strip()


@dataclass
class CellResult:
    """The outcome of one HIL cell (robot × scenario × fault).

    A cell passes when it ran without error, produced at least one judged figure and every judged
    figure passed. A cell expected to fail (``expect = "fail"``, a negative control) passes when it
    ran without error and every figure named in ``expect_failed`` was judged and failed: it failed
    for the stated reason, not by crashing."""

    name: str
    robot: str
    scenario: str
    fault: str = "none"
    figures: list[Figure] = field(default_factory=list)
    plots: list[Path] = field(default_factory=list)
    logs: dict[str, str] = field(default_factory=dict)
    error: str | None = None
    duration_s: float = 0.0
    expect: str = "pass"
    expect_failed: tuple[str, ...] = ()
    control: str = "none"

    @property
    def judged_figures(self) -> list[Figure]:
        return [f for f in self.figures if f.judged]

    @property
    def verdict_without_expectation(self) -> bool:
        """Whether the cell itself passed (before ``expect`` is applied)."""
        judged = self.judged_figures
        return self.error is None and bool(judged) and all(f.passed for f in judged)

    @property
    def passed(self) -> bool:
        if self.expect == "fail":
            return self.error is None and not self.missing_expected_failures()
        return self.verdict_without_expectation

    def missing_expected_failures(self) -> list[str]:
        """The ``expect_failed`` figures that did not fail (absent, unjudged or passed)."""
        by_name = {f.name: f for f in self.figures}
        return [n for n in self.expect_failed if n not in by_name or not by_name[n].judged or by_name[n].passed]

    def failures(self) -> list[str]:
        if self.expect == "fail":
            out = [f"expected to fail on {name}, which did not fail" for name in self.missing_expected_failures()]
        else:
            out = [f"{f.name} = {_fmt(f.value)} {f.unit}, must be {f.criterion()}" for f in self.figures
                   if not f.passed]
            if self.error is None and not self.judged_figures:
                out.append("no judged figure: a cell that judges nothing has not passed")
        if self.error:
            out.insert(0, self.error)
        return out


def _result_word(f: Figure) -> str:
    """pass / FAIL for a judged figure; "daemon's report" for what the daemon says of itself."""
    if f.source == "daemon":
        return "daemon's report"
    return "" if not f.judged else ("pass" if f.passed else "FAIL")


def _expectation(c: CellResult) -> str:
    if c.expect != "fail":
        return ""
    return (f"Negative control: expected to fail on {', '.join(c.expect_failed)}; "
            f"{'it did' if c.passed else 'it did not'}.")


def _fmt(value: float | None) -> str:
    if value is None:
        return "n/a"
    return f"{value:.4g}"


def write_reports(out_dir: Path, cells: list[CellResult], title: str) -> dict[str, Path]:
    """Write every report format into ``out_dir``; returns their paths by kind."""
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = {"title": title, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "host": platform.node(),
            "machine": f"{platform.machine()}, {platform.system()} {platform.release()}",
            "python": platform.python_version()}
    paths = {"json": out_dir / "results.json", "junit": out_dir / "junit.xml",
             "html": out_dir / "report.html", "markdown": out_dir / "report.md"}
    paths["json"].write_text(json.dumps(_as_json(meta, cells, out_dir), indent=2))
    paths["junit"].write_text(_junit(title, cells))
    paths["html"].write_text(_html(meta, cells, out_dir))
    paths["markdown"].write_text(_markdown(meta, cells, out_dir))
    return paths


def _as_json(meta: dict, cells: list[CellResult], out_dir: Path) -> dict:
    return {
        **meta,
        "passed": all(c.passed for c in cells),
        "cells": [{
            "name": c.name, "robot": c.robot, "scenario": c.scenario, "fault": c.fault,
            "control": c.control, "expect": c.expect, "expect_failed": list(c.expect_failed),
            "passed": c.passed, "error": c.error, "duration_s": round(c.duration_s, 2),
            "figures": {f.name: {**asdict(f), "passed": f.passed} for f in c.figures},
            "plots": [str(p.relative_to(out_dir)) if p.is_relative_to(out_dir) else str(p) for p in c.plots],
        } for c in cells],
    }


def _junit(title: str, cells: list[CellResult]) -> str:
    suite = ET.Element("testsuite", name=title, tests=str(len(cells)),
                       failures=str(sum(1 for c in cells if not c.passed and c.error is None)),
                       errors=str(sum(1 for c in cells if c.error is not None)),
                       time=f"{sum(c.duration_s for c in cells):.3f}")
    for c in cells:
        case = ET.SubElement(suite, "testcase", classname=f"hil.{c.robot}.{c.scenario}", name=c.name,
                             time=f"{c.duration_s:.3f}")
        if c.error is not None:
            ET.SubElement(case, "error", message=c.error[:200]).text = c.error
        elif not c.passed:
            msg = "; ".join(c.failures())
            ET.SubElement(case, "failure", message=msg[:200]).text = msg
        lines = [f"{f.name} = {_fmt(f.value)} {f.unit} {f.criterion()}".rstrip() for f in c.figures]
        ET.SubElement(case, "system-out").text = "\n".join(lines)
    ET.indent(suite)
    return ET.tostring(suite, encoding="unicode", xml_declaration=True)


_CSS = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1100px;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:left}
.pass{color:#17702b;font-weight:bold}.fail{color:#b00020;font-weight:bold}
img{max-width:100%;border:1px solid #eee;margin:0.5em 0}pre{background:#f6f6f6;padding:8px;overflow-x:auto;
font-size:12px}"""


def _html(meta: dict, cells: list[CellResult], out_dir: Path) -> str:
    esc = html.escape
    ok = all(c.passed for c in cells)
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{esc(meta['title'])}</title>"
             f"<style>{_CSS}</style></head><body>",
             f"<h1>{esc(meta['title'])}</h1>",
             f"<p>{esc(meta['created'])} · {esc(meta['machine'])} · Python {esc(meta['python'])} · "
             f"<span class='{'pass' if ok else 'fail'}'>{'PASSED' if ok else 'FAILED'}</span></p>",
             "<h2>Summary</h2><table><tr><th>cell</th><th>robot</th><th>scenario</th><th>fault</th>"
             "<th>result</th><th>key figures</th></tr>"]
    for c in cells:
        key = ", ".join(f"{esc(f.name)} {_fmt(f.value)} {esc(f.unit)} ({esc(f.criterion())})"
                        for f in c.figures if f.judged)
        parts.append(f"<tr><td><a href='#{esc(c.name)}'>{esc(c.name)}</a></td><td>{esc(c.robot)}</td>"
                     f"<td>{esc(c.scenario)}</td><td>{esc(c.fault)}</td>"
                     f"<td class='{'pass' if c.passed else 'fail'}'>{'pass' if c.passed else 'FAIL'}</td>"
                     f"<td>{key}</td></tr>")
    parts.append("</table>")
    for c in cells:
        parts.append(f"<h2 id='{esc(c.name)}'>{esc(c.name)}</h2>")
        if c.error:
            parts.append(f"<p class='fail'>{esc(c.error)}</p>")
        if _expectation(c):
            parts.append(f"<p>{esc(_expectation(c))}</p>")
        parts.append("<table><tr><th>figure</th><th>value</th><th>criterion</th><th>result</th>"
                     "<th>meaning</th></tr>")
        for f in c.figures:
            res = _result_word(f)
            parts.append(f"<tr><td>{esc(f.name)}</td><td>{_fmt(f.value)} {esc(f.unit)}</td>"
                         f"<td>{esc(f.criterion())}</td><td class='{res.lower()}'>{res}</td>"
                         f"<td>{esc(f.description)}</td></tr>")
        parts.append("</table>")
        for plot in c.plots:
            if plot.exists():
                data = base64.b64encode(plot.read_bytes()).decode("ascii")
                parts.append(f"<img alt='{esc(plot.name)}' src='data:image/png;base64,{data}'>")
        for name, text in c.logs.items():
            parts.append(f"<h3>{esc(name)}</h3><pre>{esc(text)}</pre>")
    parts.append("</body></html>")
    return "\n".join(parts)


def _markdown(meta: dict, cells: list[CellResult], out_dir: Path) -> str:
    ok = all(c.passed for c in cells)
    lines = [f"# {meta['title']}", "", f"{meta['created']} · {meta['machine']} · "
             f"{'PASSED' if ok else 'FAILED'}", ""]
    for c in cells:
        lines += [f"## {c.name}: {'pass' if c.passed else 'FAIL'}", ""]
        if c.error:
            lines += [f"Error: {c.error}", ""]
        if _expectation(c):
            lines += [_expectation(c), ""]
        lines += ["| figure | value | criterion | result |", "|---|---|---|---|"]
        for f in c.figures:
            res = _result_word(f)
            lines.append(f"| {f.name} | {_fmt(f.value)} {f.unit} | {f.criterion()} | {res} |")
        lines.append("")
        for plot in c.plots:
            rel = plot.relative_to(out_dir) if plot.is_relative_to(out_dir) else plot
            lines.append(f"![{plot.stem}]({rel})")
        lines.append("")
    return "\n".join(lines)
