"""``gtsam-rotfit plot``: re-plot and re-tabulate a saved experiment (the
options are :mod:`.plot_parser`'s). :func:`print_report` and :func:`draw`
are also the ``experiment`` command's."""

from __future__ import annotations

import math
from pathlib import Path

from ._errors import FAILED, CommandError, expected_failures

__all__ = ["run", "print_report", "draw", "matplotlib_available", "MISSING_MATPLOTLIB"]

MISSING_MATPLOTLIB = "matplotlib is not installed: install the plot extra, pip install 'gtsam_rotfit[plot]'"


def matplotlib_available() -> bool:
    from importlib.util import find_spec

    return find_spec("matplotlib") is not None


def print_report(results) -> None:
    """Print the experiment's tables (RMS against KCR, ellipsoids, chi-square, timing)."""
    print(results.markdown_table())
    print()
    if all(math.isfinite(v) for v in results.ellipsoid_predicted):  # scenes with viewing axes (stereo)
        print(results.ellipsoid_table())
        print()
    if "fns" in results.methods:
        k = results.method_index("fns")
        print(
            f"mean 2J (FNS) over trials vs 3N - 3 = {results.dof}: "
            + ", ".join(f"{c:.1f}" for c in results.mean_chi2[:, k])
            + f"  (standard error {math.sqrt(2 * results.dof / results.config['trials']):.1f})"
        )
    if results.timing:
        print(results.timing_summary())


def draw(results, folder: Path, fmt: str, ellipsoid_scale) -> dict:
    """Draw figure 4 (and figure 2 for the stereo scenes) into ``folder``; returns the paths."""
    from ..experiment import plotting

    folder.mkdir(parents=True, exist_ok=True)
    paths = {"rms_plot": folder / f"rms.{fmt}"}
    plotting.plot_rms(results, paths["rms_plot"])
    if results.scene.get("kind") == "stereo":
        paths["scene_plot"] = folder / f"scene.{fmt}"
        plotting.plot_scene(results, paths["scene_plot"], ellipsoid_scale=ellipsoid_scale)
    return paths


def run(args) -> int:
    """Run ``gtsam-rotfit plot``; returns the exit status (raises CommandError on failure)."""
    from ..experiment import ExperimentResults

    with expected_failures():
        results = ExperimentResults.load(args.results)
    if not matplotlib_available():
        raise CommandError(MISSING_MATPLOTLIB, status=FAILED)
    src = Path(args.results)
    folder = Path(args.output) if args.output else (src if src.is_dir() else src.parent)
    print_report(results)
    paths = draw(results, folder, args.format, args.ellipsoid_scale)
    print()
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0
