"""The paper's numerical method (layer 2): critical levels and jumps of intermediate frames
(``levels``), round-off bounds (``roundoff``), float32 integrators (``integrators``, with their
compiled kernels in the private ``_kernels``, which alone needs numba) and the round-off study
as a pure computation (``study``). Built on the frame core only.
"""
