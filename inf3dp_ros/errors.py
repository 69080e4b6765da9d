"""Exceptions with messages meant for the user (the CLI prints them and exits non-zero)."""


class Inf3dpError(Exception):
    """Base class: an error the user can act on (bad input, bad option, stage out of order)."""


class InputError(Inf3dpError):
    """The input model or an option is unusable (missing, unreadable, empty, degenerate, NaN...)."""


class PlanError(Inf3dpError):
    """The plan directory is missing a stage's output, or is corrupt."""


class Cancelled(Inf3dpError):
    """Work was cancelled (Ctrl-C on the command line, a cancel request in ROS)."""
