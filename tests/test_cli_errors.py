"""What ``ncs`` prints for a mistyped command line, and how it ends (issue 32, items 4-6).

Each test calls the real ``ncs`` entry point (in process, or as a process where a pipe or an
exit status is the subject) and reads stderr: the expected text is written by hand from the
issue's wording, not taken from the code.
"""

from __future__ import annotations

import pytest

from network.cli import main


def _error_lines(capsys, argv: list[str]) -> list[str]:
    """stderr's lines of ``ncs ARGV``, which must exit 2 (argparse's exit, or main's status)."""
    try:
        status = main(argv)
    except SystemExit as stop:
        status = stop.code
    assert status == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    return captured.err.splitlines()


def test_a_bad_value_is_one_line_naming_the_argument(capsys):
    """``--seed abc``: argparse printed 12 lines of usage; one line names ``--seed`` and the value."""
    lines = _error_lines(capsys, ["simulate", "ch2-event", "--seed", "abc"])
    assert len(lines) == 1, lines
    assert lines[0].startswith("ncs simulate: error: argument --seed")
    assert "'abc'" in lines[0]


def test_a_mistyped_option_is_the_verbs_error_with_a_suggestion(capsys):
    """``--stpes``: the verb's parser names the unknown option and suggests ``--steps`` (the
    option the issue names, spelled by hand); no top-level usage."""
    lines = _error_lines(capsys, ["simulate", "ch2-event", "--stpes", "5"])
    assert len(lines) == 1, lines
    assert lines[0].startswith("ncs simulate: error: ")
    assert "--stpes" in lines[0] and "did you mean --steps?" in lines[0]


def test_a_mistyped_option_with_its_value_attached_is_suggested_too(capsys):
    """``--jsn``: the nearest option of ``ncs simulate`` by hand is ``--json``."""
    lines = _error_lines(capsys, ["simulate", "ch2-event", "--jsn"])
    assert lines == ["ncs simulate: error: unrecognized argument --jsn (did you mean --json?)"]


def test_a_mistyped_verb_is_one_line_with_the_nearest_verb(capsys):
    """``simlate``: one line suggesting ``simulate``."""
    lines = _error_lines(capsys, ["simlate"])
    assert len(lines) == 1, lines
    assert "'simlate'" in lines[0] and lines[0].endswith("(did you mean simulate?)")


def test_a_missing_argument_is_one_line_pointing_at_the_verbs_help(capsys):
    """No scenario: one line naming it and where the usage is."""
    lines = _error_lines(capsys, ["simulate"])
    assert lines == ["ncs simulate: error: the following arguments are required: scenario "
                     "(see ncs simulate --help)"]


def test_help_still_prints_the_usage(capsys):
    """``--help`` is not an error: the usage on stdout, exit 0."""
    with pytest.raises(SystemExit) as stop:
        main(["simulate", "--help"])
    assert stop.value.code == 0
    assert capsys.readouterr().out.startswith("usage: ncs simulate")


@pytest.mark.parametrize("argv", [["scenarios"], ["simulate", "ch2-event", "--json", "--steps", "20"]],
                         ids=["scenarios", "simulate-json"])
def test_a_closed_pipe_ends_quietly(argv):
    """``ncs ... | head -c 50`` (item 5): a real process whose stdout's reader is closed before
    it writes; the route is the process's own stderr and status, read by the OS. Nothing on
    stderr (no BrokenPipeError traceback), and the shell's SIGPIPE status 128 + 13."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "network.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 128 + 13
    assert err == ""


@pytest.mark.parametrize("verb", ["analyze", "verify", "replay", "play"])
def test_a_directory_given_as_a_recording_is_named_a_directory(verb, tmp_path, capsys):
    """Item 6: ``ncs analyze DIR`` said "no such recording" of a folder that exists. Route: a real
    folder; the words the issue asks for."""
    (line,) = _error_lines(capsys, [verb, str(tmp_path)])
    assert line.startswith(f"ncs {verb}: error: {tmp_path}: is a directory"), line


@pytest.mark.parametrize("verb", ["analyze", "verify", "replay", "play"])
def test_a_file_that_is_not_mcap_is_named_not_an_mcap_file(verb, tmp_path, capsys):
    """Item 6: ``ncs verify some.toml`` said "no run metadata". Route: a real scenario file
    (TOML text), and an empty file."""
    toml = tmp_path / "some.toml"
    toml.write_text('base = "ch2-event"\n')
    (line,) = _error_lines(capsys, [verb, str(toml)])
    assert line.startswith(f"ncs {verb}: error: {toml}: not an MCAP file"), line
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    (line,) = _error_lines(capsys, [verb, str(empty)])
    assert line.startswith(f"ncs {verb}: error: {empty}: not an MCAP file (it is empty"), line


def test_a_recording_that_does_not_exist_is_still_no_such_recording(tmp_path, capsys):
    """The third case keeps its words."""
    (line,) = _error_lines(capsys, ["verify", str(tmp_path / "nope.mcap")])
    assert line == f"ncs verify: error: {tmp_path / 'nope.mcap'}: no such recording"
