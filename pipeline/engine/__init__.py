"""The generic engine: the declarative stage graph, the stage contract, the runner with its
content-keyed cache and commit journal, and batch runs. It names no artifact or stage of this
pipeline: those come from ``configs/pipeline.yaml`` and the stages' results."""
