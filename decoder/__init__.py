"""Synthesis: face geometry from parameters and the one moderngl renderer.

The numeric modules (``geometry``) are pure; ``renderer`` wraps an OpenGL context.
"""
