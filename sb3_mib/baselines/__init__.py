"""The paper's baselines as SB3 algorithms built from MIB's encoders, and the registry of all contenders by name.

- :class:`VanillaSAC` (``vanilla_sac``): concatenated image and proprio codes, encoders trained by the critic alone.
- :class:`DrQSAC` (``drq_sac``): the same with DrQ's random shift and K = M = 2 target/Q averaging.
- :mod:`sb3_mib.baselines.registry`: MIB, its ablations and these baselines by name.

Not here yet: DB (Dynamic Bottleneck) and MuMMI.
"""

from sb3_mib.baselines.common import ConcatExtractor, ConcatPolicy, ConcatSAC
from sb3_mib.baselines.drq_sac import DrQSAC
from sb3_mib.baselines.registry import CONTENDERS, make
from sb3_mib.baselines.vanilla_sac import VanillaSAC

__all__ = ["CONTENDERS", "ConcatExtractor", "ConcatPolicy", "ConcatSAC", "DrQSAC", "VanillaSAC", "make"]
