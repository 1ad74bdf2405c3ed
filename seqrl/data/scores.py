"""Reference returns for normalized scores: D4RL's random and expert returns per MuJoCo task, and the random
and human scores of the Atari games (so an Atari score normalizes to the human-normalized score)."""

from __future__ import annotations

from typing import Optional

# D4RL's REF_MIN_SCORE / REF_MAX_SCORE (d4rl/infos.py), keyed by the gymnasium env name without version.
D4RL_REFERENCE_RETURNS: dict[str, tuple[float, float]] = {
    "Hopper": (-20.272305, 3234.3),
    "HalfCheetah": (-280.178953, 12135.0),
    "Walker2d": (1.629008, 4592.3),
    "Ant": (-325.6, 3879.7),
}

# random and human scores (Mnih et al., 2015; the DT paper's normalization), keyed by game
ATARI_REFERENCE_RETURNS: dict[str, tuple[float, float]] = {
    "Breakout": (1.7, 30.5),
    "Pong": (-20.7, 14.6),
    "Qbert": (163.9, 13455.0),
    "Seaquest": (68.4, 42054.7),
}


def reference_returns(env_id: Optional[str]) -> tuple[Optional[float], Optional[float]]:
    """(random, expert) reference returns for an env id such as 'Hopper-v5', or (None, None)."""
    if not env_id:
        return None, None
    name = env_id.split("/")[-1].split("-v")[0]
    return D4RL_REFERENCE_RETURNS.get(name) or ATARI_REFERENCE_RETURNS.get(name, (None, None))


def normalized_score(ret: float, ref_min: Optional[float], ref_max: Optional[float]) -> Optional[float]:
    """100 * (ret - ref_min) / (ref_max - ref_min), or None where no references are known."""
    if ref_min is None or ref_max is None:
        return None
    return 100.0 * (ret - ref_min) / (ref_max - ref_min)
