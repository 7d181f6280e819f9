"""``gtsam-rotfit experiment``: the paper's Monte Carlo experiment (the
options are :mod:`.experiment_parser`'s; the work is
:func:`gtsam_rotfit.experiment.run_experiment`)."""

from __future__ import annotations

import sys
from pathlib import Path

from ._errors import BAD_INPUT, CommandError, expected_failures
from .plot import MISSING_MATPLOTLIB, draw, matplotlib_available, print_report

__all__ = ["run"]


def _scene_options(args) -> dict:
    """The grid options given, by the name of the scene's parameter."""
    scene = {}
    for key, name in (("grid_points", "grid_points"), ("grid_size", "grid_size"), ("distance", "distance"),
                      ("convergence", "convergence_deg")):
        v = getattr(args, key)
        if v is not None:
            scene[name] = v
    if scene and args.scene not in ("paper", "wide-baseline"):
        raise CommandError(f"the grid options apply to the stereo scenes (paper, wide-baseline), got --scene {args.scene}")
    return scene


def _available(methods) -> list:
    """The methods whose optional packages are installed; a peer that is
    missing is skipped with a note, the rest runs."""
    from ..experiment.peers import resolve

    kept = []
    for m in methods:
        try:
            resolve(m)
            kept.append(m)
        except ImportError as exc:
            print(f"note: {m} skipped: {exc}", file=sys.stderr)
    return kept


def run(args) -> int:
    """Run ``gtsam-rotfit experiment``; returns the exit status (raises CommandError on failure)."""
    import os

    from ..experiment import METHODS, ExperimentConfig, default_sigmas, run_experiment
    from ..experiment.peers import resolve
    from .progress import ProgressBar

    methods = tuple(args.methods) if args.methods else METHODS
    scene = _scene_options(args)
    # As with `python -m`: estimators in the current folder are importable (the workers inherit sys.path).
    if os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    kept = _available(methods)
    kw = {}
    if args.axis is not None:
        kw["axis"] = tuple(args.axis)
    with expected_failures(import_error=BAD_INPUT):
        config = ExperimentConfig(
            sigmas=tuple(args.sigmas) if args.sigmas else default_sigmas(), trials=args.trials, seed=args.seed,
            methods=tuple(kept), estimators=tuple(args.estimator or ()), scene_name=args.scene,
            angle_deg=args.angle, scene=scene, **kw,
        )
        for e in config.estimators:
            resolve(e)  # import errors now, as usage errors
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise CommandError(f"expected an output folder, got the file {out}")
    show = sys.stderr.isatty() if args.progress is None else args.progress
    progress = ProgressBar("experiment") if show else None
    plot = not args.no_plot
    if plot and not matplotlib_available():
        print(f"note: figures skipped, {MISSING_MATPLOTLIB}", file=sys.stderr)
        plot = False
    names = list(config.methods) + [e.partition("=")[0] for e in config.estimators]
    print(
        f"experiment: scene {config.scene_name}, {len(config.sigmas)} noise levels x {config.trials} trials, "
        f"methods {', '.join(names)}, seed {config.seed}, "
        + (f"Dask scheduler {args.scheduler}" if args.scheduler else f"{args.jobs} job(s)"),
        file=sys.stderr,
    )
    from .executors import executor_for

    with expected_failures(import_error=BAD_INPUT), executor_for(args.scheduler) as ex:
        results = run_experiment(config, jobs=args.jobs, progress=progress, executor=ex)
    paths = results.save(out)
    print_report(results)
    if plot:
        paths.update(draw(results, out, "png", None))
    print()
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0
