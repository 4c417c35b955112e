"""Null spaces of the particle Stokes system: detection, pinning, projection, level.

A mixin of :class:`~mpic_fenicsx.solvers.stokes.StokesSolver` (split from it to keep
one job per module): which rigid body modes the constraints admit, whether the box is
closed (constant pressure), the orthonormal reduced null vectors, the pinned dofs of
the direct solver, the partition-independent measure of how far the constant
pressure is from a null vector, and the removal of the null components after a solve
(zero-mean pressure).
"""

from __future__ import annotations

import warnings

from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
import dolfinx.fem
import numpy as np
import ufl

__all__ = ["NullSpaceMixin", "rigid_modes"]


class NullSpaceMixin:
    """Null-space methods of StokesSolver (they use its spaces, constraint and fields).

    Its methods are collective (they assemble on the solver's communicator).
    """

    def _closed(self, covered) -> bool:
        """Is the normal velocity constrained (or periodic) on every exterior facet?"""
        msh = self.mesh
        fdim = msh.topology.dim - 1
        msh.topology.create_connectivity(fdim, msh.topology.dim)
        ext = dolfinx.mesh.exterior_facet_indices(msh.topology)
        ok = np.zeros(
            msh.topology.index_map(fdim).size_local + msh.topology.index_map(fdim).num_ghosts,
            dtype=bool,
        )
        from mpic_fenicsx.solvers.bcs import wall_facets

        for item in covered:
            if isinstance(item[0], str) and item[0] == "periodic":
                ax = item[1]
                for w in (
                    ("left", "right")
                    if ax == 0
                    else (("bottom", "top") if self.gdim == 2 else ("front", "back"))
                ):
                    for f, _ in wall_facets(msh, w):
                        ok[f] = True
                continue
            facets, comps, ax = item
            if len(comps) == self.gdim or (ax is not None and ax in comps):
                ok[facets] = True
        nown = msh.topology.index_map(fdim).size_local
        ext = ext[ext < nown]
        closed = int(np.all(ok[ext])) if len(ext) else 1
        return bool(self.comm.allreduce(closed, op=MPI.MIN))

    def _nullspace(self):
        """Null space of the reduced operator (orthonormal reduced vectors).

        The rigid body modes admitted by the constraints (e.g. the x translation of a
        periodic free-slip box) and, in a closed box, the constant pressure.
        """
        c = self.constraint
        vecs = []
        if self.pressure_nullspace:
            v = c.create_reduced_vector()
            v.set(0.0)
            isp = c.reduced_is(1)
            r0 = v.getOwnershipRange()[0]
            v.array[isp.getIndices() - r0] = 1.0
            v.normalize()
            vecs.append(v)
        for w in self.velocity_null_modes:
            vecs.append(self._reduced_of(w, None))
        for i, vi in enumerate(vecs):
            for vj in vecs[:i]:
                vi.axpy(-vi.dot(vj), vj)
            vi.normalize()
        return PETSc.NullSpace().create(vectors=vecs, comm=self.comm)

    def _reduced_of(self, w, pfun):
        lay = self.constraint.layout
        full = lay.create_vector()
        nV = lay.block_offsets[1]
        full.array[:nV] = w.x.array[:nV]
        if pfun is not None:
            full.array[nV:] = pfun.x.array[: lay.n_owned - nV]
        return self.constraint.restrict(full)

    def _find_velocity_null_modes(self) -> list:
        """Rigid body modes that satisfy the homogeneous constraints (P R m = m).

        They have D(m) = 0, so they are in the kernel of the velocity operator.
        """
        c = self.constraint
        lay = c.layout
        nV = lay.block_offsets[1]
        out = []
        for k, f in enumerate(rigid_modes(self.gdim)):
            w = dolfinx.fem.Function(self.V)
            w.interpolate(f)
            full = lay.create_vector()
            full.array[:nV] = w.x.array[:nV]
            red = c.restrict(full)
            back = lay.create_vector()
            c.P.mult(red, back)
            back.axpy(-1.0, full)
            if back.norm() <= 1e-10 * max(full.norm(), 1.0):
                out.append(w)
        # L2-orthonormalise (used to remove the null components after a solve)
        ortho = []
        for w in out:
            for z in ortho:
                w.x.array[:] -= self._l2(w, z) * z.x.array
            nrm = np.sqrt(self._l2(w, w))
            if nrm > 1e-12:
                w.x.array[:] /= nrm
                ortho.append(w)
        return ortho

    def _pin_null_dofs(self) -> list[int]:
        """Prescribe 0 at one dof per null vector (global full indices)."""
        c = self.constraint
        lay = c.layout
        comm = self.comm
        r0 = lay.rank_offset
        nV = lay.block_offsets[1]
        slaves = c.slaves
        vecs = []
        if self.pressure_nullspace:
            a = np.zeros(lay.n_owned)
            a[nV:] = 1.0
            vecs.append(a)
        for w in self.velocity_null_modes:
            a = np.zeros(lay.n_owned)
            a[:nV] = w.x.array[:nV]
            vecs.append(a)
        is_sl = np.zeros(lay.n_owned, dtype=bool)
        own = slaves[(slaves >= r0) & (slaves < r0 + lay.n_owned)]
        is_sl[own - r0] = True
        coords = self._owned_dof_keys()
        pins: list[int] = []
        done: list[tuple[int, np.ndarray]] = []
        for a in vecs:
            a = a.copy()
            for gidx, b in done:  # make a vanish at earlier pins
                loc = gidx - r0
                val_a = comm.allreduce(a[loc] if 0 <= loc < lay.n_owned else 0.0)
                val_b = comm.allreduce(b[loc] if 0 <= loc < lay.n_owned else 0.0)
                a -= val_a / val_b * b
            cand = np.where(is_sl, 0.0, np.abs(a))
            val = comm.allreduce(float(cand.max()) if len(cand) else 0.0, op=MPI.MAX)
            if val <= 1e-12:
                continue
            gidx = self._first_by_coordinates(np.flatnonzero(cand >= val * (1.0 - 1e-8)), coords)
            pins.append(int(gidx))
            done.append((int(gidx), a))
            if 0 <= gidx - r0 < lay.n_owned:
                is_sl[gidx - r0] = True
        if pins:
            mine = [g for g in pins if r0 <= g < r0 + lay.n_owned]
            c.add_affine(mine, np.zeros(len(mine) + 1, dtype=np.int64), [], [], 0.0, priority=1)
        return pins

    def _owned_dof_keys(self) -> np.ndarray:
        """(n_owned, 4) sort keys of the owned dofs of the layout.

        A key is the dof's point (x, y, z) and its block component (velocity component;
        ``gdim`` for pressure).
        """
        lay = self.constraint.layout
        nV = lay.block_offsets[1]
        bs = self.V.dofmap.index_map_bs
        xv = self.V.tabulate_dof_coordinates()[: nV // bs]
        xq = self.Q.tabulate_dof_coordinates()[: lay.n_owned - nV]
        kv = np.column_stack([np.repeat(xv, bs, axis=0), np.tile(np.arange(bs), len(xv))])
        kq = np.column_stack([xq, np.full(len(xq), self.gdim)])
        return np.vstack([kv, kq]).astype(np.float64)

    def _first_by_coordinates(self, local: np.ndarray, keys: np.ndarray) -> int:
        """Global index of the candidate dof with the smallest (x, y, z, component).

        Collective. ``local`` holds the owned candidate indices on this rank; the
        lexicographic minimum over all ranks makes the choice independent of the
        partition.
        """
        lay = self.constraint.layout
        best = None
        if len(local):
            k = keys[local]
            j = int(np.lexsort(k.T[::-1])[0])
            best = (tuple(float(v) for v in k[j]), lay.rank_offset + int(local[j]))
        found = [b for b in self.comm.allgather(best) if b is not None]
        return int(min(found)[1])

    def _l2(self, a, b) -> float:
        return float(
            self.comm.allreduce(
                dolfinx.fem.assemble_scalar(
                    dolfinx.fem.form(ufl.inner(a, b) * ufl.dx(domain=self.mesh))
                )
            )
        )

    def _near_nullspace(self, is_u):
        """Rigid body modes on the free velocity dofs (orthonormalised)."""
        c = self.constraint
        gdim = self.gdim
        modes = []

        lay = c.layout
        idx = is_u.getIndices()
        full = lay.create_vector()
        red = c.create_reduced_vector()
        r0 = red.getOwnershipRange()[0]
        w = dolfinx.fem.Function(self.V)
        for f in rigid_modes(gdim):
            w.interpolate(f)
            full.set(0.0)
            nV = lay.block_offsets[1]
            full.array[:nV] = w.x.array[:nV]
            c.restrict(full, red)
            vk = PETSc.Vec().createMPI((len(idx), PETSc.DECIDE), comm=self.comm)
            vk.array[:] = red.array[idx - r0]
            modes.append(vk)
        # Gram-Schmidt
        for i, vi in enumerate(modes):
            for vj in modes[:i]:
                vi.axpy(-vi.dot(vj), vj)
            nrm = vi.norm()
            if nrm > 0:
                vi.scale(1.0 / nrm)
        modes = [m for m in modes if m.norm() > 0.5]
        return PETSc.NullSpace().create(vectors=modes, comm=self.comm)

    # ----------------------------------------------------------- assembly
    def _pressure_nullspace_residual(self) -> float:
        """How far the constant pressure is from a null vector of the reduced operator.

        ``||P^T A 1_p|| / ||P^T A s_p||``, ``s_p`` the interpolant of a smooth
        non-constant pressure (a cosine of the first coordinate over the mesh's extent)
        scaled to the Euclidean norm of ``1_p`` (collective; defined by the mesh
        geometry, so it does not depend on the partition). It is round-off with the
        default ``divergence_quadrature="gauss"``; otherwise the pinned (direct) and
        projected (fieldsplit) solutions differ, and a RuntimeWarning says so once.
        """
        c = self.constraint
        lay = c.layout
        nV = lay.block_offsets[1]
        nq = lay.n_owned - nV
        xq = self.Q.tabulate_dof_coordinates()[:nq, 0]
        lo = self.comm.allreduce(float(xq.min()) if nq else np.inf, op=MPI.MIN)
        hi = self.comm.allreduce(float(xq.max()) if nq else -np.inf, op=MPI.MAX)
        sp = np.cos(np.pi * (xq - lo) / max(hi - lo, 1e-300))
        ntot = self.comm.allreduce(nq)
        sn = np.sqrt(self.comm.allreduce(float(sp @ sp)))
        sp *= np.sqrt(ntot) / sn if sn > 0 else 1.0
        out = []
        for vals in (np.ones(nq), sp):
            full = lay.create_vector()
            full.set(0.0)
            full.array[nV:] = vals
            y = full.duplicate()
            self.A.mult(full, y)
            r = c.create_reduced_vector()
            c.P.multTranspose(y, r)
            out.append(r.norm())
            for vec in (full, y, r):  # parallel Vecs are not freed by the garbage collector
                vec.destroy()
        rel = float(out[0] / out[1]) if out[1] > 0 else 0.0
        if rel > 1e-8 and not getattr(self, "_warned_nullspace", False):
            self._warned_nullspace = True
            if self.comm.rank == 0:
                ku = self.V.element.basix_element.degree
                why = (
                    "divergence_quadrature='particles' and the weights do not integrate div v "
                    f"exactly (P{ku} velocity needs moment:{ku - 1} or higher in every cell; "
                    "mpic_fenicsx.quadrature.weights.weight_report(swarm) counts the cells "
                    "that fell back to another scheme)"
                    if self.divergence_quadrature == "particles"
                    else "the constraints do not make the boundary flux of every admissible "
                    "velocity vanish"
                )
                warnings.warn(
                    "the constant pressure is not an exact null vector of the Stokes operator "
                    f"(relative residual {rel:.1e}): {why}. The direct (pinned) solution then "
                    "carries an O(1) artefact next to the pinned pressure dof, it differs from "
                    "the fieldsplit (projected) solution, and both depend on the partition; "
                    "use divergence_quadrature='gauss' (the default)",
                    RuntimeWarning,
                    stacklevel=3,
                )
        return rel

    def _remove_null_components(self):
        """Zero-mean pressure (closed box); no component along admitted rigid modes."""
        if self.pressure_nullspace:
            self._zero_mean_pressure()
        for w in self.velocity_null_modes:
            self.u.x.array[:] -= self._l2(self.u, w) * w.x.array

    def _zero_mean_pressure(self):
        msh = self.mesh
        if not hasattr(self, "_pmean_forms"):
            one = dolfinx.fem.Constant(msh, 1.0)
            self._pmean_forms = (
                dolfinx.fem.form(self.p * ufl.dx(domain=msh)),
                msh.comm.allreduce(
                    dolfinx.fem.assemble_scalar(dolfinx.fem.form(one * ufl.dx(domain=msh)))
                ),
            )
        fp, vol = self._pmean_forms
        mean = msh.comm.allreduce(dolfinx.fem.assemble_scalar(fp)) / vol
        self.p.x.array[:] -= mean


def rigid_modes(gdim: int) -> list:
    """Rigid body velocity fields x -> (gdim, n): translations, then rotations.

    Not collective.
    """

    def rbm(k):
        def f(x):
            out = np.zeros((gdim, x.shape[1]))
            if k < gdim:
                out[k] = 1.0
            elif gdim == 2:
                out[0], out[1] = -x[1], x[0]
            else:
                i, j = [(0, 1), (1, 2), (2, 0)][k - 3]
                out[i], out[j] = -x[j], x[i]
            return out

        return f

    return [rbm(k) for k in range(3 if gdim == 2 else 6)]
