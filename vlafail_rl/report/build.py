"""Assembles the report: Markdown plus a self-contained HTML page (figures inlined as PNG).

Sections: the aims checked on these results, the Table 1 analogue (AUCPR, AUCPDT), the
threshold-dependent tables, the ablations, the test-set composition, and per task the PR /
PDT curves and example score traces.
"""

from __future__ import annotations

import base64
import html
import json
import math
import platform
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from vlafail_rl.report.figures import curves_figure, suite_recall_figure, traces_figure
from vlafail_rl.report.readings import (
    acc_grid_tables,
    executed_tables,
    per_suite_tables,
    protocol_tables,
    reading_docs,
    time_warnings,
    vmin_lines,
)
from vlafail_rl.report.statistics import sampling_line, statistics_items
from vlafail_rl.report.tables import (
    Table,
    ablation_tables,
    aims,
    data_table,
    main_tables,
    threshold_tables,
)

__all__ = ["baselines_line", "build_report", "environment_info"]

CSS = """
body { font-family: system-ui, sans-serif; max-width: 1100px; margin: 2em auto; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.2em; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: right; }
th { background: #f3f3f3; } td:first-child, th:first-child { text-align: left; }
img { max-width: 100%; } .note { color: #666; font-size: 0.85em; } code { background: #f5f5f5; }
"""


def environment_info() -> dict[str, str]:
    """Versions and machine, for the report's reproducibility section."""
    import mani_skill
    import tensordict
    import torch
    import torchrl

    import vlafail_rl

    return {
        "vlafail_rl": vlafail_rl.__version__,
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "mani_skill": getattr(mani_skill, "__version__", "?"),
        "python": platform.python_version(),
        "machine": f"{platform.machine()}, {_cpu_count()} CPU cores, {platform.system()}",
    }


def _cpu_count() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _task_figures(
    run: Mapping[str, Any], doc: Mapping[str, Any], fig_dir: Path
) -> list[tuple[str, Path]]:
    from vlafail_rl.data.scores import load_scores
    from vlafail_rl.detectors import detector_names, fail_scores

    task = doc["task"]
    ts = load_scores(run["scores"][0]["path"])
    names = [d for d in detector_names(("live", "replay")) if d in ts.test]
    curves = {d: ts.test[d] for d in names}
    curves["fail"] = fail_scores(ts.test)
    n_main = str(max(int(n) for n in doc["thresholds"]))
    # JSON stores an infinite threshold (too few calibration episodes) as null.
    taus = {k: math.inf if v is None else float(v) for k, v in doc["thresholds"][n_main].items()}
    out = [
        (
            f"{task}: PR and PDT curves (seed 0)",
            curves_figure(task, curves, ts.failed, fig_dir / f"{task}_curves.png"),
        )
    ]
    traces = traces_figure(task, ts.test, ts.test_meta, taus, fig_dir / f"{task}_traces.png")
    if traces is not None:
        out.append((f"{task}: score traces of a successful and a failed episode", traces))
    return out


def baselines_line(config: Mapping[str, Any]) -> str | None:
    """The replayed baselines and their policy samples per step, in words (None for a
    config that does not record them, or names no baseline)."""
    base = config.get("baselines")
    if not isinstance(base, Mapping) or not base.get("detectors"):
        return None
    from vlafail_rl.detectors.registry import title

    names = ", ".join(title(str(d)) for d in base["detectors"])
    n = int(base.get("samples", 32))
    paper = "the paper's count" if n == 32 else "the paper uses 32"
    return f"Baselines ({names}): {n} policy samples per replayed step ({paper})."


