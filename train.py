#!/usr/bin/env python
"""Solve a control problem by gradient collocation, evaluate it against the config's methods, log everything.

    python train.py                                   # the default job: configs/point_mass_u.yaml
    python train.py --config configs/lqr.yaml         # any config
    python train.py --config configs/lqr.yaml --run-dir runs/mine solver.ridge=1e-10 evaluation.samples=16
    python train.py --evaluate runs/mine             # re-evaluate the exported policy.pt2 of a finished run
    python train.py --config configs/lqr.yaml --sweep solver.hessian_clamp=1,10 --sweep solver.centres.grid=[7,7],[9,9]
                                                      # every combination, each run a Ray task (when installed)

Outputs go to runs/<name>-<timestamp>/ (config.yaml, metrics.json, tensorboard events, policy files, PNGs);
watch them with ``tensorboard --logdir runs``. Config keys: docs/CONFIG.md.

Exit codes: 0 success; 2 a bad config, override, option or run directory (nothing is written: the whole
config is checked first); 3 a failed solve (the run directory holds config.yaml and metrics.json with
"status": "failed", the method, the step and the cause, and no policy file); 130 / 143 interrupted by SIGINT
(Ctrl-C) / SIGTERM (one line on stderr; metrics.json says "status": "interrupted" with the stage, method, step
and seconds reached, and no policy file is left; a sweep's sweep.json likewise); 1 --evaluate found a
different average reward, or an unexpected error (with its traceback).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "point_mass_u.yaml"


def _raise_interrupted(signum, frame):
    from torchgc.experiment.runner import Interrupted

    raise Interrupted(signum)


def _interrupt_line(e: KeyboardInterrupt) -> str:
    """The one line of an interrupted run or sweep, from what runner.run or sweep.sweep recorded."""
    name = signal.Signals(getattr(e, "signum", signal.SIGINT)).name
    record, run_dir = getattr(e, "record", None), getattr(e, "run_dir", None)
    if run_dir is None:
        return f"error: interrupted ({name}) before any run directory was made; nothing was written"
    where = ""
    if record and record.get("stage"):
        step = f", step {record['step']}" if record.get("step") is not None else ""
        where = f" in stage {record['stage']} ({record['method']}{step}) after {record['seconds']:.1f} s"
    return f"error: interrupted ({name}){where}; no policy was written; see {run_dir}"


def main(argv: list[str] | None = None) -> int:
    """The command line; SIGTERM stops it as SIGINT does (exit 143 / 130, see the module docstring)."""
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _raise_interrupted)
    try:
        return _main(argv)
    except KeyboardInterrupt as e:
        print(_interrupt_line(e), file=sys.stderr)
        return 128 + getattr(e, "signum", signal.SIGINT)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _main(argv: list[str] | None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=None, help=f"YAML config (default: {DEFAULT_CONFIG})")
    parser.add_argument("--run-dir", type=Path, default=None, help="output directory (default: runs/<name>-<time>)")
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    parser.add_argument(
        "--evaluate", type=Path, metavar="RUN_DIR", help="re-evaluate a finished run's exported policy.pt2 and exit"
    )
    parser.add_argument(
        "--sweep",
        action="append",
        metavar="KEY=V1,V2",
        help="run every combination of these values (repeatable); --run-dir is then the sweep directory",
    )
    parser.add_argument("--ray-address", metavar="ADDRESS", help="join this Ray cluster instead of a local instance")
    parser.add_argument("overrides", nargs="*", help="dotted config overrides, e.g. solver.ridge=1e-10")
    args = parser.parse_intermixed_args(argv)  # overrides may come before and after the options
    if args.ray_address is not None:
        from torchgc.experiment.tasks import init_ray, ray_available

        if not ray_available():
            print(
                f'error: --ray-address {args.ray_address}: Ray is not installed; pip install -e ".[ray]"',
                file=sys.stderr,
            )
            return 2
        if args.evaluate is None:  # join it first: the sweep's runs and methods.potential_field.ray use it
            try:
                init_ray(args.ray_address)
            except (ConnectionError, ValueError) as e:
                print(f"error: --ray-address: {' '.join(str(e).split())}", file=sys.stderr)
                return 2
    if args.sweep and args.evaluate is None:
        return run_sweep(args)

    from torchgc.experiment.config import ConfigError, load_config
    from torchgc.experiment.rundir import creation_error, run_directory
    from torchgc.experiment.runner import reevaluate, run
    from torchgc.solver import DivergenceError

    if args.evaluate is not None:
        given = [f"--{k.replace('_', '-')}" for k in ("config", "run_dir", "sweep") if getattr(args, k) is not None]
        given += ["overrides"] if args.overrides else []
        if given:
            print(
                f"error: --evaluate re-evaluates a run as it was configured; it takes no {' or '.join(given)} "
                "(start a new run to change the config)",
                file=sys.stderr,
            )
            return 2
        try:
            now, recorded = reevaluate(args.evaluate)
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        same = abs(now - recorded) <= 1e-9 * max(1.0, abs(recorded))
        print(
            f"{args.evaluate}: exported policy average reward {now:.10g} (metrics.json: {recorded:.10g})"
            f" {'matches' if same else 'DIFFERS'}"
        )
        return 0 if same else 1

    run_dir = None
    try:
        cfg = load_config(args.config or DEFAULT_CONFIG, args.overrides)
        run_dir = run_directory(cfg, args.run_dir)
        metrics = run(cfg, run_dir, progress=not args.no_progress)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the run directory could not be made after all (a file system's own refusal)
        error = creation_error(e, run_dir, args.run_dir is not None) if run_dir is not None else None
        if error is None:
            raise
        print(f"error: {error}", file=sys.stderr)
        return 2
    except DivergenceError as e:
        print(f"error: {e} (no policy was written; see {run_dir}/metrics.json)", file=sys.stderr)
        return 3
    print(f"run directory: {run_dir}")
    for name, m in metrics["methods"].items():
        extra = f" +- {m['stderr']:.2g}" if m.get("stderr") else ""
        print(
            f"  {name:>22}: average reward {m['avg_reward']:.6g}{extra}   "
            f"solve {m['solve_seconds']:.3g} s   eval {m['eval_seconds']:.3g} s"
        )
        if m.get("outside_fraction", 0.0) > 0.0:
            share = f"{100 * m['outside_fraction']:.3g} %"
            print(f"  {'':>22}  {share} of its trajectory states lie outside the box it was solved on")
    for row in metrics.get("resolutions", []):
        shown = "diverged" if row["diverged"] else f"{row['avg_reward']:.6g}"
        print(f"  resolution {'x'.join(map(str, row['grid'])):>7}: {shown}")
    print(f"total {metrics['total_seconds']:.1f} s")
    return 0


def run_sweep(args: argparse.Namespace) -> int:
    """--sweep: every combination as its own run; prints the summary table. 0 when every run finished."""
    from torchgc.experiment.config import ConfigError
    from torchgc.experiment.sweep import SweepError, sweep
    from torchgc.experiment.tasks import ray_available

    if not ray_available():
        print('Ray is not installed (pip install -e ".[ray]"): the runs go one after another in this process')
    try:
        summary = sweep(
            args.config or DEFAULT_CONFIG, args.overrides, args.sweep, args.run_dir, address=args.ray_address
        )
    except (ConfigError, SweepError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows, sweep_dir = summary["rows"], Path(summary["sweep_dir"])
    print((sweep_dir / "sweep.md").read_text())
    print(f"sweep directory: {sweep_dir} (sweep.md, sweep.json; tensorboard --logdir {sweep_dir})")
    return 0 if all(r["status"] == "ok" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
