"""Measured bead counts: one CSV row per run, loaded into a jit-friendly dataset.

File format (documented in full in data/README.md): a header line, then one row per
run. Required columns are ``frequency_hz``, ``start`` (``uniform`` for the seed's
dots, ``clustered`` for its crosses) and ``count_1`` ... ``count_N`` (beads found in
each box after the run). Optional: ``run``, ``n_boxes``, ``topology``,
``amplitude_mm``, ``shake_time_s``, ``beads``, ``start_box`` (1-based box a clustered
start was filled in). Any other column is kept verbatim.

Every rule is checked on the host while parsing; a broken row raises `DataError`
naming the file, the 1-based data row, the file line (the header is line 1), the
column and the offending text. Nothing is dropped or repaired silently.

`CountsDataset` is an `equinox.Module`: its arrays (frequencies, counts, start codes,
amplitudes, shake times, totals) are pytree leaves, so a dataset can be passed through
`jax.jit` and `jax.vmap`; the host-side metadata (source, column names, N, topology,
run ids, extra columns, per-row bead numbers, line numbers) are static, hashable
fields.
"""

from __future__ import annotations

import csv
import math
import os
import re
from collections import Counter
from collections.abc import Callable, Sequence
from decimal import Decimal, InvalidOperation

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core import require_x64
from .._model import STARTS, Topology


"""Allowed `start` values; code 0 is ``uniform`` (the seed's dots), 1 ``clustered`` (crosses)."""

REQUIRED_COLUMNS = ("frequency_hz", "start")
"""Required columns besides ``count_1`` ... ``count_N``."""

OPTIONAL_COLUMNS = ("run", "n_boxes", "topology", "amplitude_mm", "shake_time_s", "beads", "start_box")
"""Optional columns with a meaning; any other column is kept as an extra column."""

DATA_TOPOLOGIES = ("cyclic", "row", "pair")

_COUNT_RE = re.compile(r"count_(.*)")
_COUNT_OK = re.compile(r"[1-9][0-9]*")
_INT64_MAX = int(np.iinfo(np.int64).max)


class DataError(ValueError):
    """A counts file (or the arrays given to `CountsDataset.from_arrays`) breaks a rule.

    The message names where: ``"data.csv, row 7 (line 8), column 'count_2': ..."``.
    """


# --------------------------------------------------------------------------- cells


def _is_blank(value) -> bool:
    return value is None or (isinstance(value, str) and value.strip() == "")


def _show(value) -> str:
    """The offending value as it appears in a message: text quoted as written."""
    if isinstance(value, str):
        return repr(str(value))
    if isinstance(value, np.generic):
        value = value.item()
    return repr(value)


def _as_decimal(value):
    """Exact decimal value of a cell, or None if it is not a finite number."""
    if isinstance(value, (bool, np.bool_)):
        return None
    if isinstance(value, str):
        if "_" in value:  # Decimal (like int and float) reads "2_1" as 21; a CSV number has no "_"
            return None
        try:
            d = Decimal(value.strip())
        except InvalidOperation:
            return None
    elif isinstance(value, (int, np.integer)):
        d = Decimal(int(value))
    elif isinstance(value, (float, np.floating)):
        if not math.isfinite(float(value)):
            return None
        d = Decimal(float(value))
    else:
        return None
    if not d.is_finite():
        return None
    return d


def _parse_nonneg_int(value):
    """A non-negative integer (``"12"``, ``"12.0"``, ``12.0``), or None if it is not one."""
    d = _as_decimal(value)
    try:
        if d is None or d < 0 or d > _INT64_MAX or d != d.to_integral_value():
            return None
    except ArithmeticError:
        return None
    return int(d)


def _parse_positive_float(value):
    d = _as_decimal(value)
    if d is None or not d > 0:
        return None
    try:
        x = float(d)
    except (ArithmeticError, OverflowError):
        return None
    if not (math.isfinite(x) and x > 0):
        return None
    return x


# ------------------------------------------------------------------------ dataset


