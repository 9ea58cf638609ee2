"""The paper's experiments (Marban et al. 2019, §5) on this project's data: `estimator experiments`.

- `config`: budgets (`BUDGETS["full"]`, `BUDGETS["quick"]`) and the cases and cells studied.
- `runner`: trains every model once (one shared CNN), scores them, returns the results.
- `predictions`: batch predictions from the training caches, tool noise, the streaming check.
- `figures`, `report`: the PNGs and report.md, the paper's figure beside ours.
- `synthetic`: tiny synthetic episodes for `--quick`, CI and the tests.
"""

from estimator.experiments.config import (
    BUDGETS,
    CASES,
    CELLS,
    ExperimentBudget,
    ExperimentOptions,
)
from estimator.experiments.runner import (
    ExperimentResult,
    Study,
    paper_tables,
    run_experiments,
)
from estimator.experiments.synthetic import write_synthetic_episodes

__all__ = [
    "BUDGETS",
    "CASES",
    "CELLS",
    "ExperimentBudget",
    "ExperimentOptions",
    "ExperimentResult",
    "Study",
    "paper_tables",
    "run_experiments",
    "write_synthetic_episodes",
]
