"""The regression gate: compare a run's ``metrics.json`` with a committed baseline.

A baseline file lists the tracked metrics by dotted path into ``metrics.json``,
each with its baseline value, the direction that counts as better, and a
tolerance, and (optionally) the fingerprint of the test split the values came from::

    {"schema_version": 1, "test_data": "0f3c...",
     "metrics": {"forecasting.pred.minFDE": {"value": 1.52, "better": "lower",
                                             "abs_tol": 0.05, "rel_tol": 0.03}}}

A metric regresses when it moves the wrong way by more than
``max(abs_tol, rel_tol * |value|)``; a tracked metric missing from the run is a
regression too. Moves the right way beyond the tolerance are reported as
improvements (update the baseline to lock them in). A run whose test split has
another fingerprint (``metrics.json`` ``run.test_data``) scored other scenes, e.g.
generated with other package versions or on another kind of CPU (the traffic simulation
is chaotic, so the last bits of numpy's maths change the scenes): ``data_note`` says so, since
metrics then move for a reason that is not the models.

A baseline may also be a folder of such files, one per test split, named by fingerprint
(``baselines/quick/<test_data>.json``): the gate then compares a run with the file of its
own test split, for presets whose models are trained in the run and so follow the machine
(``resolve_baseline``).
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

from vmn.io import require_file, write_json

BASELINE_SCHEMA_VERSION = 1
#: Metrics tracked when a baseline is first written, with their default tolerances.
#: (pattern on the dotted path, better direction, abs_tol, rel_tol)
DEFAULT_TRACKED = [
    (r"map\.(chamfer|frechet)\.mAP", "higher", 0.02, 0.0),
    (r"forecasting\.[a-z_0-9+-]+\.(minADE|minFDE|brier_minFDE)", "lower", 0.02, 0.03),
    (r"forecasting\.[a-z_0-9+-]+\.(MR|MR_nuscenes)", "lower", 0.02, 0.0),
    (r"closed_loop\.[a-z_0-9]+\.score", "higher", 0.03, 0.0),
]
#: The values a metric can take, by pattern on the last part of its dotted path: (pattern, low,
#: high, what it is). A value outside its range is a wrong number, not a move the gate can judge
#: (an mAP of 50.5 is a percentage where a fraction belongs), and so is any non-finite value;
#: a metric no pattern matches need only be finite.
METRIC_RANGES = [
    (r"m?AP|MR|MR_nuscenes|score|[a-z_]*compliance", 0.0, 1.0, "a fraction"),
    (r"minADE|minFDE|brier_minFDE", 0.0, math.inf, "a distance"),
    (r"at_fault_collisions|collisions_per_km|episodes", 0.0, math.inf, "a count"),
]


class BaselineError(ValueError):
    """A baseline or run file that cannot be used."""


@dataclass
class Comparison:
    metric: str
    baseline: float
    current: float | None
    tolerance: float
    better: str

    @property
    def change(self) -> float | None:
        return None if self.current is None else self.current - self.baseline

    @property
    def status(self) -> str:
        if self.current is None or math.isnan(self.current):
            return "MISSING"
        worse = -self.change if self.better == "higher" else self.change
        if worse > self.tolerance:
            return "REGRESSED"
        if -worse > self.tolerance:
            return "improved"
        return "ok"


def metric_problem(name: str, value) -> str | None:
    """Why ``value`` cannot be metric ``name`` (a dotted path), or None when it can."""
    if not _finite_number(value):
        return f"must be a finite number, got {value!r}"
    leaf = name.rsplit(".", 1)[-1]
    for pattern, low, high, what in METRIC_RANGES:
        if re.fullmatch(pattern, leaf):
            if not low <= value <= high:
                bounds = f">= {low:g}" if high == math.inf else f"in [{low:g}, {high:g}]"
                return f"must be {bounds} ({what}), got {value!r}"
            break
    return None


def _finite_number(value) -> bool:
    """A JSON number that is finite as a float (true and false are not numbers here)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:   # an integer beyond float's range
        return False


def _tolerance_problem(value) -> str | None:
    if not (_finite_number(value) and value >= 0):
        return f"must be a finite number >= 0, got {value!r}"
    return None


