"""CPU time used by other processes while we measure (the machine may be shared).

`LoadMeter` samples /proc/stat (all CPUs) and our own CPU time (this process and its
waited-for children); `foreign_cores` = (busy CPU seconds of the machine - ours) / wall
seconds, i.e. how many cores other processes kept busy on average.
"""
from __future__ import annotations

import os
import time

_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _busy_seconds():
    try:
        with open("/proc/stat") as f:
            parts = f.readline().split()[1:]
    except OSError:
        return None
    v = [int(x) for x in parts]
    # user nice system idle iowait irq softirq steal guest guest_nice
    busy = v[0] + v[1] + v[2] + v[5] + v[6] + (v[7] if len(v) > 7 else 0)
    return busy / _TCK


def _own_seconds():
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


class LoadMeter:
    def __init__(self):
        self.start()

    def start(self):
        self.t0, self.b0, self.o0 = time.perf_counter(), _busy_seconds(), _own_seconds()

    def foreign_cores(self):
        b1 = _busy_seconds()
        if b1 is None or self.b0 is None:
            return float("nan")
        wall = time.perf_counter() - self.t0
        own = _own_seconds() - self.o0
        return max(0.0, (b1 - self.b0 - own) / max(wall, 1e-9))


def wait_for_quiet(threshold=0.25, sample_s=1.0, max_wait_s=20.0):
    """Waits (up to max_wait_s) until other processes use < threshold cores over a sample.
    Returns (foreign cores of the last sample, seconds waited)."""
    t0 = time.perf_counter()
    while True:
        m = LoadMeter()
        time.sleep(sample_s)
        f = m.foreign_cores()
        waited = time.perf_counter() - t0
        if not (f >= threshold) or waited >= max_wait_s:
            return f, waited
