"""The module paths of :mod:`mpcmerge.prediction` from before its sub-packages keep importing.

``import mpcmerge.prediction.kinematic`` (or ``from mpcmerge.prediction.pipeline import …``) gives
the module at its new place, the same module object: a finder on ``sys.meta_path``, installed when
:mod:`mpcmerge.prediction` is imported, maps the old names of :data:`MOVED` to the new ones.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
from collections.abc import Sequence
from types import ModuleType

__all__ = ["MOVED"]

MOVED: dict[str, str] = {
    f"mpcmerge.prediction.{old}": f"mpcmerge.prediction.{new}"
    for old, new in (
        ("core", "models.core"),
        ("kinematic", "models.kinematic"),
        ("transformer", "models.transformer"),
        ("lstm", "models.lstm"),
        ("neural", "models.neural"),
        ("refresh", "models.refresh"),
        ("training", "models.fit"),
        ("pipeline", "training.pipeline"),
        ("evaluate", "evaluation.evaluate"),
        ("metrics", "evaluation.metrics"),
        ("figures", "evaluation.figures"),
    )
}
"""Module paths from before the sub-packages → where the modules are now."""


class _MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Imports an old module path as the module at its new place (the same module object)."""

    def find_spec(
        self, fullname: str, path: Sequence[str] | None = None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        return importlib.machinery.ModuleSpec(fullname, self) if fullname in MOVED else None

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        return importlib.import_module(MOVED[spec.name])

    def exec_module(self, module: ModuleType) -> None:
        pass  # already executed at its new place


if not any(isinstance(f, _MovedModules) for f in sys.meta_path):
    sys.meta_path.append(_MovedModules())
