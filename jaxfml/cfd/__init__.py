"""CFD stage: immersed-boundary Navier-Stokes for a cylinder with two synthetic jets."""

from jaxfml.cfd.config import QOI_DT, CylinderConfig, check_control, check_re
from jaxfml.cfd.solver import (
    FlowState,
    Sample,
    StepInfo,
    check_inputs,
    initial_state,
    make_advance,
    make_grid,
    make_interval,
    make_step,
    make_trajectory,
)
from jaxfml.errors import ConfigError

__all__ = ["QOI_DT", "ConfigError", "CylinderConfig", "FlowState", "Sample", "StepInfo",
           "check_control", "check_inputs", "check_re", "initial_state", "make_advance",
           "make_grid", "make_interval", "make_step", "make_trajectory"]
