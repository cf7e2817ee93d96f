"""Seeded, resumable batch iterator with background prefetch (numpy only); the one batching
path of training, validation and the library.

Order: epoch ``e`` visits the dataset in the permutation ``np.random.default_rng([seed,
e]).permutation(n)`` (or ``0..n-1`` without shuffling) and cuts it into consecutive batches. The
global step ``s`` is batch ``s % per_epoch`` of epoch ``s // per_epoch``, so an iterator started
at ``start_step=s`` yields exactly the batches an uninterrupted one yields from step ``s`` on.
With ``pad`` (and ``drop_last=False``) the incomplete last batch of an epoch is filled up to
``batch_size`` by repeating its final sample, and each batch carries ``weight [B]`` float32 (1,
0 for padding), so every batch has one shape.

Several processes (data parallelism over hosts): with ``process_count`` P, process ``p`` loads
only rows ``p B/P .. (p+1) B/P - 1`` of each global batch of ``B``, the same rows whatever
``num_workers`` is; P iterators with the same arguments together load each global batch once.

Threads: one producer thread fills a bounded queue of ``prefetch`` batches; inside it,
``num_workers`` threads load the samples of a batch in parallel (OpenCV decoding releases the
GIL), always reassembled in index order, so the output does not depend on ``num_workers``. An
exception raised while loading is re-raised in the consumer by ``next()``; ``close()`` (or leaving
the ``with`` block) stops and joins the thread.
"""

from __future__ import annotations

import concurrent.futures
import math
import queue
import threading
from collections.abc import Callable

import numpy as np

__all__ = ["epoch_permutation", "batch_plan", "process_rows", "collate", "BatchIterator", "batch_iterator"]


def epoch_permutation(n: int, seed: int, epoch: int, shuffle: bool = True) -> np.ndarray:
    """The visiting order ``[n]`` int64 of epoch ``epoch``: a function of ``(seed, epoch)`` only."""
    if not shuffle:
        return np.arange(n, dtype=np.int64)
    return np.random.default_rng([int(seed), int(epoch)]).permutation(n).astype(np.int64)


def _per_epoch(n: int, batch_size: int, drop_last: bool) -> int:
    return n // batch_size if drop_last else math.ceil(n / batch_size)


