"""Training on a time budget (the GPU recipe): batches made ahead by worker processes, the
same batches the loop would make, and the schedule's length fitted to the time left."""

from __future__ import annotations

import torch
import torch.utils.data

from .data import batch

# the iterations timed before a time-limited run fixes its schedule's length
CALIBRATION_STEPS = 20
# the share of the time left that the fitted schedule plans to use: checkpoints and their
# validation are not in the timed iterations
TIME_SAFETY = 0.85


class StepBatches(torch.utils.data.Dataset):
    """The batches of steps ``start .. end-1`` in order, for a ``DataLoader`` with workers:
    each is ``batch(data, step, batch_size)``, so a loader changes when, not what."""

    def __init__(self, data, start: int, end: int, batch_size: int):
        self.data, self.start, self.end, self.batch_size = data, start, end, batch_size

    def __len__(self) -> int:
        return max(0, self.end - self.start)

    def __getitem__(self, i: int) -> list[torch.Tensor]:
        return batch(self.data, self.start + i, self.batch_size)


def batches(trainer):
    """The batches from ``trainer.step_idx`` on: made ahead by ``loader_workers`` processes,
    or ``None`` each (the trainer makes its own)."""
    cfg = trainer.cfg
    if cfg.loader_workers <= 0:
        while True:
            yield None
    loader = torch.utils.data.DataLoader(
        StepBatches(trainer.data, trainer.step_idx, cfg.iterations, cfg.batch_size), batch_size=None,
        shuffle=False, num_workers=cfg.loader_workers, pin_memory=trainer.device.type == "cuda",
        prefetch_factor=4)
    yield from loader


def fit_iterations(cfg, seconds_per_step: float, steps_done: int, seconds_left: float) -> int:
    """The schedule's length that fits ``seconds_left`` of a time-limited run at the timed
    speed (``TIME_SAFETY`` of it), never more than the recipe's ``iterations``."""
    more = int(TIME_SAFETY * max(0.0, seconds_left) / max(seconds_per_step, 1e-6))
    return max(steps_done + 1, min(cfg.iterations, steps_done + more))