class CountsDataset(eqx.Module):
    """Bead counts of M runs in N boxes.

    Build one with `load_counts(path)` or `CountsDataset.from_arrays(...)`; both run the
    same checks. Array fields (pytree leaves; usable under `jax.jit` / `jax.vmap`, all
    with leading axis M):

    - `frequency_hz` (M,) float64: shaking frequency f of each run.
    - `counts` (M, N) int64: beads found in box k after the run (column ``count_{k+1}``).
    - `start_clustered` (M,) bool: True for runs started with all beads in one box
      (``clustered``, the seed's crosses), False for ``uniform`` starts (dots).
    - `amplitude_mm` (M,) float64: shaking amplitude; NaN where not recorded.
    - `shake_time_s` (M,) float64: shaking time; NaN where not recorded.
    - `total` (M,) int64: beads counted in each run (row sum of `counts`).
    - `start_box` (M,) int64: the box (0-based here, 1-based in files) a clustered start
      was filled in; -1 where not recorded and for uniform starts.

    Static (host-side, hashable) fields: `source` (the path as given, or the name passed
    to `from_arrays`), `columns` (column names in file order), `n_boxes`, `topology`
    (``cyclic``/``row``/``pair`` or None), `runs` (run ids or None), `beads` (per-row
    bead numbers from a ``beads`` column, or None), `extra` (the kept extra columns as
    ``((name, (cell, ...)), ...)``; see `extra_columns`) and `lines` (the file line of
    each row, header = line 1; None for arrays).

    `jax.tree.map(lambda x: x[i], ds)` indexes the arrays only, leaving the per-row
    static metadata whole; use `ds.select(rows)` (host side) to subset both.
    """

    frequency_hz: jax.Array
    counts: jax.Array
    start_clustered: jax.Array
    amplitude_mm: jax.Array
    shake_time_s: jax.Array
    total: jax.Array
    start_box: jax.Array
    n_boxes: int = eqx.field(static=True)
    source: str = eqx.field(static=True, default="<arrays>")
    columns: tuple[str, ...] = eqx.field(static=True, default=())
    topology: str | None = eqx.field(static=True, default=None)
    runs: tuple[str, ...] | None = eqx.field(static=True, default=None)
    beads: tuple[int, ...] | None = eqx.field(static=True, default=None)
    extra: tuple[tuple[str, tuple[str, ...]], ...] = eqx.field(static=True, default=())
    lines: tuple[int, ...] | None = eqx.field(static=True, default=None)

    # ---------------------------------------------------------------- properties

    @property
    def n_runs(self) -> int:
        """M, the number of runs (rows)."""
        return self.frequency_hz.shape[0]

    def __len__(self) -> int:
        return self.n_runs

    @property
    def count_columns(self) -> tuple[str, ...]:
        return tuple(f"count_{k}" for k in range(1, self.n_boxes + 1))

    @property
    def start(self) -> tuple[str, ...]:
        """The start of each run as text (``uniform`` / ``clustered``); host side."""
        return tuple(STARTS[int(c)] for c in np.asarray(self.start_clustered))

    @property
    def extra_columns(self) -> dict[str, tuple[str, ...]]:
        """The kept extra columns, name -> one text cell per row (a fresh dict)."""
        return {name: cells for name, cells in self.extra}

    @property
    def fractions(self) -> jax.Array:
        """(M, N) float64 fractions counts / total (works under jit)."""
        return self.counts.astype(jnp.float64) / self.total.astype(jnp.float64)[..., None]

    @property
    def largest_fraction(self) -> jax.Array:
        """(M,) max_k n_k of each run: the order parameter of the seed's Figs. 1 and 2."""
        return jnp.max(self.fractions, axis=-1)

    def make_topology(self) -> Topology:
        """The wall graph named by the ``topology`` column, as a `Topology`."""
        if self.topology is None:
            raise DataError(
                f"{self.source}: no `topology` column/argument; build the Topology yourself "
                f"(e.g. Topology.from_name('cyclic', {self.n_boxes}))."
            )
        return Topology.from_name(self.topology, self.n_boxes)

    # ------------------------------------------------------------------- subsets

    def select(self, rows) -> CountsDataset:
        """The runs picked by `rows` (int, slice, boolean mask or index array; concrete).

        Arrays and per-row metadata (run ids, beads, extra columns, lines) are subset
        together. An int keeps the row axis (a one-run dataset).
        """
        idx = np.arange(self.n_runs)
        if isinstance(rows, (int, np.integer)) and not isinstance(rows, bool):
            sel = idx[[int(rows)]]
        else:
            rows_np = np.asarray(rows)
            if rows_np.dtype == bool and rows_np.shape != (self.n_runs,):
                raise IndexError(
                    f"CountsDataset.select: a boolean mask needs shape ({self.n_runs},), "
                    f"got {rows_np.shape}."
                )
            sel = idx[rows] if isinstance(rows, slice) else idx[rows_np]
        sel = np.atleast_1d(sel)
        if sel.size == 0:
            raise DataError(f"{self.source}: CountsDataset.select picked no rows.")
        take = [int(i) for i in sel]

        def pick(t):
            return None if t is None else tuple(t[i] for i in take)

        arrays = {
            name: getattr(self, name)[sel]
            for name in ("frequency_hz", "counts", "start_clustered", "amplitude_mm", "shake_time_s", "total",
                         "start_box")
        }
        return CountsDataset(
            **arrays,
            n_boxes=self.n_boxes,
            source=self.source,
            columns=self.columns,
            topology=self.topology,
            runs=pick(self.runs),
            beads=pick(self.beads),
            extra=tuple((name, pick(cells)) for name, cells in self.extra),
            lines=pick(self.lines),
        )

    def __getitem__(self, rows) -> CountsDataset:
        return self.select(rows)

    # -------------------------------------------------------------- construction

    @classmethod
    def from_arrays(
        cls,
        frequency_hz,
        start,
        counts,
        *,
        run=None,
        n_boxes=None,
        topology=None,
        amplitude_mm=None,
        shake_time_s=None,
        beads=None,
        start_box=None,
        extra=None,
        source: str = "<arrays>",
    ) -> CountsDataset:
        """A dataset from in-memory values, checked by the same rules as `load_counts`.

        - `frequency_hz`: (M,) positive numbers.
        - `start`: (M,) of ``"uniform"``/``"clustered"``, or booleans (True = clustered).
        - `counts`: (M, N) non-negative integers (integral floats accepted), N >= 2.
        - `run`: (M,) ids (kept as text); `n_boxes`: an int or (M,) ints, must equal N;
          `topology`: ``"cyclic"``/``"row"`` (``"pair"`` for N=2), one name;
          `amplitude_mm`, `shake_time_s`: (M,) positive numbers, NaN/None = not recorded;
          `beads`: (M,) integers, each equal to its row's total (without it all rows must
          have the same total); `start_box`: (M,) 1-based boxes a clustered start was
          filled in (None/blank = not recorded; must be blank for uniform starts);
          `extra`: a mapping name -> (M,) cells, kept as text.

        Messages name the argument, e.g. ``"CountsDataset.from_arrays(counts=...), row 7,
        column 'count_2': ..."``; `source` only labels the dataset.
        """
        require_x64("CountsDataset.from_arrays")
        where = "CountsDataset.from_arrays"

        def fail(msg):
            raise DataError(f"{where}: {msg}")

        def seq(name, value):
            if isinstance(value, str):
                fail(f"`{name}` must be a sequence with one entry per run, got the string {value!r}.")
            if isinstance(value, jax.core.Tracer):
                fail(f"`{name}` is a traced array; build datasets on the host, outside jit.")
            arr = np.asarray(value, dtype=object)
            if arr.ndim != 1:
                fail(f"`{name}` must be one-dimensional (one entry per run), got shape {arr.shape}.")
            return list(arr)

        if isinstance(counts, jax.core.Tracer):
            fail("`counts` is a traced array; build datasets on the host, outside jit.")
        counts_arr = np.asarray(counts)
        if counts_arr.dtype == bool:
            fail("`counts` must hold integers, got a boolean array.")
        if counts_arr.ndim != 2:
            fail(f"`counts` must have shape (M, N) (runs x boxes), got shape {counts_arr.shape}.")
        M, N = counts_arr.shape
        freq = seq("frequency_hz", frequency_hz)
        starts = seq("start", start)
        if M == 0:
            fail("no runs: `counts` has zero rows.")
        columns = ["frequency_hz", "start"] + [f"count_{k}" for k in range(1, N + 1)]
        table: dict[str, list] = {
            "frequency_hz": freq,
            "start": [
                ("clustered" if s else "uniform") if isinstance(s, (bool, np.bool_)) else s
                for s in starts
            ],
        }
        argument = {"frequency_hz": "frequency_hz", "start": "start"}
        for k in range(N):
            col = f"count_{k + 1}"
            table[col] = list(counts_arr[:, k].astype(object))
            argument[col] = "counts"
        optional = {
            "run": run,
            "n_boxes": n_boxes,
            "topology": topology,
            "amplitude_mm": amplitude_mm,
            "shake_time_s": shake_time_s,
            "beads": beads,
            "start_box": start_box,
        }
        for name, value in optional.items():
            if value is None:
                continue
            if name in ("n_boxes", "topology") and (
                isinstance(value, str) or np.ndim(value) == 0
            ):
                value = [value] * M
            cells = seq(name, value)
            if name in ("amplitude_mm", "shake_time_s", "start_box"):
                cells = [
                    None if (isinstance(c, (float, np.floating)) and math.isnan(c)) else c
                    for c in cells
                ]
            if name == "run":
                cells = [None if c is None else str(c) for c in cells]
            table[name] = cells
            columns.append(name)
            argument[name] = name
        for name, value in (extra or {}).items():
            name = str(name)
            if name in table or name in REQUIRED_COLUMNS + OPTIONAL_COLUMNS or _COUNT_RE.fullmatch(name):
                fail(
                    f"`extra` column {name!r} clashes with a column of the format; pass it as "
                    "its own argument (extra columns carry other information, kept as text)."
                )
            table[name] = ["" if c is None else str(c) for c in seq(f"extra[{name!r}]", value)]
            columns.append(name)
            argument[name] = f"extra[{name!r}]"
        for name, cells in table.items():
            if len(cells) != M:
                fail(f"`{argument[name]}` has {len(cells)} entries but `counts` has {M} rows.")

        def locate(i, column):
            if column not in argument:  # the span "count_1'..'count_N" of a row total
                return f"{where}(counts=...), row {i + 1} (counts[{i}]), column '{column}'"
            arg = argument[column]
            extra_idx = f"[{i}, {int(column[6:]) - 1}]" if arg == "counts" else f"[{i}]"
            return f"{where}({arg}=...), row {i + 1} ({arg}{extra_idx}), column '{column}'"

        return _build(table, columns, N, locate, source=str(source), lines=None, head=where)


