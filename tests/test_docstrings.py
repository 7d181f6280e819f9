"""The public fits and result types document every parameter and field
(numpydoc): a name, a type (with the shape for arrays) and a description of
its own, not "As fit_rotation"."""

from __future__ import annotations

import dataclasses
import inspect
import re

import pytest

import gtsam_rotfit as gr


def sections(doc: str) -> dict:
    """numpydoc sections of ``doc``: {title: [lines]} (dedented)."""
    lines = inspect.cleandoc(doc).splitlines()
    out, title = {}, None
    for i, line in enumerate(lines):
        if i + 1 < len(lines) and re.fullmatch(r"-{3,}", lines[i + 1].strip()) and line.strip():
            title = line.strip()
            out[title] = []
        elif title is not None and not re.fullmatch(r"-{3,}", line.strip()):
            out[title].append(line)
    return out


def entries(lines) -> dict:
    """{name: (type, description)} of a Parameters/Attributes section;
    ``a, b : type`` documents both names."""
    out, current = {}, None
    for line in lines:
        if line and not line.startswith(" "):
            names, _, kind = line.partition(" : ")
            current = [n.strip() for n in names.split(",")]
            for n in current:
                out[n] = (kind.strip(), [])
        elif current and line.strip():
            for n in current:
                out[n][1].append(line.strip())
    return {n: (k, " ".join(d)) for n, (k, d) in out.items()}


def missing(doc: str, names, section: str) -> list:
    got = entries(sections(doc).get(section, []))
    bad = []
    for n in names:
        kind, text = got.get(n, ("", ""))
        if not kind or not text:
            bad.append(f"{n}: {'no entry' if n not in got else 'no type' if not kind else 'no description'}")
        elif re.match(r"(As|Same as) :?func", text):
            bad.append(f"{n}: described only by reference: {text[:40]!r}")
        elif "array" in kind and not re.search(r"shape|\((\d+|N)(, ?(\d+|N))*,?\)", kind):
            bad.append(f"{n}: an array without its shape: {kind!r}")
    return bad


def test_the_checker_finds_an_incomplete_docstring():
    doc = '''Fit.

    Parameters
    ----------
    r : array-like, shape (N, 3)
        Points.
    robust, params
        As :func:`fit_rotation`.
    initial : gtsam.Pose3 or 4x4 array, optional
    '''
    assert missing(doc, ["r"], "Parameters") == []
    bad = missing(doc, ["r", "robust", "params", "initial", "cov"], "Parameters")
    assert [b.split(":")[0] for b in bad] == ["robust", "params", "initial", "cov"], bad


@pytest.mark.parametrize("name", ["fit_rotation", "fit_pose", "fit_similarity", "fns", "pose_ml", "similarity_ml"])
def test_fits_document_every_parameter(name):
    f = getattr(gr, name)
    params = [p for p in inspect.signature(f).parameters]
    assert missing(f.__doc__, params, "Parameters") == []
    s = sections(f.__doc__)
    assert "Returns" in s and "Raises" in s, list(s)
    returned = " ".join(s["Returns"])
    assert "As :func" not in returned


@pytest.mark.parametrize("cls", [gr.RotationEstimate, gr.PoseEstimate, gr.SimilarityEstimate, gr.KCRBound,
                                 gr.SimilarityBound])
def test_results_document_every_field(cls):
    fields = [f.name for f in dataclasses.fields(cls)]
    assert missing(cls.__doc__, fields, "Attributes") == []


@pytest.mark.parametrize("name, cls", [("fit_pose", "PoseEstimate"), ("fit_rotation", "RotationEstimate"),
                                       ("fit_similarity", "SimilarityEstimate")])
def test_fits_name_the_fields_they_return(name, cls):
    """help(gr.fit_pose) alone says what the result holds."""
    returned = " ".join(sections(getattr(gr, name).__doc__)["Returns"])
    for field in dataclasses.fields(getattr(gr, cls)):
        assert f"``{field.name}``" in returned, (field.name, returned)
