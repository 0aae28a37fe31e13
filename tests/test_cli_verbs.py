"""``ncs VERB`` imports only the module of VERB: the table it uses must say what each registers."""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys

from network.cli import VERBS


def _registered(module: str) -> set[str]:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="verb")
    importlib.import_module(module).register(sub)
    return set(sub.choices)


def test_the_verb_table_is_what_each_module_registers():
    """Independent route: each module's own ``register`` into an empty parser."""
    for module, verbs in VERBS.items():
        assert _registered(module) == set(verbs), module


def test_analyze_does_not_import_the_optimisers():
    """``ncs analyze --help`` in a fresh interpreter leaves cvxpy unimported (the route: the
    interpreter's own ``sys.modules``), while ``ncs --help`` lists every verb."""
    code = ("import sys; from network.cli import main\n"
            "try:\n    main(['analyze', '--help'])\nexcept SystemExit:\n    pass\n"
            "print('cvxpy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip().splitlines()[-1] == "False", out.stderr
    full = subprocess.run([sys.executable, "-m", "network.cli", "--help"], capture_output=True, text=True,
                          timeout=60)
    for verbs in VERBS.values():
        for verb in verbs:
            assert verb in full.stdout


def test_every_verb_is_registered_from_network_cli():
    """The house rule (issue 32): the parsers of the ``ncs`` verbs live in ``network/cli/``.
    Route: the verb table's module names, and the files of ``network/sweeps/`` read as text
    (none builds a parser)."""
    from pathlib import Path

    assert all(module.startswith("network.cli.") for module in VERBS), list(VERBS)
    sweep_dir = Path(__file__).resolve().parents[1] / "network" / "sweeps"
    for path in sweep_dir.glob("*.py"):
        assert "add_parser(" not in path.read_text(), path.name
