"""Readers that turn published trajectory data sets into the canonical track table.

Every public reader returns :func:`mpcmerge.data.schema.validate_tracks` applied to its table, with the
file it read as ``source``, so a malformed file fails with a :class:`~mpcmerge.exceptions.DataFormatError`
that names the file, the column and the first bad row. Sampling rates are read from the data (the frame
rate that the data set records, or its own clock), never assumed.

Whatever bytes a file holds, a reader returns a validated table or raises a ``DataFormatError`` naming
the file. Files must be UTF-8 text, with or without a byte-order mark (another encoding is refused with
the offset of its first byte that is not UTF-8; an XML file may declare its own encoding). An exception
that no check of a reader foresaw becomes a ``DataFormatError`` naming the file, with the original
exception chained (its message says "unexpected error while reading"); errors of the arguments,
``OSError`` (a missing or unreadable file), ``ImportError``, ``MemoryError`` and ``KeyboardInterrupt``
are not changed. ``benchmarks/fuzz_readers.py`` reads mutated copies of the tests' fixtures to check it.

* :func:`read_ngsim`: NGSIM US-101 and I-80 (CSV of the data portal, or the original text files);
* :func:`read_highd`: highD (``XX_tracks.csv``, ``XX_tracksMeta.csv``, ``XX_recordingMeta.csv``);
* :func:`read_exid`: exiD (the same file triple, with exiD's columns);
* :func:`read_commonroad`: CommonRoad 2020a XML scenarios (needs the ``commonroad`` extra).

See ``docs/readers.md`` for each layout, the units converted and the reference line of ``d_m``.

The readers are imported lazily: ``import mpcmerge.data.readers`` imports none of them, and no
reader imports ``commonroad`` until :func:`read_commonroad` is called.

The SUMO floating-car-data reader ``read_sumo_fcd`` lives in :mod:`mpcmerge.data.sumo`, not here.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import TYPE_CHECKING

import pandas as pd

if TYPE_CHECKING:
    from mpcmerge.data.readers.commonroad import read_commonroad
    from mpcmerge.data.readers.highd import read_exid, read_highd
    from mpcmerge.data.readers.ngsim import read_ngsim

# NOTE: read_sumo_fcd lives in mpcmerge.data.sumo (written separately); it is deliberately not
# imported or re-exported here.
__all__ = ["read_commonroad", "read_exid", "read_highd", "read_ngsim"]

_LAZY: dict[str, str] = {
    "read_ngsim": "mpcmerge.data.readers.ngsim",
    "read_highd": "mpcmerge.data.readers.highd",
    "read_exid": "mpcmerge.data.readers.highd",
    "read_commonroad": "mpcmerge.data.readers.commonroad",
}


def __getattr__(name: str) -> Callable[..., pd.DataFrame]:
    """Import a reader on first access (PEP 562), so importing the package stays cheap."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    func: Callable[..., pd.DataFrame] = getattr(importlib.import_module(module), name)
    globals()[name] = func
    return func


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
