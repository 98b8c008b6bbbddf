"""One run: config -> validate -> the STAGES solve, refine, methods, log, figures, export -> the run directory.

Run directory contents: config.yaml (resolved), metrics.json, the tensorboard events file, policy.pt
(``torchgc.load_policy``), policy.pt2 (and policy.onnx), and one PNG per figure. The config is validated
before the directory is created (validate.py); a run that fails later keeps config.yaml, the events file
and metrics.json with status "failed" and its error (method, step, time, cause), and no policy file: those
are written last. A run stopped by SIGINT or SIGTERM (``Interrupted``; train.py turns SIGTERM into it)
likewise keeps metrics.json, with status "interrupted", the stage, method, step and seconds reached, and no
policy file. metrics.json is strict JSON (a non-finite number is null).
"""

from __future__ import annotations

import datetime
import io
import json
import math
import signal
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import yaml
from omegaconf import DictConfig, OmegaConf
from tensorboard.compat.proto.summary_pb2 import Summary
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from ..export import export_onnx, export_policy, load_exported
from ..refine import refine
from ..rollout import evaluate
from ..solver import DivergenceError, Solution
from ..systems import config_dict, system_module
from .build import basis_and_points, planning_problem, solve_config
from .config import ConfigError, load_config, own_method, refine_settings
from .context import MethodResult, RunContext
from .figures import run_figures
from .methods import run_method
from .tasks import config_map
from .validate import validate

__all__ = [
    "run",
    "Interrupted",
    "RunState",
    "STAGES",
    "solve_stage",
    "refine_stage",
    "methods_stage",
    "log_stage",
    "figures_stage",
    "export_stage",
    "new_run_dir",
    "reevaluate",
    "check_run_dir",
]


def new_run_dir(cfg: DictConfig, root: str | Path = "runs", kind: str = "") -> Path:
    """runs/<name>[-<kind>]-<timestamp> (kind: e.g. "sweep"), never an existing directory."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path(root) / "-".join(filter(None, (cfg.name, kind, stamp)))
    path, i = base, 1
    while path.exists():
        path, i = base.with_name(f"{base.name}-{i}"), i + 1
    return path


class Interrupted(KeyboardInterrupt):
    """A run stopped by a signal: SIGTERM as an exception (train.py's handler raises it; SIGINT is Python's own
    KeyboardInterrupt). ``run`` adds ``record``, what metrics.json says about it, and ``run_dir``."""

    def __init__(self, signum: int = signal.SIGTERM):
        super().__init__(signum)
        self.signum = signum


def _solve(cfg: DictConfig, problem, basis, points, progress: bool, writer=None, state=None) -> Solution:
    bar = tqdm(total=problem.n_steps + 1, desc=f"{cfg.solver.method} backward pass", disable=not progress, leave=False)

    def callback(n: int, info: dict[str, float]) -> None:
        bar.update(1)
        bar.set_postfix(residual=f"{info['residual']:.2e}", refresh=False)
        if state is not None:  # the step an interrupt reports
            state.step = n
        if writer is not None:
            for key, value in info.items():
                writer.add_scalar(f"fit/{key}", value, n)

    try:
        return solve_config(cfg, problem, basis, points, callback)
    finally:
        bar.close()


def _summaries(cfg: DictConfig, sys_cfg: Any, problem, result: MethodResult) -> None:
    """System-specific metrics (e.g. starts that reach the goal) from the system's ``summarize`` hook."""
    summarize = getattr(system_module(cfg.problem.system), "summarize", None)
    if summarize is not None and result.evaluation is not None:
        result.metrics.update(summarize(sys_cfg, problem, result.evaluation))