def _build(table, columns, N, locate: Callable[[int, str], str], *, source, lines, head) -> CountsDataset:
    """Check the cells of every row and assemble the dataset. `locate(i, col)` says where."""
    M = len(table["frequency_hz"])

    def fail(i, column, msg):
        raise DataError(f"{locate(i, column)}: {msg}")

    if N < 2:
        raise DataError(
            f"{head}: needs at least two count columns (count_1, count_2, ...), got {N}; "
            "granjax models N >= 2 boxes."
        )
    count_cols = [f"count_{k}" for k in range(1, N + 1)]
    span = f"{count_cols[0]}'..'{count_cols[-1]}"
    has = set(table)

    freq = np.empty(M)
    counts = np.empty((M, N), dtype=np.int64)
    clustered = np.empty(M, dtype=bool)
    amplitude = np.full(M, np.nan)
    shake = np.full(M, np.nan)
    start_box = np.full(M, -1, dtype=np.int64)
    beads = [] if "beads" in has else None
    runs = [] if "run" in has else None
    topo_name = None
    topo_row = None
    for i in range(M):
        # frequency
        cell = table["frequency_hz"][i]
        if _is_blank(cell):
            fail(i, "frequency_hz", "blank cell; every run needs its shaking frequency in Hz.")
        f = _parse_positive_float(cell)
        if f is None:
            fail(i, "frequency_hz", f"frequency must be a positive finite number (Hz), got {_show(cell)}.")
        freq[i] = f
        # start
        cell = table["start"][i]
        if _is_blank(cell):
            fail(i, "start", "blank cell; write 'uniform' (seed's dots) or 'clustered' (crosses).")
        s = cell.strip() if isinstance(cell, str) else cell
        if s not in STARTS:
            fail(
                i,
                "start",
                f"unknown start {_show(cell)}; use 'uniform' (started uniform, the seed's dots) "
                "or 'clustered' (all beads in one box, the seed's crosses).",
            )
        clustered[i] = s == "clustered"
        # counts
        for k, col in enumerate(count_cols):
            cell = table[col][i]
            if _is_blank(cell):
                fail(
                    i,
                    col,
                    f"blank cell; counts are required in every count column (this file has N={N} "
                    "boxes; runs with fewer boxes belong in a separate file, one N per file).",
                )
            c = _parse_nonneg_int(cell)
            if c is None:
                fail(i, col, f"counts must be non-negative integers, got {_show(cell)}.")
            counts[i, k] = c
        row_total = sum(int(c) for c in counts[i])  # Python ints: an int64 sum could wrap
        if row_total > _INT64_MAX:
            fail(i, span, f"the counts sum to {row_total}, beyond the largest 64-bit integer "
                          f"({_INT64_MAX}); no shaker holds that many beads, so check the file.")
        if row_total == 0:
            fail(i, span, "the counts sum to 0; a run needs at least one bead.")
        # n_boxes
        if "n_boxes" in has:
            cell = table["n_boxes"][i]
            if _is_blank(cell):
                fail(i, "n_boxes", "blank cell; when the column is present every row must give N.")
            n = _parse_nonneg_int(cell)
            if n is None:
                fail(i, "n_boxes", f"n_boxes must be a positive integer, got {_show(cell)}.")
            if n != N:
                fail(
                    i,
                    "n_boxes",
                    f"n_boxes is {n} but the file has {N} count columns (count_1..count_{N}); "
                    "one file holds runs with a single N (mixed N in one file); split it.",
                )
        # topology
        if "topology" in has:
            cell = table["topology"][i]
            if _is_blank(cell):
                fail(i, "topology", "blank cell; when the column is present every row must name it.")
            t = cell.strip() if isinstance(cell, str) else cell
            if t not in DATA_TOPOLOGIES:
                fail(i, "topology", f"unknown topology {_show(cell)}; use 'cyclic' or 'row' ('pair' for N=2).")
            if t == "pair" and N != 2:
                fail(i, "topology", f"topology 'pair' has 2 boxes but the file has N={N} count columns.")
            if topo_name is None:
                topo_name, topo_row = t, i
            elif t != topo_name:
                fail(
                    i,
                    "topology",
                    f"topology {t!r} differs from {topo_name!r} in row {topo_row + 1}; "
                    "one file holds a single topology.",
                )
        # amplitude / shake time: optional per row (blank = not recorded)
        for name, out, what in (("amplitude_mm", amplitude, "amplitude (mm)"), ("shake_time_s", shake, "shake time (s)")):
            if name in has:
                cell = table[name][i]
                if _is_blank(cell):
                    continue
                x = _parse_positive_float(cell)
                if x is None:
                    fail(i, name, f"{what} must be a positive finite number, got {_show(cell)}.")
                out[i] = x
        # start_box: 1-based, only for clustered starts, blank = not recorded
        if "start_box" in has and not _is_blank(table["start_box"][i]):
            cell = table["start_box"][i]
            k = _parse_nonneg_int(cell)
            if k is None or not 1 <= k <= N:
                fail(i, "start_box", f"start_box must be a box number 1..{N} (1-based), got {_show(cell)}.")
            if not clustered[i]:
                fail(i, "start_box", f"start_box is {k} but the run started uniform; start_box names the box "
                                     "a clustered start was filled in (leave it blank for uniform starts).")
            start_box[i] = k - 1
        # beads
        if beads is not None:
            cell = table["beads"][i]
            if _is_blank(cell):
                fail(i, "beads", "blank cell; when the column is present every row must give its bead number.")
            b = _parse_nonneg_int(cell)
            if b is None or b == 0:
                fail(i, "beads", f"beads must be a positive integer, got {_show(cell)}.")
            if b != row_total:
                fail(
                    i,
                    "beads",
                    f"beads is {b} but the counts sum to {row_total} "
                    f"({' + '.join(str(int(c)) for c in counts[i])}).",
                )
            beads.append(b)
        if runs is not None:
            cell = table["run"][i]
            runs.append("" if cell is None else str(cell).strip())

    totals = counts.sum(axis=1)
    if beads is None and M > 1:
        tally = Counter(int(t) for t in totals)
        top = max(tally.values())
        # the most common total; ties go to the one met first
        reference = next(int(t) for t in totals if tally[int(t)] == top)
        bad = int(np.argmax(totals != reference))
        if totals[bad] != reference:
            ref_rows = [r + 1 for r in range(M) if totals[r] == reference][:3]
            fail(
                bad,
                span,
                f"the counts sum to {int(totals[bad])} but {'row' if len(ref_rows) == 1 else 'rows'} "
                f"{', '.join(map(str, ref_rows))}{' ...' if tally[reference] > 3 else ''} sum to "
                f"{reference}; the bead number is fixed in an experiment, so a differing total "
                "means a miscounted row (add a `beads` column if the file really mixes bead numbers).",
            )

    extra_names = [c for c in columns if c not in REQUIRED_COLUMNS + OPTIONAL_COLUMNS and c not in count_cols]
    extra = tuple((name, tuple("" if c is None else str(c) for c in table[name])) for name in extra_names)
    return CountsDataset(
        frequency_hz=jnp.asarray(freq, dtype=jnp.float64),
        counts=jnp.asarray(counts, dtype=jnp.int64),
        start_clustered=jnp.asarray(clustered),
        amplitude_mm=jnp.asarray(amplitude, dtype=jnp.float64),
        shake_time_s=jnp.asarray(shake, dtype=jnp.float64),
        total=jnp.asarray(totals, dtype=jnp.int64),
        start_box=jnp.asarray(start_box, dtype=jnp.int64),
        n_boxes=N,
        source=source,
        columns=tuple(columns),
        topology=topo_name,
        runs=None if runs is None else tuple(runs),
        beads=None if beads is None else tuple(beads),
        extra=extra,
        lines=lines,
    )


