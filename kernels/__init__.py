"""Warp kernels of warpmuscle, imported as ``warpmuscle.kernels`` (setuptools package-dir mapping).

The simulator's kernels (springs, integrators, collision) are added here by the simulator work;
preprocessing is host-side numpy/scipy and needs none.
"""
