"""Rollouts for evaluation: loading a saved model to act with, its episodes under each condition, a random policy.

:func:`evaluate_conditions` is the one loop over conditions: the grid's zero-shot evaluation
(:func:`sb3_mib.experiments.grid.zero_shot_returns`), ``python -m sb3_mib.evaluate`` and
:class:`~sb3_mib.experiments.callbacks.RobustnessEvalCallback` all run their episodes through it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

from sb3_mib.experiments.conditions import Condition

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.vec_env import VecEnv

Episodes = tuple[list[float], list[int]]
"""Episode returns and lengths (in agent steps)."""


def load_for_evaluation(algo_class: type[BaseAlgorithm], path: Any, device: str = "auto") -> BaseAlgorithm:
    """Load a saved model to act with, as ``rl_zoo3.enjoy`` does: no memory for a replay buffer that is never
    filled (an off-policy model gets a 1-transition one), and schedules pickled by another Python need not load.

    :param algo_class: the algorithm class that saved it.
    :param path: the ``.zip`` file (a path or a file object).
    :param device: torch device.
    """
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

    kwargs: dict[str, Any] = {"buffer_size": 1} if issubclass(algo_class, OffPolicyAlgorithm) else {}
    custom_objects = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0}
    return algo_class.load(path, device=device, custom_objects=custom_objects, **kwargs)


def run_episodes(
    model: Any, env: VecEnv, n_episodes: int, deterministic: bool = True, on_episode: Callable[[], None] | None = None
) -> Episodes:
    """Run ``n_episodes`` episodes of ``model`` on ``env`` with SB3's ``evaluate_policy``.

    :param model: a loaded SB3 model.
    :param env: the env, which keeps its episode sequence from one call to the next.
    :param n_episodes: number of episodes.
    :param deterministic: use the policy's deterministic action.
    :param on_episode: called after each finished episode (progress bar).
    :return: episode returns and lengths (in agent steps).
    """
    from stable_baselines3.common.evaluation import evaluate_policy

    def callback(locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        if on_episode is not None and locals_["done"] and "episode" in locals_["info"]:
            on_episode()

    returns, lengths = evaluate_policy(
        model, env, n_eval_episodes=n_episodes, deterministic=deterministic, return_episode_rewards=True, callback=callback
    )
    return list(map(float, returns)), list(map(int, lengths))  # type: ignore[arg-type]


def evaluate_model(
    model: Any,
    env_id: str,
    env_kwargs: dict[str, Any],
    n_episodes: int,
    seed: int,
    deterministic: bool = True,
    on_episode: Callable[[], None] | None = None,
) -> Episodes:
    """Run ``n_episodes`` episodes of ``model`` on a fresh ``gym.make(env_id, **env_kwargs)`` seeded with ``seed``.

    :param model: a loaded SB3 model.
    :param env_id: the env id.
    :param env_kwargs: options of the env (training options plus the condition's).
    :param n_episodes: number of episodes.
    :param seed: seed of the eval env (the same for every model: the same episodes).
    :param deterministic: use the policy's deterministic action.
    :param on_episode: called after each finished episode (progress bar).
    :return: episode returns and lengths (in agent steps).
    :raises ValueError: when the env's observations are not the model's (other env options).
    """
    from stable_baselines3.common.env_util import make_vec_env

    env = make_vec_env(env_id, n_envs=1, seed=seed, env_kwargs=env_kwargs)
    try:
        if env.observation_space != model.observation_space:
            raise ValueError(
                f"the model expects observations {model.observation_space} but {env_id} with {env_kwargs} gives "
                f"{env.observation_space}; pass the training options with --env-kwargs (e.g. image_size:48)"
            )
        return run_episodes(model, env, n_episodes, deterministic, on_episode)
    finally:
        env.close()


def evaluate_conditions(
    model: Any,
    conditions: Sequence[Condition],
    n_episodes: int,
    env_id: str = "",
    env_kwargs: dict[str, Any] | None = None,
    seed: int = 0,
    envs: Mapping[str, VecEnv] | None = None,
    deterministic: bool = True,
    on_episode: Callable[[Condition], None] | None = None,
) -> dict[str, Episodes]:
    """``n_episodes`` episodes of ``model`` under each condition, in order.

    Each condition runs on a fresh env (``env_id`` with ``env_kwargs`` and the condition's options, seeded with
    ``seed``: every model meets the same episodes), or on ``envs[condition.name]``, an env kept open between calls.

    :param model: a loaded SB3 model.
    :param conditions: the conditions (:func:`sb3_mib.experiments.conditions.make_conditions`).
    :param n_episodes: episodes per condition.
    :param env_id: the env id of the fresh envs.
    :param env_kwargs: the model's env options, under the condition's.
    :param seed: seed of each fresh env.
    :param envs: condition name -> an open env to use instead of a fresh one.
    :param deterministic: use the policy's deterministic action.
    :param on_episode: called with the condition after each finished episode (progress bar).
    :return: condition name -> episode returns and lengths.
    """
    episodes = {}
    for condition in conditions:
        tick = None if on_episode is None else (lambda condition=condition: on_episode(condition))
        if envs is not None:
            episodes[condition.name] = run_episodes(model, envs[condition.name], n_episodes, deterministic, tick)
        else:
            options = {**(env_kwargs or {}), **condition.env_kwargs}
            episodes[condition.name] = evaluate_model(model, env_id, options, n_episodes, seed, deterministic, tick)
    return episodes


def random_policy_returns(task: str, env_kwargs: dict[str, Any], episodes: int = 10, seed: int = 0) -> list[float]:
    """Returns of uniformly random actions on ``task``: the floor a trained run must clear.

    :param task: env id
    :param env_kwargs: options of ``gymnasium.make``
    :param episodes: episodes to run
    :param seed: seed of the env and of the action sampling
    """
    import gymnasium as gym

    env = gym.make(task, **env_kwargs)  # a plain env: the sb3_mib/ ids are registered by importing sb3_mib
    env.action_space.seed(seed)
    returns = []
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return returns
