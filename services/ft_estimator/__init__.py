"""The force/torque estimator: external joint torques, and the wrench the environment applies at the TCP.

``FtEstimator`` (in ``core``) is the pure, deterministic step function; ``node`` binds it to the bus.
"""

from services.ft_estimator.core import SOURCE, FtEstimator, FtStepResult, Rejected

__all__ = ["SOURCE", "FtEstimator", "FtStepResult", "Rejected"]
