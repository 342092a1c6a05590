"""Checks of command-line values at the command boundary: number ranges, paths, enough data.

The ``*_int``, ``*_float``, :func:`probability` and path functions are ``type=`` functions of
:mod:`argparse`: a bad value is a usage error (exit status 2) that names the option, the value and
what is valid, before any work starts. :func:`require_events` turns a data folder with too few merge
events into a :class:`~mpcmerge.exceptions.ConfigError` that says so, instead of a failure deep
inside a stage.

This module sits in the foundation layer (the command modules of every stage use it) and imports
nothing but the standard library and :mod:`mpcmerge.exceptions`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

from mpcmerge.exceptions import ConfigError

__all__ = [
    "existing_file",
    "nonnegative_float",
    "nonnegative_int",
    "output_file",
    "output_folder",
    "positive_float",
    "positive_int",
    "probability",
    "random_seed",
    "require_events",
]


def _int(text: str, minimum: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer of at least 1 (processes, events, epochs, resamples ...)."""
    return _int(text, 1, "an integer >= 1")


def nonnegative_int(text: str) -> int:
    """An integer of at least 0."""
    return _int(text, 0, "an integer >= 0")


def random_seed(text: str) -> int:
    """A random seed: an integer from 0 to 2**32 - 1 (what numpy, scikit-learn and SUMO accept)."""
    value = _int(text, 0, "a seed, an integer from 0 to 4294967295")
    if value > 2**32 - 1:
        raise argparse.ArgumentTypeError(f"expected a seed, an integer from 0 to 4294967295, got {text!r}")
    return value


def _float(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r} (not a finite number)")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0 (durations, distances, strengths)."""
    value = _float(text, "a finite number > 0")
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def nonnegative_float(text: str) -> float:
    """A finite number >= 0."""
    value = _float(text, "a finite number >= 0")
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


def probability(text: str) -> float:
    """A number strictly between 0 and 1 (a quantile, a share, a coverage level)."""
    value = _float(text, "a number strictly between 0 and 1")
    if not 0 < value < 1:
        raise argparse.ArgumentTypeError(f"expected a number strictly between 0 and 1, got {text!r}")
    return value


def existing_file(text: str) -> str:
    """The path of a file that exists (a configuration file, a saved model)."""
    path = Path(text)
    try:
        if path.is_file():
            return text
        problem = "is a folder, not a file" if path.is_dir() else "does not exist"
    except OSError as exc:
        problem = f"cannot be read ({exc.strerror or exc})"
    raise argparse.ArgumentTypeError(f"{text!r} {problem}")


def _creatable(start: Path, target: Path) -> str | None:
    """Why ``target`` cannot be written from the folder ``start`` (its nearest existing part) up."""
    ancestor = start.absolute()
    while not ancestor.exists():
        if ancestor.parent == ancestor:
            return f"no part of {str(target)!r} exists"
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        return f"{str(ancestor)!r} is a file, so {str(target)!r} cannot be made under it"
    if not os.access(ancestor, os.W_OK | os.X_OK):
        return f"{str(ancestor)!r} is not writable, so {str(target)!r} cannot be written"
    return None


def output_folder(text: str) -> str:
    """A folder to write: it exists as a folder, or can be made (no file in the way, writable)."""
    if not text:
        raise argparse.ArgumentTypeError("expected a folder, got an empty path")
    path = Path(text)
    try:
        if path.exists() and not path.is_dir():
            raise argparse.ArgumentTypeError(f"{text!r} is a file; expected a folder (or a path to make one)")
        problem = _creatable(path, path)
    except OSError as exc:
        problem = f"{text!r} cannot be used ({exc.strerror or exc})"
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


def output_file(text: str) -> str:
    """A file to write: not a folder, and its folder exists or can be made."""
    if not text:
        raise argparse.ArgumentTypeError("expected a file, got an empty path")
    path = Path(text)
    try:
        if path.is_dir():
            raise argparse.ArgumentTypeError(f"{text!r} is a folder; expected a file name")
        problem = _creatable(path.parent if path.exists() else path, path)  # a file there is replaced
    except OSError as exc:
        problem = f"{text!r} cannot be used ({exc.strerror or exc})"
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


def require_events(data: str | os.PathLike[str], minimum: int, command: str, why: str) -> None:
    """Stop early when the data folder ``data`` holds fewer than ``minimum`` merge events.

    Only a complete data folder (``manifest.json`` and ``summary.json`` present) is checked; any
    other folder is left to the data loader, whose error says what is missing.

    Parameters
    ----------
    data
        A data folder of ``mpcmerge data simulate`` / ``data read``.
    minimum
        The fewest merge events the command can work with.
    command
        The command, for the message (e.g. ``"predict train"``).
    why
        What the events are needed for, for the message.

    Raises
    ------
    ConfigError
        If the folder's summary counts fewer than ``minimum`` events.
    """
    folder = Path(data)
    try:
        if not (folder / "manifest.json").is_file():
            return
        summary = json.loads((folder / "summary.json").read_text())
        n_events = int(summary["n_events"])
        n_vehicles = summary.get("n_vehicles", "?")
    except (OSError, ValueError, KeyError, TypeError):
        return  # not a data folder this check understands: the loader reports it
    if n_events < minimum:
        raise ConfigError(
            f"{command}: the data folder {folder} holds {n_events} merge event(s) of {n_vehicles} "
            f"vehicle(s); at least {minimum} {'is' if minimum == 1 else 'are'} needed {why} "
            "(simulate more minutes with `mpcmerge data simulate --minutes`, or read a recording "
            "with merges)"
        )
