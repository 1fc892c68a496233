"""Tests of the tasks (sb3_mib.envs): spaces, hurdles, walls, camera, seeding, episodes, rewards, perturbations, errors.

Small images (16-32 px) and ``render_quality="fast"`` keep the file at well under a minute on 2 CPU cores.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

import sb3_mib
from sb3_mib.envs import rendering
from sb3_mib.envs.egocentric import TASKS, EgocentricEnv, make_env
from sb3_mib.envs.hurdles import HURDLE_HALF_HEIGHT, HURDLE_MATERIAL, HURDLE_X, N_HURDLES, hurdle_geom_ids
from sb3_mib.envs.perturbations import ProprioNoise, background_mask
from sb3_mib.envs.registration import TASK_IDS

MAIN_IDS = ["sb3_mib/HurdleWalkerWalk-v0", "sb3_mib/HurdleWalkerRun-v0", "sb3_mib/HurdleCheetahRun-v0", "sb3_mib/AntEmpty-v0"]
PLAIN_IDS = ["sb3_mib/WalkerWalk-v0", "sb3_mib/WalkerRun-v0", "sb3_mib/CheetahRun-v0"]
HURDLE_IDS = MAIN_IDS[:3]
PROPRIO_DIMS = {"Walker": 20, "Cheetah": 15, "Ant": 31}
FAST = {"render_quality": "fast"}


def proprio_dim(env_id: str) -> int:
    return next(d for key, d in PROPRIO_DIMS.items() if key in env_id)


def zero_action(env: gym.Env) -> np.ndarray:
    return np.zeros(env.action_space.shape, dtype=np.float32)


class StubVideoSource:
    """Stands in for sb3_mib.envs.videos' VideoSource: seeded random colour frames."""

    def __init__(self) -> None:
        self._rng = np.random.default_rng(0)

    def reset(self, rng: np.random.Generator) -> None:
        self._rng = np.random.default_rng(rng.integers(2**31))

    def next_frame(self, height: int, width: int) -> np.ndarray:
        return self._rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def walker() -> EgocentricEnv:
    env = gym.make("sb3_mib/HurdleWalkerWalk-v0", image_size=32, **FAST)
    yield env.unwrapped
    env.close()


@pytest.fixture(scope="module", params=MAIN_IDS + PLAIN_IDS)
def any_env(request: pytest.FixtureRequest) -> tuple[str, gym.Env]:
    env = gym.make(request.param, image_size=16, **FAST)
    yield request.param, env
    env.close()


# --- registration and import ------------------------------------------------------------------------------------------


def test_registration_is_light_and_idempotent() -> None:
    code = (
        "import sys, gymnasium as gym\n"
        "import sb3_mib\n"
        "heavy = [m for m in ('torch', 'dm_control', 'mujoco') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
        "sb3_mib.register_envs(); sb3_mib.register_envs()\n"
        "assert 'sb3_mib/AntEmpty-v0' in gym.registry\n"
    )
    subprocess.run([sys.executable, "-W", "error::UserWarning", "-c", code], check=True, env=dict(os.environ))


