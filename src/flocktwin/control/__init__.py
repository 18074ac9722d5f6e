"""Layer 4, supervisory control: controller contract, baselines and (later) the MPC."""

from flocktwin.control.base import Controller, ControllerContext, ControllerError, controller_context, load_controller

__all__ = ["Controller", "ControllerContext", "ControllerError", "controller_context", "load_controller"]
