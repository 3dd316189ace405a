"""The ``tehor`` command: Typer app, workspace, manifest, caching, locking, progress and errors.

Importing this package is cheap: it never imports diffusers, transformers, gsplat, smplx or mediapipe.
"""

import os as _os

# OpenMP threads sleep instead of spin-waiting between parallel regions: on a busy or
# oversubscribed CPU spinning makes small torch ops 10-30x slower; on an idle one it costs little.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
