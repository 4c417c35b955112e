# ---
# jupyter:
#   jupytext:
#     formats: py:percent
# ---

# %% [markdown]
# # Viscoelastic free subduction (paper §5.2, Figs. 5-6)
#
# An isolated oceanic plate founders into the upper mantle (the free-slab set-up of
# OzBench et al. 2008). The plate has a Maxwell **viscoelastic core** (viscosity contrast
# Δη = 2 × 10⁴ to the mantle) between two **viscoplastic outer layers** that yield (von
# Mises); the mantle is viscous; all walls are free slip; buoyancy comes from the particle
# density; the plate's leading end is bent into the mantle so that it sinks on its own.
# The stress history travels with the particles through the hinge, which is where the
# Lagrangian integration points earn their keep.
#
# ## Scaling
#
# Lengths in units of the depth of the box ``L0 = 670 km`` (box 6 × 1), stresses in units
# of the reference stress ``sigma0 = 48 MPa`` (Fig. 6), viscosities in units of the mantle
# viscosity ``eta0``, times in ``t0 = eta0 / sigma0``, velocities in ``L0 / t0``. The core
# viscosity follows from the caption's relaxation times, ``eta_core = mu alpha =
# 8.64e15 Pa yr`` (cases c, e, f; see *Parameter consistency*), so ``eta0 = eta_core /
# 2e4 = 1.36e19 Pa s`` and ``t0 = 9.0 kyr``; the observation time ``dt_e = 2e4 yr`` is
# ``2.22 t0``; the shear moduli become ``mu / sigma0``; the plate's density excess
# ``80 kg/m^3`` gives the buoyancy ``drho g L0 / sigma0 = 10.95`` (gravity ``(0, -1)``).
#
# ## Parameter consistency
#
# The caption of Fig. 5 lists relaxation times alpha = 21, 108, 194, 1080, 2160 (the
# units are kyr: Fig. 6 and the text say 21 kyr, 2160 kyr and "20,000 years through to 2
# million years"; the "Myr" of the Fig. 5 caption is a unit typo). With one core viscosity,
# ``mu alpha`` must be the same in every case: c (8e10 Pa × 108 kyr), e (8e9 × 1080) and f
# (4e9 × 2160) all give 8.64e15 Pa yr, while b (2e11 × 21 = 4.2e15) and d (4e10 × 194 =
# 7.8e15) do not. We keep the viscosity contrast and the moduli and treat **b's 21 kyr and
# d's 194 kyr as typos**: the consistent relaxation times are 43.2, 108, 216, 1080 and 2160
# kyr.
#
# ## Geometry and materials (nondimensional)
#
# Plate of thickness ``H = 0.15`` (100 km) from ``x = 1`` to the trench at ``x = 4``; its
# leading end is bent down along a circle of radius ``R = 0.4`` through 55°, so the tip
# starts at a depth of 0.26 (172 km). Layers: upper and lower quarters of the plate
# viscoplastic (``eta = 2e3``, von Mises yield stress 1, i.e. 48 MPa, viscosity floor 1),
# the middle half the core (``eta = 2e4``, shear modulus ``mu / sigma0`` or viscous in
# case a). Mantle ``eta = 1``. The whole plate is 80 kg/m³ denser than the mantle.
#
# Run with ``mpiexec -n 2 python demos/subduction.py [--size tiny|small|medium|paper]
# [--case a..f | --sweep [--cases a,b,..] [--groups G]]``; output in
# ``output/subduction/<case>/``. ``--groups G`` splits the ranks into G groups that run
# their share of the sweep at the same time (``mpiexec -n 6 ... --sweep --groups 6``: one
# rank per case).

# %%
"""Viscoelastic free subduction (paper §5.2, Figs. 5-6): one case, or the sweep a-f."""

from __future__ import annotations

import argparse
import json
import math
import os
import time
import warnings
from pathlib import Path

from mpi4py import MPI

import dolfinx
import numpy as np

import mpic_fenicsx
from mpic_fenicsx import PopulationControl, Swarm
from mpic_fenicsx.compat import versions
from mpic_fenicsx.materials.composite import Material, Rheology
from mpic_fenicsx.materials.tensors import invariant_II
from mpic_fenicsx.solvers.bcs import free_slip
from mpic_fenicsx.solvers.stokes import StokesSolver
from mpic_fenicsx.solvers.timestepping import TimeLoop, restart_swarm

# ------------------------------------------------------------------ scaling
KM0 = 670.0  #: length unit [km]
SIGMA0 = 48e6  #: stress unit [Pa]
YEAR = 365.25 * 24 * 3600.0  #: [s]
DELTA_ETA = 2e4  #: core / mantle viscosity contrast
ETA_CORE_PA_YR = 8.64e15  #: mu alpha of cases c, e, f [Pa yr]
ETA0 = ETA_CORE_PA_YR * YEAR / DELTA_ETA  #: mantle viscosity [Pa s]
T0_YR = ETA0 / SIGMA0 / YEAR  #: time unit [yr] (9000)
DT_E_YR = 2e4  #: observation time [yr]
DRHO, G = 80.0, 9.81  #: plate density excess [kg/m^3], gravity [m/s^2]
BUOYANCY = DRHO * G * KM0 * 1e3 / SIGMA0  #: nondimensional plate density (10.95)
CM_PER_YR = KM0 * 1e5 / T0_YR  #: velocity unit [cm/yr]

#: Fig. 5 panels: shear modulus of the core [Pa] (None: viscous core) and the caption's
#: relaxation time [kyr]; b and d differ from mu alpha = 8.64e15 Pa yr (typos).
CASES = {
    "a": {"mu_pa": None, "caption_alpha_kyr": None},
    "b": {"mu_pa": 2e11, "caption_alpha_kyr": 21.0},
    "c": {"mu_pa": 8e10, "caption_alpha_kyr": 108.0},
    "d": {"mu_pa": 4e10, "caption_alpha_kyr": 194.0},
    "e": {"mu_pa": 8e9, "caption_alpha_kyr": 1080.0},
    "f": {"mu_pa": 4e9, "caption_alpha_kyr": 2160.0},
}

# ----------------------------------------------------------------- geometry
LX, LY = 6.0, 1.0
H_PLATE, X_LEFT, X_TRENCH, R_BEND, BEND_DEG = 0.15, 1.0, 4.0, 0.4, 55.0
MANTLE, OUTER, CORE = 0, 1, 2

