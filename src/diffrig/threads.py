"""The stages' worker thread: work that releases the GIL runs there beside the main thread's, scipy's
distance transforms (`discretize.depth_grid`, `refine.build_arrays`) and the refinement's solve
(`refine.start`)."""

from __future__ import annotations

import functools
from concurrent.futures import ThreadPoolExecutor


@functools.cache
def worker() -> ThreadPoolExecutor:
    """The one worker thread of this process (made on first use); its tasks never wait on each other."""
    return ThreadPoolExecutor(1, thread_name_prefix="diffrig-worker")