def _resolutions(ctx: RunContext, dtype, dev, progress: bool = True) -> list[dict[str, Any]]:
    rows = []
    for n in tqdm(list(ctx.cfg.solver.resolutions), desc="resolutions", disable=not progress):
        basis, points = basis_and_points(ctx.cfg, dtype, dev, n)
        row: dict[str, Any] = {"grid": [n] * ctx.problem.state_dim}
        try:
            sol = _solve(ctx.cfg, ctx.problem, basis, points, progress=False)
            ev = evaluate(ctx.problem, sol.policy, ctx.starts, ctx.samples, ctx.seed)
            _check_rollout(ctx.cfg.solver.method, ctx.problem, ev, _EXTRAPOLATION)
        except DivergenceError as e:
            row.update(diverged=True, step=e.step, cause=e.cause)
        else:
            row.update(
                avg_reward=ev.avg_reward,
                stderr=ev.stderr,
                solve_seconds=sol.solve_seconds,
                eval_seconds=ev.seconds,
                condition_number=sol.condition_number,
                outside_fraction=ev.outside_fraction(*sol.domain),
                diverged=False,
            )
            ctx.writer.add_scalar("resolutions/avg_reward", ev.avg_reward, n)
            ctx.writer.add_scalar("resolutions/solve_seconds", sol.solve_seconds, n)
        rows.append(row)
    return rows


def _strict(tree: Any) -> Any:
    """``tree`` with every non-finite float replaced by None (strict JSON has no NaN or Infinity)."""
    if isinstance(tree, dict):
        return {k: _strict(v) for k, v in tree.items()}
    if isinstance(tree, list):
        return [_strict(v) for v in tree]
    return None if isinstance(tree, float) and not math.isfinite(tree) else tree


def _write_json(path: Path, data: dict[str, Any]) -> None:
    """Strict JSON: non-finite numbers become null (the run's status says whether it succeeded)."""
    plain = json.loads(json.dumps(data, default=float))  # tensors and numpy scalars as floats
    path.write_text(json.dumps(_strict(plain), indent=2, allow_nan=False) + "\n")


# What a non-finite rollout of the run's own policy usually means, and the setting against it.
_EXTRAPOLATION = "the model extrapolates outside its collocation domain; try solver.clamp_to_domain=true"


def _check_rollout(name: str, problem, ev, hint: str = "") -> None:
    """Raise DivergenceError (naming method ``name``) unless the evaluated trajectories and the average
    reward are finite: a non-finite result is a failure, never a number to report."""
    finite = torch.isfinite(ev.trajectories.states).all(-1)  # (N+1, B)
    if not finite.all():
        n = int((~finite).any(1).nonzero()[0])
        count = int((~finite).any(0).sum())
        cause = f"the rollout became non-finite for {count} trajectories" + (f" ({hint})" if hint else "")
        raise DivergenceError(n, n * problem.dt, cause, name)
    if not math.isfinite(ev.avg_reward):
        raise DivergenceError(problem.n_steps, problem.horizon, f"the average reward is {ev.avg_reward}", name)


def check_run_dir(run_dir: Path) -> None:
    """A run directory must be new, or an empty folder: a run never overwrites another's files."""
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"--run-dir {run_dir} is a file; pass a new or empty directory")
    if run_dir.is_dir() and any(run_dir.iterdir()):
        raise ConfigError(f"run directory {run_dir} exists and is not empty; pass another --run-dir")


_POLICY_FILES = ("policy.pt", "policy.pt2", "policy.onnx")


def _fail(run_dir: Path, metrics: dict[str, Any], method: str, e: Exception) -> None:
    """Record a failed run: metrics.json with status "failed", the method, the step and the cause; no
    policy file is left behind."""
    if isinstance(e, DivergenceError):
        error = {"method": method, "step": e.step, "time": e.time, "cause": e.cause}
    else:
        error = {"method": method, "step": None, "time": None, "cause": f"{type(e).__name__}: {e}"}
    metrics.update(status="failed", error=error)
    metrics.pop("exports", None)
    for name in _POLICY_FILES:
        (run_dir / name).unlink(missing_ok=True)
    _write_json(run_dir / "metrics.json", metrics)