SIZES = {
    # squares in x and y (each cut into 4 triangles), particles per triangle, step cap, time cap
    "tiny": {"nx": 36, "ny": 6, "per_cell": 8, "max_steps": 4, "t_end": 1e9, "solver": "direct"},
    "small": {
        "nx": 72,
        "ny": 12,
        "per_cell": 16,
        "max_steps": 1500,
        "t_end": 4000.0,
        "solver": "direct",
    },
    # the coarsest mesh that resolves the core (1.8 squares thick; 0.9 at small, which
    # makes the viscous slabs of a-d several times too stiff)
    "medium": {
        "nx": 144,
        "ny": 24,
        "per_cell": 16,
        "max_steps": 3000,
        "t_end": 4000.0,
        "solver": "direct",
    },
    "paper": {
        "nx": 288,
        "ny": 48,
        "per_cell": 16,
        "max_steps": 20000,
        "t_end": 4000.0,
        "solver": "direct",
    },
}


def parse(argv=None) -> argparse.Namespace:
    """Parse the command line (case or sweep, size and mesh overrides, solver, output)."""
    p = argparse.ArgumentParser(description="Viscoelastic free subduction (paper §5.2)")
    p.add_argument("--size", choices=sorted(SIZES), default="small")
    p.add_argument("--case", choices=sorted(CASES), default="f")
    p.add_argument(
        "--sweep", action="store_true", help="run the six cases and assemble panel figures"
    )
    p.add_argument(
        "--cases",
        default=None,
        help="with --sweep: a comma-separated subset of the cases, e.g. a,f",
    )
    p.add_argument(
        "--groups",
        type=int,
        default=1,
        help="with --sweep: split the ranks into this many groups that run their share of "
        "the cases at once",
    )
    p.add_argument("--mu", type=float, default=None, help="override the core shear modulus [Pa]")
    p.add_argument("--nx", type=int, default=None)
    p.add_argument("--ny", type=int, default=None)
    p.add_argument("--per-cell", type=int, default=None)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--t-end", type=float, default=None, help="time cap [t0]")
    p.add_argument("--solver", choices=["direct", "fieldsplit"], default=None)
    p.add_argument("--courant", type=float, default=0.25)
    # 1e-2 biases the steady rates (v_P +10 %, v_T halved in case f); from 1e-3 on they
    # agree to 1 %, and Anderson mixing makes 1e-3 cost 0.6-0.8 of plain Picard's time
    p.add_argument("--picard-rtol", type=float, default=1e-3)
    p.add_argument("--picard-max-it", type=int, default=40)
    p.add_argument(
        "--picard-acceleration",
        choices=["none", "anderson"],
        default="anderson",
        help="Anderson acceleration of the Picard iterations (TimeLoop picard_acceleration; "
        "none: plain Picard)",
    )
    p.add_argument("--anderson-depth", type=int, default=2)
    p.add_argument(
        "--nonlinear",
        choices=["picard", "newton"],
        default="picard",
        help="nonlinear solver of each step (newton: 3 Picard iterations first, line search, "
        "relative residual 1e-8, at most 30 iterations; steps at the cap are counted)",
    )
    p.add_argument("--seed", type=int, default=7)
    p.add_argument(
        "--output-every", type=int, default=0, help="ParaView output cadence in steps (0: auto)"
    )
    p.add_argument(
        "--rate-tol",
        type=float,
        default=0.05,
        help="steady state: relative rate change over the window",
    )
    p.add_argument(
        "--window",
        type=float,
        default=None,
        help="shortest steady-state window and rate-fit window [t0] (default 5 dt_e)",
    )
    p.add_argument(
        "--checkpoint-at", type=int, default=None, help="write a checkpoint after this step"
    )
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=0,
        help="write OUTPUT/<case>/checkpoint every this many steps, in place (0: never); "
        "continue a stopped run with --restart OUTPUT/<case>/checkpoint",
    )
    p.add_argument("--restart", default=None, help="continue from a checkpoint directory")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument(
        "--figures-only",
        action="store_true",
        help="redraw the figures of finished cases (--case or --sweep) from their saved "
        "output; no solve",
    )
    p.add_argument(
        "--assemble",
        action="store_true",
        help="with --sweep: only assemble the panel figures from the cases' saved panel.npz",
    )
    p.add_argument("--output", default="output/subduction")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.checkpoint_every < 0:
        raise ValueError(f"--checkpoint-every={args.checkpoint_every} must be >= 0")
    return args


# %% [markdown]
# ## The scene
#
# Each particle's material comes from its position: the flat plate is the strip
# ``1 - H < y < 1`` for ``X_LEFT < x < X_TRENCH``; the bent part is the ring sector of
# outer radius ``R`` about ``(X_TRENCH, 1 - R)`` between the vertical and 55°. The depth
# below the plate's top surface ``d`` (``1 - y`` in the strip, ``R - r`` in the ring) picks
# the layer: outer for ``d < H/4`` or ``d > 3H/4``, core in between.


# %%
def plate_layers(x: np.ndarray) -> np.ndarray:
    """Material index (MANTLE, OUTER, CORE) of points ``x`` (n, >=2) in the initial scene."""
    X, Y = x[:, 0], x[:, 1]
    d = np.full(len(X), np.inf)
    flat = (X >= X_LEFT) & (X <= X_TRENCH)
    d[flat] = 1.0 - Y[flat]
    cx, cy = X_TRENCH, 1.0 - R_BEND
    r = np.hypot(X - cx, Y - cy)
    ang = np.degrees(np.arctan2(X - cx, Y - cy))  # 0 at the top, positive towards +x
    ring = (X > X_TRENCH) & (ang >= 0.0) & (ang <= BEND_DEG)
    d[ring] = R_BEND - r[ring]
    mat = np.full(len(X), MANTLE, np.int32)
    inside = (d >= 0.0) & (d <= H_PLATE)
    mat[inside] = OUTER
    mat[inside & (d > 0.25 * H_PLATE) & (d < 0.75 * H_PLATE)] = CORE
    return mat


def materials(mu_nd: float | None) -> list[Material]:
    """Mantle, viscoplastic outer layers, (visco)elastic core (nondimensional)."""
    return [
        Material("mantle", eta=1.0, rho=0.0),
        Material(
            "outer", eta=0.1 * DELTA_ETA, rho=BUOYANCY, cohesion=1.0, friction=0.0, eta_min=1.0
        ),
        Material("core", eta=DELTA_ETA, rho=BUOYANCY, mu=mu_nd),
    ]


