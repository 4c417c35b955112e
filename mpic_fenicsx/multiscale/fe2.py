r"""FE²: a macro particle material whose every particle owns an RVE (section 4 of the seed text).

:class:`FE2Material` has the interface of :class:`~mpic_fenicsx.materials.j2.J2Material`
that :class:`~mpic_fenicsx.solvers.solid.SolidSolver` calls
(``initial_state(n)``, ``update(f, be_n, eps_p_n, phase)`` returning Kirchhoff stress and
the spatial tangent per particle).  For a macro particle with committed
:math:`F_n` and incremental :math:`f`, the RVE is loaded with the particle's committed
micro state, deformed to :math:`F_{n+1} = f F_n` (:meth:`RVE.solve`), and returns
:math:`P_M` and :math:`\mathbb A = \partial P_M/\partial F_M`; the macro solver gets
:math:`\tau = P_M F^T` and :math:`c = F A F^T - \delta\tau` (minor-symmetrised,
:func:`~mpic_fenicsx.multiscale.rve.first_pk_tangent_to_spatial`).

State.  Each macro particle stores, as swarm fields (so they move with relocate /
migration and are written by ``Swarm.checkpoint``):

* ``rve_state`` - the flat RVE state (:meth:`RVE.get_state`: F_macro, micro mesh
  geometry, micro F/b_e/eps_p/stress, the last micro increment as initial guess);
* ``rve_F``, ``rve_P``, ``rve_A`` - F, P, A of the last committed solve;
* ``rve_plastic`` - 1.0 once any micro particle of the RVE has yielded.

Trial states of the current macro iteration live in memory and are copied into the
fields by :meth:`FE2Material.commit`, which :class:`FE2Solver` calls before the
macro solver moves the particles.  Each rank solves the RVEs of its own particles (the
RVE is on ``MPI.COMM_SELF``); nothing is communicated besides the macro solver's own
reductions.

Reuse policies (each switchable; cost counters in :attr:`FE2Material.stats`):

* ``skip_tol`` (a) - no RVE solve while :math:`\lVert F_{n+1}-F_{solved}\rVert <` tol and
  the RVE has never yielded: :math:`P = P_s + \mathbb A_s:(F-F_s)`, tangent
  :math:`\mathbb A_s`;
* ``shared_elastic_tangent`` (b) - not-yet-yielded particles solve for the stress only
  and use one elastic homogenized tangent (computed once at F = I); a solve that
  yields computes its own tangent at the converged state (``tangent="if_yielded"``);
* ``modified_newton`` (c) - the RVE tangent is computed at the first macro iteration
  of a step and reused by the later iterations (stress-only RVE solves); a particle
  gets a fresh tangent when its reused one is elastic and it yields, or when its F
  contracts slowly (:math:`|\Delta F_k| >` ``refresh_ratio`` :math:`|\Delta F_{k-1}|`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from mpic_fenicsx.multiscale.rve import RVE, first_pk_tangent_to_spatial
from mpic_fenicsx.solvers.increments import IncrementFailed, StepResult
from mpic_fenicsx.solvers.solid import SolidSolver

__all__ = ["FE2Material", "FE2Solver", "FE2Update"]


@dataclass
class FE2Update:
    """What :meth:`FE2Material.update` returns (the fields SolidSolver reads).

    Plain data: reading it never communicates.
    """

    tau: np.ndarray
    be: np.ndarray
    eps_p: np.ndarray
    dgamma: np.ndarray
    tangent: np.ndarray
    yielded: np.ndarray
    P: np.ndarray


class FE2Material:
    """Macro material backed by one RVE per macro particle.

    Not collective: its RVEs live on ``MPI.COMM_SELF``, one per local macro particle.

    Args:
        rve: the RVE template (its virgin state seeds every macro particle).
        swarm: the macro swarm; the ``rve_*`` fields are added to it.
        skip_tol: policy (a) threshold on ||F - F_solved||_max, or None (off).
        shared_elastic_tangent: policy (b).
        modified_newton: policy (c).
        nsteps: RVE increments per macro update.
        refresh_ratio: policy (c): a particle's tangent is recomputed when its F changed
            by more than this fraction of its previous change (slow contraction).

    Raises:
        ValueError: RVE and macro mesh of different dimension, ``refresh_ratio`` <= 0, or
            an RVE in ``mode="reset"`` that completes its moment fits (its particle count
            then changes, and each macro particle stores a state of fixed size).
    """

    def __init__(
        self,
        rve: RVE,
        swarm,
        skip_tol: float | None = None,
        shared_elastic_tangent: bool = False,
        modified_newton: bool = False,
        nsteps: int = 1,
        refresh_ratio: float = 0.25,
    ):
        """Bind the RVE to the macro swarm; arguments as in the class docstring."""
        if rve.mode == "reset" and rve.complete_moments is not None:
            raise ValueError(
                'an RVE in mode="reset" with complete_moments='
                f"{rve.complete_moments!r} adds particles as it deforms, but each macro "
                "particle stores an RVE state of fixed size: build it with "
                'complete_moments=None, or use mode="follow"'
            )
        self.rve = rve
        self.swarm = swarm
        self.skip_tol = None if skip_tol is None else float(skip_tol)
        self.shared_elastic_tangent = bool(shared_elastic_tangent)
        self.modified_newton = bool(modified_newton)
        self.nsteps = int(nsteps)
        if not 0.0 < refresh_ratio:
            raise ValueError(f"refresh_ratio must be positive, got refresh_ratio={refresh_ratio}")
        self.refresh_ratio = float(refresh_ratio)
        self.d = d = rve.dim
        if swarm.mesh.geometry.dim != d:
            raise ValueError(
                f"the RVE is {d}D but the macro mesh is {swarm.mesh.geometry.dim}D "
                "(plane-strain macro problems need 2D RVEs, 3D ones 3D RVEs)"
            )
        rve.reset()
        S = rve.state_size
        virgin = rve.get_state()
        el = rve.solve(np.eye(3), commit=False)
        self.A_elastic = el.A
        fields = {
            "rve_state": ((S,), virgin),
            "rve_F": ((3, 3), np.eye(3)),
            "rve_P": ((3, 3), np.zeros((3, 3))),
            "rve_A": ((d, d, d, d), el.A),
            "rve_plastic": ((), 0.0),
            "rve_eps_p": ((), 0.0),
        }
        for name, (shape, val) in fields.items():
            if name not in swarm.fields:
                swarm.add_field(name, shape=shape)
                swarm.fields[name][:] = val
        self._trial = None
        self._iteration = 0  # macro iterations since the last commit
        self.last_failure = ""
        self.stats = {
            "solves": 0,
            "tangents": 0,
            "skipped": 0,
            "micro_iterations": 0,
            "rve_seconds": 0.0,
            "updates": 0,
        }

    # ------------------------------------------------------ material API
    def initial_state(self, n: int) -> dict[str, np.ndarray]:
        """Macro state of n particles (identity b_e, zero plastic strain).

        Not collective.
        """
        return {"be": np.tile(np.eye(3), (n, 1, 1)), "eps_p": np.zeros(n)}

    def update(
        self,
        f: np.ndarray,
        be_n: np.ndarray,
        eps_p_n: np.ndarray,
        phase: np.ndarray | None = None,
        tangent: bool = True,
    ) -> FE2Update:
        """Homogenized stress and tangent of every local macro particle at F = f F_n.

        Not collective: each local macro particle's RVE is solved on ``MPI.COMM_SELF``.

        Args:
            f: (n, 3, 3) incremental deformation gradients of the bound swarm's particles.
            be_n: The macro solver's committed elastic left Cauchy-Green tensors (n, 3, 3),
                returned unchanged (the history lives in the RVE states).
            eps_p_n: The macro solver's committed plastic strains (n,), returned unchanged.
            phase: unused (the phases are in the RVEs).
            tangent: unused (the policies decide which tangents are computed).

        Raises:
            ValueError: ``f`` does not match the bound swarm.
            RuntimeError: an RVE did not converge (names the macro particle and its F).
        """
        sw = self.swarm
        d = self.d
        f = np.asarray(f, dtype=np.float64)
        n = f.shape[0]
        if n != sw.num_local:
            raise ValueError(
                f"FE2Material.update got {n} particles, the bound swarm has {sw.num_local}"
            )
        F1 = f @ sw.fields["F"]
        st = sw.fields["rve_state"]
        trial_state = st.copy()
        P = np.zeros((n, 3, 3))
        A = np.zeros((n, d, d, d, d))
        yielded = np.zeros(n, dtype=bool)
        eps = np.zeros(n)
        first = self._iteration == 0
        solved = np.zeros(n, dtype=bool)
        prev = self._trial
        ids = sw.ids
        tic = time.perf_counter()
        for p in range(n):
            Fs, Ps, As = sw.fields["rve_F"][p], sw.fields["rve_P"][p], sw.fields["rve_A"][p]
            plastic = sw.fields["rve_plastic"][p] > 0
            eps[p] = sw.fields["rve_eps_p"][p]
            dF = F1[p] - Fs
            if self.skip_tol is not None and not plastic and np.abs(dF).max() < self.skip_tol:
                P[p] = Ps
                P[p][:d, :d] += np.einsum("iJkL,kL->iJ", As, dF[:d, :d])
                A[p] = As
                self.stats["skipped"] += 1
                continue
            reuse_A = self.modified_newton and not first and prev is not None
            if reuse_A:
                # keep the stored tangent while the particle's F contracts fast enough;
                # refresh it if it was elastic and the particle yields now, or if the
                # iteration stalls (|dF_k| > refresh_ratio |dF_k-1|)
                want_A = False if prev["yielded"][p] else "if_yielded"
                dFk = np.abs(F1[p] - prev["F"][p]).max()
                dFp = prev["dF"][p]
                if np.isfinite(dFp) and dFk > self.refresh_ratio * dFp:
                    want_A = True
            elif self.shared_elastic_tangent and not plastic:
                want_A = "if_yielded"  # the tangent only where this solve yields
            else:
                want_A = True
            self.rve.set_state(st[p])
            label = f"macro particle id {int(ids[p])}"
            try:
                res = self.rve.solve(
                    F1[p], nsteps=self.nsteps, tangent=want_A, commit=True, label=label
                )
            except RuntimeError as e:
                self.last_failure = str(e)
                raise
            self.stats["solves"] += 1
            self.stats["micro_iterations"] += res.iterations
            solved[p] = True
            if res.A is not None:
                self.stats["tangents"] += 1
                A[p] = res.A
            elif reuse_A:
                A[p] = prev["A"][p]
            else:
                A[p] = self.A_elastic
            P[p] = res.P
            yielded[p] = res.yielded
            eps[p] = self._mean_eps_p()
            trial_state[p] = self.rve.get_state()
            # the micro increment is the initial guess of the next iteration from the
            # committed state
            if res.increments == 1:
                g = self.rve.last_increment
                st[p][-len(g) :] = g
        self.stats["rve_seconds"] += time.perf_counter() - tic
        self.stats["updates"] += 1
        self._iteration += 1
        tau = np.einsum("pij,pkj->pik", P, F1)
        c = np.zeros((n, 3, 3, 3, 3))
        for p in range(n):
            c[p, :d, :d, :d, :d] = first_pk_tangent_to_spatial(A[p], P[p], F1[p])
        dF = np.full(n, np.inf) if prev is None else np.abs(F1 - prev["F"]).max(axis=(1, 2))
        self._trial = {
            "state": trial_state,
            "F": F1,
            "P": P,
            "A": A,
            "yielded": yielded,
            "eps": eps,
            "solved": solved,
            "dF": dF,
        }
        return FE2Update(
            tau=tau,
            be=np.asarray(be_n).copy(),
            eps_p=eps,
            dgamma=np.zeros(n),
            tangent=c,
            yielded=yielded,
            P=P,
        )

    def _mean_eps_p(self) -> float:
        sw = self.rve.swarm
        w = sw.weights
        return float(np.dot(w, sw.fields["eps_p"]) / w.sum())

    def commit(self) -> None:
        """Make the trial RVE states of the last update the committed ones.

        Not collective.
        """
        t = self._trial
        if t is None:
            return
        sw = self.swarm
        solved = t["solved"]
        sw.fields["rve_state"][:] = t["state"]
        sw.fields["rve_F"][solved] = t["F"][solved]
        sw.fields["rve_P"][solved] = t["P"][solved]
        sw.fields["rve_A"][solved] = t["A"][solved]
        sw.fields["rve_plastic"][:] = np.maximum(
            sw.fields["rve_plastic"], t["yielded"].astype(np.float64)
        )
        sw.fields["rve_eps_p"][:] = t["eps"]
        self.discard_trial()

    def discard_trial(self) -> None:
        """Forget the trial RVE states (a failed or restarted macro increment).

        Not collective.
        """
        self._trial = None
        self._iteration = 0


class FE2Solver(SolidSolver):
    """:class:`SolidSolver` with an :class:`FE2Material`.

    Collective (as :class:`SolidSolver`); the RVE solves are local.

    Commits the RVE states of the converged iterate before the particles move (so they
    migrate with them).
    """

    def __init__(self, swarm, material: FE2Material, **kwargs):
        """Solver of ``swarm`` with ``material``; ``kwargs`` as :class:`SolidSolver`."""
        if not isinstance(material, FE2Material):
            raise TypeError(f"FE2Solver needs an FE2Material, got {type(material).__name__}")
        super().__init__(swarm, material, **kwargs)

    def commit_increment(self) -> None:
        """Commit the trial RVE states, then the macro increment (Collective)."""
        self.material.commit()
        super().commit_increment()

    def step(self, t1: float, raise_on_failure: bool = True) -> StepResult:
        """:meth:`SolidSolver.step`, naming the last RVE failure.

        Collective. On failure the trial RVE states are dropped.

        Raises:
            IncrementFailed: as :meth:`SolidSolver.step` (with ``t_reached`` and the
                step's result), its message extended by the last RVE failure.
        """

        def extra() -> str:
            failure = self.material.last_failure
            return f"; last RVE failure: {failure}" if failure else ""

        try:
            result = super().step(t1, raise_on_failure=raise_on_failure)
        except IncrementFailed as e:
            self.material.discard_trial()
            raise IncrementFailed(
                f"{e}{extra()}", e.index, e.t_start, e.t_target, e.t_reached, e.committed, e.result
            ) from None
        except RuntimeError as e:
            self.material.discard_trial()
            raise RuntimeError(f"{e}{extra()}") from None
        if not result.converged:
            self.material.discard_trial()
            if self.material.last_failure and self.material.last_failure not in result.reason:
                result.reason = f"{result.reason}{extra()}"
        return result

    def increment(self, t0: float, t1: float, rec) -> None:
        """:meth:`SolidSolver.increment` from the committed RVE states.

        Collective.
        """
        # a failed (cut-back) attempt starts the next one from the committed RVE states
        self.material.discard_trial()
        return super().increment(t0, t1, rec)
