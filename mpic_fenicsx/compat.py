"""The only module that looks at the versions of the FEniCSx stack.

mpic_fenicsx generates code with FFCx internals and builds ``dolfinx.fem.Form`` objects
from raw kernels, both of which change between releases, so the supported versions are
pinned here and checked once at import.

Nothing here communicates: the versions are read from the packages installed on this process.
"""

from __future__ import annotations

import importlib.metadata

__all__ = ["SUPPORTED", "check_versions", "versions"]

#: Supported (major, minor) release of each component of the stack.
SUPPORTED: dict[str, tuple[int, int]] = {
    "dolfinx": (0, 11),
    "ffcx": (0, 11),
    "basix": (0, 11),
    "ufl": (2026, 1),
}


def _major_minor(version: str) -> tuple[int, int]:
    parts = version.split(".")
    return int(parts[0]), int("".join(ch for ch in parts[1] if ch.isdigit()) or 0)


def versions() -> dict[str, str]:
    """Versions of mpic_fenicsx and the stack it runs on.

    Returns:
        Mapping of component name to version string (mpic_fenicsx, dolfinx, ffcx,
        basix, ufl, petsc, mpi4py, numpy, python).
    """
    import platform

    import mpi4py

    import basix
    import dolfinx
    import ffcx
    import numpy as np
    import ufl

    try:
        from petsc4py import PETSc

        petsc = ".".join(str(v) for v in PETSc.Sys.getVersion())
    except ImportError:  # pragma: no cover - DOLFINx without PETSc
        petsc = "none"
    try:
        own = importlib.metadata.version("mpic_fenicsx")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - not installed
        own = "unknown"
    return {
        "mpic_fenicsx": own,
        "dolfinx": dolfinx.__version__,
        "ffcx": ffcx.__version__,
        "basix": basix.__version__,
        "ufl": ufl.__version__,
        "petsc": petsc,
        "mpi4py": mpi4py.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


def check_versions() -> None:
    """Raise ``ImportError`` naming the component if the stack is not supported."""
    found = versions()
    for name, (major, minor) in SUPPORTED.items():
        if _major_minor(found[name]) != (major, minor):
            raise ImportError(
                f"mpic_fenicsx needs {name} {major}.{minor}.x, found {name} {found[name]}; "
                f"install the supported stack, e.g. pip install 'mpic_fenicsx[wheel]'"
            )
