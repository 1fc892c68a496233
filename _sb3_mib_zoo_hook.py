"""Import hook that registers sb3-mib's algorithms (``mib_sac`` and the baselines) with rl-zoo3 whenever it is imported.

Installed with the package as ``sb3_mib_zoo_hook.pth``, whose one line runs ``install()`` at interpreter
start. It imports only the standard library then: it puts a finder on ``sys.meta_path`` that, when
``rl_zoo3.utils``, ``rl_zoo3.hyperparams_opt`` or ``rl_zoo3.exp_manager`` is imported, lets the module
load as usual and then calls ``sb3_mib.zoo.patch_module`` on it (ALGOS, the Optuna sampler, the
hyperparameter file). So ``python -m rl_zoo3.train --algo mib_sac ...`` works, because ``ALGOS`` is
filled before ``rl_zoo3.train`` builds its argument parser. Nothing happens in programs that never import
rl-zoo3.

Switch it off with the environment variable ``SB3_MIB_NO_ZOO_HOOK=1``; then use ``python -m sb3_mib.train``
(same flags), which registers explicitly.
"""

from __future__ import annotations

import os
import sys

TYPE_CHECKING = False
if TYPE_CHECKING:  # at interpreter start this module imports only os and sys (importlib.abc alone costs ~40 ms)
    from importlib.machinery import ModuleSpec
    from types import ModuleType
    from typing import Any

DISABLE_ENV_VAR = "SB3_MIB_NO_ZOO_HOOK"
TARGETS = frozenset({"rl_zoo3.utils", "rl_zoo3.hyperparams_opt", "rl_zoo3.exp_manager"})


class _PatchingLoader:  # an importlib Loader by duck typing (importlib.abc costs ~40 ms to import)
    """Wraps a module's real loader: executes the module, then applies sb3-mib's registration to it."""

    def __init__(self, loader: Any):
        self._loader = loader

    def create_module(self, spec: ModuleSpec) -> ModuleType | None:
        return self._loader.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        self._loader.exec_module(module)
        try:
            from sb3_mib.zoo import patch_module

            patch_module(module)
        except Exception as error:  # a broken sb3-mib must not break rl-zoo3 for every other algorithm
            import warnings

            warnings.warn(
                f"sb3-mib could not register mib_sac with {module.__name__}: {error!r} "
                f"(set {DISABLE_ENV_VAR}=1 to skip sb3-mib's rl-zoo3 hook)",
                stacklevel=2,
            )

    def __getattr__(self, name: str) -> Any:
        # get_source, get_code, is_package, ...: whatever the real loader offers (inspect, pdb, coverage).
        return getattr(self._loader, name)


class ZooHookFinder:
    """Finds the target rl-zoo3 modules with the other finders and wraps their loader."""

    def __init__(self) -> None:
        self._searching: set[str] = set()

    def find_spec(self, fullname: str, path: Any = None, target: ModuleType | None = None) -> Any:
        if fullname not in TARGETS or fullname in self._searching or os.environ.get(DISABLE_ENV_VAR):
            return None
        import importlib.util

        self._searching.add(fullname)  # find_spec below asks the meta path again, this finder included
        try:
            spec = importlib.util.find_spec(fullname)
        finally:
            self._searching.discard(fullname)
        if spec is None or spec.loader is None:
            return None
        spec.loader = _PatchingLoader(spec.loader)  # type: ignore[assignment]
        return spec


def install() -> None:
    """Put the finder on ``sys.meta_path`` (once), unless ``SB3_MIB_NO_ZOO_HOOK`` is set to a non-empty value."""
    if os.environ.get(DISABLE_ENV_VAR):
        return
    if not any(isinstance(finder, ZooHookFinder) for finder in sys.meta_path):
        sys.meta_path.insert(0, ZooHookFinder())
