"""κ_reg's measurement selection: keep the inputs whose gain survived the elastic net, and the
policy on them to retrain (paper §5.2.2; docs/training.md, "κ_reg's procedure")."""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..plant import AbstractPlant
from ..policy import MLPPolicy

__all__ = ["restrict", "selected_inputs"]


def selected_inputs(policy: MLPPolicy, threshold: float) -> list[int]:
    """Positions (in ``policy``'s inputs) of the gains with |H_i| ≥ ``threshold``.

    **Raises** ValueError if none is left.
    """
    H = np.asarray(policy.H)
    keep = [int(i) for i in np.flatnonzero(np.abs(H) >= threshold)]
    if not keep:
        raise ValueError(
            f"the elastic net drove every |H| below {threshold}: no measurement selected. Lower λ1."
        )
    return keep


def restrict(
    init: MLPPolicy, trained: MLPPolicy, plant: AbstractPlant, keep: Sequence[int]
) -> MLPPolicy:
    """The retrain's starting policy on the inputs ``keep``: ``init``'s weights on them (W0's
    kept columns, b0, W1, b1) and ``trained``'s gains H. The same function as ``trained``'s
    architecture with the dropped gains zero and frozen."""
    names = [init.selection.names[i] for i in keep]
    idx = jnp.asarray(keep)
    template = MLPPolicy(plant, jax.random.PRNGKey(0), names=names, width=init.width)
    return eqx.tree_at(
        lambda p: (p.H, p.W0, p.b0, p.W1, p.b1),
        template,
        (trained.H[idx], init.W0[:, idx], init.b0, init.W1, init.b1),
    )
