"""User-facing errors: a clear message and a non-zero exit, never a traceback."""


class ArmloopError(Exception):
    """An error caused by the user's input (file, flag or request).

    The CLI prints ``armloop: <label>: <message>`` and exits with ``exit_code``.
    """

    exit_code = 2
    label = "error"


class ModelError(ArmloopError):
    """An arm description that is malformed or inconsistent.

    The message names the file, the key and what is wrong.
    """

    def __init__(self, source: str, key: str, problem: str) -> None:
        self.source, self.key, self.problem = source, key, problem
        super().__init__(f"{source}: {key}: {problem}")


class PlanningError(ArmloopError):
    """A move that cannot be planned: outside limits, unreachable, impossible."""
