"""Batched integrators, one method per file, registered in one table."""

from parscale.server.integrators.auto import AutoIntegrator
from parscale.server.integrators.base import BatchIntegrator, StepReport
from parscale.server.integrators.cvode import CvodeIntegrator
from parscale.server.integrators.exact import ExactIntegrator
from parscale.server.integrators.lumped import LumpedIntegrator
from parscale.server.integrators.ros2 import Ros2Integrator
from parscale.server.integrators.rosenbrock import RosenbrockIntegrator

#: Integrator name -> class; the scene's ``solver.integrator`` picks from here.
INTEGRATORS: dict[str, type[BatchIntegrator]] = {
    "auto": AutoIntegrator,
    "exact": ExactIntegrator,
    "cvode": CvodeIntegrator,
    "lumped": LumpedIntegrator,
    "rosenbrock": RosenbrockIntegrator,
    "ros2": Ros2Integrator,
}

__all__ = ["INTEGRATORS", "AutoIntegrator", "BatchIntegrator", "CvodeIntegrator",
           "ExactIntegrator", "LumpedIntegrator", "Ros2Integrator", "RosenbrockIntegrator",
           "StepReport"]
