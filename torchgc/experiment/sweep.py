"""Sweeps: the Cartesian product of config overrides, one run each, as Ray tasks or serially in this process.

    python train.py --config configs/lqr.yaml --sweep solver.hessian_clamp=1,10 --sweep solver.centres.grid=[7,7],[9,9]

Layout: ``runs/<name>-sweep-<time>/`` holds one run directory per combination, ``<index>-<tag>/`` (the
runner's layout: config.yaml, metrics.json, events, policy), and ``sweep.json`` / ``sweep.md`` with one row
per run: its overrides, status (ok or failed), error, the average reward and solve seconds of every
method. ``tensorboard --logdir runs/<name>-sweep-<time>`` shows every finished run's hyperparameters (its
whole config) against its average rewards in one HParams table.

Every combination's config is loaded and checked before any run starts, and before the sweep directory is
made: a bad value or key stops the sweep with one ConfigError naming the combination and the key. A run that
raises (a divergence, a value only the solver rejects) is a ``failed`` row with its error; the other runs go
on. An interrupt (SIGINT, or SIGTERM via train.py) stops the sweep: sweep.json and sweep.md are written with
status "interrupted" and a row per run as its metrics.json left it (ok, failed, interrupted or "not run"),
and the interrupt is raised again.

Parallelism (``torchgc.experiment.tasks.map_runs``): each run is a Ray task that declares ``threads`` CPUs
(the config key) and runs with that many torch threads, so tasks never oversubscribe the cores. Without Ray
installed the same runs go one after another in this process, with the same outputs. Ray tasks, not
Ray Tune trials: a run is already a complete experiment with its own directory, summary row and
tensorboard events; Tune would add its own results layout, logger and dependencies (pandas, pyarrow) and
no search algorithm is wanted for a grid.
"""

from __future__ import annotations

import itertools
import json
import math
import re
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .config import ConfigError, load_config
from .rundir import creation_error, run_directory
from .runner import run
from .tasks import map_runs, ray_available
from .validate import validate

__all__ = [
    "SweepError",
    "split_values",
    "parse_sweep",
    "combinations",
    "sweep",
    "write_summary",
]


class SweepError(ValueError):
    """A ``--sweep`` argument is malformed; the message shows the expected form."""


def split_values(text: str) -> list[str]:
    """Split at the commas outside brackets: ``'1,5,10'`` -> 3 values, ``'[13,13],[21,21]'`` -> 2."""
    values, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        if ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
            if depth < 0:
                raise SweepError(f"--sweep value {text!r}: unbalanced {ch!r} at position {i}")
        elif ch == "," and depth == 0:
            values.append(text[start:i])
            start = i + 1
    if depth != 0:
        raise SweepError(f"--sweep value {text!r}: unbalanced brackets")
    return values + [text[start:]]


def parse_sweep(spec: str) -> tuple[str, list[str]]:
    """``'KEY=V1,V2'`` -> (KEY, [V1, V2]), each value written as a config override would be."""
    key, sep, values = spec.partition("=")
    key = key.strip()
    parts = split_values(values) if sep else []
    if not key or not sep or not all(p.strip() for p in parts):
        raise SweepError(
            f"--sweep {spec!r}: expected KEY=V1,V2,... with non-empty values, e.g. solver.hessian_clamp=1,5,10 or "
            "solver.centres.grid=[13,13],[21,21]"
        )
    return key, [p.strip() for p in parts]


def combinations(specs: Sequence[str]) -> list[list[str]]:
    """The Cartesian product of ``--sweep`` specs as lists of ``key=value`` overrides (the first spec varies
    slowest)."""
    parsed = [parse_sweep(s) for s in specs]
    keys = [k for k, _ in parsed]
    repeated = sorted({k for k in keys if keys.count(k) > 1})
    if repeated:
        raise SweepError(f"--sweep: key {repeated[0]!r} is swept twice; give all its values in one --sweep")
    return [list(combo) for combo in itertools.product(*([f"{k}={v}" for v in vs] for k, vs in parsed))]


def _tag(overrides: Sequence[str], limit: int = 60) -> str:
    """A short directory-safe name: the last key component and value of each override (grid=[13,13] -> grid=13x13)."""
    parts = []
    for o in overrides:
        key, _, value = o.partition("=")
        value = re.sub(r"[\[\]{}() ]", "", value).replace(",", "x")
        parts.append(f"{key.rsplit('.', 1)[-1]}={value}")
    tag = re.sub(r"[^A-Za-z0-9=.+-]+", "_", "_".join(parts)).strip("_")
    return tag[:limit].strip("_") or "base"


