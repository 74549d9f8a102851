"""Domain error classes of the model-based side (arm model, OCP, IOC, person models).

Every class here derives from :class:`ValueError`: the input (a file, a message, an argument) is
not what the code expects. Messages state what was expected and what was found.
"""


class ArmModelError(ValueError):
    """Arm-model parameters or an observed arm posture are invalid."""


class OcpInputError(ValueError):
    """An argument of the reaching optimal control problem is malformed or out of range."""


class OcpSolveError(RuntimeError):
    """The NLP solver did not solve a reaching OCP; the message gives its return status.

    Unlike the other classes here this is not a ValueError: a failed solve is a numerical
    outcome (iteration limit, infeasibility of a well-formed problem), not malformed input.
    """

    def __init__(self, message: str, status: str = '', iterations: int = -1) -> None:
        """Keep the solver's return status and iteration count next to the message."""
        super().__init__(message)
        self.status = status
        self.iterations = iterations


class IocError(RuntimeError):
    """Inverse optimal control cannot run on the given observation or settings."""


class PersonModelError(ValueError):
    """A GPR person model, its training data or its ``person_model/1`` JSON is invalid."""


class GprFitError(RuntimeError):
    """A GPR fit failed numerically (e.g. a kernel matrix not positive definite).

    Not a ValueError: well-formed data can still give an ill-conditioned fit; the message
    says which bound or data to change.
    """


class ConvergedError(ValueError):
    """A converged movement (``converged/1``) is malformed or inconsistent."""


class ConvergedUnknownKeysError(ConvergedError):
    """A ``converged/1`` object has keys its version does not define (new key: new version)."""


class IocJobError(ValueError):
    """An IOC job (a converged movement to learn from) or its stored file is malformed."""


class IocWorkerError(RuntimeError):
    """The IOC worker cannot start or accept jobs (closed, bad population, bad folder)."""
