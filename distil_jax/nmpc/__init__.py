"""CasADi side of distil_jax: the shared model as CasADi functions and the NMPC baseline."""

from .controller import NMPC, NMPCPrediction, NMPCSolveRecord
from .model import casadi_rhs, casadi_stage_cost

__all__ = ["NMPC", "NMPCPrediction", "NMPCSolveRecord", "casadi_rhs", "casadi_stage_cost"]
