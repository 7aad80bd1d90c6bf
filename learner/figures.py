"""Figures as log lines and the command line print them: rounded to what a reader can use.

Returns to one decimal (`198.6`), rates and other measured quantities to three significant
figures (`24,100 env steps/s`, `0.0123`), counts whole with thousands separators. Only what is
printed is rounded: metrics.jsonl and summary.json keep every digit.
"""

from __future__ import annotations

import math


def fmt_return(x: float | None) -> str:
    """An episode return (or a mean of returns), to one decimal; "-" for none."""
    if x is None:
        return "-"
    x = float(x)
    if not math.isfinite(x):
        return str(x)
    return f"{x:.1f}"


def fmt_sig(x: float | None, digits: int = 3) -> str:
    """A measured quantity (a rate, a fraction, seconds) to `digits` significant figures, with
    thousands separators and without an exponent; "-" for none."""
    if x is None:
        return "-"
    x = float(x)
    if not math.isfinite(x):
        return str(x)
    if x == 0:
        return "0"
    exp = math.floor(math.log10(abs(x)))
    decimals = digits - 1 - exp
    r = round(x, decimals)
    if r != 0 and math.floor(math.log10(abs(r))) > exp:  # 999.7 rounds up to 1000: one digit less
        decimals -= 1
        r = round(x, decimals)
    if decimals <= 0:
        return f"{int(r):,d}"
    return f"{r:,.{decimals}f}"


def fmt_count(n: int | None) -> str:
    """A count (timesteps, updates, episodes) whole, with thousands separators."""
    return "-" if n is None else f"{int(n):,d}"
