"""Bounds before work: what a config will allocate and how many steps it takes, estimated from its sizes alone.

``check_bounds(cfg)`` runs first in ``validate``, before anything is built: a config whose solve, rollouts,
DP grid, potential-field chunks or obstacle bumps would not fit ``max_memory_gb`` (default: 0.8 x this
machine's physical memory), whose step count exceeds ``max_steps``, or whose geometry is degenerate (a box of
zero extent, high not above low, one centre or point per axis where the scheme's rows need two) is a
ConfigError naming the keys and the estimate. Estimates are of the largest arrays only (within a small
factor); nothing large is allocated to make them.
"""

from __future__ import annotations

import math
import os
import re
from typing import Any

from omegaconf import DictConfig, OmegaConf

from .config import ConfigError

__all__ = ["check_bounds", "default_memory_gb"]


def default_memory_gb() -> float:
    """0.8 x this machine's physical memory, in GB (1e9 bytes)."""
    try:
        return 0.8 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 1e9
    except (ValueError, OSError, AttributeError):  # no sysconf: a generous 16 GB
        return 16.0


def _counts(block: Any) -> list[int] | None:
    """A grid block's counts when they are whole numbers >= 1 (else None: config_grid reports them)."""
    return _whole_counts(block.get("grid") if isinstance(block, dict) else None)


def _whole_counts(grid: Any) -> list[int] | None:
    """``grid`` when it is a list of whole numbers >= 1, else None."""
    if not isinstance(grid, list) or not grid or not all(type(n) is int and n >= 1 for n in grid):
        return None
    return grid


