"""The command line composes (issue 15.3): every verb of pyproject.toml has --version and a --help that lists its
exit codes and states the default of each option that has one; each prints its one result on stdout, so a shell
can chain them."""

from __future__ import annotations

import argparse
import importlib
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from orchestrator.version import SOFTWARE_VERSION

ROOT = Path(__file__).resolve().parents[1]
VERBS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
NOT_YET: dict[str, str] = {}  # verb → why it does not compose yet (an expected failure that flags when fixed)


def _verbs():
    return [pytest.param(name, target, marks=pytest.mark.xfail(reason=NOT_YET[name], strict=True))
            if name in NOT_YET else pytest.param(name, target) for name, target in VERBS.items()]


def _call(target: str, name: str, args: list[str], monkeypatch) -> tuple[int, argparse.ArgumentParser | None]:
    """Run the console script `target` ("module:function") as `name ARGS` would; its exit code and its parser."""
    module, func = target.split(":")
    main = getattr(importlib.import_module(module), func)
    seen: list[argparse.ArgumentParser] = []
    print_help = argparse.ArgumentParser.print_help

    def spy(self, file=None):
        seen.append(self)
        return print_help(self, file)

    monkeypatch.setattr(argparse.ArgumentParser, "print_help", spy)
    monkeypatch.setattr(sys, "argv", [name, *args])
    try:
        code = main()
    except SystemExit as e:
        code = e.code
    return int(code or 0), (seen[0] if seen else None)


@pytest.mark.parametrize("name,target", _verbs())
def test_every_verb_prints_its_version(name, target, monkeypatch, capsys):
    code, _ = _call(target, name, ["--version"], monkeypatch)
    out = capsys.readouterr().out
    assert code == 0 and re.fullmatch(rf"{re.escape(name)} \(pspd-lab\) {re.escape(SOFTWARE_VERSION)}"
                                      r"(, commit [0-9a-f]{12})?\n", out), out


@pytest.mark.parametrize("name,target", _verbs())
def test_every_help_lists_exit_codes_and_says_each_options_default(name, target, monkeypatch, capsys):
    code, parser = _call(target, name, ["--help"], monkeypatch)
    text = capsys.readouterr().out
    assert code == 0 and parser is not None
    assert "Exit codes: 0 " in text and "--version" in text and "stdout" in text
    formatter = parser._get_formatter()
    for action in parser._actions:
        if action.dest in ("help", argparse.SUPPRESS) or "--version" in action.option_strings:
            continue
        said = formatter._get_help_string(action) if action.help else ""
        assert said, f"{name} {action.option_strings or action.dest}: no help text"
        if action.option_strings and action.nargs != 0 and action.default is not None:  # None: "not given"
            assert "default" in said, f"{name} {action.option_strings[0]}: the help states no default: {said!r}"


def test_collect_then_audit_in_a_shell(tmp_path):
    """The issue's own line, through bash: collect's stdout is the run's path and nothing else."""
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    r = subprocess.run(["bash", "-c", 'RUN=$(collect --positions 1 --cycles 2 --quiet) && audit "$RUN" && '
                        'echo "RUN=$RUN"'], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    (run,) = (tmp_path / "runs").iterdir()  # collect's default --out, in the shell's working directory
    assert r.stdout.splitlines()[-1] == f"RUN=runs/{run.name}"
    assert f"audit {run.name} — clean" in r.stdout
    assert "chain: " in r.stderr and "│ cycles" in r.stderr  # the summary went to stderr
