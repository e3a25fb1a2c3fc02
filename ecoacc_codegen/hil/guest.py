"""Inside user-mode Linux: run the HiL batch whose request file ``$ECOACC_HIL_REQUEST`` names
(written by :func:`.batch._run_in_uml`); the exit status says whether it completed."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from ..errors import EcoAccError
from .batch import REQUEST_ENV, run_guest_request

if __name__ == "__main__":
    try:
        run_guest_request(Path(os.environ[REQUEST_ENV]))
    except EcoAccError as exc:
        print(f"ecoacc hil (user-mode Linux): error: {exc}", file=sys.stderr)
        sys.exit(2)
