"""``python -m gtsam_rotfit.cli``: the ``gtsam-rotfit`` command (:mod:`.app`).

Only the call lives here: the package imports :func:`.app.main`, so running
this module does not import it a second time (runpy warned when the package
imported its own ``__main__``)."""

import sys

from .app import main

sys.exit(main())