def batch_plan(n: int, *, batch_size: int, seed: int, shuffle: bool = True, drop_last: bool = True,
               pad: bool = False, start_step: int = 0, num_epochs: int | None = None,
               num_steps: int | None = None):
    """Yield ``(step, epoch, indices, weight)`` from global step ``start_step`` on.

    ``indices`` are the dataset rows of the global batch; ``weight`` is float32 ones, with 0 for
    the rows ``pad`` added. ``num_epochs`` None runs forever; otherwise the plan ends after that
    many epochs (counting from epoch 0, so a resumed plan ends at the same place as an
    uninterrupted one). ``num_steps`` ends it after that many batches from ``start_step``
    (whichever end comes first).
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if start_step < 0:
        raise ValueError(f"start_step must be >= 0, got {start_step}")
    if num_steps is not None and num_steps < 1:
        raise ValueError(f"num_steps must be >= 1 (or None), got {num_steps}")
    if pad and drop_last:
        raise ValueError("pad fills the incomplete last batch: it needs drop_last=False")
    per_epoch = _per_epoch(n, batch_size, drop_last)
    if per_epoch == 0:
        raise ValueError(f"a dataset of {n} samples gives no batch of {batch_size} (drop_last={drop_last})")
    step = int(start_step)
    end = per_epoch * num_epochs if num_epochs is not None else None
    if num_steps is not None:
        end = step + int(num_steps) if end is None else min(end, step + int(num_steps))
    while end is None or step < end:
        epoch, b = divmod(step, per_epoch)
        order = epoch_permutation(n, seed, epoch, shuffle)
        for j in range(b, per_epoch):
            if end is not None and step >= end:
                return
            indices = order[j * batch_size : (j + 1) * batch_size]
            weight = np.ones(len(indices), np.float32)
            if pad and len(indices) < batch_size:
                weight = np.concatenate([weight, np.zeros(batch_size - len(indices), np.float32)])
                indices = np.concatenate([indices, np.full(batch_size - len(indices), indices[-1], indices.dtype)])
            yield step, epoch, indices, weight
            step += 1


def process_rows(batch_size: int, process_index: int, process_count: int) -> slice:
    """The rows of a global batch of ``batch_size`` that process ``process_index`` of
    ``process_count`` loads. Raises ``ValueError`` unless the count divides the batch."""
    if process_count < 1 or not 0 <= process_index < process_count:
        raise ValueError(f"process {process_index} of {process_count}: not a valid process")
    if batch_size % process_count:
        raise ValueError(f"the global batch size {batch_size} must be a multiple of the process count "
                         f"{process_count}")
    local = batch_size // process_count
    return slice(process_index * local, (process_index + 1) * local)


def collate(samples: list[dict]) -> dict:
    """Stack samples: numpy arrays and scalars gain a leading batch axis ``[B, ...]``; other values
    (python metadata such as ``scene``, ``ref_id``) become lists of length B."""
    if not samples:
        raise ValueError("cannot collate an empty batch")
    keys = list(samples[0])
    out = {}
    for i, s in enumerate(samples[1:], start=1):
        if list(s) != keys:
            raise ValueError(f"sample {i} has keys {sorted(s)}, sample 0 has {sorted(keys)}")
    for k in keys:
        values = [s[k] for s in samples]
        if isinstance(values[0], (np.ndarray, np.generic)):  # numpy scalars stack to [B]
            shapes = {v.shape for v in values}
            if len(shapes) != 1:
                raise ValueError(f"cannot stack {k!r}: shapes differ across the batch {sorted(shapes)}")
            out[k] = np.stack(values)
        else:
            out[k] = list(values)
    return out


class _Failure:
    def __init__(self, exc: BaseException):
        self.exc = exc


_END = object()


def _put(q: queue.Queue, stop: threading.Event, item) -> bool:
    while not stop.is_set():
        try:
            q.put(item, timeout=0.05)
            return True
        except queue.Full:
            continue
    return False


def _produce(dataset, first, plan, rows: slice, transform, q: queue.Queue, stop: threading.Event,
             num_workers: int) -> None:
    pool = (concurrent.futures.ThreadPoolExecutor(num_workers, thread_name_prefix="batch_worker")
            if num_workers > 1 else None)

    def load(i):
        sample = dataset[int(i)]
        return sample if transform is None else transform(sample)

    try:
        item = first
        while item is not None and not stop.is_set():
            _, _, indices, weight = item
            indices, weight = indices[rows], weight[rows]
            samples = [load(i) for i in indices] if pool is None else list(pool.map(load, indices))
            batch = collate(samples)
            batch["weight"] = weight
            if not _put(q, stop, batch):
                return
            item = next(plan, None)
        _put(q, stop, _END)
    except BaseException as exc:  # noqa: BLE001 - handed to the consumer, which re-raises it
        _put(q, stop, _Failure(exc))
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


class BatchIterator:
    """Iterator of collated batches; see the module docstring. Use as a context manager.

    Attributes:
        step: global step of the next batch ``next()`` returns.
    """

    def __init__(self, dataset, *, batch_size: int, seed: int, shuffle: bool = True, drop_last: bool = True,
                 pad: bool = False, prefetch: int = 2, start_step: int = 0, num_workers: int = 1,
                 num_epochs: int | None = None, transform: Callable[[dict], dict] | None = None,
                 process_index: int = 0, process_count: int = 1, num_steps: int | None = None):
        if prefetch < 1:
            raise ValueError(f"prefetch must be >= 1, got {prefetch}")
        if num_workers < 1:
            raise ValueError(f"num_workers must be >= 1, got {num_workers}")
        rows = process_rows(batch_size, process_index, process_count)
        self._plan = batch_plan(len(dataset), batch_size=batch_size, seed=seed, shuffle=shuffle,
                                drop_last=drop_last, pad=pad, start_step=start_step, num_epochs=num_epochs,
                                num_steps=num_steps)
        next_plan = next(self._plan, None)  # validates the arguments here, in the caller's thread
        self.step = int(start_step)
        self._queue: queue.Queue = queue.Queue(maxsize=int(prefetch))
        self._stop = threading.Event()
        self._done = False
        # The producer gets no reference to self, so an iterator dropped without close() is still
        # garbage-collected, and __del__ stops the thread.
        self._thread = threading.Thread(
            target=_produce,
            args=(dataset, next_plan, self._plan, rows, transform, self._queue, self._stop, int(num_workers)),
            name="batch_iterator",
            daemon=True,
        )
        self._thread.start()

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        if self._done:
            raise StopIteration
        item = self._queue.get()
        if item is _END:
            self._done = True
            self._thread.join()
            raise StopIteration
        if isinstance(item, _Failure):
            self._done = True
            self._thread.join()
            raise item.exc
        self.step += 1
        return item

    def close(self) -> None:
        """Stop the producer and join it (idempotent)."""
        self._done = True
        self._stop.set()
        while self._thread.is_alive():
            try:  # unblock a producer waiting on a full queue
                self._queue.get_nowait()
            except queue.Empty:
                pass
            self._thread.join(timeout=0.05)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


def batch_iterator(dataset, *, batch_size: int, seed: int, shuffle: bool = True, drop_last: bool = True,
                   pad: bool = False, prefetch: int = 2, start_step: int = 0, num_workers: int = 1,
                   num_epochs: int | None = None, transform: Callable[[dict], dict] | None = None,
                   process_index: int = 0, process_count: int = 1, num_steps: int | None = None) -> BatchIterator:
    """Seeded batches of ``dataset`` (anything with ``__len__`` and ``__getitem__(i) -> dict``).

    Args:
        dataset: samples as dicts of arrays / metadata.
        batch_size: B, the global batch.
        seed: shuffling seed; epoch ``e`` uses ``default_rng([seed, e])``.
        shuffle: permute each epoch (else index order).
        drop_last: drop the last incomplete batch of each epoch.
        pad: fill the last incomplete batch up to B (needs ``drop_last=False``; module doc).
        prefetch: queue size (batches prepared ahead).
        start_step: global step to resume at (see the module docstring).
        num_workers: threads loading the samples of one batch.
        num_epochs: stop after this many epochs (None: forever).
        num_steps: stop after this many batches (None: no limit); with ``num_steps=1`` only the
          batch at ``start_step`` is ever loaded.
        transform: ``sample -> sample``, applied to each sample after loading, in the workers.
        process_index, process_count: load only this process's rows (module doc).

    Returns:
        A :class:`BatchIterator` (close it, or use ``with``) of collated batches ``[B/P, ...]``,
        each with ``weight [B/P]`` float32.
    """
    return BatchIterator(dataset, batch_size=batch_size, seed=seed, shuffle=shuffle, drop_last=drop_last, pad=pad,
                         prefetch=prefetch, start_step=start_step, num_workers=num_workers, num_epochs=num_epochs,
                         transform=transform, process_index=process_index, process_count=process_count,
                         num_steps=num_steps)
