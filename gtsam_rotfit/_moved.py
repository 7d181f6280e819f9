"""The public module paths of the flat layout (before issue 10), kept as thin
deprecated aliases of their new homes.

``gtsam_rotfit.fit``, ``gtsam_rotfit.robust``, ... still import, but each is a
placeholder in ``sys.modules`` that loads its new module on first attribute
access and says where it moved (a :class:`DeprecationWarning`). Nothing is
imported before that, so ``import gtsam_rotfit`` stays light. The package
itself never imports these paths.
"""

from __future__ import annotations

import importlib
import sys
import types
import warnings

#: old module path -> new module path
MOVED = {
    "gtsam_rotfit.fit": "gtsam_rotfit.factors.fit",
    "gtsam_rotfit.robust": "gtsam_rotfit.factors.robust",
    "gtsam_rotfit.pose_factors": "gtsam_rotfit.factors.pose",
    "gtsam_rotfit.result": "gtsam_rotfit.core.results",
    "gtsam_rotfit.pose_estimate": "gtsam_rotfit.core.results",
    "gtsam_rotfit.exceptions": "gtsam_rotfit.core.exceptions",
    "gtsam_rotfit.plotting": "gtsam_rotfit.experiment.plotting",
}
#: the same by attribute of the package (``gtsam_rotfit.fit``)
MOVED_ATTRIBUTES = {old.rpartition(".")[2]: old for old in MOVED}


class _MovedModule(types.ModuleType):
    """Placeholder of a moved module: forwards attribute access to the new one."""

    def __init__(self, old: str, new: str):
        super().__init__(old, f"Deprecated alias of {new}.")
        self.__dict__["_new"] = new

    def __getattr__(self, name):
        if name.startswith("__") and name.endswith("__"):
            # introspection (pickle, inspect, hypothesis, pytest) must not load the module
            raise AttributeError(name)
        new = self.__dict__["_new"]
        warnings.warn(
            f"{self.__name__} moved to {new}; import it from there (or use gtsam_rotfit.{name})",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(importlib.import_module(new), name)

    def __dir__(self):
        return sorted(set(dir(importlib.import_module(self.__dict__["_new"]))))


def module(attribute: str) -> types.ModuleType:
    """The placeholder behind ``gtsam_rotfit.<attribute>``."""
    return sys.modules[MOVED_ATTRIBUTES[attribute]]


for _old, _new in MOVED.items():
    sys.modules.setdefault(_old, _MovedModule(_old, _new))
