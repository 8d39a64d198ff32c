"""The errors that name what a user got wrong: one family, at the bottom of the package,
so that every layer can raise them and the command line can turn any of them into a
one-line message and exit status 2."""

from __future__ import annotations


class ScenarioError(ValueError):
    """A scenario value or file that cannot describe a physical system."""


class GridError(ScenarioError):
    """A gain grid or sweep that cannot be run; the message names the column or key."""


class UnknownColumnError(GridError):
    """A grid column or TOML key that is not a gain, ratio or Table 2 column."""


class NegativeGainError(GridError):
    """A gain below zero (Eq. 4 and Eq. 8 gains are non-negative; masses positive)."""


class InvalidGainError(GridError):
    """A gain that is not a finite number, or a virtual mass of zero."""


class EmptyRangeError(GridError):
    """A range or value list that gives no value, or a grid or sweep of no rows."""
