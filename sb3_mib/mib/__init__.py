"""MIB for SAC: the algorithm (:class:`SAC`, also ``MIBSAC``) and its policy (:class:`MIBPolicy`)."""

from sb3_mib.mib.policies import MIBPolicy
from sb3_mib.mib.sac import MIBSAC, SAC

__all__ = ["MIBSAC", "SAC", "MIBPolicy"]
