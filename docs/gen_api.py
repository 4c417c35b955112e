"""Write docs/api.md: per module, its public names, summaries and MPI behaviour.

The table lists each public name, a one-line summary and whether it communicates, all
read from the docstrings.

Usage: ``.venv/bin/python docs/gen_api.py`` (from the repository root; rewrites
``docs/api.md``). Public names are a module's ``__all__``, and the public methods and
properties of its classes. The "MPI" column is read from the docstring:

* **collective** when it says "Collective" (every rank must call it);
* **local** when it says "Not collective", "never communicates", "local" or "does not
  communicate";
* **collective / local** when it says both (e.g. collective for some arguments);
* otherwise **local** when the module's (or class's) docstring says that everything in
  it is local ("Nothing here communicates", "Everything here is local ... except",
  "Not collective, except"), else "—" (constants, or a docstring that should say it).

The full docstrings are rendered by Sphinx from ``docs/api_autodoc.md``.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import re
import sys
from pathlib import Path

from mpi4py import MPI  # noqa: F401  (MPI before dolfinx)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import mpic_fenicsx  # noqa: E402

_COLLECTIVE = re.compile(
    r"(^|\n)\s*Collective\b|\(collective\b|\bis collective\b|\bCollective on\b"
)
_LOCAL = re.compile(
    r"[Nn]ot collective|[Nn]ever communicates?|[Dd]oes not communicate|\(local[);,]"
    r"|^\s*Local\b|\bis local\b|[Nn]othing here communicates",
    re.MULTILINE,
)


_ANY_COLLECTIVE = re.compile(r"\bcollective\b", re.IGNORECASE)
_NEGATED = re.compile(r"\b(not|non-?)\s*collective\b", re.IGNORECASE)


def _mpi(doc: str | None) -> str:
    if not doc:
        return "—"
    lo = bool(_LOCAL.search(doc))
    # where no local statement is made, "collective" in any case counts ("collective on
    # first use"), except where negated
    c = bool(_COLLECTIVE.search(doc)) or (
        not lo and bool(_ANY_COLLECTIVE.search(_NEGATED.sub("", doc)))
    )
    if c and lo:
        return "collective / local"
    return "collective" if c else "local" if lo else "—"


_ALL_LOCAL = re.compile(
    r"Nothing here communicates|Everything here is local|[Nn]ot collective, except"
    r"|never communicates"
)


def _default(doc: str | None) -> str:
    """'local' where a module or class docstring says that all of it is local, else '—'.

    The exceptions to such a statement say "Collective" in their own docstrings.
    """
    return "local" if doc and _ALL_LOCAL.search(doc) else "—"


def _summary(obj) -> str:
    doc = inspect.getdoc(obj) or ""
    para = doc.strip().split("\n\n")[0].replace("\n", " ").strip()
    # Sphinx roles read as code on GitHub: :func:`~a.b.c` -> `c`, :class:`x` -> `x`
    para = re.sub(r":\w+:`~[\w.]*?\.?(\w+)`", r"`\1`", para)
    para = re.sub(r":\w+:`([^`]+)`", r"`\1`", para)
    return para.replace("|", "\\|") or "—"


def _kind(obj) -> str:
    if inspect.isclass(obj):
        return "class"
    if inspect.isfunction(obj) or inspect.isbuiltin(obj):
        return "function"
    if isinstance(obj, property):
        return "property"
    if inspect.ismethod(obj) or callable(obj):
        return "callable"
    return "constant"


def _rows(mod) -> list[tuple[str, str, str, str]]:
    rows = []
    mod_default = _default(inspect.getdoc(mod))
    for name in getattr(mod, "__all__", []):
        obj = getattr(mod, name, None)
        if obj is None:
            rows.append((name, "missing", "listed in `__all__` but not defined", "—"))
            continue
        kind = _kind(obj)
        doc = inspect.getdoc(obj) if kind in ("class", "function", "callable") else None
        summary = (
            _summary(obj) if doc else ("—" if kind != "constant" else f"`{type(obj).__name__}`")
        )
        # a name re-exported by a package: the default of the module that defines it
        home = sys.modules.get(getattr(obj, "__module__", None) or "", mod)
        home_default = mod_default if home is mod else _default(inspect.getdoc(home))
        mpi = _mpi(doc)
        if kind == "constant":
            mpi = "n/a"  # a value: nothing to call
        elif mpi == "—":
            mpi = home_default
        rows.append((f"`{name}`", kind, summary, mpi))
        if inspect.isclass(obj) and obj.__module__ == mod.__name__:
            cls_default = _default(doc) if _default(doc) != "—" else mod_default
            for attr, member in obj.__dict__.items():
                if attr.startswith("_"):
                    continue
                if isinstance(member, (staticmethod, classmethod)):
                    member = member.__func__
                if not (inspect.isfunction(member) or isinstance(member, property)):
                    continue
                mdoc = inspect.getdoc(member)
                mpi = _mpi(mdoc)
                rows.append(
                    (
                        f"`{name}.{attr}`",
                        _kind(member) if isinstance(member, property) else "method",
                        _summary(member) if mdoc else "—",
                        cls_default if mpi == "—" else mpi,
                    )
                )
    return rows


def main() -> None:
    """Rewrite docs/api.md from the docstrings of every public module of mpic_fenicsx."""
    mods = [
        mpic_fenicsx.__name__,
        *sorted(
            m.name
            for m in pkgutil.walk_packages(mpic_fenicsx.__path__, prefix="mpic_fenicsx.")
            if not m.name.rsplit(".", 1)[-1].startswith("_")
        ),
    ]
    out = [
        "# API reference",
        "",
        "<!-- Generated by docs/gen_api.py from the docstrings; do not edit by hand. -->",
        "",
        "One table per module: its public names (`__all__`, and the public methods and",
        "properties of its classes), the first line of the docstring, and whether the call",
        "communicates. **collective**: every rank of the object's communicator must make the",
        "call (an error inside it is raised on every rank); **local**: it never communicates",
        "and a rank may call it alone (stated in its docstring, or for all of the module or",
        "class in theirs); **collective / local**: the docstring says when it is which; n/a:",
        "a constant; —: no docstring says (docstrings still to complete). The full docstrings",
        "are in [the rendered reference](api_autodoc.md); regenerate this page with",
        "`.venv/bin/python docs/gen_api.py`.",
        "",
    ]
    skipped = []
    for name in mods:
        try:
            mod = importlib.import_module(name)
        except Exception as e:
            skipped.append((name, f"{type(e).__name__}: {e}"))
            continue
        rows = _rows(mod)
        if not rows:
            continue
        out += [
            f"## `{name}`",
            "",
            _summary(mod),
            "",
            "| name | kind | summary | MPI |",
            "|---|---|---|---|",
        ]
        out += [f"| {n} | {k} | {s} | {c} |" for n, k, s, c in rows]
        out.append("")
    if skipped:
        out += ["## Not importable where this page was generated", ""]
        out += [f"- `{n}`: {why}" for n, why in skipped]
        out.append("")
    (ROOT / "docs" / "api.md").write_text("\n".join(out))
    print(f"docs/api.md: {len(mods) - len(skipped)} modules, {len(skipped)} skipped")


if __name__ == "__main__":
    main()
