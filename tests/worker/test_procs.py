"""`dfd-worker` runs one rollout process per CPU it may use unless --workers says otherwise."""

from __future__ import annotations

import os

import pytest

from dfd.worker import service
from dfd.worker.options import WorkerOptionError, WorkerOptions


def test_workers_zero_is_the_default_and_negative_is_refused():
    assert WorkerOptions().validate().workers == 0
    with pytest.raises(WorkerOptionError, match="--workers"):
        WorkerOptions(workers=-1).validate()


@pytest.mark.parametrize(
    ("files", "quota"),
    [
        ({"cpu.max": "max 100000\n"}, None),
        ({"cpu.max": "150000 100000\n"}, 1.5),
        ({"cpu/cpu.cfs_quota_us": "-1\n", "cpu/cpu.cfs_period_us": "100000\n"}, None),
        ({"cpu/cpu.cfs_quota_us": "300000\n", "cpu/cpu.cfs_period_us": "100000\n"}, 3.0),
        ({}, None),
        ({"cpu.max": "garbage\n"}, None),
    ],
)
def test_cgroup_cpu_quota(tmp_path, files, quota):
    for name, text in files.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    assert service._cgroup_cpu_quota(str(tmp_path)) == quota


def test_usable_cpus_is_the_affinity_capped_by_the_quota(monkeypatch):
    affinity = len(os.sched_getaffinity(0))
    monkeypatch.setattr(service, "_cgroup_cpu_quota", lambda: None)
    assert service.usable_cpus() == affinity
    monkeypatch.setattr(service, "_cgroup_cpu_quota", lambda: 0.5)
    assert service.usable_cpus() == 1  # a fraction of a CPU still runs one process
    monkeypatch.setattr(service, "_cgroup_cpu_quota", lambda: affinity + 7.0)
    assert service.usable_cpus() == affinity
