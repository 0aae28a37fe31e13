"""One root for every error the tool raises on purpose, and what each means for the exit status.

The CLI catches :class:`NcsError` alone and turns it into one line on stderr and the exit
status of its branch: :class:`InputError` (bad input a user can fix: a malformed scenario, a
bad flag, an endpoint that cannot be used, a damaged recording) exits 2; :class:`RunError`
(a design that fails on valid input, a node that died, a recording that does not verify)
exits 1. Anything else is a bug and keeps its traceback.

Both branches also derive from the builtin they replace (``ValueError`` for bad input,
``RuntimeError`` for a failure), so code written against the builtins still catches them.
This module is the bottom of the layering: it imports nothing of the project.
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2


class NcsError(Exception):
    """Root of the project's errors. ``exit_status`` is what the CLI exits with."""

    exit_status = EXIT_FAILED


class InputError(NcsError, ValueError):
    """Input a user can correct (exit status 2); the message names the field or flag."""

    exit_status = EXIT_USAGE


class RunError(NcsError, RuntimeError):
    """Valid input, but the design, the run or the check failed (exit status 1)."""

    exit_status = EXIT_FAILED


class ScenarioError(InputError):
    """A scenario that is malformed or inconsistent; the message names the field."""


class UsageError(InputError):
    """Bad command-line input."""


class SetError(InputError):
    """A set operation that cannot be carried out (empty set, unbounded LP, bad shapes).

    It is input: every set the tool computes follows from the scenario's X, U, W and gains,
    so an empty or unbounded set means those do not fit together.
    """


class DesignError(RunError):
    """The offline design failed (gain not stabilising, LMI infeasible, no invariant set)."""


class DesignInputError(InputError):
    """Well-formed input whose data admit no design (exit status 2): W too large for X and U
    (an empty invariant or tightened set), an uncontrollable pair, a gain that does not
    stabilise, an invariant-set recursion that does not converge within its cap, or x(0)
    outside the feasible region. The message names the cause and the number."""
