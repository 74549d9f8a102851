"""Error classes of the offline evaluation: datasets, baselines, the prediction experiment.

Every class derives from :class:`ValueError`: a file, a recording or an argument is not
what the code expects. Messages state what was expected and what was found.
"""


class DatasetError(ValueError):
    """A dataset file or folder is missing, malformed or inconsistent."""


class BaselineError(ValueError):
    """A baseline predictor's argument (prefix, earlier trials, horizon) is malformed."""


class EvaluationError(ValueError):
    """An argument of the prediction experiment (dataset, fractions, configuration) is bad."""
