# DrQ baseline (Yarats et al. 2021, as the paper ran it: image and proprio codes concatenated, proprio encoder trained
# by the critic; sb3_mib/baselines/drq_sac.py). DrQ's own settings (its config.yaml) where they differ from MIB's:
# one EMA rate 0.01 for the whole critic target, encoder included. Batch sizes per task as MIB (DrQ used 512 on DMC).
# Used by `python -m rl_zoo3.train --algo drq_sac` and `python -m sb3_mib.train --algo drq_sac`.
#
# n_timesteps counts AGENT steps (SB3's total_timesteps); the paper counts ENVIRONMENT steps = agent steps x action_repeat.

drq_sac_defaults: &drq_sac
  policy: ConcatPolicy
  buffer_size: 100000
  learning_starts: 1000
  learning_rate: 0.001        # critic (and with it the encoders), actor and temperature (Adam)
  tau: 0.01                   # Q target EMA
  target_update_interval: 2   # gradient steps
  actor_update_interval: 2    # gradient steps
  gamma: 0.99
  ent_coef: auto_0.1          # learned temperature, initial value 0.1, target entropy -|A|
  train_freq: 1
  gradient_steps: 1
  encoder_tau: 0.01           # DrQ: the critic target, encoder included, at critic_tau = 0.01
  image_pad: 4                # random shift, pad 4 (replicate)
  target_augmentations: 2     # K: augmented next observations averaged in the target Q
  q_augmentations: 2          # M: augmented observations averaged in the Q loss
  callback:
    - sb3_mib.experiments.callbacks.ProgressCSVCallback

walker: &walker
  <<: *drq_sac
  batch_size: 128
  env_kwargs:
    action_repeat: 2

sb3_mib/HurdleWalkerWalk-v0:
  <<: *walker
  n_timesteps: 250000  # = 500K environment steps at action repeat 2

sb3_mib/HurdleWalkerRun-v0:
  <<: *walker
  n_timesteps: 500000  # = 1M environment steps at action repeat 2

sb3_mib/HurdleCheetahRun-v0:
  <<: *drq_sac
  batch_size: 512
  env_kwargs:
    action_repeat: 4
  n_timesteps: 250000  # = 1M environment steps at action repeat 4

sb3_mib/AntEmpty-v0:
  <<: *drq_sac
  batch_size: 512
  env_kwargs:
    action_repeat: 2
  n_timesteps: 250000  # = 500K environment steps at action repeat 2

# The hurdle-free DMC tasks with the same egocentric observation (same budgets as their hurdle versions).
sb3_mib/WalkerWalk-v0:
  <<: *walker
  n_timesteps: 250000  # = 500K environment steps at action repeat 2

sb3_mib/WalkerRun-v0:
  <<: *walker
  n_timesteps: 500000  # = 1M environment steps at action repeat 2

sb3_mib/CheetahRun-v0:
  <<: *drq_sac
  batch_size: 512
  env_kwargs:
    action_repeat: 4
  n_timesteps: 250000  # = 1M environment steps at action repeat 4
