"""Reports of pipeline runs: tables, figures (matplotlib), Markdown/HTML, W&B dashboards."""

from __future__ import annotations

from vlafail_rl.report.build import build_report
from vlafail_rl.report.tables import Table, main_tables, threshold_tables

__all__ = ["Table", "build_report", "main_tables", "threshold_tables"]
