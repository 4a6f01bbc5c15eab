"""What the benchmark scripts share: one training iteration as nerfstudio's Trainer.train runs it."""

from __future__ import annotations

from nerfstudio.engine.callbacks import TrainingCallbackLocation


def run_iteration(trainer, step: int) -> None:
    """Callbacks before, `train_iteration`, callbacks after (densification and the SH schedule run in these)."""
    for cb in trainer.callbacks:
        cb.run_callback_at_location(step, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
    trainer.train_iteration(step)
    for cb in trainer.callbacks:
        cb.run_callback_at_location(step, location=TrainingCallbackLocation.AFTER_TRAIN_ITERATION)