# --------------------------------------------------------------------------- files


def _check_header(header: Sequence[str], where: str) -> int:
    """Check the column names; return N (the number of count columns)."""
    seen: dict[str, int] = {}
    for j, name in enumerate(header):
        if name == "":
            raise DataError(f"{where}, line 1 (header), column {j + 1}: blank column name.")
        if name in seen:
            raise DataError(
                f"{where}, line 1 (header), column '{name}': appears twice (columns {seen[name] + 1} and {j + 1})."
            )
        seen[name] = j
    ks = []
    for name in header:
        m = _COUNT_RE.fullmatch(name)
        if m is None:
            continue
        if not _COUNT_OK.fullmatch(m.group(1)):
            raise DataError(
                f"{where}, line 1 (header), column '{name}': names starting with 'count_' are "
                "reserved for the box counts count_1, count_2, ... (no leading zeros, no other suffix)."
            )
        ks.append(int(m.group(1)))
    missing = [c for c in REQUIRED_COLUMNS if c not in seen]
    if missing:
        raise DataError(
            f"{where}, line 1 (header), column '{missing[0]}': missing required column "
            f"(required: frequency_hz, start, count_1 ... count_N; got {', '.join(header)})."
        )
    if not ks:
        raise DataError(
            f"{where}, line 1 (header), column 'count_1': missing required column "
            "(one count column per box: count_1 ... count_N)."
        )
    N = max(ks)
    gaps = [k for k in range(1, N + 1) if k not in ks]
    if gaps:
        raise DataError(
            f"{where}, line 1 (header), column 'count_{gaps[0]}': missing count column; the "
            f"count columns must be count_1 ... count_N without gaps, got "
            f"{', '.join(f'count_{k}' for k in sorted(ks))}."
        )
    return N


