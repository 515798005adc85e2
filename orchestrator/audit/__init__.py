"""`audit`: verify a run's integrity and data quality before anyone trains on it (issue 4; docs/audit.md).

`audit_run(RUN)` checks a run directory against the run contract (format version 1) and measures it as the paper
does; `repair_run(RUN)` fixes what can be fixed without losing data; `audit_main` is the console script.
"""

from orchestrator.audit.cli import audit_main
from orchestrator.audit.findings import DEFECT, INFO, WARNING, Finding

__all__ = ["audit_main", "audit_run", "repair_run", "Finding", "DEFECT", "WARNING", "INFO"]


def audit_run(*args, **kwargs):
    """See orchestrator.audit.runner.audit_run (imported on first use: numpy, OpenCV and pandas are heavy)."""
    from orchestrator.audit.runner import audit_run as run

    return run(*args, **kwargs)


def repair_run(*args, **kwargs):
    """See orchestrator.audit.repair.repair_run."""
    from orchestrator.audit.repair import repair_run as run

    return run(*args, **kwargs)
