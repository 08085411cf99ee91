"""The fake cell: simulated SmartControllers driving simulated Cobra s600 arms.

It speaks the controller side of protocol/PROTOCOL.md over TCP, so that the gateway
connects to it exactly as to hardware, and runs on the event loop's clock: real time on a
normal loop, the virtual clock on sim_controller/virtual.py's. It imports the protocol
package only.
"""

from sim_controller.arm import ArmSpec, SimArm
from sim_controller.cell import SimCell
from sim_controller.controllers import AnyController, Implementation, SimController
from sim_controller.kinematics import ArmGeometry
from sim_controller.python.program import ControllerProgram
from sim_controller.spec import ProgramSpec, SimControllerSpec

__all__ = [
    "AnyController",
    "ArmGeometry",
    "ArmSpec",
    "ControllerProgram",
    "Implementation",
    "ProgramSpec",
    "SimArm",
    "SimCell",
    "SimController",
    "SimControllerSpec",
]
