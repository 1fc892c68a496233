"""The engine: SAC-AE's SAC on one shared encoder, the base of MIB and of every baseline.

- :class:`SharedEncoderPolicy` (:mod:`sb3_mib.engine.policies`): SAC-AE's actor and twin critic on one encoder.
- :class:`SharedEncoderSAC` (:mod:`sb3_mib.engine.sac`): the train loop, the critic, actor and temperature steps, the
  EMAs, the metrics and the compiled step; a method adds its policy, its representation loss and its optimizer.
"""

from sb3_mib.engine.policies import SACAEActor, SharedEncoderPolicy
from sb3_mib.engine.sac import SharedEncoderSAC

__all__ = ["SACAEActor", "SharedEncoderPolicy", "SharedEncoderSAC"]
