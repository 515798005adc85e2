"""What every console script of this package shares, so they compose in a shell the same way:

- the one result on stdout (a run path, a model path, a summary, or JSON with `--json`), everything else (progress,
  tables about the work, warnings, errors) on stderr, so `RUN=$(collect ...)` holds the run's path;
- `--version`: the package version and the commit it runs from (orchestrator.version), on stdout, exit 0;
- help that states every option's default (`HelpFormatter`) and ends with the verb's exit codes.
"""

from __future__ import annotations

import argparse
import sys

from orchestrator.version import SOFTWARE_VERSION, software_commit


def version_text(prog: str) -> str:
    """`collect (pspd-lab) 0.1.0, commit 8b07d35c1f2a`: what `--version` prints (no commit outside a checkout)."""
    commit = software_commit()
    return f"{prog} (pspd-lab) {SOFTWARE_VERSION}" + (f", commit {commit[:12]}" if commit else "")


class _VersionAction(argparse.Action):
    """argparse's own version action, except that the commit is looked up (one `git` call) only when asked."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="print the software version and commit, then exit 0"):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(version_text(parser.prog), file=sys.stdout, flush=True)
        parser.exit(0)


def add_version(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--version", action=_VersionAction)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the description's line breaks (its examples and exit codes) and appends "(default: X)" to an option's
    help, unless the help already states its default, the option is a flag or required, or its default is None
    (then the help says what happens without it)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (not action.option_strings or action.required or "default" in text
                or action.default is None or action.default is argparse.SUPPRESS
                or isinstance(action.default, bool)):
            return text
        return f"{text} (default: %(default)s)"


def parser(prog: str, description: str, **kwargs) -> argparse.ArgumentParser:
    """An ArgumentParser with this package's help layout and `--version`."""
    p = argparse.ArgumentParser(prog=prog, description=description, formatter_class=HelpFormatter, **kwargs)
    add_version(p)
    return p
