"""The shields' numerical core: class-K gains, the CBF rows, the projection QP and its closed forms, the batched
and compiled kernels, and every shared tolerance (:mod:`shields.core.tolerances`).

It imports nothing else of :mod:`shields`: the certificates, the filters and the wrappers build on it.
"""