def case_parameters(case: str, mu_pa: float | None = None) -> dict:
    """Nondimensional and physical parameters of a Fig. 5 case (``mu_pa`` overrides mu)."""
    mu = CASES[case]["mu_pa"] if mu_pa is None else float(mu_pa)
    out = {
        "case": case,
        "mu_pa": mu,
        "caption_alpha_kyr": CASES[case]["caption_alpha_kyr"],
        "dt_e_yr": DT_E_YR,
        "dt_e": DT_E_YR / T0_YR,
        "eta_core_pa_s": ETA_CORE_PA_YR * YEAR,
        "eta_mantle_pa_s": ETA0,
        "t0_yr": T0_YR,
        "velocity_unit_cm_per_yr": CM_PER_YR,
        "buoyancy": BUOYANCY,
        "sigma0_pa": SIGMA0,
        "length_unit_km": KM0,
    }
    if mu is None:
        out.update(mu_nd=None, alpha_kyr=None, alpha=None, eta_eff_core=DELTA_ETA)
    else:
        mu_nd = mu / SIGMA0
        alpha = DELTA_ETA / mu_nd
        out.update(
            mu_nd=mu_nd,
            alpha=alpha,
            alpha_kyr=alpha * T0_YR / 1e3,
            eta_eff_core=DELTA_ETA / (1.0 + alpha / out["dt_e"]),
        )
    return out


def make_mesh(comm, cfg):
    """P2-P1 triangles, four per square (no preferred diagonal)."""
    return dolfinx.mesh.create_rectangle(
        comm,
        [[0.0, 0.0], [LX, LY]],
        [cfg["nx"], cfg["ny"]],
        dolfinx.mesh.CellType.triangle,
        diagonal=dolfinx.mesh.DiagonalType.crossed,
    )


