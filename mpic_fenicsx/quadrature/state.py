"""The quadrature state of a swarm: the runtime data every swarm kernel reads.

One :class:`QuadratureState` per swarm owns what the compiled kernels of *all* forms
and expressions bound to that swarm read at run time:

* the CSR cell offsets (the swarm's own array, no copy);
* the reference weights ``w_p / |det J(X_p)|`` of the current weight scheme, one array
  per scalar type;
* every element table, keyed by what it is: (component element, derivative counts,
  scalar type). The basis of one component element is tabulated once per derivative
  order at the swarm's reference coordinates and shared by every form that needs it;
* the particle fields themselves (kernels read them in place, in their own dtype, so
  values written into ``swarm.fields[name]`` are seen without any rebuild).

Nothing is computed when the swarm changes: a change only advances ``swarm.version``.
The state compares versions when a kernel is about to run (``form._cpp_object``,
``swarm.evaluate``) and rebuilds what is stale, locally and at most once per swarm
version; element tables are kept as long as the reference coordinates are the same
array (field edits, weight changes or moved mesh nodes keep them).

A :class:`DataBlock` is the per-(module, swarm) view of the state: the array of
addresses one compiled module's kernels read, with its address handed to the kernel
through a 4-component ``Constant`` (16-bit chunks, exact in every scalar type).

Nothing here communicates except :meth:`QuadratureState.agree_empty_cells`, which is
collective and is called from collective operations (form creation).
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Sequence

import basix
import dolfinx
import dolfinx.fem
import numpy as np
import numpy.typing as npt

from mpic_fenicsx.quadrature.tabulate import has_closed_form, tabulate

__all__ = ["DataBlock", "QuadratureState", "quadrature_state", "raise_empty_cells"]

_FIELD_CTYPES = {np.dtype(np.float64): "double", np.dtype(np.int32): "int32_t"}


def field_ctype(dtype: npt.DTypeLike) -> str:
    """C type of a particle field's values (float64 -> double, int32 -> int32_t)."""
    dt = np.dtype(dtype)
    if dt not in _FIELD_CTYPES:
        raise TypeError(f"particle fields are float64 or int32, got dtype={dt}")
    return _FIELD_CTYPES[dt]


