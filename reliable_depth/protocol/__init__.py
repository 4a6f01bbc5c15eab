"""The protocol (prior -> alignment -> RGB-only model -> mask -> validation -> supervised model -> evaluation) as a
graph of content-addressed stages: `config` (the settings tree), `graph` (stage records, keys, content hashes, the
folder lock), `training` (TrainConfig -> nerfstudio TrainerConfig, train, evaluate), `stages` (one function per
stage) and `run` (run_protocol, run_pipeline). docs/pipeline.md describes the graph."""
