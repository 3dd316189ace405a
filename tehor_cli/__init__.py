"""The ``tehor`` command: Typer app, workspace, manifest, caching, locking, progress and errors.

Importing this package is cheap: it never imports diffusers, transformers, gsplat, smplx or mediapipe.
"""

__version__ = "0.1.0"
