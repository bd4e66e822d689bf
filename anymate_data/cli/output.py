"""The one place that prints results: human text, or one JSON object with --json."""

from __future__ import annotations

import json
import sys

import typer

_QUIET = False


def set_quiet(quiet: bool) -> None:
    global _QUIET
    _QUIET = quiet


def is_quiet() -> bool:
    return _QUIET


def say(text: str) -> None:
    """Human-readable progress and results (suppressed by --quiet)."""
    if not _QUIET:
        typer.echo(text)


def emit_json(obj) -> None:
    sys.stdout.write(json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")
    sys.stdout.flush()


def error_line(text: str) -> None:
    typer.echo(f"error: {text}", err=True)
