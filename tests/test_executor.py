"""The executor layer: the same pure function gives the same results, in input order, on this
process, a process pool and a Dask LocalCluster."""
from __future__ import annotations

import zlib

import pytest

from firmware_py import executor as ex

ITEMS = [bytes([k]) * (1000 + 37 * k) for k in range(12)]
EXPECTED = [zlib.crc32(item) for item in ITEMS]


def _run(executor) -> list[int]:
    done = []
    try:
        results = ex.run_ordered(executor, zlib.crc32, ITEMS, on_done=lambda i, r: done.append(i))
    finally:
        executor.shutdown()
    assert sorted(done) == list(range(len(ITEMS)))
    return results


def test_in_process_and_process_pool_give_the_results_in_input_order():
    assert _run(ex.make_executor(workers=0)) == EXPECTED
    assert _run(ex.make_executor(workers=2)) == EXPECTED


def test_a_dask_local_cluster_gives_the_same_results():
    pytest.importorskip("distributed")
    executor = ex.make_executor(workers=2, scheduler="local", retries=1)
    assert isinstance(executor, ex.DaskExecutor)
    assert _run(executor) == EXPECTED


def test_an_exception_in_a_task_reaches_the_caller():
    with pytest.raises(TypeError):
        ex.run_ordered(ex.make_executor(workers=0), zlib.crc32, ["not bytes"])


@pytest.mark.parametrize("address", ["localhost:8786", "dask"])
def test_a_scheduler_address_without_a_scheme_is_refused(address):
    with pytest.raises(ex.SchedulerAddressError, match="tcp://HOST:8786"):
        ex.make_executor(scheduler=address)
