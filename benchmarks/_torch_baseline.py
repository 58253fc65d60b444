"""The closed loop in PyTorch + torchdiffeq: what a PyTorch user would write instead.

Same column equations (``distil_jax._equations.column_rhs`` evaluated on torch tensors through
:data:`TORCH_OPS`), same policy architecture and weights (copied from a
:class:`distil_jax.policy.MLPPolicy`), same measurement map and noise, same stage cost integrated
as an extra state, torchdiffeq's ``dopri5`` (an explicit 5(4) Runge–Kutta pair, the baseline
issue 6 names; ``method="bosh3"`` gives the 3(2) pair that distil_jax uses by default) and the
same tolerances. The gradient is direct backpropagation through the solver's operations
(torchdiffeq's ``odeint``, discretise-then-optimise, the counterpart of diffrax's
``RecursiveCheckpointAdjoint``), followed by an RMSProp update.

Batches are integrated as one ODE of shape ``(n_states + 2, batch)`` — the batch is the *last*
axis so that the balances' slicing along the stage axis works unchanged (distil_jax's joint batch
solve uses the same layout). torchdiffeq then takes one step size for the whole batch (its error
norm is the RMS over every element); distil_jax's joint batching also takes one step size, its
error norm being the largest member RMS.

Only ``benchmarks/`` imports torch; the package never does.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torchdiffeq

from distil_jax import _equations

__all__ = ["TORCH_OPS", "TorchClosedLoop", "TorchPolicy", "torch_params"]

DTYPE = torch.float64


def _tensor(a) -> torch.Tensor:
    """A float64 tensor owning a copy of ``a`` (NumPy views of JAX arrays are read-only)."""
    return torch.tensor(np.array(a, dtype=float), dtype=DTYPE)


class _TorchOps:
    """torch flavour of :class:`distil_jax._equations.ArrayOps` for stage-major batches.

    Stage vectors have shape ``(k, batch)`` (or ``(k, 1)`` for constants); per-member scalars
    have shape ``(batch,)``. ``concat`` joins along the stage axis, turning every 0-D/1-D piece
    into one row and broadcasting the column count.
    """

    def concat(self, parts: list[Any]) -> Any:
        rows = [q.reshape(1, -1) if q.ndim < 2 else q for q in parts]
        width = max(q.shape[1] for q in rows)
        return torch.cat([q.expand(q.shape[0], width) for q in rows], dim=0)

    def const(self, value: np.ndarray) -> Any:
        return _tensor(value).reshape(-1, 1)

    def zeros(self, n: int) -> Any:
        return torch.zeros((n, 1), dtype=DTYPE)


TORCH_OPS = _TorchOps()


def torch_params(column) -> _equations.ColumnParams:
    """The column's numbers as torch constants (scalars 0-D, stage vectors ``(k, 1)``)."""
    p = column.params()
    out = {}
    for name, value in p._asdict().items():
        if name in ("n_stages", "feed_stage"):
            out[name] = value
            continue
        t = _tensor(value)
        out[name] = t if t.ndim == 0 else t.reshape(-1, 1)
    return _equations.ColumnParams(**out)


class TorchPolicy(torch.nn.Module):
    """u = ½·u_max ∘ (1 + σ(W1 σ(W0 (H ∘ ζ) + b0) + b1)) (SPEC §4), on ``(m, batch)`` inputs.

    Built from a :class:`distil_jax.policy.MLPPolicy` so that both sides start from identical
    parameters.
    """

    def __init__(self, policy):
        super().__init__()

        def param(a):
            return torch.nn.Parameter(_tensor(a))

        self.H = param(policy.H)
        self.W0 = param(policy.W0)
        self.b0 = param(policy.b0)
        self.W1 = param(policy.W1)
        self.b1 = param(policy.b1)
        self.register_buffer("indices", torch.as_tensor(policy.selection.indices))
        self.register_buffer("u_max", _tensor(policy.u_max).reshape(2, 1))

    def forward(self, y):
        zeta = y[self.indices]
        h = torch.sigmoid(self.W0 @ (self.H[:, None] * zeta) + self.b0[:, None])
        out = torch.sigmoid(self.W1 @ h + self.b1[:, None])
        return 0.5 * self.u_max * (1.0 + out)


