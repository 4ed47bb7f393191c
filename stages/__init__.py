"""Pipeline stages: one module per stage, each exporting ``Params`` and ``run(ctx)``."""
