"""The report: one self-contained HTML page of an experiment's results (``espi3d report``).

:func:`run_report` writes ``results/report/index.html`` (the 3D model carrying a field with a
state slider, the Fig. 9 curves, the static figures and the tables) and the figures as files.
"""

from .stage import ReportConfig, report_path, run_report

__all__ = ["ReportConfig", "report_path", "run_report"]
