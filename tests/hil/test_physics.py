"""Hardware in the loop with physics: tetherd drives the spider's 12 Dynamixel servos over the real protocol, and
the servos are the joints of the MuJoCo model (tests/hil/physics_rig.py), so the positions tetherd reads back are
the ones physics produced. Short versions of the scenarios (the full ones run offline in ``make bench``)."""

from __future__ import annotations

import math
import re
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.e2e_util import StartDaemon, rpc_sync
from tests.hil.conftest import StartHil
from tests.hil.physics_rig import SETTINGS, PhysicsRig
from tests.hil.servo_rig import call, wait_status
from tether.daemon.sim import physics_scenarios as sc
from tether.daemon.sim.scenario_metrics import evaluate

pytestmark = [pytest.mark.slow, pytest.mark.hil]

#: Bounds the short creep walk must stay within: heading (course) error and body tilt (rad).
COURSE_RAD = 0.15
TILT_RAD = 0.15


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[PhysicsRig]:
    rig = PhysicsRig(tmp_path)
    yield rig
    rig.close()


def test_creep_walks_forward_through_tetherd_without_falling(rig: PhysicsRig, tetherd: StartDaemon) -> None:
    daemon = rig.start_daemon(tetherd)
    scenario = sc.walk("creep", 120.0, 20.0)  # a short walk: stand up, then about one creep cycle forward
    call(daemon, "load", {"program": scenario.script, "name": scenario.name})
    # Until tetherd turns the torque on the servos are limp: the robot may slump onto its belly, then stands up.
    started_s = rig.physics.world.time_s
    call(daemon, "start")
    wait_status(daemon, lambda s: s["job"] is not None and s["job"]["progress"] > 0.5, "the walk under way", 30.0)
    status = call(daemon, "status")
    physics_rad = dict(zip(rig.physics.world.spider.axes, rig.physics.state()[0], strict=True))
    fed_back = {a["name"]: a["feedback"] for a in status["axes"]}
    # What tetherd reads back over the wire is where physics put the joints (within a few polls of motion).
    assert [fed_back[n] for n in physics_rad] == pytest.approx(list(physics_rad.values()), abs=0.05)
    wait_status(daemon, lambda s: s["state"] == "idle", "the walk to end", 40.0)
    assert call(daemon, "status")["reason"] is None
    metrics = evaluate(rig.recording(), 1.0, start_s=started_s + scenario.walk_from_s)
    assert not metrics.fell
    assert metrics.forward_mm > 80.0, metrics
    assert metrics.course_error_rad is not None and abs(metrics.course_error_rad) < COURSE_RAD, metrics
    assert metrics.tilt_max_rad < TILT_RAD, metrics
    assert metrics.height_min_mm > 70.0  # it walked standing up
    assert float(metrics.peak_torque_N_m.max()) <= 1.0 + 1e-9


def test_trot_and_turn_through_tetherd_without_falling(rig: PhysicsRig, tetherd: StartDaemon) -> None:
    daemon = rig.start_daemon(tetherd)
    scenario = sc.trot_then_turn(walk_s=4.0, turn_s=6.0)
    call(daemon, "load", {"program": scenario.script, "name": scenario.name})
    started_s = rig.physics.world.time_s
    call(daemon, "start")
    wait_status(daemon, lambda s: s["state"] == "idle", "the tour to end", 60.0)
    assert call(daemon, "status")["reason"] is None
    metrics = evaluate(rig.recording(), 1.0, start_s=started_s + scenario.walk_from_s)
    assert not metrics.fell and metrics.tilt_max_rad < TILT_RAD, metrics
    assert 100.0 < metrics.forward_mm < 250.0, metrics  # 4 s at 40 mm/s, ramps included
    assert metrics.heading_change_rad > 0.6, metrics  # turned left (the stop between walk and turn takes time)
    assert metrics.height_min_mm > 70.0


def test_servos_too_weak_to_stand_fault_visibly_in_tetherd(tmp_path: Path, tetherd: StartDaemon) -> None:
    rig = PhysicsRig(tmp_path, torque_limit_N_m=0.15)
    try:
        daemon = rig.start_daemon(tetherd)
        started_s = rig.physics.world.time_s
        call(daemon, "load", {"program": sc.stand(3.0).script, "name": "stand"})
        call(daemon, "start")
        status = wait_status(daemon, lambda s: s["state"] in ("fault", "idle"), "the stand to end", 30.0)
        # The servos cannot follow their goals: tetherd's following-error check on what it reads back trips.
        assert status["state"] == "fault", status
        assert re.search(r"leg\d\.(femur|tibia) \(Dynamixel id \d+\) is [\d.]+ rad from its setpoint",
                         status["reason"] or ""), status["reason"]
        assert status["job"] is not None
        metrics = evaluate(rig.recording(), 0.15, start_s=started_s)
    finally:
        rig.close()
    assert metrics.fell and metrics.height_max_mm < 60.0  # the body never rose off the floor
    # Saturated for a large share of the time until tetherd's following-error check trips (which ends the
    # recording; the sooner tetherd notices, the shorter that time and the smaller the share).
    assert float(metrics.saturated_share.max()) > 0.25


def test_tetherd_sim_runs_the_physics_simulator_itself(hil: StartHil) -> None:
    daemon = hil(SETTINGS, simulated=["servos"]).daemon
    rest = {a["name"]: a["feedback"] for a in call(daemon, "status")["axes"]}
    scenario = sc.stand(3.0)
    call(daemon, "load", {"program": scenario.script, "name": scenario.name})
    call(daemon, "start")
    wait_status(daemon, lambda s: s["state"] == "idle", "the robot to stand up", 30.0)
    time.sleep(0.3)
    stood = {a["name"]: a["feedback"] for a in call(daemon, "status")["axes"]}
    # The femurs came down from the rest pose to carry the body: the feedback is measured, not commanded.
    for leg in ("leg1", "leg2", "leg3", "leg4"):
        assert stood[f"{leg}.femur"] < rest[f"{leg}.femur"] - 0.3
    assert all(math.isfinite(v) for v in stood.values())
    assert "result" in rpc_sync(daemon.socket_path, "ping")


def test_tetherd_sim_refuses_physics_for_a_joint_without_a_bone_naming_the_field(tetherd: StartDaemon) -> None:
    text = SETTINGS.read_text(encoding="utf-8")
    table = "[transports.servos.options.physics.bones."
    text = text.replace(f"{table}femur]", f"{table}thigh]")
    daemon = tetherd(config_text=text, wait=False)
    daemon.exit_expected = True
    assert daemon.proc.wait(30) != 0
    assert "transports.servos.options.physics.bones.femur" in daemon.stderr(), daemon.stderr()
