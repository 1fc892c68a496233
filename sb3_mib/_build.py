"""Build step (setuptools ``build_py``) that ships what lives outside the package: the zoo hook and the YAMLs.

Named in ``pyproject.toml`` as ``[tool.setuptools] cmdclass = {build_py = "sb3_mib._build.BuildPy"}``;
setuptools loads this file by path at build time (``sb3_mib/__init__`` does not run), so it may import
only setuptools and the standard library.

- ``sb3_mib_zoo_hook.pth`` goes to the root of the wheel, i.e. into ``site-packages``; Python runs its one
  line at start-up, which installs the rl-zoo3 import hook (``_sb3_mib_zoo_hook.py``, a top-level module
  listed in ``py-modules``). In an editable install (``pip install -e .``) setuptools builds a wheel that
  holds only its own path hook; the ``.pth`` is then written straight into that wheel.
- ``hyperparams/*.yml`` (repository top level) are copied to ``sb3_mib/hyperparams/`` in regular builds,
  where ``sb3_mib.zoo.hyperparams_dir`` finds them; editable installs read the checkout's folder.
"""

from __future__ import annotations

import os
from pathlib import Path

from setuptools.command.build_py import build_py

PTH_NAME = "sb3_mib_zoo_hook.pth"
# Sorted after setuptools' "__editable__.*.pth", whose finder must be active before this line imports the hook.
PTH_LINE = "import _sb3_mib_zoo_hook; _sb3_mib_zoo_hook.install()\n"
HYPERPARAMS_DIR = "hyperparams"


class BuildPy(build_py):
    """``build_py`` that also writes the zoo hook's ``.pth`` file and copies the hyperparameter YAMLs."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            # setuptools' editable_wheel packs the install command's install_lib (the unpacked wheel), not build_lib.
            target = Path(self.get_finalized_command("install").install_lib)
            target.mkdir(parents=True, exist_ok=True)
            (target / PTH_NAME).write_text(PTH_LINE)
            return
        Path(self.build_lib, PTH_NAME).write_text(PTH_LINE)
        source = Path(HYPERPARAMS_DIR)
        if source.is_dir():
            self.mkpath(os.path.join(self.build_lib, "sb3_mib", HYPERPARAMS_DIR))
            for yml in sorted(source.glob("*.yml")):
                self.copy_file(str(yml), os.path.join(self.build_lib, "sb3_mib", HYPERPARAMS_DIR, yml.name))

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        outputs = list(super().get_outputs(include_bytecode))
        if not getattr(self, "editable_mode", False):
            outputs.append(os.path.join(self.build_lib, PTH_NAME))
            outputs += [
                os.path.join(self.build_lib, "sb3_mib", HYPERPARAMS_DIR, yml.name)
                for yml in sorted(Path(HYPERPARAMS_DIR).glob("*.yml"))
            ]
        return outputs
