"""PyTorch's CPU random stream, reproduced in NumPy (no torch), for parity with official runs.

``torch.manual_seed(s)`` seeds a 32-bit Mersenne Twister (MT19937) with the low 32 bits of ``s``
(the reference ``init_genrand``); ``torch.rand`` of a float32 tensor on the CPU then fills it in
C order, one 32-bit output ``x`` per element, as ``(x & (2**24 - 1)) * 2**-24``. NumPy's
``MT19937`` with legacy seeding is the same generator, so the stream can be regenerated exactly.

Counting draws: an ``int64`` ``random_()`` (the ``torch.utils.data.DataLoader`` iterator's base
seed) consumes two outputs, a float32 ``rand`` one per element.

The official PatchmatchNet ``eval.py`` run recorded in ``../shared/reference/patchmatchnet``
seeds 0, creates the DataLoader iterator (2 outputs) and then draws
``torch.rand([1, 48, H/8, W/8])`` once per view, in ``pair.txt`` order: see
:class:`OfficialEvalDraws`.
"""

from __future__ import annotations

import math

import numpy as np

_CHUNK = 1 << 22


class TorchRandStream:
    """The float32 ``torch.rand`` stream after ``torch.manual_seed(seed)``, by absolute position.

    ``draw(offset, shape)`` returns the values a ``torch.rand(shape)`` would give when ``offset``
    32-bit outputs have been consumed since the seed. Requests at increasing offsets advance one
    generator (skipping costs the outputs in between); an earlier offset reseeds.
    """

    def __init__(self, seed: int = 0):
        self.seed = int(seed)
        self._reset()

    def _reset(self) -> None:
        self._bits = np.random.MT19937()
        self._bits._legacy_seeding(self.seed & 0xFFFFFFFF)
        self._position = 0

    def raw(self, offset: int, count: int) -> np.ndarray:
        """``count`` 32-bit outputs starting at ``offset`` ([count] uint32)."""
        if offset < 0 or count < 0:
            raise ValueError(f"offset and count must be >= 0, got {offset}, {count}")
        if offset < self._position:
            self._reset()
        while self._position < offset:
            step = min(_CHUNK, offset - self._position)
            self._bits.random_raw(step)
            self._position += step
        out = self._bits.random_raw(count).astype(np.uint32)
        self._position += count
        return out

    def draw(self, offset: int, shape) -> np.ndarray:
        """``torch.rand(shape)`` (float32 in [0, 1)) at stream position ``offset``."""
        shape = tuple(int(s) for s in shape)
        x = self.raw(offset, math.prod(shape))
        return ((x & np.uint32(0xFFFFFF)).astype(np.float32) * np.float32(2.0**-24)).reshape(shape)


class OfficialEvalDraws:
    """PatchmatchNet's initial uniform draw per view, as the official ``eval.py`` makes it.

    View number ``position`` (0-based, in the order the run visits the views: ``pair.txt``
    order) gets ``torch.rand([1, 48, H/8, W/8])`` at stream offset ``base_offset + position *
    48 * (H/8) * (W/8)``.

    Args:
      seed: the ``torch.manual_seed`` of the run (0 for the recorded one).
      base_offset: outputs consumed before the first view (2: the DataLoader's int64 base seed).
      num_hypotheses: the initial hypothesis count (48).
    """

    def __init__(self, seed: int = 0, base_offset: int = 2, num_hypotheses: int = 48):
        self.stream = TorchRandStream(seed)
        self.base_offset = int(base_offset)
        self.num_hypotheses = int(num_hypotheses)

    def __call__(self, position: int, height: int, width: int) -> np.ndarray:
        """``[1, 48, H/8, W/8]`` float32 for the view at ``position`` of an ``H x W`` run."""
        if height % 8 or width % 8:
            raise ValueError(f"image size {height} x {width} is not a multiple of 8")
        shape = (1, self.num_hypotheses, height // 8, width // 8)
        return self.stream.draw(self.base_offset + int(position) * math.prod(shape), shape)
