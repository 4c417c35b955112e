"""Per-particle material index -> viscous / Maxwell viscoelastic / plastic rheology.

A scene lists its :class:`Material` objects; particle field ``"material"`` (int32)
holds the index of each particle's material in that list.  :class:`Rheology`
dispatches vectorised over all particles (table look-ups, no loop per particle) and
keeps the particle state a scene pays for, and only that:

==================  ================  ==============================================
field               shape, dtype      allocated when
==================  ================  ==============================================
``material``        (), int32         always
``eta_eff``         (), float64       always (Stokes viscosity)
``rho``             (), float64       always (density for the buoyancy force)
``tau_hat``         (d, d), float64   some material is elastic (stress history)
``tau_e``           (d, d), float64   some material is elastic (history term)
``plastic_strain``  (), float64       some material is plastic
==================  ================  ==============================================

Stress convention consumed by the Stokes solver: total deviatoric stress
``tau = 2 eta_eff D(u) + tau_e``, ``sigma = tau - p I`` (p positive in compression);
in the weak form the known ``tau_e`` enters as ``- int tau_e : D(v) dx`` on the
right-hand side.

Per particle of material ``m`` (``c = 1/mu``, 0 for a non-elastic material)::

    eta_ve  = eta / (1 + eta c / dt_e)                 (seed eq. 21)
    D_eff   = D + c tau_hat / (2 dt_e)                 (seed eq. 22; tau_hat rotated
                                                        over the step with W)
    edot_II = sqrt(1/2 dev(D_eff):dev(D_eff) + floor^2)          (plastic only)
    tau_y   = max(max(C(eps_p), 0) + mu_f(eps_p) p, tau_min)      (plastic only)
    eta_eff = tau_y / (2 edot_II) if 2 eta_ve edot_II > tau_y else eta_ve
    eta_eff = max(eta_eff, eta_min)
    tau_e   = eta_eff c / dt_e * tau_hat                 (so tau = 2 eta_eff D_eff)

The time loop per step: ``D, W`` at the particles -> :meth:`Rheology.update` (before
every Stokes solve / Picard iterate) -> solve -> :meth:`Rheology.advance` with the
converged ``D, W`` (stress history: rotation + moving-window average; plastic strain).
:meth:`Rheology.ufl_viscosity` builds the same ``eta_eff`` as a UFL expression of
``D(u)`` for Newton linearisation (``ufl.derivative``).

Nothing here communicates: every function works on the particle arrays it is given.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
import ufl

from mpic_fenicsx.materials.maxwell import history_weight
from mpic_fenicsx.materials.plasticity import (
    YIELD_LAWS,
    plastic_strain_rate,
    softened,
    yield_stress,
    yield_viscosity,
)
from mpic_fenicsx.materials.tensors import invariant_II, jaumann_rotate
from mpic_fenicsx.materials.viscous import lookup

__all__ = ["Material", "Rheology"]


@dataclasses.dataclass(frozen=True)
class Material:
    """Parameters of one material (SI units or any consistent non-dimensional set).

    Attributes:
        name: Label.
        eta: Shear viscosity ``eta`` [Pa s], > 0.
        rho: Density [kg/m^3].
        mu: Shear modulus ``mu`` [Pa] (> 0) for Maxwell viscoelasticity; None: viscous.
        cohesion: Initial cohesion ``C0`` [Pa] (>= 0); None: no yield.
        friction: Friction coefficient ``mu_f`` [-] (0: von Mises); see
            :func:`~.plasticity.drucker_prager_from_angle`.
        softening: Fraction of ``C0`` lost by ``eps_1`` (0..1).
        friction_softening: Fraction of ``mu_f`` lost by ``eps_1`` (0..1).
        eps_0: Plastic strain where softening starts.
        eps_1: Plastic strain where softening ends (>= eps_0).
        tau_min: Lower bound of the yield stress [Pa] (tension guard), >= 0.
        eta_min: Lower bound of ``eta_eff`` [Pa s] (>= 0; it wins over the yield cap).
        eta_vp: Viscoplastic (Kelvin-type) regularisation viscosity [Pa s] (>= 0; 0:
            off): a dashpot in parallel with the plastic slider, so a yielding particle
            carries the overstress ``tau_II = tau_y + 2 eta_vp edot_p_II`` and
            ``eta_eff = eta_ve (eta_y + eta_vp)/(eta_ve + eta_vp)`` (Duretz, de Borst &
            Le Pourhiet 2019; see :mod:`~.plasticity`). Band widths then converge with
            the mesh and the Newton tangent stays positive definite.
        yield_law: ``"cap"`` (default: ``min``-type viscosity limiter, with ``eta_vp``)
            or ``"harmonic"`` (``1/eta_eff = 1/eta_ve + 2 edot_II/tau_y`` everywhere, the
            law of Spiegelman, May & Wilson 2016).
    """

    name: str
    eta: float
    rho: float = 0.0
    mu: float | None = None
    cohesion: float | None = None
    friction: float = 0.0
    softening: float = 0.0
    friction_softening: float = 0.0
    eps_0: float = 0.0
    eps_1: float = 1.0
    tau_min: float = 0.0
    eta_min: float = 0.0
    eta_vp: float = 0.0
    yield_law: str = "cap"

    def __post_init__(self):
        """Validate the parameters; raise ValueError naming the first bad one."""

        def bad(what, val, need):
            raise ValueError(f"Material {self.name!r}: {what}={val!r}; {need}")

        if not (np.isfinite(self.eta) and self.eta > 0):
            bad("eta", self.eta, "the viscosity must be a positive finite number")
        if self.mu is not None and not (self.mu > 0):
            bad("mu", self.mu, "the shear modulus must be > 0 (or None for a viscous material)")
        if self.cohesion is not None and not (self.cohesion >= 0):
            bad("cohesion", self.cohesion, "the cohesion must be >= 0 (or None for no yield)")
        for nm in ("softening", "friction_softening"):
            v = getattr(self, nm)
            if not (0.0 <= v <= 1.0):
                bad(nm, v, "a softening fraction lies in [0, 1]")
        if not (self.eps_1 >= self.eps_0):
            bad("eps_1", self.eps_1, f"softening needs eps_1 >= eps_0 = {self.eps_0}")
        if not (self.tau_min >= 0):
            bad("tau_min", self.tau_min, "the yield-stress floor must be >= 0")
        if not (self.eta_min >= 0):
            bad("eta_min", self.eta_min, "the viscosity floor must be >= 0")
        if not (np.isfinite(self.eta_vp) and self.eta_vp >= 0):
            bad(
                "eta_vp",
                self.eta_vp,
                "the viscoplastic regularisation viscosity must be finite and >= 0 (0: off)",
            )
        if self.yield_law not in YIELD_LAWS:
            bad("yield_law", self.yield_law, f"expected one of {YIELD_LAWS}")
        if self.yield_law == "harmonic" and self.eta_vp != 0:
            bad("eta_vp", self.eta_vp, "the regularisation applies to yield_law='cap' only")

    @property
    def elastic(self) -> bool:
        """True for a Maxwell viscoelastic material."""
        return self.mu is not None

    @property
    def plastic(self) -> bool:
        """True if the material yields."""
        return self.cohesion is not None


def _softened_ufl(v0: float, soft: float, eps, e0: float, e1: float):
    if soft == 0.0 or v0 == 0.0:
        return ufl.as_ufl(v0)
    if e1 == e0:
        s = ufl.conditional(ufl.ge(eps, e0), 1.0, 0.0)
    else:
        s = ufl.min_value(ufl.max_value((eps - e0) / (e1 - e0), 0.0), 1.0)
    return v0 * (1.0 - soft * s)


def _ufl_rotate(tau, W, dt, method: str):
    """UFL twin of :func:`~.tensors.jaumann_rotate`.

    Same formulas and small-angle switch, so array and UFL values agree to round-off.
    """
    Ws = ufl.skew(W)
    d = ufl.as_ufl(tau).ufl_shape[0]
    if method == "euler":
        return tau + dt * (ufl.dot(Ws, tau) - ufl.dot(tau, Ws))
    if d == 2:
        th = dt * Ws[1, 0]
        c, s = ufl.cos(th), ufl.sin(th)
        R = ufl.as_matrix([[c, -s], [s, c]])
    else:
        K = dt * Ws
        th2 = K[2, 1] ** 2 + K[0, 2] ** 2 + K[1, 0] ** 2
        small = ufl.lt(th2, 1e-8)
        th = ufl.sqrt(ufl.conditional(small, 1.0, th2))
        a = ufl.conditional(small, 1.0 - th2 / 6.0 + th2**2 / 120.0, ufl.sin(th) / th)
        b = ufl.conditional(small, 0.5 - th2 / 24.0 + th2**2 / 720.0, (1.0 - ufl.cos(th)) / th**2)
        R = ufl.Identity(3) + a * K + b * ufl.dot(K, K)
    return ufl.dot(ufl.dot(R, tau), R.T)


class Rheology:
    """Dispatch of particle rheology by material index.

    Args:
        materials: The scene's materials; particle ``material == i`` uses
            ``materials[i]``.
        strain_rate_floor: ``floor`` [1/s] in ``edot_II = sqrt(1/2 D':D' + floor^2)``
            (keeps the yield viscosity finite and its UFL derivative defined at
            ``D = 0``).  Choose it far below the problem's strain rates.
        rotation: Jaumann rotation of the history, ``"exact"`` (``R = exp(dt W)``) or
            ``"euler"`` (first order).
        integrator: ``"moresi"`` (seed eqs. 16-23: backward difference over the elastic
            time step ``dt_e``, moving-window history with ``phi = min(dt/dt_e, 1)``;
            relaxes with ``eta/mu + dt_e``) or ``"exponential"`` (the Maxwell equation
            integrated exactly over the step ``dt`` for a constant strain rate:
            ``tau = exp(-dt/t_M) R tau_hat R^T + 2 eta (1 - exp(-dt/t_M)) D``,
            ``t_M = eta/mu``; the history is the stress of the last step). The
            exponential form is the Moresi form with the per-material elastic step
            ``h = t_M expm1(dt/t_M)`` and ``phi = 1``, so plasticity caps it the same
            way; ``dt_e`` then only bounds the time step (see
            ``docs/elastic_time_step.md``).
    """

    def __init__(
        self,
        materials: Sequence[Material],
        strain_rate_floor: float = 1e-30,
        rotation: str = "exact",
        integrator: str = "moresi",
    ):
        """Build the rheology of ``materials``; arguments as in the class docstring."""
        materials = list(materials)
        if not materials:
            raise ValueError("Rheology needs at least one Material")
        for i, m in enumerate(materials):
            if not isinstance(m, Material):
                raise TypeError(f"materials[{i}] must be a Material, got {type(m).__name__}")
        if rotation not in ("exact", "euler"):
            raise ValueError(f"rotation must be 'exact' or 'euler', got rotation={rotation!r}")
        if integrator not in ("moresi", "exponential"):
            raise ValueError(
                f"integrator must be 'moresi' or 'exponential', got integrator={integrator!r}"
            )
        self.integrator = integrator
        if not (strain_rate_floor >= 0):
            raise ValueError(f"strain_rate_floor must be >= 0, got {strain_rate_floor!r}")
        self.materials = tuple(materials)
        self.strain_rate_floor = float(strain_rate_floor)
        self.rotation = rotation
        M = self.materials
        self._eta = np.array([m.eta for m in M], dtype=np.float64)
        self._rho = np.array([m.rho for m in M], dtype=np.float64)
        self._comp = np.array([0.0 if m.mu is None else 1.0 / m.mu for m in M], dtype=np.float64)
        self._elastic = np.array([m.elastic for m in M])
        self._plastic = np.array([m.plastic for m in M])
        self._C0 = np.array([m.cohesion or 0.0 for m in M], dtype=np.float64)
        self._mf0 = np.array([m.friction for m in M], dtype=np.float64)
        self._soft = np.array([m.softening for m in M], dtype=np.float64)
        self._fsoft = np.array([m.friction_softening for m in M], dtype=np.float64)
        self._e0 = np.array([m.eps_0 for m in M], dtype=np.float64)
        self._e1 = np.array([m.eps_1 for m in M], dtype=np.float64)
        self._tmin = np.array([m.tau_min for m in M], dtype=np.float64)
        self._etamin = np.array([m.eta_min for m in M], dtype=np.float64)
        self._etavp = np.array([m.eta_vp for m in M], dtype=np.float64)
        self._harmonic = np.array([m.yield_law == "harmonic" for m in M])

    # ------------------------------------------------------------------ state
    @property
    def elastic(self) -> bool:
        """True if any material is viscoelastic."""
        return bool(self._elastic.any())

    @property
    def plastic(self) -> bool:
        """True if any material yields."""
        return bool(self._plastic.any())

    def required_fields(self, gdim: int) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """Particle fields this rheology reads or writes: name -> (shape, dtype)."""
        if gdim not in (2, 3):
            raise ValueError(f"gdim must be 2 or 3, got gdim={gdim!r}")
        f: dict[str, tuple[tuple[int, ...], np.dtype]] = {
            "material": ((), np.dtype(np.int32)),
            "eta_eff": ((), np.dtype(np.float64)),
            "rho": ((), np.dtype(np.float64)),
        }
        if self.elastic:
            f["tau_hat"] = ((gdim, gdim), np.dtype(np.float64))
            f["tau_e"] = ((gdim, gdim), np.dtype(np.float64))
        if self.plastic:
            f["plastic_strain"] = ((), np.dtype(np.float64))
        return f

    def allocate(self, swarm) -> dict[str, np.ndarray]:
        """Add the missing :meth:`required_fields` to ``swarm`` (``swarm.add_field``).

        Existing fields are kept (e.g. a ``material`` field the scene filled) but must
        have the required shape and dtype.  ``eta_eff`` and ``rho`` are initialised
        from the materials of the current ``material`` values.

        Returns:
            The swarm's field arrays for the required names.
        """
        gdim = swarm.mesh.geometry.dim
        for name, (shape, dtype) in self.required_fields(gdim).items():
            if name in swarm.fields:
                a = swarm.fields[name]
                if a.shape[1:] != shape or a.dtype != dtype:
                    raise ValueError(
                        f"swarm field {name!r} has shape {a.shape[1:]} and dtype {a.dtype}; "
                        f"the rheology needs shape {shape} and dtype {dtype}"
                    )
            else:
                swarm.add_field(name, shape, dtype)
        fields = {name: swarm.fields[name] for name in self.required_fields(gdim)}
        mat = fields["material"]
        fields["eta_eff"][:] = lookup(mat, self._eta, "eta")
        fields["rho"][:] = lookup(mat, self._rho, "rho")
        return fields

    # ------------------------------------------------------------- evaluation
    def _dt_e(self, dt_e) -> float | None:
        if not self.elastic:
            return None
        if dt_e is None:
            raise ValueError("dt_e (elastic time step) is required: some material is elastic")
        v = float(dt_e)
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"dt_e must be a positive finite time, got dt_e={dt_e!r}")
        return v

    def evaluate(
        self,
        fields: Mapping[str, np.ndarray],
        D: npt.ArrayLike,
        p: npt.ArrayLike | None = None,
        dt_e: float | None = None,
        W: npt.ArrayLike | None = None,
        dt: float | None = None,
    ) -> dict[str, Any]:
        """Pure evaluation (writes nothing): viscosities, history term, yield state.

        The stress history enters rotated over the step, ``R tau_hat R^T`` with
        ``R = exp(dt W)`` (``rotation="exact"``) or the first-order update, when ``W``
        is given: pass the spin of the current iterate (at convergence the history is
        carried by the spin of the step itself).  ``W = None``: no rotation.

        Args:
            fields: Mapping with ``material`` (n,), and ``tau_hat`` (n, d, d) if
                elastic, ``plastic_strain`` (n,) if plastic.
            D: (n, d, d) strain rate ``sym(grad u)`` [1/s] at the particles.
            p: (n,) pressure [Pa] (positive in compression); needed if any plastic
                material has friction.
            dt_e: Elastic time step [s] (needed if any material is elastic).
            W: (n, d, d) spin ``skew(grad u)`` [1/s] over the step, or None.
            dt: Time step [s] of the rotation (needed with ``W``).

        Returns:
            dict with ``tau_hat_rot`` (the rotated history or None), ``eta_eff``,
            ``eta_ve`` (n,), ``tau_e`` (n, d, d) or None, ``tau_y`` (n,) (inf where not
            plastic), ``edot_II`` (n,) effective strain rate invariant (plastic particles;
            0 elsewhere), ``yielding`` (n,) bool,
            ``tau`` (n, d, d) total deviatoric stress ``2 eta_eff D + tau_e``.
        """
        mat = np.asarray(fields["material"])
        n = mat.shape[0]
        D = np.asarray(D, dtype=np.float64)
        if D.ndim != 3 or D.shape[0] != n or D.shape[1] != D.shape[2] or D.shape[1] not in (2, 3):
            raise ValueError(f"D must have shape ({n}, d, d) with d in (2, 3), got {D.shape}")
        dt_e = self._dt_e(dt_e)
        eta = lookup(mat, self._eta, "eta")  # validates the indices
        if not np.issubdtype(mat.dtype, np.integer):
            mat = np.rint(mat).astype(np.intp)
        if self.elastic:
            comp = self._comp[mat]
            tau_hat = np.asarray(fields["tau_hat"], dtype=np.float64)
            if tau_hat.shape != D.shape:
                raise ValueError(f"field 'tau_hat' must have shape {D.shape}, got {tau_hat.shape}")
            if W is not None:
                if dt is None or not (float(dt) > 0):
                    raise ValueError(
                        f"dt must be a positive time step when W is given, got dt={dt!r}"
                    )
                tau_hat = jaumann_rotate(tau_hat, W, float(dt), method=self.rotation)
            h = self.elastic_step(mat, dt_e, dt)
            eta_ve = eta / (1.0 + eta * comp / h)
            D_eff = D + (comp / (2.0 * h))[:, None, None] * tau_hat
        else:
            eta_ve = eta
            D_eff = D
        eta_eff = eta_ve.copy()
        tau_y = np.full(n, np.inf)
        edot = np.zeros(n)
        yielding = np.zeros(n, dtype=bool)
        if self.plastic:
            idx = np.flatnonzero(self._plastic[mat])
            if idx.size:
                mi = mat[idx]
                eps = np.asarray(fields["plastic_strain"], dtype=np.float64)[idx]
                C = softened(self._C0[mi], self._soft[mi], eps, self._e0[mi], self._e1[mi])
                mf = softened(self._mf0[mi], self._fsoft[mi], eps, self._e0[mi], self._e1[mi])
                pi = None
                if p is not None:
                    pi = np.asarray(p, dtype=np.float64).reshape(n)[idx]
                elif np.any(mf != 0):
                    raise ValueError(
                        "pressure p is required: a plastic material has a non-zero "
                        "friction coefficient"
                    )
                ty = yield_stress(C, mf, pi, self._tmin[mi])
                e = invariant_II(D_eff[idx], self.strain_rate_floor)
                harm = self._harmonic[mi]
                eta_p, y = yield_viscosity(eta_ve[idx], e, ty, self._etavp[mi])
                if harm.any():
                    eh, yh = yield_viscosity(eta_ve[idx][harm], e[harm], ty[harm], law="harmonic")
                    eta_p[harm], y[harm] = eh, yh
                eta_eff[idx] = eta_p
                tau_y[idx] = ty
                edot[idx] = e
                yielding[idx] = y
        eta_eff = np.maximum(eta_eff, self._etamin[mat])
        tau_e = None
        tau = 2.0 * eta_eff[:, None, None] * D
        if self.elastic:
            tau_e = (eta_eff * comp / h)[:, None, None] * tau_hat
            tau = tau + tau_e
        return {
            "tau_hat_rot": tau_hat if self.elastic else None,
            "eta_eff": eta_eff,
            "eta_ve": eta_ve,
            "tau_e": tau_e,
            "tau_y": tau_y,
            "edot_II": edot,
            "yielding": yielding,
            "tau": tau,
        }

    def elastic_step(self, mat: np.ndarray, dt_e: float, dt: float | None) -> np.ndarray | float:
        """The elastic step ``h`` of the Maxwell update (``tau_e = eta_eff/(mu h) tau_hat``).

        ``"moresi"``: ``h = dt_e``. ``"exponential"``: ``h = t_M expm1(dt/t_M)`` per
        particle (``t_M = eta/mu``; ``inf`` where ``dt >> t_M``: viscous), which makes
        the update exact for a constant strain rate over ``dt``.
        """
        if self.integrator == "moresi":
            return dt_e
        if dt is None or not (np.isfinite(float(dt)) and float(dt) > 0):
            raise ValueError(
                f"dt (the time step) is required by integrator='exponential', got dt={dt!r}"
            )
        tm = self._eta[mat] * self._comp[mat]
        with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
            h = np.where(tm > 0, tm * np.expm1(float(dt) / np.where(tm > 0, tm, 1.0)), np.inf)
        return h

    def _elastic_step_ufl(self, i: int, dt_e, dt):
        if self.integrator == "moresi":
            return dt_e
        if dt is None:
            raise ValueError("dt (the time step) is required by integrator='exponential'")
        tm = float(self._eta[i] * self._comp[i])
        if isinstance(dt, (int, float)):
            s = float(dt) / tm
            return ufl.as_ufl(tm * float(np.expm1(s))) if s < 700 else None
        return tm * (ufl.exp(dt / tm) - 1.0)

    @staticmethod
    def _index(fields) -> np.ndarray:
        mat = np.asarray(fields["material"])
        return mat if np.issubdtype(mat.dtype, np.integer) else np.rint(mat).astype(np.intp)

    @staticmethod
    def _stats(ev: dict, mat: np.ndarray) -> dict[str, Any]:
        n = mat.shape[0]
        eta = ev["eta_eff"]
        tII = invariant_II(ev["tau"]) if n else np.zeros(0)
        return {
            "n": int(n),
            "n_yielding": int(np.count_nonzero(ev["yielding"])),
            "eta_eff_min": float(eta.min()) if n else np.inf,
            "eta_eff_max": float(eta.max()) if n else -np.inf,
            "tau_II_max": float(tII.max()) if n else 0.0,
        }

    def update(
        self,
        fields: Mapping[str, np.ndarray],
        D: npt.ArrayLike,
        W: npt.ArrayLike | None = None,
        p: npt.ArrayLike | None = None,
        dt: float | None = None,
        dt_e: float | None = None,
    ) -> dict[str, Any]:
        """Write ``eta_eff``, ``rho`` and (if elastic) ``tau_e`` for the next solve.

        Call before every solve (Picard iterate) with ``D, W`` of the latest velocity;
        the stored history is not modified (``W, dt`` rotate a copy of it, see
        :meth:`evaluate`).  Statistics are rank-local (reduce them over the communicator if needed).

        Returns:
            dict ``n``, ``n_yielding``, ``eta_eff_min``, ``eta_eff_max``,
            ``tau_II_max`` (local).
        """
        ev = self.evaluate(fields, D, p, dt_e, W, dt)
        mat = self._index(fields)
        fields["eta_eff"][:] = ev["eta_eff"]
        if "rho" in fields:
            fields["rho"][:] = self._rho[mat]
        if self.elastic:
            fields["tau_e"][:] = ev["tau_e"]
        return self._stats(ev, mat)

    def advance(
        self,
        fields: Mapping[str, np.ndarray],
        D: npt.ArrayLike,
        W: npt.ArrayLike | None,
        p: npt.ArrayLike | None,
        dt: float,
        dt_e: float | None = None,
    ) -> dict[str, Any]:
        """Advance the particle state after a converged step of length ``dt``.

        The stress of the step is re-evaluated from the converged ``D, W`` (and the
        history at the start of the step, rotated with ``W`` over ``dt``):
        ``tau = 2 eta_eff D + tau_e``.  Then

        * elastic particles: ``tau_hat <- (1 - phi) R tau_hat R^T + phi tau``
          (:func:`~.maxwell.update_history`),
          ``phi = min(dt/dt_e, 1)``, ``R = exp(dt W)`` (or the first-order update);
          non-elastic particles keep ``tau_hat = 0``;
        * plastic particles: ``plastic_strain += dt * edot_II (1 - eta_eff/eta_ve)``.

        ``eta_eff``/``tau_e`` in ``fields`` are left as they are (call :meth:`update`
        before the next solve).  If ``fields`` holds a ``"tau"`` entry it receives the
        stress of the step.

        Returns:
            The statistics of :meth:`update` plus ``plastic_strain_max`` (local).
        """
        if not (float(dt) > 0):
            raise ValueError(f"dt must be > 0, got dt={dt!r}")
        ev = self.evaluate(fields, D, p, dt_e, W, dt)
        mat = self._index(fields)
        stats = self._stats(ev, mat)
        if self.elastic:
            phi = history_weight(dt, self._dt_e(dt_e)) if self.integrator == "moresi" else 1.0
            el = self._elastic[mat][:, None, None]
            # (1 - phi) R tau_hat R^T + phi tau, the rotation already done in evaluate
            fields["tau_hat"][:] = np.where(
                el, (1.0 - phi) * ev["tau_hat_rot"] + phi * ev["tau"], 0.0
            )
            stats["history_weight"] = phi
        if self.plastic:
            rate = plastic_strain_rate(ev["eta_eff"], ev["eta_ve"], ev["edot_II"])
            rate[~self._plastic[mat]] = 0.0
            fields["plastic_strain"][:] = fields["plastic_strain"] + float(dt) * rate
            eps = fields["plastic_strain"]
            stats["plastic_strain_max"] = float(np.max(eps)) if eps.size else 0.0
        if "tau" in fields:
            fields["tau"][:] = ev["tau"]
        return stats

    # -------------------------------------------------------------------- UFL
    def _ufl_tau_hat(self, coefficients: Mapping[str, Any], dt):
        th = coefficients["tau_hat"]
        if coefficients.get("W") is None:
            return th
        if dt is None:
            raise ValueError("dt is required to rotate the history with coefficients['W']")
        return _ufl_rotate(th, coefficients["W"], dt, self.rotation)

    def _ufl_branch(self, i: int, D, coefficients: Mapping[str, Any], dt_e, tau_hat, dt=None):
        """(eta_eff, history coefficient k) of material i as UFL expressions."""
        m = self.materials[i]
        eta = float(m.eta)
        c = self._comp[i]
        h = self._elastic_step_ufl(i, dt_e, dt) if m.elastic else None
        if m.elastic and h is None:  # exponential, dt >> t_M: viscous
            m_elastic = False
        else:
            m_elastic = m.elastic
        if m_elastic:
            eta_ve = eta / (1.0 + eta * c / h)
            D_eff = D + (c / (2.0 * h)) * tau_hat
        else:
            eta_ve = ufl.as_ufl(eta)
            D_eff = D
        eta_eff = eta_ve
        if m.plastic:
            eps = coefficients["plastic_strain"] if (m.softening or m.friction_softening) else 0.0
            C = _softened_ufl(float(m.cohesion), m.softening, eps, m.eps_0, m.eps_1)
            ty = ufl.max_value(C, 0.0)
            if m.friction != 0.0:
                if "p" not in coefficients:
                    raise KeyError(
                        f"coefficients needs 'p' (pressure): material {m.name!r} has friction"
                    )
                mf = _softened_ufl(float(m.friction), m.friction_softening, eps, m.eps_0, m.eps_1)
                ty = ty + mf * coefficients["p"]
            ty = ufl.max_value(ty, float(m.tau_min))
            Dd = ufl.dev(D_eff)
            edot = ufl.sqrt(0.5 * ufl.inner(Dd, Dd) + self.strain_rate_floor**2)
            if m.yield_law == "harmonic":  # 1/eta = 1/eta_ve + 2 edot/tau_y
                eta_eff = eta_ve * ty / (ty + 2.0 * eta_ve * edot)
            else:
                eta_y = ty / (2.0 * edot)
                if m.eta_vp > 0:
                    eta_y = eta_ve * (eta_y + float(m.eta_vp)) / (eta_ve + float(m.eta_vp))
                eta_eff = ufl.conditional(ufl.gt(2.0 * eta_ve * edot, ty), eta_y, eta_ve)
        if m.eta_min > 0:
            eta_eff = ufl.max_value(eta_eff, float(m.eta_min))
        k = eta_eff * (c / h) if m_elastic else ufl.as_ufl(0.0)
        return eta_eff, k

    def _ufl_dispatch(self, values: list, coefficients):
        if len(values) == 1:
            return values[0]
        if "material" not in coefficients:
            raise KeyError(
                "coefficients needs 'material' (the material index) for more than one material"
            )
        mat = coefficients["material"]
        out = values[-1]
        for i in range(len(values) - 2, -1, -1):
            out = ufl.conditional(ufl.lt(mat, i + 0.5), values[i], out)
        return out

    def _ufl_check(self, D, coefficients, dt_e):
        sh = ufl.as_ufl(D).ufl_shape
        if len(sh) != 2 or sh[0] != sh[1] or sh[0] not in (2, 3):
            raise ValueError(f"D must be a UFL (d, d) tensor with d in (2, 3), got shape {sh}")
        if self.elastic:
            if dt_e is None:
                raise ValueError("dt_e (elastic time step) is required: some material is elastic")
            if "tau_hat" not in coefficients:
                raise KeyError(
                    "coefficients needs 'tau_hat' (stress history): some material is elastic"
                )
        if any(m.plastic and (m.softening or m.friction_softening) for m in self.materials):
            if "plastic_strain" not in coefficients:
                raise KeyError("coefficients needs 'plastic_strain': a plastic material softens")

    def ufl_viscosity(self, D, coefficients: Mapping[str, Any], dt_e=None, dt=None):
        """``eta_eff`` as a UFL expression of ``D`` (e.g. ``ufl.sym(ufl.grad(u))``).

        The same formulas as :meth:`evaluate` (equal to round-off at the particles), so
        ``ufl.derivative`` of a particle form built on it gives the Newton tangent.

        Args:
            D: UFL (d, d) strain-rate expression.
            coefficients: UFL objects: ``"material"`` (scalar; required for more than
                one material), ``"tau_hat"`` ((d, d); if elastic),
                ``"plastic_strain"`` (scalar; if a plastic material softens), ``"p"``
                (scalar pressure, compression positive; if a plastic material has
                friction).  E.g. ``{"material": swarm.ufl_field("material"), ...}``,
                or a pressure Function; optional ``"W"`` ((d, d) spin, e.g.
                ``ufl.skew(ufl.grad(u))``): the history is rotated over ``dt`` as in
                :meth:`evaluate`.
            dt_e: Elastic time step [s] (float or ``dolfinx.fem.Constant``).
            dt: Time step [s] of the rotation (with ``"W"``).
        """
        self._ufl_check(D, coefficients, dt_e)
        th = self._ufl_tau_hat(coefficients, dt) if self.elastic else None
        vals = [
            self._ufl_branch(i, D, coefficients, dt_e, th, dt)[0]
            for i in range(len(self.materials))
        ]
        return self._ufl_dispatch(vals, coefficients)

    def ufl_history_term(self, D, coefficients: Mapping[str, Any], dt_e=None, dt=None):
        """``tau_e = eta_eff c/dt_e R tau_hat R^T`` as a UFL (d, d) expression.

        Zero if no material is elastic; arguments as :meth:`ufl_viscosity`.
        """
        self._ufl_check(D, coefficients, dt_e)
        sh = ufl.as_ufl(D).ufl_shape
        if not self.elastic:
            return ufl.zero(sh)
        th = self._ufl_tau_hat(coefficients, dt)
        ks = [
            self._ufl_branch(i, D, coefficients, dt_e, th, dt)[1]
            for i in range(len(self.materials))
        ]
        return self._ufl_dispatch(ks, coefficients) * th

    def ufl_stress(self, D, coefficients: Mapping[str, Any], dt_e=None, dt=None):
        """Total deviatoric stress ``2 eta_eff D + tau_e`` as a UFL (d, d) expression."""
        return 2.0 * self.ufl_viscosity(D, coefficients, dt_e, dt) * D + self.ufl_history_term(
            D, coefficients, dt_e, dt
        )

    def __repr__(self) -> str:
        """Material names and whether the rheology is elastic and plastic."""
        names = ", ".join(m.name for m in self.materials)
        return f"Rheology([{names}], elastic={self.elastic}, plastic={self.plastic})"
