"""The repository says what the code is, not how it came to be: no issue
numbers, merge banners, machine paths or names of modules that do not exist
in the package, tests, benchmarks, examples, docs, README and CI script.
History belongs in git's commit messages.

The scanner is a function of a text (:func:`findings`), tested on planted
examples first, then applied to every file of the tree.
"""

from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

import pytest

import gtsam_rotfit as gr

REPO = Path(gr.__file__).parent.parent
SCANNED = ("gtsam_rotfit", "tests", "benchmarks", "examples", "docs", ".ci")
SCANNED_FILES = ("README.md", "pyproject.toml", "setup.py")
SELF = Path(__file__).resolve()
SUFFIXES = {".py", ".md", ".c", ".toml", ".txt", ".cfg", ""}

#: module paths of earlier layouts of the package (never released): a name
#: that no longer is a module, unless it is still defined somewhere (a
#: function ``_newton``, say), must not be mentioned
RETIRED_MODULES = (
    "_cost", "_factor_base", "_fns", "_kcr", "_linalg", "_newton", "_peers", "_quaternion_form",
    "_renormalization", "_rotation", "_scenes", "_stereo_kernels", "_svd", "_validation", "_whitening",
    "_moved", "pose_estimate", "pose_factors", "stereo_noise_level",
)

_ISSUE = re.compile(
    r"\bissues?\s*#?\s*\d+[a-z]?\b"  # "issue 12", "Issue #12", "issues 9b"
    r"|\[issue[^\]]*\]"  # "[issue 11]"
    r"|(?<![\w&#/])#\d{1,4}\b(?![\w-])",  # "#12" (not "#1f77b4", "&#12", "x#1")
    re.IGNORECASE,
)
_BANNER = re.compile(
    r"^\s*(#|//|/\*)\s*-{3}\s+\S.*?\s-{3}\s*(\*/)?\s*$"  # "# --- similarity ---", "# --- end similarity ---"
    r"|^(<{7}|>{7}|={7})( |$)",  # conflict markers
    re.MULTILINE,
)
# ("/" "work/" in two pieces, so that this file names no machine path itself)
_MACHINE_PATH = re.compile(r"(?<![\w.])(" "/" r"work/|/home/[a-z_][\w-]*|/root/|/Users/[A-Za-z]|[A-Z]:\\Users\\)")
_DOTTED = re.compile(r"\bgtsam_rotfit(?:\.[A-Za-z_]\w*)+")


def _defined_names() -> set[str]:
    """Every function, class, assigned name and import alias defined in the
    package and the tests (``from gtsam_rotfit.estimators import fns as _fns``
    makes ``_fns`` a name of that test)."""
    names = set()
    for top in ("gtsam_rotfit", "tests"):
        for path in (REPO / top).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    names.add(node.name)
                elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
                    names.add(node.id)
                elif isinstance(node, ast.alias) and node.asname:
                    names.add(node.asname)
    return names


def _modules() -> set[str]:
    return {p.stem for p in (REPO / "gtsam_rotfit").rglob("*.py")} | {
        p.name for p in (REPO / "gtsam_rotfit").rglob("*") if p.is_dir()
    }


def _resolves(dotted: str) -> bool:
    """Whether ``gtsam_rotfit.a.b...`` is a module, an optional compiled
    module (its C source, built or not), or an attribute chain."""
    parts = dotted.split(".")
    if (REPO.joinpath(*parts).with_suffix(".c")).is_file():
        return True
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ImportError:
            continue
        for name in parts[k:]:
            if not hasattr(obj, name):
                return False
            obj = getattr(obj, name)
        return True
    return False


def findings(text: str, *, stale_names=(), resolve=_resolves) -> list[str]:
    """What ``text`` says about history rather than the code: one line per
    finding, ``"line N: kind: match"``."""
    out = []
    stale = re.compile(r"(?<![\w.])(" + "|".join(map(re.escape, stale_names)) + r")\b") if stale_names else None
    for n, line in enumerate(text.splitlines(), 1):
        for kind, pattern in (("issue number", _ISSUE), ("machine path", _MACHINE_PATH)):
            out += [f"line {n}: {kind}: {m.group(0)}" for m in pattern.finditer(line)]
        if _BANNER.search(line):
            out.append(f"line {n}: merge banner: {line.strip()}")
        if stale is not None:
            out += [f"line {n}: module that does not exist: {m.group(1)}" for m in stale.finditer(line)]
        for m in _DOTTED.finditer(line):
            if not resolve(m.group(0).rstrip(".")):
                out.append(f"line {n}: name that does not exist: {m.group(0)}")
    return out