def _interrupted(state: RunState, e: KeyboardInterrupt) -> dict[str, Any]:
    """Record an interrupted run like a failed one: metrics.json with status "interrupted" and where it stopped
    (stage, method, step when known, seconds since the start, signal); no policy file."""
    signum = getattr(e, "signum", signal.SIGINT)
    record = {
        "signal": signal.Signals(signum).name,
        "stage": state.stage,
        "method": state.method,
        "step": state.step,
        "seconds": time.perf_counter() - state.begin,
    }
    metrics = state.metrics
    metrics.update(status="interrupted", interrupted=record)
    metrics.pop("exports", None)
    run_dir = Path(state.ctx.run_dir)
    for name in _POLICY_FILES:
        (run_dir / name).unlink(missing_ok=True)
    _write_json(run_dir / "metrics.json", metrics)
    return record


@dataclass
class RunState:
    """What the stages of a run share: the context the methods and figures see, the basis and points of the
    solve, metrics.json as it grows, and ``method``, the method at work (named by a failure)."""

    ctx: RunContext
    basis: Any
    points: torch.Tensor
    metrics: dict[str, Any]
    progress: bool
    begin: float
    method: str
    stage: str = ""
    step: int | None = None
    # why the run has no backward pass (solve_stage): where it diverged, or solver.backward_pass is false
    without_pass: dict[str, Any] | None = None


def solve_stage(state: RunState) -> None:
    """Stage "solve": the backward pass of solver.method and its rollout from the starts (ctx.solution, and
    ctx.results under the scheme's method, e.g. gradient_collocation).

    With solver.refine set, a diverged pass (or a non-finite rollout of its policy) does not stop the run: it
    is recorded in ``state.without_pass``, ctx.solution stays None, and the refinement starts from zero
    controls alone; so it does with solver.backward_pass false, which skips the pass."""
    ctx, cfg = state.ctx, state.ctx.cfg
    problem = ctx.problem
    if not cfg.solver.backward_pass:
        state.without_pass = {"skipped": True, "solve_seconds": 0.0}
        return
    begin = time.perf_counter()
    try:
        solution = _solve(cfg, problem, state.basis, state.points, state.progress, ctx.writer, state)
        ev = evaluate(problem, solution.policy, ctx.starts, ctx.samples, ctx.seed)
        _check_rollout(state.method, problem, ev, _EXTRAPOLATION)
    except DivergenceError as e:
        if refine_settings(cfg.solver) is None:
            raise
        state.without_pass = {
            "diverged": True,
            "step": e.step,
            "time": e.time,
            "cause": e.cause,
            "solve_seconds": time.perf_counter() - begin,
        }
        return
    ctx.solution = solution
    ctx.results[own_method(cfg)] = MethodResult(
        {
            "avg_reward": ev.avg_reward,
            "stderr": ev.stderr,
            "solve_seconds": solution.solve_seconds,
            "setup_seconds": solution.setup_seconds,
            "eval_seconds": ev.seconds,
            "condition_number": solution.condition_number,
            "effective_rank": solution.effective_rank,
            "n_parameters": solution.n_parameters,
            "max_residual": float(solution.diagnostics["residual"].max()),
            # where the trajectories leave the fitted region, the policy is the model's extrapolation
            # (or, with solver.clamp_to_domain, its value on the box's boundary)
            "outside_fraction": ev.outside_fraction(*solution.domain),
        },
        ev,
        solution.policy,
    )


