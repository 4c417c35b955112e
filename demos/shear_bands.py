# ---
# jupyter:
#   jupytext:
#     formats: py:percent
# ---

# %% [markdown]
# # Shear bands in a strain-softening viscoelastic-plastic layer (paper §5.1, Fig. 3)
#
# A 2D layer of strain-softening viscoelastic-plastic material is sheared in a box of
# 8 × 2, periodic in x, with a mean velocity gradient of 1 (the top wall moves at +1, the
# bottom wall at −1). As in Asgari & Moresi §5.1:
#
# * the **sample** has viscosity 100, elastic shear modulus 10⁶, cohesion 50 with 20 %
#   cohesion softening (linear, over a plastic strain of 1) and a constant friction
#   coefficient 0.3 (yield stress ``tau_y = C(eps_p) + 0.3 p``), so it yields in the
#   first steps (the viscous stress 2·100·½ = 100 exceeds the cohesion 50);
# * it is held between two **viscous plates** (viscosity 10⁴) with **teeth**, which stop
#   the bands from simply following the plate boundaries;
# * a small **plug of non-softening** sample material sits at each end (around the
#   wrap-around boundary x = 0 ≡ 8), so that bands do not communicate across it;
# * randomly distributed **weak seeds** (seeded RNG): discs of sample material that start
#   fully softened (plastic strain 1, cohesion 40);
# * light **marker stripes**, initially vertical (an ``int32`` particle field), record
#   the deformation.
#
# The particles are the integration points of the P2-P1 Stokes assembly (triangles, four
# per square, 16 random particles per triangle with ``moment:1`` weights: these
# integrate ``grad v`` of P2 exactly, so a homogeneous box shears exactly; 9 particles
# per Q2 quadrilateral do not, see ``docs/shear_bands.md``); every particle
# carries its material index, stress history (Maxwell, Jaumann-rotated), plastic strain
# and stripe. The time loop (:class:`mpic_fenicsx.solvers.timestepping.TimeLoop`) solves
# Stokes with Picard iterations on the particle viscosity, advances the stress history
# and the plastic strain, advects the particles (RK2, wrapped in x) and keeps 12-32
# particles per cell.
#
# Output at applied strains 0.6 %, 3 %, 33 %, 66 %, 100 % and 130 % (those the chosen
# size reaches): strain rate (log colour scale), plastic strain with the marker stripes,
# and the orientation of the bands (histogram of the ridge directions of the strain-rate
# field, from its Hessian). Everything goes to ``output/shear_bands/``.
#
# Run with ``mpiexec -n 2 python demos/shear_bands.py [--size tiny|small|medium|paper]``.
# ``--checkpoint-every N`` writes ``OUTPUT/checkpoint`` every N steps and ``--restart
# DIR`` continues from one (``docs/shear_bands.md``). The sample's viscosity is floored
# at ``--eta-min 1`` (1 % of its viscosity): the tooth corners put the sample in tension
# (``p`` down to −1486 in the second Picard iterate at 256 × 64), where the yield stress
# ``max(C + 0.3 p, 0)`` and with it ``eta_eff`` vanish; without the floor 2602 particles
# had ``eta_eff = 0`` there and both solvers met a singular matrix. ``tiny`` never
# comes below 2.5, so the floor leaves it unchanged.
# ``--nonlinear newton --eta-vp 2`` solves every step with Newton (three Picard
# iterations first, line search, relative residual 1e-8) on the sample regularised by a
# viscoplastic dashpot of viscosity 2 (Duretz et al. 2019; ``docs/theory_stokes.md``);
# the ideally plastic default (``--eta-vp 0``) is a problem on which Newton stalls.
# Every step that ends at its nonlinear iteration limit is counted in the summary
# (``picard_unconverged_steps``).

# %%
"""Shear bands in a strain-softening viscoelastic-plastic layer (paper §5.1, Fig. 3)."""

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
from mpic_fenicsx.solvers.bcs import periodic_x, simple_shear
from mpic_fenicsx.solvers.stokes import StokesSolver
from mpic_fenicsx.solvers.timestepping import TimeLoop, restart_swarm

