"""The package's structure: the public names, and the import graph
read from the source with ``ast`` (every import, also those inside functions).

Rules: no import cycle between modules; dependencies run one way, down the
layer order below; no module imports the package root or a private
(``_name``) module or name of another subpackage; no package file over 500
lines."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

import gtsam_rotfit as gr

PACKAGE = Path(gr.__file__).parent
ROOT = "gtsam_rotfit"
# Layer order, bottom up: a subpackage may import only from those before it
# (and itself). The package root sits above all of them.
LAYERS = ("core", "estimators", "stereo", "factors", "odometry", "experiment", "testing", "io", "parallel", "cli")
MAX_LINES = 500


# ------------------------------------------------------------ public names
PUBLIC = {
    "gtsam_rotfit": [
        "svd_rotation", "renormalization", "fns", "pose_ml", "kcr_bound", "KCRBound", "RotationEstimate", "RotfitError",
        "DegenerateGeometryError", "ConvergenceWarning", "stereo", "PointPairFactor", "PointSetFactor",
        "PosePointPairFactor", "PosePointSetFactor", "PointPairBetweenFactor", "PointSetBetweenFactor",
        "PointTrackFactor", "stereo_between_factor", "fit_rotation", "fit_pose", "PoseEstimate", "GncTlsParams", "RansacParams", "RobustDiagnostics",
        "umeyama_similarity", "similarity_ml", "similarity_kcr_bound", "SimilarityBound", "SimilarityEstimate",
        "SimilarityPointSetFactor", "SimilarityPointPairFactor", "SimilarityPointSetBetweenFactor",
        "SimilarityPointPairBetweenFactor", "fit_similarity",
        "fit_many",
    ],
    "gtsam_rotfit.stereo": [
        "Camera", "StereoRig", "StereoPoints", "Correction", "TriangulationError", "correct_matches",
        "triangulate", "paper_scene", "PaperScene",
        "triangulate_rectified", "triangulation_bias", "covariances_at", "link_covariances", "LinkCovariances",
        "CalibrationError", "read_calibration", "read_kitti_calib", "read_opencv_calib",
        "NoiseLevel", "estimate_noise_level", "estimate_noise_level_rectified", "QUANTIZATION_VARIANCE",
    ],
    "gtsam_rotfit.experiment": [
        "ExperimentConfig", "ExperimentResults", "StereoSource", "Truth", "Draw", "run_experiment", "METHODS", "PEERS",
        "METHOD_LABELS", "default_sigmas",
    ],
    "gtsam_rotfit.io": ["PointPairs", "FileFormatError", "read_pairs", "read_csv", "read_npz", "write_csv",
                        "CSV_COLUMNS"],
    "gtsam_rotfit.cli": ["main"],
    "gtsam_rotfit.parallel": ["fit_many", "write_table", "TABLE_COLUMNS"],
    "gtsam_rotfit.testing": ["Efficiency", "efficiency", "assert_efficient", "SCENES", "get_scene"],
    "gtsam_rotfit.factors": [
        "PointPairFactor", "PointSetFactor", "PosePointPairFactor", "PosePointSetFactor", "PointPairBetweenFactor",
        "PointSetBetweenFactor", "PointTrackFactor", "stereo_between_factor", "fit_rotation", "fit_pose", "GncTlsParams", "RansacParams",
        "SimilarityPointSetFactor", "SimilarityPointPairFactor", "SimilarityPointSetBetweenFactor",
        "SimilarityPointPairBetweenFactor", "fit_similarity",
    ],
}


@pytest.mark.parametrize("module", sorted(PUBLIC))
def test_public_names_are_pinned(module):
    """``__all__`` is exactly the pinned list, and every name resolves."""
    m = importlib.import_module(module)
    assert sorted(m.__all__) == sorted(PUBLIC[module])
    assert len(set(m.__all__)) == len(m.__all__)
    for name in m.__all__:
        assert getattr(m, name) is not None


def test_public_objects_are_the_subpackages_objects():
    from gtsam_rotfit.core import results
    from gtsam_rotfit.estimators import fns, svd
    from gtsam_rotfit.factors import fit, rotation
    from gtsam_rotfit.stereo import triangulation

    assert gr.fns is fns.fns and gr.svd_rotation is svd.svd_rotation
    assert gr.RotationEstimate is results.RotationEstimate and gr.PoseEstimate is results.PoseEstimate
    assert gr.PointSetFactor is rotation.PointSetFactor and gr.fit_pose is fit.fit_pose
    assert gr.stereo.triangulate is triangulation.triangulate


def test_version_is_the_installed_metadata():
    from importlib import metadata

    assert gr.__version__ == metadata.version("gtsam_rotfit")


def test_import_is_light():
    """``import gtsam_rotfit`` (numpy estimators, stereo) loads neither gtsam,
    scipy, OpenCV nor matplotlib; the GTSAM names load on first use."""
    code = (
        "import sys\n"
        "import gtsam_rotfit as gr\n"
        "heavy = lambda: sorted(m for m in ('gtsam', 'matplotlib', 'scipy', 'cv2') if m in sys.modules)\n"
        "print(heavy())\n"
        "gr.PointSetFactor\n"
        "print('gtsam' in heavy())\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split("\n")[:2] == ["[]", "True"]


# ------------------------------------------------------------ import graph
def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_module(name: str) -> bool:
    """A module of the package: a .py file, a package, or a compiled
    extension (its C source, built by setup.py)."""
    rel = name.split(".")[1:]
    base = PACKAGE.joinpath(*rel)
    return any(base.with_suffix(ext).is_file() for ext in (".py", ".c")) or (base / "__init__.py").is_file()


def _imports(path: Path):
    """(imported module, imported name or None, line) for every import of the package in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    me = _module_name(path)
    pkg = me if path.name == "__init__.py" else me.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == ROOT or a.name.startswith(ROOT + "."):
                    yield a.name, None, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not (mod == ROOT or mod.startswith(ROOT + ".")):
                continue
            for a in node.names:
                sub = f"{mod}.{a.name}"
                if _is_module(sub):  # `from . import linalg`: an import of the module
                    yield sub, None, node.lineno
                else:
                    yield mod, a.name, node.lineno


