"""The argparse types and help formatter shared by the commands' parsers
(argparse only: no library import)."""

from __future__ import annotations

import argparse
import math

__all__ = ["positive_int", "non_negative_int", "positive_float", "sigmas", "estimator_spec", "DefaultsFormatter"]


def _number(kind, minimum, what):
    """An argparse type: ``kind(text)`` finite and >= ``minimum`` (> 0 for ``minimum=None``)."""

    def convert(text: str):
        try:
            v = kind(text)
        except ValueError:
            v = None
        if v is None or not math.isfinite(v) or (v <= 0 if minimum is None else v < minimum):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return v

    convert.__name__ = what.replace(" ", "_")
    return convert


positive_int = _number(int, None, "a positive integer")
non_negative_int = _number(int, 0, "a non-negative integer")
positive_float = _number(float, None, "a positive finite number")


def sigmas(text: str) -> list[float]:
    """'0.5', '0.25,0.5,1' or 'START:STOP:STEP' (inclusive)."""
    try:
        if ":" in text:
            a, b, c = (float(v) for v in text.split(":"))
            if not (c > 0 and b >= a > 0):
                raise ValueError
            n = int(round((b - a) / c))
            vals = [round(a + k * c, 12) for k in range(n + 1)]
        else:
            vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected noise levels as 'S1,S2,...' or 'START:STOP:STEP', got {text!r}"
        ) from None
    if not vals or not all(v > 0 and v != float("inf") for v in vals):
        raise argparse.ArgumentTypeError(f"expected positive noise levels, got {text!r}")
    return vals


def estimator_spec(text: str) -> str:
    """'NAME=package.module:function'."""
    name, _, path = text.partition("=")
    if not name.strip() or path.count(":") != 1 or not all(path.split(":")):
        raise argparse.ArgumentTypeError(f"expected NAME=package.module:function, got {text!r}")
    return f"{name.strip()}={path.strip()}"


class DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends "(default: X)" only where the help does not state its default
    already and there is a default to state (not None or False): one default
    per option, e.g. not "(default 0.25:2:0.25) (default: None)"."""

    def _get_help_string(self, action):
        h = action.help or ""
        if "default" in h or action.default is None or action.default is False or action.default is argparse.SUPPRESS:
            return h
        return super()._get_help_string(action)
