"""``captures.csv``: one row per captured pose (DESIGN.md, "File formats").

Columns (header row, any order; extra columns are ignored):
``pose``, ``azimuth_deg``, ``inclination_deg``, ``toolface_deg`` (the stand's read-back),
``acc_x`` … ``acc_z``, ``mag_x`` … ``mag_z`` (mean raw counts over the window, may be
fractional), ``samples`` (how many were averaged); optional ``acc_x_std`` … ``acc_z_std``
and ``mag_x_std`` … ``mag_z_std`` (sample standard deviations, counts; each sensor's
three together or not at all), ``acc_effective_samples`` and ``mag_effective_samples``
(the standard error of each mean is its std over √ of these — the samples'
autocorrelation taken into account, pooled over the poses of the file and widened for
the few independent values it rests on, ``calib.noise`` — without them, over
√samples), ``temperature_c``, ``t_start``, ``t_end`` (station clock, seconds).

- ``read_captures(path)`` validates everything into a frozen ``Captures``; any problem
  is a ``CapturesError`` naming the file, the line, the pose and the column.
- ``CaptureLog(path)`` is what a capture procedure writes with: the header once, then
  one row per pose as it is taken, each flushed and fsynced, so a crash loses at most
  the pose in progress; ``resume=True`` continues a file after a crash (dropping a
  half-written last line).
- ``write_captures(path, captures)`` writes a whole file atomically (temp + rename).
- ``overlay(captures, recaptured)``: the captures with the poses captured again in their
  place (the EOL recaptures poses the fit finds inconsistent, into ``recaptures-N.csv``).
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import re
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

import numpy as np
from numpy.typing import NDArray

from calib.frames import Pose
from calib.noise import mean_standard_error, pooled_effective_samples, variance_factor
from rig.devices import SampleBlock
from rig.errors import BadInput
from rig.files import consume, fsync_dir, records_io, write_atomic

POSE_COLUMNS = ("azimuth_deg", "inclination_deg", "toolface_deg")
ACC_COLUMNS = ("acc_x", "acc_y", "acc_z")
MAG_COLUMNS = ("mag_x", "mag_y", "mag_z")
REQUIRED = ("pose", *POSE_COLUMNS, *ACC_COLUMNS, *MAG_COLUMNS, "samples")
ACC_STD_COLUMNS = tuple(f"{c}_std" for c in ACC_COLUMNS)
MAG_STD_COLUMNS = tuple(f"{c}_std" for c in MAG_COLUMNS)
EFFECTIVE_COLUMNS = ("acc_effective_samples", "mag_effective_samples")
SCALAR_COLUMNS = (*EFFECTIVE_COLUMNS, "temperature_c", "t_start", "t_end")
ALL_COLUMNS = REQUIRED + ACC_STD_COLUMNS + MAG_STD_COLUMNS + SCALAR_COLUMNS

# The noise of a mean can never be below the quantisation of INTEGER16 counts (1/√12),
# even when every sample in the window was the same integer.
QUANTISATION_STD_COUNTS = 1.0 / math.sqrt(12.0)

# What a captures file can hold: a few thousand poses are a big calibration; a file over
# these bounds is refused before it is parsed (it would take minutes and gigabytes).
MAX_FILE_BYTES = 32 * 1024 * 1024
MAX_ROWS = 100_000
MAX_SAMPLES = 10**9  # samples averaged in one pose
# A number as the station writes it: ASCII digits, no "1_000" (float() reads that), no
# Arabic-Indic or full-width digits, no "nan"/"inf".
NUMBER = re.compile(r"[+-]?([0-9]+(\.[0-9]*)?|\.[0-9]+)([eE][+-]?[0-9]{1,3})?")
# How large each column's values can be: degrees, counts (means and sample standard
# deviations) of any probe — a driver declares its own range (rig.devices
# ProbeCapabilities.counts_range, INTEGER16 for the INC-3AM): 32-bit counts bound them
# all — °C, clock seconds, samples (a sign or a fraction is checked apart).
MAX_COUNTS = float(2**31)
BOUNDS = {
    **dict.fromkeys(POSE_COLUMNS, (-1e4, 1e4)),
    **dict.fromkeys(ACC_COLUMNS + MAG_COLUMNS, (-MAX_COUNTS, MAX_COUNTS)),
    **dict.fromkeys(ACC_STD_COLUMNS + MAG_STD_COLUMNS, (-2 * MAX_COUNTS, 2 * MAX_COUNTS)),
    "temperature_c": (-273.15, 1000.0),
    **dict.fromkeys(EFFECTIVE_COLUMNS, (0.0, MAX_SAMPLES)),
    "t_start": (-1e12, 1e12),
    "t_end": (-1e12, 1e12),
    "samples": (-MAX_SAMPLES, MAX_SAMPLES),
}


class CapturesError(BadInput):
    """A captures file that cannot be read or written as asked."""


Triple = tuple[float, float, float]


@dataclass(frozen=True)
class CaptureRow:
    """One captured pose."""

    pose: str
    readback: Pose
    acc: Triple
    mag: Triple
    samples: int
    acc_std: Triple | None = None
    mag_std: Triple | None = None
    acc_effective_samples: float | None = None
    mag_effective_samples: float | None = None
    temperature_c: float | None = None
    t_start: float | None = None
    t_end: float | None = None

    @classmethod
    def from_block(cls, pose: str, readback: Pose, block: SampleBlock) -> CaptureRow:
        """The row of a pose from its samples: means, standard deviations, the effective
        sample size of each sensor's mean (from the samples' autocorrelation), times."""
        if len(block) < 2:
            raise CapturesError(f"pose {pose!r}: need at least 2 samples, got {len(block)}")

        def triple(a: NDArray) -> Triple:
            return (float(a[0]), float(a[1]), float(a[2]))

        n = len(block)
        # Var(mean) = σ²·f/n and E[s²] = σ²·(n − f)/(n − 1): std/√(effective) is the
        # standard error of the mean, std the plain sample std
        f = [variance_factor(x) for x in (block.acc, block.mag)]
        effective = [float(np.clip(n * (n - k) / ((n - 1) * k), 1.0, n)) for k in f]
        return cls(
            pose=pose,
            readback=readback,
            acc=triple(block.acc.mean(axis=0)),
            mag=triple(block.mag.mean(axis=0)),
            samples=len(block),
            acc_std=triple(block.acc.std(axis=0, ddof=1)),
            mag_std=triple(block.mag.std(axis=0, ddof=1)),
            acc_effective_samples=effective[0],
            mag_effective_samples=effective[1],
            temperature_c=float(np.mean(block.temperature_c)),
            t_start=float(block.host_time_s[0]),
            t_end=float(block.host_time_s[-1]),
        )

    def values(self) -> dict[str, object]:
        """Column → value (None where the row has no value)."""
        p = self.readback
        out: dict[str, object] = {
            "pose": self.pose,
            "azimuth_deg": p.azimuth_deg,
            "inclination_deg": p.inclination_deg,
            "toolface_deg": p.toolface_deg,
            "samples": self.samples,
            "acc_effective_samples": self.acc_effective_samples,
            "mag_effective_samples": self.mag_effective_samples,
            "temperature_c": self.temperature_c,
            "t_start": self.t_start,
            "t_end": self.t_end,
        }
        for names, triple in (
            (ACC_COLUMNS, self.acc),
            (MAG_COLUMNS, self.mag),
            (ACC_STD_COLUMNS, self.acc_std),
            (MAG_STD_COLUMNS, self.mag_std),
        ):
            for i, name in enumerate(names):
                out[name] = None if triple is None else triple[i]
        return out


@dataclass(frozen=True, eq=False)
class Captures:
    """The captures of a run, as arrays (one row per pose)."""

    pose_ids: tuple[str, ...]
    poses_deg: NDArray[np.float64]  # (n, 3) read-back azimuth, inclination, toolface
    acc: NDArray[np.float64]  # (n, 3) mean raw counts
    mag: NDArray[np.float64]  # (n, 3)
    samples: NDArray[np.int64]  # (n,)
    acc_std: NDArray[np.float64] | None = None  # (n, 3) sample std, counts
    mag_std: NDArray[np.float64] | None = None
    acc_effective_samples: NDArray[np.float64] | None = None  # (n,) see the module doc
    mag_effective_samples: NDArray[np.float64] | None = None
    temperature_c: NDArray[np.float64] | None = None  # (n,)
    t_start: NDArray[np.float64] | None = None
    t_end: NDArray[np.float64] | None = None
    source: str = ""

    def __post_init__(self) -> None:
        n = len(self.pose_ids)
        shapes = dict.fromkeys(("poses_deg", "acc", "mag", "acc_std", "mag_std"), (n, 3))
        shapes |= dict.fromkeys(("samples", *SCALAR_COLUMNS), (n,))
        for name, shape in shapes.items():
            value = getattr(self, name)
            if value is None:
                continue
            a = np.array(value, dtype=np.int64 if name == "samples" else float)  # a copy
            if a.shape != shape:
                raise ValueError(f"Captures.{name}: expected shape {shape}, got {a.shape}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return len(self.pose_ids)

    def acc_sigma_counts(self) -> NDArray[np.float64] | None:
        """Standard error of each accelerometer mean, counts (None without std columns):
        std/√(effective samples), or std/√samples without that column."""
        return self._sigma(self.acc_std, self.acc_effective_samples)

    def mag_sigma_counts(self) -> NDArray[np.float64] | None:
        return self._sigma(self.mag_std, self.mag_effective_samples)

    def _sigma(self, std: NDArray | None, effective: NDArray | None) -> NDArray | None:
        if std is None:
            return None
        if effective is None:
            return np.maximum(std, QUANTISATION_STD_COUNTS) / np.sqrt(self.samples)[:, None]
        pooled = pooled_effective_samples(effective, self.samples)  # the tour's vibration
        return mean_standard_error(std, self.samples[:, None], pooled[:, None])

    def rows(self) -> Iterator[CaptureRow]:
        def t(a: NDArray | None, i: int) -> Triple | None:
            return None if a is None else (float(a[i, 0]), float(a[i, 1]), float(a[i, 2]))

        def s(a: NDArray | None, i: int) -> float | None:
            return None if a is None else float(a[i])

        for i, pid in enumerate(self.pose_ids):
            yield CaptureRow(
                pid,
                Pose(*(float(x) for x in self.poses_deg[i])),
                t(self.acc, i),  # type: ignore[arg-type]
                t(self.mag, i),  # type: ignore[arg-type]
                int(self.samples[i]),
                t(self.acc_std, i),
                t(self.mag_std, i),
                s(self.acc_effective_samples, i),
                s(self.mag_effective_samples, i),
                s(self.temperature_c, i),
                s(self.t_start, i),
                s(self.t_end, i),
            )

    @classmethod
    def from_rows(cls, rows: Iterable[CaptureRow], source: str = "") -> Captures:
        """Arrays from rows; an optional column is kept only if every row has it."""
        rows = list(rows)
        if not rows:
            raise CapturesError(f"{source or 'captures'}: no captured poses")

        def optional(get: Callable[[CaptureRow], object]) -> NDArray | None:
            values = [get(r) for r in rows]
            return None if any(v is None for v in values) else np.array(values, dtype=float)

        return cls(
            pose_ids=tuple(r.pose for r in rows),
            poses_deg=np.array(
                [
                    (r.readback.azimuth_deg, r.readback.inclination_deg, r.readback.toolface_deg)
                    for r in rows
                ],
                dtype=float,
            ),
            acc=np.array([r.acc for r in rows], dtype=float),
            mag=np.array([r.mag for r in rows], dtype=float),
            samples=np.array([r.samples for r in rows], dtype=np.int64),
            acc_std=optional(lambda r: r.acc_std),
            mag_std=optional(lambda r: r.mag_std),
            acc_effective_samples=optional(lambda r: r.acc_effective_samples),
            mag_effective_samples=optional(lambda r: r.mag_effective_samples),
            temperature_c=optional(lambda r: r.temperature_c),
            t_start=optional(lambda r: r.t_start),
            t_end=optional(lambda r: r.t_end),
            source=source,
        )

    def capture_order(self) -> NDArray[np.int64]:
        """The rows in the order they were taken: by ``t_start`` when the file has it."""
        if self.t_start is None:
            return np.arange(len(self))
        return np.argsort(self.t_start, kind="stable")

    def columns(self) -> tuple[str, ...]:
        """The columns this data fills, in the canonical order."""
        cols = list(REQUIRED)
        if self.acc_std is not None:
            cols += ACC_STD_COLUMNS
        if self.mag_std is not None:
            cols += MAG_STD_COLUMNS
        cols += [c for c in SCALAR_COLUMNS if getattr(self, c) is not None]
        return tuple(cols)


def overlay(captures: Captures, recaptured: Captures) -> Captures:
    """``captures`` with each pose of ``recaptured`` in place of its first capture."""
    newer = {r.pose: r for r in recaptured.rows()}
    unknown = [p for p in newer if p not in captures.pose_ids]
    if unknown:
        raise CapturesError(
            f"{recaptured.source}: pose {unknown[0]!r} was recaptured but is not in "
            f"{captures.source}"
        )
    rows = [newer.get(r.pose, r) for r in captures.rows()]
    return Captures.from_rows(rows, captures.source)


# ---------------------------------------------------------------- reading


def read_captures(path: str | Path) -> Captures:
    path = Path(path)
    try:
        with path.open("rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise CapturesError(f"{path}: cannot read the captures ({exc.strerror})") from exc
    if len(data) > MAX_FILE_BYTES:
        raise CapturesError(
            f"{path}: more than {MAX_FILE_BYTES // (1024 * 1024)} MiB, larger than any "
            f"captures file (at most {MAX_ROWS} poses)"
        )
    try:
        text = data.decode("utf-8-sig")  # tolerate the BOM spreadsheets write
    except UnicodeDecodeError as exc:
        raise CapturesError(f"{path}: not a UTF-8 text file ({exc.reason})") from exc
    return parse_captures(text, str(path))


def parse_captures(text: str, source: str = "captures.csv") -> Captures:
    try:
        return _parse(text, source)
    except csv.Error as exc:  # e.g. a quoted field longer than the csv module takes
        raise CapturesError(f"{source}: not a CSV file the station reads ({exc})") from None


def _parse(text: str, source: str) -> Captures:
    reader = csv.reader(io.StringIO(text, newline=""))
    header = next(reader, None)
    if header is None or not any(h.strip() for h in header):
        raise CapturesError(f"{source}: empty file (expected a header row)")
    names = [h.strip() for h in header]
    index: dict[str, int] = {}
    for i, name in enumerate(names):
        if name in index and name in ALL_COLUMNS:
            raise CapturesError(f"{source}: line 1: column {name!r} appears twice")
        index.setdefault(name, i)
    missing = [c for c in REQUIRED if c not in index]
    if missing:
        raise CapturesError(f"{source}: line 1: missing column(s) {', '.join(missing)}")
    for group in (ACC_STD_COLUMNS, MAG_STD_COLUMNS):
        present = [c for c in group if c in index]
        if present and len(present) < 3:
            absent = [c for c in group if c not in index]
            raise CapturesError(
                f"{source}: line 1: {', '.join(present)} without {', '.join(absent)} "
                "(a sensor's standard deviations come as all three axes or none)"
            )
    rows: list[CaptureRow] = []
    first_line: dict[str, int] = {}
    for cells in reader:
        line = reader.line_num
        if not any(c.strip() for c in cells):
            continue  # blank line
        if len(rows) >= MAX_ROWS:
            raise CapturesError(f"{source}: line {line}: more than {MAX_ROWS} poses")
        row = _parse_row(cells, index, len(names), source, line)
        if row.pose in first_line:
            raise CapturesError(
                f"{source}: line {line}: pose {row.pose!r} already captured on line "
                f"{first_line[row.pose]}"
            )
        first_line[row.pose] = line
        rows.append(row)
    if not rows:
        raise CapturesError(f"{source}: no captured poses (only a header)")
    return Captures.from_rows(rows, source)


def _parse_row(
    cells: list[str], index: dict[str, int], width: int, source: str, line: int
) -> CaptureRow:
    def cell(column: str) -> str:
        i = index[column]
        if i >= len(cells):
            raise CapturesError(
                f"{where}: {column}: missing (the row has {len(cells)} cells, the header {width})"
            )
        return cells[i].strip()

    where = f"{source}: line {line}"
    pose = cell("pose")
    where = f"{source}: line {line} (pose {pose!r})" if pose else where
    if not pose:
        raise CapturesError(f"{where}: pose: empty")

    def number(column: str) -> float:
        text = cell(column)
        if not text:
            raise CapturesError(f"{where}: {column}: empty")
        if not NUMBER.fullmatch(text):
            finite = text.lower().lstrip("+-") not in ("nan", "inf", "infinity")
            what = "a number" if finite else "a finite number"
            raise CapturesError(f"{where}: {column}: {_clip(text)!r} is not {what}")
        value = float(text)
        lo, hi = BOUNDS[column]
        if not lo <= value <= hi:  # also inf: "1e999"
            raise CapturesError(
                f"{where}: {column}: {_clip(text)} is outside {lo:.10g} … {hi:.10g}"
            )
        return value

    def triple(columns: Sequence[str]) -> Triple | None:
        if columns[0] not in index:
            return None
        return (number(columns[0]), number(columns[1]), number(columns[2]))

    samples = number("samples")
    if samples != int(samples) or samples < 1:
        raise CapturesError(f"{where}: samples: expected a whole number ≥ 1, got {samples:g}")
    stds = (triple(ACC_STD_COLUMNS), triple(MAG_STD_COLUMNS))
    for columns, std in zip((ACC_STD_COLUMNS, MAG_STD_COLUMNS), stds, strict=True):
        if std is not None and min(std) < 0:
            column = columns[int(np.argmin(std))]
            raise CapturesError(f"{where}: {column}: a standard deviation cannot be negative")
    scalars = {c: number(c) if c in index else None for c in SCALAR_COLUMNS}
    return CaptureRow(
        pose=pose,
        readback=Pose(*triple(POSE_COLUMNS)),  # type: ignore[misc]
        acc=triple(ACC_COLUMNS),  # type: ignore[arg-type]
        mag=triple(MAG_COLUMNS),  # type: ignore[arg-type]
        samples=int(samples),
        acc_std=stds[0],
        mag_std=stds[1],
        **scalars,  # type: ignore[arg-type]
    )


def _clip(text: str, limit: int = 40) -> str:
    return text if len(text) <= limit else f"{text[:limit]}… ({len(text)} characters)"


# ---------------------------------------------------------------- writing


def _cell(value: object) -> str:
    if isinstance(value, bool):
        raise ValueError(f"cannot write the boolean {value!r} as a number")
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        if not math.isfinite(value):
            raise ValueError(f"cannot write the non-finite value {value!r}")
        return repr(float(value))  # the shortest text that reads back to the same float
    return str(value)


def _csv_line(cells: Sequence[str]) -> str:
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerow(cells)
    return out.getvalue()


def _line(values: dict[str, object], columns: Sequence[str]) -> str:
    missing = [c for c in columns if values.get(c) is None]
    if missing:
        raise ValueError(f"pose {values.get('pose')!r}: no value for {', '.join(missing)}")
    return _csv_line([_cell(values[c]) for c in columns])


def write_captures(path: str | Path, captures: Captures) -> None:
    """Write the whole file atomically: a reader sees the old file or the new one."""
    path = Path(path)
    columns = captures.columns()
    text = _csv_line(columns) + "".join(_line(r.values(), columns) for r in captures.rows())
    write_atomic(path, text)


class CaptureLog:
    """Appends captured poses to ``captures.csv`` as they are taken, durably.

    The columns are fixed when the log is opened (``with_std``, ``with_temperature``,
    ``with_times``). A new file gets the header; an existing one is refused unless
    ``resume=True``, in which case its header must match and a half-written last line (a
    crash mid-write) is cut off. ``pose_ids`` are the poses already in the file.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        with_std: bool = True,
        with_temperature: bool = True,
        with_times: bool = True,
        resume: bool = False,
    ) -> None:
        self.path = Path(path)
        cols = list(REQUIRED)
        if with_std:
            cols += ACC_STD_COLUMNS + MAG_STD_COLUMNS + EFFECTIVE_COLUMNS
        if with_temperature:
            cols.append("temperature_c")
        if with_times:
            cols += ["t_start", "t_end"]
        self.columns: tuple[str, ...] = tuple(cols)
        self.dropped_partial_line = False
        self.pose_ids: list[str] = []
        header = _csv_line(self.columns)
        exists = self.path.exists() and self.path.stat().st_size > 0
        if exists and not resume:
            raise CapturesError(f"{self.path}: already exists (resume it, or choose a new file)")
        needs_header = not exists or self._recover(header.encode())
        with records_io(self.path, "open"):
            self._file = open(self.path, "a", encoding="utf-8", newline="")  # noqa: SIM115
        if needs_header:
            self._write(header)
            with records_io(self.path.parent, "sync"):
                fsync_dir(self.path.parent)

    def _recover(self, header: bytes) -> bool:
        """Check an existing file, then cut a half-written last line; True if it needs a header.

        Nothing is changed in a file that is refused.
        """
        data = self.path.read_bytes()
        complete = data[: data.rfind(b"\n") + 1]
        if complete and not complete.startswith(header):
            raise CapturesError(
                f"{self.path}: its header is not the one this log writes "
                f"({header.decode().strip()!r}); not resuming into it"
            )
        if complete not in (b"", header):
            self.pose_ids = list(parse_captures(complete.decode(), str(self.path)).pose_ids)
        if complete != data:
            with open(self.path, "r+b") as f:
                f.truncate(len(complete))
                f.flush()
                os.fsync(f.fileno())
            self.dropped_partial_line = True
        return not complete  # empty: the crash came while writing the header

    def _write(self, text: str) -> None:
        with records_io(self.path):
            consume(self.path, len(text))
            self._file.write(text)
            self._file.flush()
            os.fsync(self._file.fileno())

    def append(self, row: CaptureRow) -> None:
        """Write one pose and make it durable before returning."""
        if row.pose in self.pose_ids:
            raise CapturesError(f"{self.path}: pose {row.pose!r} is already in the file")
        self._write(_line(row.values(), self.columns))
        self.pose_ids.append(row.pose)

    def close(self) -> None:
        # every line was fsynced as it came; a close that fails only re-tries one whose
        # write already failed (and was raised)
        with contextlib.suppress(OSError):
            self._file.close()

    def __enter__(self) -> CaptureLog:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


