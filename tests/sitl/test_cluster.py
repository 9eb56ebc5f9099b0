"""Benchmark missions as tasks (sitl.harness.cluster): real Dask schedulers and worker processes on
loopback, real missions, real process deaths."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from netutil import free_port
from sitl.harness import bench_faults, bench_nav, bench_soak
from sitl.harness.cluster import MISSION_CORES, Task, run_tasks

ROOT = Path(__file__).resolve().parents[2]


# --- tasks for the workers (imported there by name: the worker processes get this sys.path) ---

def sleep_then_answer(seconds: float, answer: int) -> dict:
    time.sleep(seconds)
    return {"answer": answer}


def die_on_first_attempt(marker: str) -> dict:
    """Kills its own worker process the first time (the marker does not exist yet)."""
    if not os.path.exists(marker):
        Path(marker).write_text("died once")
        os._exit(13)
    return {"answer": "second attempt"}


def die_every_time() -> dict:
    os._exit(14)


def raise_on_first_attempt(marker: str) -> dict:
    if not os.path.exists(marker):
        Path(marker).write_text("raised once")
        raise ValueError("a broken first attempt")
    return {"answer": "second attempt"}


def raise_every_time() -> dict:
    raise RuntimeError("always broken")


def test_bench_nav_on_a_two_worker_local_pool_gives_each_seed_its_mission_in_seed_order(tmp_path, capsys):
    # two short easy rover missions at once, each in its own worker process (with its own simulator
    # and daemon), through the entry point `companion bench nav --workers 2` uses
    assert bench_nav.main(["--vehicle", "rover", "--difficulty", "easy", "--seeds", "1-2", "--max-goal-distance-m", "3",
                           "--timeout-s", "20", "--workers", "2", "--report", str(tmp_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = out["per_seed"]
    assert [r["seed"] for r in rows] == [1, 2]
    for r in rows:
        # judged missions (no error row), run once, with the judge's fields
        assert r["outcome"] in ("goal", "collision", "timeout", "daemon_exit"), r
        assert isinstance(r["success"], bool) and isinstance(r["collisions"], int)
        assert r["attempts"] == 1 and "first_error" not in r
        assert (tmp_path / f"seed{r['seed']:03d}" / "result.json").is_file()
    pids = [int(r["worker"].rsplit(":", 1)[1]) for r in rows]
    assert len(set(pids)) == 2 and os.getpid() not in pids  # two worker processes, not this one
    assert out["missions"] == 2 and out["errors"] == 0 and out["workers"] == 2 and out["cluster"] is None


def test_a_lost_worker_s_task_runs_once_more_and_one_lost_twice_is_an_error_row(tmp_path):
    from distributed import LocalCluster

    # a scheduler of its own, as `dask scheduler` + `dask worker --nthreads 1 --resources cores=...`
    # would start it, reached over loopback TCP like any --cluster address; it keeps Dask's default
    # allowed-failures (3): the client sets it to 0 so that each death is counted here
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", scheduler_port=0,
                      dashboard_address=None, memory_limit=0, resources={"cores": MISSION_CORES}) as cluster:
        rows = run_tasks([Task(sleep_then_answer, (2.0, 1), "slow"),
                          Task(die_on_first_attempt, (str(tmp_path / "died"),), "dies-once"),
                          Task(die_every_time, (), "dies-always", {"answer": None}),
                          Task(sleep_then_answer, (0.0, 4), "quick")], cluster=cluster.scheduler_address)
    assert [r["answer"] for r in rows] == [1, "second attempt", None, 4]  # the tasks' order, not the finishing order
    assert rows[0]["attempts"] == 1 and rows[3]["attempts"] == 1 and "first_error" not in rows[0]
    assert (tmp_path / "died").read_text() == "died once"
    assert rows[1]["attempts"] == 2 and "lost" in rows[1]["first_error"] and "error" not in rows[1]
    assert rows[2]["attempts"] == 2 and "lost" in rows[2]["first_error"] and "lost" in rows[2]["error"]
    assert rows[2]["worker"] is None
    assert rows[0]["worker"].split(":")[1] != str(os.getpid())


def test_in_this_process_a_raising_task_runs_once_more_and_one_raising_twice_is_an_error_row(tmp_path):
    rows = run_tasks([Task(raise_on_first_attempt, (str(tmp_path / "raised"),), "raises-once"),
                      Task(raise_every_time, (), "raises-always", {"answer": "failed"})])
    assert rows[0] == {"answer": "second attempt", "attempts": 2, "first_error": "ValueError: a broken first attempt",
                       "worker": rows[0]["worker"]}
    assert rows[0]["worker"].endswith(f":{os.getpid()}")  # one worker: this process, as the benches always ran
    assert rows[1] == {"answer": "failed", "error": "RuntimeError: always broken", "attempts": 2,
                       "first_error": "RuntimeError: always broken", "worker": None}


def test_a_cluster_address_nobody_listens_at_or_a_malformed_one_is_a_clear_error_with_exit_code_2(capsys):
    port = free_port()
    p = subprocess.run([sys.executable, "-m", "companion.cli", "bench", "nav", "--seeds", "1",
                        "--cluster", f"tcp://127.0.0.1:{port}"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert f"cannot reach the Dask scheduler at tcp://127.0.0.1:{port} (--cluster): Connection refused" in p.stderr
    assert "Traceback" not in p.stderr
    for main in (bench_faults.main, bench_soak.main):
        with pytest.raises(SystemExit) as e:
            main(["--cluster", "scheduler-without-port"])
        assert e.value.code == 2
        assert "expected tcp://HOST:PORT (a Dask scheduler), got 'scheduler-without-port'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        bench_nav.main(["--cluster", "tcp://127.0.0.1:8786", "--workers", "3"])
    assert e.value.code == 2 and "with --cluster the scheduler's workers run the missions" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        bench_nav.main(["--workers", "0"])
    assert e.value.code == 2 and "--workers: expected a whole number of at least 1" in capsys.readouterr().err
