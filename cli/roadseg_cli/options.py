"""Click parameter types shared by the commands: finite floats in a range (click.FloatRange lets NaN through)."""

from __future__ import annotations

import math

import click


class FiniteFloat(click.ParamType):
    """A finite float, optionally > or >= a minimum and <= a maximum (NaN and inf are refused)."""

    name = "float"

    def __init__(self, minimum: float | None = None, maximum: float | None = None, min_open: bool = False) -> None:
        self.minimum, self.maximum, self.min_open = minimum, maximum, min_open

    def convert(self, value, param, ctx) -> float:
        """Parse and check one value (click calls this)."""
        try:
            x = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number", param, ctx)
        if not math.isfinite(x):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        if self.minimum is not None and (x <= self.minimum if self.min_open else x < self.minimum):
            self.fail(f"{value!r} must be {'>' if self.min_open else '>='} {self.minimum}", param, ctx)
        if self.maximum is not None and x > self.maximum:
            self.fail(f"{value!r} must be <= {self.maximum}", param, ctx)
        return x

    def __repr__(self) -> str:
        return f"FiniteFloat({self.minimum}, {self.maximum})"


POSITIVE = FiniteFloat(0.0, min_open=True)
NON_NEGATIVE = FiniteFloat(0.0)
