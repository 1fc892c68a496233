"""The model's parts, free of any algorithm: the encoders, the paper's losses, bf16 precision, the random shift.

- :mod:`sb3_mib.nn.encoders`: SAC-AE's conv encoder, the vector encoder, one encoder per observation key.
- :mod:`sb3_mib.nn.losses`: the paper's equations as pure functions (KL, bilinear InfoNCE, the MIB objective).
- :mod:`sb3_mib.nn.precision`: bf16 autocast and the float32 islands inside it.
- :mod:`sb3_mib.nn.augment`: DrQ's random shift.
"""
