"""``gtsam-rotfit fit`` against broken files, by property-based mutation.

test_cli.py checks one example of each broken-file kind (truncated, wrong
column count, NaN, text in a cell, empty) and its message. Here hypothesis
mutates a valid CSV or NPZ file at random -- truncation at any byte, deleted
and inserted characters (separators, quotes, NUL, BOM, Unicode line
separators, letters), cells replaced by nasty tokens (nan, inf, 1e400,
hex, empty, quoted), lines dropped or duplicated, binary garbage -- and
checks the contract of the command on every result:

- the exit status is 0 (the file still holds a valid problem and the
  estimate converged), 1 (well formed but the estimation failed or did not
  converge) or 2 (bad input, also degenerate geometry), never a traceback
  or another status;
- on failure stderr is exactly one line, "gtsam-rotfit fit: error:
  FILE...: message", and stdout is empty, except for a non-converged
  estimate (status 1), whose report is printed with "converged: NO";
- on success the report is printed and names the number of pairs;
- no Python warning line reaches stderr.
"""

from __future__ import annotations

import contextlib
import io
import warnings
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from helpers import make_problem

from gtsam_rotfit.cli import main
from gtsam_rotfit.io import write_csv

TOKENS = ["", " ", "nan", "NaN", "-nan", "inf", "-Infinity", "1e400", "-1e400", "1e-400", "abc", "0x10", "1_0",
          "\u0661", '"3"', "3,4", "+.5", ".", "-", "e5", "1e5.5", "0", "-0", "1e308", "\x00", "\ufeff1"]
INSERTS = [",", "\n", "\r", "\r\n", "#", "-", "+", ".", "e", " ", "\t", '"', "\x00", "\ufeff", "\u2028", "\x0c",
           "x", "9", ";"]


@pytest.fixture(scope="module")
def base_csv(tmp_path_factory):
    p = make_problem(np.random.default_rng(42), n=8)
    path = tmp_path_factory.mktemp("base") / "base.csv"
    write_csv(path, p["r"], p["rp"], p["V"], p["Vp"])
    return path.read_bytes()


@pytest.fixture(scope="module")
def base_npz(tmp_path_factory):
    p = make_problem(np.random.default_rng(43), n=8)
    path = tmp_path_factory.mktemp("base") / "base.npz"
    np.savez(path, r=p["r"], r_prime=p["rp"], cov=p["V"], cov_prime=p["Vp"])
    return path.read_bytes()


@st.composite
def csv_mutations(draw):
    """A list of (kind, parameters) edits, applied in order to the text."""
    edit = st.one_of(
        st.tuples(st.just("truncate"), st.floats(0, 1)),
        st.tuples(st.just("delete"), st.floats(0, 1), st.integers(1, 5)),
        st.tuples(st.just("insert"), st.floats(0, 1), st.sampled_from(INSERTS)),
        st.tuples(st.just("cell"), st.integers(0, 9), st.integers(0, 17), st.sampled_from(TOKENS)),
        st.tuples(st.just("drop_line"), st.integers(0, 9)),
        st.tuples(st.just("dup_line"), st.integers(0, 9)),
        st.tuples(st.just("swap_header"), st.integers(0, 17), st.integers(0, 17)),
        st.tuples(st.just("garbage"), st.floats(0, 1), st.binary(min_size=1, max_size=8)),
    )
    return draw(st.lists(edit, min_size=1, max_size=3))


def apply_csv(data: bytes, edits) -> bytes:
    for e in edits:
        kind = e[0]
        if kind in ("truncate", "delete", "insert", "garbage"):
            i = int(e[1] * len(data))
            if kind == "truncate":
                data = data[:i]
            elif kind == "delete":
                data = data[:i] + data[i + e[2]:]
            elif kind == "insert":
                data = data[:i] + e[2].encode() + data[i:]
            else:
                data = data[:i] + e[2] + data[i:]
            continue
        try:
            lines = data.decode("utf-8").split("\n")
        except UnicodeDecodeError:
            continue
        if kind == "cell":
            li = e[1] % max(len(lines), 1)
            cells = lines[li].split(",")
            cells[e[2] % len(cells)] = e[3]
            lines[li] = ",".join(cells)
        elif kind == "drop_line" and lines:
            del lines[e[1] % len(lines)]
        elif kind == "dup_line" and lines:
            li = e[1] % len(lines)
            lines.insert(li, lines[li])
        elif kind == "swap_header" and lines:
            cells = lines[0].split(",")
            a, b = e[1] % len(cells), e[2] % len(cells)
            cells[a], cells[b] = cells[b], cells[a]
            lines[0] = ",".join(cells)
        data = "\n".join(lines).encode("utf-8")
    return data