LX, LY = 8.0, 2.0
SNAPSHOT_STRAINS = (0.006, 0.03, 0.33, 0.66, 1.0, 1.3)
SIZES = {
    # squares in x and y (each cut into 4 triangles), particles per triangle, largest time
    # step (= strain step), final strain
    "tiny": {
        "nx": 32,
        "ny": 8,
        "per_cell": 16,
        "dt_max": 0.003,
        "strain": 0.03,
        "solver": "direct",
    },
    "small": {
        "nx": 96,
        "ny": 24,
        "per_cell": 16,
        "dt_max": 0.003,
        "strain": 0.04,
        "solver": "direct",
    },
    "medium": {
        "nx": 256,
        "ny": 64,
        "per_cell": 16,
        "dt_max": 0.003,
        "strain": 1.0,
        "solver": "direct",
    },
    "paper": {
        "nx": 1024,
        "ny": 256,
        "per_cell": 16,
        "dt_max": 0.002,
        "strain": 1.3,
        "solver": "direct",
    },
}
# MUMPS at every size: measured by ``benchmarks/scene_solvers.py`` on the first step's
# yielded viscosity field (1 rank), the fieldsplit solver (Schur complement with the
# cell-mean 1/eta pressure mass, GMRES + GAMG on the velocity) converges (33-47 FGMRES
# iterations, no capped inner solve, the MUMPS answer to 1e-4 in u) but takes 6 x
# (tiny), 27 x (small) and 26 x (medium) the time of a MUMPS solve: no crossover up to
# `medium` (``docs/shear_bands.md``, "Solver"). ``--solver fieldsplit`` selects it.


def parse(argv=None) -> argparse.Namespace:
    """Parse the command line (size, strain, seeds, solver and nonlinear options, output)."""
    p = argparse.ArgumentParser(
        description="Shear bands in a strain-softening VEP layer (paper §5.1)"
    )
    p.add_argument("--size", choices=sorted(SIZES), default="small")
    p.add_argument(
        "--strain", type=float, default=None, help="final applied strain (default per size)"
    )
    p.add_argument(
        "--seed", type=int, default=2, help="seed of the particles, weak seeds, population control"
    )
    p.add_argument(
        "--seed-fraction",
        type=float,
        default=0.04,
        help="area fraction of the sample in weak seeds",
    )
    p.add_argument("--plate-viscosity", type=float, default=1e4)
    p.add_argument("--solver", choices=["direct", "fieldsplit"], default=None)
    p.add_argument("--courant", type=float, default=0.25)
    p.add_argument("--picard-rtol", type=float, default=1e-2)
    p.add_argument("--picard-max-it", type=int, default=15)
    p.add_argument(
        "--picard-acceleration",
        choices=["none", "anderson"],
        default="none",
        help="Anderson acceleration of the Picard iterations (TimeLoop picard_acceleration)",
    )
    p.add_argument("--anderson-depth", type=int, default=2)
    p.add_argument(
        "--nonlinear",
        choices=["picard", "newton"],
        default="picard",
        help="nonlinear solver of each step (newton: consistent tangent, 3 Picard iterations "
        "first, line search, relative residual 1e-8)",
    )
    p.add_argument(
        "--eta-vp",
        type=float,
        default=0.0,
        help="viscoplastic (Kelvin) regularisation viscosity of the sample (0: ideally plastic)",
    )
    p.add_argument(
        "--eta-min",
        type=float,
        default=1.0,
        help="viscosity floor of the sample (1 %% of its viscosity; 0: none)",
    )
    p.add_argument(
        "--snapshots",
        type=lambda t: tuple(float(v) for v in t.split(",")),
        default=SNAPSHOT_STRAINS,
        help="comma-separated applied strains of the snapshots (default 0.006,0.03,0.33,...)",
    )
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=0,
        help="write OUTPUT/checkpoint every this many steps (0: never)",
    )
    p.add_argument(
        "--restart", default=None, help="continue from a checkpoint directory of this demo"
    )
    p.add_argument("--output", default="output/shear_bands")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if not (args.eta_min >= 0 and math.isfinite(args.eta_min)):
        raise ValueError(f"--eta-min={args.eta_min} must be finite and >= 0")
    if args.checkpoint_every < 0:
        raise ValueError(f"--checkpoint-every={args.checkpoint_every} must be >= 0")
    if any(not (0 < v < math.inf) for v in args.snapshots):
        raise ValueError(f"--snapshots={args.snapshots}: strains must be positive and finite")
    return args


