"""RL Zoo integration: register ``mib_sac`` and the baselines with rl-zoo3 (algorithm, hyperparameters, sampler).

Every rl-zoo3 algorithm of :mod:`sb3_mib.registry` (``mib_sac``, ``vanilla_sac``, ``drq_sac``, ``db_sac``,
``mummi_sac``, ...) is registered with its own ``hyperparams/<algo>.yml`` and Optuna sampler (:data:`SAMPLERS`).

rl-zoo3 has no plugin mechanism: its scripts check ``--algo`` against ``rl_zoo3.utils.ALGOS`` when they
parse their arguments, read ``hyperparams/<algo>.yml`` from rl-zoo3's own folder and look up the Optuna
sampler in ``rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER``. :func:`register` adds our entries to those
three places and is idempotent. It is called

- by ``python -m sb3_mib.train`` (then rl-zoo3's ``train()`` runs as usual), and
- by the import hook ``_sb3_mib_zoo_hook`` (installed with the package as a ``.pth`` file), piece by
  piece as each rl-zoo3 module is imported, so that plain ``python -m rl_zoo3.train --algo mib_sac``,
  ``rl_zoo3.enjoy`` and ``rl_zoo3.record_video`` work too. ``SB3_MIB_NO_ZOO_HOOK=1`` turns the hook off.

Two behaviours of rl-zoo3 change for our algorithms only (``ALGORITHMS`` below):

- Without ``-conf``, the hyperparameters come from ``hyperparams/mib_sac.yml`` of this project
  (:func:`hyperparams_path`), not from rl-zoo3's folder.
- ``--env-kwargs`` given on the command line are merged into the YAML's ``env_kwargs`` instead of
  replacing them (rl-zoo3 replaces), so ``--env-kwargs image_size:48`` keeps the task's action repeat;
  the merged dict is what ``args.yml``/``config.yml`` record, so ``enjoy`` rebuilds the same env.
  Without ``--eval-env-kwargs`` the evaluation env gets the same merged kwargs (rl-zoo3 would build it
  with the env's defaults when the kwargs come from the YAML only).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

from sb3_mib import registry

# rl-zoo3 algorithm name -> "module:attribute" of the class (the registry's); resolved when rl-zoo3 is imported.
ALGORITHMS: dict[str, str] = {algo: method.algorithm_path for algo, method in registry.zoo_methods().items()}

# Where the YAML files are looked up, in order: an explicit folder, the copy inside an installed
# package (wheel builds put hyperparams/ there), the repository checkout (editable installs).
HYPERPARAMS_ENV_VAR = "SB3_MIB_HYPERPARAMS_DIR"
_PACKAGE_DIR = Path(__file__).resolve().parent


def hyperparams_dir() -> Path:
    """The folder holding ``mib_sac.yml`` (``$SB3_MIB_HYPERPARAMS_DIR``, the installed copy, or the checkout).

    :raises FileNotFoundError: when none of the candidates exists.
    """
    candidates = [_PACKAGE_DIR / "hyperparams", _PACKAGE_DIR.parent / "hyperparams"]
    if os.environ.get(HYPERPARAMS_ENV_VAR):
        candidates.insert(0, Path(os.environ[HYPERPARAMS_ENV_VAR]))
    for folder in candidates:
        if (folder / "mib_sac.yml").is_file():
            return folder
    raise FileNotFoundError(
        f"sb3-mib's hyperparameter files were not found in {[str(c) for c in candidates]}; "
        f"set {HYPERPARAMS_ENV_VAR} to the folder holding mib_sac.yml, or pass -conf FILE to rl_zoo3.train"
    )


def hyperparams_path(algo: str = "mib_sac") -> Path:
    """Path of the hyperparameter YAML of ``algo`` (all our algorithms share ``mib_sac.yml``'s folder).

    :param algo: a key of :data:`ALGORITHMS`.
    """
    return hyperparams_dir() / f"{algo}.yml"


def algorithm_class(algo: str) -> type:
    """The SB3 algorithm class registered under ``algo``.

    :param algo: a key of :data:`ALGORITHMS`.
    """
    module_name, _, attribute = ALGORITHMS[algo].partition(":")
    module = __import__(module_name, fromlist=[attribute])
    return getattr(module, attribute)


def sampler(algo: str) -> Callable[..., dict[str, Any]]:
    """The Optuna sampler of ``algo`` in rl-zoo3's ``HYPERPARAMS_SAMPLER`` signature: the registry's search space of
    the method plus SAC's rates (:func:`sb3_mib.registry.sample_params`).

    :param algo: a key of :data:`ALGORITHMS`.
    """

    def sample(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
        return registry.sample_params(algo, trial)

    sample.__name__ = sample.__qualname__ = f"sample_{algo}_params"
    return sample


def convert_sampled_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """Turn an Optuna trial's ``params`` back into keyword arguments (``--trial-id`` loading).

    :param sampled_params: the trial's parameters; every sampler names them as keyword arguments.
    """
    return dict(sampled_params)


# rl-zoo3 algorithm -> its Optuna sampler (the converter is the same for all: the names are the arguments).
SAMPLERS: dict[str, Callable[..., dict[str, Any]]] = {algo: sampler(algo) for algo in ALGORITHMS}


def _patch_utils(module: ModuleType) -> None:
    for name in ALGORITHMS:
        module.ALGOS.setdefault(name, algorithm_class(name))


def _patch_hyperparams_opt(module: ModuleType) -> None:
    for algo, sampler in SAMPLERS.items():
        module.HYPERPARAMS_SAMPLER.setdefault(algo, sampler)
        module.HYPERPARAMS_CONVERTER.setdefault(algo, convert_sampled_params)


def _patch_exp_manager(module: ModuleType) -> None:
    manager = module.ExperimentManager
    if getattr(manager, "_sb3_mib_patched", False):
        return
    original_init: Callable[..., None] = manager.__init__
    original_read: Callable[..., tuple[dict, dict]] = manager.read_hyperparameters
    original_preprocess: Callable[..., Any] = manager._preprocess_hyperparams
    # rl-zoo3's own default: hyperparams/ in its package folder or the folder above it.
    zoo_dir = Path(str(module.__file__)).parent
    zoo_default_dirs = (zoo_dir, zoo_dir.parent)

    @functools.wraps(original_init)
    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        original_init(self, *args, **kwargs)
        if self.algo in ALGORITHMS:
            zoo_default = {str(folder / "hyperparams" / f"{self.algo}.yml") for folder in zoo_default_dirs}
            # rl-zoo3 fills in its own folder when no -conf was given; ours replaces that default only.
            if self.config in zoo_default and not os.path.isfile(self.config):
                self.config = str(hyperparams_path(self.algo))

    @functools.wraps(original_read)
    def read_hyperparameters(self: Any) -> tuple[dict[str, Any], dict[str, Any]]:
        if self.algo not in ALGORITHMS or not self.env_kwargs:
            return original_read(self)
        cli_env_kwargs = self.env_kwargs
        # Let rl-zoo3 read the YAML's env_kwargs untouched, then merge the command line's over them.
        self.env_kwargs = {}
        try:
            hyperparams, saved = original_read(self)
        finally:
            self.env_kwargs = cli_env_kwargs
        merged = {**(hyperparams.get("env_kwargs") or {}), **cli_env_kwargs}
        hyperparams["env_kwargs"] = saved["env_kwargs"] = self.env_kwargs = merged
        if self.args is not None and hasattr(self.args, "env_kwargs"):
            self.args.env_kwargs = merged  # what args.yml records; enjoy/record_video read it back
        return hyperparams, saved

    @functools.wraps(original_preprocess)
    def _preprocess_hyperparams(self: Any, hyperparams: dict[str, Any]) -> Any:
        result = original_preprocess(self, hyperparams)
        if self.algo in ALGORITHMS and self._eval_env_kwargs_args is None:
            # rl-zoo3 binds eval_env_kwargs before it reads the YAML: evaluate on the training env's kwargs.
            self.eval_env_kwargs = self.env_kwargs
        return result

    manager.__init__ = __init__
    manager.read_hyperparameters = read_hyperparameters
    manager._preprocess_hyperparams = _preprocess_hyperparams
    manager._sb3_mib_patched = True


# rl-zoo3 module -> what registering in it means; the import hook applies these one module at a time.
PATCHES: dict[str, Callable[[ModuleType], None]] = {
    "rl_zoo3.utils": _patch_utils,
    "rl_zoo3.hyperparams_opt": _patch_hyperparams_opt,
    "rl_zoo3.exp_manager": _patch_exp_manager,
}


def patch_module(module: ModuleType) -> None:
    """Apply our registration to one freshly imported rl-zoo3 module (called by the import hook).

    :param module: one of the modules named in :data:`PATCHES`.
    """
    PATCHES[module.__name__](module)


def register() -> None:
    """Register ``mib_sac`` with rl-zoo3 (algorithm, Optuna sampler, hyperparameter file); idempotent.

    Imports rl-zoo3 (and with it torch, SB3 and Optuna).

    :raises ImportError: when rl-zoo3 is not installed (``pip install "sb3-mib[zoo]"``).
    """
    import importlib

    try:
        modules = [importlib.import_module(name) for name in PATCHES]
    except ImportError as error:
        raise ImportError(f'the RL Zoo integration needs rl-zoo3: pip install "sb3-mib[zoo]" ({error})') from error
    for module in modules:
        patch_module(module)
