"""``python -m jaxapic`` is the ``jaxapic`` command."""

import sys

from .cli import main

sys.exit(main())
