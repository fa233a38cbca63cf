"""Messages for people: every CLI option explains itself, a label table with only
``label,name`` columns gets colours from the default palette."""

from __future__ import annotations

import argparse

from console.anatomy.labels import DEFAULT_PALETTE, read_label_table
from console.cli import build_parser


def _actions(parser, path):
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from _actions(sub, [*path, name])
        elif not isinstance(a, argparse._HelpAction | argparse._VersionAction):
            yield " ".join(path), a


def test_every_cli_option_has_help():
    missing = [f"{cmd} {a.option_strings or a.dest}" for cmd, a in _actions(build_parser(),
                                                                            ["vfconsole"])
               if not (a.help or "").strip()]
    assert not missing, missing


def test_defaults_are_stated_in_the_help():
    for cmd, a in _actions(build_parser(), ["vfconsole"]):
        if cmd == "vfconsole trial" and a.dest in ("vf", "mode", "scenario", "burr_radius"):
            assert "default" in a.help, (cmd, a.dest)


def test_label_table_with_only_label_and_name_gets_default_colours(tmp_path):
    path = tmp_path / "labels.csv"
    path.write_text("label,name\n1,Bone\n2,Facial Nerve\n3,Sigmoid Sinus\n")
    table = read_label_table(path)
    colors = [e.color for e in table.entries]
    assert [e.name for e in table.entries] == ["Bone", "Facial Nerve", "Sigmoid Sinus"]
    assert colors == list(DEFAULT_PALETTE[:3]) and len(set(colors)) == 3