class Scene:
    """Mesh, swarm, rheology, Stokes solver and time loop of one case.

    Args:
        comm: Communicator.
        cfg: Size configuration (``nx, ny, per_cell, solver``).
        par: :func:`case_parameters`.
        args: Parsed options (Courant number, Picard tolerance, seed).
        out: Output directory of the case (or None).
        restart: Checkpoint directory to continue from (or None).
    """

    def __init__(
        self, comm, cfg: dict, par: dict, args, out: Path | None, restart: str | None = None
    ):
        self.cfg, self.par = cfg, par
        self.mesh = make_mesh(comm, cfg)
        self.rheology = Rheology(materials(par["mu_nd"]))
        if restart is None:
            sw = Swarm.fill(self.mesh, cfg["per_cell"], layout="random", seed=args.seed)
            sw.add_field("material", dtype=np.int32)
            sw.fields["material"][:] = plate_layers(sw.x)
            self.rheology.allocate(sw)
        else:
            sw = restart_swarm(restart, self.mesh)
        sw.set_weights("moment:1")
        self.swarm = sw
        self.solver = StokesSolver(sw, [free_slip("all")], elements="P2-P1", solver=cfg["solver"])
        self.pc = PopulationControl(
            max(2, cfg["per_cell"] // 2), 2 * cfg["per_cell"], seed=args.seed
        )
        elastic = par["mu_nd"] is not None
        self.loop = TimeLoop(
            self.solver,
            self.rheology,
            courant=args.courant,
            dt_e=par["dt_e"] if elastic else None,
            dt_max=par["dt_e"],
            order=2,
            population=self.pc,
            picard_rtol=args.picard_rtol,
            picard_max_it=args.picard_max_it,
            picard_acceleration=args.picard_acceleration,
            anderson_depth=args.anderson_depth,
            nonlinear=args.nonlinear,
            output=out,
            output_every=0,
            relocate_policy="clamp",
            progress=False,
        )
        #: what the checkpoint's caller saved with it (the diagnostics history)
        self.restored = self.loop.restore(restart) if restart is not None else None


# %% [markdown]
# ## Diagnostics and steady state
#
# After every step (collective): the **tip depth** (deepest plate particle), the
# **trench** position ``x_T`` (a proxy: the mean x of the slab at 125 km depth, weighted
# with a tent in depth so that it moves continuously; see :func:`trench_position`), the
# **plate velocity** ``v_P`` (mean ``u_x`` of the plate particles more than 0.5 behind the
# trench) and the largest Weissenberg number in the core. Rates are least-squares slopes
# over a sliding window ``w`` (default 5 dt_e = 100 kyr): trench retreat ``v_T = -dx_T/dt``
# (positive when the hinge rolls back over the plate, towards -x; negative for an
# advancing trench), tip sinking ``v_tip``, and the subduction rate ``v_S = v_P + v_T``
# (plate consumed per unit time, in the trench frame).
#
# **Steady state**: the tip reached ``H/2`` above the bottom (the slab is supported) at
# least two windows ago, and the subduction rate averaged over each quarter (W/2) of the
# last two windows ``2W`` lies within ``rate_tol`` (5 %) of its mean there; ``W`` is the time the
# plate takes to subduct 0.1 (67 km) at the current rate, at least ``w``. The run stops there (or at
# the step / time cap, reported as not steady).


# %%
def particle_velocity(loop) -> np.ndarray:
    """The Stokes velocity at the loop's local particles, shape (num_local, 2)."""
    return loop.swarm.evaluate(loop.solver.u).reshape(loop.swarm.num_local, -1)


def weissenberg(sw, D: np.ndarray, rheology: Rheology, mu_nd: float | None) -> np.ndarray:
    """``Wi = (eta / mu) edot_II`` per particle with the material viscosity ``eta``.

    ``eta / mu`` is the Maxwell time of the core for its particles; the same modulus is used
    for every material, so outside the core Wi shows how far from elastic it is.
    """
    eta = np.array([m.eta for m in rheology.materials])[sw.fields["material"]]
    e = invariant_II(D) if len(D) else np.zeros(0)
    mu = mu_nd if mu_nd is not None else CASES["b"]["mu_pa"] / SIGMA0
    return eta / mu * e


def trench_position(comm, x: np.ndarray, plate: np.ndarray) -> float:
    """Trench proxy: the mean x of the slab at 1.25 H (125 km) depth (collective).

    Plate particles are weighted with a tent in depth, 1 at ``1.25 H`` and 0 at ``H``
    and ``1.5 H`` (just below the plate at the surface, so only the slab below the hinge
    counts). Particles enter and leave the band with zero weight, so the position moves
    continuously with the particles (the outermost surface particle jumps).
    """
    d = 1.0 - x[:, 1]
    w = np.where(plate, np.maximum(0.0, 1.0 - np.abs(d - 1.25 * H_PLATE) / (0.25 * H_PLATE)), 0.0)
    s = comm.allreduce(np.array([float((w * x[:, 0]).sum()), float(w.sum())]), op=MPI.SUM)
    return float(s[0] / s[1]) if s[1] > 0 else float("nan")


def slab_on_bottom(comm, x: np.ndarray, plate: np.ndarray, xt: float) -> dict:
    """Collective. Where the slab lies on the bottom, relative to the trench proxy.

    The smallest and largest ``x - x_T`` of plate particles deeper than ``1 - 1.5 H``.
    A slab folded back under the plate has ``behind`` > ``ahead``; a slab draped
    forward by a retreating trench lies ahead (``ahead`` > 0, ``behind`` small).
    """
    deep = plate & (x[:, 1] < 1.5 * H_PLATE)
    lo = comm.allreduce(float(x[deep, 0].min()) if deep.any() else np.inf, op=MPI.MIN)
    hi = comm.allreduce(float(x[deep, 0].max()) if deep.any() else -np.inf, op=MPI.MAX)
    if not np.isfinite(lo):
        return {"behind": None, "ahead": None}
    return {"behind": float(xt - lo), "ahead": float(hi - xt)}


def diagnostics(scene: Scene) -> dict:
    """Tip depth, trench position, plate velocity, max Wi in the core (collective)."""
    loop, sw = scene.loop, scene.swarm
    comm = sw.comm
    x, mat = sw.x, sw.fields["material"]
    plate = mat != MANTLE
    tip = comm.allreduce(float((1.0 - x[plate, 1]).max()) if plate.any() else -np.inf, op=MPI.MAX)
    xt = trench_position(comm, x, plate)
    u = particle_velocity(loop)
    behind = plate & (x[:, 0] < xt - 0.5) & (x[:, 1] > 1.0 - H_PLATE)
    s = comm.allreduce(
        np.array([float(u[behind, 0].sum()) if behind.any() else 0.0, float(behind.sum())]),
        op=MPI.SUM,
    )
    vp = s[0] / s[1] if s[1] > 0 else 0.0
    D, _, _ = loop.particle_state()
    wi = weissenberg(sw, D, scene.rheology, scene.par["mu_nd"])
    core = mat == CORE
    wmax = comm.allreduce(float(wi[core].max()) if core.any() else 0.0, op=MPI.MAX)
    return {
        "t": loop.t,
        "step": loop.step_count,
        "tip_depth": tip,
        "trench_x": xt,
        "v_plate": vp,
        "wi_core_max": wmax,
    }


def _slope(t: np.ndarray, y: np.ndarray) -> float:
    if len(t) < 2 or np.ptp(t) <= 0:
        return 0.0
    return float(np.polyfit(t - t.mean(), y, 1)[0])


def rate_at(history: list[dict], i: int, window: float) -> dict:
    """Windowed rates at record ``i``: ``v_T``, ``v_tip``, ``v_P`` and ``v_S = v_P + v_T``."""
    ti = history[i]["t"]
    j = i
    while j > 0 and history[j - 1]["t"] >= ti - window - 1e-12:
        j -= 1
    sel = history[j : i + 1]
    t = np.array([h["t"] for h in sel])
    vt = -_slope(t, np.array([h["trench_x"] for h in sel]))  # the plate lies at x < x_T
    vtip = _slope(t, np.array([h["tip_depth"] for h in sel]))
    vp = float(np.mean([h["v_plate"] for h in sel]))
    return {"t": ti, "v_trench": vt, "v_tip": vtip, "v_plate": vp, "v_subduction": vp + vt}


def rates(history: list[dict], window: float) -> list[dict]:
    """:func:`rate_at` at every record."""
    return [rate_at(history, i, window) for i in range(len(history))]


def window_at(v_s: float, w_min: float, advance: float) -> float:
    """Steady-state window: the time to subduct ``advance`` of plate at rate ``v_s``.

    Never shorter than ``w_min`` (also the window when ``v_s`` is 0).
    """
    return max(w_min, advance / abs(v_s)) if v_s != 0 else w_min


def steady_state(
    history: list[dict],
    R: list[dict],
    w_min: float,
    rate_tol: float,
    advance: float = 0.1,
    only_last: bool = False,
) -> dict | None:
    """The first record at which the slab is supported and v_S is steady, or None.

    At record ``i`` the window ``W`` is :func:`window_at` of the rate there; steady
    means: the tip has reached a depth of 1 - H/2 at least 2W before, and the mean v_S
    over ``(t_i - W, t_i]`` differs from the mean over ``(t_i - 2W, t_i - W]`` by at most
    ``rate_tol`` of its value, and the least-squares trend of v_S across the last window
    changes it by at most ``rate_tol`` of its value as well (both windows holding at
    least 3 records).

    Args:
        history: Per-record diagnostics (:func:`diagnostics`).
        R: :func:`rates` of ``history`` with the window ``w_min``.
        w_min: Shortest window.
        rate_tol: Relative tolerance on the rate change.
        advance: Plate length whose subduction time defines the window.
        only_last: Test the last record only (the time loop tests every new record).
    """
    if not history:
        return None
    t = np.array([h["t"] for h in history])
    vs = np.array([r["v_subduction"] for r in R])
    down = np.flatnonzero(np.array([h["tip_depth"] for h in history]) >= 1.0 - 0.5 * H_PLATE)
    if not len(down):
        return None
    t_support = t[down[0]]
    for i in [len(history) - 1] if only_last else range(down[0], len(history)):
        h = history[i]
        w = window_at(vs[i], w_min, advance)
        if t[i] - 2 * w < t_support - 1e-12:
            continue
        last = (t > t[i] - w) & (t <= t[i])
        quarters = [(t > t[i] - (k + 1) * w / 2) & (t <= t[i] - k * w / 2) for k in range(4)]
        if min(int(q.sum()) for q in quarters) < 2:
            continue
        both = (t > t[i] - 2 * w) & (t <= t[i])
        a, m = float(vs[last].mean()), float(vs[both].mean())
        spread = max(abs(float(vs[q].mean()) - m) for q in quarters)
        if a > 0 and m > 0 and spread <= rate_tol * m:
            sel = np.flatnonzero(last)
            return {
                "step": h["step"],
                "t": h["t"],
                "v_subduction": a,
                "v_plate": float(np.mean([R[j]["v_plate"] for j in sel])),
                "v_trench": float(np.mean([R[j]["v_trench"] for j in sel])),
                "window": w,
                "index": i,
            }
    return None


# %% [markdown]
# ## Pictures
#
# Rank 0 bins the particle values onto pixels of half a square. **Fig. 5**: log10 Wi with
# contours of the viscoplastic viscosity (the material viscosity capped by yielding,
# without the elastic reduction) at 10 (mantle | lithosphere) and 6.3e3 (plastic layers |
# core). **Fig. 6**: the deviatoric stress invariant ``tau_II / sigma0`` with the principal
# axes of the core stress (cell averages), extension red, compression blue, one scale for
# all cases (a half axis of half a square per 5 sigma0, clipped at one square), drawn
# on the hinge and slab (3.2 wide around the trench).


# %%
def gather_particles(scene: Scene) -> dict | None:
    """Positions and plotting fields of all particles on rank 0 (collective)."""
    loop, sw = scene.loop, scene.swarm
    D, W, p = loop.particle_state()
    ev = scene.rheology.evaluate(
        sw.fields, D, p, scene.loop.dt_e, W, scene.loop.records[-1]["dt"] if loop.records else None
    )
    tau = ev["tau"]
    eta_vp = np.minimum(
        np.array([m.eta for m in scene.rheology.materials])[sw.fields["material"]],
        np.where(
            np.isfinite(ev["tau_y"]),
            ev["tau_y"] / (2 * np.maximum(invariant_II(D), 1e-300)),
            np.inf,
        ),
    )
    eta_vp = np.where(ev["yielding"], ev["eta_eff"], eta_vp)
    wi = weissenberg(sw, D, scene.rheology, scene.par["mu_nd"])
    parts = sw.comm.gather((sw.x, sw.fields["material"], wi, tau, eta_vp, ev["eta_eff"]), root=0)
    if sw.comm.rank != 0:
        return None

    def cat(k):
        return np.concatenate([q[k] for q in parts])

    return {
        "x": cat(0),
        "material": cat(1),
        "wi": cat(2),
        "tau": cat(3),
        "eta_vp": cat(4),
        "eta_eff": cat(5),
    }


def bin_image(x, v, nx, ny, reduce="mean"):
    """Mean of particle values per pixel of an ``nx`` x ``ny`` grid over the box.

    Args:
        x: Particle positions, shape (n, >= 2).
        v: Values per particle, shape (n,) or (n, m).
        nx: Pixels along x.
        ny: Pixels along y.
        reduce: Only ``"mean"`` is computed.

    Returns:
        The image, shape (ny, nx) or (ny, nx, m), NaN in empty pixels, and the particle
        count per pixel, shape (ny, nx).
    """
    ix = np.clip((x[:, 0] / LX * nx).astype(int), 0, nx - 1)
    iy = np.clip((x[:, 1] / LY * ny).astype(int), 0, ny - 1)
    flat = iy * nx + ix
    cnt = np.bincount(flat, minlength=nx * ny)
    v = np.asarray(v, dtype=float)
    if v.ndim == 1:
        s = np.bincount(flat, weights=v, minlength=nx * ny)
        img = np.where(cnt > 0, s / np.maximum(cnt, 1), np.nan).reshape(ny, nx)
    else:
        cols = [np.bincount(flat, weights=v[:, k], minlength=nx * ny) for k in range(v.shape[1])]
        img = np.stack(
            [np.where(cnt > 0, c / np.maximum(cnt, 1), np.nan) for c in cols], -1
        ).reshape(ny, nx, -1)
    return img, cnt.reshape(ny, nx)


def _plt():
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def field_figures(data: dict, cfg: dict, par: dict, out: Path, xt: float, tag: str = "") -> dict:
    """Weissenberg map and stress map of one case (rank 0); returns the panel images."""
    plt = _plt()
    nx, ny = 2 * cfg["nx"], 2 * cfg["ny"]
    x = data["x"]
    wi, _ = bin_image(x, np.log10(np.maximum(data["wi"], 1e-6)), nx, ny)
    eta, _ = bin_image(x, np.log10(data["eta_vp"]), nx, ny)
    tII, _ = bin_image(x, invariant_II(data["tau"]), nx, ny)
    ext = (0, LX, 0, LY)
    name = (
        "viscous core"
        if par["mu_pa"] is None
        else f"mu = {par['mu_pa']:.2g} Pa, alpha = {par['alpha_kyr']:.4g} kyr"
    )
    fig, ax = plt.subplots(figsize=(11, 2.6), dpi=110)
    im = ax.imshow(
        np.clip(wi, -3, 1),
        origin="lower",
        extent=ext,
        cmap="viridis",
        vmin=-3,
        vmax=1,
        interpolation="nearest",
    )
    xc = (np.arange(nx) + 0.5) * LX / nx
    yc = (np.arange(ny) + 0.5) * LY / ny
    ax.contour(
        xc,
        yc,
        np.nan_to_num(eta, nan=0.0),
        levels=[1.0, math.log10(6.3e3)],
        colors=["w", "k"],
        linewidths=0.8,
    )
    fig.colorbar(im, ax=ax, label="log10 Wi", fraction=0.02)
    ax.set_title(f"case {par['case']} ({name}): Weissenberg number, t = {data['t']:.4g} t0{tag}")
    ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(out / "weissenberg.png")
    plt.close(fig)

    x0, x1 = (
        max(0.0, xt - 1.6),
        min(LX, xt + 1.6),
    )  # the hinge and the slab, where the axes can be read
    fig, ax = plt.subplots(figsize=(9, 3.3), dpi=120)
    im = ax.imshow(tII, origin="lower", extent=ext, cmap="magma", vmin=0, interpolation="nearest")
    fig.colorbar(im, ax=ax, label=r"$\tau_{II}/\sigma_0$ ($\sigma_0$ = 48 MPa)", fraction=0.02)
    core = data["material"] == CORE
    gx, gy = cfg["nx"], cfg["ny"]
    T, cnt = bin_image(x[core], data["tau"][core].reshape(-1, 4), gx, gy)
    ok = cnt >= 2
    px, py = np.meshgrid((np.arange(gx) + 0.5) * LX / gx, (np.arange(gy) + 0.5) * LY / gy)
    if ok.any():
        Tm = T[ok].reshape(-1, 2, 2)
        Tm = 0.5 * (Tm + Tm.transpose(0, 2, 1))
        lam, vec = np.linalg.eigh(Tm)
        cellw = (
            LX / gx
        )  # one scale for every case: a half axis of half a cell per 5 sigma0, clipped at one cell
        for k, col in ((1, "r"), (0, "b")):  # largest eigenvalue: extension; smallest: compression
            a = np.minimum(np.abs(lam[:, k]) / 5.0, 2.0) * 0.5 * cellw
            for s in (1, -1):
                ax.quiver(
                    px[ok],
                    py[ok],
                    s * vec[:, 0, k] * a,
                    s * vec[:, 1, k] * a,
                    color=col,
                    angles="xy",
                    scale_units="xy",
                    scale=1,
                    headwidth=0,
                    headlength=0,
                    headaxislength=0,
                    width=0.0015,
                    pivot="tail",
                )
    ax.set_title(
        f"case {par['case']}: deviatoric stress invariant, core principal axes "
        "(red extension, blue compression)"
    )
    ax.set_aspect("equal")
    ax.set_xlim(x0, x1)
    ax.set_ylim(0, LY)
    ax.set_xlabel(f"x (trench proxy at {xt:.2f})")
    fig.tight_layout()
    fig.savefig(out / "stress.png")
    plt.close(fig)
    return {"wi": wi, "eta": eta, "tII": tII, "xt": xt, "par": par, "t": data["t"]}


def case_figures(
    data: dict, cfg: dict, par: dict, out: Path, history: list[dict], R: list[dict], ss: dict | None
) -> dict:
    """All figures of one case and its ``panel.npz`` for the sweep figure (rank 0)."""
    panel = field_figures(data, cfg, par, out, history[-1]["trench_x"])
    np.savez(
        out / "panel.npz",
        wi=panel["wi"],
        eta=panel["eta"],
        tII=panel["tII"],
        xt=panel["xt"],
        t=panel["t"],
        par=json.dumps(par),
    )
    history_figures(history, R, ss, out, par)
    return panel


def redraw_case(out: Path) -> None:
    """Redraw a finished case's figures from its saved output (rank 0; no solve).

    Reads ``summary.json`` and ``particles_final.npz`` in ``out``.
    """
    s = json.loads((out / "summary.json").read_text())
    with np.load(out / "particles_final.npz") as f:
        data = {k: f[k] for k in f.files}
    data["t"] = float(data["t"])
    case_figures(
        data,
        s["parameters"],
        s["case_parameters"],
        out,
        s["history"],
        s["rates"],
        s["steady_state"],
    )


def history_figures(
    history: list[dict], R: list[dict], ss: dict | None, out: Path, par: dict
) -> None:
    """Write the tip depth (``tip_depth.png``) and the rates (``rates.png``) over time.

    Args:
        history: Per-record diagnostics (:func:`diagnostics`).
        R: :func:`rates` of ``history``.
        ss: The steady state (:func:`steady_state`), marked if not ``None``.
        out: The output folder.
        par: :func:`case_parameters` (for the title).
    """
    plt = _plt()
    t = np.array([h["t"] for h in history]) * T0_YR / 1e6
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=110)
    ax.plot(t, [h["tip_depth"] * KM0 for h in history], "k-")
    ax.axhline((1 - 0.5 * H_PLATE) * KM0, color="0.6", ls=":", lw=0.8)
    if ss:
        ax.axvline(ss["t"] * T0_YR / 1e6, color="r", ls="--", lw=0.8, label="steady state")
        ax.legend(fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("time [Myr]")
    ax.set_ylabel("slab tip depth [km]")
    ax.set_title(f"case {par['case']}")
    fig.tight_layout()
    fig.savefig(out / "tip_depth.png")
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=110)
    for k, lab in (
        ("v_subduction", "subduction $v_S$"),
        ("v_plate", "plate $v_P$"),
        ("v_trench", "trench retreat $v_T$"),
    ):
        ax.plot(t, [r[k] * CM_PER_YR for r in R], label=lab)
    if ss:
        ax.axvline(ss["t"] * T0_YR / 1e6, color="r", ls="--", lw=0.8)
    ax.set_xlabel("time [Myr]")
    ax.set_ylabel("rate [cm/yr]")
    ax.legend(fontsize=8)
    ax.set_title(f"case {par['case']}")
    fig.tight_layout()
    fig.savefig(out / "rates.png")
    plt.close(fig)


