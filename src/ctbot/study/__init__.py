"""Fiducial design studies: simulated cases scored against their truth, run at scale on Dask.

Modules: ``cases`` (one case: a :class:`~ctbot.study.cases.Setting`, its slice from an
image chain, its registration and score), ``run`` (``ctbot design study``: cases drawn
from a seed, run in chunks on a Dask cluster, streamed to Parquet, resumable), ``report``
(plots and the HTML page), ``crb`` (the vectorised Cramér–Rao bound over many slices)
and ``optimize`` (``ctbot design optimize``: CMA-ES over rod layouts). It sits above
``imaging`` and ``registration``, which it calls.
"""
