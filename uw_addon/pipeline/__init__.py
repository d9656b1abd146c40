"""The whole chain: ``stages`` (the one ordered stage list and the run's options), ``run`` (the
stage loop that the CLI and the panel share), ``resume`` (each stage's record), ``config`` (the
TOML file), ``report`` (report.html) and ``errors``.

Nothing is imported here, so that a module of another package can take ``pipeline.errors``
without loading the stages.
"""
