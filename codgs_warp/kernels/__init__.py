"""Warp kernels of codgs_warp, one module per pipeline stage (``codgs_warp.kernels.<stage>``).

Nothing here allocates or launches: the orchestration classes in ``codgs_warp`` do.
"""
