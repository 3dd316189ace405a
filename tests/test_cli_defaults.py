"""Every stage command's option defaults equal its params dataclass's defaults (the command builds the
dataclass from the options, so a default changed in one place only would make `tehor X` and the Python
API disagree)."""

from __future__ import annotations

import dataclasses

import pytest
from typer.main import get_command

from tehor_cli.app import app
from tehor_cli.pipeline import get_stage, stage_names

COMMANDS = get_command(app).commands


@pytest.mark.parametrize("name", [n for n in stage_names() if n in COMMANDS])
def test_option_defaults_match_the_params_dataclass(name):
    params_cls = get_stage(name).params
    defaults = params_cls()
    fields = {f.name for f in dataclasses.fields(params_cls)}
    checked, wrong = 0, []
    for opt in COMMANDS[name].params:
        if opt.name not in fields:
            continue
        want = getattr(defaults, opt.name)
        want = list(want) if isinstance(want, tuple) else want
        got = list(opt.default) if isinstance(opt.default, tuple) else opt.default
        checked += 1
        if got != want:
            wrong.append(f"--{opt.name.replace('_', '-')}: CLI {got!r}, {params_cls.__name__} {want!r}")
    assert checked > 0
    assert not wrong, "; ".join(wrong)


def test_every_stage_but_ingest_has_a_command():
    assert {n for n in stage_names() if n not in COMMANDS} <= {"ingest"}
