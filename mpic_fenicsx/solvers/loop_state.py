"""A :class:`~mpic_fenicsx.solvers.timestepping.TimeLoop` on disk: checkpoint, restore.

A checkpoint directory holds ``swarm/`` (every particle and field, exactly: one file per
rank and an index, :mod:`mpic_fenicsx.swarm.checkpoint`) and ``state_<token>.npz``
(rank 0: u and p keyed by their dof coordinates, so independent of the partition; time,
step count, population-control counters, records, the caller's ``user_data``). The
swarm's index names the state file and is replaced last, atomically: a checkpoint
overwritten in place is the old one or the new one whole, whenever the run stops.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path
from typing import TYPE_CHECKING

from mpi4py import MPI

import dolfinx
import dolfinx.fem
import dolfinx.mesh
import numpy as np

from mpic_fenicsx.parallel import agreed
from mpic_fenicsx.swarm.checkpoint import read_extra

if TYPE_CHECKING:
    from mpic_fenicsx.solvers.timestepping import TimeLoop

__all__ = [
    "function_by_coordinates",
    "load",
    "restart_swarm",
    "save",
    "set_function_by_coordinates",
]

STATE_VERSION = 1


# ------------------------------------------------------------ mesh functions
def _coordinate_keys(coords: np.ndarray, scale: float) -> np.ndarray:
    """Integer keys of dof coordinates (rounded to 1e-9 of the domain size)."""
    return np.round(coords / (scale * 1e-9)).astype(np.int64)


def function_by_coordinates(f: dolfinx.fem.Function) -> dict[str, np.ndarray] | None:
    """Owned dof coordinates and values of ``f``, gathered on rank 0 (collective).

    Returns:
        On rank 0 ``{"coords": (N, 3), "values": (N, bs)}`` sorted by coordinates
        (independent of the partition); ``None`` on the other ranks.
    """
    V = f.function_space
    bs = V.dofmap.index_map_bs
    nown = V.dofmap.index_map.size_local
    x = V.tabulate_dof_coordinates()[:nown]
    vals = f.x.array.reshape(-1, bs)[:nown]
    comm = V.mesh.comm
    gx = comm.gather(x, root=0)
    gv = comm.gather(vals, root=0)
    if comm.rank != 0:
        return None
    x, vals = np.concatenate(gx), np.concatenate(gv)
    order = np.lexsort(tuple(x[:, i] for i in range(x.shape[1] - 1, -1, -1)))
    return {"coords": x[order], "values": vals[order]}


def set_function_by_coordinates(
    f: dolfinx.fem.Function, data: dict[str, np.ndarray] | None
) -> None:
    """Inverse of :func:`function_by_coordinates` on any partition (collective).

    ``data`` is read on rank 0 and broadcast; every local (owned and ghost) dof of ``f``
    takes the value saved at its coordinates.

    Raises:
        ValueError: a local dof has no saved value (another mesh or element).
    """
    V = f.function_space
    comm = V.mesh.comm
    data = comm.bcast(data, root=0)
    bs = V.dofmap.index_map_bs
    x = V.tabulate_dof_coordinates()
    scale = max(1.0, float(np.abs(data["coords"]).max()) if len(data["coords"]) else 1.0)
    ks = _coordinate_keys(data["coords"], scale)
    kl = _coordinate_keys(x, scale)
    allk = np.concatenate([ks, kl])
    _, inv = np.unique(allk, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    ids_s, ids_l = inv[: len(ks)], inv[len(ks) :]
    lookup = np.full(int(inv.max()) + 1 if len(inv) else 0, -1, dtype=np.int64)
    lookup[ids_s] = np.arange(len(ks))
    src = lookup[ids_l]
    bad = int(comm.allreduce(int((src < 0).sum()), op=MPI.SUM))
    if bad:
        raise ValueError(
            f"{bad} dof(s) of {f.name!r} have no saved value at their coordinates: the checkpoint "
            "was written for another mesh or element"
        )
    if data["values"].shape[1] != bs:
        raise ValueError(
            f"saved values of {f.name!r} have block size {data['values'].shape[1]}, "
            f"the space has {bs}"
        )
    f.x.array.reshape(-1, bs)[: len(src)] = data["values"][src]


def restart_swarm(path: str | os.PathLike, mesh: dolfinx.mesh.Mesh):
    """Restore the swarm of a :meth:`TimeLoop.checkpoint` directory on ``mesh``.

    Collective on the mesh's communicator. Set the swarm's weight scheme and rebuild the
    solver on it before :meth:`TimeLoop.restore` (the weight scheme is not part of the
    swarm checkpoint).
    """
    from mpic_fenicsx.swarm import Swarm

    return Swarm.restart(str(Path(path) / "swarm"), mesh)


def save(loop: TimeLoop, path: str | os.PathLike, user_data: dict | None = None) -> Path:
    """Write ``loop``'s state to directory ``path`` (:meth:`TimeLoop.checkpoint`). Collective."""
    path = Path(path)
    comm = loop.comm
    token = comm.bcast(secrets.token_hex(6) if comm.rank == 0 else None, root=0)
    name = f"state_{token}.npz"
    du = function_by_coordinates(loop.solver.u)
    dp = function_by_coordinates(loop.solver.p)
    pc = loop._pc()
    with agreed(comm, f"TimeLoop.checkpoint({str(path)!r})"):
        if comm.rank == 0:
            from mpic_fenicsx.compat import versions

            if user_data is not None and not isinstance(user_data, dict):
                raise TypeError(f"user_data must be a dict, got {type(user_data).__name__}")
            meta = {
                "state_version": STATE_VERSION,
                "t": loop.t,
                "step_count": loop.step_count,
                "solved": loop._solved,
                "population": None
                if pc is None
                else {"calls": pc.calls, "totals": dict(pc.totals)},
                "records": loop.records,
                "outputs": loop.outputs,
                "ranks": comm.size,
                "versions": versions(),
                "user_data": user_data,
            }
            try:
                blob = json.dumps(meta).encode()
            except (TypeError, ValueError) as e:
                raise TypeError(f"user_data is not JSON-serialisable: {e}") from e
            path.mkdir(parents=True, exist_ok=True)
            tmp = path / f"state_{token}.tmp.npz"
            np.savez(
                tmp,
                meta=np.frombuffer(blob, dtype=np.uint8),
                u_coords=du["coords"],
                u_values=du["values"],
                p_coords=dp["coords"],
                p_values=dp["values"],
            )
            os.replace(tmp, path / name)
    try:
        loop.swarm.checkpoint(str(path / "swarm"), extra={"loop_state": name})
    except BaseException:
        if comm.rank == 0:
            (path / name).unlink(missing_ok=True)
        raise
    if comm.rank == 0:  # the index names the new state file now
        for old in path.glob("state*.npz"):
            if old.name != name:
                old.unlink(missing_ok=True)
    comm.barrier()
    return path


