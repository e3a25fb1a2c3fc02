"""``python -m ecoacc_codegen``: the ``ecoacc`` command line."""

import sys

from .cli.main import main

sys.exit(main())
