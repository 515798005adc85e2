"""`browse`: the run browser (issue 15.2; docs/browse.md). `runindex` reads a run for it through
`orchestrator.runformat` (a compact index kept up to date while `collect` writes, a cycle's record, photographs,
load trace, the audit's findings); `server` serves one page and its JSON on 127.0.0.1; `static` writes the same
page as files; `page` is the page; `cli` the console script.
"""


def browse_main(argv=None):
    """See orchestrator.browse.cli.browse_main (imported on first use)."""
    from orchestrator.browse.cli import browse_main as main

    return main(argv)


__all__ = ["browse_main"]
