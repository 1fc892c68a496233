"""FrameStackReplayBuffer against SB3's DictReplayBuffer on the same stream of transitions."""

from __future__ import annotations

import pickle
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import DictReplayBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from sb3_mib.engine.buffers import FrameStackReplayBuffer, frame_stack_memory_bytes, replay_buffer_nbytes

K, C, HW, PROPRIO, ACTION = 3, 3, 8, 5, 2
# Episode lengths per env (cycled): different per env, with one-step episodes
LENGTHS = ([4, 1, 7, 3, 9, 2], [6, 2, 1, 8, 5])


def make_spaces(k: int = K) -> tuple[spaces.Dict, spaces.Box]:
    obs_space = spaces.Dict(
        {
            "image": spaces.Box(0, 255, (C * k, HW, HW), np.uint8),
            "proprio": spaces.Box(-np.inf, np.inf, (PROPRIO,), np.float32),
        }
    )
    return obs_space, spaces.Box(-1, 1, (ACTION,), np.float32)


def fake_stream(
    n_steps: int, n_envs: int, seed: int = 0, cut_at: int | None = None, newest_first: bool = False
) -> Iterator[tuple[dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, list[dict]]]:
    """
    Transitions as SB3's ``_store_transition`` hands them to ``add``: frames unique per step, stacked oldest
    first, terminal observation as next_obs at episode ends, termination and truncation alternating.

    :param n_steps: steps (of all envs together)
    :param n_envs: parallel envs
    :param seed: RNG seed
    :param cut_at: at this step every env is reset without a done (as ``learn(reset_num_timesteps=True)`` does)
    :param newest_first: stack the wrong way round (for the mismatch test)
    """
    rng = np.random.default_rng(seed)
    counter = 0

    def frame(env_idx: int) -> np.ndarray:
        nonlocal counter
        counter += 1
        out = rng.integers(0, 256, (C, HW, HW), dtype=np.uint8)
        out[0, 0, :3] = (counter % 256, counter // 256, env_idx)  # unique, whatever the RNG draws
        return out

    def reset_stack(env_idx: int, episode: int) -> np.ndarray:
        # "Whatever the env does at reset": copies of the first frame, zeros (VecFrameStack), or other frames
        first = frame(env_idx)
        older = {0: [first] * (K - 1), 1: [np.zeros_like(first)] * (K - 1), 2: [frame(env_idx) for _ in range(K - 1)]}
        return np.stack([*older[episode % 3], first])

    def stacked(frames: np.ndarray) -> np.ndarray:
        return (frames[::-1] if newest_first else frames).reshape(K * C, HW, HW).copy()

    episode = [0] * n_envs
    t = [0] * n_envs
    stacks = [reset_stack(e, 0) for e in range(n_envs)]
    proprio = rng.normal(size=(n_envs, PROPRIO)).astype(np.float32)
    for step in range(n_steps):
        if step == cut_at:
            for e in range(n_envs):
                stacks[e], t[e] = reset_stack(e, episode[e]), 0
        obs = {"image": np.stack([stacked(s) for s in stacks]), "proprio": proprio.copy()}
        action = rng.uniform(-1, 1, (n_envs, ACTION)).astype(np.float32)
        reward = rng.normal(size=n_envs).astype(np.float32)
        next_proprio = rng.normal(size=(n_envs, PROPRIO)).astype(np.float32)
        done = np.zeros(n_envs, dtype=bool)
        infos: list[dict[str, Any]] = [{} for _ in range(n_envs)]
        next_images = []
        for e in range(n_envs):
            stacks[e] = np.concatenate([stacks[e][1:], frame(e)[None]])
            next_images.append(stacked(stacks[e]))
            t[e] += 1
            if t[e] == LENGTHS[e % 2][episode[e] % len(LENGTHS[e % 2])]:
                done[e] = True
                infos[e]["TimeLimit.truncated"] = bool(episode[e] % 2)  # truncation every other episode
                infos[e]["terminal_observation"] = {"image": next_images[e], "proprio": next_proprio[e]}
                episode[e] += 1
                stacks[e], t[e] = reset_stack(e, episode[e]), 0
        # next_obs holds the terminal observations, as SB3 substitutes them
        next_obs = {"image": np.stack(next_images), "proprio": next_proprio.copy()}
        proprio = np.where(done[:, None], rng.normal(size=(n_envs, PROPRIO)), next_proprio).astype(np.float32)
        yield obs, next_obs, action, reward, done, infos


def make_buffers(buffer_size: int, n_envs: int, **kwargs: Any) -> tuple[FrameStackReplayBuffer, DictReplayBuffer]:
    obs_space, action_space = make_spaces()
    ours = FrameStackReplayBuffer(buffer_size, obs_space, action_space, device="cpu", n_envs=n_envs, **kwargs)
    ref = DictReplayBuffer(buffer_size, obs_space, action_space, device="cpu", n_envs=n_envs)
    return ours, ref


def assert_same_as_reference(ours: FrameStackReplayBuffer, ref: DictReplayBuffer, seed: int = 0) -> np.ndarray:
    """
    Every field of ``_get_samples`` equal at every (slot, env) pair ours declares valid.

    SB3 draws the env indices inside ``_get_samples``: draw them from the same seed and pass them to ours.

    :return: the valid mask over the pairs compared
    """
    batch_inds = np.tile(np.arange(ref.buffer_size), 8 * ref.n_envs)
    np.random.seed(seed)
    env_indices = np.random.randint(0, high=ref.n_envs, size=(len(batch_inds),))
    assert len(set(zip(batch_inds, env_indices, strict=True))) == ref.buffer_size * ref.n_envs  # all pairs covered
    np.random.seed(seed)
    expected = ref._get_samples(batch_inds)
    valid = ours.valid_mask(batch_inds, env_indices)
    got = ours._get_samples(batch_inds[valid], env_indices=env_indices[valid])
    mask = th.as_tensor(valid)
    for key in ref.observations:
        assert got.observations[key].dtype == expected.observations[key].dtype
        assert th.equal(got.observations[key], expected.observations[key][mask]), key
        assert th.equal(got.next_observations[key], expected.next_observations[key][mask]), key
    for field in ("actions", "rewards", "dones"):
        assert th.equal(getattr(got, field), getattr(expected, field)[mask]), field
    return valid


def fill(buffers: tuple[Any, ...], stream: Iterator) -> None:
    for obs, next_obs, action, reward, done, infos in stream:
        for buffer in buffers:
            buffer.add(obs, next_obs, action, reward, done, infos)


@pytest.mark.parametrize("n_envs", [1, 2])
@pytest.mark.parametrize("cut_at", [None, 23])
@pytest.mark.parametrize("storage", ["host", "device"])  # "device" forced on the CPU: the GPU-resident code path
def test_same_samples_as_dict_replay_buffer(n_envs: int, cut_at: int | None, storage: str) -> None:
    # 20 slots per env, 75 steps: the circular storage wraps around several times
    ours, ref = make_buffers(20 * n_envs, n_envs, min_episode_length=1, storage=storage)
    assert ours.storage == storage
    stream = fake_stream(75, n_envs, cut_at=cut_at)
    for step, transition in enumerate(stream):
        fill((ours, ref), iter([transition]))
        if step in (0, 5, 19, 20, 47):  # before, at and after the first wrap-around
            valid = assert_same_as_reference(ours, ref, seed=step)
            # Reserve sized for the shortest episodes: every written transition is valid
            assert valid.sum() == len(valid) * ref.size() // ref.buffer_size
    assert ours.full and ours.valid_size() == 20 * n_envs
    assert_same_as_reference(ours, ref)
    assert ours.observations["proprio"].dtype == np.float32


def test_overwritten_frames_are_never_sampled(monkeypatch: pytest.MonkeyPatch) -> None:
    # The default reserve is sized for 250-step episodes: these 1..9-step ones overwrite the oldest frames
    ours, ref = make_buffers(40, 2)
    fill((ours, ref), fake_stream(75, 2))
    valid = assert_same_as_reference(ours, ref)
    assert 0 < valid.sum() < len(valid)
    newest = (ours.pos - 1) % ours.buffer_size
    assert ours.valid_mask(np.array([newest, newest]), np.array([0, 1])).all()
    with pytest.raises(IndexError, match="not stored"):
        ours._get_samples(np.arange(ours.buffer_size), env_indices=np.zeros(ours.buffer_size, dtype=int))

    drawn = []
    get_samples = ours._get_samples

    def spy(batch_inds: np.ndarray, env: Any = None, env_indices: np.ndarray | None = None) -> Any:
        drawn.append(ours.valid_mask(batch_inds, env_indices))
        return get_samples(batch_inds, env, env_indices)

    monkeypatch.setattr(ours, "_get_samples", spy)
    for _ in range(50):
        ours.sample(64)
    assert np.concatenate(drawn).all()


@pytest.mark.parametrize("storage", ["host", "device"])
def test_save_load_and_continue(tmp_path: Any, storage: str) -> None:
    ours, ref = make_buffers(40, 2, min_episode_length=1, storage=storage)
    stream = fake_stream(110, 2)
    fill((ours, ref), (next(stream) for _ in range(11)))  # not full yet: pickles only what is written
    save_to_pkl(tmp_path / "partial", ours)
    assert (tmp_path / "partial.pkl").stat().st_size < 0.5 * ours.nbytes
    loaded = load_from_pkl(tmp_path / "partial")
    assert loaded.nbytes == ours.nbytes
    assert_same_as_reference(loaded, ref)

    fill((loaded, ref), (next(stream) for _ in range(50)))  # continued add after load, through a wrap-around
    save_to_pkl(tmp_path / "full", loaded)
    loaded = load_from_pkl(tmp_path / "full")
    assert_same_as_reference(loaded, ref)
    fill((loaded, ref), stream)
    assert_same_as_reference(loaded, ref)
    assert loaded.sample(32).observations["image"].shape == (32, K * C, HW, HW)
    assert loaded.storage == storage and (loaded._device_arrays is not None) == (storage == "device")
    # No copy of next_obs images, no repeated frames in the pickle of a full buffer (10 kB: spaces, pickle framing)
    assert len(pickle.dumps(loaded)) < replay_buffer_nbytes(loaded) + 10_000


def test_device_storage_draws_valid_transitions_and_auto_keeps_cpu_on_the_host() -> None:
    ours, ref = make_buffers(40, 2, storage="device")  # short episodes: some of the oldest transitions are invalid
    fill((ours, ref), fake_stream(75, 2))
    th.manual_seed(0)
    batch = ours.sample(512)
    host = ours.storage
    ours.storage = "host"  # the same buffer, gathered from its numpy arrays
    for row in range(0, 512, 37):  # every drawn transition is a valid one, equal to the host path's gather
        image = batch.observations["image"][row]
        matches = [
            (b, e)
            for b in range(ours.buffer_size)
            for e in range(2)
            if ours.valid_mask(np.array([b]), np.array([e]))[0]
            and th.equal(ours._get_samples(np.array([b]), env_indices=np.array([e])).observations["image"][0], image)
        ]
        assert len(matches) == 1
    ours.storage = host
    assert all(value.device.type == "cpu" for value in batch.observations.values())
    auto, _ = make_buffers(40, 2)
    assert auto.storage == "host"  # not CUDA: numpy and one copy per batch
    with pytest.raises(ValueError, match="storage must be one of"):
        make_buffers(40, 2, storage="gpu")


def test_layout_mismatch_is_an_error() -> None:
    ours, _ = make_buffers(40, 2)
    with pytest.raises(ValueError, match=r"does not continue the frame stack.*frame_stack=<k>"):
        fill((ours,), fake_stream(5, 2, newest_first=True))
    # The env stacks 3 frames of 3 channels; a buffer told 9 frames of 1 channel must refuse, not mix
    obs_space, action_space = make_spaces()
    wrong_k = FrameStackReplayBuffer(40, obs_space, action_space, n_envs=2, frame_stack=9)
    with pytest.raises(ValueError, match="does not continue the frame stack"):
        fill((wrong_k,), fake_stream(5, 2))
    with pytest.raises(ValueError, match="cannot hold frame_stack=2"):
        FrameStackReplayBuffer(40, obs_space, action_space, frame_stack=2)
    with pytest.raises(ValueError, match="optimize_memory_usage"):
        FrameStackReplayBuffer(40, obs_space, action_space, optimize_memory_usage=True, handle_timeout_termination=False)


def test_memory_layout() -> None:
    obs_space, action_space = make_spaces()
    ours, ref = make_buffers(1000, 1, min_episode_length=100)
    # The estimate leaves out a few bytes of bookkeeping per env
    assert 0 <= ours.nbytes - frame_stack_memory_bytes(1000, obs_space, action_space, min_episode_length=100) < 100
    # Images: (1000 + 3 * 11) frames of 3x8x8 (reserve for 11 episode starts), not 2 x 1000 stacks of 9x8x8
    assert ours.frames["image"].shape == (1000 + K * 11, 1, C, HW, HW)
    assert ours.stack_starts["image"].shape == (1000, 1)
    assert "image" not in ours.observations and "image" not in ours.next_observations
    # Everything else as in DictReplayBuffer
    for name in ("actions", "rewards", "dones", "timeouts"):
        assert getattr(ours, name).shape == getattr(ref, name).shape
        assert getattr(ours, name).dtype == getattr(ref, name).dtype
    assert ours.observations["proprio"].nbytes == ref.observations["proprio"].nbytes
    assert ours.next_observations["proprio"].nbytes == ref.next_observations["proprio"].nbytes


class FakeFrameStackEnv(gym.Env):
    """Tiny Dict env: (9, 16, 16) uint8 frame stack (oldest first, reset stack = copies), proprio (4,), Box action."""

    observation_space = spaces.Dict(
        {"image": spaces.Box(0, 255, (9, 16, 16), np.uint8), "proprio": spaces.Box(-10, 10, (4,), np.float32)}
    )
    action_space = spaces.Box(-1, 1, (2,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict[str, np.ndarray], dict]:
        super().reset(seed=seed)
        self._stack = np.repeat(self._frame(), 3, axis=0)
        self._length = int(self.np_random.integers(3, 30))  # terminates early sometimes; TimeLimit truncates at 12
        self._t = 0
        return self._obs(), {}

    def _frame(self) -> np.ndarray:
        return self.np_random.integers(0, 256, (3, 16, 16), dtype=np.uint8)

    def _obs(self) -> dict[str, np.ndarray]:
        return {"image": self._stack.copy(), "proprio": self.np_random.normal(size=4).astype(np.float32)}

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict]:
        self._stack = np.concatenate([self._stack[3:], self._frame()])
        self._t += 1
        return self._obs(), float(action.sum()), self._t >= self._length, False, {}


class TwinBuffer(FrameStackReplayBuffer):
    """Feeds a DictReplayBuffer with every add, to compare after SB3 itself has filled both."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.twin = DictReplayBuffer(*args[:3], device="cpu", n_envs=self.n_envs)

    def add(self, *args: Any) -> None:
        super().add(*args)
        self.twin.add(*args)


class FlattenDictExtractor(BaseFeaturesExtractor):
    """Flattens and concatenates every key (NatureCNN needs images of 36x36 or more)."""

    def __init__(self, observation_space: spaces.Dict) -> None:
        super().__init__(observation_space, sum(int(np.prod(s.shape)) for s in observation_space.spaces.values()))

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        return th.cat([th.flatten(observations[key], 1) for key in sorted(observations)], dim=1)


def test_sac_learns_with_the_buffer(tmp_path: Any) -> None:
    env = make_vec_env(
        FakeFrameStackEnv, n_envs=2, seed=0, wrapper_class=gym.wrappers.TimeLimit, wrapper_kwargs={"max_episode_steps": 12}
    )
    model = SAC(
        "MultiInputPolicy",
        env,
        buffer_size=120,  # 60 slots per env: wraps around within learn(200)
        learning_starts=40,
        batch_size=16,
        train_freq=4,  # keeps the test quick: it is about the buffer, not the learning
        replay_buffer_class=TwinBuffer,
        replay_buffer_kwargs={"frame_stack": 3},
        policy_kwargs={"net_arch": [32, 32], "features_extractor_class": FlattenDictExtractor},
        seed=0,
        device="cpu",
    )
    model.learn(200)
    buffer = model.replay_buffer
    assert isinstance(buffer, TwinBuffer) and buffer.full
    assert_same_as_reference(buffer, buffer.twin)
    assert buffer.twin.timeouts.any() and (buffer.twin.dones * (1 - buffer.twin.timeouts)).any()  # both episode ends

    model.save_replay_buffer(tmp_path / "buffer")
    model.replay_buffer = None
    model.load_replay_buffer(tmp_path / "buffer")
    model.learn(60, reset_num_timesteps=False)
    model.learn(60)  # resets the env mid-episode without a done: the buffer must start a new stack
    assert_same_as_reference(model.replay_buffer, model.replay_buffer.twin)


def test_the_device_draw_is_uniform_integers_eager_and_compiled() -> None:
    """The device buffer's draw (``uniform_below``) is integer throughout. A float draw scaled by the number of slots
    (what it was) is biased under inductor, whose ``torch.rand`` is float32: with 2**26 + 1 slots, a float32 uniform
    (24 bits) times the slot count lands on multiples of 4 only, and at 1e5 slots some slots got 0.6% more draws."""
    from sb3_mib.engine.buffers import uniform_below

    total = th.tensor(2**26 + 1)
    compiled = th.compile(uniform_below, backend="inductor", fullgraph=True, dynamic=False)
    for draw in (uniform_below, compiled):
        th.manual_seed(0)
        values = draw(total, 4096)
        assert values.dtype == th.int64 and int(values.min()) >= 0 and int(values.max()) < 2**26 + 1
        residues = np.bincount((values % 4).numpy(), minlength=4) / len(values)
        assert np.all(np.abs(residues - 0.25) < 0.04), residues  # every residue, as often as the others
    th.manual_seed(1)
    counts = np.bincount(uniform_below(th.tensor(7), 70_000).numpy(), minlength=7)
    assert counts.sum() == 70_000 and np.all(np.abs(counts / 10_000 - 1) < 0.05), counts  # uniform over 7 slots
