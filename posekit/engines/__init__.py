"""Where batch work runs.

``local``: in the calling process, or a local process pool. ``cluster``: on a Dask cluster
(the ``posekit[dask]`` extra), imported by :func:`dask_engine`.
"""

from __future__ import annotations

from types import ModuleType

from posekit.engines.local import InlineExecutor, check_batch, run_batch
from posekit.errors import EngineError

__all__ = ["InlineExecutor", "check_batch", "dask_engine", "run_batch"]


def dask_engine() -> ModuleType:
    """The Dask engine's module (:mod:`posekit.engines.cluster`), or an
    :class:`~posekit.errors.EngineError` that names the extra to install."""
    try:
        from posekit.engines import cluster
    except ImportError as exc:
        if exc.name is None or exc.name.split(".")[0] not in ("dask", "distributed"):
            raise
        raise EngineError(
            f"The Dask engine needs Dask's distributed scheduler ({exc}): "
            "pip install 'posekit[dask]'."
        ) from exc
    return cluster
