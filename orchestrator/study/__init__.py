"""Study files by level: `spec` (the file: schema, validation, comment-keeping edits), `expand`
(the file -> runs), `plan` (runs + what the tracking store knows -> what is left). Pure: none of
them imports the queue, the tracking store or the report; launching is orchestrator.launch."""

from orchestrator.study.expand import (
    PlannedRun,
    Study,
    expand,
    flatten_overrides,
    load_study,
    parse_study,
    with_overrides,
    with_seeds,
)
from orchestrator.study.plan import PlanEntry, RunRecord, RunState, make_plan, remaining_seconds, run_state
from orchestrator.study.spec import (
    DEFAULT_METRICS,
    PACKAGE_STUDIES,
    SEED_KEY,
    ParamSpec,
    Reference,
    SeedRule,
    StudySpec,
    TuneSpec,
    Until,
    add_row,
    list_studies,
    read_raw,
    study_path,
)

__all__ = [
    "DEFAULT_METRICS", "PACKAGE_STUDIES", "SEED_KEY", "ParamSpec", "PlanEntry", "PlannedRun", "Reference",
    "RunRecord", "RunState", "SeedRule", "Study", "StudySpec", "TuneSpec", "Until", "with_seeds", "add_row", "expand", "flatten_overrides",
    "list_studies", "load_study", "make_plan", "parse_study", "read_raw", "remaining_seconds", "run_state",
    "study_path", "with_overrides",
]
