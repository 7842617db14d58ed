"""One CLI layout: every command has help for every argument, --json, -q/-v after it; Eq. (1)-(5) found in one step."""

from __future__ import annotations

import argparse
import ast
import importlib
from pathlib import Path

import pytest

from espi3d.cli import COMMAND_MODULES, build_parser

SRC = Path(__file__).resolve().parents[2] / "src" / "espi3d"


def _commands():
    p = build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices


def test_every_argument_of_every_command_has_help():
    missing = []
    for name, cmd in _commands().items():
        for act in cmd._actions:
            if isinstance(act, argparse._HelpAction):
                continue
            if not (act.help and act.help.strip()):
                missing.append(f"{name} {act.option_strings or act.dest}")
    assert not missing, missing


@pytest.mark.parametrize("name", sorted(_commands()))
def test_every_command_takes_json_quiet_and_verbose_after_it(name):
    cmd = _commands()[name]
    flags = {s for act in cmd._actions for s in act.option_strings}
    assert {"--json", "-q", "--quiet", "-v", "--verbose"} <= flags, (name, sorted(flags))


def test_the_cli_imports_its_command_modules_explicitly():
    tree = ast.parse((SRC / "cli.py").read_text())
    assert not any(isinstance(n, ast.Name) and n.id == "importlib" for n in ast.walk(tree))
    assert all(hasattr(m, "register") for m in COMMAND_MODULES)


def test_output_folder_has_one_meaning():
    for name, cmd in _commands().items():
        for act in cmd._actions:
            if "--out" in act.option_strings:
                text = act.help.lower()
                if name in ("simulate", "demo"):
                    assert "experiment" in text, (name, act.help)
                else:
                    assert "results folder" in text, (name, act.help)


@pytest.mark.parametrize("module, eq", [("espi3d.phase.retrieval", 1), ("espi3d.displacement", 2),
                                        ("espi3d.camera", 3), ("espi3d.shape.gcp", 4), ("espi3d.matching", 5)])
def test_each_equation_is_named_in_its_module_first_line(module, eq):
    doc = importlib.import_module(module).__doc__
    assert f"Eq. ({eq})" in doc.splitlines()[0]
