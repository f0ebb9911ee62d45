"""The scenario campaign on a Dask distributed cluster flies the same runs as the local process
pool (``sitl_shim.harness.scenario_campaign``, ``--scheduler``). The cluster is a
``LocalCluster`` on loopback only; it never listens on another address."""

from __future__ import annotations

import pytest

from sitl_shim.harness.scenario_campaign import deterministic, run_scenarios

distributed = pytest.importorskip("distributed")

SEED = 7
RUNS = 9  # one run of each of the nine scenario types of the cycle, their commands and faults


@pytest.fixture(scope="module")
def cluster():
    # two single-threaded worker processes, as the local pool's, on 127.0.0.1 only
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",  # a free loopback port (None means the default 8787)
        env={"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"},
    ) as local:
        assert local.scheduler_address.startswith("tcp://127.0.0.1:")
        yield local


def test_a_distributed_run_gives_the_local_runs_records(cluster):
    # GIVEN the same seeded campaign, flown by a local pool of two processes
    local = run_scenarios("mixed", RUNS, SEED, workers=2)
    # WHEN it is flown again on the Dask cluster
    seen = []
    with (
        distributed.Client(cluster) as watcher,
        distributed.get_task_stream(client=watcher) as stream,
    ):
        remote = run_scenarios(
            "mixed",
            RUNS,
            SEED,
            scheduler=cluster.scheduler_address,
            progress=lambda done, total, rec: seen.append((done, total, rec["seed"])),
        )
    # (the cluster's workers flew every run)
    flown = [t for t in stream.data if str(t["key"]).startswith("_fly_task")]
    assert len(flown) == RUNS, stream.data
    # THEN every record is the same, in run order, but for the wall-clock timings, and every
    # scenario type was flown
    assert len({r["scenario"] for r in local["records"]}) == RUNS
    assert not local["errors"]
    assert not remote["errors"]
    assert [r["seed"] for r in remote["records"]] == list(range(SEED, SEED + RUNS))
    assert [deterministic(r) for r in remote["records"]] == [
        deterministic(r) for r in local["records"]
    ]
    assert remote["summary"] == local["summary"]
    # AND it says where it ran, and reported each run as it came back
    assert remote["scheduler"] == cluster.scheduler_address
    assert local["scheduler"] is None
    assert sorted(s for _, _, s in seen) == list(range(SEED, SEED + RUNS))
    assert [d for d, _, _ in seen] == list(range(1, RUNS + 1))


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:9", "not-an-address"])
def test_an_unreachable_or_invalid_scheduler_is_a_clear_error(monkeypatch, capsys, address):
    from sitl_shim.harness import campaign, scenario_campaign

    # GIVEN a scheduler address where nothing listens (the discard port), or no address at all
    monkeypatch.setattr(scenario_campaign, "DASK_CONNECT_TIMEOUT_S", 1.0)
    # WHEN the campaign is asked to fly on it
    with pytest.raises(scenario_campaign.SchedulerError, match="Dask scheduler"):
        run_scenarios("wall", 1, SEED, scheduler=address)
    # THEN the command line says so and exits 2, without a traceback
    rc = campaign.main(["--scenarios", "wall", "--runs", "1", "--scheduler", address, "--quiet"])
    assert rc == 2
    assert "cannot use the Dask scheduler" in capsys.readouterr().err
