"""One run: config -> problem -> solve -> methods -> sweep -> figures -> tensorboard and run directory.

Run directory contents: config.yaml (resolved), metrics.json, the tensorboard events file, policy.pt
(``torchgc.load_policy``), and one PNG per figure.
"""

from __future__ import annotations

import datetime
import functools
import json
import time
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from ..basis import MixtureBasis, grid
from ..export import export_onnx, export_policy, load_exported
from ..rollout import evaluate
from ..solver import DivergenceError, Solution, solve
from ..systems import build_problem, config_dict, system_config, system_module
from ..value_collocation import solve_value
from .config import ConfigError, device, solver_settings, torch_dtype
from .context import MethodResult, RunContext
from .figures import run_figures
from .methods import run_method

__all__ = ["SOLVERS", "run", "new_run_dir", "reevaluate"]

# solver.method -> backward pass with the signature of torchgc.solver.solve.
SOLVERS = {
    "gradient_collocation": solve,
    "value_collocation": solve_value,  # eq. 13; value_collocation_derivatives: Sec. V
    "value_collocation_derivatives": functools.partial(solve_value, residual="derivatives"),
}


def new_run_dir(cfg: DictConfig, root: str | Path = "runs") -> Path:
    """runs/<name>-<timestamp>, never an existing directory."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path(root) / f"{cfg.name}-{stamp}"
    path, i = base, 1
    while path.exists():
        path, i = base.with_name(f"{base.name}-{i}"), i + 1
    return path


def _grid(g: DictConfig, dtype, dev, n: int | None = None) -> torch.Tensor:
    counts = list(g.grid) if n is None else [n] * len(g.grid)
    return grid(list(g.low), list(g.high), counts, dtype=dtype, device=dev)


def basis_and_points(cfg: DictConfig, dtype, dev, n: int | None = None) -> tuple[MixtureBasis, torch.Tensor]:
    """The basis and collocation points of the solver block, or of an n^d grid for the sweep."""
    s = cfg.solver
    centres = _grid(s.centres, dtype, dev, n)
    precision = torch.tensor(OmegaConf.to_container(s.precision), dtype=dtype, device=dev)
    if n is not None and s.sweep_scale_precision:
        # Keep the kernel width in proportion to the grid spacing: spacing scales as 1/(n - 1).
        scale = torch.tensor([(n - 1) / (g - 1) for g in s.centres.grid], dtype=dtype, device=dev)
        precision = precision * scale[:, None] * scale[None, :]
    if s.collocation_points is None or n is not None:
        points = centres
    else:
        points = _grid(s.collocation_points, dtype, dev)
    try:
        return MixtureBasis(centres, precision, truncation=s.truncation), points
    except ValueError as e:
        raise ConfigError(f"config block 'solver': {e}") from None


def _solve(cfg: DictConfig, problem, basis, points, progress: bool, writer=None) -> Solution:
    method = cfg.solver.method
    if method not in SOLVERS:
        raise ConfigError(f"config key 'solver.method': unknown {method!r}; known: {', '.join(sorted(SOLVERS))}")
    bar = tqdm(total=problem.n_steps + 1, desc=f"{method} backward pass", disable=not progress, leave=False)

    def callback(n: int, info: dict[str, float]) -> None:
        bar.update(1)
        bar.set_postfix(residual=f"{info['residual']:.2e}", refresh=False)
        if writer is not None:
            for key, value in info.items():
                writer.add_scalar(f"fit/{key}", value, n)

    try:
        return SOLVERS[method](problem, basis, points, solver_settings(cfg.solver), callback)
    finally:
        bar.close()


def _summaries(cfg: DictConfig, sys_cfg: Any, problem, result: MethodResult) -> None:
    """System-specific metrics (e.g. starts that reach the goal) from the system's ``summarize`` hook."""
    summarize = getattr(system_module(cfg.problem.system), "summarize", None)
    if summarize is not None and result.evaluation is not None:
        result.metrics.update(summarize(sys_cfg, problem, result.evaluation))