def _run_one(job: dict[str, Any]) -> dict[str, Any]:
    """One sweep run (a task): the runner on the job's config; any exception becomes the row's error."""
    row = {k: job[k] for k in ("index", "overrides", "run_dir")}
    try:
        metrics = run(job["config"], job["run_dir"], progress=False)
    except Exception as e:  # noqa: BLE001 -- a sweep reports every failure as a row and goes on
        return {**row, "status": "failed", "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
    return {**row, **_row_metrics(metrics), "status": "ok", "error": None}


def _row_metrics(metrics: dict[str, Any]) -> dict[str, Any]:
    methods = metrics["methods"]
    return {
        "avg_reward": {name: m["avg_reward"] for name, m in methods.items()},
        "solve_seconds": {name: m.get("solve_seconds") for name, m in methods.items()},
        "total_seconds": metrics["total_seconds"],
    }


def sweep(
    config: str | Path,
    overrides: Sequence[str],
    specs: Sequence[str],
    sweep_dir: str | Path | None = None,
    use_ray: bool | None = None,
    address: str | None = None,
) -> dict[str, Any]:
    """Run every combination of ``specs`` (``KEY=V1,V2`` strings) over the config file and its overrides.

    Returns sweep.json's content: ``{"config", "overrides", "sweep", "engine": "ray" | "serial", "rows"}``,
    rows in combination order. ``use_ray`` and ``address`` as in ``map_runs``.
    """
    combos = combinations(specs)
    base = load_config(config, overrides)  # the base config's own errors, before any combination's
    configs = []
    for combo in combos:
        try:
            cfg = load_config(config, [*overrides, *combo])
            validate(cfg)  # everything checkable without solving, before any run starts
        except ConfigError as e:
            raise ConfigError(f"--sweep {' '.join(combo)}: {e}") from None
        configs.append(cfg)
    given = sweep_dir is not None
    sweep_dir = run_directory(base, Path(sweep_dir) if given else None, kind="sweep")
    try:
        sweep_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise creation_error(e, sweep_dir, given) or e from None
    width = len(str(len(combos) - 1))
    jobs = [
        {"index": i, "overrides": combo, "run_dir": str(sweep_dir / f"{i:0{width}d}-{_tag(combo)}"), "config": cfg}
        for i, (combo, cfg) in enumerate(zip(combos, configs))
    ]
    engine = "ray" if len(jobs) > 1 and use_ray is not False and ray_available() else "serial"
    summary = {
        "config": str(config),
        "overrides": list(overrides),
        "sweep": list(specs),
        "engine": engine,
        "sweep_dir": str(sweep_dir),
        "status": "finished",
    }
    try:
        summary["rows"] = map_runs(_run_one, jobs, engine == "ray", [int(j["config"].threads) for j in jobs], address)
    except KeyboardInterrupt as e:  # what each run's directory says, then the interrupt goes on
        summary.update(status="interrupted", rows=[_row_on_disk(job) for job in jobs])
        write_summary(sweep_dir, summary)
        done = sum(r["status"] != "not run" for r in summary["rows"])
        e.record, e.run_dir = getattr(e, "record", None) or {"runs_started": done}, sweep_dir
        raise
    write_summary(sweep_dir, summary)
    return summary


def _row_on_disk(job: dict[str, Any]) -> dict[str, Any]:
    """A run's row from its metrics.json (an interrupted sweep's rows): its status, error and figures, or
    status "not run" when it has none."""
    row = {k: job[k] for k in ("index", "overrides", "run_dir")}
    try:
        metrics = json.loads((Path(job["run_dir"]) / "metrics.json").read_text())
    except (OSError, ValueError):
        return {**row, "status": "not run", "error": None}
    status = metrics.get("status")
    if status == "ok":
        return {**row, **_row_metrics(metrics), "status": "ok", "error": None}
    detail = metrics.get("error") or metrics.get("interrupted") or {}
    return {
        **row,
        "status": str(status),
        "error": detail.get("cause") or (f"stopped in stage {detail.get('stage')}" if detail else None),
    }


def _number(x: float | None) -> str:
    return "" if x is None else "nan" if isinstance(x, float) and math.isnan(x) else f"{x:.6g}"


def _table_row(cells: Sequence[str]) -> str:
    """One Markdown table row: a cell's ``|`` escaped and its line breaks as spaces, so that it stays one cell."""
    return "| " + " | ".join(c.replace("|", "\\|").replace("\n", " ") for c in cells) + " |"


def write_summary(sweep_dir: str | Path, summary: dict[str, Any]) -> None:
    """sweep.json (everything, tracebacks included) and sweep.md (one table row per run)."""
    sweep_dir = Path(sweep_dir)
    (sweep_dir / "sweep.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    rows = summary["rows"]
    methods = list(dict.fromkeys(m for r in rows for m in r.get("avg_reward", {})))
    header = ["run", "overrides", "status", *(f"{m} {what}" for m in methods for what in ("avg reward", "solve s"))]
    table = [[*header, "error"], ["---"] * (len(header) + 1)]
    for r in rows:
        numbers = [_number(r.get(key, {}).get(m)) for m in methods for key in ("avg_reward", "solve_seconds")]
        overrides = " ".join(f"`{o}`" for o in r["overrides"])
        table.append([Path(r["run_dir"]).name, overrides, r["status"], *numbers, r["error"] or ""])
    lines = [
        f"# Sweep of {summary['config']}" + (f" with {' '.join(summary['overrides'])}" if summary["overrides"] else ""),
        "",
        f"{len(rows)} runs ({summary['engine']}"
        + (", interrupted" if summary.get("status") == "interrupted" else "")
        + "): "
        + " x ".join(f"`{s}`" for s in summary["sweep"]),
        "",
        *map(_table_row, table),
    ]
    (sweep_dir / "sweep.md").write_text("\n".join(lines) + "\n")
