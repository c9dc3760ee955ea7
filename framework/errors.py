"""The errors flatres raises on purpose, each with the exit code the command line gives it.

=========================  ====  ===========================================================
class                      exit  meaning
=========================  ====  ===========================================================
(success)                  0
:class:`FlatresError`      1     a runtime failure (a solver, a file system, a lock held)
:class:`UsageError`        2     an argument, option, configuration key or input file is bad
:class:`AdmissionError`    3     the model (Assumptions 2, 3) or a reference failed its check
:class:`NonFiniteError`    4     a NaN or an infinity reached a result
=========================  ====  ===========================================================

Every message names the offending value and what was expected.
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_RUNTIME = 1
EXIT_USAGE = 2
EXIT_CHECK = 3
EXIT_NONFINITE = 4


class FlatresError(RuntimeError):
    """A failure flatres detected and explains (exit code 1)."""

    exit_code = EXIT_RUNTIME


class UsageError(FlatresError, ValueError):
    """A bad argument, option, configuration value or input file (exit code 2)."""

    exit_code = EXIT_USAGE


class AdmissionError(FlatresError, ValueError):
    """The model failed Assumption 2 or 3 on its region, or a reference failed its admission (exit code 3).

    ``report`` holds the pydantic report of the failed check, when there is one.
    """

    exit_code = EXIT_CHECK

    def __init__(self, message: str, report=None):
        super().__init__(message)
        self.report = report


class NonFiniteError(FlatresError, FloatingPointError):
    """A NaN or an infinity where a finite number is required (exit code 4)."""

    exit_code = EXIT_NONFINITE


class DivergedError(NonFiniteError):
    """A simulated plant state became non-finite: the closed loop diverged at time ``t`` (exit code 4).  ``run``
    holds what was simulated up to then (a partial :class:`flatres.experiments.closed_loop.ClosedLoopRun`), so that
    an experiment can report the divergence in its row and go on with the other controllers."""

    def __init__(self, message: str, t: float | None = None, run=None):
        super().__init__(message)
        self.t, self.run = t, run


class CheckpointError(UsageError):
    """A checkpoint file that cannot be read safely, or does not match what it is used for (exit code 2)."""
