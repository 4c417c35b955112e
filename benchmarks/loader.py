"""Import demos, tests and other benchmark files by path (none of these folders is a package).

Nothing here communicates.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]


def load_module(name: str, rel: str | Path) -> ModuleType:
    """The module in the file ``rel`` (relative to the repository root), imported once.

    It is registered in ``sys.modules`` under ``name``, so a second call (and pickling of
    its classes) finds the same module. Not collective.
    """
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / rel)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def load_demo(name: str) -> ModuleType:
    """``demos/<name>.py`` as the module ``demo_<name>``. Not collective."""
    return load_module(f"demo_{name}", f"demos/{name}.py")
