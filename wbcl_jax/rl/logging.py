"""Training logs: TensorBoard (tensorboardX), a JSON-lines file, and a tqdm bar on the terminal."""

from __future__ import annotations

import json
import pathlib
import sys
import time


class TrainLogger:
    """Writes every metric of an iteration (reward terms, losses, hazards, curricula, steps/s).

    ``out_dir/tb`` holds the TensorBoard event files, ``out_dir/metrics.jsonl`` one JSON object per
    logged iteration (easy to read back in tests and notebooks).
    """

    def __init__(self, out_dir, total_iterations: int, initial: int = 0, progress: bool = True,
                 tensorboard: bool = True):
        self.out = pathlib.Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.writer = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self.writer = SummaryWriter(str(self.out / "tb"))
        self.jsonl = open(self.out / "metrics.jsonl", "a")
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=total_iterations, initial=initial, unit="it", dynamic_ncols=True,
                            file=sys.stderr, desc="train")
        self._t_last = time.time()

    def text(self, tag: str, text: str):
        if self.writer is not None:
            self.writer.add_text(tag, text, 0)

    def log(self, iteration: int, env_steps: int, metrics: dict[str, float]):
        for k, v in metrics.items():
            if self.writer is not None:
                self.writer.add_scalar(k, v, env_steps)
        rec = {"iteration": iteration, "env_steps": env_steps, **metrics}
        self.jsonl.write(json.dumps(rec) + "\n")
        self.jsonl.flush()
        if self.bar is not None:
            self.bar.set_postfix({
                "rew": f"{metrics.get('env/reward', float('nan')):.3f}",
                "vel_err": f"{metrics.get('env/lin_vel_error', float('nan')):.2f}",
                "sps": f"{metrics.get('perf/env_steps_per_s', 0):.0f}",
                "cmd": f"{metrics.get('curriculum/cmd_progress', 0):.2f}",
            }, refresh=False)

    def advance(self, n: int = 1):
        if self.bar is not None:
            self.bar.update(n)

    def message(self, msg: str):
        if self.bar is not None:
            self.bar.write(msg)
        else:
            print(msg, file=sys.stderr, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()
        if self.writer is not None:
            self.writer.flush()
            self.writer.close()
        self.jsonl.close()