def sweep_figure(panels: list[dict], out: Path) -> None:
    """The six Weissenberg and stress panels stacked, shifted so the trenches align."""
    plt = _plt()
    for key, cmap, lab, fn in (
        ("wi", "viridis", "log10 Wi", "sweep_weissenberg.png"),
        ("tII", "magma", "tau_II / sigma0", "sweep_stress.png"),
    ):
        fig, axs = plt.subplots(
            len(panels), 1, figsize=(7.2, 1.75 * len(panels)), dpi=110, squeeze=False
        )
        ref = np.mean([p["xt"] for p in panels])
        for a, p in zip(axs[:, 0], panels):
            sh = ref - p["xt"]
            img = np.clip(p[key], -3, 1) if key == "wi" else p[key]
            im = a.imshow(
                img,
                origin="lower",
                extent=(sh, LX + sh, 0, LY),
                cmap=cmap,
                interpolation="nearest",
                vmin=-3 if key == "wi" else 0,
                vmax=1 if key == "wi" else None,
            )
            ny, nx = p["eta"].shape
            a.contour(
                (np.arange(nx) + 0.5) * LX / nx + sh,
                (np.arange(ny) + 0.5) * LY / ny,
                np.nan_to_num(p["eta"]),
                levels=[1.0, math.log10(6.3e3)],
                colors=["w", "k"],
                linewidths=0.6,
            )
            par = p["par"]
            a.set_title(
                f"({par['case']}) "
                + (
                    "viscous core"
                    if par["mu_pa"] is None
                    else f"mu = {par['mu_pa']:.2g} Pa, alpha = {par['alpha_kyr']:.4g} kyr"
                )
                + f", t = {p['t'] * T0_YR / 1e6:.3g} Myr",
                fontsize=8,
            )
            a.set_xlim(ref - 2.5, ref + 1.8)
            a.set_ylim(0, LY)
            a.set_aspect("equal")
            fig.colorbar(im, ax=a, label=lab, fraction=0.02)
        fig.tight_layout()
        fig.savefig(out / fn)
        plt.close(fig)


