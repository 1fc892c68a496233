"""Old import paths of modules that moved into the layers (issue 25), kept working for what relies on them.

Saved models name their classes by module (a zip written before the move pickles
``sb3_mib.buffers.FrameStackReplayBuffer``), rl-zoo3 YAML files name callbacks by dotted path
(``sb3_mib.callbacks.ProgressCSVCallback``), and users' scripts import the old modules. Each old name is served by a
module that looks its attributes up in the new homes, on first use: ``sb3_mib.callbacks.ProgressCSVCallback is
sb3_mib.experiments.callbacks.ProgressCSVCallback``. :func:`install` puts the finder on ``sys.meta_path``
(``import sb3_mib`` does).
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import types
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from importlib.machinery import ModuleSpec

# Old module -> the modules that now hold its names, searched in order.
MOVED: dict[str, tuple[str, ...]] = {
    "sb3_mib.augment": ("sb3_mib.nn.augment",),
    "sb3_mib.encoders": ("sb3_mib.nn.encoders", "sb3_mib.mib.extractor"),
    "sb3_mib.losses": ("sb3_mib.nn.losses",),
    "sb3_mib.precision": ("sb3_mib.nn.precision",),
    "sb3_mib.buffers": ("sb3_mib.engine.buffers",),
    "sb3_mib.compiling": ("sb3_mib.engine.compiling",),
    "sb3_mib.callbacks": ("sb3_mib.experiments.callbacks",),
    "sb3_mib.cli": ("sb3_mib.experiments.arguments",),
    "sb3_mib.conditions": ("sb3_mib.experiments.conditions",),
    "sb3_mib.grid": ("sb3_mib.experiments.grid",),
    "sb3_mib.reports": ("sb3_mib.experiments.figures",),
    "sb3_mib.rollouts": ("sb3_mib.experiments.rollouts",),
    "sb3_mib.scores": ("sb3_mib.experiments.scores",),
    "sb3_mib.statistics": ("sb3_mib.experiments.statistics",),
    "sb3_mib.tables": ("sb3_mib.experiments.tables",),
    "sb3_mib.zoo_runs": ("sb3_mib.experiments.zoo_runs",),
    "sb3_mib.baselines.registry": ("sb3_mib.registry",),
}


# Package -> names that moved out of it -> their new module (the registry left the baselines for the top).
MOVED_NAMES: dict[str, dict[str, str]] = {
    "sb3_mib.baselines": {name: "sb3_mib.registry" for name in ("CONTENDERS", "Contender", "contender_kwargs", "make")},
}


def forward_moved_names(package: str) -> Any:
    """A module ``__getattr__`` for ``package`` that finds the names of :data:`MOVED_NAMES` in their new module."""

    def __getattr__(name: str) -> Any:
        home = MOVED_NAMES[package].get(name)
        if home is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(home), name)

    return __getattr__


class _MovedModules:  # an importlib finder and loader by duck typing (importlib.abc costs ~40 ms to import)
    """Finds the old names of :data:`MOVED` and loads each as a module that forwards to the new ones."""

    def find_spec(self, fullname: str, path: Any = None, target: Any = None) -> ModuleSpec | None:
        # A Loader by exec_module (typeshed's protocol asks for the deprecated load_module too).
        return importlib.util.spec_from_loader(fullname, self) if fullname in MOVED else None  # type: ignore[arg-type]

    def create_module(self, spec: ModuleSpec) -> types.ModuleType | None:
        return None  # the default module object

    def exec_module(self, module: types.ModuleType) -> None:
        homes = MOVED[module.__name__]
        module.__doc__ = f"Moved to {', '.join(homes)}; this name is kept for saved models, YAML files and old imports."

        def __getattr__(name: str) -> Any:
            if name == "__all__":  # ``from sb3_mib.encoders import *``: every home's public names
                return sorted({n for home in homes for n in _public(importlib.import_module(home))})
            if name.startswith("__"):
                raise AttributeError(f"module {module.__name__!r} (now {', '.join(homes)}) has no attribute {name!r}")
            for home in homes:
                value = getattr(importlib.import_module(home), name, _MISSING)
                if value is not _MISSING:
                    return value
            raise AttributeError(f"module {module.__name__!r} (now {', '.join(homes)}) has no attribute {name!r}")

        def __dir__() -> list[str]:
            return sorted({name for home in homes for name in dir(importlib.import_module(home))})

        module.__getattr__ = __getattr__  # type: ignore[method-assign]
        module.__dir__ = __dir__  # type: ignore[method-assign]


_MISSING = object()


def _public(module: types.ModuleType) -> list[str]:
    return list(getattr(module, "__all__", [name for name in vars(module) if not name.startswith("_")]))


_FINDER = _MovedModules()


def install() -> None:
    """Serve the old module names (idempotent)."""
    if _FINDER not in sys.meta_path:
        sys.meta_path.insert(0, _FINDER)
