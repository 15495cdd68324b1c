"""The thesis' experiments as reproducible scenarios: each records sessions through the real services and
computes its report (metrics, plots, acceptance beside the thesis' figures) from the recordings alone."""

from services.experiments.registry import EXPERIMENTS, experiment_for_session, get
from services.experiments.spec import Check, Experiment, ExperimentError, Options, Session, Summary

__all__ = ["EXPERIMENTS", "Check", "Experiment", "ExperimentError", "Options", "Session", "Summary",
           "experiment_for_session", "get"]
