"""The Ant task: dm_control.locomotion's ``Ant`` running through an empty corridor.

``EmptyCorridor`` (width 4 m, length 80 m) with its four red wall planes drawn as CoRAL's modified
corridor draws them: opaque (alpha 1) ordinary geoms of group 0 (dm_control makes them alpha 0.5 in
geom group 3, which MuJoCo does not draw by default), and ``RunThroughCorridor`` with target
velocity 3.0 m/s and neither contact nor height termination; control dt 0.025 s, physics dt 0.005 s,
999 control steps per episode. Only the observables that make up the proprioception are enabled:
in particular the walker's camera observable, which the task enables, is switched off because the
Gymnasium env renders the ``walker/egocentric`` camera itself (once per agent step, not per control step).
"""

from __future__ import annotations

from typing import Any

from sb3_mib.envs.rendering import ensure_gl_backend

ensure_gl_backend()

from dm_control import composer  # noqa: E402
from dm_control.locomotion.arenas import corridors as corridor_arenas  # noqa: E402
from dm_control.locomotion.tasks import corridors as corridor_tasks  # noqa: E402
from dm_control.locomotion.walkers import ant  # noqa: E402

ANT_CONTROL_STEPS = 999
ANT_CONTROL_DT = 0.025
ANT_PHYSICS_DT = 0.005
CORRIDOR_WIDTH = 4.0
CORRIDOR_LENGTH = 80.0
TARGET_VELOCITY = 3.0
# Proprioception, in this order: 8 + 8 + 3 + 3 + 9 = 31.
PROPRIO_OBSERVABLES = ("joints_pos", "joints_vel", "sensors_gyro", "sensors_velocimeter", "sensors_touch")
EGOCENTRIC_CAMERA = "walker/egocentric"
THIRD_PERSON_CAMERA = "walker/sideon"
WALL_GEOM_GROUP = 0  # CoRAL's walls: ordinary geoms, drawn by default


def wall_geoms(arena: corridor_arenas.EmptyCorridor) -> list[Any]:
    """Return the corridor's four wall planes (left, right, near and far end): its planes but the ground.

    :param arena: the corridor.
    :return: their MJCF elements.
    """
    ground = set(arena.ground_geoms)
    walls = [g for g in arena.mjcf_model.worldbody.find_all("geom") if g.type == "plane" and g not in ground]
    assert len(walls) == 4, f"expected 4 wall planes in dm_control's EmptyCorridor, found {len(walls)}"
    return walls


def make_ant() -> composer.Environment:
    """Build the Ant corridor task as a composer environment (999 control steps of 0.025 s).

    :return: the dm_env; its observation has the keys ``walker/<name>`` for ``PROPRIO_OBSERVABLES``.
    """
    walker = ant.Ant()
    arena = corridor_arenas.EmptyCorridor(
        corridor_width=CORRIDOR_WIDTH, corridor_length=CORRIDOR_LENGTH, visible_side_planes=True
    )
    for wall in wall_geoms(arena):  # CoRAL's modified corridor: opaque walls that every camera draws
        wall.rgba = (*wall.rgba[:3], 1.0)
        wall.group = WALL_GEOM_GROUP
    task = corridor_tasks.RunThroughCorridor(
        walker=walker,
        arena=arena,
        target_velocity=TARGET_VELOCITY,
        contact_termination=False,
        terminate_at_height=None,
        physics_timestep=ANT_PHYSICS_DT,
        control_timestep=ANT_CONTROL_DT,
    )
    for name, observable in walker.observables.as_dict(fully_qualified=False).items():
        observable.enabled = name in PROPRIO_OBSERVABLES
    # The composer time limit compares physics time (a float sum of 0.005 s steps) with the limit;
    # half a control step of slack makes it end after exactly 999 control steps.
    env = composer.Environment(
        task,
        time_limit=(ANT_CONTROL_STEPS - 0.5) * ANT_CONTROL_DT,
        # The corridor never changes, so compile once: keeps the physics (and its GL context) across resets.
        recompile_mjcf_every_episode=False,
        strip_singleton_obs_buffer_dim=True,
    )
    # Composer compiles the physics at the first reset; do it now so that the physics the Gymnasium env
    # binds its camera to is the one used for every episode.
    env.reset()
    return env
