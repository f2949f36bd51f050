"""Strict JSON (RFC 8259) for every record pam_ws writes to a topic or a file: no NaN, no Infinity.

A value that is missing or not finite (a metric of a trial aborted before its first sample, a
percentile of no latencies) is written as ``null``; readers turn ``null`` back into a number with
:func:`number` where they compute with it.  One encoder for the topics (pam_contract.contract's
``json_msg``) and the files (summary.json, comparison.json, ...): browsers, ``jq`` and Foxglove
reject the ``NaN`` tokens that Python's ``json`` writes by default.
"""
from __future__ import annotations

import json
import math

import numpy as np

from pam_core import durable


def clean(value):
    """``value`` with every non-finite float replaced by None, numpy scalars and arrays made plain
    Python (dict keys as strings, tuples as lists)."""
    if isinstance(value, dict):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return clean(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


def dumps(record, **kwargs) -> str:
    """Strict JSON text of ``record`` (non-finite numbers as null); raises ValueError on anything
    that is still not representable."""
    return json.dumps(clean(record), allow_nan=False, **kwargs)


def _refuse_constant(name: str):
    raise ValueError(f"not strict JSON: {name}")


def loads(text: str | bytes):
    """Parse strict JSON: ValueError on ``NaN``, ``Infinity`` or ``-Infinity``."""
    return json.loads(text, parse_constant=_refuse_constant)


def write(path: str, record, indent: int | None = 1) -> str:
    """Write ``record`` to ``path`` as strict JSON, atomically (a reader sees the old file or the
    new one, never half of one; :class:`pam_core.durable.WriteFailed` when it cannot be written)."""
    return durable.write_atomic(path, dumps(record, indent=indent))


def read(path: str):
    with open(path) as fh:
        return loads(fh.read())


def number(value, default: float = math.nan) -> float:
    """A number read from strict JSON: ``null`` (missing, or not finite when written) -> ``default``."""
    return default if value is None else float(value)
