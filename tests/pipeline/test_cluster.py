"""The dense stage's depth maps on a real Dask cluster on this machine (``dask scheduler`` and two
``dask worker`` processes): the same maps as the local process pool, a worker killed mid-run,
and a scheduler that cannot be reached."""

from __future__ import annotations

import os
import shutil
import signal
import threading
import time
from pathlib import Path

import pytest

distributed = pytest.importorskip("distributed")

from tests.helpers import ROOT, run_cli  # noqa: E402
from tests.synthetic.ball_scene import make_scene  # noqa: E402
from tests.synthetic.dask_cluster import free_port, local_cluster  # noqa: E402
from uw_addon.dense.stage import DenseOptions, run_dense  # noqa: E402
from uw_addon import executor  # noqa: E402
from uw_addon.executor import ClusterError  # noqa: E402
from uw_addon.progress import Progress  # noqa: E402

WORKERS = 2


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """The address of a scheduler with two single-thread workers, each its own ``dask worker``."""
    with local_cluster(WORKERS, tmp_path_factory.mktemp("dask")) as address:
        yield address


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A small dense workspace: six photos of a ball on a textured ground; (folder, photo names)."""
    template = tmp_path_factory.mktemp("survey") / "dense"
    _K, _poses, names = make_scene(template)
    return template, names


@pytest.fixture(scope="module")
def survey(workspace, tmp_path_factory):
    """The workspace, its photo names and its maps made by the local process pool: {path relative
    to stereo/: bytes}."""
    template, names = workspace
    local = tmp_path_factory.mktemp("local") / "dense"
    shutil.copytree(template, local)
    result = run_dense(local, OPTIONS)
    assert result.depth_maps == len(names)
    return template, names, map_bytes(local)


OPTIONS = DenseOptions(quality="medium", jobs=2, fuse=False)


def map_bytes(dense: Path) -> dict:
    return {str(p.relative_to(dense / "stereo")): p.read_bytes() for p in sorted((dense / "stereo").rglob("*.bin"))}


def copy_of(survey, tmp_path) -> Path:
    dense = tmp_path / "dense"
    shutil.copytree(survey[0], dense)
    return dense


@pytest.mark.slow
def test_the_cluster_makes_the_same_depth_maps_as_the_local_pool(cluster, survey, tmp_path):
    dense = copy_of(survey, tmp_path)
    result = run_dense(dense, OPTIONS, cluster=cluster)
    names, expected = survey[1], survey[2]
    assert result.depth_maps == len(names) and result.skipped == []
    assert len(expected) == 4 * len(names)  # depth and normal, photometric and geometric
    made = map_bytes(dense)
    assert made.keys() == expected.keys()
    assert [key for key in made if made[key] != expected[key]] == []  # bit for bit


@pytest.mark.slow
def test_a_worker_killed_mid_run_and_the_run_finishes_with_the_same_maps(cluster, survey, tmp_path):
    dense = copy_of(survey, tmp_path)
    killed = []

    def kill_a_busy_worker():
        """SIGKILL the process of a worker that is computing a depth map, once one map is done."""
        with distributed.Client(cluster, timeout=30, set_as_default=False) as client:
            while not killed:
                busy = [worker for worker, keys in client.processing().items() if keys]
                if busy:
                    pid = client.run(os.getpid, workers=busy[:1])[busy[0]]
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                    return
                time.sleep(0.05)

    def on_update(_fraction, message):
        if message.startswith("depth map 1/") and not killed and not watcher.is_alive():
            watcher.start()

    watcher = threading.Thread(target=kill_a_busy_worker, daemon=True)
    result = run_dense(dense, OPTIONS, Progress(on_update), cluster=cluster)
    watcher.join(timeout=30)
    assert killed, "no worker was killed"
    with pytest.raises(ProcessLookupError):
        os.kill(killed[0], 0)  # that worker is gone; its task ran again on another
    names, expected = survey[1], survey[2]
    assert result.depth_maps == len(names) and result.skipped == []
    made = map_bytes(dense)
    assert made.keys() == expected.keys()
    assert [key for key in made if made[key] != expected[key]] == []
    assert not [p for p in (dense / "stereo").rglob("*") if ".part" in p.name]  # no half-written file
    # Its nanny starts the killed worker again: the next test has two workers too.
    with distributed.Client(cluster, timeout=30, set_as_default=False) as client:
        client.wait_for_workers(WORKERS, timeout=120)


def test_an_unreachable_scheduler_is_said_once_before_any_map(workspace, tmp_path, monkeypatch):
    monkeypatch.setattr(executor, "CONNECT_TIMEOUT", 2)  # nothing listens there: no need to wait long
    dense = copy_of(workspace, tmp_path)
    address = f"tcp://127.0.0.1:{free_port()}"
    with pytest.raises(ClusterError) as raised:
        run_dense(dense, OPTIONS, cluster=address)
    message = str(raised.value)
    assert message.startswith(f"cannot reach the Dask scheduler at {address} (no answer within 2 s)")
    assert "dask scheduler" in message
    assert not (dense / "stereo" / "depth_maps").exists() or not any((dense / "stereo" / "depth_maps").iterdir())


@pytest.mark.slow
def test_the_pipeline_refuses_an_unreachable_cluster_before_any_stage(tmp_path):
    photos = tmp_path / "photos"
    shutil.copytree(ROOT / "samples" / "pool" / "images", photos)
    address = f"tcp://127.0.0.1:{free_port()}"
    run = run_cli("pipeline", photos, "--out", tmp_path / "out", "--cluster", address, "--no-blender")
    assert run.returncode != 0
    assert run.stderr.count(f"cannot reach the Dask scheduler at {address}") == 1, run.stderr
    assert "Traceback" not in run.stderr
    assert not (tmp_path / "out" / "enhanced").exists()  # no stage ran


def test_the_cluster_address_is_an_option_of_the_config_and_not_of_the_dense_record():
    from uw_addon.pipeline import config
    from uw_addon.pipeline.stages import PipelineOptions, resume_stages

    settings = config.defaults()
    assert settings["cluster"] == {"address": None}
    settings["cluster"]["address"] = "tcp://10.0.0.1:8786"
    options = config.options_from_settings(settings)
    assert options.cluster_options.address == "tcp://10.0.0.1:8786"
    # Where a map is computed does not change it: the records of a run on a cluster are a local run's.
    assert resume_stages(options) == resume_stages(PipelineOptions())
