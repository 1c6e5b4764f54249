"""``python -m jaxapic`` is the ``jaxapic`` command."""

import sys

from .app.cli import main

sys.exit(main())
