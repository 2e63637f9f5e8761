"""Clips for human labelers: headless rendering, WebM encoding, a clip store, a renderer role.

Submodules are imported on demand and none of them imports ``mujoco`` at import time, so
:func:`prefdist.render.gl.ensure_gl` can choose the GL backend before MuJoCo loads.
"""
