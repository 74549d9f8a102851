"""Domain errors of the study."""


class StudyError(ValueError):
    """A study input or intermediate result is unusable (the message says which and why)."""
