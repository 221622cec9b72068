"""Worker threads for OpenCV loops (OpenCV releases the GIL): on this project's few cores, frames
worked on by one thread each beat OpenCV's own parallelism inside one call (SIFT on 640×480:
36 ms per frame with 2 OpenCV threads, 28 ms with 2 frames at a time, 1 OpenCV thread each)."""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor, wait
from functools import lru_cache

import cv2
from threadpoolctl import threadpool_limits


def default_workers() -> int:
    """OMP_NUM_THREADS where set (Ray sets it per task), else the machine's cores."""
    threads = os.environ.get("OMP_NUM_THREADS", "")
    return int(threads) if threads.isdigit() and int(threads) > 0 else os.cpu_count() or 1


def blas_on_one_thread():
    """A context (or decorator) in which numpy's BLAS (OpenBLAS) runs on one thread. Its idle threads spin for
    a while after every matrix product (a descriptor match) and take the cores from onnxruntime's pools and
    OpenCV's GrabCut, which run next: the segmenter's embedding took 73 ms a frame in propagation instead of
    43; and the frames ``thread_map`` works on are the parallelism, not BLAS inside each."""
    return threadpool_limits.wrap(limits=1, user_api="blas")


@lru_cache(maxsize=None)
def _pool(workers: int) -> ThreadPoolExecutor:
    return ThreadPoolExecutor(workers, thread_name_prefix="annotator")


def background() -> ThreadPoolExecutor:
    """One worker thread for OpenCV work that overlaps the caller's (e.g. onnxruntime's) instead of waiting
    for it."""
    return _pool(1)


def thread_map(fn: Callable, items: Iterable, workers: int | None = None) -> Iterator:
    """``map(fn, items)`` on ``workers`` threads, results in order. At most two items per worker are
    in flight (a generator of decoded frames is never read far ahead), and OpenCV runs one thread per
    call meanwhile (its own pool would only compete with ours)."""
    workers = default_workers() if workers is None else workers
    if workers <= 1:
        yield from map(fn, items)
        return
    pool, pending, opencv_threads = _pool(workers), deque(), cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        for item in items:
            pending.append(pool.submit(fn, item))
            if len(pending) >= 2 * workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:  # stopped early (an item failed, the caller stopped reading): no worker goes on writing files
        for future in pending:
            future.cancel()
        wait(pending)
        cv2.setNumThreads(opencv_threads)
