"""Argument types shared by the command modules (argparse ``type=`` callables)."""

from __future__ import annotations

import argparse


def positive_int(value: str) -> int:
    """A whole number >= 1; anything else is a usage error saying so (argparse names the flag)."""
    try:
        number = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value!r}") from None
    if number < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {number}")
    return number