SAMPLE_COLUMNS = ("pose", "counter", "host_time_s", *ACC_COLUMNS, *MAG_COLUMNS, "temperature_c")


class SampleLog:
    """Keeps the raw samples behind each captured pose (``samples.csv`` beside
    ``captures.csv``, DESIGN.md): one row per sample with its pose, appended and fsynced per
    pose like the captures themselves."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise CapturesError(f"{self.path}: already exists")
        with records_io(self.path, "open"):
            self._file = open(self.path, "w", encoding="utf-8", newline="")  # noqa: SIM115
        self._write(_csv_line(SAMPLE_COLUMNS))

    def _write(self, text: str) -> None:
        with records_io(self.path):
            consume(self.path, len(text))
            self._file.write(text)
            self._file.flush()
            os.fsync(self._file.fileno())

    def append(self, pose: str, block: SampleBlock) -> None:
        rows = np.column_stack(
            [block.counter, block.host_time_s, block.acc, block.mag, block.temperature_c]
        )
        def cell(v: float) -> str:
            return "" if not math.isfinite(v) else _cell(v)  # a sample without temperature

        self._write(
            "".join(_csv_line([pose, str(int(r[0])), *(cell(v) for v in r[1:])]) for r in rows)
        )

    def close(self) -> None:
        # every line was fsynced as it came; a close that fails only re-tries one whose
        # write already failed (and was raised)
        with contextlib.suppress(OSError):
            self._file.close()

    def __enter__(self) -> SampleLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
