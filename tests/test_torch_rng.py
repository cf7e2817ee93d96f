"""ds_pmnet_jax.torch_rng against the C++ standard's MT19937 check values and the official
PatchmatchNet run's recorded ``torch.rand`` draws (../shared/reference/patchmatchnet)."""

import json

import numpy as np
import pytest
from conftest import shared_path

from ds_pmnet_jax.torch_rng import OfficialEvalDraws, TorchRandStream


def test_mt19937_check_values_of_the_cpp_standard():
    # [rand.predef]: the 10000th output of a default-constructed std::mt19937 (seed 5489) is
    # 4123659995; its first is 3499211612 (Matsumoto & Nishimura's reference code).
    s = TorchRandStream(5489)
    assert int(s.raw(0, 1)[0]) == 3499211612
    assert int(s.raw(9999, 1)[0]) == 4123659995
    # torch.manual_seed keeps the low 32 bits of the seed.
    assert np.array_equal(TorchRandStream(5489 + (7 << 32)).raw(0, 8), TorchRandStream(5489).raw(0, 8))


def test_offsets_skip_and_reseed_consistently():
    s = TorchRandStream(3)
    whole = s.raw(0, 5000)
    fresh = TorchRandStream(3)
    np.testing.assert_array_equal(fresh.raw(1234, 100), whole[1234:1334])  # skip forward
    np.testing.assert_array_equal(fresh.raw(4000, 1000), whole[4000:])  # forward again
    np.testing.assert_array_equal(fresh.raw(10, 5), whole[10:15])  # backwards: reseeds
    u = TorchRandStream(3).draw(7, (2, 3, 4))
    assert u.dtype == np.float32 and u.shape == (2, 3, 4)
    np.testing.assert_array_equal(u.ravel(), (whole[7:31] % (1 << 24)).astype(np.float64) / (1 << 24))
    with pytest.raises(ValueError, match=">= 0"):
        s.raw(-1, 3)


def test_recorded_torch_rand_draws_are_reproduced_bit_for_bit():
    # Every recorded forward ran right after torch.manual_seed(0), so its one draw is the
    # stream's start, at both recorded resolutions.
    for name in ("scan24_view00.npz", "scan24_view10.npz", "scan24_view23.npz",
                 "scan24_view00_160x120_intermediates.npz"):
        with np.load(shared_path("reference", "patchmatchnet", name)) as f:
            rand, seed = f["rand_000"], int(f["torch_seed"])
            calls = json.loads(str(f["rand_calls_json"]))
        assert seed == 0
        got = [(c["fn"], tuple(c["shape"]), c["dtype"]) for c in calls]
        assert got == [("torch.rand", rand.shape, "torch.float32")]
        got = TorchRandStream(seed).draw(0, rand.shape)
        np.testing.assert_array_equal(got, rand, err_msg=name)


def test_official_eval_draws_are_consecutive_blocks_after_the_base_seed():
    draws = OfficialEvalDraws(seed=0, base_offset=2)
    n = 48 * 15 * 20
    whole = TorchRandStream(0).draw(0, (2 + 3 * n,))
    for position in (2, 0, 1):
        got = draws(position, 120, 160)
        assert got.shape == (1, 48, 15, 20)
        np.testing.assert_array_equal(got.ravel(), whole[2 + position * n:2 + (position + 1) * n])
    with pytest.raises(ValueError, match="multiple of 8"):
        draws(0, 121, 160)
