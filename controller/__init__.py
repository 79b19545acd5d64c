"""Controllers: one-method plug-ins (`step(observation) -> command`) chosen by name."""
from controller.base import Command, Controller, ControllerError, Observation, available, create

__all__ = ["Command", "Controller", "ControllerError", "Observation", "available", "create"]