def _files():
    for top in SCANNED:
        for path in sorted((REPO / top).rglob("*")):
            # this file writes the patterns down (and its planted examples)
            if path.is_file() and path.suffix in SUFFIXES and "__pycache__" not in path.parts and path != SELF:
                yield path
    for name in SCANNED_FILES:
        if (REPO / name).exists():
            yield REPO / name


# ------------------------------------------------------------ the scanner
@pytest.mark.parametrize(
    "planted",
    [
        "# fixed in " + "issue 12",
        "x = 1  # (" + "issue 13)",
        "see " + "Issue #7 for the story",
        "the first sweep of " + "issue 9b",
        '[' + "issue 11] the engine.",
        "closes #" + "12",
        "# --- similarity (" + "issue 13) ---",
        "    # --- " + "end similarity ---",
        "python bench.py /wo" + "rk/data/KITTI_sequence_1",
        "cached in /ho" + "me/alice/.cache",
        "open('/ro" + "ot/x.npz')",
    ],
)
def test_the_scanner_finds_a_planted_example(planted):
    assert findings(planted), planted


def test_the_scanner_finds_a_stale_module_name():
    stale = ("_validation", "_linalg")
    assert findings("# same rule as _validation and _cost", stale_names=stale)
    assert findings("see _linalg.relative_min_eigenvalue", stale_names=stale)
    assert not findings("validate_pairs in core.validation", stale_names=stale)
    assert findings("gtsam_rotfit.fit_pose and gtsam_rotfit.nowhere.thing", resolve=lambda d: d.endswith("fit_pose"))


@pytest.mark.parametrize(
    "clean",
    [
        "# ------------------------------------------------------------ plot",
        "colors = ['#1f77b4', '#ff7f0e']",
        "x = y  # 2 rows",
        "the misprint (issue of the paper's eq. 6) is corrected",
        "r' = R r  # eq. (31)",
        "/workspace and ~/data are not machine paths; neither is a relative work/data",
        "OPENBLAS_CORETYPE=Haswell (AVX2)",
    ],
)
def test_the_scanner_passes_ordinary_text(clean):
    assert findings(clean) == []


# --------------------------------------------------------------- the tree
def test_no_history_in_the_repository():
    """No file of the tree carries an issue number, a merge banner, a machine
    path or the name of a module that does not exist."""
    defined = _defined_names() | _modules()
    stale = tuple(n for n in RETIRED_MODULES if n not in defined)
    cache = {}

    def resolve(dotted):
        if dotted not in cache:
            cache[dotted] = _resolves(dotted)
        return cache[dotted]

    bad = []
    files = list(_files())
    assert len(files) > 100, files  # the scan reaches the tree
    for path in files:
        text = path.read_text(encoding="utf-8", errors="replace")
        bad += [f"{path.relative_to(REPO)}: {f}" for f in findings(text, stale_names=stale, resolve=resolve)]
    assert not bad, "\n".join(bad)


def test_no_deprecated_aliases_of_an_unreleased_layout():
    """The package has no module aliases for the flat layout (never
    released: version 0.1.0, no tag)."""
    assert not (REPO / "gtsam_rotfit" / "_moved.py").exists()
    with pytest.raises(ImportError):
        importlib.import_module("gtsam_rotfit.fit")


_REPO_PATH = re.compile(r"\b(?:tests|gtsam_rotfit|benchmarks|examples|docs)/[\w/]+\.(?:py|md|c)\b")
_PACKAGE_PATH = re.compile(r"(?<![\w/])(?:cli|core|estimators|factors|odometry|stereo|experiment|testing)/\w+\.(?:py|c)\b")


def missing_files(text: str, exists) -> list[str]:
    """The repository files ``text`` names (``tests/test_x.py``, or
    ``factors/lm.py`` inside the package) for which ``exists(path)`` is false."""
    named = set(_REPO_PATH.findall(text)) | {"gtsam_rotfit/" + p for p in _PACKAGE_PATH.findall(text)}
    return sorted(p for p in named if not exists(p))


def test_the_file_check_finds_a_planted_name():
    exists = {"gtsam_rotfit/factors/lm.py", "tests/test_cli.py"}.__contains__
    assert missing_files("see factors/lm.py and tests/test_cli.py", exists) == []
    assert missing_files("its options live in cli/runner.py (tests/test_old.py)", exists) == [
        "gtsam_rotfit/cli/runner.py", "tests/test_old.py"]


def test_named_files_exist():
    """Comments, docstrings and docs name only files that exist."""
    bad = []
    for path in _files():
        text = path.read_text(encoding="utf-8", errors="replace")
        bad += [f"{path.relative_to(REPO)}: {p}" for p in missing_files(text, lambda p: (REPO / p).exists())]
    assert not bad, "\n".join(bad)