# %% [markdown]
# ## Geometry of the scene
#
# Plates of thickness 0.2 at the bottom and top; teeth of height 0.15 and width 0.25 every
# 1.0 along x (the top teeth shifted by half a period); plugs of width
# ``max(0.25, 2 h)`` centred on x = 0 ≡ 8. Seeds are discs of radius ``max(0.75 h, 0.02)``
# at uniformly random centres inside the sample, covering 4 % of its area.


# %%
PLATE, TOOTH_H, TOOTH_W, TOOTH_P = 0.2, 0.15, 0.25, 1.0


def plate_mask(x: np.ndarray) -> np.ndarray:
    """True inside the plates and their teeth."""
    X, Y = x[:, 0], x[:, 1]
    bot = Y < PLATE
    top = Y > LY - PLATE
    tb = (np.mod(X, TOOTH_P) < TOOTH_W) & (Y < PLATE + TOOTH_H)
    tt = (np.mod(X + TOOTH_P / 2, TOOTH_P) < TOOTH_W) & (Y > LY - PLATE - TOOTH_H)
    return bot | top | tb | tt


def materials(plate_viscosity: float, eta_vp: float = 0.0, eta_min: float = 0.0) -> list[Material]:
    """The three materials: softening sample, non-softening plug, viscous plate.

    Args:
        plate_viscosity: The viscosity of the plates and their teeth.
        eta_vp: The viscoplastic regularisation viscosity of sample and plug (0: ideally
            plastic).
        eta_min: The viscosity floor of sample and plug.

    Returns:
        ``[sample, plug, plate]``, indexed by the particle field ``material``.
    """
    sample = dict(
        eta=100.0,
        mu=1e6,
        cohesion=50.0,
        friction=0.3,
        eps_0=0.0,
        eps_1=1.0,
        eta_vp=eta_vp,
        eta_min=eta_min,
    )
    return [
        Material("sample", softening=0.2, **sample),
        Material("plug", softening=0.0, **sample),
        Material("plate", eta=plate_viscosity),
    ]


def make_mesh(comm, cfg):
    """P2-P1 triangles, four per square ("crossed": no preferred diagonal direction)."""
    return dolfinx.mesh.create_rectangle(
        comm,
        [[0.0, 0.0], [LX, LY]],
        [cfg["nx"], cfg["ny"]],
        dolfinx.mesh.CellType.triangle,
        diagonal=dolfinx.mesh.DiagonalType.crossed,
    )


def build_scene(mesh, args, cfg, h: float, restart: str | None = None):
    """Swarm with material, stripe and initial plastic strain (or the swarm of ``restart``)."""
    rheology = Rheology(materials(args.plate_viscosity, args.eta_vp, args.eta_min))
    plug_w = max(0.25, 2 * h)
    area = LX * (LY - 2 * (PLATE + TOOTH_H))
    r = max(0.75 * h, 0.02)
    n_seeds = max(4, round(args.seed_fraction * area / (math.pi * r * r)))
    scene = {"n_seeds": n_seeds, "seed_radius": r, "plug_width": plug_w}
    if restart is not None:
        sw = restart_swarm(restart, mesh)
        sw.set_weights("moment:1")  # the weight scheme is not part of the checkpoint
        return sw, rheology, scene
    sw = Swarm.fill(mesh, cfg["per_cell"], layout="random", seed=args.seed)
    sw.set_weights("moment:1")
    sw.add_field("material", dtype=np.int32)
    sw.add_field("stripe", dtype=np.int32)
    x = sw.x
    mat = np.zeros(len(x), np.int32)
    mat[(x[:, 0] < plug_w / 2) | (x[:, 0] > LX - plug_w / 2)] = 1
    mat[plate_mask(x)] = 2
    sw.fields["material"][:] = mat
    sw.fields["stripe"][:] = (np.mod(x[:, 0], 0.5) < 0.125).astype(np.int32)
    fields = rheology.allocate(sw)
    # weak seeds: the same centres on every rank (one seeded generator)
    rng = np.random.default_rng(args.seed)
    cx = rng.uniform(plug_w, LX - plug_w, n_seeds)
    cy = rng.uniform(PLATE + TOOTH_H, LY - PLATE - TOOTH_H, n_seeds)
    d2 = (x[:, 0, None] - cx[None]) ** 2 + (x[:, 1, None] - cy[None]) ** 2
    weak = (d2.min(axis=1) < r * r) & (mat == 0)
    fields["plastic_strain"][:] = np.where(weak, 1.0, 0.0)
    return sw, rheology, scene


