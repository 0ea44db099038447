"""``facestream`` imports only the command it runs (service/cli.py).

The top-level ``--help`` lists every command from ``cli.COMMANDS`` without
importing their modules; these tests hold that listing to the commands' own
``register`` and check that it stays free of numpy.
"""

from __future__ import annotations

import subprocess
import sys

import pytest
from facestream.service import cli


def test_lazy_listing_equals_the_commands_own_help() -> None:
    # The summaries in cli.COMMANDS are copies of each register()'s help=;
    # the full parser (every module imported) must print the same listing.
    assert cli.build_parser([]).format_help() == cli.build_parser().format_help()


@pytest.mark.parametrize("name", [c[0] for c in cli.COMMANDS])
def test_a_chosen_command_gets_its_full_parser(name: str) -> None:
    lazy = cli.build_parser([name, "--help"])
    full = cli.build_parser()
    sub_lazy = next(a for a in lazy._actions if a.dest == "command").choices
    sub_full = next(a for a in full._actions if a.dest == "command").choices
    assert sub_lazy[name].format_help() == sub_full[name].format_help()


def test_top_level_help_imports_no_command_module() -> None:
    code = (
        "import sys\n"
        "from facestream.service.cli import main\n"
        "try:\n"
        "    main(['--help'])\n"
        "finally:\n"
        "    heavy = sorted(m for m in sys.modules if m in ('numpy', 'scipy')\n"
        "                   or m.startswith('facestream.service.commands.'))\n"
        "    print('HEAVY', heavy)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    ).stdout
    assert "HEAVY []" in out
    assert "usage: facestream" in out
