"""Paper-style ablation tables: seed aggregation, intervals, paired tests, exports.

`build_report(study)` reads the study's FINISHED training runs from the tracking store (one per
config hash) with their per-query test outcomes (`test_queries_2d3d.csv`, logged by the runner);
`compute_report(...)` is the pure part (results in, table model out); `render(...)` turns the
table into rich / Markdown / LaTeX / CSV / JSON. `build_reports(by="sequence")` gives one table per
test sequence. Modules: metrics (names), compute (table model), load (tracking store), render.
"""

from orchestrator.report.compute import (
    ALPHA,
    MARKS,
    MIN_SEEDS,
    Cell,
    Design,
    QueryOutcomes,
    Report,
    RowReport,
    RunResult,
    aligned_samples,
    compute_report,
    design_of,
    paired_rows,
    query_samples,
    recorded_parameters,
    resolve_metrics,
    run_value,
)
from orchestrator.report.load import (
    QUERIES_ARTIFACT,
    build_report,
    build_reports,
    holm_over_tables,
    load_results,
    outcomes_from_csv,
    row_parameters,
    sequence_reports,
)
from orchestrator.report.metrics import F1_DEFINITIONS, MetricName, known_metrics, parse_metric, sequences
from orchestrator.report.render import (
    FORMATS,
    LATEX_STYLES,
    Format,
    LatexStyle,
    metric_name,
    render,
    render_many,
    short,
    study_plot_inputs,
)

__all__ = [
    "LATEX_STYLES", "Design", "LatexStyle", "design_of", "holm_over_tables", "paired_rows", "recorded_parameters",
    "ALPHA", "F1_DEFINITIONS", "FORMATS", "MARKS", "MIN_SEEDS", "QUERIES_ARTIFACT", "Cell", "Format", "MetricName",
    "QueryOutcomes", "Report", "RowReport", "RunResult", "aligned_samples", "build_report", "build_reports",
    "compute_report", "known_metrics", "load_results", "metric_name", "outcomes_from_csv", "parse_metric",
    "query_samples", "render", "render_many", "resolve_metrics", "row_parameters", "run_value", "sequence_reports",
    "sequences", "short", "study_plot_inputs",
]