class TorchClosedLoop(torch.nn.Module):
    """Policy-in-the-loop column ODE ``[z, J, J]`` (two cost rows, like the diffrax state).

    distil_jax's closed loop integrates ``[z, J, J_c]``; over a training trajectory J_c counts
    from t = 0, so it equals J. The copy is kept so that both solvers control the error of the
    same 2n + 2 numbers (the RMS error norm, hence the step sizes, depend on it).

    ``d`` is ``(3, batch)`` (or ``(3, 1)``), held constant over the solve; ``noise`` is the
    measurement bias ``(m, batch)`` held along each trajectory (SPEC §3, §5).
    """

    def __init__(self, column, policy):
        super().__init__()
        self.p = torch_params(column)
        self.n = column.n_stages
        self.policy = TorchPolicy(policy)
        self.u_nominal = _tensor(column.u_nominal)
        self.x_refs = (float(column.x_bottom_ref), float(column.x_top_ref))
        self.input_weight = float(column.input_weight)
        self.d = None
        self.noise = None
        self.n_evals = 0

    def measurements(self, z, d):
        """``[1 − x (n), F, 1 − z_F, q_F, M_1, M_n]`` (SPEC §3), shape ``(n + 5, batch)``."""
        n = self.n
        width = z.shape[1]
        tail = torch.stack(
            [
                d[0].expand(width),
                (1.0 - d[1]).expand(width),
                d[2].expand(width),
                z[n],
                z[2 * n - 1],
            ]
        )
        return torch.cat([1.0 - z[:n], tail], dim=0)

    def forward(self, t, s):
        self.n_evals += 1
        n = self.n
        z = s[: 2 * n]
        d = self.d
        y = self.measurements(z, d) + self.noise
        u = self.policy(y)
        dz = _equations.column_rhs(self.p, z, u, d, TORCH_OPS)
        cost = _equations.stage_cost(
            z[0], z[n - 1], u, self.u_nominal, self.x_refs[0], self.x_refs[1], self.input_weight
        )
        cost = cost.reshape(1, -1)
        return torch.cat([dz, cost, cost], dim=0)

    def solve(self, z0, d, noise, t_end, *, rtol, atol, jump_t=None, method="dopri5"):
        """Integrate from ``z0`` ``(n_states, batch)`` with torchdiffeq's ``method``; returns the
        final ``[z, J, J]``."""
        self.d = _tensor(d)
        self.noise = _tensor(noise)
        z0 = _tensor(z0)
        s0 = torch.cat([z0, torch.zeros((2, z0.shape[1]), dtype=DTYPE)], dim=0)
        t = torch.tensor([0.0, float(t_end)], dtype=DTYPE)
        options = {} if jump_t is None else {"jump_t": _tensor(jump_t)}
        sol = torchdiffeq.odeint(self, s0, t, rtol=rtol, atol=atol, method=method, options=options)
        return sol[-1]

    def loss(self, z0, d, noise, t_end, *, rtol, atol, weights=None, method="dopri5"):
        """Weighted sum over the batch of ∫ l dt (SPEC §2); mean when ``weights`` is None."""
        final = self.solve(z0, d, noise, t_end, rtol=rtol, atol=atol, method=method)
        cost = final[2 * self.n]
        if weights is None:
            return cost.mean()
        return (_tensor(weights) * cost).sum()


def make_step(loop: TorchClosedLoop, *, learning_rate: float, decay: float, eps: float):
    """One training step (loss, backward, RMSProp update) as a closure; returns the loss.

    ``torch.optim.RMSprop`` adds ``eps`` outside the square root like optax's
    ``eps_in_sqrt=False``; ``alpha`` is optax's ``decay``.
    """
    optim = torch.optim.RMSprop(loop.policy.parameters(), lr=learning_rate, alpha=decay, eps=eps)

    def step(z0, d, noise, t_end, *, rtol, atol, weights=None, method="dopri5"):
        optim.zero_grad()
        loss = loop.loss(z0, d, noise, t_end, rtol=rtol, atol=atol, weights=weights, method=method)
        loss.backward()
        optim.step()
        return float(loss.detach())

    return step
