"""Types of command-line values that refuse a bad value before any work starts.

Each is an argparse ``type=``: it converts the text or raises
``argparse.ArgumentTypeError``, which the parser turns into one line naming
the option and exit status 2. Numbers are always finite (``nan`` and ``inf``
are refused) and integers are whole numbers; the bounds are part of each
option's help, so ``--help`` and the error say the same.
"""

from __future__ import annotations

import argparse
import math
from typing import Callable


def integer(minimum: int | None = None, maximum: int | None = None, multiple_of: int | None = None) -> Callable[[str], int]:
    """A whole number in [minimum, maximum] (either bound optional), optionally a multiple of ``multiple_of``."""
    wanted = _describe("an integer", minimum, maximum, "", "")
    if multiple_of:
        wanted += f", a multiple of {multiple_of}"

    def convert(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {wanted}, got {text!r}") from None
        if (minimum is not None and value < minimum) or (maximum is not None and value > maximum) \
                or (multiple_of and value % multiple_of):
            raise argparse.ArgumentTypeError(f"expected {wanted}, got {text!r}")
        return value

    convert.__name__ = "integer"
    return convert


def number(minimum: float | None = None, maximum: float | None = None, above: float | None = None,
           below: float | None = None) -> Callable[[str], float]:
    """A finite number in [minimum, maximum] and/or the open interval (above, below); each bound optional."""
    wanted = _describe("a finite number", minimum, maximum, above, below)

    def convert(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {wanted}, got {text!r}") from None
        if not math.isfinite(value) or (minimum is not None and value < minimum) or \
                (maximum is not None and value > maximum) or (above is not None and value <= above) or \
                (below is not None and value >= below):
            raise argparse.ArgumentTypeError(f"expected {wanted}, got {text!r}")
        return value

    convert.__name__ = "number"
    return convert


def checked_text(problem: Callable[[str], str | None], what: str) -> Callable[[str], str]:
    """Text that ``problem`` finds nothing wrong with (``problem`` returns the reason, or None)."""

    def convert(text: str) -> str:
        reason = problem(text)
        if reason:
            raise argparse.ArgumentTypeError(f"invalid {what} {text!r}: {reason}")
        return text

    convert.__name__ = what
    return convert


def _describe(kind: str, minimum, maximum, above, below) -> str:
    bounds = []
    if minimum is not None:
        bounds.append(f">= {minimum:g}")
    if above not in (None, ""):
        bounds.append(f"> {above:g}")
    if maximum is not None:
        bounds.append(f"<= {maximum:g}")
    if below not in (None, ""):
        bounds.append(f"< {below:g}")
    return f"{kind} {' and '.join(bounds)}" if bounds else kind
