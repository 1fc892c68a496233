"""The experiment side: what a run is evaluated on, how runs are launched, and how their results become tables.

- :mod:`~sb3_mib.experiments.conditions`: the zero-shot conditions (clean, white noise, natural backgrounds).
- :mod:`~sb3_mib.experiments.rollouts`: loading a model to act with, and the one loop over conditions.
- :mod:`~sb3_mib.experiments.callbacks`: training-time evaluation, progress files and resumable checkpoints.
- :mod:`~sb3_mib.experiments.grid`: methods x tasks x seeds, in this process or on Ray.
- :mod:`~sb3_mib.experiments.statistics` (numpy only), :mod:`~sb3_mib.experiments.scores`,
  :mod:`~sb3_mib.experiments.tables`, :mod:`~sb3_mib.experiments.figures`: numbers, then text and pictures.
- :mod:`~sb3_mib.experiments.evaluation`: the zero-shot evaluation's rows, summary and files.
- :mod:`~sb3_mib.experiments.zoo_runs`, :mod:`~sb3_mib.experiments.arguments`: rl-zoo3 run folders, command lines.
"""
