"""The ``gtsam-rotfit`` command line.

One module per command, its parser beside it (``experiment_parser.py`` and
``experiment.py``, ``plot_parser.py`` / ``plot.py``, ``fit_parser.py`` /
``fit.py`` with ``fit_similarity.py``, ``odometry_parser.py`` /
``odometry.py``), so that ``gtsam-rotfit --help`` starts fast: :mod:`.parser`
assembles the parsers (argparse only, types from :mod:`.argtypes`),
:mod:`.app` dispatches to the command's module (imported only then; it loads
the library, scipy and matplotlib when it runs) and :mod:`._errors` turns
expected failures into one line and an exit status. The work itself is in
the library: :mod:`gtsam_rotfit.experiment`, :mod:`gtsam_rotfit.io`,
:mod:`gtsam_rotfit.odometry`.
"""

from .app import main

__all__ = ["main"]
