"""Math shared by several stages: camera, gaussians, render, body, geometry, guidance.

Never imports Typer or rich; heavy optional libraries are imported lazily by the backend that needs them.
"""
