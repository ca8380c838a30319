"""Reports of finished runs: Table I (markdown), Fig. 4 (a bar chart), failure kinds, assembly from work
directories. Used by `experiments/table1.py`; every function works on run records (summary.json,
config.json, metrics.jsonl), so a table can be rebuilt anywhere from committed records."""

from dense6d_jax.report.assembly import assemble, assemble_variant, find_seed_runs, readout_summary, variant_label
from dense6d_jax.report.failures import failure_kinds
from dense6d_jax.report.figure import fig_caption, fig_title, plot_fig4
from dense6d_jax.report.table import COLUMNS, PAPER, config_line, mean_se, per_config_lines, render_table

__all__ = ["PAPER", "COLUMNS", "mean_se", "render_table", "per_config_lines", "config_line", "failure_kinds",
           "readout_summary", "find_seed_runs", "assemble", "assemble_variant", "variant_label", "plot_fig4", "fig_caption", "fig_title"]