def flatten(metrics: dict, prefix: str = "") -> dict[str, float]:
    """Numeric leaves of a nested dict as ``{"a.b.c": value}`` (lists and intervals are skipped)."""
    out = {}
    for key, value in metrics.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, path + "."))
        elif isinstance(value, float) or _finite_number(value):
            out[path] = float(value)
        elif isinstance(value, int) and not isinstance(value, bool):
            out[path] = math.inf if value > 0 else -math.inf   # beyond float's range; refused where tracked
    return out


def read_run_metrics(path: str | Path) -> dict[str, float]:
    """Flattened metrics of a run directory (its ``metrics.json``) or of a metrics file."""
    return flatten(_read_object(_run_file(path), "metrics file", "a JSON object of metrics"))


def read_baseline(path: str | Path) -> dict[str, dict]:
    path = Path(path)
    data = _read_object(path, "baseline file", "a JSON object")
    if data.get("schema_version") != BASELINE_SCHEMA_VERSION:
        raise BaselineError(f"{path}: schema_version: expected {BASELINE_SCHEMA_VERSION}, "
                            f"got {data.get('schema_version')!r}")
    metrics = data.get("metrics")
    if not isinstance(metrics, dict) or not metrics:
        raise BaselineError(f"{path}: metrics: expected a non-empty object")
    for name, entry in metrics.items():
        if not isinstance(entry, dict):
            raise BaselineError(f"{path}: metrics.{name}: expected an object with value, better and tolerances, "
                                f"got {entry!r}")
        for field in ("value", "better"):
            if field not in entry:
                raise BaselineError(f"{path}: metrics.{name}.{field}: missing")
        if entry["better"] not in ("higher", "lower"):
            raise BaselineError(f"{path}: metrics.{name}.better: expected 'higher' or 'lower'")
        unknown = set(entry) - {"value", "better", "abs_tol", "rel_tol"}
        if unknown:
            raise BaselineError(f"{path}: metrics.{name}.{sorted(unknown)[0]}: unknown field")
        problem = metric_problem(name, entry["value"])
        if problem:
            raise BaselineError(f"{path}: metrics.{name}.value: {problem}")
        for field in ("abs_tol", "rel_tol"):
            problem = _tolerance_problem(entry.get(field, 0.0))
            if problem:
                raise BaselineError(f"{path}: metrics.{name}.{field}: {problem}")
    return metrics


def check_run_values(current: dict[str, float], names, run_path: str | Path) -> None:
    """A BaselineError naming the run's file for the first of ``names`` (the metrics the gate
    compares or writes) whose value in the run is not one the metric can take; metrics the run
    lacks are left to the comparison, where they count as a regression."""
    for name in sorted(names):
        if name in current:
            problem = metric_problem(name, current[name])
            if problem:
                raise BaselineError(f"{_run_file(run_path)}: {name}: {problem}")


def compare_files(baseline_path: str | Path, run_path: str | Path, tolerance_scale: float = 1.0) -> list[Comparison]:
    """``compare`` on a baseline file and a run, refusing what the gate cannot judge in either."""
    baseline = read_baseline(baseline_path)
    current = read_run_metrics(run_path)
    check_run_values(current, baseline, run_path)
    return compare(baseline, current, tolerance_scale)


def _read_object(path: Path, what: str, expected: str) -> dict:
    """The JSON object in ``path``, or a BaselineError naming the file and what is wrong."""
    require_file(path, what, BaselineError)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise BaselineError(f"{path}: not a UTF-8 text file") from None
    except json.JSONDecodeError as err:
        raise BaselineError(f"{path}: invalid JSON ({err.msg})") from None
    if not isinstance(data, dict):
        raise BaselineError(f"{path}: expected {expected}, got {type(data).__name__}")
    return data


def resolve_baseline(path: str | Path, run_path: str | Path, for_update: bool = False) -> Path:
    """``path`` itself, or for a folder of baselines the one recorded on the run's test split
    (with ``for_update``, the file to write: ``<folder>/<fingerprint>.json``)."""
    path = Path(path)
    if not path.is_dir():
        return path
    fingerprint = read_run_test_data(run_path)
    if fingerprint is None:
        raise BaselineError(f"{_run_file(run_path)}: records no test split fingerprint (run.test_data), so no "
                            f"baseline of {path}/ can be chosen for it")
    target = path / f"{fingerprint}.json"
    if not target.is_file() and not for_update:
        known = sorted(p.stem for p in path.glob("*.json"))
        raise BaselineError(f"{path}/: no baseline for this run's test split {fingerprint} (it has "
                            f"{', '.join(known) or 'none'}); this machine generated other scenes. Write one with "
                            f"`vmnbench regress --baseline {path} --run RUN --update`")
    return target