def make_solver(swarm, cfg) -> StokesSolver:
    """The scene's Stokes solver: simple shear between the walls, periodic in x.

    The walls at +-LY/2 move so that the mean velocity gradient is 1.
    """
    bcs = [simple_shear(LY / 2), periodic_x()]
    return StokesSolver(swarm, bcs, elements="P2-P1", solver=cfg["solver"])


# %% [markdown]
# The elastic time step equals the largest time step (``mu dt_e / eta = 10^6 · dt /
# 100 >= 20``: the sample is nearly viscous before yielding, as in the paper). The
# Courant number is small because the bands localise the velocity jumps.


# %%
def make_loop(solver: StokesSolver, rheology: Rheology, args, cfg, **options) -> TimeLoop:
    """The scene's time loop from the parsed options.

    ``options`` add to or override the TimeLoop arguments (population control, output,
    progress).
    """
    kw = dict(
        courant=args.courant,
        dt_max=cfg["dt_max"],
        dt_e=cfg["dt_max"],
        order=2,
        # a particle that an RK stage carries across a wall stays in the box
        relocate_policy="clamp",
        picard_rtol=args.picard_rtol,
        picard_max_it=args.picard_max_it,
        picard_acceleration=args.picard_acceleration,
        anderson_depth=args.anderson_depth,
        nonlinear=args.nonlinear,
        progress=False,
    )
    kw.update(options)
    return TimeLoop(solver, rheology, **kw)


# %% [markdown]
# ## Band orientation
#
# Rank 0 bins the particles' strain-rate invariant ``edot_II = sqrt(½ D':D')`` onto a
# pixel grid of half the cell size (the log of the mean per pixel, lightly smoothed). Bands
# are ridges of this image (smoothed over one cell): where the Hessian has a strongly
# negative eigenvalue ``λ1 < 0, |λ1| > |λ2|``, the ridge runs along the eigenvector of
# ``λ2``. The ridge angles from the horizontal (counter-clockwise positive, folded into
# (−90°, 90°]) of the pixels in the top 20 % of strain rate inside the sample (plates,
# teeth and plugs excluded) are histogrammed with weights ``|λ1|`` (ridge sharpness); the
# dominant angles are the two largest peaks of the (5°-smoothed, 180°-periodic) histogram
# at least 20° apart.


