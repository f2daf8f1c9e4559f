"""Fits that went wrong, flagged: a reconstruction's fit-loss summary against what training reached.

A code fitted to a held-out shape's SDF samples minimizes the same loss that training minimized over the
training shapes (clamped L1 plus code regularization), so a fit that ends far above training's final loss
has not found the shape: a bad start, a learning rate too high for the code, a network that cannot
represent it. Fits to images minimize another loss, so for them (and where an experiment has no training
log, as imported ones may not) only a fit that diverged or never came down is flagged, over the whole fit
or within one level of a view fit's coarse-to-fine schedule (each level starts at its best learning rate
and should end below where it started).

Thresholds (recorded with every flag, shown in the report):
- :data:`TRAINING_LOSS_RATIO`: the final loss above this many times training's final loss;
- :data:`DIVERGENCE_RATIO`: the final loss above this many times the first (the fit moved away from the
  shape; each iteration's loss is of a random batch, so a fit that barely moves can end a little above
  its start), or a final loss that is not finite;
- :data:`LEVEL_RISE_RATIO`: a view fit's level of at least :data:`LEVEL_JUDGED_ITERATIONS` iterations (shorter
  ones average too few draws of pixels) whose mean loss over its last iterations is above this many
  times the mean over its first (:func:`~sdfrender.experiment.view_fitting.loss_summary`). Measured: 0.13-1.34
  in every level of 32 fits of 8 airplanes (8 views with three recipes, and 1 view); 5.0 at the last level of the
  shipped default's box fitted from its views, whose mesh grew to 11.6x the learned code's Chamfer
  (bench/HISTORY.md, 2026-12-25).
"""

from __future__ import annotations

import math
from pathlib import Path

TRAINING_LOSS_RATIO = 3.0
DIVERGENCE_RATIO = 1.25
LEVEL_RISE_RATIO = 2.0
LEVEL_JUDGED_ITERATIONS = 20
SAMPLE_INPUTS = ("sdf", "points")  # inputs fitted with training's own loss


def training_loss(experiment: Path) -> float | None:
    """The loss of the last epoch in the experiment's training log (None where it has none)."""
    from sdfrender_model.checkpoint import training_losses

    losses = training_losses(experiment)
    return losses[-1][1] if losses and math.isfinite(losses[-1][1]) else None


def fit_flag(summary: dict | None, kind: str, trained_loss: float | None) -> str | None:
    """Why a fit (its :func:`~sdfrender.experiment.view_fitting.loss_summary`) looks wrong, in one line, or None."""
    if not summary:
        return None
    first, final = summary["first"], summary["final"]
    if not math.isfinite(final):
        return f"final loss {final} is not finite"
    if final > DIVERGENCE_RATIO * first:
        return f"diverged: final loss {final:.4g} is {final / first:.2f}x the first, {first:.4g} (flagged above {DIVERGENCE_RATIO:g}x)"
    for level in summary.get("levels", []):
        if level["iterations"] >= LEVEL_JUDGED_ITERATIONS and level["final"] > LEVEL_RISE_RATIO * level["first"]:
            return (f"diverged at {level['resolution']}^2: the level's loss rose from {level['first']:.4g} to "
                    f"{level['final']:.4g}, {level['final'] / level['first']:.2f}x (means of its first and last "
                    f"iterations; flagged above {LEVEL_RISE_RATIO:g}x)")
    if kind in SAMPLE_INPUTS and trained_loss and final > TRAINING_LOSS_RATIO * trained_loss:
        return (f"final loss {final:.4g} is {final / trained_loss:.1f}x training's final loss {trained_loss:.4g} "
                f"(flagged above {TRAINING_LOSS_RATIO:g}x)")
    return None
