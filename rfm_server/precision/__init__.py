"""The paper's numerical method (layer 2): critical levels and jumps of intermediate frames
(``levels``), round-off bounds (``roundoff``), float32 integrators and their kernels
(``integrators``). Built on the frame core only.
"""
