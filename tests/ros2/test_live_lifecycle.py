"""The managed node and its clock (issue 25), on the live graph: every lifecycle transition driven
through the lifecycle services, and pairing, diagnostics and max_age on a simulated, paused /clock."""

from __future__ import annotations

import math
import threading
import time

from tests.ros2.graph import CX, CY, FX, T0, B, H, Live, W
from tests.ros2.support import Camera, camera_infos, image_message, wait_for
from tests.service.helpers import random_pair


def send(cam: Camera, stamp_ns: int, seed: int, infos: bool = True) -> None:
    left, right = random_pair(H, W, seed)
    pair_infos = camera_infos(stamp_ns, (H, W), FX, CX, CY, B) if infos else None
    cam.publish_pair(image_message(left, "rgb8", stamp_ns), image_message(right, "rgb8", stamp_ns), pair_infos)


def test_every_lifecycle_transition(live: Live) -> None:
    """autostart:=false: the node waits unconfigured. configure (parameters read and checked,
    publishers made, no input), activate (connected, inputs subscribed, frames answered),
    deactivate (inputs dropped, depth_status says inactive), activate again, deactivate and
    cleanup (publishers released), configure and activate again, shutdown (the process ends, 0)."""
    node = live.node("/live/managed", autostart=False)
    cam = live.harness.camera("/live/managed", outputs=("disparity",))
    cam.record_status()
    harness, fqn = live.harness, node.fqn
    recorder = cam.recorders["disparity"]

    def state() -> str:
        return harness.lifecycle_state(fqn)

    assert wait_for(lambda: node.alive() and state() == "unconfigured", 120, node.log)
    assert recorder.get_publisher_count() == 0 and cam.inputs_unread()
    assert cam.wait_status("inactive")[1] == 1  # WARN: no depth from an inactive node
    # Unconfigured, a change is checked (and refused) now, and read at configure.
    (refused,) = harness.set_parameters(fqn, image_transport="theora")
    assert not refused.successful and "image_transport must be one of" in refused.reason
    (accepted,) = harness.set_parameters(fqn, max_uncertainty=3.5)
    assert accepted.successful

    assert harness.change_state(fqn, "configure") and state() == "inactive"
    wait_for(lambda: recorder.get_publisher_count() == 1, 30, "no disparity publisher after configure")
    assert cam.inputs_unread() and "max_uncertainty=3.5" in node.log()

    for round_, stamp_ns in enumerate((T0, T0 + 100_000_000)):
        assert harness.change_state(fqn, "activate") and state() == "active"
        live.ready(node, cam)
        cam.wait_status("ok")
        send(cam, stamp_ns, 100 + round_)
        cam.wait("disparity", stamp_ns)
        assert harness.change_state(fqn, "deactivate") and state() == "inactive"
        wait_for(cam.inputs_unread, 30, "inputs still subscribed after deactivate")
        assert cam.wait_status("inactive")[1] == 1

    assert harness.change_state(fqn, "cleanup") and state() == "unconfigured"
    wait_for(lambda: recorder.get_publisher_count() == 0, 30, "outputs not released by cleanup")

    assert harness.change_state(fqn, "configure") and harness.change_state(fqn, "activate")
    live.ready(node, cam)
    send(cam, T0 + 200_000_000, 102)
    cam.wait("disparity", T0 + 200_000_000)
    assert harness.change_state(fqn, "shutdown")
    assert node.proc.wait(timeout=60) == 0, node.log()
    assert cam.stamps("disparity") == [T0, T0 + 100_000_000, T0 + 200_000_000]


class SimClock:
    """``/clock`` from the test: running (advancing with wall time from ``start_ns``) or paused."""

    def __init__(self, live: Live, start_ns: int) -> None:
        from rosgraph_msgs.msg import Clock

        self._clock_type = Clock
        self.publisher = live.harness.node.create_publisher(Clock, "/clock", 10)
        self.now_ns = start_ns
        self._running = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim-clock", daemon=True)
        self._thread.start()

    def _publish(self) -> None:
        from tests.ros2.support import stamp

        self.publisher.publish(self._clock_type(clock=stamp(self.now_ns)))

    def _run(self) -> None:
        while not self._stop.wait(0.05):
            if self._running.is_set():
                self.now_ns += 50_000_000
            self._publish()  # paused: the same time again, as a paused bag player does

    def run(self) -> None:
        self._running.set()

    def pause(self) -> int:
        self._running.clear()
        time.sleep(0.1)  # the running thread's last step is out
        return self.now_ns

    def set(self, now_ns: int) -> None:
        self.now_ns = now_ns
        self._publish()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)


def test_pairing_diagnostics_and_max_age_follow_a_paused_simulated_clock(live: Live) -> None:
    """use_sim_time with a paused /clock: a pair waiting camera_info_wait (1 s of the node's
    clock) stays held however long the wall clock runs, and comes out when /clock moves past its
    deadline (1.5 s later: within max_age, which compares the stamp with /clock too, as a pair
    stamped 10 s before /clock shows); diagnostics are stamped with /clock's time, and the
    frame's stamp age in them is /clock's (1.5 s), not the wall clock's."""
    sim = SimClock(live, 100 * 1_000_000_000)
    try:
        node = live.node("/live/sim", use_sim_time=True, camera_info_wait=1.0, max_age=5.0)
        cam = live.harness.camera("/live/sim", outputs=("disparity",))
        sim.run()
        live.ready(node, cam)
        paused = sim.pause()
        send(cam, paused, 110, infos=False)  # this camera has sent no camera_info: the first pair waits
        time.sleep(3.0)  # 3 s of wall time, none of the node's: the pair must still wait
        assert cam.got("disparity", paused) is None, "the pair left on the wall clock"
        sim.set(paused + 1_500_000_000)
        disparity = cam.wait("disparity", paused, timeout=60)
        assert math.isnan(disparity.f)
        # The diagnostics timer runs on /clock too: a step of it, and they are stamped with its time.
        sim.set(paused + 1_700_000_000)
        moved = str(paused + 1_700_000_000)
        status = wait_for(lambda: (s := live.status(node)).get("_stamp_ns") == moved and s, 30,
                          lambda: f"diagnostics stamped {live.status(node).get('_stamp_ns')}, not {moved}")  # fmt: skip
        assert status["frames_out"] == "1"
        # its stamp age is /clock's too: published when /clock read 1.5 s past the (paused) stamp
        assert status["stamp_age_p50_ms"] == "1500.000", status
        assert {"rate_images_hz", "rate_in_hz", "rate_out_hz"} <= set(status)
        # max_age 5 s of /clock: a pair stamped 10 s before it is answered but dropped, a fresh one is not.
        now = paused + 1_700_000_000
        send(cam, now - 10_000_000_000, 111, infos=False)
        counts = ("dropped_stale", "frames_out")

        def dropped() -> bool:
            sim.set(sim.now_ns + 200_000_000)  # a diagnostics period of /clock
            return live.counts(node, *counts) == {"dropped_stale": 1, "frames_out": 1}

        wait_for(dropped, 60, lambda: f"{live.counts(node, *counts)}", poll=0.5)
        fresh = sim.now_ns
        send(cam, fresh, 112, infos=False)
        cam.wait("disparity", fresh)
        assert cam.got("disparity", now - 10_000_000_000) is None
    finally:
        sim.close()