def load_counts(path) -> CountsDataset:
    """Read a counts CSV (format in data/README.md) into a checked `CountsDataset`.

    Raises `DataError` (a `ValueError`) naming the file, row, line and column of the
    first broken rule. Completely empty lines are skipped; every other line is a row.
    """
    require_x64("load_counts")
    where = os.fspath(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh, strict=True)
            header = None
            rows: list[list[str]] = []
            lines: list[int] = []
            prev = 0
            for record in reader:
                first_line = prev + 1
                prev = reader.line_num
                if not record:  # an empty line
                    continue
                if header is None:
                    if first_line != 1:
                        raise DataError(
                            f"{where}, line {first_line}: the header must be line 1; the file starts with empty lines."
                        )
                    header = [h.strip() for h in record]
                    continue
                rows.append(record)
                lines.append(first_line)
    except UnicodeDecodeError as err:
        raise DataError(f"{where}: not UTF-8 text ({err}).") from None
    except csv.Error as err:
        raise DataError(f"{where}, line {reader.line_num}: malformed CSV ({err}).") from None
    if header is None:
        raise DataError(
            f"{where}: the file is empty; expected a header line (frequency_hz,start,count_1,...) "
            "and one row per run."
        )
    if not rows:
        raise DataError(f"{where}: has a header but no data rows; expected one row per run.")
    N = _check_header(header, where)
    width = len(header)
    for i, (record, line) in enumerate(zip(rows, lines)):
        if len(record) != width:
            raise DataError(
                f"{where}, row {i + 1} (line {line}): has {len(record)} cells but the header has "
                f"{width} columns ({', '.join(header)})."
            )
    table = {name: [r[j] for r in rows] for j, name in enumerate(header)}

    def locate(i, column):
        return f"{where}, row {i + 1} (line {lines[i]}), column '{column}'"

    return _build(table, header, N, locate, source=where, lines=tuple(lines), head=where)


