"""Pickling of the package's factors and of the GTSAM graphs that hold them.

GTSAM pickles its own factors and graphs through boost serialization (the
wrapper's ``__getstate__`` is ``(serialize(),)``, a boost text archive). A
Python factor (a ``gtsam.CustomFactor`` whose error function is a Python
callable) is not a class boost knows: a graph holding one fails with
"unregistered class - derived class not registered or exported". This module
makes plain ``pickle.dumps(graph)`` work for graphs mixing stock factors and
this package's factors:

* every factor of the package (:class:`~._guard.GuardedFactor`) reduces to
  its recipe: the class, the keys, the Jacobian widths, the value fetchers
  (module functions), the residual model (plain numpy data), the noise model
  (pickled by GTSAM) and the instance's attributes; unpickling builds the
  same factor again, so a round trip gives the same error and linearization
  bit for bit;
* a ``copyreg`` reducer for ``gtsam.NonlinearFactorGraph`` (registered when
  :mod:`gtsam_rotfit.factors` is imported) splits the graph: its stock
  factors go to one sub-graph pickled by GTSAM's own serialization, the
  package's factors to their recipes, and null slots stay null; unpickling
  reassembles them in the same order (factor indices preserved).

A graph holds its factors in C++ (shared pointers), and once the Python
object of a factor is garbage, ``graph.at(i)`` hands back a bare
``gtsam.CustomFactor`` without the Python attributes. So the recipe is also
kept in a registry keyed by the factor's noise model: each factor has its own
noise-model object, whose Python wrapper the registry keeps alive, so that
``graph.at(i).noiseModel()`` returns that same wrapper and finds the recipe.
The entry dies with the factor: the registry holds only a weak reference to
the factor's error function, which only the C++ factor (and its clones)
keeps alive.

Other ``gtsam.CustomFactor`` objects in a graph are pickled by their own
``__reduce__`` while their Python object lives; a bare CustomFactor raises
``pickle.PicklingError``.
"""

from __future__ import annotations

import copyreg
import pickle
import threading
import weakref

import gtsam

__all__ = ["register", "recipe_of", "rebuild_factor", "rebuild_graph"]

# id(noise-model wrapper) -> (weakref to the error function, noise-model wrapper, recipe)
_LIVE: dict[int, tuple] = {}
_LOCK = threading.Lock()


def register(factor, error_func, recipe: tuple) -> None:
    """Record ``factor``'s recipe ``(keys, dims, fetchers, model, noise_model,
    owner)`` until its C++ object dies (while ``error_func``, held only by
    it, lives). The noise model must be this factor's own object."""
    noise = recipe[4]
    k = id(noise)

    def forget(_ref, k=k):
        with _LOCK:
            entry = _LIVE.get(k)
            if entry is not None and entry[0] is _ref:
                del _LIVE[k]

    with _LOCK:
        _LIVE[k] = (weakref.ref(error_func, forget), noise, (type(factor), recipe, factor.__dict__))


def rebuild_factor(cls, recipe, state):
    """The factor of class ``cls`` from its recipe and attributes (the
    unpickling side of :func:`recipe_of`)."""
    new = cls.__new__(cls)
    cls._guarded_init(new, *recipe)  # GuardedFactor.__init__, whatever the subclass's own __init__ takes
    new.__dict__.update(state)
    return new


def recipe_of(factor):
    """(cls, recipe, state) of a factor of this package, whether ``factor``
    is its Python object or the bare ``gtsam.CustomFactor`` a graph returns
    once that object is gone; None for any other factor."""
    entry = _LIVE.get(id(factor.noiseModel()))
    if entry is None or entry[0]() is None:
        return None
    cls, recipe, state = entry[2]
    return cls, recipe, dict(state)


# tags of the graph's slots
_NULL, _STOCK, _OURS, _PICKLED = 0, 1, 2, 3


def _reduce_graph(graph: gtsam.NonlinearFactorGraph):
    stock = gtsam.NonlinearFactorGraph()
    layout = []
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:
            layout.append((_NULL, None))
        elif isinstance(f, gtsam.CustomFactor):
            recipe = recipe_of(f)
            if recipe is not None:
                layout.append((_OURS, recipe))
            elif type(f) is not gtsam.CustomFactor:
                layout.append((_PICKLED, f))  # a live Python subclass: its own pickling
            else:
                raise pickle.PicklingError(
                    f"Expected every CustomFactor of the graph to be a gtsam_rotfit factor or a Python subclass "
                    f"with __reduce__, got a bare gtsam.CustomFactor at index {i} (its Python callable cannot be "
                    "pickled)"
                )
        else:
            stock.push_back(f)
            layout.append((_STOCK, None))
    return rebuild_graph, (stock.serialize(), layout)


def rebuild_graph(stock_archive: str, layout) -> gtsam.NonlinearFactorGraph:
    """The graph of :func:`_reduce_graph`'s parts, in the original order."""
    stock = gtsam.NonlinearFactorGraph()
    stock.deserialize(stock_archive)
    graph = gtsam.NonlinearFactorGraph()
    j = 0
    for tag, item in layout:
        if tag == _STOCK:
            graph.push_back(stock.at(j))
            j += 1
        elif tag == _OURS:
            graph.push_back(rebuild_factor(*item))
        elif tag == _PICKLED:
            graph.push_back(item)
        else:
            graph.push_back(None)
    return graph


# --- values: gtsam 4.3 serializes neither Similarity3 nor a Values holding one


def _reduce_similarity3(S: gtsam.Similarity3):
    return rebuild_similarity3, (S.rotation().matrix(), S.translation(), S.scale())


def rebuild_similarity3(R, t, s) -> gtsam.Similarity3:
    return gtsam.Similarity3(gtsam.Rot3(R), t, s)


def _reduce_values(values: gtsam.Values):
    try:
        return rebuild_values, (values.serialize(), [])
    except RuntimeError:  # some value type boost does not know: take the Similarity3 out
        pass
    stock, sims = gtsam.Values(values), []
    for k in values.keys():
        try:
            S = values.atSimilarity3(k)
        except RuntimeError:  # not a Similarity3
            continue
        sims.append((k, S))
        stock.erase(k)
    return rebuild_values, (stock.serialize(), sims)


def rebuild_values(archive: str, sims) -> gtsam.Values:
    values = gtsam.Values()
    values.deserialize(archive)
    for k, S in sims:
        values.insert(k, S)
    return values


copyreg.pickle(gtsam.NonlinearFactorGraph, _reduce_graph)
copyreg.pickle(gtsam.Values, _reduce_values)
copyreg.pickle(gtsam.Similarity3, _reduce_similarity3)