def refine_stage(state: RunState) -> None:
    """Stage "refine" (solver.refine; nothing when it is null): optimal characteristics from data starts
    warm-started by the backward pass, and the policy made from them (torchgc.refine). It becomes the run's own
    result, figure and export; the backward pass's figures stay in metrics under ``backward_pass`` (where there
    is none, why: the step, the cause and the seconds of a diverged pass, or ``skipped``; the refinement then
    starts from zero controls over the collocation points' box), and each round's under ``rounds``."""
    ctx, cfg = state.ctx, state.ctx.cfg
    settings = refine_settings(cfg.solver)
    if settings is None:
        return
    name = own_method(cfg)
    state.method = f"{name} (refine)"
    problem, solution, writer = ctx.problem, ctx.solution, ctx.writer
    bar = tqdm(
        desc="refine: iLQR from data starts, exchange sweeps", unit="round", disable=not state.progress, leave=False
    )

    parallel = config_map("solver.refine.ray_tasks", cfg.threads) if settings.characteristics.tasks > 1 else None
    # Each round's policy is scored on the problem iLQR plans on (the arm's has its points thinned, so that a
    # round's evaluation costs little beside the round); the refined policy is then evaluated on the problem.
    plan = planning_problem(cfg, ctx.system_config, problem)
    last: list = []  # the last round's evaluation: that of the refined policy (torchgc.refine.refine)

    def evaluation(policy) -> float:
        last[:] = [evaluate(plan, policy, ctx.starts, ctx.samples, ctx.seed)]
        return last[0].avg_reward

    def callback(record: dict[str, Any]) -> None:
        i = bar.n
        bar.update(1)
        bar.set_postfix(data=f"{record['data_avg_reward']:.3f}", eval=f"{record['eval_avg_reward']:.3f}", refresh=False)
        for key in ("data_avg_reward", "eval_avg_reward", "improved", "running", "seconds"):
            writer.add_scalar(f"refine/{key}", record[key], i)

    # the box of the collocation points (Solution.domain), also where the pass diverged
    domain = (state.points.amin(0), state.points.amax(0)) if solution is None else solution.domain
    try:
        result = refine(
            plan,
            None if solution is None else solution.policy,
            state.basis,
            domain,
            list(cfg.solver.centres.grid),
            ctx.starts,
            settings,
            callback,
            evaluation,
            parallel,
        )
    finally:
        bar.close()
    ev = last[0] if plan is problem else evaluate(problem, result.policy, ctx.starts, ctx.samples, ctx.seed)
    _check_rollout(state.method, problem, ev)
    if solution is None:
        metrics = {"backward_pass": state.without_pass}
        before = state.without_pass["solve_seconds"]
    else:
        backward = ctx.results[name]
        metrics = dict(backward.metrics)
        metrics["backward_pass"] = {
            key: backward.metrics[key] for key in ("avg_reward", "stderr", "solve_seconds", "eval_seconds")
        }
        before = solution.solve_seconds
    metrics.update(
        avg_reward=ev.avg_reward,
        stderr=ev.stderr,
        eval_seconds=ev.seconds,
        solve_seconds=before + result.seconds,
        refine_seconds=result.seconds,
        outside_fraction=ev.outside_fraction(*domain),
        policy=settings.policy,
        n_data_starts=result.characteristics.states.shape[1],
        rounds=result.rounds,
    )
    ctx.results[name] = MethodResult(metrics, ev, result.policy)
    state.method = cfg.solver.method


def methods_stage(state: RunState) -> None:
    """Stage "methods": every entry of ``methods`` in order (baselines, the grid DP last), each rollout checked."""
    ctx = state.ctx
    problem = ctx.problem
    for name, options in ctx.cfg.methods.items():
        state.method = name
        result = ctx.results[name] = run_method(name, options, ctx)
        if result.evaluation is not None:
            _check_rollout(name, problem, result.evaluation)
        elif not math.isfinite(result.metrics["avg_reward"]):
            raise DivergenceError(
                problem.n_steps, problem.horizon, f"the average reward is {result.metrics['avg_reward']}", name
            )
    state.method = ctx.cfg.solver.method