def _numbers(values: Any) -> list[float] | None:
    if not isinstance(values, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return None
    return [float(v) for v in values]


def _check_box(key: str, block: Any, strict: bool) -> None:
    """high above low on every axis (``strict``: the solver's boxes), or where the grid has more than one
    point (the starts: low == high is one start along that axis)."""
    if not isinstance(block, dict):
        return
    low, high, grid = _numbers(block.get("low")), _numbers(block.get("high")), _counts(block)
    if low is None or high is None or grid is None or not (len(low) == len(high) == len(grid)):
        return
    for i, (lo, hi, n) in enumerate(zip(low, high, grid)):
        if not (math.isfinite(lo) and math.isfinite(hi)):
            continue  # config_grid's own message
        if hi < lo or (hi == lo and (strict or n > 1)):
            raise ConfigError(
                f"config key '{key}.high[{i}]': must be above {key}.low[{i}] = {lo:g}, got {hi:g} "
                f"(a box of {'zero' if hi == lo else 'negative'} extent along axis {i})"
            )


def _gb(n_bytes: float) -> str:
    return f"{n_bytes / 1e9:.3g} GB"


def check_bounds(cfg: DictConfig) -> None:
    """ConfigError for a degenerate geometry, too many steps, or an estimated allocation above max_memory_gb."""
    c = OmegaConf.to_container(cfg, resolve=True)
    limit = c.get("max_memory_gb")  # both in range: load_config checked them
    limit_gb = default_memory_gb() if limit is None else limit
    max_steps = c.get("max_steps")
    s, p, e = c["solver"], c["problem"], c["evaluation"]
    _check_box("solver.centres", s.get("centres"), strict=True)
    _check_box("solver.collocation_points", s.get("collocation_points"), strict=True)
    _check_box("evaluation.starts", e.get("starts"), strict=False)

    centres = _counts(s.get("centres"))
    points = _counts(s.get("collocation_points")) if s.get("collocation_points") else centres
    points_key = "solver.collocation_points.grid" if s.get("collocation_points") else "solver.centres.grid"
    if s.get("method") == "rusanov" and points is not None and min(points) < 2:
        raise ConfigError(
            f"config key '{points_key}': solver.method 'rusanov' fits on stencils of the collocation grid, which "
            f"needs at least 2 points per axis, got {points}"
        )
    agreement = s.get("agreement_weight")
    if isinstance(agreement, (int, float)) and agreement > 0 and centres is not None and math.prod(centres) < 2:
        raise ConfigError(
            f"config key 'solver.centres.grid': solver.agreement_weight = {agreement:g} ties neighbouring centres, "
            f"which needs at least 2 centres, got {centres}; set agreement_weight=0 or use more centres"
        )

    horizon, dt = p.get("horizon"), p.get("dt")
    steps = None
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (horizon, dt)) and dt > 0 and horizon > 0:
        steps = horizon / dt
        if not math.isfinite(steps) or steps > max_steps:
            raise ConfigError(
                f"config keys 'problem.horizon', 'problem.dt': {horizon:g} / {dt:g} = {steps:.3g} steps, more than "
                f"max_steps = {max_steps} (raise max_steps, or use a shorter horizon or a larger dt)"
            )
        steps = round(steps) + 1
    itemsize = 4 if c.get("dtype") == "float32" else 8

    def refuse(keys: str, what: str, n_bytes: float) -> None:
        if n_bytes > limit_gb * 1e9:
            keys = ", ".join(f"'{k}'" for k in dict.fromkeys(re.findall(r"'([^']+)'", keys)))  # each key once
            raise ConfigError(
                f"config keys {keys}: {what} need an estimated {_gb(n_bytes)}, more than max_memory_gb = "
                f"{limit_gb:.3g} (set max_memory_gb to allow it, or use smaller sizes)"
            )

    d = len(centres) if centres else 1
    bumps = 0.0
    lines = p.get("obstacles") if isinstance(p.get("obstacles"), list) else []
    for i, line in enumerate(lines):
        if not isinstance(line, dict):
            continue
        start, end, spacing = _numbers(line.get("start")), _numbers(line.get("end")), line.get("spacing")
        if start is None or end is None or len(start) != len(end) or not isinstance(spacing, (int, float)):
            bumps += 1
            continue
        length = math.dist(start, end) if all(map(math.isfinite, start + end)) else math.inf
        n = length / spacing + 1 if spacing > 0 else 1.0
        if not math.isfinite(n) or n > 1e7:
            raise ConfigError(
                f"config keys 'problem.obstacles[{i}].start', 'problem.obstacles[{i}].end', "
                f"'problem.obstacles[{i}].spacing': a line of {length:.3g} / {spacing:g} = {n:.3g} bumps, more than "
                "10^7 (use a larger spacing)"
            )
        bumps += n
    if centres is not None and points is not None:
        k, m = math.prod(centres), math.prod(points)
        cols = k * (1 + d)  # a degree-1 basis: a value and d slopes per centre (a value basis fewer)
        rows = m * (1 + d) * 2  # the target rows, and about as many regularising ones
        truncation = s.get("truncation")
        if isinstance(truncation, (int, float)) and truncation > 0:  # sparse: the neighbours a row
            nonzeros = rows * min(cols, (1 + d) * 3**d)
            refuse(
                f"'solver.centres.grid', '{points_key}'",
                f"the solve's sparse design ({rows:.3g} rows, {nonzeros:.3g} nonzeros)",
                nonzeros * (itemsize + 8),
            )
        else:
            refuse(
                f"'solver.centres.grid', '{points_key}'",
                f"the solve's design ({rows:.3g} x {cols:.3g}) and normal matrix",
                (rows * cols + cols * cols) * itemsize,
            )
        if steps is not None:
            refuse(
                "'solver.centres.grid', 'problem.horizon', 'problem.dt'",
                f"the weights of {steps:.3g} steps",
                steps * cols * itemsize,
            )
        refuse(
            f"'{points_key}', 'problem.obstacles'",
            f"the rewards of {bumps:.3g} bumps at {m:.3g} points",
            m * bumps * d * itemsize,
        )
    refine = s.get("refine")
    per_feature = refine.get("data_per_feature", 1.5) if isinstance(refine, dict) else None
    data_grid = _whole_counts(refine.get("data_grid")) if isinstance(refine, dict) else None
    if centres is not None and steps is not None and isinstance(per_feature, (int, float)) and per_feature > 0:
        # iLQR's expansion along every data start's trajectory: states, controls, gains and the stacked
        # derivatives of dynamics and cost, (d + m)^2 numbers a step (m <= d here), a few copies of each
        data = per_feature * math.prod(centres) * (1 + d) if data_grid is None else math.prod(data_grid)
        refuse(
            "'solver.refine.data_per_feature', 'solver.refine.data_grid', 'solver.centres.grid', 'problem.horizon', "
            "'problem.dt'",
            f"the refinement's iLQR over {data:.3g} data starts x {steps:.3g} steps",
            data * steps * 4 * (2 * d) ** 2 * itemsize * 3,
        )
    starts = _counts(e.get("starts"))
    samples = e.get("samples")
    if starts is not None and steps is not None and type(samples) is int and samples >= 1:
        b = math.prod(starts) * samples
        refuse(
            "'evaluation.starts.grid', 'evaluation.samples', 'problem.horizon', 'problem.dt'",
            f"trajectories of {steps:.3g} steps x {b:.3g} rollouts x {d} states",
            steps * b * d * itemsize * 2,  # the states and the controls, about as many
        )
    methods = c.get("methods") if isinstance(c.get("methods"), dict) else {}
    for name, options in methods.items():
        if not isinstance(options, dict):
            continue
        method = options.get("method", name)
        grid_dp = options.get("grid_dp") if method == "frozen_obstacles" else options if method == "grid_dp" else None
        n = grid_dp.get("n") if isinstance(grid_dp, dict) else None
        if isinstance(n, list) and n and all(type(v) is int and v >= 1 for v in n) and steps is not None:
            refuse(
                f"'methods.{name}.n', 'problem.horizon', 'problem.dt'",
                f"the DP grid of {math.prod(n):.3g} nodes x {steps:.3g} steps",
                math.prod(n) * steps * itemsize * 2,
            )
        rows = options.get("max_rows", 4096) if method == "potential_field" else None
        if type(rows) is int and rows >= 1 and steps is not None:
            refuse(
                f"'methods.{name}.max_rows', 'problem.horizon', 'problem.dt'",
                f"potential-field chunks of {rows} trajectories x {steps:.3g} steps",
                rows * steps * d * itemsize * 2,
            )
