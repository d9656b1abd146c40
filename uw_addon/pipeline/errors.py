"""The pipeline's error: a failure the user can act on, its message naming the file or option."""


class PipelineError(Exception):
    pass
