"""The results log: every benchmark appends what it measured, dated, with the host it ran on.

Figures of a shared 2-core machine are figures of its host: each entry names the host (CPU model,
cores, kernel), the load average at the start, the exact command, and the benchmark's lines, so
that a figure quoted in the README can be traced to the run that gave it.  The file is
``docs/results-log.md`` of the checkout (``$PAM_ROOT``), or ``--log FILE``; ``--log -`` writes none.
"""
from __future__ import annotations

import datetime
import os
import platform
import shlex
import sys

from pam_core import durable
from pam_ros.isolation import DEFAULT_TRANSPORT


def host() -> str:
    model = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores, Linux {platform.release()}, Python {platform.python_version()}"


def default_path() -> str | None:
    root = os.environ.get("PAM_ROOT")
    return os.path.join(root, "docs", "results-log.md") if root else None


def append(title: str, lines, path: str | None = None, load: str = "") -> str | None:
    """Append one dated entry; returns the path written (None when logging is off)."""
    path = default_path() if path is None else path
    if not path or path == "-":
        return None
    new = not os.path.exists(path)
    durable.make_folder(os.path.dirname(os.path.abspath(path)))
    parts = []
    if new:
        parts.append("# Results log\n\nWritten by the benchmark commands (newest last); each entry names its host, "
                     "the load at its start and the command that gave it. The README quotes from here.\n")
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    parts.append(f"\n## {stamp}: {title}\n\n")
    parts.append(f"- host: {host()}\n")
    if load:
        parts.append(f"- {load}\n")
    # what shapes every realtime figure besides the host (pam_ros.isolation.isolated_env)
    parts.append(f"- DDS transport: {os.environ.get('PAM_DDS_TRANSPORT') or DEFAULT_TRANSPORT}\n")
    parts.append(f"- command: `{' '.join(shlex.quote(a) for a in [os.path.basename(sys.argv[0])] + sys.argv[1:])}`\n\n")
    parts.append("```\n" + "\n".join(lines) + "\n```\n")
    with durable.open_stream(path, append=True) as fh:      # the entry in one write, after the ones before
        fh.write("".join(parts))
    return path
