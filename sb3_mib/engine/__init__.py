"""The engine: SAC-AE's SAC on one shared encoder, the base of MIB and of every baseline.

- :class:`SharedEncoderPolicy` (:mod:`sb3_mib.engine.policies`): SAC-AE's actor and twin critic on one encoder.
- :class:`SharedEncoderSAC` (:mod:`sb3_mib.engine.sac`): one gradient step (the TD target, the critic, actor and
  temperature steps, the EMAs); a method adds its policy, its representation loss and its optimizer.
- :class:`StepLoopSAC` (:mod:`sb3_mib.engine.loop`), its base: the train loop, eager or compiled, the optimizer
  steps by role and the metrics kept on the device.
"""

from sb3_mib.engine.loop import StepLoopSAC
from sb3_mib.engine.policies import SACAEActor, SharedEncoderPolicy
from sb3_mib.engine.sac import SharedEncoderSAC

__all__ = ["SACAEActor", "SharedEncoderPolicy", "SharedEncoderSAC", "StepLoopSAC"]
