"""Recorded grasp attempts from a file: the boundary where real measurements come in.

A recording is one row per attempt, in the order the attempts were made:

========== ============================================================================
column     meaning
========== ============================================================================
x, y       gripper position of the grasp in the nominal (world) frame, scenario units
theta      gripper orientation in **degrees**
d1, d2     measured contact distances of finger 1 and 2: within ``[0, gripper.max_opening]``
           for a finger that touched; ``0`` (its end of stroke) for one that did not
touched1,  whether the finger reported a contact: ``0``/``1``/``true``/``false``
touched2
stable     optional: the observed outcome of lifting at this grasp, ``0``/``1``, or empty
           when the robot did not lift
========== ============================================================================

Files are CSV (a header row with these names, comma-separated) or JSON (a list of objects
with the same keys; ``stable`` may be ``null`` or missing).  :func:`read_observations`
validates every cell and raises :class:`ObservationFileError` with the message
``FILE:LINE: <column>: <what is wrong>`` on the first bad one, so a malformed recording never
reaches an engine; :meth:`Recording.check_physics` then refuses, the same way, a reading that the
scenario's gripper cannot make (:mod:`probgrasp.models.physics`).  :func:`write_observations`
writes the CSV form.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from probgrasp.models.physics import MeasurementError, check_reading, radians_warning, stroke

__all__ = [
    "COLUMNS",
    "OPTIONAL_COLUMNS",
    "ObservationFileError",
    "Recording",
    "read_observations",
    "write_observations",
    "parse_flag",
]

COLUMNS = ("x", "y", "theta", "d1", "d2", "touched1", "touched2")
OPTIONAL_COLUMNS = ("stable",)
_NUMERIC = ("x", "y", "theta", "d1", "d2")
_FLAGS = ("touched1", "touched2")
_TRUE = ("1", "true")
_FALSE = ("0", "false")


class ObservationFileError(MeasurementError):
    """A recording is malformed; the message is ``FILE:LINE: <column>: <what is wrong>``
    (``FILE: <what>`` when the file cannot be read)."""


@dataclass(frozen=True)
class Recording:
    """Validated attempts of a recording (NumPy arrays, one row per attempt)."""

    path: str
    grasp: np.ndarray  # (T, 3) x, y, theta_deg
    distance: np.ndarray  # (T, 2)
    touched: np.ndarray  # (T, 2) bool
    stable: np.ndarray  # (T,) float: 0/1 where observed, NaN where not
    lines: tuple  # (T,) the file line of each attempt

    def __len__(self) -> int:
        return int(self.grasp.shape[0])

    @property
    def has_outcomes(self) -> bool:
        return bool(np.any(~np.isnan(self.stable)))

    def observations(self, capacity: int | None = None):
        """The attempts as an :class:`~probgrasp.models.observations.Observations` buffer
        (observed outcomes included)."""
        # imported here: reading and validating a recording needs no JAX, a refusal stays light
        from probgrasp.models.observations import Observations

        return Observations.from_arrays(self.grasp, self.distance, self.touched, capacity=capacity,
                                        stable=self.stable)

    def check_physics(self, scenario) -> list[str]:
        """Refuse a reading the scenario's gripper cannot make (:func:`models.physics.check_reading`),
        as :class:`ObservationFileError` ``FILE:LINE: <column>: <what>``; returns the warnings
        (``FILE: theta: ...`` when the angles look like radians)."""
        top = stroke(scenario)
        for i in range(len(self)):
            try:
                check_reading(self.distance[i], self.touched[i], top)
            except MeasurementError as e:
                raise ObservationFileError(f"{self.path}:{self.lines[i]}: {e}") from None
        warning = radians_warning(self.grasp[:, 2], self.path)
        return [] if warning is None else [warning]

    def rows(self) -> list[dict]:
        """One plain dict per attempt (the JSON form; ``stable`` None where not observed)."""
        out = []
        for i in range(len(self)):
            s = self.stable[i]
            out.append({"x": float(self.grasp[i, 0]), "y": float(self.grasp[i, 1]),
                        "theta": float(self.grasp[i, 2]), "d1": float(self.distance[i, 0]),
                        "d2": float(self.distance[i, 1]), "touched1": bool(self.touched[i, 0]),
                        "touched2": bool(self.touched[i, 1]),
                        "stable": None if np.isnan(s) else int(s)})
        return out


def parse_flag(text, what: str = "value", *, allow_empty: bool = False):
    """``0/1/true/false`` (any case, or a JSON bool/0/1) -> bool; None for empty when allowed.

    Raises ``ValueError`` with a message naming the accepted spellings.
    """
    if isinstance(text, bool):
        return text
    if text is None:
        if allow_empty:
            return None
        raise ValueError("is empty; expected 0, 1, true or false")
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        if text in (0, 1):
            return bool(text)
        raise ValueError(f"must be 0, 1, true or false, got {text!r}")
    t = str(text).strip().lower()
    if t == "" and allow_empty:
        return None
    if t in _TRUE:
        return True
    if t in _FALSE:
        return False
    raise ValueError(f"must be 0, 1, true or false, got {str(text)!r}")


def _number(value, column: str) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{column}: expected a number, got {json.dumps(value)}")
    if isinstance(value, (int, float)):
        x = float(value)
    else:
        text = "" if value is None else str(value).strip()
        if text == "":
            raise ValueError(f"{column}: is empty; expected a number")
        try:
            x = float(text)
        except ValueError:
            raise ValueError(f"{column}: {text!r} is not a number") from None
    if not math.isfinite(x):
        raise ValueError(f"{column}: must be finite, got {value}")
    if column in ("d1", "d2") and x < 0:
        raise ValueError(f"{column}: a distance must be >= 0, got {value}")
    return x


def _parse_row(row: dict) -> tuple:
    nums = [_number(row.get(c), c) for c in _NUMERIC]
    flags = []
    for c in _FLAGS:
        try:
            flags.append(parse_flag(row.get(c), c))
        except ValueError as e:
            raise ValueError(f"{c}: {e}") from None
    try:
        stable = parse_flag(row.get("stable"), "stable", allow_empty=True)
    except ValueError as e:
        raise ValueError(f"stable: {e}") from None
    return nums, flags, stable


def _check_columns(names, fail) -> None:
    missing = [c for c in COLUMNS if c not in names]
    unknown = [c for c in names if c not in COLUMNS + OPTIONAL_COLUMNS]
    if missing:
        fail(f"header: missing column{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
             f"(expected {','.join(COLUMNS)}[,stable])")
    if unknown:
        fail(f"header: unknown column{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} "
             f"(expected {','.join(COLUMNS)}[,stable])")
    dup = sorted({c for c in names if list(names).count(c) > 1})
    if dup:
        fail(f"header: column {', '.join(dup)} given more than once")


def _read_csv(path: str, text: str):
    def fail(msg, line=1):
        raise ObservationFileError(f"{path}:{line}: {msg}")

    lines = text.splitlines()
    first = next((i for i, ln in enumerate(lines) if ln.strip()), None)
    if first is None:
        fail(f"file is empty; expected a header {','.join(COLUMNS)}[,stable] and one row per attempt")
    header_line = lines[first]
    names = [c.strip() for c in next(csv.reader([header_line]))]
    if len(names) == 1:
        for sep, label in ((";", "semicolons"), ("\t", "tabs"), ("|", "bars"), (" ", "spaces")):
            if sep in header_line.strip():
                fail(f"header: columns are separated by {label}; expected commas "
                     f"({','.join(COLUMNS)}[,stable])", first + 1)
    _check_columns(names, lambda m: fail(m, first + 1))
    rows, numbers = [], []
    reader = csv.reader(io.StringIO("\n".join(lines[first + 1:])))
    for k, cells in enumerate(reader):
        line = first + 2 + k
        if not cells or all(not c.strip() for c in cells):
            continue
        if len(cells) != len(names):
            fail(f"row: expected {len(names)} comma-separated cells ({','.join(names)}), got "
                 f"{len(cells)}", line)
        rows.append(dict(zip(names, cells, strict=True)))
        numbers.append(line)
    return rows, numbers


def _read_json(path: str, text: str):
    def fail(msg, line=1):
        raise ObservationFileError(f"{path}:{line}: {msg}")

    if not text.strip():
        fail("file is empty; expected a JSON list of attempts")
    dec = json.JSONDecoder()
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        fail(f"invalid JSON: {e.msg} (column {e.colno})", e.lineno)
    if not isinstance(data, list):
        fail(f"expected a JSON list of attempts, got a {type(data).__name__}")
    # the line of each element: decode the list element by element from its text
    idx = text.index("[") + 1
    starts = []
    for _ in data:
        while text[idx] in " \t\r\n,":
            idx += 1
        starts.append(text.count("\n", 0, idx) + 1)
        _, idx = dec.raw_decode(text, idx)
    rows = []
    for item, line in zip(data, starts, strict=True):
        if not isinstance(item, dict):
            fail(f"attempt: expected an object with keys {','.join(COLUMNS)}, got "
                 f"{type(item).__name__}", line)
        missing = [c for c in COLUMNS if c not in item]
        unknown = [c for c in item if c not in COLUMNS + OPTIONAL_COLUMNS]
        if missing:
            fail(f"{missing[0]}: missing (an attempt needs {','.join(COLUMNS)}[,stable])", line)
        if unknown:
            fail(f"{unknown[0]}: unknown key (expected {','.join(COLUMNS)}[,stable])", line)
        rows.append(item)
    return rows, starts


def read_observations(path) -> Recording:
    """Read and validate a recording (CSV, or JSON for a ``.json`` file or one that starts
    with ``[``).  Raises :class:`ObservationFileError` ``FILE:LINE: <column>: <what>``."""
    p = Path(path)
    name = str(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ObservationFileError(f"{name}: file not found") from None
    except IsADirectoryError:
        raise ObservationFileError(f"{name}: is a directory, not a file") from None
    except OSError as e:
        raise ObservationFileError(f"{name}: cannot read ({e.strerror or e})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise ObservationFileError(f"{name}:{line}: not UTF-8 text") from None
    is_json = p.suffix.lower() == ".json" or text.lstrip().startswith("[")
    rows, lines = (_read_json if is_json else _read_csv)(name, text)
    if not rows:
        last = len(text.splitlines()) + (0 if is_json else 1)
        raise ObservationFileError(f"{name}:{max(last, 1)}: no attempts (expected one row per attempt)")
    grasp, distance, touched, stable = [], [], [], []
    for row, line in zip(rows, lines, strict=True):
        try:
            nums, flags, s = _parse_row(row)
        except ValueError as e:
            raise ObservationFileError(f"{name}:{line}: {e}") from None
        grasp.append(nums[:3])
        distance.append(nums[3:])
        touched.append(flags)
        stable.append(np.nan if s is None else float(s))
    return Recording(name, np.asarray(grasp, float), np.asarray(distance, float),
                     np.asarray(touched, bool), np.asarray(stable, float), tuple(lines))


def write_observations(path, grasp, distance, touched, stable=None) -> Path:
    """Write attempts as a CSV recording (``stable``: per attempt 0/1, or None/NaN for none)."""
    grasp, distance = np.asarray(grasp, float).reshape(-1, 3), np.asarray(distance, float).reshape(-1, 2)
    touched = np.asarray(touched, bool).reshape(-1, 2)
    n = grasp.shape[0]
    stable = [None] * n if stable is None else list(stable)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS + OPTIONAL_COLUMNS)
    for i in range(n):
        s = stable[i]
        s = "" if s is None or (isinstance(s, float) and math.isnan(s)) else int(bool(s))
        w.writerow([*(repr(float(v)) for v in grasp[i]), *(repr(float(v)) for v in distance[i]),
                    *(int(b) for b in touched[i]), s])
    p = Path(path)
    p.write_text(buf.getvalue())
    return p