def run_fit(path, *extra):
    """Run the command; Python warnings are printed to stderr as the console
    script would (pytest would otherwise capture them out of sight)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = lambda m, c, f, l, file=None, line=None: err.write(  # noqa: E731
            warnings.formatwarning(m, c, f, l, line))
        status = main(["fit", str(path), *extra])
    return status, out.getvalue(), err.getvalue()


def check_contract(path, status, out, err):
    assert status in (0, 1, 2), (status, err)
    # no Python warning reaches the user: non-convergence is said once, in
    # the report and the exit status
    assert "Warning" not in err, err
    if status == 0:
        assert "point pairs" in out, out
        assert "converged: yes" in out or '"converged": true' in out, out
        assert err == "", err
    else:
        # a non-converged estimate (status 1) is still printed
        assert out == "" or (status == 1 and ("converged: NO" in out or '"converged": false' in out)), out
        assert err.count("\n") == 1 and err.endswith("\n"), err
        assert err.startswith(f"gtsam-rotfit fit: error: {path}"), err


_SETTINGS = settings(max_examples=500, deadline=None, derandomize=True, database=None,
                     suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


@example(edits=[("truncate", 0.0)])  # empty file
@example(edits=[("insert", 0.0, "\ufeff")])  # BOM (fixed: was an 'unknown column' error)
@example(edits=[("cell", 3, 5, "1e400")])
@example(edits=[("cell", 3, 7, "nan")])
@example(edits=[("cell", 2, 0, "abc")])
@example(edits=[("garbage", 0.5, b"\xff\xfe")])
@_SETTINGS
@given(edits=csv_mutations())
def test_fit_on_mutated_csv_keeps_the_contract(edits, base_csv, tmp_path):
    path = tmp_path / "m.csv"
    path.write_bytes(apply_csv(base_csv, edits))
    check_contract(path, *run_fit(path))


@settings(max_examples=200, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(cut=st.floats(0, 1), flips=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), max_size=3))
def test_fit_on_damaged_npz_keeps_the_contract(cut, flips, base_npz, tmp_path):
    """Truncated at any byte and/or bytes overwritten (a CRC error, a broken
    header, garbage arrays)."""
    data = bytearray(base_npz[: max(1, int(round(cut * len(base_npz))))] if cut < 1 else base_npz)
    for pos, val in flips:
        data[int(pos * (len(data) - 1))] = val
    path = tmp_path / "m.npz"
    path.write_bytes(bytes(data))
    check_contract(path, *run_fit(path))


@pytest.mark.parametrize("arrays", [
    dict(r=np.zeros((8, 3), dtype=np.complex128)),  # complex numbers
    dict(r=np.array([[None] * 3] * 8, dtype=object)),  # object array (needs pickle)
    dict(r=np.ones((8, 3), dtype=bool)),  # booleans
    dict(cov=np.full((8, 3, 3), np.inf)),
    dict(r_prime=np.zeros((8, 3, 1))),
])
def test_fit_on_npz_with_wrong_array_types_keeps_the_contract(arrays, tmp_path):
    p = make_problem(np.random.default_rng(43), n=8)
    a = dict(r=p["r"], r_prime=p["rp"], cov=p["V"], cov_prime=p["Vp"]) | arrays
    path = tmp_path / "w.npz"
    np.savez(path, **a)
    check_contract(path, *run_fit(path))


def test_mutation_helper_is_effective(base_csv):
    """The mutations do change the file (so the property is not vacuous)."""
    assert apply_csv(base_csv, [("cell", 3, 5, "abc")]) != base_csv
    assert zipfile.is_zipfile(io.BytesIO(b"")) is False
