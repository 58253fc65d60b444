"""CasADi side of distil_jax: the shared model as CasADi functions and the NMPC baseline."""

from .model import casadi_rhs, casadi_stage_cost

__all__ = ["casadi_rhs", "casadi_stage_cost"]
