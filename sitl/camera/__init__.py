"""Simulated camera: a numba ray caster over a world's analytic geometry (:mod:`sitl.camera.render`).

Import :class:`sitl.camera.render.Renderer` directly; nothing is compiled or computed at import.
"""
