"""ds_pmnet_jax.runtime: XLA options added before JAX starts, without overriding the user's."""

import json
import os
import subprocess
import sys

import pytest

from ds_pmnet_jax import runtime

PROBE = """
import json, os, warnings
from ds_pmnet_jax import runtime
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    added = runtime.add_xla_flags({flags!r})
import jax
jax.devices()  # the backend starts with the flags
print(json.dumps({{"added": added, "env": os.environ["XLA_FLAGS"], "warnings": [str(w.message) for w in caught]}}))
"""


def _probe(flags: str, user_flags: str) -> dict:
    env = dict(os.environ, XLA_FLAGS=user_flags, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", PROBE.format(flags=flags)], env=env, capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_flags_are_added_unknown_ones_skipped_and_the_users_kept():
    got = _probe("--xla_cpu_experimental_ynn_fusion_type= --xla_no_such_option_here=1 --xla_cpu_enable_fast_math=true",
                 "--xla_cpu_enable_fast_math=false")
    assert got["added"] == ["--xla_cpu_experimental_ynn_fusion_type="]
    assert got["env"] == "--xla_cpu_enable_fast_math=false --xla_cpu_experimental_ynn_fusion_type="
    assert len(got["warnings"]) == 1 and "--xla_no_such_option_here=1" in got["warnings"][0]


def test_adding_flags_after_the_backend_started_is_an_error():
    import jax

    jax.devices()
    with pytest.raises(RuntimeError, match="before JAX starts"):
        runtime.add_xla_flags("--xla_cpu_experimental_ynn_fusion_type=")
