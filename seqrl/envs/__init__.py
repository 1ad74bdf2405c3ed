"""Environment construction and JSON descriptions of gymnasium spaces."""

from __future__ import annotations

from typing import Any, Optional

import gymnasium as gym
import numpy as np

from seqrl.errors import SeqrlError


def make_env(env_id: str, env_kwargs: Optional[dict[str, Any]] = None, max_episode_steps: Optional[int] = None,
             render_mode: Optional[str] = None) -> gym.Env:
    """gymnasium.make with a one-line error for unknown ids or bad kwargs."""
    kwargs = dict(env_kwargs or {})
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    if env_id.split("-")[0].split("_")[0] in ROBOTICS_PREFIXES:
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    try:
        return gym.make(env_id, **kwargs)
    except gym.error.Error as e:
        raise SeqrlError(f"cannot make env {env_id!r}: {e}") from None
    except TypeError as e:
        raise SeqrlError(f"bad --env-kwargs for {env_id!r}: {e}") from None


ROBOTICS_PREFIXES = {"PointMaze", "AntMaze", "FetchReach", "FetchPush", "FetchSlide", "FetchPickAndPlace"}


def is_goal_env(env: gym.Env) -> bool:
    """Dict observations in gymnasium-robotics' layout: observation, achieved_goal, desired_goal."""
    space = env.observation_space
    return isinstance(space, gym.spaces.Dict) and {"observation", "achieved_goal", "desired_goal"} <= set(space.spaces)


def observation_space(env: gym.Env) -> gym.Space:
    """The space of the vector a policy sees (the 'observation' part of a goal env)."""
    return env.observation_space["observation"] if is_goal_env(env) else env.observation_space


def split_observation(obs: Any, space: Optional[gym.Space] = None
                      ) -> tuple[np.ndarray, Optional[np.ndarray], Optional[np.ndarray]]:
    """(observation, achieved_goal, desired_goal): a goal env's dict split (goals None otherwise), a Discrete
    observation one-hot encoded over `space.n`, an image kept uint8, a vector as float32."""
    if isinstance(obs, dict):
        return (np.asarray(obs["observation"], np.float32), np.asarray(obs["achieved_goal"], np.float32),
                np.asarray(obs["desired_goal"], np.float32))
    if isinstance(space, gym.spaces.Discrete):
        return one_hot(int(obs), int(space.n)), None, None
    obs = np.asarray(obs)
    return (obs if obs.dtype == np.uint8 and obs.ndim > 1 else obs.astype(np.float32)), None, None


def one_hot(index: int, n: int) -> np.ndarray:
    """[n] float32 with a 1 at `index`."""
    v = np.zeros(n, np.float32)
    v[index] = 1.0
    return v


def space_to_json(space: gym.Space) -> dict[str, Any]:
    """A Box or Discrete space as a JSON-ready dict."""
    if isinstance(space, gym.spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n)}
    if isinstance(space, gym.spaces.Box):
        return {"type": "Box", "shape": list(space.shape), "low": np.asarray(space.low, np.float64).ravel().tolist(),
                "high": np.asarray(space.high, np.float64).ravel().tolist()}
    raise SeqrlError(f"unsupported space {space!r}: seqrl handles Box and Discrete spaces")


def env_max_steps(env: gym.Env) -> Optional[int]:
    """The env's time limit, if it has one."""
    return env.spec.max_episode_steps if env.spec is not None else None


def _register() -> None:
    """seqrl's own envs, under the `seqrl/` namespace."""
    if "seqrl/Gamble-v0" in gym.registry:
        return
    gym.register("seqrl/Gamble-v0", entry_point="seqrl.envs.tabular:GambleEnv", max_episode_steps=1)
    gym.register("seqrl/Gridworld-v0", entry_point="seqrl.envs.tabular:GridworldEnv", max_episode_steps=100)
    gym.register("seqrl/Stochastic-v0", entry_point="seqrl.envs.stochastic:make_stochastic")
    from seqrl.envs.pixels import register

    register()


_register()
