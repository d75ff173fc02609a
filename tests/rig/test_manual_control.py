"""Jog, home, emergency stop and torque on the real driver against the servo emulator (pty).

Relative jogs add to the commanded angle in degrees, converted to ticks once, so they do not drift; an
emergency stop latches until torque is turned on, and while it is in effect nothing moves."""

from __future__ import annotations

TICK_DEG = 360.0 / 4096


def test_six_half_degree_jogs_put_beta_at_three_degrees(rig):
    beta = rig.ctl.config.axes["beta"]
    assert rig.post("/v1/jog", {"pose": {"beta": 0}}).status_code == 200
    for _ in range(6):
        r = rig.post("/v1/jog", {"pose": {"beta": 0.5}, "relative": True})
        assert r.status_code == 200, r.text
    # each step from the present position, rounded to 6 ticks, used to end at 36 ticks = 3.16°
    assert rig.emu.control.servo(beta.id)["goal_position"] == beta.deg_to_ticks(3.0)
    assert abs(r.json()["measured"]["beta"] - 3.0) <= TICK_DEG
    shown = next(s for s in rig.client.get("/v1/servos").json() if s["axis"] == "beta")
    assert round(shown["goal_position_deg"], 1) == 3.0 and round(shown["present_position_deg"], 1) == 3.0
    # and back: six -0.5° steps end where they started
    for _ in range(6):
        rig.post("/v1/jog", {"pose": {"beta": -0.5}, "relative": True})
    assert rig.emu.control.servo(beta.id)["goal_position"] == beta.deg_to_ticks(0.0)


def test_a_relative_jog_past_a_soft_limit_is_refused_from_the_commanded_angle(rig):
    beta = rig.ctl.config.axes["beta"]
    assert rig.post("/v1/jog", {"pose": {"beta": beta.max_deg - 0.25}}).status_code == 200
    r = rig.post("/v1/jog", {"pose": {"beta": 0.5}, "relative": True})
    assert r.status_code == 422 and "outside its soft limits" in r.json()["detail"]
    assert rig.emu.control.servo(beta.id)["goal_position"] == beta.deg_to_ticks(beta.max_deg - 0.25)


def test_emergency_stop_latches_until_torque_on(rig):
    alpha = rig.ctl.config.axes["alpha"]
    assert rig.post("/v1/jog", {"pose": {"alpha": 20}}).status_code == 200
    assert rig.client.get("/v1/rig").json()["state"] == "ready"
    assert rig.post("/v1/estop").json() == {"estop": True}
    assert all(s["torque_enable"] == 0 for s in rig.emu.control.state()["servos"].values())
    goal = rig.emu.control.servo(alpha.id)["goal_position"]
    for path, body in [("/v1/jog", {"pose": {"alpha": 1}, "relative": True}), ("/v1/home", None),
                       ("/v1/sessions", {"name": "blocked", "plan": "tiny-8"})]:
        r = rig.post(path, body)
        assert r.status_code == 409, path
        assert "emergency stop is in effect: clear it first with Torque on" in r.json()["detail"], path
    assert rig.emu.control.servo(alpha.id)["goal_position"] == goal  # home moved nothing
    assert rig.client.get("/v1/sessions").json() == []
    # the state persists: in the rig's status and its change feed, not only in the answer to the stop
    info = rig.client.get("/v1/rig").json()
    assert info["state"] == "estopped" and info["estop"] is True
    assert rig.client.get("/v1/status").json()["estop"] is True
    assert rig.client.get("/healthz").json()["estop"] is True
    # clearing needs the token
    assert rig.post("/v1/torque", {"on": True}, auth=False).status_code == 401
    assert rig.client.get("/v1/rig").json()["state"] == "estopped"
    seen = rig.client.get("/v1/status").json()["token"]
    assert rig.post("/v1/torque", {"on": True}).json() == {"torque": True}
    assert all(s["torque_enable"] == 1 for s in rig.emu.control.state()["servos"].values())
    changed = rig.client.get("/v1/status", params={"since": seen}).json()
    assert "estop" in changed["changed"] and changed["estop"] is False
    assert rig.client.get("/v1/rig").json()["state"] == "ready"
    # the next relative jog starts from where the arm is (it may have been moved with torque off)
    r = rig.post("/v1/jog", {"pose": {"alpha": 1}, "relative": True})
    assert r.status_code == 200 and abs(r.json()["measured"]["alpha"] - 21) <= alpha.tolerance_deg + TICK_DEG
    assert rig.post("/v1/home").status_code == 200