def _format_float(x: float) -> str:
    return "" if math.isnan(x) else repr(float(x))


def write_counts(path, dataset: CountsDataset) -> None:
    """Write `dataset` as a counts CSV that `load_counts` reads back to an equal dataset.

    Columns are written in `dataset.columns` order (the file order for a loaded dataset);
    NaN amplitudes and shake times are written as blank cells; floats use Python's
    shortest round-trip repr, so values come back bit for bit.
    """
    if not isinstance(dataset, CountsDataset):
        raise TypeError(f"write_counts needs a CountsDataset, got {type(dataset).__name__}.")
    leaves = jax.tree_util.tree_leaves(dataset)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        raise TypeError("write_counts needs a concrete dataset; it was given traced arrays (inside jit?).")
    N = dataset.n_boxes
    freq = np.asarray(dataset.frequency_hz)
    counts = np.asarray(dataset.counts)
    M = freq.shape[0] if freq.ndim == 1 else -1
    if freq.shape != (M,) or counts.shape != (M, N):
        raise ValueError(
            f"write_counts needs a dataset with frequency_hz (M,) and counts (M, {N}); got shapes "
            f"{freq.shape} and {counts.shape} (was it vmapped or indexed leaf-wise?)."
        )
    amp = np.asarray(dataset.amplitude_mm)
    shake = np.asarray(dataset.shake_time_s)
    start_box = np.asarray(dataset.start_box)
    starts = dataset.start
    extra = dataset.extra_columns
    columns = list(dataset.columns) or (["frequency_hz", "start"] + list(dataset.count_columns))
    for col in dataset.count_columns:
        if col not in columns:
            columns.append(col)

    def cell(col, i):
        if col == "frequency_hz":
            return _format_float(freq[i])
        if col == "start":
            return starts[i]
        if col.startswith("count_") and col in dataset.count_columns:
            return str(int(counts[i, int(col[6:]) - 1]))
        if col == "run":
            return "" if dataset.runs is None else dataset.runs[i]
        if col == "n_boxes":
            return str(N)
        if col == "topology":
            return dataset.topology or ""
        if col == "amplitude_mm":
            return _format_float(amp[i])
        if col == "shake_time_s":
            return _format_float(shake[i])
        if col == "beads":
            return str(int(dataset.beads[i])) if dataset.beads is not None else str(int(counts[i].sum()))
        if col == "start_box":
            return "" if start_box[i] < 0 else str(int(start_box[i]) + 1)
        return extra[col][i]

    with open(path, "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(columns)
        for i in range(M):
            writer.writerow([cell(col, i) for col in columns])
