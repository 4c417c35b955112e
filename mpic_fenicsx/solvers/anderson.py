"""Anderson acceleration of a fixed-point iteration on distributed block vectors.

A Picard iteration for a yielding or power-law viscosity is the fixed-point map
``x -> G(x)``: evaluate the viscosity at the state ``x = (u, p)``, solve the Stokes
problem. It converges linearly, and slowly once material yields (a contraction of 0.9
per iteration is common in the subduction scene). Anderson acceleration (Walker & Ni
2011, type II, no damping) replaces the next iterate ``G(x_k)`` by the combination

    x_{k+1} = G(x_k) - sum_i gamma_i (G(x_{i+1}) - G(x_i)),

with ``gamma`` minimising ``|| f_k - sum_i gamma_i (f_{i+1} - f_i) ||`` over the last
``depth`` differences of the fixed-point residuals ``f_i = G(x_i) - x_i``. On a linear
map it is equivalent to GMRES on ``(I - G') x = ...``; on a nonlinear one it removes the
slow modes that the last iterates expose.

The least-squares problem is solved through its ``depth x depth`` Gram matrix, reduced
over all ranks (a reduction and a broadcast of ``depth (depth + 1)`` numbers per
iteration), so every rank computes the same coefficients. The oldest differences are
dropped while the Gram matrix is too ill-conditioned (``max_condition``): nearly
parallel differences would amplify round-off into the combination.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

from mpi4py import MPI

import numpy as np

__all__ = ["AndersonMixer", "max_norm_weights"]


def max_norm_weights(comm: MPI.Comm, blocks: Sequence[np.ndarray]) -> list[float]:
    """Per block ``1 / max|b|^2`` over all ranks (1 for a zero block).

    Least-squares weights under which blocks of different units count alike.
    Collective (one reduction per block).
    """
    out = []
    for b in blocks:
        m = comm.allreduce(float(np.abs(b).max()) if b.size else 0.0, op=MPI.MAX)
        out.append(1.0 / m**2 if m > 0 else 1.0)
    return out


class AndersonMixer:
    """Anderson mixing of block vectors ``[u, p, ...]`` distributed over ``comm``.

    Collective: :meth:`mix` (one reduction and one broadcast). The other methods do not communicate.

    Args:
        comm: Communicator of the distributed arrays.
        depth: Number of residual differences kept (>= 1).
        max_condition: Largest condition number of the Gram matrix of the kept
            differences; older ones are dropped beyond it.
    """

    def __init__(self, comm: MPI.Comm, depth: int = 5, max_condition: float = 1e10) -> None:
        """A mixer with an empty history."""
        if isinstance(depth, bool) or not isinstance(depth, (int, np.integer)) or depth < 1:
            raise ValueError(f"depth={depth!r} must be an integer >= 1")
        if not (np.isfinite(max_condition) and max_condition > 1):
            raise ValueError(f"max_condition={max_condition!r} must be a finite number > 1")
        self.comm = comm
        self.depth = int(depth)
        self.max_condition = float(max_condition)
        self.reset()

    def reset(self) -> None:
        """Forget the history (the next :meth:`mix` returns ``g``).

        Not collective.
        """
        self._df: deque = deque(maxlen=self.depth)
        self._dg: deque = deque(maxlen=self.depth)
        self._f = None
        self._g = None
        self.last_gamma = np.zeros(0)

    def mix_flat(
        self, x: np.ndarray, g: np.ndarray, sizes: Sequence[int], weights: Sequence[float]
    ) -> np.ndarray:
        """:meth:`mix` on flat owned arrays of consecutive blocks of ``sizes`` entries.

        For a reduced state (velocity, then pressure). Collective.
        """
        cut = np.cumsum(sizes)[:-1]
        return np.concatenate(self.mix(np.split(x, cut), np.split(g, cut), sizes, weights))

    def mix(
        self,
        x: Sequence[np.ndarray],
        g: Sequence[np.ndarray],
        owned: Sequence[int],
        weights: Sequence[float],
    ) -> list[np.ndarray]:
        """The next iterate from the input ``x`` of the map and its output ``g = G(x)``.

        Collective.

        Args:
            x: The blocks of the last input (local arrays, ghosts included).
            g: The blocks of its image, shaped as ``x``.
            owned: Per block, how many leading entries this rank owns (inner products
                run over these only, so that no entry counts twice).
            weights: Per block, the weight of its squared entries in the least-squares
                norm (e.g. ``1 / max|u|^2``: blocks of different units count alike).

        Returns:
            The blocks of the next input (new arrays).
        """
        nb = len(x)
        if not (len(g) == len(owned) == len(weights) == nb):
            raise ValueError(
                f"x, g, owned and weights need one entry per block: got {len(x)}, {len(g)}, "
                f"{len(owned)}, {len(weights)}"
            )
        f = [
            np.asarray(gb, dtype=np.float64) - np.asarray(xb, dtype=np.float64)
            for xb, gb in zip(x, g)
        ]
        g = [np.array(gb, dtype=np.float64) for gb in g]
        if self._f is not None:
            self._df.append([a - b for a, b in zip(f, self._f)])
            self._dg.append([a - b for a, b in zip(g, self._g)])
        self._f, self._g = f, g
        m = len(self._df)
        if m == 0:
            self.last_gamma = np.zeros(0)
            return [gb.copy() for gb in g]
        loc = np.zeros((m, m + 1))
        for b in range(nb):
            n, w = int(owned[b]), float(weights[b])
            cols = np.stack([d[b][:n] for d in self._df] + [f[b][:n]], axis=1)
            loc += w * (cols[:, :m].T @ cols)
        # reduce to one rank and broadcast: every rank must take the same decisions below
        # (an allreduce may round differently on different ranks)
        tot = np.empty_like(loc)
        self.comm.Reduce(loc, tot, op=MPI.SUM, root=0)
        self.comm.Bcast(tot, root=0)
        H, r = tot[:, :m], tot[:, m]
        first = 0
        while first < m:
            Hs = H[first:, first:]
            s = np.linalg.eigvalsh(Hs)
            if s[0] > 0 and s[-1] / s[0] <= self.max_condition:
                break
            first += 1
        if first == m:
            # every difference is degenerate: plain fixed-point step, fresh history
            self._df.clear()
            self._dg.clear()
            self.last_gamma = np.zeros(0)
            return [gb.copy() for gb in g]
        for _ in range(first):
            self._df.popleft()
            self._dg.popleft()
        gamma = np.linalg.solve(H[first:, first:], r[first:])
        self.last_gamma = gamma
        out = []
        for b in range(nb):
            xb = g[b].copy()
            for gi, d in zip(gamma, self._dg):
                xb -= gi * d[b]
            out.append(xb)
        return out
