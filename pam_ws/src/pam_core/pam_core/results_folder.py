"""Whose results a folder holds: every tool that writes a results folder (``--out``) marks it with
the tool's name and refuses a folder another tool made.

The marker is ``.pam_results.json`` (``{"tool": NAME}``, written with pam_core.durable.write_atomic)
in the folder itself.  :func:`made_by` reads it; a folder made before markers is told by the
files only one tool writes (SIGNATURES, in order: an experiment's ``node_params.yaml``, a study's
``study.json``, ...).  :func:`check` raises :class:`ForeignResults` (a ValueError, one line naming
what it found and the tool) when the folder is another tool's; :func:`claim` checks, creates the
folder and marks it.  A tool's own folder passes: what it does with it (refuse, ``--force``,
resume) stays the tool's rule.  A marker that cannot be read, or is not one of these, is refused
too: nobody can say the folder is free.
"""
from __future__ import annotations

import json
import os

from pam_core import durable

MARKER = ".pam_results.json"
MAX_MARKER_BYTES = 4096
# the tools that write results folders (their program names)
TOOLS = ("pam_offline", "pam_experiment", "pam_study", "pam_report", "pam_loop_bench", "pam_soak",
         "pam_bench_law", "pam_conformance")


def _has(path: str, name: str) -> bool:
    return os.path.lexists(os.path.join(path, name))


# (tool, what it writes there, test): the folders made before markers, told by files only that tool writes
SIGNATURES = (
    ("pam_experiment", "node_params.yaml", lambda p: _has(p, "node_params.yaml")),
    ("pam_study", "study.json", lambda p: _has(p, "study.json") or _has(p, "chunks")),
    ("pam_soak", "lockstep/params.yaml", lambda p: _has(p, "lockstep/params.yaml") or _has(p, "realtime/params.yaml")),
    ("pam_loop_bench", "floor_* folders", lambda p: any(e.startswith("floor_") for e in os.listdir(p))),
    ("pam_experiment", "weights/", lambda p: _has(p, "weights")),         # only the ILC node learns into OUT
    ("pam_offline", "summary.json", lambda p: _has(p, "summary.json")),
    ("pam_bench_law", "comparison.json without summary.json", lambda p: _has(p, "comparison.json")),
    ("pam_report", "index.html without summary.json", lambda p: _has(p, "index.html")),
)


class ForeignResults(ValueError):
    """A results folder another tool made (or whose maker cannot be read)."""


def read_marker(path: str) -> str | None:
    """The tool named by ``path``'s marker; None without one; ForeignResults for a marker that is
    not a readable ``{"tool": <one of TOOLS>}``."""
    marker = os.path.join(path, MARKER)
    if not os.path.lexists(marker):
        return None
    try:
        if not os.path.isfile(marker) or os.path.getsize(marker) > MAX_MARKER_BYTES:
            raise ValueError(f"not a file of at most {MAX_MARKER_BYTES} bytes")
        with open(marker, encoding="utf-8") as fh:
            tool = json.load(fh).get("tool")
    except (OSError, ValueError, AttributeError, RecursionError) as exc:
        raise ForeignResults(f"{marker}: not a readable results marker ({type(exc).__name__}); "
                             f"whose results the folder holds is unknown") from None
    if tool not in TOOLS:
        raise ForeignResults(f"{marker}: names {str(tool)[:40]!r}, not one of {', '.join(TOOLS)}")
    return tool


def made_by(path: str) -> tuple[str, str] | None:
    """(tool, what says so) of the results in folder ``path``: its marker, else the first of
    SIGNATURES it holds; None for a folder that is absent, empty or holds no tool's results."""
    if not os.path.isdir(path):
        return None
    tool = read_marker(path)
    if tool is not None:
        return tool, f"its marker {MARKER}"
    for tool, what, holds in SIGNATURES:
        if holds(path):
            return tool, what
    return None


def check(path: str, tool: str, option: str = "--out") -> None:
    """ForeignResults unless folder ``path`` is absent, holds no tool's results, or ``tool``'s."""
    if tool not in TOOLS:
        raise ValueError(f"tool must be one of {TOOLS}, not {tool!r}")
    try:
        found = made_by(path)
    except ForeignResults as exc:
        raise ForeignResults(f"{option} {path}: {exc}; {tool} does not write into it") from None
    except OSError as exc:
        raise ForeignResults(f"{option} {path}: cannot be read ({exc.strerror or exc})") from None
    if found is not None and found[0] != tool:
        other, what = found
        raise ForeignResults(f"{option} {path}: holds the results of {other} ({what}); {tool} does not "
                             f"write into another tool's folder: choose another one")


def mark(path: str, tool: str) -> None:
    """Write ``path``'s marker naming ``tool`` (the folder exists)."""
    durable.write_atomic(os.path.join(path, MARKER), json.dumps({"tool": tool}) + "\n")


def claim(path: str, tool: str, option: str = "--out") -> None:
    """:func:`check`, then create folder ``path`` if needed and mark it as ``tool``'s."""
    check(path, tool, option)
    os.makedirs(path, exist_ok=True)
    if read_marker(path) != tool:
        mark(path, tool)


def refusal(path: str, tool: str, option: str = "--out", claim_it: bool = True) -> str | None:
    """For a tool's main(): None once folder ``path`` is ``tool``'s (claimed, or with ``claim_it``
    False only checked), else the one line saying why not (the tool prints it and exits 2); a
    folder or marker that cannot be written raises durable.WriteFailed (the tool exits 4)."""
    try:
        (claim if claim_it else check)(path, tool, option)
    except ForeignResults as exc:
        return str(exc)
    except durable.WriteFailed:
        raise                                   # the tool stops as at any write: exit 4
    except OSError as exc:
        if claim_it:
            raise durable.WriteFailed(path, exc) from exc
        return f"{option} {path}: cannot be read ({exc.strerror or exc})"
    return None


def start(path: str, tool: str, option: str = "--out") -> int | None:
    """For a tool's main() before it runs: None once folder ``path`` is ``tool``'s, else the exit
    status after one line on stderr: 2 for another tool's folder, durable.EXIT_WRITE_FAILED for a
    folder or marker that cannot be written."""
    import sys

    try:
        why = refusal(path, tool, option)
    except durable.WriteFailed as exc:
        print(f"[{tool}] stopped: {exc}", file=sys.stderr, flush=True)
        return durable.EXIT_WRITE_FAILED
    if why is not None:
        print(f"{tool}: {why}", file=sys.stderr)
        return 2
    return None
