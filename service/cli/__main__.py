"""``python -m service.cli``: the ``emqa`` command line."""

import sys

from service.cli import main

sys.exit(main())
