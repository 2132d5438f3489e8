"""Memory is given back: after a burst of large plans the process's resident set falls back near where it was.

A planner keeps its search buffers between plans, and glibc keeps what large tensors freed in its heap; after a
planner call estimated above ``ServiceConfig.retain_bytes`` the service lets the buffers go and trims the heap.
The bound is loose on purpose (machines and allocators differ): the rise left after the burst must be under a
quarter of the rise the burst itself caused, and under 96 MiB.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from servers import make_agents, publish_tiny

from comat_core.planning.service import PlanningService, ServiceConfig
from comat_core.registry import open_registry

LARGE = {"beam_width": 512, "n_expand": 16, "horizon": 1}  # about 130 MiB each for this model, estimated
SMALL = {"beam_width": 4, "horizon": 1}


def rss_mib() -> float:
    """This process's resident set now, MiB."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


@pytest.mark.skipif(not Path("/proc/self/statm").exists(), reason="reads the resident set from /proc")
@pytest.mark.parametrize("release", [True, False], ids=["released", "kept"])
def test_a_burst_of_large_plans_leaves_no_high_water_mark(tmp_path: Path, release: bool) -> None:
    registry = open_registry()
    publish_tiny(registry, tmp_path, n_bins=100, n_embd=32, n_head=2)  # sizes the native stepper takes
    # One queue, so the small plan after the burst runs on the worker that planned it, after its release.
    config = ServiceConfig(schedule_by_cost=False, max_wait_ms=0.0, search_threads=2, max_beam_width=512,
                           max_search_rows=1 << 16, release_memory=release)
    with PlanningService(registry, config) as svc:
        svc.plan("tiny", make_agents(h=2), SMALL)  # the model, the libraries and the small buffers in memory
        start = rss_mib()
        peaks: list[float] = []
        svc.observers.append(lambda report: peaks.append(rss_mib()))  # after each call, its buffers still held
        burst = [svc.submit("tiny", make_agents(h=2, seed=s), {**LARGE, "seed": s}) for s in range(3)]
        assert all(f.result(120).agents for f in burst)
        svc.plan("tiny", make_agents(h=2), SMALL)
        after = rss_mib()
        held = svc._workers[("tiny", 1)].planner.workspace_bytes()
    rise = max(peaks) - start
    # One large plan alone needs about 130 MiB; the three batch as they arrive (one, then two, or all three)
    assert rise > 100, f"the burst should need over 100 MiB, it raised the resident set by {rise:.0f} MiB"
    if release:
        assert held <= config.retain_bytes
        assert after - start < min(96.0, rise / 4), f"start {start:.0f}, peak {max(peaks):.0f}, after {after:.0f} MiB"
    else:
        assert held > config.retain_bytes  # kept for the next plan, as before