def load(loop: TimeLoop, path: str | os.PathLike) -> dict | None:
    """Read the state of :func:`save` into ``loop`` (:meth:`TimeLoop.restore`). Collective.

    Returns:
        The ``user_data`` given to :func:`save` (None if none), on every rank.
    """
    path = Path(path)
    data = None
    err = None
    state = path / "state.npz"  # the name before the swarm index named it
    if loop.comm.rank == 0:
        try:
            extra = read_extra(path / "swarm") or {}
            if "loop_state" in extra:
                state = path / str(extra["loop_state"])
            with np.load(state) as f:
                data = {k: f[k] for k in f.files}
        except Exception as e:  # raised on every rank below, not on rank 0 alone
            err = e
    state, err = loop.comm.bcast((state, err), root=0)
    if isinstance(err, FileNotFoundError):
        raise FileNotFoundError(f"no time-loop checkpoint at {state}") from err
    if err is not None:
        raise ValueError(
            f"time-loop checkpoint {state} cannot be read ({type(err).__name__}: {err})"
        ) from err
    meta = json.loads(data.pop("meta").tobytes().decode()) if loop.comm.rank == 0 else None
    meta = loop.comm.bcast(meta, root=0)
    if meta.get("state_version") != STATE_VERSION:
        raise ValueError(
            f"checkpoint state_version={meta.get('state_version')}, this code reads {STATE_VERSION}"
        )
    r0 = loop.comm.rank == 0
    set_function_by_coordinates(
        loop.solver.u, {"coords": data["u_coords"], "values": data["u_values"]} if r0 else None
    )
    set_function_by_coordinates(
        loop.solver.p, {"coords": data["p_coords"], "values": data["p_values"]} if r0 else None
    )
    loop.solver.u.x.scatter_forward()
    loop.solver.p.x.scatter_forward()
    loop.t = float(meta["t"])
    loop.step_count = int(meta["step_count"])
    loop._solved = bool(meta["solved"])
    loop.records = list(meta["records"])
    loop.outputs = list(meta["outputs"])
    pc = loop._pc()
    if meta["population"] is not None:
        if pc is None:
            raise ValueError(
                "the checkpoint has population-control counters but this loop has no "
                "population control"
            )
        pc.calls = int(meta["population"]["calls"])
        pc.totals.update(dict(meta["population"]["totals"]))
    return meta.get("user_data")
