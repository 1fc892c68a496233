"""``python -m sb3_mib.train``: rl-zoo3's training script with ``mib_sac`` registered first.

Takes exactly ``python -m rl_zoo3.train``'s flags; it exists because rl-zoo3 checks ``--algo`` against
its registry while parsing arguments, so the algorithm must be registered before (the import hook does
that for ``python -m rl_zoo3.train`` itself; this launcher works without it). Example (a short run)::

    python -m sb3_mib.train --algo mib_sac --env sb3_mib/HurdleWalkerWalk-v0 -n 3000 --progress \\
        --env-kwargs image_size:48 render_quality:"'fast'" -params batch_size:32 learning_starts:500

Hyperparameters come from the project's ``hyperparams/mib_sac.yml`` unless ``-conf FILE`` is given.
"""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> None:
    """Register sb3-mib with rl-zoo3, then run rl-zoo3's ``train()``.

    :param argv: the command line without the program name (default: ``sys.argv[1:]``).
    """
    from sb3_mib.zoo import register

    register()
    from rl_zoo3.train import train

    if argv is not None:
        sys.argv = [sys.argv[0], *argv]
    train()


if __name__ == "__main__":
    main()
