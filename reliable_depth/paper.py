"""The paper's constants, written once (no imports, so any module, settings included, can take them)."""

PAPER_TAU = 0.18
"""The paper's photometric error threshold: the mask keeps the pixels with error < 0.18."""