def _sweep(ctx: RunContext, dtype, dev) -> list[dict[str, Any]]:
    rows = []
    for n in tqdm(list(ctx.cfg.solver.sweep), desc="resolution sweep"):
        basis, points = basis_and_points(ctx.cfg, dtype, dev, n)
        row: dict[str, Any] = {"grid": [n] * ctx.problem.state_dim}
        try:
            sol = _solve(ctx.cfg, ctx.problem, basis, points, progress=False)
        except DivergenceError as e:
            row.update(diverged=True, step=e.step, cause=e.cause)
        else:
            ev = evaluate(ctx.problem, sol.policy, ctx.starts, ctx.samples, ctx.seed)
            row.update(
                avg_reward=ev.avg_reward,
                stderr=ev.stderr,
                solve_seconds=sol.solve_seconds,
                eval_seconds=ev.seconds,
                condition_number=sol.condition_number,
                diverged=False,
            )
            ctx.writer.add_scalar("sweep/avg_reward", ev.avg_reward, n)
            ctx.writer.add_scalar("sweep/solve_seconds", sol.solve_seconds, n)
        rows.append(row)
    return rows


def _write_json(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=2, default=float) + "\n")


def run(cfg: DictConfig, run_dir: str | Path, progress: bool = True) -> dict[str, Any]:
    """Execute the run described by ``cfg`` (from ``load_config``) into ``run_dir``; returns metrics.json.

    Raises DivergenceError after writing metrics.json with status "failed" (and no rewards).
    """
    begin = time.perf_counter()
    run_dir = Path(run_dir)
    if run_dir.exists() and any(run_dir.iterdir()):
        raise ConfigError(f"run directory {run_dir} exists and is not empty; pass another --run-dir")
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    dtype, dev = torch_dtype(cfg), device(cfg)
    OmegaConf.save(cfg, run_dir / "config.yaml", resolve=True)

    system = cfg.problem.system
    try:
        sys_cfg = system_config(system, cfg.problem)
    except KeyError as e:
        raise ConfigError(f"config key 'problem.system': {e.args[0]}") from None
    problem = build_problem(system, sys_cfg, dtype=dtype, device=dev)
    basis, points = basis_and_points(cfg, dtype, dev)
    starts = _grid(cfg.evaluation.starts, dtype, dev)
    if starts.shape[1] != problem.state_dim or basis.dim != problem.state_dim:
        raise ConfigError(
            f"config: solver.centres and evaluation.starts must be {problem.state_dim}-D for system {system!r}, "
            f"got {basis.dim}-D and {starts.shape[1]}-D"
        )

    writer = SummaryWriter(str(run_dir))
    writer.add_text("config", "```yaml\n" + OmegaConf.to_yaml(cfg, resolve=True) + "```")
    metrics: dict[str, Any] = {"name": cfg.name, "system": system, "status": "ok", "methods": {}}
    try:
        try:
            solution = _solve(cfg, problem, basis, points, progress, writer)
        except DivergenceError as e:
            metrics.update(status="failed", error={"step": e.step, "time": e.time, "cause": e.cause})
            _write_json(run_dir / "metrics.json", metrics)
            raise
        solution.policy.system = {"name": system, "config": config_dict(sys_cfg)}
        solution.policy.save(run_dir / "policy.pt")
        files = [export_policy(solution.policy, run_dir / "policy.pt2", problem.state_dim)]
        if cfg.export.onnx:
            files.append(export_onnx(solution.policy, run_dir / "policy.onnx", problem.state_dim))
        metrics["exports"] = {f.name: f.stat().st_size for f in [run_dir / "policy.pt", *files]}

        ctx = RunContext(
            cfg, problem, sys_cfg, starts, cfg.evaluation.samples, cfg.evaluation.seed, solution, run_dir, writer
        )
        ev = evaluate(problem, solution.policy, starts, ctx.samples, ctx.seed)
        finite = torch.isfinite(ev.trajectories.states).all(-1)  # (N+1, B)
        if not finite.all():
            n = int((~finite).any(1).nonzero()[0])
            e = DivergenceError(
                n,
                n * problem.dt,
                f"the policy's rollout became non-finite for {int((~finite).any(0).sum())} "
                "trajectories (the model extrapolates outside its collocation domain; try solver.clamp_to_domain=true)",
            )
            metrics.update(status="failed", error={"step": e.step, "time": e.time, "cause": e.cause})
            _write_json(run_dir / "metrics.json", metrics)
            raise e
        main = MethodResult(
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
            },
            ev,
            solution.policy,
        )
        ctx.results[cfg.solver.method] = main
        for name, options in cfg.methods.items():
            ctx.results[name] = run_method(name, options, ctx)
        for name, result in ctx.results.items():
            _summaries(cfg, sys_cfg, problem, result)
            metrics["methods"][name] = result.metrics
            for key in ("avg_reward", "solve_seconds", "eval_seconds"):
                if key in result.metrics:
                    group = "eval" if key == "avg_reward" else "time"
                    writer.add_scalar(f"{group}/{name}/{key}", result.metrics[key], 0)
        metrics["solver"] = {
            "method": cfg.solver.method,
            "n_centres": basis.n_centres,
            "n_collocation_points": points.shape[0],
            "condition_number": solution.condition_number,
            "effective_rank": solution.effective_rank,
        }
        if solution.clamp_removed is not None:
            top = int(solution.clamp_removed.argmax())
            metrics["solver"]["clamp_removed"] = {
                "total": float(solution.clamp_removed.sum()),
                "max": float(solution.clamp_removed[top]),
                "at": solution.collocation_points[top].tolist(),
            }
        if cfg.solver.sweep:
            ctx.sweep = metrics["sweep"] = _sweep(ctx, dtype, dev)
        for name, fig in run_figures(ctx, ctx.results).items():
            fig.savefig(run_dir / f"{name}.png", dpi=110)
            writer.add_figure(f"fig/{name}", fig, close=True)
        flat = {
            k: v
            for k, v in _flatten(OmegaConf.to_container(cfg, resolve=True)).items()
            if isinstance(v, (int, float, str, bool))
        }
        writer.add_hparams(
            flat, {f"hparam/{n}/avg_reward": r.metrics["avg_reward"] for n, r in ctx.results.items()}, run_name="."
        )
        metrics["total_seconds"] = time.perf_counter() - begin
        _write_json(run_dir / "metrics.json", metrics)
        return metrics
    finally:
        writer.close()


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(tree, dict):
        out: dict[str, Any] = {}
        for k, v in tree.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: tree}


def reevaluate(run_dir: str | Path) -> tuple[float, float]:
    """Evaluate the exported ``policy.pt2`` of a finished run on its own problem, starts and seeds.

    Returns (re-evaluated average reward, the one recorded in metrics.json).
    """
    run_dir = Path(run_dir)
    for name in ("config.yaml", "metrics.json", "policy.pt2"):
        if not (run_dir / name).is_file():
            raise ConfigError(f"{run_dir} is not a finished run: {name} is missing")
    cfg = OmegaConf.load(run_dir / "config.yaml")
    recorded = json.loads((run_dir / "metrics.json").read_text())
    dtype, dev = torch_dtype(cfg), device(cfg)
    torch.set_num_threads(cfg.threads)
    problem = build_problem(cfg.problem.system, system_config(cfg.problem.system, cfg.problem), dtype, dev)
    policy = load_exported(run_dir / "policy.pt2")
    starts = _grid(cfg.evaluation.starts, dtype, dev)
    ev = evaluate(problem, policy, starts, cfg.evaluation.samples, cfg.evaluation.seed)
    return ev.avg_reward, recorded["methods"][cfg.solver.method]["avg_reward"]
