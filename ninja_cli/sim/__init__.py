"""Differentiable MLS-MPM cutting simulator (Taichi), written once for 2D and 3D.

Nothing here imports Taichi at module import time; `runtime.ensure` initialises it when a
simulator is built.
"""
