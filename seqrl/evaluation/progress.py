"""Progress of a rollout on stderr: a redrawn bar on a terminal, a plain line every few seconds otherwise."""

from __future__ import annotations

import sys
import time
from typing import Optional

PLAIN_EVERY_S = 10.0  # seconds between plain progress lines when stderr is not a terminal


class Progress:
    """Episodes done out of `total`, with env steps per second."""

    def __init__(self, total: int, desc: str, enabled: bool = True):
        self.total, self.desc, self.enabled = total, desc, enabled
        self.done, self.steps = 0, 0
        self.t0 = self.last = time.perf_counter()
        self.bar: Optional[object] = None
        if enabled and sys.stderr.isatty():
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, desc=desc, unit="ep", leave=False, dynamic_ncols=True)

    def step(self, env_steps: int, episodes_done: int) -> None:
        self.steps += env_steps
        if not self.enabled:
            return
        now = time.perf_counter()
        rate = self.steps / max(now - self.t0, 1e-9)
        if self.bar is not None:
            self.bar.update(episodes_done)
            self.bar.set_postfix_str(f"{rate:.0f} env steps/s", refresh=False)
        elif episodes_done and now - self.last >= PLAIN_EVERY_S:
            self.last = now
            print(f"{self.desc}: {self.done + episodes_done}/{self.total} episodes, {rate:.0f} env steps/s",
                  file=sys.stderr, flush=True)
        self.done += episodes_done

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
