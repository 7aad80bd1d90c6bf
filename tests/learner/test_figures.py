"""learner/figures.py: the rounding of printed figures."""

from __future__ import annotations

import math

import pytest

from dfd.learner.figures import fmt_count, fmt_return, fmt_sig


@pytest.mark.parametrize(
    ("x", "text"),
    [
        (198.59943943903437, "198.6"),
        (-3.04, "-3.0"),
        (0.0, "0.0"),
        (2846.96, "2847.0"),
        (None, "-"),
        (math.nan, "nan"),
    ],
)
def test_returns_to_one_decimal(x, text):
    assert fmt_return(x) == text


@pytest.mark.parametrize(
    ("x", "text"),
    [
        (24123.4, "24,100"),
        (13487.2, "13,500"),
        (999.7, "1,000"),
        (123.45, "123"),
        (12.345, "12.3"),
        (1.0, "1.00"),
        (0.012345, "0.0123"),
        (-0.5, "-0.500"),
        (0, "0"),
        (None, "-"),
        (math.inf, "inf"),
    ],
)
def test_rates_to_three_significant_figures(x, text):
    assert fmt_sig(x) == text


def test_three_significant_figures_against_a_reference():
    """Against the scientific formatting of Python, which rounds the same way."""
    for x in (7.0, 0.000123456, 3.14159, 98765.4321, 4.5e7, 1234.5, 0.995):
        ref = float(f"{x:.2e}")
        assert float(fmt_sig(x).replace(",", "")) == pytest.approx(ref, rel=1e-12), x


def test_counts_whole_with_separators():
    assert fmt_count(300228) == "300,228" and fmt_count(7) == "7" and fmt_count(None) == "-"
