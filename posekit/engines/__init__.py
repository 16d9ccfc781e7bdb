"""Where batch work runs. ``local``: in the calling process, or a local process pool."""

from posekit.engines.local import InlineExecutor, check_batch, run_batch

__all__ = ["InlineExecutor", "check_batch", "run_batch"]
