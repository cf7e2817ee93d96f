"""``benchmarks/interleave.py``: processes timed in turn (the benchmarks' ``--interleave``)."""

import os
import pathlib
import subprocess
import sys
import time

import pytest

BENCHMARKS = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))
import interleave  # noqa: E402

CHILD = """
import pathlib, sys, time
sys.path.insert(0, {benchmarks!r})
import interleave
name, log, mode = sys.argv[1], pathlib.Path(sys.argv[2]), sys.argv[3]
if mode == "fail":
    print("no such model: " + name, file=sys.stderr)
    sys.exit(3)

def call():
    with log.open("a") as f:
        f.write(name + "\\n")
    if mode == "busy":  # CPU work: 30 ms of this process's time
        t0 = time.process_time()
        while time.process_time() - t0 < 0.03:
            pass
    else:
        time.sleep(0.05)

interleave.serve(call, {{"name": name, "set_up_s": 1.5}},
                 final=lambda: {{"calls_logged": len(log.read_text().split())}})
"""


def _children(tmp_path, modes):
    code = CHILD.format(benchmarks=str(BENCHMARKS))
    log = tmp_path / "calls.txt"
    return log, {name: {"cmd": [sys.executable, "-c", code, name, str(log), mode]} for name, mode in modes.items()}


def test_take_turns_rotates_the_order_and_returns_each_childs_figures(tmp_path):
    log, children = _children(tmp_path, {"a": "busy", "b": "busy", "c": "busy"})
    out = interleave.take_turns(children, 4, min_cpu_share=0.0, pause_s=0.0, log=lambda text: None)
    # Turn i starts with child i mod 3, so each child leads a turn and none is always first.
    assert log.read_text().split() == list("abc" "bca" "cab" "abc")
    for name in "abc":
        assert out[name]["ready"] == {"ready": True, "name": name, "set_up_s": 1.5}
        calls = out[name]["calls"]
        assert len(calls) == 4
        assert all(c["process_cpu_s"] >= 0.03 and c["wall_s"] >= c["process_cpu_s"] / 2 for c in calls)
        assert all(c["discarded"] == 0 and not c["noisy"] for c in calls)
        # The final line comes after the child's last call: all 12 calls were logged by then.
        assert out[name]["final"]["calls_logged"] == 12
        assert out[name]["final"]["peak_rss_MiB"] > 1.0


def test_a_call_without_its_share_of_the_cpu_is_repeated_and_marked(tmp_path):
    # A sleeping call uses almost no CPU time: its share of the machine's busy time is ~0.
    log, children = _children(tmp_path, {"a": "sleep"})
    out = interleave.take_turns(children, 2, attempts=3, min_cpu_share=0.5, pause_s=0.0, log=lambda text: None)
    assert log.read_text().split() == ["a"] * 6
    assert [(c["discarded"], c["noisy"]) for c in out["a"]["calls"]] == [(2, True), (2, True)]
    assert all(c["cpu_share"] < 0.5 for c in out["a"]["calls"])


def test_a_child_that_fails_names_its_command_and_error(tmp_path):
    _, children = _children(tmp_path, {"a": "busy", "broken": "fail"})
    with pytest.raises(RuntimeError, match=r"(?s)broken.*exit 3.*no such model: broken"):
        interleave.take_turns(children, 1, log=lambda text: None)


def test_cpu_share_since_is_high_for_own_work_and_low_while_another_process_works():
    # 0.3 s of this process's CPU work. The machine's busy time over a span is at most its CPUs
    # times the wall time (a tick of rounding on each), so the share is at least this process's
    # CPU time over that, however busy the other test workers keep the machine meanwhile.
    cpus = sum(line.startswith("cpu") for line in pathlib.Path("/proc/stat").read_text().splitlines()) - 1
    tick = 1.0 / os.sysconf("SC_CLK_TCK")
    mark, cpu0, wall0 = interleave.usage_mark(), time.process_time(), time.perf_counter()
    while time.process_time() - cpu0 < 0.3:
        pass
    own = interleave.cpu_share_since(mark)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    # os.times() counts in ticks: this process's figure may be two ticks short.
    floor = (cpu - 2 * tick) / (cpus * (wall + 2 * tick))
    # The same work in a child while this process waits: the machine is busy, this process not.
    mark = interleave.usage_mark()
    subprocess.run([sys.executable, "-c", "import time\nt0 = time.process_time()\n"
                    "while time.process_time() - t0 < 0.3:\n    pass\n"], check=True)
    other = interleave.cpu_share_since(mark)
    assert floor <= own <= 1.1, (own, floor, cpus, wall)
    assert other < 0.2, other
