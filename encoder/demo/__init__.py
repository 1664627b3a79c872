"""The built-in demo speaker: a synthetic talking face with 3D ground truth.

See :mod:`encoder.demo.face` (anatomy, nonlinear articulation, meshes, texture),
:mod:`encoder.demo.speech` (viseme targets, trajectories, head motion) and
:mod:`encoder.demo.generate` (rendering and writing the enrolment corpus).
"""
