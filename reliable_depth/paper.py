"""The paper's constants, written once (no imports, so any module, settings included, can take them)."""

PAPER_TAU = 0.18
"""The paper's photometric error threshold: the mask keeps the pixels with error < 0.18."""

MAX_DEPTH = 80.0
"""KITTI's depth cap in metres: the aligned prior is clipped here, and the depth metrics leave out ground truth
beyond it."""

VALIDATION_TAUS = (0.14, 0.16, 0.18, 0.20, 0.22, 1.0)
"""The paper's grid of thresholds and global supervision (tau 1): the mask validation table's and a sweep's taus."""
