"""The ``gtsam-rotfit`` command line.

Kept in three layers so that ``gtsam-rotfit --help`` starts fast:
:mod:`.parser` (argparse only), :mod:`.app` (dispatch and error
reporting) and :mod:`.runner` (imports the library, scipy and matplotlib only
when a subcommand needs them). The work itself is in the library:
:mod:`gtsam_rotfit.experiment`, :mod:`gtsam_rotfit.io` and
:mod:`gtsam_rotfit.experiment.plotting`.
"""

from .app import main

__all__ = ["main"]
