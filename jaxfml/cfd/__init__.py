"""CFD stage: immersed-boundary Navier-Stokes for a cylinder with two synthetic jets."""

from jaxfml.cfd.config import QOI_DT, ConfigError, CylinderConfig
from jaxfml.cfd.solver import (
    FlowState,
    Sample,
    StepInfo,
    initial_state,
    make_advance,
    make_grid,
    make_interval,
    make_step,
    make_trajectory,
)

__all__ = ["QOI_DT", "ConfigError", "CylinderConfig", "FlowState", "Sample", "StepInfo",
           "initial_state", "make_advance", "make_grid", "make_interval", "make_step",
           "make_trajectory"]
