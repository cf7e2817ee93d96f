"""``benchmarks/bench_vs_official.py --max-isa AVX2``: the caps each child's environment gets,
and the code XLA then generates, read back as machine code."""

import os
import pathlib
import shutil
import subprocess
import sys

BENCHMARKS = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))
import bench_vs_official  # noqa: E402

# A gather, a max, an argmax and a float-to-int cast over an odd size: on an AVX-512 CPU XLA
# writes them with EVEX-encoded instructions (masked tails, zmm registers).
PROGRAM = """
import jax, jax.numpy as jnp
def f(x, i):
    y = jnp.take(x, i, axis=0) * 2.0
    return jnp.max(y, axis=1) + jnp.argmax(y, axis=1) + jnp.floor(x[:999, :1] * 7).astype(jnp.int32)[:, 0]
print(jax.jit(f)(jnp.ones((1000, 37)), jnp.arange(999) % 1000).sum())
"""


def _evex_instructions(env: dict, dump: pathlib.Path) -> tuple[int, int]:
    """(EVEX-encoded instructions, instructions on ymm registers) in the object code XLA
    compiles for :data:`PROGRAM` in a process with ``env``. An instruction whose encoding starts
    with the byte 0x62 in 64-bit mode is EVEX: AVX-512 and nothing older."""
    env = dict(env, JAX_PLATFORMS="cpu", XLA_FLAGS=f"{env.get('XLA_FLAGS', '')} --xla_dump_to={dump}".strip())
    subprocess.run([sys.executable, "-c", PROGRAM], env=env, check=True, capture_output=True)
    objects = sorted(dump.glob("*.o"))
    assert objects, f"XLA wrote no object files to {dump}"
    evex = ymm = 0
    for obj in objects:
        text = subprocess.run(["objdump", "-d", str(obj)], check=True, capture_output=True, text=True).stdout
        for line in text.splitlines():
            fields = line.split("\t")
            if len(fields) >= 3:
                evex += fields[1].startswith("62 ")
                ymm += "%ymm" in fields[2]
    return evex, ymm


def test_the_avx2_cap_reaches_every_library_and_xla_then_writes_no_avx512(tmp_path):
    assert shutil.which("objdump"), "objdump (binutils) reads the object code back"
    base = {"PATH": os.environ["PATH"], "XLA_FLAGS": "--xla_cpu_enable_fast_math=false"}
    official = bench_vs_official.child_environment("official", base, "AVX2")
    ours = bench_vs_official.child_environment("ds_pmnet", base, "AVX2")
    assert (official["ATEN_CPU_CAPABILITY"], official["ONEDNN_MAX_CPU_ISA"]) == ("avx2", "AVX2")
    assert official["XLA_FLAGS"] == base["XLA_FLAGS"]  # torch's process runs no XLA
    assert ours["ONEDNN_MAX_CPU_ISA"] == "AVX2"
    assert ours["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false --xla_cpu_max_isa=AVX2"
    uncapped = bench_vs_official.child_environment("ds_pmnet", base, None)
    assert "ATEN_CPU_CAPABILITY" not in uncapped and uncapped["XLA_FLAGS"] == base["XLA_FLAGS"]

    evex, ymm = _evex_instructions(ours, tmp_path / "capped")
    assert evex == 0 and ymm > 0, (evex, ymm)  # vector code, none of it AVX-512
    flags = pathlib.Path("/proc/cpuinfo").read_text().split()
    # The check sees AVX-512 where XLA writes it: with AVX-512, the compares of the max and the
    # argmax write mask registers, which only EVEX encodes.
    if "avx512f" in flags and "avx512vl" in flags:
        assert _evex_instructions(uncapped, tmp_path / "uncapped")[0] > 0