def template_baseline(path: str | Path) -> Path | None:
    """For a folder of baselines getting a file for a new test split, a file already there to
    take the tracked metrics and tolerances from (None for a plain file path, or none there)."""
    path = Path(path)
    return next(iter(sorted(path.glob("*.json"))), None) if path.is_dir() else None


def _run_file(path: str | Path) -> Path:
    path = Path(path)
    return path / "metrics.json" if path.is_dir() else path


def data_note(baseline_path: str | Path, run_path: str | Path) -> str | None:
    """A warning when the run's test split differs from the baseline's, else None (also when
    either file predates the fingerprint)."""
    recorded = json.loads(Path(baseline_path).read_text()).get("test_data")
    current = read_run_test_data(run_path)
    if recorded is None or current is None or recorded == current:
        return None
    return (f"note: the run's test split (fingerprint {current}) is not the baseline's ({recorded}): it "
            "scored other scenes, so metrics can move for that reason alone. Generating with the "
            "versions in scripts/constraints.txt (scripts/setup.sh) on the same kind of CPU reproduces "
            "the baseline's data; another CPU can simulate other traffic from the same seeds.")


def compare(baseline: dict[str, dict], current: dict[str, float],
            tolerance_scale: float = 1.0) -> list[Comparison]:
    """One ``Comparison`` per tracked metric; ``tolerance_scale`` widens or narrows every tolerance."""
    rows = []
    for name, entry in sorted(baseline.items()):
        value = float(entry["value"])
        tolerance = max(entry.get("abs_tol", 0.0), entry.get("rel_tol", 0.0) * abs(value)) * tolerance_scale
        rows.append(Comparison(name, value, current.get(name), tolerance, entry["better"]))
    return rows


def format_table(rows: list[Comparison]) -> str:
    header = f"{'metric':<40} {'baseline':>10} {'current':>10} {'change':>10} {'tolerance':>10}  status"
    lines = [header, "-" * len(header)]
    for row in rows:
        current = "-" if row.current is None else f"{row.current:.4f}"
        change = "-" if row.change is None else f"{row.change:+.4f}"
        lines.append(f"{row.metric:<40} {row.baseline:>10.4f} {current:>10} {change:>10} "
                     f"{row.tolerance:>10.4f}  {row.status}")
    return "\n".join(lines)


def new_baseline(current: dict[str, float], previous: dict[str, dict] | None = None,
                 test_data: str | None = None) -> dict:
    """A baseline holding the current values: the previous file's metrics and tolerances
    where there is one (all of which the run must have), else the ``DEFAULT_TRACKED`` metrics
    found in the run; ``test_data``
    is the run's test-split fingerprint."""
    metrics = {}
    if previous:
        missing = sorted(set(previous) - set(current))
        if missing:
            raise BaselineError(f"the run lacks {len(missing)} of the baseline's {len(previous)} tracked metrics "
                                f"({', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''}); a baseline "
                                "is rewritten only from a run that has them all")
        metrics = {name: {**entry, "value": current[name]} for name, entry in previous.items()}
    else:
        for name, value in sorted(current.items()):
            for pattern, better, abs_tol, rel_tol in DEFAULT_TRACKED:
                if re.fullmatch(pattern, name):
                    metrics[name] = {"value": value, "better": better, "abs_tol": abs_tol, "rel_tol": rel_tol}
                    break
    if not metrics:
        raise BaselineError("the run has none of the tracked metrics; nothing to write")
    baseline = {"schema_version": BASELINE_SCHEMA_VERSION, "metrics": metrics}
    if test_data is not None:
        baseline["test_data"] = test_data
    return baseline


def read_run_test_data(path: str | Path) -> str | None:
    """The test-split fingerprint a run's ``metrics.json`` records (None before it did)."""
    run = _read_object(_run_file(path), "metrics file", "a JSON object of metrics").get("run")
    return run.get("test_data") if isinstance(run, dict) else None


def write_baseline(path: str | Path, baseline: dict) -> None:
    write_json(path, baseline)
