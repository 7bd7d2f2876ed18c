"""Errors a user sees: one line naming the file and the problem."""


class PipelineError(Exception):
    """A problem with the user's input or configuration; printed as one line."""


class PlateError(PipelineError):
    """A plate that cannot be read or reduced.

    ``str(err)`` is ``"<file>: <problem>"``.
    """

    def __init__(self, source, problem):
        self.source = str(source)
        self.problem = str(problem)
        super().__init__(f"{self.source}: {self.problem}")


class ConfigError(PipelineError):
    """An invalid camera, series or design config."""

    def __init__(self, source, problem):
        self.source = str(source)
        self.problem = str(problem)
        super().__init__(f"{self.source}: {self.problem}")
