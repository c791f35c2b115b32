"""Warp kernels of codgs_warp, one module per pipeline stage; installed as ``codgs_warp.kernels``.

Nothing here allocates or launches: the orchestration classes in ``codgs_warp`` do.
"""
