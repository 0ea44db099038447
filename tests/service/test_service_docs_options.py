"""Docs and config that match the tool: every ``serve`` option is in docs/service.md's
table, and every long option name is also a config key meaning the same thing."""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Any

import pytest
from facestream.service.cli import build_parser
from facestream.service.config import OPTION_RANGES, ConfigError, load_toml, merge_config

DOC = Path(__file__).resolve().parents[2] / "docs" / "service.md"


def _serve_parser() -> argparse.ArgumentParser:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices["serve"]


def _options() -> list[argparse.Action]:
    return [a for a in _serve_parser()._actions if a.option_strings and a.dest != "help"]


def _doc_table_options() -> set[str]:
    """The options named in the first column of the options table (``| option | default |``)."""
    text = DOC.read_text(encoding="utf-8")
    start = text.index("| option | default | meaning |")
    rows = text[start:].split("\n\n", 1)[0].splitlines()[2:]
    found: set[str] = set()
    for row in rows:
        first = row.split("|")[1]
        found.update(re.findall(r"--[a-z][a-z0-9-]*", first))
    return found


def test_every_serve_option_is_in_the_options_table() -> None:
    documented = _doc_table_options()
    missing = sorted(
        a.option_strings[0] for a in _options() if a.option_strings[0] not in documented
    )
    assert missing == [], f"docs/service.md's options table lacks {missing}"
    unknown = sorted(documented - {a.option_strings[0] for a in _options()})
    assert unknown == [], f"docs/service.md's options table names options serve lacks: {unknown}"


def _value(action: argparse.Action, tmp_path: Path) -> tuple[list[str], Any]:
    """Command-line words and the TOML value that should mean the same for ``action``."""
    name = action.option_strings[0].removeprefix("--").replace("-", "_")
    known: dict[str, str] = {
        "model": str(tmp_path / "m.npz"), "record": str(tmp_path / "r-{counter}.log"),
        "render": str(tmp_path / "out.mp4"), "rig": str(tmp_path / "rig.npz"),
        "config": "", "source": "udp://127.0.0.1:9100", "osc": "127.0.0.1:9000",
        "osc_prefix": "/s2", "allow_sender": "127.0.0.1", "web": "127.0.0.1:0",
        "vmc": "127.0.0.1", "livelink": "127.0.0.1", "lsl_name": "lab", "note": "P07",
        "web_token": "secret",
    }
    if isinstance(action, argparse._StoreConstAction):
        # A negated option (--no-bundles) is a key that is true to turn the thing off.
        return [action.option_strings[0]], True
    if name in OPTION_RANGES:
        r = OPTION_RANGES[name]
        number = r.high if r.low_open else r.low
        text = str(int(number)) if r.integer else repr(float(number))
        return [action.option_strings[0], text], int(number) if r.integer else float(number)
    if action.choices:
        choice = list(action.choices)[-1]
        return [action.option_strings[0], choice], choice
    text = known.get(name, "x")
    if isinstance(action, argparse._AppendAction):
        return [action.option_strings[0], text], [text]
    return [action.option_strings[0], text], text


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\") + '"'
    return repr(value)


@pytest.mark.parametrize("action", _options(), ids=lambda a: a.option_strings[0])
def test_each_long_option_name_is_a_config_key_with_the_same_meaning(
    action: argparse.Action, tmp_path: Path
) -> None:
    if action.dest == "config":
        return  # the file itself
    words, value = _value(action, tmp_path)
    base: list[str] = []
    for dest, words_needed in {
        "model": ["--model", str(tmp_path / "m.npz")],
        "source": ["--source", "udp://127.0.0.1:9100"],
    }.items():
        if action.dest != dest:
            base += words_needed
    # Options that are only valid beside another one.
    base += {
        "web_token": ["--web", "127.0.0.1:0"],
        "reconnect_max_s": ["--reconnect-min-s", "0.05"],
        "vmc_head": ["--vmc", "127.0.0.1"],
    }.get(action.dest, [])
    args = build_parser().parse_args(["serve", *base, *words])
    cli = {k: v for k, v in vars(args).items() if k not in ("func", "command")}
    from_cli = merge_config(cli)
    key = action.option_strings[0].removeprefix("--").replace("-", "_")
    rest = {k: v for k, v in cli.items() if k != action.dest}
    toml = tmp_path / "serve.toml"
    toml.write_text(f"{key} = {_toml_value(value)}\n", encoding="utf-8")
    from_file = merge_config({**rest, "config": str(toml)})
    assert from_file == from_cli, key


def test_the_former_spellings_are_still_accepted_but_not_both(tmp_path: Path) -> None:
    toml = tmp_path / "serve.toml"
    toml.write_text("osc_bundles = false\nmesh = false\n")
    assert load_toml(toml) == {"osc_bundles": False, "mesh": False}
    toml.write_text("no-bundles = true\nno_mesh = false\n")
    assert load_toml(toml) == {"osc_bundles": False, "mesh": True}
    toml.write_text("no_bundles = true\nosc_bundles = true\n")
    with pytest.raises(ConfigError, match="osc_bundles and no_bundles set the same option"):
        load_toml(toml)
    toml.write_text('no_bundles = "yes"\n')
    with pytest.raises(ConfigError, match="no_bundles must be true or false"):
        load_toml(toml)


def test_the_operator_guide_no_longer_sends_users_to_a_command_that_refuses() -> None:
    # facestream inspect model.npz works now (test_service_recording.py); the guide names it.
    assert "facestream inspect model.npz" in DOC.read_text(encoding="utf-8")
