"""The shields, one module each: the action filter that does the work (``certify(state, action, spec)``, usable
without an env) and the :class:`~shields.base.ShieldWrapper` around it.

:mod:`~shields.filters.cbf` (ZCBF-QP, §3.3.1 and §4.2.2, with :func:`~shields.filters.cbf.certify`),
:mod:`~shields.filters.nonlinear` (control-affine plants), :mod:`~shields.filters.arcbf` (AR-CBF, §3.4, with its
identifier :mod:`~shields.filters.identifier`), :mod:`~shields.filters.lzcbf` (L-ZCBF, §4.3),
:mod:`~shields.filters.infogap` (info-gap CBF, §5.3) and :mod:`~shields.filters.barrier_cost` (the reward of §2.3).
"""
