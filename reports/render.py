"""`fd report --table …`: run a report's DuckDB SQL file over `metrics`, render it.

A report is `reports/sql/<name>.sql`: one SELECT whose columns are the table's columns (already
scaled and rounded: AP in percent); header comments carry its presentation:

    -- @title: text
    -- @lower: col | col …        best = lowest (marked)
    -- @higher: col | col …       best = highest (marked)
    -- @decimals N: col | col …   printed with N decimals

Python only formats and marks the best value per column (bold in markdown and LaTeX; CSV stays
plain numbers); no metric is computed here. Methods built on simulated detections (a
W/detections/<name>.json with `simulated: true`) get a dagger and a footnote.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import re
from pathlib import Path

import pyarrow as pa

from pipeline.errors import FdInputError
from pipeline.schemas import METRIC_DIFFERENCES, SEED_DIFFERENCES, SEED_METRICS
from reports.query import connect, execute, workspace_tables
from reports.tabular import csv_text, markdown_text

_DIRECTIVE = re.compile(r"^--\s*@(\w+)(?:\s+(\d+))?\s*:\s*(.*)$")
DAGGER = "†"
SQL_DIR = Path(__file__).resolve().parent / "sql"


class ReportTable(str, enum.Enum):
    BREAKDOWN = "breakdown"
    RESULTS = "results"
    ABLATION = "ablation"  # metrics ⋈ method_settings: needs a workspace (fd experiment's E)


class ReportFormat(str, enum.Enum):
    MARKDOWN = "markdown"
    CSV = "csv"
    LATEX = "latex"


@dataclasses.dataclass(frozen=True)
class SqlReport:
    """A parsed report SQL file."""

    name: str
    sql: str
    title: str
    lower: tuple[str, ...] = ()
    higher: tuple[str, ...] = ()
    decimals: tuple[tuple[str, int], ...] = ()

    def digits(self, column: str) -> int | None:
        return dict(self.decimals).get(column)


def parse_report(name: str, sql: str) -> SqlReport:
    """Read the `-- @…` directives of a report SQL text."""
    title, lower, higher, decimals = name, (), (), []
    for line in sql.splitlines():
        m = _DIRECTIVE.match(line.strip())
        if not m:
            continue
        key, num, rest = m.group(1), m.group(2), m.group(3)
        cols = tuple(c.strip() for c in rest.split("|") if c.strip())
        if key == "title":
            title = rest.strip()
        elif key == "lower":
            lower = cols
        elif key == "higher":
            higher = cols
        elif key == "decimals" and num is not None:
            decimals += [(c, int(num)) for c in cols]
    return SqlReport(name, sql, title, lower, higher, tuple(decimals))


_PLACEHOLDER = re.compile(r"\{(\w+)\}")


def _directives(sql: str) -> dict[str, str]:
    out = {}
    for line in sql.splitlines():
        m = _DIRECTIVE.match(line.strip())
        if m and m.group(2) is None:
            out.setdefault(m.group(1), m.group(3).strip())
    return out


def load_report(table: ReportTable, ci: bool = False, seeds: bool = False) -> SqlReport:
    """The report SQL of `table`; `ci`: its variant with 95 % intervals (results, breakdown);
    `seeds`: over the groups of training seeds (results, ablation: fd experiment's seeds).

    A pivot SQL writes `{NAME}` where a part goes (`{cell}`: each cell's expression over one
    metrics row; a table's name) and gives its own in `-- @NAME: text`. A file with
    `-- @pivot: P` is P's query with the parts its own directives name, its body (the lines
    that are not comments) as `{cell}`, and its own presentation directives."""
    table = ReportTable(table)
    if seeds and (ci or table is ReportTable.BREAKDOWN):
        raise FdInputError("--seeds is for --table results or ablation (both show the "
                           "intervals over seeds)")
    name = table.value + ("_ci" if ci else "_seeds" if seeds else "")
    text = (SQL_DIR / f"{name}.sql").read_text()
    report = parse_report(name, text)
    own = _directives(text)
    if "pivot" not in own:
        body, parts = text, own
    else:
        body = (SQL_DIR / f"{own['pivot']}.sql").read_text()
        parts = _directives(body) | own
        cell = "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("--"))
        if cell.strip():
            parts["cell"] = cell
    if "cell" in parts:
        parts["cell"] = f"({parts['cell'].strip()})"
    body = "\n".join(ln if ln.lstrip().startswith("--") else
                     _PLACEHOLDER.sub(lambda m: parts[m.group(1)], ln)
                     for ln in body.splitlines())
    return dataclasses.replace(report, sql=body)


# tables a report may read that an evaluation without --bootstrap (or seeds) does not write
OPTIONAL_TABLES = {"metric_differences": METRIC_DIFFERENCES, "seed_metrics": SEED_METRICS,
                   "seed_differences": SEED_DIFFERENCES}


def eval_tables(eval_dir: Path | None = None, workspace: Path | None = None
                ) -> dict[str, list[Path]]:
    """The tables a report reads: those of a workspace (its eval/ included) or, with `eval_dir`,
    E/metrics.parquet and E/matches.parquet (E may also be a metrics .parquet file)."""
    if (eval_dir is None) == (workspace is None):
        raise FdInputError("give exactly one of --eval E or --workspace W")
    if workspace is not None:
        tables = workspace_tables(Path(workspace))
    else:
        e = Path(eval_dir)
        if e.is_file():
            tables = {"metrics": [e.resolve()]}
        elif e.is_dir():
            tables = {n: [(e / f"{n}.parquet").resolve()] for n in ("metrics", "matches")
                      if (e / f"{n}.parquet").is_file()}
        else:
            raise FdInputError(f"evaluation folder not found: {e}")
    if "metrics" not in tables:
        where = workspace if workspace is not None else eval_dir
        raise FdInputError(f"no metrics table in {where}; run `fd evaluate` first")
    return tables


def run_report(report: SqlReport, tables: dict[str, list[Path]], params: dict) -> pa.Table:
    """Execute the report SQL with the parameters it names (`$class`, `$k`, …)."""
    used = set(re.findall(r"\$(\w+)", report.sql))
    missing = used - params.keys()
    if missing:
        raise FdInputError(f"report {report.name} needs parameter(s) {', '.join(sorted(missing))}")
    con = connect(tables, OPTIONAL_TABLES)
    try:
        return execute(con, report.sql, {k: v for k, v in params.items() if k in used})
    finally:
        con.close()


def best_rows(table: pa.Table, report: SqlReport) -> dict[str, set[int]]:
    """Column → row indices holding its best value (ties all marked; needs ≥ 2 values)."""
    out: dict[str, set[int]] = {}
    for col, pick in [(c, min) for c in report.lower] + [(c, max) for c in report.higher]:
        if col not in table.column_names:
            continue
        vals = table.column(col).to_pylist()
        present = [v for v in vals if v is not None]
        if len(present) < 2:
            continue
        best = pick(present)
        out[col] = {i for i, v in enumerate(vals) if v is not None and v == best}
    return out


def simulated_detectors(workspace: Path | None) -> list[str]:
    """Methods of W that rest on simulated detections: those whose W/methods row says so (the
    lineage, `pipeline.methods`) and the detections marked simulated in W/detections/*.json."""
    if workspace is None:
        return []
    names = _simulated_methods(Path(workspace))
    if not (Path(workspace) / "detections").is_dir():
        return names
    for p in sorted((Path(workspace) / "detections").glob("*.json")):
        try:
            cfg = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        if cfg.get("simulated"):
            names.append(str(cfg.get("config", {}).get("method", p.stem)))
    return names


def single_hypothesis_methods(eval_dir: Path) -> list[str]:
    """Methods that `E/evaluate.json` records with one hypothesis per detection (their K > 1
    metrics repeat K = 1); [] for an evaluation recorded before the count existed."""
    p = Path(eval_dir) / "evaluate.json"
    try:
        methods = json.loads(p.read_text()).get("summary", {}).get("methods", {})
    except (OSError, ValueError):
        return []
    return sorted(m for m, v in methods.items() if v.get("max_hypotheses") == 1)


SINGLE_MARK = "‡"
NOTE_SINGLE = f"{SINGLE_MARK} one hypothesis per detection: its K = 5 values repeat K = 1."
NOTE_MAP_DET = ("mAP_det: the mean of static / linear / non-linear AP_det, a detection taking "
                "the subclass of its top forecast, so forecasters of the same detections differ "
                "in mAP_det while their AP_det (all) is equal (docs/metric.md, \"Subclasses\").")
NOTE_DASH = ("–: not measured: a recall the method never reaches (ADE/FDE@r), or a "
             "subclass without ground truth or predictions (its mean is then NULL too).")


def _simulated_methods(workspace: Path) -> list[str]:
    """The methods whose W/methods/<method>.parquet row has `simulated` true."""
    import pyarrow.parquet as pq

    out = []
    for p in sorted((workspace / "methods").glob("*.parquet")):
        try:
            t = pq.read_table(p)
        except (OSError, ValueError):
            continue
        if "simulated" in t.column_names and t.num_rows and t.column("simulated")[0].as_py():
            out.append(str(t.column("method")[0].as_py()))
    return out


def is_simulated(method: str, sims: list[str]) -> bool:
    return any(method == s or method.startswith(s + "+") for s in sims)


def _fmt(v, digits: int | None) -> str:
    if v is None:
        return "–"
    if isinstance(v, float) and digits is not None:
        return f"{v:.{digits}f}"
    return str(v)


_LATEX_ESC = {"&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{",
              "}": r"\}", "~": r"\textasciitilde{}", "^": r"\^{}", "\\": r"\textbackslash{}",
              "Δ": r"$\Delta$", "–": "--"}


def _latex(s: str) -> str:
    return "".join(_LATEX_ESC.get(ch, ch) for ch in s).replace(DAGGER, r"$^\dagger$")


def render(table: pa.Table, report: SqlReport, fmt: ReportFormat,
           simulated: list[str] = (), caption: str = "", single: list[str] = ()) -> str:
    """Format a report result; best value per column marked (markdown/LaTeX); methods in
    `single` (one hypothesis) marked ‡ where the table shows K > 1; footnotes for the marks,
    mAP_det and missing values."""
    fmt = ReportFormat(fmt)
    cols = table.column_names
    rows = table.to_pylist()
    if fmt is ReportFormat.CSV:
        return csv_text(cols, [[None if r[c] is None else _fmt(r[c], report.digits(c))
                                for c in cols] for r in rows])
    best = best_rows(table, report)
    sim_used = single_used = dash_used = False
    shows_k5 = any(c.startswith("K=5") or "K=5" in c for c in cols) or "k=5" in caption.lower()
    cells = []
    for i, r in enumerate(rows):
        line = []
        for j, c in enumerate(cols):
            text = _fmt(r[c], report.digits(c))
            if j == 0 and isinstance(r[c], str) and is_simulated(r[c], list(simulated)):
                text += DAGGER
                sim_used = True
            if j == 0 and r[c] in single and shows_k5:
                text += SINGLE_MARK
                single_used = True
            dash_used |= r[c] is None
            if fmt is ReportFormat.LATEX:
                text = _latex(text)
                if i in best.get(c, ()):
                    text = r"\textbf{" + text + "}"
            elif i in best.get(c, ()):
                text = f"**{text}**"
            line.append(text)
        cells.append(line)
    arrows = {c: " ↓" for c in report.lower} | {c: " ↑" for c in report.higher}
    notes = []
    if sim_used:
        notes.append(f"{DAGGER} on simulated detections (noisy ground truth, "
                     "`fd detect --simulated`), not a real detector.")
    if single_used:
        notes.append(NOTE_SINGLE)
    if any("mAP_det" in c for c in cols):
        notes.append(NOTE_MAP_DET)
    if dash_used:
        notes.append(NOTE_DASH)
    if caption:
        notes.append(caption)
    if fmt is ReportFormat.MARKDOWN:
        text = markdown_text([c + arrows.get(c, "") for c in cols], cells,
                             ["---"] + ["---:"] * (len(cols) - 1))
        if notes:
            text += "\n" + "\n\n".join(notes) + "\n"
        return text
    arrow_tex = {" ↓": r" ($\downarrow$)", " ↑": r" ($\uparrow$)"}
    head = [_latex(c) + arrow_tex.get(arrows.get(c, ""), "") for c in cols]
    out = [r"\begin{tabular}{l" + "c" * (len(cols) - 1) + "}", r"\toprule",
           " & ".join(head) + r" \\", r"\midrule"]
    out += [" & ".join(line) + r" \\" for line in cells]
    out += [r"\bottomrule", r"\end{tabular}"]
    out += ["% " + n for n in notes]
    return "\n".join(out) + "\n"


def report_table(table: ReportTable, *, eval_dir: Path | None = None,
                 workspace: Path | None = None, fmt: ReportFormat = ReportFormat.MARKDOWN,
                 k: int = 1, cls: str = "car", base: str | None = None,
                 ci: bool = False, seeds: bool = False) -> str:
    """The rendered report `table` for one class and K, from W/eval or an eval folder.
    `k` must be one of the evaluated K (also for the tables that show K=1 and K=5).
    Ablation: the `base` method (default: the one `methods` records with role base), Δ with
    the paired intervals of `metric_differences`; it reads `method_settings`, so it needs the
    workspace. `ci`: results or breakdown with intervals. `seeds`: results or ablation over
    the groups of training seeds (`seed_metrics`, `seed_differences`: fd experiment's
    seeds)."""
    if ci and table is ReportTable.ABLATION:
        raise FdInputError("--ci is for --table results or breakdown (ablation always shows "
                           "its paired intervals)")
    report = load_report(table, ci, seeds)
    tables = eval_tables(eval_dir, workspace)
    if seeds and "seed_metrics" not in tables:
        raise FdInputError("no seed_metrics table: --seeds reads fd experiment's evaluation "
                           "of a grid with seeds (`seeds = [0, 1, 2]`)")
    for name in re.findall(r"\bFROM\s+(methods|method_settings)\b", report.sql):
        if name not in tables:
            raise FdInputError(f"report {report.name} reads the {name} table: give --workspace "
                               f"W with W/{name}/ (fd experiment's --out, or a workspace whose "
                               "commands recorded their methods)")
    con = connect(tables)
    try:
        have = execute(con, 'SELECT DISTINCT "class", k FROM metrics ORDER BY ALL').to_pylist()
    finally:
        con.close()
    avail = ", ".join(f"{r['class']}/k={r['k']}" for r in have) or "none"
    if k not in {r["k"] for r in have}:
        raise FdInputError(f"K={k} was not evaluated (available: {avail})")
    if ci:
        _check_intervals(tables)
    result = run_report(report, tables, {"class": cls, "k": k, "base": base})
    if result.num_rows == 0:
        what = f"no metrics for class {cls!r}, k={k}"
        if table is ReportTable.ABLATION:
            what = (f"no ablation rows for class {cls!r} (a base method "
                    f"{'' if base is None else repr(base) + ' '}with metrics and settings is "
                    "needed: --base, or a methods row with role base)")
        raise FdInputError(f"{what} (available: {avail})")
    if workspace is not None:
        ws = Path(workspace)
    else:  # E = W/eval, or E = W/eval/metrics.parquet
        e = Path(eval_dir).resolve()
        ws = e.parent if e.is_dir() else e.parent.parent
    sims = simulated_detectors(ws)
    caption = f"{report.title}; class {cls}" + (f", K={k}" if "$k" in report.sql else "")
    edir = Path(eval_dir) if eval_dir is not None else ws / "eval"
    edir = edir.parent if edir.is_file() else edir
    return render(result, report, fmt, sims, caption, single_hypothesis_methods(edir))


def _check_intervals(tables: dict[str, list[Path]]) -> None:
    """Raise FdInputError unless the metrics carry bootstrap intervals."""
    con = connect(tables)
    try:
        n = execute(con, "SELECT count(ci_low) AS n FROM metrics").column("n")[0].as_py()
    except FdInputError:
        n = 0  # metrics written before the interval columns existed
    finally:
        con.close()
    if not n:
        raise FdInputError("the metrics hold no intervals: evaluate with `fd evaluate "
                           "--bootstrap B` for `--ci`")
