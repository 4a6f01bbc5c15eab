"""Compatibility: the protocol now lives in the package reliable_depth.protocol (config, graph, training, stages,
run); this module re-exports its public names for code that imported them from here."""

from reliable_depth.protocol.config import *  # noqa: F403
from reliable_depth.protocol.run import Layout, RunResult, run_pipeline, run_protocol  # noqa: F401
from reliable_depth.protocol.training import evaluate, train, trainer_config  # noqa: F401
