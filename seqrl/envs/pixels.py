"""Pixel envs: Atari games and CarRacing with their standard preprocessing, and a tiny image env for tests.

Each is a registered env id whose kwargs name the preprocessing, so the dataset metadata and the model's
config.json (env id + env kwargs) are all `seqrl eval` needs to rebuild the same wrappers:
- seqrl/Pong-v0, seqrl/Breakout-v0, ... (`make_atari`): ale-py's env at frame skip 1, then gymnasium's
  AtariPreprocessing (no-op starts, frame skip 4 with max-pooling, grayscale, 84x84) and
  FrameStackObservation (4 frames): the DQN / DT-paper preprocessing.
- seqrl/CarRacing-v0 (`make_car_racing`): CarRacing-v3 from state pixels, grayscale, resized to 84x84,
  4 frames stacked, as the offline-RL driving study trains on.
- seqrl/PixelDot-v0 (`PixelDotEnv`): a dot on a 36x36 frame steered toward the centre, fast enough for tests.
"""

from __future__ import annotations

from typing import Any, Optional

import gymnasium as gym
import numpy as np

from seqrl.errors import SeqrlError

ATARI_GAMES = {"Pong": "pong", "Breakout": "breakout", "Qbert": "qbert", "Seaquest": "seaquest"}  # id -> ROM
ATARI_MAX_FRAMES = 108_000  # emulator frames per episode (30 minutes at 60 Hz), ALE's v5 limit
CAR_RACING_STEPS = 1000  # CarRacing-v3's time limit


def frame_stack_of(env: gym.Env) -> int:
    """Frames the env stacks in its observations (gymnasium's FrameStackObservation; 1: none)."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.wrappers.FrameStackObservation):
            return int(env.stack_size)
        env = env.env
    return 1


def check_preprocessing(least: int = 1, **counts: Any) -> None:
    """One-line error for a preprocessing kwarg (from --env-kwargs) that is not an integer >= `least`."""
    for name, value in counts.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise SeqrlError(f"--env-kwargs {name} must be an integer >= {least}; got {value!r}")


def make_atari(game: str, frame_stack: int = 4, screen_size: int = 84, frame_skip: int = 4, noop_max: int = 30,
               repeat_action_probability: float = 0.25, render_mode: Optional[str] = None) -> gym.Env:
    """An Atari game from pixels, preprocessed as DQN and the DT paper do. Actions: the game's minimal set."""
    check_preprocessing(frame_stack=frame_stack, screen_size=screen_size, frame_skip=frame_skip)
    check_preprocessing(0, noop_max=noop_max)
    if not 0 <= repeat_action_probability <= 1:  # NaN fails this too
        raise SeqrlError(f"--env-kwargs repeat_action_probability must be in [0, 1]; got {repeat_action_probability}")
    try:
        from ale_py.env import AtariEnv
    except ImportError:
        raise SeqrlError("Atari envs need ale-py (pip install ale-py; its ROMs ship with it)") from None
    if game not in ATARI_GAMES:
        raise SeqrlError(f"unknown Atari game {game!r}; seqrl registers {', '.join(ATARI_GAMES)}")
    env = AtariEnv(game=ATARI_GAMES[game], obs_type="rgb", frameskip=1, render_mode=render_mode,
                   repeat_action_probability=repeat_action_probability, max_num_frames_per_episode=ATARI_MAX_FRAMES)
    env = gym.wrappers.AtariPreprocessing(env, noop_max=noop_max, frame_skip=frame_skip, screen_size=screen_size,
                                          terminal_on_life_loss=False, grayscale_obs=True, scale_obs=False)
    return gym.wrappers.FrameStackObservation(env, frame_stack) if frame_stack > 1 else env


def make_car_racing(frame_stack: int = 4, screen_size: int = 84, grayscale: bool = True,
                    render_mode: Optional[str] = None, **car_kwargs: Any) -> gym.Env:
    """CarRacing-v3 (continuous steering, gas, brake) from state pixels, grayscale, resized and stacked."""
    check_preprocessing(frame_stack=frame_stack, screen_size=screen_size)
    try:
        from gymnasium.envs.box2d.car_racing import CarRacing
    except ImportError:
        raise SeqrlError("CarRacing needs box2d (pip install 'gymnasium[box2d]')") from None
    env: gym.Env = CarRacing(render_mode=render_mode, **car_kwargs)
    if grayscale:
        env = gym.wrappers.GrayscaleObservation(env, keep_dim=False)
    env = gym.wrappers.ResizeObservation(env, (screen_size, screen_size))
    return gym.wrappers.FrameStackObservation(env, frame_stack) if frame_stack > 1 else env


PIXEL_DOT_SIZE = 36  # frame side: the smallest the Nature CNN takes
PIXEL_DOT_RADIUS = 2  # half the dot's side, in pixels
PIXEL_DOT_SPEED = 0.1  # largest move per step, as a fraction of the frame


class PixelDotEnv(gym.Env):
    """A bright square on a dark 36x36 frame, moved left/right by the action; reward 1 - 2 |x - 0.5| per step.

    Discrete actions (left, stay, right) or a continuous one in [-1, 1]. The dot starts at a random x; the
    best return is near the episode length. `position` is the dot's x in [0, 1] (the scripted expert's input).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, continuous: bool = False, render_mode: Optional[str] = None):
        self.continuous = continuous
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(0, 255, (PIXEL_DOT_SIZE, PIXEL_DOT_SIZE), np.uint8)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32) if continuous else gym.spaces.Discrete(3)
        self.position = 0.5

    def _frame(self) -> np.ndarray:
        frame = np.zeros((PIXEL_DOT_SIZE, PIXEL_DOT_SIZE), np.uint8)
        x = int(round(self.position * (PIXEL_DOT_SIZE - 1)))
        mid = PIXEL_DOT_SIZE // 2
        r = PIXEL_DOT_RADIUS
        frame[mid - r:mid + r + 1, max(0, x - r):x + r + 1] = 255
        return frame

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.position = float(self.np_random.uniform(0.0, 1.0))
        return self._frame(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        move = float(np.clip(np.asarray(action, np.float64).reshape(-1)[0], -1, 1)) if self.continuous \
            else float(int(action) - 1)
        self.position = float(np.clip(self.position + PIXEL_DOT_SPEED * move, 0.0, 1.0))
        return self._frame(), 1.0 - 2.0 * abs(self.position - 0.5), False, False, {}

    def render(self) -> np.ndarray:
        return np.repeat(self._frame()[..., None], 3, axis=2)


def make_pixel_dot(frame_stack: int = 2, continuous: bool = False, render_mode: Optional[str] = None) -> gym.Env:
    check_preprocessing(frame_stack=frame_stack)
    env: gym.Env = PixelDotEnv(continuous, render_mode)
    return gym.wrappers.FrameStackObservation(env, frame_stack) if frame_stack > 1 else env


def register() -> None:
    """The pixel envs, under the `seqrl/` namespace."""
    for game in ATARI_GAMES:
        gym.register(f"seqrl/{game}-v0", entry_point="seqrl.envs.pixels:make_atari", kwargs={"game": game})
    gym.register("seqrl/CarRacing-v0", entry_point="seqrl.envs.pixels:make_car_racing",
                 max_episode_steps=CAR_RACING_STEPS)
    gym.register("seqrl/PixelDot-v0", entry_point="seqrl.envs.pixels:make_pixel_dot", max_episode_steps=50)