# %% [markdown]
# ## One case
#
# The time step is the Courant step (number 0.25) capped by ``dt_e``; the moving-window
# history (``tau_hat`` relaxed towards the current stress with weight ``dt/dt_e``) keeps
# one tensor per particle. Particles that an advection step would carry through a wall
# are clamped onto it (none is removed), and population control keeps ``n/2..2n`` per
# cell.


# %%
def run_case(case: str, cfg: dict, args, out: Path, comm=MPI.COMM_WORLD) -> dict:
    """Run one case to steady state (or the caps); write figures and summary.json."""
    par = case_parameters(case, args.mu)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    t0 = time.perf_counter()
    scene = Scene(comm, cfg, par, args, out, restart=args.restart)
    loop, sw = scene.loop, scene.swarm
    history: list[dict] = []
    if args.restart:
        if scene.restored is not None and "history" in scene.restored:
            history = scene.restored["history"]
        else:  # a checkpoint of --checkpoint-at before the history was saved with the state
            history = (
                json.loads((Path(args.restart) / "diagnostics.json").read_text())
                if comm.rank == 0
                else None
            )
            history = comm.bcast(history, root=0)
    n0 = sw.num_global if not args.restart else history[0]["num_particles"]
    window = args.window if args.window is not None else 5 * par["dt_e"]
    if not history:
        d0 = diagnostics(scene)
        d0["num_particles"] = n0
        history.append(d0)
    R = rates(history, window)
    every = args.output_every or max(1, cfg["max_steps"] // 10)
    ss = None
    bar = None
    if not args.no_progress and comm.rank == 0 and cfg["max_steps"] > 20:
        from tqdm import tqdm

        bar = tqdm(
            total=cfg["max_steps"],
            initial=loop.step_count,
            desc=f"subduction {case}",
            unit="step",
            leave=False,
        )
    log = None
    if comm.rank == 0:
        steps_log = out / "steps.jsonl"
        if args.restart and steps_log.exists():
            # a stopped run logged steps after its last checkpoint: they are redone
            lines = steps_log.read_text().splitlines()
            kept = [ln for ln in lines if ln and json.loads(ln)["step"] <= loop.step_count]
            steps_log.write_text("".join(ln + "\n" for ln in kept))
        log = open(steps_log, "a" if args.restart else "w")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # unconverged Picard steps are counted
        while loop.step_count < cfg["max_steps"] and loop.t < cfg["t_end"] * (1 - 1e-12):
            rec = loop.step()
            d = diagnostics(scene)
            d["num_particles"] = rec["num_particles"]
            history.append(d)
            R.append(rate_at(history, len(history) - 1, window))
            if log is not None:  # one line per step, to follow a long run
                log.write(
                    json.dumps(
                        {
                            **d,
                            **{k: rec[k] for k in ("dt", "picard_iterations", "picard_converged")},
                            "v_subduction": R[-1]["v_subduction"],
                            "v_trench": R[-1]["v_trench"],
                        }
                    )
                    + "\n"
                )
                log.flush()
            if loop.step_count % every == 0:
                loop.write()
            if bar is not None:
                bar.update()
                bar.set_postfix(
                    t=f"{loop.t:.4g}", tip=f"{d['tip_depth']:.3f}", picard=rec["picard_iterations"]
                )
            if loop.step_count == args.checkpoint_at or (
                args.checkpoint_every and loop.step_count % args.checkpoint_every == 0
            ):
                loop.checkpoint(out / "checkpoint", user_data={"history": history})
            ss = steady_state(history, R, window, args.rate_tol, only_last=True)
            if ss is not None:
                break
    if bar is not None:
        bar.close()
    if log is not None:
        log.close()
    if not loop.outputs or loop.outputs[-1]["step"] != loop.step_count:
        loop.write()
    loop.close()
    runtime = time.perf_counter() - t0
    bottom = slab_on_bottom(comm, sw.x, sw.fields["material"] != MANTLE, history[-1]["trench_x"])
    data = gather_particles(scene)
    panel = None
    if comm.rank == 0:
        data["t"] = loop.t
        # the plotted particle fields, so that the figures can be redrawn (--figures-only)
        np.savez_compressed(out / "particles_final.npz", xt=history[-1]["trench_x"], **data)
        if not args.no_figures:
            panel = case_figures(data, cfg, par, out, history, R, ss)
    recs = loop.records
    relo = {
        k: int(sum(r["relocation"][k] for r in recs))
        for k in ("moved", "migrated", "removed", "clamped")
    }
    timing = {
        k: float(sum(r[k] for r in recs))
        for k in (
            "time_solve",
            "time_advance",
            "time_advect",
            "time_population",
            "time_output",
            "wall_time",
        )
    }
    last = R[-1]
    summary = {
        "demo": "subduction",
        "case": case,
        "steps": loop.step_count,
        "t_end": loop.t,
        "t_end_myr": loop.t * T0_YR / 1e6,
        "steady_state": None
        if ss is None
        else {
            **{k: v for k, v in ss.items() if k != "index"},
            "t_myr": ss["t"] * T0_YR / 1e6,
            "v_subduction_cm_yr": ss["v_subduction"] * CM_PER_YR,
            "v_plate_cm_yr": ss["v_plate"] * CM_PER_YR,
            "v_trench_cm_yr": ss["v_trench"] * CM_PER_YR,
        },
        "reached_steady_state": ss is not None,
        "tip_depth_initial": history[0]["tip_depth"],
        "tip_depth_final": history[-1]["tip_depth"],
        "trench_x_initial": history[0]["trench_x"],
        "trench_x_final": history[-1]["trench_x"],
        "rates_final": last,
        "rates_final_cm_yr": {k: v * CM_PER_YR for k, v in last.items() if k != "t"},
        "slab_on_bottom": bottom,
        "wi_core_max": float(max(h["wi_core_max"] for h in history)),
        "wi_core_max_final": history[-1]["wi_core_max"],
        "tip_depth_curve": [[h["t"], h["tip_depth"]] for h in history],
        "history": history,
        "rates": R,
        "particles_initial": int(n0),
        "particles_final": int(sw.num_global),
        "population": dict(scene.pc.totals),
        "relocation": relo,
        "removed": int(relo["removed"]),
        "timing_s": timing,
        "loop": loop.summary(),
        "picard_iterations_per_step": float(np.mean([r["picard_iterations"] for r in recs]))
        if recs
        else 0.0,
        "picard_unconverged_steps": int(sum(not r["picard_converged"] for r in recs)),
        "runtime_s": runtime,
        "ranks": comm.size,
        "cells": int(scene.mesh.topology.index_map(2).size_global),
        "case_parameters": par,
        "parameters": {
            **{k: v for k, v in vars(args).items()},
            **cfg,
            "window": window,
            "materials": [m.__dict__ for m in scene.rheology.materials],
            "geometry": {
                "H": H_PLATE,
                "x_left": X_LEFT,
                "x_trench": X_TRENCH,
                "R": R_BEND,
                "bend_deg": BEND_DEG,
                "box": [LX, LY],
            },
        },
        "versions": versions(),
        "mpic_fenicsx": mpic_fenicsx.__version__,
    }
    if comm.rank == 0:
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
    summary["_panel"] = panel
    return summary


def assemble_sweep(base: Path, cases: list[str], comm=MPI.COMM_WORLD, figures: bool = True) -> dict:
    """Collective. Panel figures and a sweep summary from the cases' saved outputs.

    Reads each case's ``summary.json`` (and ``panel.npz`` for the figures), however the
    cases were run.
    """
    out = {
        "demo": "subduction",
        "sweep": {},
        "ranks": comm.size,
        "versions": versions(),
        "parameters": {"base": str(base), "cases": list(cases)},
    }
    if comm.rank == 0:
        panels = []
        out["missing"] = [c for c in cases if not (base / c / "summary.json").exists()]
        for c in [c for c in cases if c not in out["missing"]]:
            s = json.loads((base / c / "summary.json").read_text())
            out["sweep"][c] = {
                k: s[k]
                for k in (
                    "steps",
                    "t_end",
                    "t_end_myr",
                    "reached_steady_state",
                    "steady_state",
                    "tip_depth_final",
                    "trench_x_initial",
                    "trench_x_final",
                    "rates_final_cm_yr",
                    "wi_core_max",
                    "runtime_s",
                    "ranks",
                    "cells",
                    "particles_initial",
                )
            }
            out["sweep"][c]["slab_on_bottom"] = s.get("slab_on_bottom")
            if figures and (base / c / "panel.npz").exists():
                with np.load(base / c / "panel.npz") as f:
                    panels.append(
                        {
                            "wi": f["wi"],
                            "eta": f["eta"],
                            "tII": f["tII"],
                            "xt": float(f["xt"]),
                            "t": float(f["t"]),
                            "par": json.loads(str(f["par"])),
                        }
                    )
        if panels:
            sweep_figure(panels, base)
        (base / "summary.json").write_text(json.dumps(out, indent=1))
    return comm.bcast(out, root=0)


def run_sweep(cases: list[str], cfg: dict, args, base: Path, comm=MPI.COMM_WORLD) -> dict:
    """Collective. Run the cases on ``args.groups`` sub-communicators at once.

    The groups are contiguous blocks of ranks; group ``g`` runs cases ``g, g + groups,
    ...``; then :func:`assemble_sweep`.
    """
    g = args.groups
    if isinstance(g, bool) or not isinstance(g, int) or not 1 <= g <= comm.size:
        raise ValueError(
            f"--groups {g!r}: need an int with 1 <= groups <= the number of ranks ({comm.size})"
        )
    color = comm.rank * g // comm.size
    sub = comm.Split(color, comm.rank) if g > 1 else comm
    try:
        for c in cases[color::g]:
            run_case(c, cfg, args, base / c, sub)
    finally:
        if sub is not comm:
            sub.Free()
    comm.barrier()
    return assemble_sweep(base, cases, comm, figures=not args.no_figures)


# %% [markdown]
# ## The run


# %%
def main(argv=None) -> dict:
    """Collective. Run one case or the sweep (or redraw their figures); return the summary."""
    args = parse(argv)
    comm = MPI.COMM_WORLD
    cfg = dict(SIZES[args.size])
    for k in ("nx", "ny", "max_steps", "t_end", "solver"):
        v = getattr(args, k)
        if v is not None:
            cfg[k] = v
    if args.per_cell is not None:
        cfg["per_cell"] = args.per_cell
    base = Path(args.output)
    if args.sweep:
        cases = (
            sorted(CASES)
            if args.cases is None
            else [c.strip() for c in args.cases.split(",") if c.strip()]
        )
        bad = [c for c in cases if c not in CASES]
        if bad or not cases:
            raise ValueError(
                f"--cases {args.cases!r}: expected a comma-separated subset of "
                f"{','.join(sorted(CASES))}"
            )
        if args.figures_only and comm.rank == 0:
            for c in cases:
                if (base / c / "particles_final.npz").exists():
                    redraw_case(base / c)
        if args.assemble or args.figures_only:
            summary = assemble_sweep(base, cases, comm)
        else:
            summary = run_sweep(cases, cfg, args, base, comm)
        if comm.rank == 0:
            print(
                json.dumps(
                    {
                        c: {
                            k: v.get(k)
                            for k in (
                                "steps",
                                "t_end",
                                "reached_steady_state",
                                "tip_depth_final",
                                "wi_core_max",
                                "runtime_s",
                                "rates_final_cm_yr",
                                "picard_unconverged_steps",
                            )
                        }
                        for c, v in summary["sweep"].items()
                    }
                )
            )
        return summary
    if args.figures_only:
        if comm.rank == 0:
            redraw_case(base / args.case)
        comm.barrier()
        return json.loads((base / args.case / "summary.json").read_text())
    summary = run_case(args.case, cfg, args, base / args.case, comm)
    summary.pop("_panel")
    if comm.rank == 0:  # the run's summary also at the top of the output folder
        (base / "summary.json").write_text(json.dumps(summary, indent=1))
        print(
            json.dumps(
                {
                    k: summary[k]
                    for k in (
                        "case",
                        "steps",
                        "t_end",
                        "reached_steady_state",
                        "tip_depth_final",
                        "wi_core_max",
                        "runtime_s",
                        "rates_final_cm_yr",
                        "picard_unconverged_steps",
                    )
                }
            )
        )
    return summary


if __name__ == "__main__":
    os.environ.setdefault("MPLBACKEND", "Agg")
    main()
