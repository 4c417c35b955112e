"""Shared pieces of ``benchmarks/atlas.py``: points, timing, Pareto fronts, plots.

A *point* is one setting of one study: ``{"settings": {...}, "errors": {name: value},
"error": the study's primary error, "time_s": wall time (max over ranks), "status":
"ok" | "failed", "failure": message}`` plus study-specific counters. A failed setting
is recorded with its exception class and message, never as a number.
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from pathlib import Path

from mpi4py import MPI

from loader import load_module  # noqa: F401  (re-exported to the atlas modules)

ROOT = Path(__file__).resolve().parents[1]
RUNS = {
    "dir": Path("output/atlas/runs")
}  # where the demos of a run write (atlas.py sets it under --output)
OFF_SCALE = 1e2  # a relative error above this is a broken run: neither drawn nor on the front
comm = MPI.COMM_WORLD


def say(*a) -> None:
    """Print on rank 0 only, flushed."""
    if comm.rank == 0:
        print(*a, flush=True)


@contextlib.contextmanager
def quiet():
    """Silence the RuntimeWarnings that a point counts itself.

    These are the fallback cells and the unconverged Picard steps.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def timed(fn, *args, **kwargs):
    """(result, wall seconds: max over ranks) of a collective call."""
    comm.barrier()
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, float(comm.allreduce(time.perf_counter() - t0, op=MPI.MAX))


def point(settings: dict, fn, primary: str) -> dict:
    """Run and time ``fn()``, which returns a dict with ``errors`` (and any counters).

    When it raises, the point records the failure (exception class and message) instead
    of numbers.
    """
    comm.barrier()
    t0 = time.perf_counter()
    try:
        with quiet():
            res = fn()
        status, failure = "ok", None
    except (RuntimeError, ValueError, ArithmeticError, TypeError, MemoryError) as e:
        res, status, failure = {"errors": {}}, "failed", f"{type(e).__name__}: {str(e)[:240]}"
    wall = float(comm.allreduce(time.perf_counter() - t0, op=MPI.MAX))
    if "time_s" in res:  # the study timed the part that the setting changes
        wall = float(res.pop("time_s"))
    errs = {k: float(v) for k, v in res.pop("errors").items()}
    err = errs.get(primary)
    if err is not None and not math.isfinite(err):
        status, failure = "failed", f"non-finite {primary}"
    out = {
        "settings": settings,
        "errors": errs,
        "error": err if status == "ok" else None,
        "primary": primary,
        "time_s": wall,
        "status": status,
    }
    if failure:
        out["failure"] = failure
    out.update(res)
    return out


def pareto(points: list[dict]) -> list[int]:
    """Indices of the points no other point beats in both time and error.

    Only ok points count; the indices are sorted by time.
    """
    ok = [
        (p["time_s"], p["error"], i)
        for i, p in enumerate(points)
        if p["status"] == "ok" and p["error"] is not None and 0 < p["error"] < OFF_SCALE
    ]
    front, best = [], math.inf
    for t, e, i in sorted(ok):
        if e < best:
            front.append(i)
            best = e
    return front


TARGETS = (1e-1, 3e-2, 1e-2, 3e-3, 1e-3, 1e-4, 1e-6)


def cheapest(points: list[dict], targets=TARGETS) -> list[dict]:
    """For each target error, the fastest ok point that reaches it (None if none does)."""
    out = []
    for tgt in targets:
        ok = [
            p
            for p in points
            if p["status"] == "ok" and p["error"] is not None and p["error"] <= tgt
        ]
        best = min(ok, key=lambda p: p["time_s"]) if ok else None
        out.append(
            {
                "target": tgt,
                "settings": None if best is None else best["settings"],
                "error": None if best is None else best["error"],
                "time_s": None if best is None else best["time_s"],
            }
        )
    return out


def study(
    name: str,
    title: str,
    reference: str,
    points: list[dict],
    label_keys: list[str],
    secondary: tuple[str, str] | None = None,
) -> dict:
    """A study entry: points, Pareto front and what the error is measured against.

    The front is given as indices and as settings.
    """
    front = pareto(points)
    return {
        "name": name,
        "title": title,
        "reference": reference,
        "points": points,
        "pareto": front,
        "pareto_settings": [points[i]["settings"] for i in front],
        "label_keys": label_keys,
        "failed": sum(p["status"] != "ok" for p in points),
        "cheapest_for_target": cheapest(points),
        "secondary": secondary,
    }


def plot(st: dict, path: Path) -> None:
    """Plot error against wall time (log-log) of every ok point of a study.

    Points are coloured by the first label key and marked by the second; the Pareto
    front is drawn as a line. Rank 0 only.
    """
    if comm.rank != 0:
        return
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    pts = [
        p for p in st["points"] if p["status"] == "ok" and p["error"] and 0 < p["error"] < OFF_SCALE
    ]
    off = sum(
        1 for p in st["points"] if p["status"] == "ok" and p["error"] and p["error"] >= OFF_SCALE
    )
    keys = st["label_keys"]
    colour_of = sorted({str(p["settings"].get(keys[0])) for p in pts})
    marker_of = sorted({str(p["settings"].get(keys[1])) for p in pts}) if len(keys) > 1 else [""]
    markers = "osD^v<>pXh*P"
    cmap = plt.get_cmap("tab10" if len(colour_of) <= 10 else "tab20")
    sec = st.get("secondary")
    if sec:
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11.5, 4.8), dpi=110)
    else:
        fig, ax = plt.subplots(figsize=(7.2, 4.8), dpi=110)
    for p in pts:
        c = colour_of.index(str(p["settings"].get(keys[0])))
        m = marker_of.index(str(p["settings"].get(keys[1]))) if len(keys) > 1 else 0
        ax.loglog(
            p["time_s"],
            p["error"],
            markers[m % len(markers)],
            color=cmap(c % cmap.N),
            ms=5,
            alpha=0.8,
        )
        if sec and 0 < p["errors"].get(sec[0], 0) < OFF_SCALE:
            ax2.loglog(
                p["time_s"],
                p["errors"][sec[0]],
                markers[m % len(markers)],
                color=cmap(c % cmap.N),
                ms=5,
                alpha=0.8,
            )
    if sec:
        ax2.set_xlabel("wall time [s]")
        ax2.set_ylabel(sec[1], fontsize=8)
        ax2.set_title(f"{sec[0]}: the quadrature's own error", fontsize=9)
        ax2.grid(True, which="both", alpha=0.3)
    fr = [st["points"][i] for i in st["pareto"]]
    if fr:
        ax.loglog(
            [p["time_s"] for p in fr],
            [p["error"] for p in fr],
            "k-",
            lw=1.2,
            zorder=0,
            label="Pareto front",
        )
    for c, lab in enumerate(colour_of):
        ax.plot([], [], "s", color=cmap(c % cmap.N), label=f"{keys[0]}={lab}")
    if len(keys) > 1:
        for m, lab in enumerate(marker_of):
            ax.plot([], [], markers[m % len(markers)], color="0.4", label=f"{keys[1]}={lab}")
    nfail = st["failed"]
    ax.set_xlabel("wall time [s]")
    ax.set_ylabel(
        f"{pts[0]['primary'] if pts else 'error'} (against: {st['reference'][:40]})", fontsize=8
    )
    notes = [f"{nfail} failed" if nfail else "", f"{off} with error > {OFF_SCALE:g}" if off else ""]
    notes = ", ".join(n for n in notes if n)
    ax.set_title(st["title"] + (f"\n(not drawn: {notes})" if notes else ""), fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