def _graph():
    files = sorted(PACKAGE.rglob("*.py"))
    assert len(files) > 20
    return {_module_name(f): list(_imports(f)) for f in files}


def _subpackage(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""  # "" = the package root


def _rank(sub: str) -> int:
    if sub in LAYERS:
        return LAYERS.index(sub)
    assert sub.startswith("_"), f"module {sub!r} of the package root is not in the layer order"
    return len(LAYERS)  # private root-level modules sit with the root


def test_layer_order_names_every_subpackage():
    subs = {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").is_file()}
    subs |= {p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__" and not p.stem.startswith("_")}
    assert subs == set(LAYERS)


def test_no_import_cycles():
    g = _graph()
    graph = {m: {t for t, _, _ in imps if t in g} for m, imps in g.items()}
    # Tarjan's strongly connected components
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w == v:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    assert cycles == []


def test_dependencies_run_downwards_and_never_to_the_root():
    bad = []
    for mod, imps in _graph().items():
        src = _subpackage(mod)
        for target, name, line in imps:
            dst = _subpackage(target)
            if target == ROOT and mod != ROOT:
                bad.append(f"{mod}:{line} imports the package root ({name})")
            elif src and dst and _rank(dst) > _rank(src):
                bad.append(f"{mod}:{line} imports {target} (upwards: {dst} is above {src})")
    assert bad == []


def test_no_private_names_across_subpackages():
    bad = []
    for mod, imps in _graph().items():
        src = _subpackage(mod)
        for target, name, line in imps:
            if _subpackage(target) == src or mod == ROOT:
                continue  # inside one subpackage, and the root's own re-exports
            private_module = any(p.startswith("_") and p != "__init__" for p in target.split(".")[2:])
            private_name = name is not None and name.startswith("_")
            if private_module or private_name:
                bad.append(f"{mod}:{line} imports {target}{'.' + name if name else ''}")
    assert bad == []


def test_no_package_file_over_500_lines():
    long = {str(f.relative_to(PACKAGE)): n for f in PACKAGE.rglob("*.py")
            if (n := len(f.read_text(encoding="utf-8").splitlines())) > MAX_LINES}
    assert long == {}


def test_graph_reader_sees_the_known_arrows():
    """The checks above are only as good as the reader: it must see relative,
    nested and function-level imports."""
    g = {m: {(t, n) for t, n, _ in imps} for m, imps in _graph().items()}
    assert ("gtsam_rotfit.core.linalg", None) in g["gtsam_rotfit.estimators.cost"]  # from ..core import linalg
    assert ("gtsam_rotfit.estimators.fns", "fns_from_data") in g["gtsam_rotfit.factors.fit"]  # inside a function
    assert ("gtsam_rotfit.estimators.renormalization", "RENORMALIZATION") in g["gtsam_rotfit.estimators.fns"]
    assert any(t == "gtsam_rotfit.factors._guard" for t, _ in g["gtsam_rotfit.factors.pose"])
