"""A simulated controller of either implementation, by the spec's choice."""

from __future__ import annotations

from sim_controller.server import PythonController
from sim_controller.spec import Implementation, SimControllerSpec
from sim_controller.vplus.controller import VplusController

AnyController = PythonController | VplusController


def SimController(spec: SimControllerSpec) -> AnyController:
    """The V+ programs interpreted (the default), or the Python reference model."""
    if Implementation(spec.implementation) is Implementation.PYTHON:
        return PythonController(spec)
    return VplusController(spec)


__all__ = ["AnyController", "Implementation", "SimController", "SimControllerSpec"]