def test_make_with_module_prefix_without_import() -> None:
    code = (
        "import sys, gymnasium as gym\n"
        "env = gym.make('sb3_mib:sb3_mib/HurdleWalkerWalk-v0', image_size=16, render_quality='fast')\n"
        "obs, _ = env.reset(seed=0)\n"
        "assert obs['image'].shape == (9, 16, 16)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, env=dict(os.environ))


def test_all_ids_registered() -> None:
    sb3_mib.register_envs()
    assert set(TASK_IDS) == set(MAIN_IDS + PLAIN_IDS)
    for env_id in TASK_IDS:
        assert env_id in gym.registry


# --- spaces ------------------------------------------------------------------------------------------------------------


def test_spaces_and_observation(any_env: tuple[str, gym.Env]) -> None:
    env_id, env = any_env
    d = proprio_dim(env_id)
    space = env.observation_space
    assert isinstance(space, gym.spaces.Dict) and set(space.spaces) == {"image", "proprio"}
    assert space["image"].shape == (9, 16, 16) and space["image"].dtype == np.uint8
    assert space["image"].low.min() == 0 and space["image"].high.max() == 255
    assert space["proprio"].shape == (d,) and space["proprio"].dtype == np.float32
    assert env.unwrapped.frame_stack == 3
    assert env.action_space.dtype == np.float32 and np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    obs, info = env.reset(seed=1)
    assert obs in space and isinstance(info, dict)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs in space
    assert obs["image"].dtype == np.uint8 and obs["proprio"].dtype == np.float32
    assert isinstance(reward, float) and not terminated and not truncated
    # env.unwrapped.physics is dm_control's physics.
    assert hasattr(env.unwrapped.physics, "named") and env.unwrapped.physics.model.ncam >= 1


def test_proprio_matches_spec_table(walker: EgocentricEnv) -> None:
    walker.reset(seed=0)
    obs, *_ = walker.step(zero_action(walker))
    p = walker.physics
    expected = np.concatenate([p.orientations(), p.velocity()[3:]]).astype(np.float32)
    np.testing.assert_allclose(obs["proprio"], expected, rtol=1e-6)


def test_cheetah_and_ant_proprio_pieces() -> None:
    env = make_env("hurdle_cheetah_run", image_size=16, **FAST)
    obs, _ = env.reset(seed=0)
    p = env.unwrapped.physics
    expected = np.concatenate([p.data.qpos[1:][-6:], p.data.qvel]).astype(np.float32)
    np.testing.assert_allclose(obs["proprio"], expected, rtol=1e-6)
    env.close()
    env = make_env("ant_empty", image_size=16, **FAST)
    obs, _ = env.reset(seed=0)
    ts_obs = env.unwrapped._env.step(np.zeros(8)).observation
    sizes = [
        ts_obs[f"walker/{k}"].size
        for k in ("joints_pos", "joints_vel", "sensors_gyro", "sensors_velocimeter", "sensors_touch")
    ]
    assert sizes == [8, 8, 3, 3, 9]
    env.close()


def test_frame_stack_oldest_first(walker: EgocentricEnv) -> None:
    obs, _ = walker.reset(seed=0)
    first = obs["image"][-3:]
    for k in range(3):
        np.testing.assert_array_equal(obs["image"][3 * k : 3 * k + 3], first)
    previous = obs["image"]
    for _ in range(3):
        obs, *_ = walker.step(walker.action_space.sample())
        np.testing.assert_array_equal(obs["image"][:-3], previous[3:])
        np.testing.assert_array_equal(obs["image"][-3:], walker.render_egocentric().transpose(2, 0, 1))
        previous = obs["image"]


def test_frame_stack_option() -> None:
    env = make_env("walker_walk", image_size=16, frame_stack=1, **FAST)
    obs, _ = env.reset(seed=0)
    assert obs["image"].shape == (3, 16, 16) and env.unwrapped.frame_stack == 1
    env.close()


# --- hurdles -----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", HURDLE_IDS)
def test_hurdle_layout(env_id: str) -> None:
    env = make_env(TASK_IDS[env_id], image_size=16, **FAST).unwrapped
    p = env.physics
    ids = hurdle_geom_ids(p)
    assert len(ids) == N_HURDLES
    # CoRAL's look: dm_control's grid material (checker texture), tinted by the per-episode rgba.
    np.testing.assert_array_equal(p.model.geom_matid[ids], p.model.name2id(HURDLE_MATERIAL, "material"))
    layouts = []
    for seed in (0, 1):
        env.reset(seed=seed)
        m, d = p.model, p.data
        size, pos, rgba = m.geom_size[ids], d.geom_xpos[ids], m.geom_rgba[ids]
        np.testing.assert_allclose(size[:, :2], np.tile([0.1, 0.8], (N_HURDLES, 1)))
        assert np.all((size[:, 2] >= HURDLE_HALF_HEIGHT[0]) & (size[:, 2] <= HURDLE_HALF_HEIGHT[1]))
        assert np.all((pos[:, 0] >= HURDLE_X[0]) & (pos[:, 0] <= HURDLE_X[1]))
        np.testing.assert_allclose(pos[:, 1], 0.0)
        np.testing.assert_allclose(pos[:, 2], size[:, 2])  # resting on the floor
        np.testing.assert_allclose(rgba[:, [0, 2, 3]], np.tile([1.0, 0.0, 1.0], (N_HURDLES, 1)))  # autumn(t) = (1, t, 0)
        assert rgba[:, 1].min() >= 0 and rgba[:, 1].max() <= 1 and rgba[:, 1].std() > 0.1
        layouts.append(pos[:, 0].copy())
        env.reset()
        assert not np.allclose(p.data.geom_xpos[ids, 0], layouts[-1]), "a new layout at every reset"
    assert not np.allclose(layouts[0], layouts[1])
    env.reset(seed=0)
    np.testing.assert_array_equal(p.data.geom_xpos[ids, 0], layouts[0])
    # The floor covers every hurdle position.
    floor = env.floor_geom_ids[0]
    assert p.model.geom_pos[floor, 0] + p.model.geom_size[floor, 0] >= 205
    env.close()


@pytest.mark.parametrize("env_id", PLAIN_IDS)
def test_plain_tasks_have_no_hurdles(env_id: str) -> None:
    env = make_env(TASK_IDS[env_id], image_size=16, **FAST)
    assert len(hurdle_geom_ids(env.unwrapped.physics)) == 0
    env.close()


@pytest.mark.parametrize(
    ("env_id", "foot"), [("sb3_mib/HurdleWalkerWalk-v0", "right_foot"), ("sb3_mib/HurdleCheetahRun-v0", "bfoot")]
)
def test_moved_hurdles_collide(env_id: str, foot: str) -> None:
    env = gym.make(env_id, image_size=16, **FAST)
    env.reset(seed=0)
    p = env.unwrapped.physics
    ids = hurdle_geom_ids(p)
    m = p.model
    m.body_pos[m.geom_bodyid[ids[50]]] = p.data.geom_xpos[m.name2id(foot, "geom")]  # move a hurdle into the foot
    p.forward()
    contacts = [c for c in p.data.contact[: p.data.ncon] if ids[50] in (c.geom1, c.geom2)]
    # Detected and passed on to the solver as a constraint: a massless static body is as solid as the world.
    assert contacts and all(c.efc_address >= 0 for c in contacts)
    env.close()


@pytest.mark.parametrize("env_id", HURDLE_IDS)
def test_hurdles_leave_the_robot_mass_alone(env_id: str) -> None:
    from dm_control.mujoco import Physics
    from dm_control.suite import cheetah as dmc_cheetah
    from dm_control.suite import walker as dmc_walker

    env = gym.make(env_id, image_size=16, **FAST)
    m = env.unwrapped.physics.model
    domain = env.unwrapped.task_spec.domain
    ref = Physics.from_xml_string(*{"walker": dmc_walker, "cheetah": dmc_cheetah}[domain].get_model_and_assets()).model
    n = ref.nbody  # the robot's bodies (and the world) come first, the hurdle bodies after them
    for i in range(n):
        assert m.id2name(i, "body") == ref.id2name(i, "body")
        # The cheetah's settotalmass="14" is shared among the robot's bodies only, as in dm_control.
        for field in ("body_mass", "body_inertia", "body_ipos", "body_iquat"):
            np.testing.assert_allclose(getattr(m, field)[i], getattr(ref, field)[i], rtol=1e-12, atol=1e-15, err_msg=field)
    expected_total = 14.0 if domain == "cheetah" else ref.body_mass.sum()
    assert m.body_mass[:n].sum() == pytest.approx(expected_total, rel=1e-12)
    hurdle_bodies = m.geom_bodyid[hurdle_geom_ids(env.unwrapped.physics)]
    np.testing.assert_array_equal(np.sort(hurdle_bodies), np.arange(n, m.nbody))  # one body per hurdle, nothing else
    # Static (no joints, welded to the world) and massless.
    assert np.all(m.body_jntnum[hurdle_bodies] == 0) and np.all(m.body_dofnum[hurdle_bodies] == 0)
    assert np.all(m.body_weldid[hurdle_bodies] == 0)
    assert np.all(m.body_mass[hurdle_bodies] == 0) and np.all(m.body_inertia[hurdle_bodies] == 0)
    env.close()


def test_hurdle_look_is_tinted_grid() -> None:
    env = gym.make("sb3_mib/HurdleCheetahRun-v0", image_size=32, **FAST).unwrapped
    env.reset(seed=0)
    p = env.physics
    p.named.data.qpos["rooty"] = 0.0
    ids = hurdle_geom_ids(p)
    p.model.body_pos[p.model.geom_bodyid[ids[0]], 0] = p.named.data.xpos["torso", "x"] + 1.2  # in view
    p.forward()
    seg = env.render_egocentric(segmentation=True)
    mask = (seg[..., 0] == ids[0]) & (seg[..., 1] == 5)  # mjOBJ_GEOM
    assert mask.sum() > 20
    grid = env.render_egocentric()[mask].mean(axis=0)
    p.model.geom_matid[ids[0]] = -1
    plain = env.render_egocentric()[mask].mean(axis=0)
    # MuJoCo multiplies the texture (checker of (.1, .2, .3) and (.2, .3, .4)) by the geom's autumn rgba
    # (which replaces the material's white): a dark red-brown; the bare rgba would be bright orange.
    assert 10 < grid[0] < 90 and grid[2] < 15, grid
    assert plain[0] > 200, plain
    env.close()


def test_ant_corridor_walls_are_opaque_ordinary_geoms() -> None:
    from sb3_mib.envs.ant import wall_geoms

    env = gym.make("sb3_mib/AntEmpty-v0", image_size=32, **FAST).unwrapped
    env.reset(seed=0)
    p = env.physics
    walls = p.bind(wall_geoms(env._env.task.root_entity)).element_id
    assert len(set(walls.tolist())) == 4
    # CoRAL's corridor: red, alpha 1, geom group 0 (dm_control's: alpha 0.5 in group 3, hidden by default).
    np.testing.assert_array_equal(p.model.geom_rgba[walls], np.tile([1.0, 0.0, 0.0, 1.0], (4, 1)))
    np.testing.assert_array_equal(p.model.geom_group[walls], 0)
    assert not env.camera.option.geomgroup[3], "no extra geom group is switched on"
    seg = env.render_egocentric(segmentation=True)
    in_view = np.isin(seg[..., 0], walls) & (seg[..., 1] == 5)  # mjOBJ_GEOM
    assert in_view.mean() > 0.2, "the default scene option draws the walls"
    env.close()


# --- egocentric camera -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", MAIN_IDS)
def test_camera_rides_on_the_robot_and_looks_ahead_down(env_id: str) -> None:
    env = make_env(TASK_IDS[env_id], image_size=32, **FAST).unwrapped
    env.reset(seed=0)
    p = env.physics
    cam = p.model.name2id(env.task_spec.camera, "camera")
    if env.task_spec.domain != "ant":
        p.named.data.qpos["rooty"] = 0.0  # upright
        p.forward()
    forward = -p.data.cam_xmat[cam].reshape(3, 3)[:, 2]  # MuJoCo cameras look along their -z axis
    assert forward[0] > 0.5, forward  # ahead (+x)
    # Walker and cheetah (CoRAL's euler (0, 300, -90)): 30 degrees down; the Ant's own camera looks level.
    assert forward[2] < -0.4 if env.task_spec.domain != "ant" else abs(forward[2]) < 0.1, forward
    before_pos, before_img = p.data.cam_xpos[cam].copy(), env.render_egocentric()
    if env.task_spec.domain == "ant":
        # Sideways: 1 m ahead, the corridor of plain opaque walls looks the same at 32 px.
        p.data.qpos[1] += 1.0  # the free joint's y
        shift = [0.0, 1.0, 0.0]
    else:
        p.named.data.qpos["rootx"] += 1.0
        shift = [1.0, 0.0, 0.0]
    p.forward()
    np.testing.assert_allclose(p.data.cam_xpos[cam] - before_pos, shift, atol=1e-9)
    assert not np.array_equal(env.render_egocentric(), before_img)
    env.close()


def test_render_modes_and_qualities() -> None:
    fast = make_env("hurdle_walker_walk", image_size=16, render_quality="fast", render_mode="rgb_array")
    paper = make_env("hurdle_walker_walk", image_size=16, render_quality="paper")
    obs_fast, _ = fast.reset(seed=0)
    obs_paper, _ = paper.reset(seed=0)
    np.testing.assert_array_equal(obs_fast["proprio"], obs_paper["proprio"])
    assert not np.array_equal(obs_fast["image"], obs_paper["image"])
    # Fast mode changes appearance only: the segmentation is the same.
    np.testing.assert_array_equal(
        fast.unwrapped.render_egocentric(segmentation=True), paper.unwrapped.render_egocentric(segmentation=True)
    )
    frame = fast.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    fast.close()
    paper.close()


# --- seeding, episodes, rewards ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("task", ["hurdle_walker_run", "ant_empty"])
def test_same_seed_same_trajectory(task: str) -> None:
    envs = [make_env(task, image_size=16, **FAST) for _ in range(2)]
    actions = np.random.default_rng(0).uniform(-1, 1, size=(5, *envs[0].action_space.shape)).astype(np.float32)
    runs = []
    for env in envs:
        obs, _ = env.reset(seed=7)
        trajectory = [obs]
        for action in actions:
            obs, reward, *_ = env.step(action)
            trajectory.append({**obs, "reward": np.array(reward)})
        runs.append(trajectory)
    for a, b in zip(*runs, strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    if task != "ant_empty":  # dm_control's Ant corridor starts every episode in the same pose
        other, _ = envs[0].reset(seed=8)
        assert not np.array_equal(other["proprio"], runs[0][0]["proprio"])
    for env in envs:
        env.close()


@pytest.mark.parametrize(
    ("task", "action_repeat", "agent_steps"),
    [("walker_walk", 8, 125), ("hurdle_cheetah_run", 8, 125), ("ant_empty", 4, 250)],  # ceil(1000 / 8), ceil(999 / 4)
)
def test_episode_length_and_truncation(task: str, action_repeat: int, agent_steps: int) -> None:
    # A larger action repeat than the paper's keeps the episode cheap: fewer renders, same control steps.
    env = make_env(task, image_size=16, action_repeat=action_repeat, **FAST)
    assert env.unwrapped.max_agent_steps == agent_steps
    env.reset(seed=0)
    dm_env = env.unwrapped._env
    for step in range(1, agent_steps + 1):
        _, _, terminated, truncated, _ = env.step(zero_action(env))
        assert not terminated
        assert truncated == (step == agent_steps), step
    control_steps = 999 if task == "ant_empty" else 1000
    assert round(dm_env.physics.data.time / dm_env.control_timestep()) == control_steps
    env.close()


def test_paper_episode_lengths() -> None:
    for task, spec in TASKS.items():
        expected = 500 if spec.domain == "walker" else 250 if spec.domain == "cheetah" else 500
        assert spec.action_repeat == {"walker": 2, "cheetah": 4, "ant": 2}[spec.domain]
        assert -(-spec.control_steps // spec.action_repeat) == expected, task


def test_reward_is_summed_over_the_repeat() -> None:
    env, twin = (make_env("hurdle_walker_walk", image_size=16, **FAST) for _ in range(2))
    env.reset(seed=3)
    twin.reset(seed=3)
    dm_env = twin.unwrapped._env
    rng = np.random.default_rng(1)
    for _ in range(4):
        action = rng.uniform(-1, 1, size=6).astype(np.float32)
        _, reward, *_ = env.step(action)
        manual = sum(dm_env.step(action).reward for _ in range(2))
        assert reward == pytest.approx(manual, rel=1e-12) and manual > 0
    env.close()
    twin.close()


def test_terminated_only_when_discount_is_zero(walker: EgocentricEnv, monkeypatch: pytest.MonkeyPatch) -> None:
    walker.reset(seed=0)
    dm_env = walker._env
    calls = []
    real_step = dm_env.step

    def step_then_fail(action: np.ndarray):
        calls.append(1)
        return real_step(action)._replace(step_type=2, discount=0.0)  # dm_env.StepType.LAST

    monkeypatch.setattr(dm_env, "step", step_then_fail)
    _, _, terminated, truncated, info = walker.step(zero_action(walker))
    assert terminated and not truncated and info["discount"] == 0.0
    assert len(calls) == 1, "the repeat stops when the episode ends"
    monkeypatch.undo()
    walker.reset(seed=0)


# --- perturbations -----------------------------------------------------------------------------------------------------


class _ConstantProprioEnv(gym.Env):
    observation_space = gym.spaces.Dict({"proprio": gym.spaces.Box(-np.inf, np.inf, (50,), np.float32)})
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return {"proprio": np.ones(50, np.float32)}, {}

    def step(self, action):
        return {"proprio": np.ones(50, np.float32)}, 0.0, False, False, {}


def test_proprio_noise_statistics() -> None:
    env = ProprioNoise(_ConstantProprioEnv(), std=0.3, seed=0)
    samples = [env.reset(seed=5)[0]["proprio"]] + [env.step(np.zeros(1))[0]["proprio"] for _ in range(400)]
    noise = np.stack(samples) - 1.0
    assert samples[0].dtype == np.float32
    assert abs(noise.mean()) < 0.01 and noise.std() == pytest.approx(0.3, rel=0.03)
    np.testing.assert_array_equal(env.reset(seed=5)[0]["proprio"], samples[0])  # the seed fixes the noise
    with pytest.raises(ValueError, match="std"):
        ProprioNoise(_ConstantProprioEnv(), std=-0.1)


def test_proprio_noise_option() -> None:
    noisy = gym.make("sb3_mib/HurdleCheetahRun-v0", image_size=16, proprio_noise_std=0.2, **FAST)
    clean = gym.make("sb3_mib/HurdleCheetahRun-v0", image_size=16, **FAST)
    assert noisy.unwrapped.frame_stack == 3
    action = np.full(6, 0.1, np.float32)
    diffs = []
    for t in range(11):
        a, b = (env.reset(seed=2)[0] if t == 0 else env.step(action)[0] for env in (noisy, clean))
        np.testing.assert_array_equal(a["image"], b["image"])
        diffs.append(a["proprio"] - b["proprio"])
    diff = np.stack(diffs)
    assert abs(diff.mean()) < 0.05 and diff.std() == pytest.approx(0.2, rel=0.15)
    noisy.close()
    clean.close()


@pytest.mark.parametrize("task", ["hurdle_walker_walk", "hurdle_cheetah_run", "ant_empty"])
def test_background_replaces_only_sky_and_floor(task: str) -> None:
    bg = make_env(task, image_size=32, background=StubVideoSource(), **FAST).unwrapped
    clean = make_env(task, image_size=32, **FAST).unwrapped
    for env in (bg, clean):
        env.reset(seed=4)
        if env.task_spec.domain != "ant":
            # Put a hurdle in view, just ahead of the robot.
            p = env.physics
            p.named.data.qpos["rooty"] = 0.0
            ids = hurdle_geom_ids(p)
            p.model.body_pos[p.model.geom_bodyid[ids[0]], 0] = p.named.data.xpos["torso", "x"] + 1.0
    obs_bg, *_ = bg.step(zero_action(bg))
    obs_clean, *_ = clean.step(zero_action(clean))
    mask = bg.last_background_mask
    seg = clean.render_egocentric(segmentation=True)
    np.testing.assert_array_equal(mask, background_mask(seg, clean.floor_geom_ids))
    assert 0.05 < mask.mean() < 0.99
    new, old = obs_bg["image"][-3:].transpose(1, 2, 0), obs_clean["image"][-3:].transpose(1, 2, 0)
    np.testing.assert_array_equal(new[~mask], old[~mask])  # robot (and hurdles) untouched
    assert (new[mask] != old[mask]).any(axis=-1).mean() > 0.9  # background replaced
    # What is kept is robot or hurdle geometry, never the floor or the sky.
    kept_ids = set(np.unique(seg[~mask][:, 0]))
    assert -1 not in kept_ids and not kept_ids & set(clean.floor_geom_ids.tolist())
    if task != "ant_empty":
        assert set(hurdle_geom_ids(clean.physics).tolist()) & kept_ids, "a hurdle is in view and kept"
    np.testing.assert_array_equal(obs_bg["proprio"], obs_clean["proprio"])
    bg.close()
    clean.close()


def test_background_from_videos_module() -> None:
    env = gym.make("sb3_mib/HurdleWalkerWalk-v0", image_size=16, background="noise", background_split="test", **FAST)
    first, _ = env.reset(seed=0)
    assert first in env.observation_space
    step, *_ = env.step(zero_action(env))
    assert not np.array_equal(step["image"][-3:], first["image"][-3:])  # the video plays on
    again, _ = env.reset(seed=0)  # the seed fixes the video and its start too
    np.testing.assert_array_equal(first["image"], again["image"])
    env.close()


def test_preview_grid() -> None:
    from sb3_mib.envs.preview import make_grid

    grid = make_grid(quality="fast", scale=1)
    assert grid.shape == (2 * (84 + 14), 4 * 84, 3) and grid.dtype == np.uint8


# --- bad input ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"image_size": 8}, "image_size must be an integer >= 16"),
        ({"image_size": 84.0}, "image_size must be an integer"),
        ({"frame_stack": 0}, "frame_stack must be an integer >= 1"),
        ({"action_repeat": 0}, "action_repeat must be an integer >= 1"),
        ({"proprio_noise_std": -0.5}, "proprio_noise_std must be a finite number >= 0"),
        ({"proprio_noise_std": float("nan")}, "proprio_noise_std"),
        ({"render_quality": "ultra"}, "render_quality must be one of"),
        ({"background_split": "validation"}, "background_split must be 'train' or 'test'"),
        ({"render_mode": "human"}, "render_mode must be None or 'rgb_array'"),
        ({"hurdles": "yes"}, "hurdles must be True, False or None"),
    ],
)
def test_bad_options(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        gym.make("sb3_mib/HurdleWalkerWalk-v0", **kwargs)


def test_bad_task_and_ant_hurdles() -> None:
    with pytest.raises(ValueError, match="unknown task 'hurdle_ant'"):
        make_env("hurdle_ant")
    with pytest.raises(ValueError, match="Ant corridor has no hurdles"):
        gym.make("sb3_mib/AntEmpty-v0", hurdles=True)


def test_gl_backend_selection(monkeypatch: pytest.MonkeyPatch) -> None:
    assert rendering._probe(os.environ.get("MUJOCO_GL", "egl"))[0], "the backend the tests render with must pass the probe"
    monkeypatch.setenv("MUJOCO_GL", "egl")  # select_backend exports its choice; restore afterwards
    tried = []

    def probe(backend: str) -> tuple[bool, str]:
        tried.append(backend)
        return backend == "osmesa", "libEGL.so.1: cannot open shared object file"

    assert rendering.select_backend(probe) == "osmesa" and tried == ["egl", "osmesa"]
    assert os.environ["MUJOCO_GL"] == "osmesa"
    with pytest.raises(rendering.GLBackendError, match=r"apt-get install libegl1 libgl1-mesa-dri.*MUJOCO_GL="):
        rendering.select_backend(lambda backend: (False, "no display"))


def test_a_software_renderer_on_a_cuda_machine_is_named_once(monkeypatch: pytest.MonkeyPatch) -> None:
    env = gym.make("sb3_mib/HurdleWalkerWalk-v0", image_size=32, render_quality="fast")
    physics = env.unwrapped.physics
    renderer = rendering.gl_renderer(physics)
    assert renderer.strip()  # the GL implementation's name, e.g. "llvmpipe (LLVM 15.0.7, 256 bits)"
    monkeypatch.setattr(rendering, "_renderer_checked", False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert rendering.warn_if_software_renderer(physics, cuda_available=lambda: False) is None  # no GPU: nothing to say
        if not any(name in renderer.lower() for name in rendering.SOFTWARE_RENDERERS):  # a GPU's EGL: silent too
            assert rendering.warn_if_software_renderer(physics, cuda_available=lambda: True) is None
            return
    with pytest.warns(UserWarning, match=r"software renderer .* MUJOCO_EGL_DEVICE_ID"):
        assert rendering.warn_if_software_renderer(physics, cuda_available=lambda: True) == renderer
    assert rendering.warn_if_software_renderer(physics, cuda_available=lambda: True) is None  # once per process
    env.close()


# --- checkers ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", MAIN_IDS + PLAIN_IDS)
def test_gymnasium_and_sb3_check_env(env_id: str) -> None:
    from gymnasium.utils.env_checker import check_env as gym_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id, image_size=16, render_mode="rgb_array", **FAST)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # SB3 warns about 16x16 images being small for its NatureCNN
        gym_check_env(env.unwrapped)
        sb3_check_env(env.unwrapped, warn=True)
    env.close()
