"""afar_bench's campaigns on a real dask.distributed cluster: a scheduler and two worker processes started here on
127.0.0.1 (Debian's python3-distributed, the venv's interpreter so the workers import afar_blocks), short
missions through it, the results identical to the local joblib run for the same seeds; a worker killed with
SIGKILL mid-campaign loses no mission (the scheduler runs its task again on the other worker) and the results
are still identical (each mission is deterministic in its seed)."""
import json
import os
import signal

import pytest

distributed = pytest.importorskip("distributed", reason="python3-distributed (scripts/setup.sh installs it)")

from afar_blocks.apps import bench  # noqa: E402

MARKS = [15.0]  # a 15-s search after takeoff: ~1 CPU-s per mission, the whole mission loop all the same
TASKS = [(seed, st, MARKS, None) for seed in (1000, 1001, 1002) for st in ("default", "lawnmower")]


def _strip(rows):
    """The results less what differs between two runs of the same mission (its timings), as JSON text (so that
    a NaN sigma_m compares equal to itself; floats in full precision)."""
    return json.dumps([{k: v for k, v in r.items() if k not in ("wall_s", "cpu_s")} for rs in rows for r in rs],
                      sort_keys=True)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    with bench.DaskCluster(2, tmp_path_factory.mktemp("dask")) as c:
        assert c.address.startswith("tcp://127.0.0.1:")
        yield c


@pytest.fixture(scope="module")
def local_rows():
    return bench.run_local(TASKS, 1, "loky", bench.Progress(len(TASKS), enabled=False))


def test_cluster_runs_the_missions_like_joblib(cluster, local_rows):
    progress = bench.Progress(len(TASKS), enabled=False)
    rows, meta = bench.run_on_dask(TASKS, cluster.address, progress)
    assert meta["backend"] == "dask" and meta["workers"] == 2 and meta["worker_threads"] == 2
    assert progress.done == len(TASKS)
    assert _strip(rows) == _strip(local_rows)  # bit for bit: same seeds, same missions
    assert all(r["error_m"] is not None for rs in rows for r in rs)


class _KillOnFirst(bench.Progress):
    """Progress that kills a worker (SIGKILL: no goodbye to the scheduler) when the first mission comes back,
    while the other worker is in the middle of one."""

    def __init__(self, total, victim):
        super().__init__(total, enabled=False)
        self.victim = victim

    def update(self, k=1):
        super().update(k)
        if self.done == 1:
            os.killpg(self.victim.pid, signal.SIGKILL)
            self.victim.wait(timeout=20)


def test_worker_killed_mid_campaign_loses_no_mission(cluster, local_rows):
    victim = cluster.workers[1]
    assert victim.poll() is None
    progress = _KillOnFirst(len(TASKS), victim)
    rows, _ = bench.run_on_dask(TASKS, cluster.address, progress)
    assert victim.poll() is not None  # it did die mid-campaign
    assert progress.done == len(TASKS)
    assert _strip(rows) == _strip(local_rows)


def test_ray_is_refused_with_the_reason(tmp_path, capsys):
    rc = bench.main(["closed-loop", "--missions", "1", "--backend", "ray", "-o", str(tmp_path / "x.json")])
    assert rc == 2
    assert "ray is not supported" in capsys.readouterr().err