class QuadratureState:
    """Runtime quadrature data of one swarm, shared by all its forms and expressions.

    Not collective, except :meth:`agree_empty_cells`.

    Attributes:
        rebuilds: Number of times the state was brought to a new swarm version.
        tabulations: Number of basix tabulations done (one per component element and
            derivative order per set of reference coordinates).
    """

    def __init__(self, swarm):
        """An empty (stale) state of ``swarm``, built on first use."""
        self._swarm = weakref.ref(swarm)
        self.version: int | None = None
        self.rebuilds = 0
        self.tabulations = 0
        self._X_of_tables = None  # the reference-coordinate array the tables belong to
        self._basis: dict = {}  # (component element, order) -> (nderiv, n, ndofs)
        # (component element, order) -> the buffer the basis was last written into; kept
        # across versions so that a new tabulation reuses its memory (fresh pages cost
        # more than the tabulation itself). Only this state's readers see the tables,
        # and they all refresh before a kernel runs.
        self._buffers: dict = {}
        self._tables: dict = {}  # (component element, derivatives, dtype) -> (n, ndofs)
        self._weights: dict = {}  # dtype -> reference weights
        #: The swarm measure's tag, the UFL stand-ins of the particle fields (by name)
        #: and the data blocks of the expressions evaluated at the particles.
        self.tag = None
        self.particle_fields: dict = {}
        self.expression_blocks: dict = {}
        self._agreed: tuple = (None, 0)  # (offsets array the count is for, global count)
        self._empty: tuple = (None, None)  # (offsets array, its empty local cells)

    @property
    def swarm(self):
        """The swarm (raises if it was garbage collected)."""
        s = self._swarm()
        if s is None:
            raise RuntimeError("the swarm of this quadrature state no longer exists")
        return s

    # ------------------------------------------------------------ freshness
    def refresh(self) -> bool:
        """Bring the state to the swarm's current version (local, lazy).

        Returns:
            True if the state was stale (caches dropped), False if it was current.
        """
        sw = self.swarm
        if self.version == sw.version:
            return False
        self._weights.clear()
        if self._X_of_tables is not sw.X:
            self._basis.clear()
            self._tables.clear()
            self._X_of_tables = None
        self.version = sw.version
        self.rebuilds += 1
        return True

    # ----------------------------------------------------------------- data
    def offsets(self) -> np.ndarray:
        """CSR offsets over the owned cells (int64, the swarm's own array)."""
        return self.swarm.cell_offsets

    def weights(self, dtype: npt.DTypeLike) -> np.ndarray:
        """Reference weights of the current scheme in a real dtype."""
        self.refresh()
        dt = np.dtype(dtype)
        w = self._weights.get(dt)
        if w is None:
            from mpic_fenicsx.quadrature.weights import reference_weights

            w = np.ascontiguousarray(reference_weights(self.swarm), dtype=dt)
            self._weights[dt] = w
        return w

    def table(
        self, element, derivatives: Sequence[int], component: int, dtype: npt.DTypeLike
    ) -> np.ndarray:
        """Values of one scalar component element's basis at every particle.

        Args:
            element: The (possibly blocked/mixed) basix.ufl element of the table.
            derivatives: Derivative counts in each reference direction.
            component: Flat component FFCx chose the table for.
            dtype: Real dtype of the kernel.

        Returns:
            C-contiguous array (num_local, ndofs) of the component element.
        """
        self.refresh()
        sw = self.swarm
        comp, _, _ = element.get_component_element(int(component))
        ld = tuple(int(d) for d in derivatives)
        dt = np.dtype(dtype)
        key = (comp, ld, dt)
        a = self._tables.get(key)
        if a is not None:
            return a
        order = int(sum(ld))
        X = sw.X
        n = len(X)
        if n == 0:
            a = np.zeros((0, comp.dim), dtype=dt)
        else:
            tab = self._basis.get((comp, order))
            if tab is None:
                buf = None
                if has_closed_form(comp, order):
                    buf = self._buffers.get((comp, order))
                    if buf is None or not (n <= buf.shape[1] <= 2 * n + 64):
                        tdim = len(basix.topology(comp.cell_type)) - 1
                        buf = np.empty((math.comb(order + tdim, tdim), n + n // 8 + 16, comp.dim))
                    self._buffers[(comp, order)] = buf
                tab = tabulate(comp, order, X, out=buf)
                self.tabulations += 1
                self._basis[(comp, order)] = tab
                self._X_of_tables = X
            a = np.ascontiguousarray(tab[basix.index(*ld) if ld else 0], dtype=dt)
        self._tables[key] = a
        return a

    def field(self, name: str) -> np.ndarray:
        """The field array (read in place by the kernels)."""
        sw = self.swarm
        if name not in sw.fields:
            raise KeyError(
                f"the swarm has no field {name!r} any more; fields are {sorted(sw.fields)}"
            )
        return sw.fields[name]

    # ---------------------------------------------------------- empty cells
    def agree_empty_cells(self) -> int:
        """Count the owned cells without particles on all ranks (collective).

        The count is remembered for the current particle layout, so that a later local
        check (before an assembly) raises on every rank or on none. The same reduction
        agrees on the ``moment:k`` fallback cells of the layout and warns about them
        (:func:`~mpic_fenicsx.quadrature.weights.agree_fallbacks`).

        Returns:
            The global number of empty owned cells.
        """
        from mpic_fenicsx.quadrature.weights import agree_fallbacks

        sw = self.swarm
        offsets = sw.cell_offsets
        local = int(np.count_nonzero(np.diff(offsets) == 0))
        total = int(agree_fallbacks(sw, "weights of the particle layout", extra=[local])[0])
        self._agreed = (offsets, total)
        return total

    def check_empty_cells(self) -> None:
        """Raise if cells have no particles (local; uses the agreed count if current).

        Raises:
            ValueError: some owned cell has no particle. After a collective operation
                (relocation, population control, form creation) the count is agreed
                and every rank raises; after a local change of the particle set only
                the ranks with empty cells can know.
        """
        sw = self.swarm
        offsets = sw.cell_offsets
        if self._empty[0] is not offsets:  # once per layout, not at every getter call
            self._empty = (offsets, np.flatnonzero(np.diff(offsets) == 0))
        empty = self._empty[1]
        agreed_offsets, total = self._agreed
        if agreed_offsets is offsets:
            if total:
                raise_empty_cells(sw, empty, total)
        elif len(empty):
            raise_empty_cells(sw, empty, None)


def raise_empty_cells(swarm, empty: np.ndarray, num_global: int | None) -> None:
    """Raise the ValueError for cells of the swarm measure without particles."""
    cells = ", ".join(str(int(c)) for c in empty[:8])
    more = "" if len(empty) <= 8 else f" (and {len(empty) - 8} more)"
    here = (
        f"local cells {cells}{more} on rank {swarm.comm.rank}"
        if len(empty)
        else "none on this rank"
    )
    count = (
        f"{num_global} owned cell(s)"
        if num_global is not None
        else f"{len(empty)} owned cell(s) on this rank"
    )
    raise ValueError(
        f"{count} of the swarm measure have no particles ({here}). Integration at the "
        "particles would be singular there; add particles or attach population control "
        "(swarm.population_control), then relocate (collective)."
    )


def quadrature_state(swarm) -> QuadratureState:
    """The quadrature state of a swarm (created on first use; not collective)."""
    st = swarm._attached.get("quadrature_state")
    if st is None:
        st = QuadratureState(swarm)
        swarm._attached["quadrature_state"] = st
    return st


def _address_chunks(address: int) -> np.ndarray:
    return np.array([(address >> (16 * i)) & 0xFFFF for i in range(4)], dtype=np.float64)


class DataBlock:
    """The array of addresses one compiled module reads, for one swarm (not collective).

    Args:
        swarm: The swarm.
        entries: The module's data-block entries (:class:`~.codegen.Entry`).
        field_names: FFCx coefficient number -> particle field name.
        field_dtypes: Particle field name -> dtype the module was compiled for.
        dtype: Scalar type of the kernels.
    """

    def __init__(
        self, swarm, entries, field_names: dict[int, str], field_dtypes: dict[str, np.dtype], dtype
    ):
        """The block of a compiled module's ``entries`` over ``swarm``'s state."""
        self.state = quadrature_state(swarm)
        self.entries = list(entries)
        self.field_names = dict(field_names)
        self.field_dtypes = dict(field_dtypes)
        self.real_dtype = np.real(np.zeros(1, dtype=dtype)).dtype
        self.version: int | None = None
        self._arrays: list = []
        self.block = np.zeros(max(1, len(self.entries)), dtype=np.uintp)
        #: Constant carrying the address of the block (4 chunks of 16 bits).
        self.constant = dolfinx.fem.Constant(swarm.mesh, np.zeros(4, dtype=dtype))
        #: Number of times the addresses were rebuilt.
        self.rebuilds = 0

    def refresh(self) -> None:
        """Point the block at the current data of the swarm (local)."""
        st = self.state
        st.refresh()
        if self.version == st.version:
            return
        sw = st.swarm
        n = sw.num_local
        rdt = self.real_dtype
        arrays = []
        for entry in self.entries:
            if entry.kind == "offsets":
                a = st.offsets()
            elif entry.kind == "weights":
                a = st.weights(rdt)
            elif entry.kind == "table":
                element, ld, fc = entry.spec
                a = st.table(element, ld, fc, rdt)
                if a.shape != (n, entry.width):
                    raise RuntimeError(f"table layout mismatch {a.shape} != {(n, entry.width)}")
            elif entry.kind == "field":
                name = self.field_names[entry.coefficient]
                a = st.field(name)
                want = self.field_dtypes[name]
                if a.dtype != want:
                    raise TypeError(
                        f"particle field {name!r} has dtype {a.dtype} now; the form was compiled "
                        f"for {want}: compile it again with mpic_fenicsx.form"
                    )
                width = int(np.prod(a.shape[1:], dtype=np.int64))
                if width != entry.width:
                    raise ValueError(
                        f"particle field {name!r} has {width} values per particle, the form "
                        f"was compiled for {entry.width}"
                    )
                if not a.flags.c_contiguous:  # pragma: no cover - swarm fields are contiguous
                    raise RuntimeError(f"particle field {name!r} is not contiguous")
            else:  # pragma: no cover
                raise RuntimeError(entry.kind)
            arrays.append(a)
        block = np.array([a.ctypes.data for a in arrays] or [0], dtype=np.uintp)
        self._arrays = arrays
        self.block = block
        self.constant.value = _address_chunks(int(block.ctypes.data)).astype(
            self.constant.value.dtype
        )
        self.version = st.version
        self.rebuilds += 1
