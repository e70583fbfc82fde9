"""Fixtures that start real peer processes on loopback: the reference upstream (the real
`openpi_server`) and the proxy (`reguide-proxy serve`), each in a process of its own."""

from __future__ import annotations

import importlib.util
import os

# tests/libero_world run in LIBERO's own environment (make test-libero), which this one is not.
collect_ignore = [] if importlib.util.find_spec("libero") else ["libero_world"]

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco: headless rendering
if "PYTEST_XDIST_WORKER" in os.environ:  # the suite in several processes: one thread each, not one per core each
    os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402

from proxy.procs import start_proxy, start_reference_upstream  # noqa: E402


@pytest.fixture(scope="session")
def sim_recording(tmp_path_factory):
    """5 scripted demonstrations of every training task of the simulated world (enough for every
    class), written as ``demos.hdf5``, and the statistics mined from them, ``stats.json``: one
    folder shared by the tests that need the world's own statistics."""
    import json

    from filelock import FileLock

    from sim_clients.record import demonstrations, write
    from sim_clients.tasks import TRAIN
    from stats.mine import mine
    from stats.readers import read

    # Under pytest-xdist every worker has its own session: the first to get here records, the others wait
    # for it and read the same folder (under the run's shared temporary root).
    root = tmp_path_factory.getbasetemp()
    root = root.parent if "PYTEST_XDIST_WORKER" in os.environ else root
    path = root / "sim-recording"
    with FileLock(str(root / "sim-recording.lock")):
        if not (path / "stats.json").exists():
            path.mkdir(exist_ok=True)
            write(path / "demos.hdf5", list(demonstrations(list(TRAIN.values()), 5)))
            (path / "stats.json").write_text(json.dumps(mine(read(path / "demos.hdf5"))))
    return path


@pytest.fixture
def upstream():
    with start_reference_upstream() as proc:
        yield proc


@pytest.fixture
def proxy(upstream):
    with start_proxy([upstream.url]) as proc:
        yield proc