def build_report(
    out_dir: Path,
    runs: Sequence[Mapping[str, Any]],
    config: Mapping[str, Any],
    figures: bool = True,
    extra_sections: Sequence[tuple[str, Sequence[str | tuple[str, Path]]]] = (),
) -> dict[str, Path]:
    """Writes ``report.md``, ``report.html`` and ``figures/`` into ``out_dir``.

    Args:
        runs: per task, the result of :func:`vlafail_rl.pipeline.stages.run_task`.
        config: the pipeline config (shown in the report).
        figures: render the PNG figures.
        extra_sections: (title, items) appended, e.g. the overhead benchmark; an item is
            Markdown text or a (caption, PNG path) figure (copied into ``figures/``).

    Returns:
        ``{"markdown": path, "html": path, "metrics": path}``.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    fig_dir = out_dir / "figures"
    docs = [json.loads(Path(r["metrics"]["path"]).read_text()) for r in runs]
    alpha = float(config["alpha"])
    sections: list[tuple[str, list[Table | str | tuple[str, Path]]]] = []
    protocols = list(dict.fromkeys(p for d in docs for p in d.get("protocols", [])))
    aim_items: list[Table | str | tuple[str, Path]] = []
    for protocol in protocols or [None]:
        pdocs = docs if protocol is None else reading_docs(docs, protocol)
        head = "" if protocol is None else f"Under {protocol}:\n"
        aim_items.append(head + "\n".join(f"- {a}" for a in aims(pdocs)))
    sections.append(("Aims checked on these results", aim_items))
    headline = docs[0].get("protocol", "fixed-horizon")
    sampling = " ".join(x for x in (sampling_line(docs), baselines_line(config)) if x)
    sections.append(
        (
            f"Failure detection (Table 1 analogue, {headline})",
            [*main_tables(docs), *([sampling] if sampling else [])],
        )
    )
    stats = statistics_items(docs)
    if stats:
        sections.append((f"Statistics over episodes ({headline})", [*stats]))
    if protocols:
        warnings = time_warnings(docs)
        sections.append(
            (
                "Episode protocols and the Time control",
                [*protocol_tables(docs), "\n".join(f"- {w}" for w in warnings)]
                if warnings
                else [*protocol_tables(docs), "The Time control stays below the best detector "
                      "in every reading."],
            )
        )  # fmt: skip
        suite_items: list[Table | str | tuple[str, Path]] = [*per_suite_tables(docs, alpha)]
        if figures:
            for doc in docs:
                fig = suite_recall_figure(doc, fig_dir / f"{doc['task']}_suites.png")
                if fig is not None:
                    suite_items.append((f"{doc['task']}: recall per suite ({headline})", fig))
        sections.append(("Which detector catches which failure", suite_items))
        grid = [*acc_grid_tables(docs), *executed_tables(docs, runs)]
        if grid:
            sections.append(
                ("ACC settings", ["\n".join(f"- {v}" for v in vmin_lines(docs)), *grid])
            )
    sections.append(
        (f"Threshold-dependent metrics (alpha = {alpha:g})", [*threshold_tables(docs, alpha)])
    )
    abl = ablation_tables(docs)
    if abl:
        sections.append(("Ablations", [*abl]))
    sections.append(("Test rollouts", [data_table(docs, runs)]))
    if figures:
        figs: list[Table | str | tuple[str, Path]] = []
        for run, doc in zip(runs, docs, strict=True):
            figs += _task_figures(run, doc, fig_dir)
        sections.append(("Figures", figs))
    for title, items in extra_sections:
        body: list[Table | str | tuple[str, Path]] = []
        for item in items:
            if isinstance(item, tuple):
                fig_dir.mkdir(parents=True, exist_ok=True)
                target = fig_dir / Path(item[1]).name
                shutil.copy2(item[1], target)
                body.append((item[0], target))
            else:
                body.append(item)
        sections.append((title, body))
    env = environment_info()
    repro = "\n".join(f"- {k}: `{v}`" for k, v in env.items())
    cfg_json = json.dumps(config, indent=2, default=str)
    sections.append(("Reproducibility", [repro, f"```json\n{cfg_json}\n```"]))

    md = ["# vlafail-rl failure-detection report", ""]
    body_html = ["<h1>vlafail-rl failure-detection report</h1>"]
    for title, items in sections:
        md += [f"## {title}", ""]
        body_html.append(f"<h2>{html.escape(title)}</h2>")
        for item in items:
            if isinstance(item, Table):
                md += [item.to_markdown(), ""]
                body_html.append(item.to_html())
            elif isinstance(item, tuple):
                caption, path = item
                md += [f"![{caption}](figures/{path.name})", ""]
                data = base64.b64encode(path.read_bytes()).decode()
                body_html.append(
                    f"<figure><img src='data:image/png;base64,{data}' alt='{html.escape(caption)}'>"
                    f"<figcaption>{html.escape(caption)}</figcaption></figure>"
                )
            else:
                md += [item, ""]
                body_html.append(_markdownish_to_html(item))
    md_path = out_dir / "report.md"
    md_path.write_text("\n".join(md))
    html_path = out_dir / "report.html"
    html_path.write_text(
        "<!doctype html><html><head><meta charset='utf-8'><title>vlafail-rl report</title>"
        f"<style>{CSS}</style></head><body>\n" + "\n".join(body_html) + "\n</body></html>\n"
    )
    metrics_path = out_dir / "metrics.json"
    metrics_path.write_text(json.dumps({d["task"]: d for d in docs}, indent=2))
    return {"markdown": md_path, "html": html_path, "metrics": metrics_path}


def _markdownish_to_html(text: str) -> str:
    """Bullets, code fences and paragraphs: the little Markdown the report's prose uses."""
    if text.startswith("```"):
        inner = text.strip("`").split("\n", 1)[-1]
        return f"<pre><code>{html.escape(inner)}</code></pre>"
    lines = text.splitlines()
    if lines and all(line.startswith("|") for line in lines):
        rows = [[c.strip() for c in line.strip("|").split("|")] for line in lines]
        body = [r for r in rows[1:] if not all(set(c) <= {"-"} for c in r)]
        return Table("", rows[0], body).to_html()
    if any(line.startswith("- ") for line in lines):  # lists, with any lines around them
        out, items = [], []
        for line in [*lines, ""]:
            if line.startswith("- "):
                items.append(f"<li>{html.escape(line[2:]).replace('`', '')}</li>")
                continue
            if items:
                out.append(f"<ul>{''.join(items)}</ul>")
                items = []
            if line.strip():
                out.append(f"<p>{html.escape(line)}</p>")
        return "".join(out)
    return "".join(f"<p>{html.escape(p)}</p>" for p in text.split("\n\n"))
