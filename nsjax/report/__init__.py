"""One self-contained HTML page per run, to look at before reading its JSON.

    write_sim_report(out_dir, report, scenes=..., rollouts=...)   # nsjax sim: OUT/index.html
    write_eval_report(config, out_dir, metrics)                    # nsjax eval: WORKDIR/eval/index.html

`html` holds the shared pieces (escaping, tables, the page shell, reading
inputs with errors that name the file and field); `sim` and `eval` build
their pages as strings from the runs' metrics and write them with the
images they link, all under the run's own folder with relative links.
"""

from nsjax.report.html import ReportInputError
from nsjax.report.sim import write_sim_report

__all__ = ["ReportInputError", "write_sim_report"]
