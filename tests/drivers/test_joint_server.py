"""JointServer.stop from another thread returns only once the cycle in progress is done, so
a driver may undeclare the publishers that cycle uses (zenoh: "Already borrowed")."""

from __future__ import annotations

import threading
import time

from kinlearn.drivers.joint_server import JointServer
from kinlearn.hal.registry import open_robot


def test_stop_from_another_thread_waits_for_the_publish_in_progress():
    handle = open_robot("iiwa14")
    server = JointServer(handle.robot, handle.sensor, watchdog=60.0)
    inside, events = threading.Event(), []

    def publish(cycle):
        inside.set()
        time.sleep(0.2)  # a slow publish: stop() is called while it runs
        events.append("published")

    serving = threading.Thread(target=server.run, args=(publish,), daemon=True)
    try:
        serving.start()
        assert inside.wait(10.0)
        server.stop()
        events.append("stopped")
        assert events[:2] == ["published", "stopped"]
        serving.join(5.0)
        assert not serving.is_alive()
    finally:
        server.close()
