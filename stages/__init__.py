"""tehor stages: one package per stage, shared math in ``stages.core``."""
