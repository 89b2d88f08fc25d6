"""Raw camera images + IMU over Zenoh (issue #22 item 2): a real `zenvio publish-sensors`
process replays the EuRoC slice as a raw-image device, a real `zenvio agent
--sensors-from-zenoh` tracks the images at the pace they arrive, on loopback."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.integration.procs import stop_process_groups
from zenvio.agent.dataset_sensors import dataset_sensors
from zenvio.protocol.zenoh_config import free_tcp_port, loopback_endpoint

REPO = Path(__file__).resolve().parents[2]
SLICE = REPO / "tests" / "data" / "euroc_micro_v1_01"
PY = sys.executable


def _zenvio(tmp: Path, name: str, *args: str) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.Popen([PY, "-m", "zenvio.cli.main", "-q", *args], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=open(tmp / f"{name}.stderr", "ab"),
                            start_new_session=True)


def _live_run(tmp: Path, *publish_args: str) -> tuple[dict, dict]:
    """(agent report, publisher report) of one publisher -> agent run on loopback."""
    fleet, port = f"li{os.getpid()}", free_tcp_port()
    agent = _zenvio(tmp, "agent", "agent", "--sensors-from-zenoh", "--id", "cam", "--fleet", fleet,
                    "--listen", loopback_endpoint(port), "--idle-timeout", "1.5", "--wait-timeout", "30",
                    "--linger", "0", "--report", str(tmp / "agent.json"))
    pub = _zenvio(tmp, "publish", "publish-sensors", str(SLICE), "--fleet", fleet, "--agent", "cam",
                  "--connect", loopback_endpoint(port), "--report", str(tmp / "publish.json"), *publish_args)
    try:
        assert pub.wait(timeout=40) == 0, (tmp / "publish.stderr").read_text()
        assert agent.wait(timeout=40) == 0, (tmp / "agent.stderr").read_text()
    finally:
        stop_process_groups([pub, agent])
    return json.loads((tmp / "agent.json").read_text()), json.loads((tmp / "publish.json").read_text())


@pytest.fixture(scope="module")
def folder_report():
    return dataset_sensors(SLICE, 0)[1]


@pytest.mark.timeout(60)
def test_live_images_are_tracked_like_the_folder_run(tmp_path, folder_report):
    report, published = _live_run(tmp_path)  # real time: 6 images over 0.25 s
    images = report["images"]
    assert published["waited_for_subscriber"] and published["images_published"] == 6
    assert images["received"] == published["images_published"]
    assert images["received"] == images["tracked"] + images["dropped"]
    assert images["tracked"] > 0 and report["frames_done"] == images["tracked"]
    ref = folder_report["tracks_per_frame_mean"]
    assert abs(images["tracks_per_frame_mean"] - ref) <= 0.1 * ref, (images["tracks_per_frame_mean"], ref)
    assert images["latency_publish_to_estimate_ms"]["n"] == images["tracked"]
    assert report["rejected_total"] == 0, report["rejected_by_reason"]


@pytest.mark.timeout(60)
def test_a_fast_stream_is_dropped_and_counted_never_queued(tmp_path):
    # 20 x real time = 400 images/s, far beyond what the agent tracks; the slice looped 10 times.
    report, published = _live_run(tmp_path, "--speed", "20", "--loop", "10")
    images = report["images"]
    assert published["images_published"] == 60
    assert images["received"] == published["images_published"]
    assert images["dropped"] > 0 and images["dropped_by_reason"].get("superseded", 0) > 0
    assert images["received"] == images["tracked"] + images["dropped"]
    assert images["tracked"] > 0 and report["frames_done"] == images["tracked"]
    # bounded: one image held at a time; the IMU queue holds at most what came during one frame
    assert images["images_pending_max"] == 1
    assert images["sensor_inbox_max"] < 200
    assert images["peak_rss_mb"] < 1500