def log_stage(state: RunState) -> None:
    """Stage "log": every method's metrics into metrics.json and tensorboard, the solve's diagnostics, and the
    resolution ladder (solver.resolutions)."""
    ctx, cfg, metrics = state.ctx, state.ctx.cfg, state.metrics
    solution, writer = ctx.solution, ctx.writer
    for name, result in ctx.results.items():
        _summaries(cfg, ctx.system_config, ctx.problem, result)
        metrics["methods"][name] = result.metrics
        for key in ("avg_reward", "solve_seconds", "eval_seconds"):
            if key in result.metrics:
                group = "eval" if key == "avg_reward" else "time"
                writer.add_scalar(f"{group}/{name}/{key}", result.metrics[key], 0)
    metrics["solver"] = {
        "method": cfg.solver.method,
        "n_centres": state.basis.n_centres,
        "n_collocation_points": state.points.shape[0],
    }
    if solution is None:  # the pass diverged or was skipped, and the refinement went on without it
        metrics["solver"]["backward_pass"] = state.without_pass
    else:
        metrics["solver"].update(condition_number=solution.condition_number, effective_rank=solution.effective_rank)
    if solution is not None and solution.clamp_removed is not None:
        top = int(solution.clamp_removed.argmax())
        metrics["solver"]["clamp_removed"] = {
            "total": float(solution.clamp_removed.sum()),
            "max": float(solution.clamp_removed[top]),
            "at": solution.collocation_points[top].tolist(),
        }
    if cfg.solver.resolutions:
        problem = ctx.problem
        ctx.resolutions = metrics["resolutions"] = _resolutions(ctx, problem.dtype, problem.device, state.progress)


def _write_figure(writer: SummaryWriter, run_dir: Path, name: str, fig: Any) -> None:
    """``name``.png in the run directory and the same PNG as tensorboard image ``fig/name``: the figure is
    rendered once (``add_figure`` would render it a second time)."""
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    png = buffer.getvalue()
    (run_dir / f"{name}.png").write_bytes(png)
    width, height = struct.unpack(">II", png[16:24])  # the PNG header's IHDR chunk
    image = Summary.Image(height=height, width=width, colorspace=4, encoded_image_string=png)
    writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=f"fig/{name}", image=image)]))


def figures_stage(state: RunState) -> None:
    """Stage "figures": every figure as a PNG in the run directory and in tensorboard (unless `figures: false`),
    then the HParams row."""
    ctx, cfg, writer = state.ctx, state.ctx.cfg, state.ctx.writer
    for name, fig in run_figures(ctx, ctx.results).items() if cfg.figures else ():
        _write_figure(writer, Path(ctx.run_dir), name, fig)
    # lists (grids, matrices) as their text, so that a sweep over them shows in the HParams table
    flat = {
        k: v if isinstance(v, (int, float, str, bool)) else str(v)
        for k, v in _flatten(OmegaConf.to_container(cfg, resolve=True)).items()
        if v is not None
    }
    writer.add_hparams(
        flat, {f"hparam/{n}/avg_reward": r.metrics["avg_reward"] for n, r in ctx.results.items()}, run_name="."
    )


def export_stage(state: RunState) -> None:
    """Stage "export", last: the policy files, then metrics.json; a run that failed before leaves none."""
    ctx, metrics = state.ctx, state.metrics
    run_dir, problem, policy = Path(ctx.run_dir), ctx.problem, ctx.results[own_method(ctx.cfg)].controller
    policy.system = {"name": ctx.cfg.problem.system, "config": config_dict(ctx.system_config)}
    policy.save(run_dir / "policy.pt")
    files = [export_policy(policy, run_dir / "policy.pt2", problem.state_dim)]
    if ctx.cfg.export.onnx:
        files.append(export_onnx(policy, run_dir / "policy.onnx", problem.state_dim))
    metrics["exports"] = {f.name: f.stat().st_size for f in [run_dir / "policy.pt", *files]}
    metrics["total_seconds"] = time.perf_counter() - state.begin
    _write_json(run_dir / "metrics.json", metrics)


# The stages of a run, in order; each reads and extends the RunState.
STAGES: list[tuple[str, Callable[[RunState], None]]] = [
    ("solve", solve_stage),
    ("refine", refine_stage),
    ("methods", methods_stage),
    ("log", log_stage),
    ("figures", figures_stage),
    ("export", export_stage),
]