# %%
def _smooth(img: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian filter, periodic in x (axis 1), reflecting in y."""
    r = max(1, int(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    out = sum(w * np.roll(img, s, axis=1) for s, w in zip(range(-r, r + 1), k))
    pad = np.pad(out, ((r, r), (0, 0)), mode="reflect")
    return sum(w * pad[r + s : r + s + img.shape[0]] for s, w in zip(range(-r, r + 1), k))


def pixel_images(x, values: dict, nx: int, ny: int) -> dict:
    """Mean of each value per pixel (empty pixels: nearest filled pixel along x)."""
    ix = np.clip((x[:, 0] / LX * nx).astype(int), 0, nx - 1)
    iy = np.clip((x[:, 1] / LY * ny).astype(int), 0, ny - 1)
    flat = iy * nx + ix
    cnt = np.bincount(flat, minlength=nx * ny)
    out = {}
    for k, v in values.items():
        s = np.bincount(flat, weights=v, minlength=nx * ny)
        img = np.where(cnt > 0, s / np.maximum(cnt, 1), np.nan).reshape(ny, nx)
        for _ in range(4):  # fill holes from neighbours
            holes = np.isnan(img)
            if not holes.any():
                break
            nb = np.nanmean(
                np.stack(
                    [
                        np.roll(img, 1, 1),
                        np.roll(img, -1, 1),
                        np.roll(img, 1, 0),
                        np.roll(img, -1, 0),
                    ]
                ),
                axis=0,
            )
            img[holes] = nb[holes]
        out[k] = np.nan_to_num(img, nan=float(np.nanmean(img)))
    return out


def band_angles(
    edot_img: np.ndarray, mask: np.ndarray, dx: float, dy: float, quantile: float = 0.8
) -> dict:
    """Histogram of the ridge directions of the strain-rate image, and its dominant angles.

    Args:
        edot_img: The strain-rate invariant per pixel (rows along y).
        mask: The pixels of the sample (plates, teeth and plugs excluded).
        dx: The pixel width.
        dy: The pixel height.
        quantile: Only pixels above this quantile of the sample's strain rate count.

    Returns:
        The two dominant angles (degrees from the horizontal, counter-clockwise
        positive), the mean angle and the weight fraction of ridges within 30° of the
        horizontal, the number of ridge pixels, and the histogram with its bin centres.
    """
    f = _smooth(np.log10(np.maximum(edot_img, 1e-12)), 2.0)  # one cell (two pixels)
    fy, fx = np.gradient(f, dy, dx)
    fyy, fyx = np.gradient(fy, dy, dx)
    fxy, fxx = np.gradient(fx, dy, dx)
    hxy = 0.5 * (fxy + fyx)
    tr, det = fxx + fyy, fxx * fyy - hxy**2
    disc = np.sqrt(np.maximum(0.25 * tr**2 - det, 0.0))
    l1, l2 = 0.5 * tr - disc, 0.5 * tr + disc  # l1 <= l2
    # eigenvector of l2 (along the ridge): (hxy, l2 - fxx) or (l2 - fyy, hxy)
    vx = np.where(np.abs(hxy) > 1e-14, hxy, np.where(fxx >= fyy, 1.0, 0.0))
    vy = np.where(np.abs(hxy) > 1e-14, l2 - fxx, np.where(fxx >= fyy, 0.0, 1.0))
    theta = np.degrees(np.arctan2(vy, vx))
    theta = np.where(theta > 90, theta - 180, np.where(theta <= -90, theta + 180, theta))
    thr = np.quantile(edot_img[mask], quantile) if mask.any() else np.inf
    sel = mask & (edot_img >= thr) & (l1 < 0) & (np.abs(l1) > np.abs(l2))
    w = np.abs(l1[sel])
    bins = np.arange(-90, 91, 2.5)
    hist, _ = np.histogram(theta[sel], bins=bins, weights=w)
    hist = hist / hist.sum() if hist.sum() > 0 else hist.astype(float)
    centres = 0.5 * (bins[1:] + bins[:-1])
    # 180-periodic smoothing (5 degrees) and peak picking
    k = np.exp(-0.5 * (np.arange(-4, 5) * 2.5 / 5.0) ** 2)
    hs = sum(kk * np.roll(hist, s) for s, kk in zip(range(-4, 5), k))
    order = np.argsort(hs)[::-1]
    peaks = []
    for i in order:
        is_max = hs[i] >= hs[(i - 1) % len(hs)] and hs[i] >= hs[(i + 1) % len(hs)]
        far = all(min(abs(centres[i] - p), 180 - abs(centres[i] - p)) >= 20 for p in peaks)
        if is_max and far and hs[i] > 0:
            peaks.append(float(centres[i]))
        if len(peaks) == 2:
            break
    low = theta[sel][np.abs(theta[sel]) < 30]
    wl = w[np.abs(theta[sel]) < 30]
    return {
        "dominant_angles_deg": peaks,
        "mean_low_angle_deg": float(np.average(low, weights=wl)) if wl.sum() > 0 else None,
        "fraction_near_horizontal": float(wl.sum() / w.sum()) if w.sum() > 0 else 0.0,
        "ridge_pixels": int(sel.sum()),
        "hist": hist.tolist(),
        "bin_centres": centres.tolist(),
    }


# %% [markdown]
# ## Pictures
#
# Strain rate on a logarithmic colour scale from 0.01 (light blue) to 5 (dark red), as in
# the paper's Fig. 3a,b; plastic strain with the marker stripes (dark where the plastic
# strain reaches 1, the end of softening), as in Fig. 3c,d; the plates in grey.


# %%
def snapshot(loop: TimeLoop, out: Path, cfg: dict, store: list, tag_strain: float) -> None:
    """Collective. Record the band angles and draw strain rate and plastic strain (rank 0).

    Args:
        loop: The time loop at an output time.
        out: The output folder of the PNG.
        cfg: The size parameters (``nx``, ``ny``: pixels are half a square).
        store: Rank 0 appends the snapshot's statistics to it.
        tag_strain: The applied strain this snapshot stands for.
    """
    sw = loop.swarm
    comm = sw.comm
    D, _, _ = loop.particle_state()
    e = invariant_II(D) if len(D) else np.zeros(0)
    parts = comm.gather(
        (sw.x, e, sw.fields["plastic_strain"], sw.fields["stripe"], sw.fields["material"]), root=0
    )
    eps_max = comm.allreduce(
        float(sw.fields["plastic_strain"].max()) if sw.num_local else 0.0, op=MPI.MAX
    )
    from mpic_fenicsx.quadrature.weights import weight_report

    fallbacks = int(weight_report(sw).get("fallbacks", 0))
    if comm.rank != 0:
        return
    x = np.concatenate([p[0] for p in parts])
    imgs = pixel_images(
        x,
        {
            "edot": np.concatenate([p[1] for p in parts]),
            "eps": np.concatenate([p[2] for p in parts]),
            "stripe": np.concatenate([p[3] for p in parts]).astype(float),
            "plate": (np.concatenate([p[4] for p in parts]) == 2).astype(float),
            "plug": (np.concatenate([p[4] for p in parts]) == 1).astype(float),
        },
        2 * cfg["nx"],
        2 * cfg["ny"],
    )
    ny, nx = imgs["edot"].shape
    yc = (np.arange(ny) + 0.5) * LY / ny
    sample_rows = (yc > PLATE + TOOTH_H) & (yc < LY - PLATE - TOOTH_H)
    mask = (imgs["plate"] < 0.5) & (imgs["plug"] < 0.5) & sample_rows[:, None]
    ang = band_angles(imgs["edot"], mask, LX / nx, LY / ny)
    edot_s = imgs["edot"][mask]
    store.append(
        {
            "strain": tag_strain,
            "t": loop.t,
            "max_plastic_strain": eps_max,
            "angles": ang,
            "weight_fallbacks": fallbacks,
            "edot_sample_mean": float(edot_s.mean()) if edot_s.size else 0.0,
            "edot_sample_p99": float(np.quantile(edot_s, 0.99)) if edot_s.size else 0.0,
        }
    )

    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    fig, axs = plt.subplots(2, 1, figsize=(10, 5.6), dpi=110)
    ext = (0, LX, 0, LY)
    im = axs[0].imshow(
        np.clip(imgs["edot"], 0.01, 5.0),
        origin="lower",
        extent=ext,
        cmap="RdYlBu_r",
        norm=LogNorm(0.01, 5.0),
        interpolation="nearest",
    )
    fig.colorbar(im, ax=axs[0], label="strain rate $\\dot\\varepsilon_{II}$", fraction=0.02)
    axs[0].set_title(f"strain rate at applied strain {100 * tag_strain:.3g} %")
    base = 0.55 + 0.35 * imgs["stripe"]  # light stripes on a mid background
    dark = np.clip(imgs["eps"], 0, 1)
    rgb = np.stack(
        [base * (1 - 0.85 * dark), base * (1 - 0.8 * dark), base * (0.85 - 0.7 * dark)], axis=-1
    )
    rgb[imgs["plate"] > 0.5] = (0.35, 0.35, 0.4)
    axs[1].imshow(np.clip(rgb, 0, 1), origin="lower", extent=ext, interpolation="nearest")
    axs[1].set_title(
        f"plastic strain (dark at 1) and marker stripes; max plastic strain {eps_max:.3g}"
    )
    sm = plt.cm.ScalarMappable(cmap="Greys", norm=mpl.colors.Normalize(0, 1))
    fig.colorbar(sm, ax=axs[1], label="plastic strain", fraction=0.02)
    for a in axs:
        a.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(out / f"snapshot_{100 * tag_strain:06.2f}pct.png")
    plt.close(fig)


def angle_figure(store: list, path: Path) -> None:
    """Plot the band-angle histograms of the snapshots, with the Coulomb and Roscoe angles."""
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=110)
    for s in store:
        a = s["angles"]
        ax.plot(a["bin_centres"], a["hist"], label=f"{100 * s['strain']:.3g} %")
    for v, lab in ((-math.degrees(math.asin(0.3)) / 2, "Coulomb"), (0.0, "Roscoe")):
        ax.axvline(v, color="k", ls=":", lw=0.8)
        ax.text(v, ax.get_ylim()[1] * 0.95, lab, fontsize=7, rotation=90, va="top")
    ax.set_xlabel("band angle from horizontal [deg] (counter-clockwise +)")
    ax.set_ylabel("weighted fraction")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# %% [markdown]
# ## The run


# %%
def main(argv=None) -> dict:
    """Collective. Run the demo, write the snapshots and ``summary.json``, return the summary."""
    args = parse(argv)
    comm = MPI.COMM_WORLD
    cfg = dict(SIZES[args.size])
    if args.solver:
        cfg["solver"] = args.solver
    strain_end = float(args.strain if args.strain is not None else cfg["strain"])
    out = Path(args.output)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    t0 = time.perf_counter()

    mesh = make_mesh(comm, cfg)
    h = LX / cfg["nx"]
    swarm, rheology, scene = build_scene(mesh, args, cfg, h, restart=args.restart)
    n0 = swarm.num_global
    store: list = []  # the snapshots so far (rank 0's are the store)
    solver = make_solver(swarm, cfg)
    pc = PopulationControl(cfg["per_cell"] * 3 // 4, 2 * cfg["per_cell"], seed=args.seed)
    snaps = sorted(s for s in args.snapshots if s <= strain_end * (1 + 1e-9))

    def on_output(loop):
        near = [s for s in snaps if abs(s - loop.t) <= 1e-9 * max(1.0, s)]
        if near:
            snapshot(loop, out, cfg, store, near[0])
            if comm.rank == 0:  # what a run stopped before its end has measured so far
                (out / "snapshots_partial.json").write_text(json.dumps(store))

    def checkpoint(loop):
        # rank 0 holds the snapshots; the state is saved with the loop's, in one commit
        state = {"snapshots": store, "particles_initial": n0} if comm.rank == 0 else None
        loop.checkpoint(out / "checkpoint", user_data=state)

    loop = make_loop(
        solver,
        rheology,
        args,
        cfg,
        population=pc,
        output=out,
        output_times=snaps,
        on_output=[on_output],
        progress=not args.no_progress,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # unconverged Picard steps are counted
        if args.restart is not None:
            demo_state = loop.restore(args.restart)
            if demo_state is None:  # written before the state was saved with the loop's
                demo_state = comm.bcast(
                    json.loads((Path(args.restart) / "shear_bands.json").read_text())
                    if comm.rank == 0
                    else None,
                    root=0,
                )
            store = demo_state["snapshots"] if comm.rank == 0 else []
            n0 = demo_state["particles_initial"]
        if args.checkpoint_every:
            while loop.run(t_end=strain_end, steps=args.checkpoint_every, desc="shear_bands"):
                checkpoint(loop)
        else:
            loop.run(t_end=strain_end, desc="shear_bands")
    loop.close()
    runtime = time.perf_counter() - t0

    # %% [markdown]
    # ## Summary
    #
    # Per snapshot: the applied strain, the dominant band angles, the largest plastic
    # strain, and the Picard/Krylov iterations and wall time per step since the previous
    # snapshot.

    # %%
    R = loop.records
    store = comm.bcast(store, root=0)
    snapshots = []
    prev_t = 0.0
    for s in store:
        rs = [r for r in R if prev_t - 1e-12 < r["t"] <= s["t"] + 1e-12]
        prev_t = s["t"]
        snapshots.append(
            {
                "strain": s["strain"],
                "step": next((r["step"] for r in R if abs(r["t"] - s["t"]) < 1e-12), None),
                "dominant_angles_deg": s["angles"]["dominant_angles_deg"],
                "mean_low_angle_deg": s["angles"]["mean_low_angle_deg"],
                "fraction_near_horizontal": s["angles"]["fraction_near_horizontal"],
                "ridge_pixels": s["angles"]["ridge_pixels"],
                "max_plastic_strain": s["max_plastic_strain"],
                "weight_fallbacks": s["weight_fallbacks"],
                "edot_sample_mean": s["edot_sample_mean"],
                "edot_sample_p99": s["edot_sample_p99"],
                "picard_iterations_per_step": float(np.mean([r["picard_iterations"] for r in rs]))
                if rs
                else 0.0,
                "krylov_iterations_per_step": float(
                    np.mean([r["ksp_iterations_total"] for r in rs])
                )
                if rs
                else 0.0,
                "picard_unconverged_steps": int(sum(not r["picard_converged"] for r in rs)),
                "time_per_step_s": float(np.mean([r["wall_time"] for r in rs])) if rs else 0.0,
                "hist": s["angles"]["hist"],
            }
        )
    if comm.rank == 0 and store:
        angle_figure(store, out / "band_angles.png")
    phi = math.degrees(math.asin(0.3))
    summary = {
        "demo": "shear_bands",
        "snapshots": snapshots,
        "bin_centres_deg": store[0]["angles"]["bin_centres"] if store else [],
        "strain_end": loop.t,
        "steps": loop.step_count,
        "loop": loop.summary(),
        # every step whose nonlinear iteration ended at its limit (also those after the
        # last snapshot, which no snapshot row counts)
        "nonlinear_unconverged_steps": [int(r["step"]) for r in R if not r["picard_converged"]],
        "particles_initial": n0,
        "particles_final": int(swarm.num_global),
        "population": dict(pc.totals),
        "removed": int(swarm.removed_total),
        "clamped": int(sum(r["relocation"]["clamped"] for r in loop.records)),
        "reference_angles_deg": {
            "friction_angle_asin_0.3": phi,
            "coulomb_from_horizontal": -phi / 2,
            "roscoe_from_horizontal_psi0": 0.0,
            "paper_onset": [5.0, 85.0],
            "paper_3pct": 10.0,
        },
        "runtime_s": runtime,
        "ranks": comm.size,
        "parameters": {
            **{k: v for k, v in vars(args).items()},
            **cfg,
            **scene,
            "strain_end": strain_end,
            "cells": int(mesh.topology.index_map(2).size_global),
            "wall_velocity": LY / 2,
            "materials": [m.__dict__ for m in rheology.materials],
            "geometry": {
                "plate": PLATE,
                "tooth_height": TOOTH_H,
                "tooth_width": TOOTH_W,
                "tooth_period": TOOTH_P,
            },
        },
        "seeds": {"fill": args.seed, "weak_seeds": args.seed, "population": args.seed},
        "versions": versions(),
        "mpic_fenicsx": mpic_fenicsx.__version__,
    }
    if comm.rank == 0:
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
        print(
            json.dumps(
                {
                    "steps": summary["steps"],
                    "runtime_s": runtime,
                    "nonlinear_unconverged_steps": summary["nonlinear_unconverged_steps"],
                    "snapshots": [
                        {
                            k: s[k]
                            for k in (
                                "strain",
                                "dominant_angles_deg",
                                "max_plastic_strain",
                                "picard_iterations_per_step",
                                "krylov_iterations_per_step",
                                "picard_unconverged_steps",
                                "time_per_step_s",
                            )
                        }
                        for s in snapshots
                    ],
                }
            )
        )
    return summary


if __name__ == "__main__":
    os.environ.setdefault("MPLBACKEND", "Agg")
    main()
