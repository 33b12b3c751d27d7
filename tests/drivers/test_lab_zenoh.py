"""The iiwa14-lab behind the Zenoh driver: its motion capture is forwarded frame by frame."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from driver_helpers import REPO, free_port, start, stop

from kinlearn.hal.registry import load_robot_config, open_robot

pytestmark = pytest.mark.multiprocess


def test_mocap_frames_keep_their_own_clock_numbers_and_frame(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = start(
        ["driver", "zenoh", "--robot", "iiwa14-lab", "--listen", endpoint],
        ready="kinlearn driver zenoh: serving",
    )
    try:
        data = yaml.safe_load((REPO / "robots" / "iiwa14-lab" / "zenoh.yaml").read_text())
        data["collision_model"] = str(REPO / "robots" / "iiwa14" / "iiwa14.xml")
        data["backend_options"]["endpoint"] = endpoint
        data["pose_sensor"]["options"]["endpoint"] = endpoint
        path = tmp_path / "lab-zenoh.yaml"
        path.write_text(yaml.safe_dump(data))
        handle = open_robot(load_robot_config(path))
        robot, sensor = handle.robot, handle.sensor
        with handle:
            robot.configure()
            sensor.configure()
            assert sensor.own_clock and sensor.frame == "tracker"
            q = np.array(robot.activate().theta)
            frames, seen = [], 0
            for k in range(100):
                q[0] += 0.2 * robot.description.control_period
                robot.write(q)
                if k % 10 == 9:
                    new = sensor.read_since(seen)
                    frames += new
                    seen = new[-1].seq if new else seen
            js = robot.read()
            robot.deactivate()
        seq = np.array([f.seq for f in frames])
        t = np.array([f.t for f in frames])
        assert len(frames) > 40  # 0.5 s at 120 Hz
        np.testing.assert_array_equal(np.diff(seq), 1)  # every frame, numbered by the tracker
        assert np.all(np.abs(t - seq / 120.0 - 0.008) <= 0.002 + 1e-9)  # its stamps, latency
        assert t[-1] - js.t == pytest.approx(3.2, abs=0.1)  # its clock: 3.2 s ahead
        assert all(f.frame == "tracker" for f in frames)
    finally:
        out = stop(proc)
    assert "driver stats" in out, out