def run(cfg: DictConfig, run_dir: str | Path, progress: bool = True) -> dict[str, Any]:
    """Execute the run described by ``cfg`` (from ``load_config``) into ``run_dir``; returns metrics.json.

    The whole config is validated first (ConfigError, and no run directory is created); then the ``STAGES``
    run in order. A failure after that (DivergenceError: a diverged solve, a non-finite rollout or average
    reward; or any other error) writes metrics.json with status "failed", the method, the step and the cause,
    removes the policy files, and is raised again.
    """
    begin = time.perf_counter()
    run_dir = Path(run_dir)
    check_run_dir(run_dir)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    checked = validate(cfg)
    ctx = checked.context
    metrics: dict[str, Any] = {"name": cfg.name, "system": cfg.problem.system, "status": "ok", "methods": {}}
    state = RunState(ctx, checked.basis, checked.points, metrics, progress, begin, cfg.solver.method, "setup")
    run_dir.mkdir(parents=True, exist_ok=True)
    ctx.run_dir = run_dir
    try:
        OmegaConf.save(cfg, run_dir / "config.yaml", resolve=True)
        writer = ctx.writer = SummaryWriter(str(run_dir))
        try:
            writer.add_text("config", "```yaml\n" + OmegaConf.to_yaml(cfg, resolve=True) + "```")
            for name, stage in STAGES:
                state.stage, state.step = name, None
                stage(state)
            return metrics
        except Exception as e:
            _fail(run_dir, metrics, state.method, e)
            raise
        finally:
            writer.close()
    except KeyboardInterrupt as e:  # SIGINT, or SIGTERM as Interrupted
        e.record, e.run_dir = _interrupted(state, e), run_dir
        raise


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(tree, dict):
        out: dict[str, Any] = {}
        for k, v in tree.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: tree}


def _read_run(run_dir: Path) -> tuple[DictConfig, dict[str, Any]]:
    """A run directory's config.yaml and metrics.json; ConfigError if either is missing or unreadable."""
    for name in ("config.yaml", "metrics.json"):
        if not (run_dir / name).is_file():
            raise ConfigError(f"{run_dir} is not a run directory: {name} is missing")
    try:
        cfg = OmegaConf.load(run_dir / "config.yaml")
        recorded = json.loads((run_dir / "metrics.json").read_text())
    except (yaml.YAMLError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{run_dir}: cannot read config.yaml or metrics.json ({str(e).splitlines()[0]})") from None
    if not isinstance(cfg, DictConfig) or not isinstance(recorded, dict):
        raise ConfigError(f"{run_dir}: config.yaml and metrics.json must each hold a mapping")
    return cfg, recorded


def reevaluate(run_dir: str | Path) -> tuple[float, float]:
    """Evaluate the exported ``policy.pt2`` of a finished run on its own problem, starts and seeds.

    Returns (re-evaluated average reward, the one recorded in metrics.json). A failed run (status "failed"),
    a missing or damaged file raises ConfigError saying so.
    """
    run_dir = Path(run_dir)
    cfg, recorded = _read_run(run_dir)
    if recorded.get("status") == "interrupted":
        raise ConfigError(f"{run_dir}: the run was interrupted; it has no policy to evaluate")
    if recorded.get("status") != "ok":
        error = recorded.get("error") or {}
        raise ConfigError(
            f"{run_dir}: the run failed ({error.get('method')} at step {error.get('step')}: {error.get('cause')}); "
            "it has no policy to evaluate"
        )
    try:
        reference = float(recorded["methods"][own_method(cfg)]["avg_reward"])
    except (KeyError, TypeError, ValueError):
        raise ConfigError(f"{run_dir}: metrics.json records no average reward for {own_method(cfg)!r}") from None
    if not (run_dir / "policy.pt2").is_file():
        raise ConfigError(f"{run_dir} is not a finished run: policy.pt2 is missing")
    try:
        # re-evaluating exports nothing: a run exported to ONNX re-evaluates without the onnx extra
        cfg = load_config(None, ["export.onnx=false"], base=cfg)
        checked = validate(cfg)
        policy = load_exported(run_dir / "policy.pt2")
    except ValueError as e:
        raise ConfigError(f"{run_dir}: {e}") from None
    torch.set_num_threads(cfg.threads)
    ctx = checked.context
    ev = evaluate(ctx.problem, policy, ctx.starts, ctx.samples, ctx.seed)
    return ev.avg_reward, reference
